"""The steppable world: MuJoCo excavator, height-field soil, hydraulic servos and the bucket as a soil tool.

`World.reset(seed)`, `step(command)` at the control rate, `snapshot()` / `restore()`. Sensors, the dig
script, truth and outputs live elsewhere and use only this API.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from perception.bucket import Bucket
from perception.contract import CYLINDERS
from perception.kinematics import Linkage
from perception.machine import Machine
from sim.errors import InstabilityError
from sim.excavator import Excavator, build_model, collision_stride
from sim.hydraulics import StrokeServo
from sim.scenario import Scenario
from sim.soil import Soil, load_materials
from sim.terrain import HFIELD_BELOW, HFIELD_RANGE, build_soil, grid_shape
from sim.tool import BucketTool, CutReport

CTRL_DT = 0.01          # s, control, soil and sensor tick
SUBSTEPS = 10           # physics steps per tick (1 ms each)
# m: the blade this near the soil takes its wrench every substep (a tick's travel and a 0.02 m cell's look-ahead,
# with room; BucketTool.near_soil widens it for coarser cells)
NEAR_SOIL_M = 0.05
CULL_MARGIN = 0.1        # m a link may move within one control period, kept clear before culling its contacts
SETTLE_STEPS = 50       # ticks that settle the loop constraint and the servos under gravity after a reset
STREAMS = ("terrain", "proprio", "stereo", "texture", "bucket_cam", "lidar")  # append only: earlier streams keep their seeds


def seed_streams(seed: int) -> dict[str, np.random.SeedSequence]:
    """Independent seed sequences of one scenario seed, one per consumer of random draws."""
    return dict(zip(STREAMS, np.random.SeedSequence(seed).spawn(len(STREAMS))))


def _keep_warning(msg: str) -> None:
    # MuJoCo's default handler appends to MUJOCO_LOG.TXT in the working directory; the World raises instead
    _last_warning[:] = [msg]


_last_warning: list[str] = []  # only the latest: the World that diverged reads it at once
mujoco.set_mju_user_warning(_keep_warning)


@dataclass
class Command:
    """Targets for one control period: LVDT strokes [boom, arm, bucket] (m) and swing angle (rad)."""
    strokes: np.ndarray
    swing: float


@dataclass
class StepReport:
    """What one tick did: time after it (s), the soil cut (or None), kg poured out of the bucket."""
    t: float
    cut: CutReport | None
    released_kg: float


class World:
    """The excavator, its soil and its hydraulics, stepped together at the control rate."""

    def __init__(self, sc: Scenario, machine: Machine | None = None, bucket: Bucket | None = None,
                 soil_acts: bool = True):
        self.sc = sc
        self.soil_acts = soil_acts  # False: the bucket neither carves nor feels the soil (physics benchmarks)
        self.machine = machine or Machine.load()
        self.bucket = bucket or Bucket.load(self.machine)
        self.lk = Linkage.from_machine(self.machine)
        self.materials = load_materials(overrides=sc.materials)
        t = sc.terrain
        ny, nx = grid_shape(t)
        self.hfield_z0 = t.ground_z - HFIELD_BELOW
        self.hfield_stride = collision_stride(t.cell)
        self.model = build_model(nx, ny, t.x0, t.y0, t.cell, self.hfield_z0, HFIELD_RANGE, self.hfield_stride)
        self.ex = Excavator(self.model)
        self.servo = StrokeServo(self.machine.cylinders, self.machine.hydraulics.swing_speed_max)
        self.v_limit = np.minimum(self.servo.v_out, self.servo.v_in)
        self.l0 = self.lk.l0
        self._colliders = [(g, int(self.model.geom_contype[g])) for g in range(self.model.ngeom)
                           if self.model.geom_contype[g] and self.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        self.soil: Soil | None = None
        self.tool: BucketTool | None = None
        self.t = 0.0
        self.physics_wall = 0.0

    # --- reset ------------------------------------------------------------------------------------
    def build_ground(self, seed: int) -> None:
        """The scenario's initial soil for this seed, mirrored into the hfield; the bucket empty."""
        rng = np.random.default_rng(seed_streams(seed)["terrain"])
        self.soil = build_soil(self.sc.terrain, self.sc.piles, self.materials, rng)
        self.soil.attach_hfield(self.model, self.ex.hfield_id, self.hfield_z0, self.hfield_stride)
        self.tool = BucketTool(self.bucket, self.soil, self.materials)
        self.t = 0.0

    def reset(self, seed: int | None = None, home=None) -> None:
        """New ground from the seed (default: the scenario's), machine at `home` (swing, angles), settled."""
        self.build_ground(self.sc.seed if seed is None else seed)
        self.place(home)

    def place(self, home=None) -> None:
        """Machine at `home` (swing, angles; default: mid-range) on the current ground, at rest, settled."""
        mujoco.mj_resetData(self.model, self.ex.data)
        swing, q = home if home is not None else (0.0, self.ex.mid_angles())
        self.ex.set_pose(swing, q)
        s = self.strokes()
        self.servo.reset(s, self.ex.swing())
        self._apply_ctrl(s, self.ex.swing())
        for _ in range(SETTLE_STEPS):
            self._step_physics()

    # --- state ------------------------------------------------------------------------------------
    def strokes(self) -> np.ndarray:
        """True cylinder strokes [boom, arm, bucket] from the physics, m."""
        return self.ex.cylinder_lengths() - self.l0

    def load_kg(self) -> float:
        """Mass of the bucket's contents, kg."""
        return float(self.tool.load.sum())

    # --- stepping ---------------------------------------------------------------------------------
    def step(self, cmd: Command) -> StepReport:
        """One control period: servo references towards the command, physics, then the soil's answer."""
        s_ref, sw_ref = self.servo.update(cmd.strokes, cmd.swing, CTRL_DT)
        self._apply_ctrl(s_ref, sw_ref)
        ex, d = self.ex, self.ex.data
        b = ex.body["bucket"]

        def apply() -> None:
            R, p = ex.bucket_frame()
            force, torque = self.tool.wrench(R, p, d.xipos[b], ex.tip(), ex.tip_velocity(), self.soil_acts)
            d.xfrc_applied[b, :3] = force
            d.xfrc_applied[b, 3:] = torque
        # Near the soil the wrench follows the bucket through the 1 ms substeps: held for a whole 10 ms tick, the
        # resistance (its value, direction and the edge-leads test from the tip's motion at the tick) was an
        # explicit coupling that kept a far-reach drag vibrating, its force alternating by kN from tick to tick.
        near = self.soil_acts and self._bucket_near_soil()
        if not near:  # else each substep sets it
            apply()
        self._step_physics(apply if near else None)
        self.t += CTRL_DT
        R, p = ex.bucket_frame()
        cut = self.tool.carve(R, p) if self.soil_acts else None
        return StepReport(self.t, cut, self.tool.pour(R, p, CTRL_DT))

    def empty_bucket(self) -> float:
        """Shake out whatever still clings to the bucket; returns kg released."""
        R, p = self.ex.bucket_frame()
        return self.tool.release(self.load_kg(), R, p)

    def settle_soil(self, rows: np.ndarray, cols: np.ndarray, margin: int) -> None:
        """Let loose material around cells (rows, cols), grown by margin cells, slump to its angle of repose."""
        self.soil.settle(*self.soil.window(rows, cols, margin))

    def _apply_ctrl(self, strokes: np.ndarray, swing: float) -> None:
        d = self.ex.data
        d.ctrl[self.ex.act["swing"]] = swing
        for k, c in enumerate(CYLINDERS):
            d.ctrl[self.ex.act[c]] = self.l0[k] + strokes[k]

    def _cull_ground_contacts(self) -> None:
        """Switch off a link's ground collision while it is entirely above the soil beneath it.

        Exact (no contact is possible there) and it matters: the hfield narrow phase costs per covered
        cell, and would otherwise run for the boom on every step, or wherever a dump pile stands.
        """
        d, m, s = self.ex.data, self.model, self.soil
        ny, nx = s.shape
        for g, on in self._colliders:
            r, half = m.geom_size[g, 0], m.geom_size[g, 1]
            x, y, z = d.geom_xpos[g]
            ax = d.geom_xmat[g]  # row-major: the capsule's axis is the third column
            lowest = z - abs(ax[8]) * half - r
            if lowest >= s.top + CULL_MARGIN:
                m.geom_contype[g] = 0
                continue
            # the ground under the link's footprint, grown by what it can move in one control period
            ex, ey = abs(ax[2]) * half + r + CULL_MARGIN, abs(ax[5]) * half + r + CULL_MARGIN
            i0 = min(max(math.floor((x - ex - s.x0) / s.cell), 0), nx)
            i1 = min(max(math.ceil((x + ex - s.x0) / s.cell) + 1, 0), nx)
            j0 = min(max(math.floor((y - ey - s.y0) / s.cell), 0), ny)
            j1 = min(max(math.ceil((y + ey - s.y0) / s.cell) + 1, 0), ny)
            below = i0 < i1 and j0 < j1 and lowest < s.height(slice(j0, j1), slice(i0, i1)).max() + CULL_MARGIN
            m.geom_contype[g] = on if below else 0

    def _bucket_near_soil(self) -> bool:
        """Whether the blade may meet soil within the tick (BucketTool.near_soil, NEAR_SOIL_M): then the resistance
        must follow it through the substeps."""
        return self.tool.near_soil(self.ex.data.site_xpos[self.ex.site["bucket_T"]], NEAR_SOIL_M)

    def _step_physics(self, before_substep=None) -> None:
        """One tick of physics: SUBSTEPS steps; before_substep(), if given, sets the applied forces before each
        with the kinematics of that substep's state."""
        self._cull_ground_contacts()
        t0 = time.perf_counter()
        d = self.ex.data
        if before_substep is None:
            mujoco.mj_step(self.model, d, nstep=SUBSTEPS)
        else:
            for _ in range(SUBSTEPS):
                mujoco.mj_step1(self.model, d)
                before_substep()
                mujoco.mj_step2(self.model, d)
        self.physics_wall += time.perf_counter() - t0
        bad = d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number + d.warning[mujoco.mjtWarning.mjWARN_BADQVEL].number
        if bad:  # MuJoCo has already reset the state to qpos0: going on would simulate nonsense
            msg = _last_warning[0] if _last_warning else "bad accelerations"
            raise InstabilityError(f"t={self.t:.2f} s: the physics diverged ({msg.split('.')[0]})")

    # --- snapshot ---------------------------------------------------------------------------------
    def snapshot(self) -> dict:
        """Everything that evolves: MuJoCo integration state, servo references, soil, bucket contents."""
        m, d = self.model, self.ex.data
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state, spec)
        return {"mujoco": state, "t": self.t, "servo": (self.servo.ref.copy(), self.servo.swing_ref),
                "soil": self.soil.state(), "load": self.tool.load.copy(), "pour_rate": self.tool.pour_rate,
                "releases": self.tool.releases,
                "ground_ref": (self.tool.ref_height.copy(), self.tool.ref_mat.copy(), self.tool.ref_loose.copy())}

    def restore(self, snap: dict) -> None:
        """Return to a snapshot taken from this world."""
        m, d = self.model, self.ex.data
        mujoco.mj_setState(m, d, snap["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        self.t = snap["t"]
        self.servo.ref, self.servo.swing_ref = snap["servo"][0].copy(), snap["servo"][1]
        self.soil.set_state(snap["soil"])
        self.tool.load = snap["load"].copy()
        self.tool.pour_rate = snap["pour_rate"]
        self.tool.releases = snap["releases"]
        h, mat, loose = snap["ground_ref"]
        self.tool.ref_height, self.tool.ref_mat, self.tool.ref_loose = h.copy(), mat.copy(), loose.copy()

