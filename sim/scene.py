"""What the cameras and the LiDAR see: one ray-casting scene of the world, and its appearance.

The scene is the terrain mesh through the soil's cell centres (Open3D RaycastingScene, ~30 ms to build for
250 x 250 cells), rebuilt only when the soil has changed since the last build, and the bodies: the bucket's
CAD mesh at its true pose with the free surface of its load (sim.bucket_load) and, where the scenario has the
machine in view, the rest of the machine (perception.machine_model: every visible MJCF geom and the three
cylinders, posed from the simulator's MjData). The bodies are a small second scene (~2.5k triangles, ~2 ms
to build) rebuilt only when the bucket or the machine moved or the load changed, never the terrain for it.
A ray takes the nearer of the two hits.

The appearance is each material's procedural texture, fixed per cell on the ground, per bucket-frame position
on the bucket and its load, and per position in each machine part's own frame on the machine (so the pattern
moves with its part: stereo matching sees the machine as a ZED does), Lambert-shaded.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d


def matmul_rows(a: np.ndarray, b: np.ndarray, rows: int = 2048) -> np.ndarray:
    """a @ b for a tall a (P,k) and a small b (k,m) or (k,), in blocks of rows: the same numbers as one
    matmul, but each block below BLAS's threading threshold, so no thread hand-off that stalls on a busy
    machine (a one-shot 230 400 x 3 product could take 1 ms or 90 ms)."""
    out = np.empty((len(a),) + b.shape[1:], np.result_type(a, b))
    for k in range(0, len(a), rows):
        np.matmul(a[k:k + rows], b, out=out[k:k + rows])
    return out


def terrain_mesh(height: np.ndarray, x0: float, y0: float, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh through the cell centres of a height grid: (V,3) vertices, (F,3) faces."""
    ny, nx = height.shape
    X, Y = np.meshgrid(x0 + np.arange(nx) * cell, y0 + np.arange(ny) * cell)
    v = np.stack([X.ravel(), Y.ravel(), height.ravel()], 1)
    idx = np.arange(ny * nx).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def terrain_scene(height: np.ndarray, x0: float, y0: float, cell: float) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene of the terrain mesh."""
    v, f = terrain_mesh(height, x0, y0, cell)
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(f.astype(np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    return scene


def shade(base_rgb: np.ndarray, normals: np.ndarray, sun=(0.3, -0.4, 0.87)) -> np.ndarray:
    """Lambert shading of a base colour under a sun plus sky light."""
    sun = np.asarray(sun) / np.linalg.norm(sun)
    lam = np.clip(np.abs(matmul_rows(normals, sun)), 0.0, 1.0)
    return base_rgb * (0.35 + 0.65 * lam[:, None])


BUCKET_TEXTURE_CONTRAST = 0.35   # worn paint, scratches and caked soil: enough texture for stereo matching
MACHINE_TEXTURE_CONTRAST = 0.25  # painted steel with wear, dust, bolt heads and decals: less than the bucket's
TEXTURE_CELL_M = 0.01            # grain of the bucket's, the load's and the machine's texture, m
MOVED_M = 1e-4                   # the bodies' scene is rebuilt once the bucket has moved more than this, m
MACHINE_REACH_M = 3.0            # the farthest machine vertex from a joint axis (boom foot to bucket tip ~2.6 m)
MOVED_RAD = MOVED_M / MACHINE_REACH_M  # a joint turned by more than this moves some machine vertex > MOVED_M

# what a ray hit (Hits.label)
NOTHING, TERRAIN, BUCKET, LOAD, MACHINE = 0, 1, 2, 3, 4
BODIES = (BUCKET, LOAD, MACHINE)


@dataclass
class Hits:
    """The nearest hit of each of N rays: distance t (in units of the ray direction's length, inf where none),
    (N,3) normal, what was hit (label: NOTHING, TERRAIN, BUCKET, LOAD or MACHINE), and for a machine hit the
    part's index into Scene.machine_parts (-1 elsewhere)."""
    t: np.ndarray
    normals: np.ndarray
    label: np.ndarray
    part: np.ndarray
    ref_point: np.ndarray | None = None   # (M,3) machine hits in the machine's reference pose (their texture)


class Scene:
    """The world as the ray-casting sensors see it; up to date with the soil at each `raycaster()` call, with
    the bucket at each `place_bucket()` call and with the machine at each `place_machine()` call.

    machine: a perception.machine_model.MachineModel of the simulator's MjModel without the bucket geom (the
    bucket and its load come from place_bucket), or None: the machine is not in view (only the bucket is).
    """

    def __init__(self, soil, materials: list, texture_rng: np.random.Generator, bucket=None,
                 bucket_rgb=(0.95, 0.65, 0.05), machine=None):
        self.soil = soil
        self.materials = materials
        self.bucket = bucket
        self.bucket_rgb = np.asarray(bucket_rgb, float)
        self.machine = machine
        self._bucket_key = None       # (R, p, loose volume, material) of the current bucket placement
        self.bucket_version = 0
        self.bucket_pose = None       # (R, p) of the bucket as the scene holds it
        self.bucket_load_m3 = 0.0
        self._bucket_tris = None      # [(label, world V, F)] of the bucket and its load at the placement
        # a fixed 3D texture in the bucket's frame: the pattern moves with the bucket (the machine's parts reuse
        # it, each in its own frame: drawing nothing more keeps every earlier stream's draws as they were)
        self._btex = texture_rng.standard_normal((64, 64, 64))
        self._surface_key, self._surface = None, None  # the load surface in the bucket frame, and its (volume, material)
        # a fixed texture per cell: the ground's pattern stays put while the camera looks again
        self.texture = texture_rng.standard_normal(soil.shape)
        self.mat_rgb = np.array([m.color for m in materials])
        self.mat_contrast = np.array([m.texture_contrast for m in materials])
        self._scene = None
        self._version = -1
        self._base = None  # (ny, nx, 3) unshaded colour of each cell's surface material and texture
        self._machine_qpos = None     # joint positions the machine mesh was posed at
        self._machine_mesh = None     # its PosedMesh
        self._machine_ref = None      # the first posed mesh: each part's vertices in a fixed pose (its texture frame)
        self.machine_version = 0
        self._bodies = None           # (scene, {geometry id: label}, machine geometry id) of the bodies
        self._bodies_key = None       # (bucket_version, machine_version) the bodies' scene was built at
        self.body_builds = 0          # how many times the bodies' scene was built (benchmarks)

    @property
    def machine_parts(self) -> list[str]:
        """The machine's part names (MJCF geom and tendon names), [] without a machine."""
        return [] if self.machine is None else list(self.machine.parts)

    def raycaster(self) -> o3d.t.geometry.RaycastingScene:
        """The ray-casting scene of the current terrain (rebuilt only if the soil changed)."""
        s = self.soil
        if self._scene is None or self._version != s.version:
            self._scene = terrain_scene(s.height(), s.x0, s.y0, s.cell)
            top = s.top_material()
            self._base = self.mat_rgb[top] * (1.0 + self.mat_contrast[top] * self.texture)[..., None]
            self._version = s.version
        return self._scene

    @property
    def terrain_version(self) -> int:
        """The soil edit counter the terrain scene was built at (-1 before the first build)."""
        return self._version

    @property
    def bucket_load_material(self) -> int:
        """Material label of the bucket's load as placed (0 before any placement)."""
        return 0 if self._bucket_key is None else int(self._bucket_key[3])

    @property
    def bodies_version(self) -> tuple[int, int]:
        """(bucket placements, machine placements) that changed the bodies: a view keyed on it is current."""
        return self.bucket_version, self.machine_version

    def place_bucket(self, R: np.ndarray, p: np.ndarray, loose_volume_m3: float, material: int) -> None:
        """Put the bucket (bucket -> world rotation R, origin p, m) with `loose_volume_m3` m^3 of `material`
        in it into the scene; rebuilt only if it moved more than MOVED_M or its load changed."""
        R, p = np.asarray(R, float), np.asarray(p, float)
        key = self._bucket_key
        if key is not None and abs(key[2] - loose_volume_m3) < 1e-9 and key[3] == material and \
                np.abs(key[1] - p).max() < MOVED_M and np.abs(key[0] - R).max() * 0.5 < MOVED_M:
            return
        b = self.bucket
        tris = [(BUCKET, np.asarray(b.mesh.vertices) @ R.T + p, np.asarray(b.mesh.faces))]
        v = 0.0
        surf = self._load_surface(R, loose_volume_m3, material)
        if surf is not None:
            tris.append((LOAD, np.asarray(surf.vertices) @ R.T + p, np.asarray(surf.faces)))
            v = loose_volume_m3
        self._bucket_tris = tris
        self._bucket_key = (R.copy(), p.copy(), loose_volume_m3, material)
        self.bucket_pose = (R.copy(), p.copy())
        self.bucket_load_m3 = v
        self.bucket_version += 1

    def place_machine(self, data) -> None:
        """Pose the machine (without its bucket) from a MuJoCo MjData after its forward kinematics; re-posed
        only when a joint turned by more than MOVED_RAD (no vertex moved more than ~MOVED_M otherwise). A scene
        without a machine ignores it."""
        if self.machine is None:
            return
        q = np.array(data.qpos, float)
        if self._machine_qpos is not None and np.abs(q - self._machine_qpos).max() <= MOVED_RAD:
            return
        mesh = self.machine.mesh_at(data)
        if self._machine_ref is None:
            self._machine_ref = mesh
        self._machine_qpos, self._machine_mesh = q, mesh
        self.machine_version += 1

    def place_bodies(self, world) -> tuple[int, int]:
        """Put the bucket with its load and the machine at the world's current state; the bodies' version."""
        R, p = world.ex.bucket_frame()
        load = world.tool.load
        mat = int(np.argmax(load)) if load.sum() > 0 else 0
        self.place_bucket(R, p, world.tool.loose_volume(), mat)
        self.place_machine(world.ex.data)
        return self.bodies_version

    def _bodies_scene(self):
        """(scene, {geometry id: label}) of the bodies as placed, rebuilt only when they changed; None before
        anything was placed."""
        if self._bucket_tris is None and self._machine_mesh is None:
            return None
        key = self.bodies_version
        if self._bodies is None or self._bodies_key != key:
            sc = o3d.t.geometry.RaycastingScene()
            labels = {}
            for label, v, f in self._bucket_tris or ():
                if len(f):
                    labels[sc.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                            o3d.core.Tensor(np.asarray(f, np.uint32)))] = label
            if self._machine_mesh is not None and len(self._machine_mesh.faces):
                m = self._machine_mesh
                labels[sc.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)),
                                        o3d.core.Tensor(m.faces.astype(np.uint32)))] = MACHINE
            self._bodies, self._bodies_key = (sc, labels), key
            self.body_builds += 1
        return self._bodies

    def _load_surface(self, R: np.ndarray, loose_volume_m3: float, material: int):
        """The load's free surface in the bucket frame. It settles level when the load changes and is then
        carried rigidly: soil at rest within its angle of repose does not reflow as the bucket turns a little
        (so the show's holds see one surface); None when empty or tipped past where a load can rest."""
        from sim.bucket_load import load_surface
        key = (round(loose_volume_m3, 12), material)
        if self._surface_key == key:
            return self._surface
        surf = None
        if loose_volume_m3 > 1e-7:
            try:
                surf = load_surface(self.bucket, min(loose_volume_m3, self.bucket.heaped_m3),
                                    self.materials[material].repose_deg, R)
            except ValueError:  # tipped past where a load can rest: it is pouring out, no surface to show
                surf = None
            if surf is not None and not len(surf.faces):
                surf = None
        self._surface_key, self._surface = key, surf
        return surf

    def hit(self, rays: np.ndarray, with_bodies: bool = False) -> Hits:
        """The nearest hit of each of (N,6) float32 rays (origin, direction; m) on the terrain and, with_bodies,
        on the bucket, its load and the machine as last placed."""
        hit = self.raycaster().cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        normals = hit["primitive_normals"].numpy()
        label = np.where(np.isfinite(t), TERRAIN, NOTHING).astype(np.int8)
        part = np.full(len(t), -1, np.int32)
        ref = None
        bodies = self._bodies_scene() if with_bodies else None
        if bodies is not None:
            sc, labels = bodies
            bh = sc.cast_rays(o3d.core.Tensor(rays))
            tb = bh["t_hit"].numpy()
            nearer = tb < t
            if nearer.any():
                t = np.where(nearer, tb, t)
                normals = np.where(nearer[:, None], bh["primitive_normals"].numpy(), normals)
                gid = bh["geometry_ids"].numpy()
                lut = np.full(max(labels) + 2, NOTHING, np.int8)
                for g, lab in labels.items():
                    lut[g] = lab
                label = np.where(nearer, lut[np.minimum(gid, len(lut) - 1)], label)
                on_m = np.flatnonzero(label == MACHINE)
                if len(on_m):
                    prim = bh["primitive_ids"].numpy()[on_m]
                    uv = bh["primitive_uvs"].numpy()[on_m]
                    part[on_m] = self._machine_mesh.face_part[prim]
                    # the hit in the reference pose: each part moves rigidly, so the same barycentric point on
                    # the same triangle there is the hit in the part's own frame, whatever its pose now
                    tri = self._machine_ref.vertices[self._machine_ref.faces[prim]]
                    ref = ((1.0 - uv[:, :1] - uv[:, 1:]) * tri[:, 0] + uv[:, :1] * tri[:, 1] + uv[:, 1:] * tri[:, 2])
        return Hits(t, normals, label, part, ref)

    def cast_labels(self, rays: np.ndarray, with_bodies: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As cast(), and per ray what it hit (NOTHING, TERRAIN, BUCKET, LOAD, MACHINE)."""
        h = self.hit(rays, with_bodies)
        return h.t, self.appearance(rays, h), h.label

    def cast(self, rays: np.ndarray, with_bucket: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Cast (N,6) float32 rays (origin, direction): per ray the hit distance (inf where none, in units of
        the direction's length) and the (N,3) RGB 0..1 of what it hit (shaded). with_bucket: the bodies too
        (the bucket, its load and, where the scene holds it, the machine)."""
        t, rgb, _ = self.cast_labels(rays, with_bucket)
        return t, rgb

    def appearance(self, rays: np.ndarray, h: Hits) -> np.ndarray:
        """(N,3) RGB 0..1 (shaded) of each ray's hit, black where nothing was hit."""
        t = h.t
        ok = np.isfinite(t)
        rgb = np.zeros((len(t), 3))
        pts = rays[ok, :3] + rays[ok, 3:] * t[ok, None]
        lab = h.label[ok]
        ground = h.label == TERRAIN
        rgb[ground] = self.colour(pts[lab == TERRAIN], h.normals[ground])
        for label, base, contrast in ((BUCKET, self.bucket_rgb, BUCKET_TEXTURE_CONTRAST), (LOAD, None, None)):
            mask = h.label == label
            if not mask.any():
                continue
            R, p = self.bucket_pose
            tex = self._grain((pts[lab == label] - p) @ R)
            if base is None:
                m = self.materials[self.bucket_load_material]
                base, contrast = np.asarray(m.color, float), m.texture_contrast
            rgb[mask] = shade(base[None, :] * (1.0 + contrast * tex)[:, None], h.normals[mask])
        mask = h.label == MACHINE
        if mask.any():
            base = self._machine_mesh.part_rgb[h.part[mask]]
            tex = self._grain(h.ref_point)
            rgb[mask] = shade(base * (1.0 + MACHINE_TEXTURE_CONTRAST * tex)[:, None], h.normals[mask])
        return rgb

    def _grain(self, p: np.ndarray) -> np.ndarray:
        """The fixed 3D texture at (P,3) body-frame points, m: one value each, ~N(0, 1)."""
        idx = np.floor(p / TEXTURE_CELL_M).astype(int) % self._btex.shape[0]
        return self._btex[idx[:, 0], idx[:, 1], idx[:, 2]]

    def colour(self, pts: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """(P,3) RGB in 0..1 of world points on the ground with their normals."""
        s = self.soil
        j, i, _ = s.cell_index(pts[:, :2])
        j, i = np.clip(j, 0, s.shape[0] - 1), np.clip(i, 0, s.shape[1] - 1)
        return shade(self._base[j, i], normals)
