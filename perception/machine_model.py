"""The machine's visible geometry, read from its MJCF (or URDF) and posed by MuJoCo's own kinematics.

The model is data: every visible geom (box, capsule, cylinder, sphere, ellipsoid, mesh) and every spatial
tendon with a width (the hydraulic cylinders) becomes triangles, in the same shapes the simulator uses. The
twin's ray-cast scene poses them from the simulator's MjData; the pipeline's self-filter poses them from the
recorded joint states (swing + strokes -> Linkage angles, the bucket's four-bar closed analytically), as a
field rig's robot_state_publisher would. MuJoCo is used here only as the description's parser and forward
kinematics (it reads URDF too), never as a simulator.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import open3d as o3d
import trimesh

from perception.kinematics import Linkage
from perception.registration import voxel_keys

_G = mujoco.mjtGeom
CAPSULE_SECTIONS = 12     # facets around a capsule or a cylinder: within 3.4 % of the radius
ACTIVE_JOINTS = ("swing", "boom", "arm", "bucket")        # the recorded joints, MJCF names
PASSIVE_JOINTS = ("side_link", "bucket_link")             # the four-bar's, closed from the bucket angle


def geom_mesh(gtype: int, size: np.ndarray, mesh_v: np.ndarray | None = None,
              mesh_f: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """(V,3) vertices and (F,3) faces of one MuJoCo geom in its own frame, m; None for a type not drawn
    (planes and height fields are the ground, not the machine)."""
    if gtype == _G.mjGEOM_BOX:
        t = trimesh.creation.box(extents=2.0 * np.asarray(size[:3]))
    elif gtype == _G.mjGEOM_CAPSULE:
        t = trimesh.creation.capsule(height=2.0 * size[1], radius=size[0], count=[CAPSULE_SECTIONS, 6])
    elif gtype == _G.mjGEOM_CYLINDER:
        t = trimesh.creation.cylinder(radius=size[0], height=2.0 * size[1], sections=CAPSULE_SECTIONS)
    elif gtype == _G.mjGEOM_SPHERE:
        t = trimesh.creation.icosphere(subdivisions=2, radius=size[0])
    elif gtype == _G.mjGEOM_ELLIPSOID:
        t = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        t.apply_scale(np.asarray(size[:3]))
    elif gtype == _G.mjGEOM_MESH and mesh_v is not None:
        return np.asarray(mesh_v, float), np.asarray(mesh_f, np.int64)
    else:
        return None
    return np.asarray(t.vertices, float), np.asarray(t.faces, np.int64)


def _segment_capsule(a: np.ndarray, b: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """A capsule from a to b (world, m) as triangles."""
    d = b - a
    L = float(np.linalg.norm(d))
    v, f = geom_mesh(_G.mjGEOM_CAPSULE, np.array([radius, 0.5 * max(L, 1e-6), 0.0]))
    z = d / L if L > 1e-9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z], axis=1)
    return v @ R.T + 0.5 * (a + b), f


@dataclass
class PosedMesh:
    """The machine at one pose: world vertices (V,3) m, faces (F,3), and each face's geom name and RGB."""
    vertices: np.ndarray
    faces: np.ndarray
    face_part: np.ndarray      # (F,) index into parts
    parts: list[str]
    part_rgb: np.ndarray       # (len(parts), 3) 0..1

    def scene(self) -> o3d.t.geometry.RaycastingScene:
        """An Open3D ray-casting scene of these triangles."""
        sc = o3d.t.geometry.RaycastingScene()
        if len(self.faces):
            sc.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                             o3d.core.Tensor(self.faces.astype(np.uint32)))
        return sc


