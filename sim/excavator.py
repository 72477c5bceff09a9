"""The MuJoCo excavator: model with the scenario's terrain, named handles, pose setting, bucket geometry.

Everything geometric is read from the compiled model (sites, tendons, mesh) or models/machine.yaml.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

from models import EXCAVATOR_XML
from perception.contract import CYLINDERS

HINGES = CYLINDERS  # the MJCF names each hinge joint after the cylinder that drives it


# The links' ground contacts see the soil through a height field of about this sample spacing: MuJoCo's
# hfield narrow phase runs per covered sample, and at the soil's 2 cm a buried arm capsule cost 86 % of a
# step. The bucket never collides (sim.tool carves the soil on the full grid), so only the boom and the arm,
# whose contacts are a penalty, not a measurement, see the coarser surface.
COLLISION_CELL_M = 0.06


def collision_stride(cell: float) -> int:
    """Soil cells per height-field sample for a soil of `cell` m (1: the soil's own grid)."""
    return max(1, round(COLLISION_CELL_M / cell))


def coarse_count(n: int, stride: int) -> int:
    """Height-field samples along an axis of n soil cells, one every `stride` cells, covering all of them."""
    return -(-(n - 1) // stride) + 1


def build_model(nx: int, ny: int, x0: float, y0: float, cell: float, z0: float, dz: float,
                stride: int = 1) -> mujoco.MjModel:
    """Compile the excavator with a height field sampled every `stride` soil cells from the first cell centre
    at (x0, y0), covering an (ny, nx) soil of `cell` m (sim.soil.Soil.attach_hfield fills it)."""
    spec = mujoco.MjSpec.from_file(str(EXCAVATOR_XML))
    nr, nc = coarse_count(ny, stride), coarse_count(nx, stride)
    rx, ry = (nc - 1) * stride * cell / 2.0, (nr - 1) * stride * cell / 2.0
    hf = spec.add_hfield(name="terrain")
    hf.nrow, hf.ncol, hf.size = nr, nc, [rx, ry, dz, 0.5]
    hf.userdata = np.zeros(nr * nc, dtype=np.float32)
    spec.add_material(name="soil", rgba=[0.55, 0.47, 0.36, 1.0])
    g = spec.worldbody.add_geom(name="terrain", type=mujoco.mjtGeom.mjGEOM_HFIELD, pos=[x0 + rx, y0 + ry, z0])
    g.hfieldname, g.contype, g.conaffinity, g.material = "terrain", 1, 1, "soil"
    return spec.compile()


class Excavator:
    """Named access to one model/data pair."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData | None = None):
        self.model = model
        self.data = data if data is not None else mujoco.MjData(model)
        m = model
        self.qadr = {n: int(m.jnt_qposadr[m.joint(n).id]) for n in ("swing", *HINGES, "side_link", "bucket_link")}
        self.dadr = {n: int(m.jnt_dofadr[m.joint(n).id]) for n in ("swing", *HINGES)}
        self.tendon = {c: m.tendon(f"{c}_cyl").id for c in CYLINDERS}
        self.act = {n: m.actuator(f"{n}_cyl" if n != "swing" else n).id for n in ("swing", *CYLINDERS)}
        self.site = {n: m.site(n).id for n in ("arm_N", "bucket_Q", "bucket_T", "bucket_D")}
        self.body = {n: m.body(n).id for n in ("boom", "arm", "bucket", "house")}
        self.hfield_id = m.hfield("terrain").id
        self.terrain_geom = m.geom("terrain").id
        side = m.site("side_link_M").pos
        link = m.site("bucket_link_Q").pos
        self._nm, self._mq = float(np.linalg.norm(side)), float(np.linalg.norm(link))
        if data is None:
            # qpos0 leaves the bucket four-bar open and the joints outside their ranges: stepping from it
            # tears the light links together (MuJoCo: "Nan, Inf or huge value in QACC at DOF 4" at 7 ms)
            self.set_pose(0.0, self.mid_angles())

    def mid_angles(self) -> np.ndarray:
        """[boom, arm, bucket] at the middle of their ranges, rad: an assembled pose to start from."""
        m = self.model
        return np.array([float(np.mean(m.jnt_range[m.joint(n).id])) for n in HINGES])

    # --- pose ---------------------------------------------------------------------------------------
    def set_pose(self, swing: float, angles: np.ndarray) -> None:
        """Set swing and [boom, arm, bucket] angles (rad) and close the bucket four-bar geometrically."""
        d = self.data
        d.qpos[:] = 0.0
        d.qvel[:] = 0.0
        d.qpos[self.qadr["swing"]] = swing
        for n, a in zip(HINGES, angles):
            d.qpos[self.qadr[n]] = a
        mujoco.mj_kinematics(self.model, d)
        # N and Q in the arm frame (x-z plane): intersect circles |MN| = NM, |MQ| = MQ
        R, p = d.xmat[self.body["arm"]].reshape(3, 3), d.xpos[self.body["arm"]]
        n = R.T @ (d.site_xpos[self.site["arm_N"]] - p)
        q = R.T @ (d.site_xpos[self.site["bucket_Q"]] - p)
        n2, q2 = n[[0, 2]], q[[0, 2]]
        v = q2 - n2
        L = float(np.linalg.norm(v))
        a = (self._nm ** 2 - self._mq ** 2 + L ** 2) / (2 * L)
        h2 = self._nm ** 2 - a * a
        if h2 < 0:
            raise ValueError("bucket four-bar cannot be assembled at this bucket angle")
        u = v / L
        perp = np.array([-u[1], u[0]])  # CCW of N->Q: the cylinder side
        m2 = n2 + a * u + math.sqrt(h2) * perp
        side = math.atan2(m2[1] - n2[1], m2[0] - n2[0])
        link = math.atan2(q2[1] - m2[1], q2[0] - m2[0]) - side
        d.qpos[self.qadr["side_link"]] = side
        d.qpos[self.qadr["bucket_link"]] = link
        mujoco.mj_forward(self.model, d)

    def joint_angles(self) -> np.ndarray:
        """True [boom, arm, bucket] joint angles, rad."""
        return np.array([self.data.qpos[self.qadr[n]] for n in HINGES])

    def swing(self) -> float:
        return float(self.data.qpos[self.qadr["swing"]])

    def cylinder_lengths(self) -> np.ndarray:
        """Pin-to-pin lengths of [boom, arm, bucket] cylinders from the physics, m."""
        return np.array([self.data.ten_length[self.tendon[c]] for c in CYLINDERS])

    def cylinder_forces(self) -> np.ndarray:
        """Actuator forces along [boom, arm, bucket] cylinders, N (positive extends)."""
        return np.array([self.data.actuator_force[self.act[c]] for c in CYLINDERS])

    def tip(self) -> np.ndarray:
        """World position of the bucket tip T, m."""
        return self.data.site_xpos[self.site["bucket_T"]].copy()

    def tip_velocity(self) -> np.ndarray:
        """World linear velocity of the bucket tip T, m/s."""
        v = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.site["bucket_T"], v, 0)
        return v[3:].copy()

    def bucket_rgb(self) -> tuple[float, float, float]:
        """The bucket geom's colour in the MJCF (its material's rgb, 0..1)."""
        m = self.model
        g = [g for g in range(m.ngeom) if m.geom_bodyid[g] == self.body["bucket"] and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH][0]
        mat = m.geom_matid[g]
        return tuple(float(x) for x in (m.mat_rgba[mat, :3] if mat >= 0 else m.geom_rgba[g, :3]))

    def bucket_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """Rotation and origin of the bucket body in world."""
        b = self.body["bucket"]
        return self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy()

