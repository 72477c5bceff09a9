"""Ground truth, tallied in one place from what the world reports each tick and what the script marks.

Never written into the recording: truth.json, truth_terrain.npz and truth_trajectory.npz go beside it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from perception.contract import CYLINDERS
# the truth reads the force index as the pipeline does: the same phases and window, one definition
from perception.force_index import CONTACT_GUARD_S, CONTACT_PHASES, CONTACT_WINDOW_S, contact_window_mean
from perception.volume import polygon_mask
from sim.hydraulics import net_force
from sim.recording import BucketShowNote, CameraPoseNote, PressureMsg
from sim.sensors.base import Schedule
from sim.terrain import cell_centres
from sim.world import StepReport, World

BUCKET = CYLINDERS.index("bucket")


@dataclass
class DigTruth:
    index: int
    bank_volume_cut_m3: float = 0.0
    cut_mass_kg: np.ndarray | None = None
    loose_volume_carried_m3: float = 0.0
    carried_mass_kg: float = 0.0
    spilled_mass_kg: np.ndarray | None = None   # overflow pushed out of the full bucket, per material
    spilled_bank_m3: float = 0.0
    contact_point: list = field(default_factory=lambda: [0.0, 0.0, math.inf])
    contact_depth_m: float = 0.0
    contact_time_s: float = math.nan          # when the tip was at the contact point (the lowest of CONTACT_PHASES)
    force_index_truth_n: float = math.nan     # true bucket-cylinder net force (the physics) at contact_time_s
    drag_forces_n: list = field(default_factory=list)  # true bucket-cylinder net force at each drag tick
    contact_forces: list = field(default_factory=list)  # (t s, true net force N) at each contact-phase tick
    peak_bucket_force_n: float = 0.0
    peak_bucket_net_force_measured_n: float = 0.0
    ground_volume_truth_m3: float = 0.0
    material: str = ""
    cut_by_phase_m3: dict = field(default_factory=dict)  # bank volume cut in each phase of the cycle
    t_start: float = 0.0
    t_end: float = 0.0
    loose_volume_shown_m3: float | None = None  # in the bucket at the bucket camera's first frame
    show: list = field(default_factory=list)    # per bucket-camera frame: t, true bucket pose, loose volume


def _finite_or_none(x: float) -> float | None:
    """x, or None where it is NaN (truth.json stays strict JSON)."""
    return None if math.isnan(x) else float(x)


def _window_mean(samples: list, t_c: float) -> float | None:
    """The force index's reading (N) of (t, F) samples at the contact time t_c (s), as the pipeline reads it
    (perception.force_index.contact_window_mean); where its window holds no sample (a contact right at a contact
    phase's start), the force at t_c; None without any sample."""
    if math.isnan(t_c) or not samples:
        return None
    a = np.asarray(samples)
    mean = contact_window_mean(a[:, 0], a[:, 1], t_c, CONTACT_WINDOW_S, CONTACT_GUARD_S)
    return float(np.interp(t_c, a[:, 0], a[:, 1])) if mean is None else mean


class TruthRecorder:
    """Per-dig truth, the true terrain after each dig, the true trajectory and the cameras' true poses."""

    def __init__(self, world: World, region: list, rate_hz: float):
        self.world = world
        self.region = region
        X, Y = cell_centres(world.sc.terrain)
        self.region_mask = polygon_mask(X, Y, region)
        soil = world.soil
        self.initial_mass = soil.total_mass()
        self.h0 = soil.height()
        self.heights, self.mats = [self.h0], [soil.top_material()]
        self.digs: list[DigTruth] = []
        self.current: DigTruth | None = None
        self.phase = ""
        self.camera_poses: list[dict] = []
        self.traj: list[np.ndarray] = []
        self.clock = Schedule(rate_hz)
        m = world.machine.cylinders["bucket"]
        self.bucket_areas = (m.head_area, m.rod_area)
        self._pressure: dict[str, float] = {}
        self.cut_before_digs_m3 = 0.0

    # --- marks from the script --------------------------------------------------------------------
    def begin_dig(self, index: int) -> None:
        self.current = DigTruth(index=index, t_start=self.world.t)
        self.digs.append(self.current)

    def begin_phase(self, name: str) -> None:
        """A phase of the current dig starts (its cuts and forces count); "" for ticks outside any dig."""
        self.phase = name

    def after_lift(self) -> None:
        """The bucket is out of the ground: what it carries now is the dig's load."""
        w, tr = self.world, self.current
        tr.loose_volume_carried_m3 = w.tool.loose_volume()
        tr.carried_mass_kg = w.load_kg()
        # the overflow in bank measure: what the full bucket pushed back onto the ground, never negative
        if tr.spilled_mass_kg is not None:
            tr.spilled_bank_m3 = float((tr.spilled_mass_kg / w.soil.rho_bank).sum())

    def end_dig(self) -> None:
        """The dig's soil has settled: its ground volume, contact depth and material."""
        w, tr, soil = self.world, self.current, self.world.soil
        h = soil.height()
        tr.ground_volume_truth_m3 = float(((self.h0 - h) * self.region_mask).sum() * soil.cell_area)
        cp = np.asarray(tr.contact_point)
        ref = w.tool.ground_ref_at(cp[:2])[0]
        tr.contact_depth_m = float(ref - cp[2]) if np.isfinite(ref) else 0.0
        tr.material = w.materials[int(np.argmax(tr.cut_mass_kg))].name if tr.cut_mass_kg is not None else ""
        # overflow after the lift counts too (the full bucket grazing a trench wall on its swing spills what it
        # cuts), so that spilled_bank_m3 stays the bank measure of spilled_mass_kg
        if tr.spilled_mass_kg is not None:
            tr.spilled_bank_m3 = float((tr.spilled_mass_kg / soil.rho_bank).sum())
        tr.t_end = w.t
        self.heights.append(h)
        self.mats.append(soil.top_material())

    # --- what the world and the sensors report ------------------------------------------------------
    def on_step(self, rep: StepReport) -> None:
        w, tr = self.world, self.current
        if rep.cut is not None and tr is None:
            self.cut_before_digs_m3 += rep.cut.bank_volume
        if tr is not None:
            if rep.cut is not None:  # whatever cuts soil counts, in whichever phase it happens
                tr.bank_volume_cut_m3 += rep.cut.bank_volume
                tr.cut_by_phase_m3[self.phase] = tr.cut_by_phase_m3.get(self.phase, 0.0) + rep.cut.bank_volume
                tr.cut_mass_kg = rep.cut.cut_mass if tr.cut_mass_kg is None else tr.cut_mass_kg + rep.cut.cut_mass
                sp = rep.cut.spilled_mass
                tr.spilled_mass_kg = sp if tr.spilled_mass_kg is None else tr.spilled_mass_kg + sp
            if self.phase in CONTACT_PHASES:
                tip = w.ex.tip()
                f_true = float(w.ex.cylinder_forces()[BUCKET])  # what the noise-free pressures give by eq. 14
                if tip[2] < tr.contact_point[2]:
                    tr.contact_point = tip.tolist()
                    tr.contact_time_s = rep.t
                    tr.force_index_truth_n = f_true
                tr.contact_forces.append((rep.t, f_true))
                if self.phase == "drag":
                    tr.drag_forces_n.append(f_true)
                tr.peak_bucket_force_n = max(tr.peak_bucket_force_n, f_true)
        if self.clock.due(rep.t):
            ex = w.ex
            self.traj.append(np.concatenate([[rep.t, ex.swing()], ex.joint_angles(), ex.tip(), w.strokes()]))

    def on_messages(self, msgs: list) -> None:
        for m in msgs:
            if isinstance(m, BucketShowNote):
                tr = self.digs[m.index] if m.index < len(self.digs) else None
                if tr is not None:
                    if not tr.show:  # the loose volume the bucket camera saw, at its first frame
                        tr.loose_volume_shown_m3 = m.loose_volume_m3
                    tr.show.append({"t": m.t, "rotation": m.rotation, "position": m.position,
                                    "loose_volume_m3": m.loose_volume_m3})
            elif isinstance(m, CameraPoseNote):
                pose = {"kind": m.kind, "index": m.index, "t": m.t, "rotation": m.rotation, "position": m.position}
                if m.machine_pixels is not None:  # rays of the burst's view whose nearest hit is the machine or bucket
                    pose["machine_pixels"] = m.machine_pixels
                self.camera_poses.append(pose)
            elif isinstance(m, PressureMsg) and m.cylinder == "bucket":
                self._pressure[m.chamber] = m.pa
                if m.chamber == "rod" and self.current is not None and self.phase in CONTACT_PHASES:
                    f = float(net_force(self._pressure["head"], m.pa, *self.bucket_areas))
                    tr = self.current
                    tr.peak_bucket_net_force_measured_n = max(tr.peak_bucket_net_force_measured_n, f)

    # --- files --------------------------------------------------------------------------------------
    def truth_json(self) -> dict:
        w, soil, sc = self.world, self.world.soil, self.world.sc
        digs, acc_bank = [], 0.0
        for tr in self.digs:
            acc_bank += tr.bank_volume_cut_m3
            digs.append({
                "index": tr.index, "material": tr.material,
                "bank_volume_cut_m3": tr.bank_volume_cut_m3, "bank_volume_truth_m3": acc_bank,
                # the load as the bucket camera saw it, where there was a show; else as the lift ended
                "bucket_volume_truth_m3": (tr.loose_volume_carried_m3 if tr.loose_volume_shown_m3 is None
                                           else tr.loose_volume_shown_m3),
                "bucket_volume_after_lift_m3": tr.loose_volume_carried_m3, "bucket_mass_kg": tr.carried_mass_kg,
                "bucket_show": tr.show,
                "spilled_bank_m3": tr.spilled_bank_m3, "bank_volume_cut_by_phase_m3": tr.cut_by_phase_m3,
                "cut_mass_kg": 0.0 if tr.cut_mass_kg is None else float(tr.cut_mass_kg.sum()),
                "spilled_mass_kg": 0.0 if tr.spilled_mass_kg is None else float(tr.spilled_mass_kg.sum()),
                "ground_volume_truth_m3": tr.ground_volume_truth_m3,
                "contact_point": tr.contact_point, "contact_depth_m": tr.contact_depth_m,
                # None (JSON null) for a dig that never reached a contact phase
                "contact_time_s": _finite_or_none(tr.contact_time_s),
                # the true force's Hann-weighted mean over the window before the contact time, as the pipeline
                # takes it from
                # the pressures: one tick's force swings by kN where the blade chatters against the soil
                "force_index_truth_n": _window_mean(tr.contact_forces, tr.contact_time_s),
                "force_index_truth_instant_n": _finite_or_none(tr.force_index_truth_n),
                "force_drag_median_truth_n": float(np.median(tr.drag_forces_n)) if tr.drag_forces_n else None,
                "peak_bucket_force_n": tr.peak_bucket_force_n,
                "peak_bucket_net_force_measured_n": tr.peak_bucket_net_force_measured_n,
                "t_start_s": tr.t_start, "t_end_s": tr.t_end,
            })
        return {
            "scenario": sc.name, "seed": sc.seed, "dig_region": self.region,
            "bucket": {"struck_capacity_m3": w.bucket.struck_m3, "heaped_capacity_m3": w.bucket.heaped_m3},
            "digs": digs, "bank_volume_cut_before_digs_m3": self.cut_before_digs_m3,
            "camera_poses": self.camera_poses,
            "segments": [{"name": f"segment_{k}", "material": s.material, "x": s.x, "y": s.y}
                         for k, s in enumerate(sc.terrain.segments)],
            "materials": [m.name for m in w.materials],
            "mass_kg": {"initial": self.initial_mass, "ground": soil.total_mass(), "bucket": w.load_kg()},
            "duration_s": w.t,
        }

    def terrain_arrays(self) -> dict[str, np.ndarray]:
        soil = self.world.soil
        return {"x0": soil.x0, "y0": soil.y0, "cell": soil.cell, "height": np.stack(self.heights),
                "material": np.stack(self.mats), "material_names": np.array([m.name for m in self.world.materials])}

    def trajectory_arrays(self) -> dict[str, np.ndarray]:
        traj = np.asarray(self.traj)
        return {"t": traj[:, 0], "swing": traj[:, 1], "angles": traj[:, 2:5], "tip_world": traj[:, 5:8],
                "strokes": traj[:, 8:11]}