class MachineModel:
    """Visible geoms and cylinder tendons of a MuJoCo model, in their own frames; posed per call."""

    def __init__(self, model: mujoco.MjModel, exclude: tuple[str, ...] = ()):
        self.model = model
        self.data = mujoco.MjData(model)
        self.parts: list[str] = []
        self._geoms: list[tuple[int, np.ndarray, np.ndarray]] = []   # (geom id, local V, F)
        rgb = []
        for g in range(model.ngeom):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
            if name in exclude or model.geom_rgba[g, 3] == 0.0 and model.geom_matid[g] < 0:
                continue
            mv = mf = None
            if model.geom_type[g] == _G.mjGEOM_MESH:
                k = model.geom_dataid[g]
                va, vn = model.mesh_vertadr[k], model.mesh_vertnum[k]
                fa, fn = model.mesh_faceadr[k], model.mesh_facenum[k]
                mv, mf = model.mesh_vert[va:va + vn], model.mesh_face[fa:fa + fn]
            m = geom_mesh(int(model.geom_type[g]), model.geom_size[g], mv, mf)
            if m is None:
                continue
            self._geoms.append((g, *m))
            self.parts.append(name)
            mat = model.geom_matid[g]
            rgb.append(model.mat_rgba[mat, :3] if mat >= 0 else model.geom_rgba[g, :3])
        self._tendons: list[tuple[list[int], float]] = []          # (site ids along the path, radius)
        for k in range(model.ntendon):
            if model.tendon_width[k] <= 0:
                continue
            a, n = model.tendon_adr[k], model.tendon_num[k]
            sites = [int(model.wrap_objid[a + i]) for i in range(n) if model.wrap_type[a + i] == mujoco.mjtWrap.mjWRAP_SITE]
            if len(sites) >= 2:
                self._tendons.append((sites, float(model.tendon_width[k])))
                self.parts.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_TENDON, k) or f"tendon{k}")
                rgb.append(model.tendon_rgba[k, :3])
        self.part_rgb = np.asarray(rgb, float).reshape(-1, 3)
        self._jnt = {}
        for name in ACTIVE_JOINTS + PASSIVE_JOINTS:
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
            self._jnt[name] = int(model.jnt_qposadr[j]) if j >= 0 else None

    @classmethod
    def load(cls, path: str | Path | None = None, exclude: tuple[str, ...] = ()) -> "MachineModel":
        """The machine description at path (MJCF or URDF; default the twin's models/excavator.xml)."""
        if path is None:
            from models import EXCAVATOR_XML
            path = EXCAVATOR_XML
        try:
            model = mujoco.MjModel.from_xml_path(str(path))
        except (ValueError, OSError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
            raise ValueError(f"{path}: cannot read the machine description ({first})") from None
        return cls(model, exclude)

    @property
    def triangles(self) -> int:
        """Triangles of one posed mesh."""
        n = sum(len(f) for _, _, f in self._geoms)
        cap = len(geom_mesh(_G.mjGEOM_CAPSULE, np.array([0.01, 0.1, 0]))[1])
        return n + sum((len(s) - 1) * cap for s, _ in self._tendons)

    def mesh_at(self, data: mujoco.MjData) -> PosedMesh:
        """The machine's triangles at the pose held in `data` (geom and site frames from its last
        forward kinematics): the simulator's MjData in the twin, this model's own after `pose()`."""
        vs, fs, part, n = [], [], [], 0
        for p, (g, v, f) in enumerate(self._geoms):
            vs.append(v @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g])
            fs.append(f + n)
            part.append(np.full(len(f), p))
            n += len(v)
        for k, (sites, r) in enumerate(self._tendons):
            p = len(self._geoms) + k
            for a, b in zip(sites[:-1], sites[1:]):
                v, f = _segment_capsule(np.array(data.site_xpos[a]), np.array(data.site_xpos[b]), r)
                vs.append(v)
                fs.append(f + n)
                part.append(np.full(len(f), p))
                n += len(v)
        if not vs:
            return PosedMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, int), self.parts,
                             self.part_rgb)
        return PosedMesh(np.concatenate(vs), np.concatenate(fs), np.concatenate(part), self.parts, self.part_rgb)

    def pose(self, lk: Linkage, angles: np.ndarray, swing: float) -> mujoco.MjData:
        """This model's MjData at joint angles (3,) rad [boom, arm, bucket] and swing rad, the four-bar closed
        (forward kinematics only)."""
        q = np.asarray(angles, float).reshape(1, 3)
        passive = lk.passive_angles(q)[0]
        values = dict(zip(ACTIVE_JOINTS, [float(swing), *q[0]]))
        values.update(zip(PASSIVE_JOINTS, passive))
        for name, v in values.items():
            adr = self._jnt[name]
            if adr is not None:
                self.data.qpos[adr] = v
        mujoco.mj_kinematics(self.model, self.data)
        return self.data

    def mesh(self, lk: Linkage, angles: np.ndarray, swing: float) -> PosedMesh:
        """The machine's triangles at joint angles (3,) rad and swing rad (the recorded joint states)."""
        return self.mesh_at(self.pose(lk, angles, swing))


def on_machine(points: np.ndarray, origin: np.ndarray, mesh: PosedMesh, margin_m: float,
               along_m: np.ndarray | float | None = None, silhouettes: bool = False) -> np.ndarray:
    """(N,) bool: which of (N,3) world points (m) a camera at origin (3,) m saw on the machine, or within
    margin_m of it. A point is the machine's when its ray meets the machine before reaching the point plus
    along_m (per point, default margin_m: the depth noise lies along the ray, so a machine point measured
    short still counts), or when it lies within margin_m of the machine's surface. silhouettes: also when its
    ray passes within margin_m of the surface within along_m of the point, on either side (at a silhouette the
    ray misses the posed machine by millimetres, and the noise along it carries the point beyond the margin)."""
    p = np.asarray(points, float)
    out = np.zeros(len(p), bool)
    if not len(p) or not len(mesh.faces):
        return out
    ok = np.isfinite(p).all(axis=1)
    lo, hi = mesh.vertices.min(axis=0) - margin_m, mesh.vertices.max(axis=0) + margin_m
    sc = mesh.scene()
    d = p - np.asarray(origin, float)
    r = np.linalg.norm(d, axis=1)
    rays = np.empty((len(p), 6), np.float32)
    rays[:, :3] = origin
    with np.errstate(invalid="ignore", divide="ignore"):
        rays[:, 3:] = d / np.where(r > 0, r, 1.0)[:, None]
    rays[~ok] = 0.0
    t = sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    along = np.broadcast_to(np.asarray(margin_m if along_m is None else along_m, float), r.shape)
    out |= ok & (t <= r + along)
    reach = float(along[ok].max()) if ok.any() and silhouettes else 0.0
    near = np.flatnonzero(ok & ~out & np.all((p >= lo - reach) & (p <= hi + reach), axis=1))
    if len(near) and not reach:
        out[near[_within(sc, p[near], margin_m)]] = True
        return out
    if len(near):
        near = near[_within(sc, p[near], margin_m + reach)]
    if len(near):
        u = rays[near, 3:].astype(float)
        # stations along each ray over +-along, at most margin_m apart, each tested at margin_m: a stretch that
        # passes within sqrt(3) / 2 margin_m of the surface always has a station within margin_m of it
        steps = max(int(np.ceil(2.0 * reach / margin_m)), 0) if margin_m > 0 else 0
        for f in (np.linspace(-1.0, 1.0, steps + 1) if steps else [0.0]):
            left = ~out[near]
            if not left.any():
                break
            k = near[left]
            q = p[k] + (f * along[k])[:, None] * u[left]
            out[k[_within(sc, q, margin_m)]] = True
    return out


def _within(sc, p: np.ndarray, margin_m: float) -> np.ndarray:
    """(N,) bool: which (N,3) points (m) lie within margin_m of the scene's surface, exactly, with most of the
    distances taken once per cube of side margin_m: the distance moves by at most the distance moved, so a cube
    whose mean is farther than margin_m plus its points' spread from the mean (or nearer than margin_m less
    it) decides all its points; only the cubes that straddle the margin query their points one by one."""
    f32 = lambda a: o3d.core.Tensor(np.ascontiguousarray(a, np.float32))  # noqa: E731
    inv, cnt = voxel_keys(p, margin_m)
    c = np.stack([np.bincount(inv, p[:, a]) for a in range(3)], 1) / cnt[:, None]
    spread = np.zeros(len(c))
    np.maximum.at(spread, inv, np.linalg.norm(p - c[inv], axis=1))
    dc = sc.compute_distance(f32(c)).numpy().astype(float)
    inside = (dc + spread <= margin_m)[inv]
    open_ = (np.abs(dc - margin_m) < spread + 1e-6)[inv]  # float32 distances: a micron of slack
    out = inside.copy()
    if open_.any():
        out[open_] = sc.compute_distance(f32(p[open_])).numpy() <= margin_m
    return out
