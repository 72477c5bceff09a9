"""One simulation: scenario -> physics + soil + hydraulics + sensors -> recording.mcap and truth files."""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np
from tqdm import tqdm

from perception.kinematics import Linkage
from perception.contract import CYLINDERS
from perception.machine import Machine
from perception.volume import polygon_mask
from sim import dig as plan
from sim.frames import optical_frame, quat_from_matrix, quat_hinge, quat_z, rpy_matrix
from sim.excavator import Excavator, build_model, bucket_envelope, heaped_capacity, struck_capacity
from sim.hydraulics import StrokeServo, chamber_pressures, net_force
from sim.recording import RecordingWriter
from sim.scenario import Scenario, to_dict
from sim.sensors.proprio import read_lvdt, read_pressure, read_swing
from sim.sensors.stereo import StereoCamera, shade, terrain_scene
from sim.soil import G, Soil, fee_resistance, load_materials
from sim.terrain import HFIELD_BELOW, HFIELD_RANGE, build_soil, cell_centres

CTRL_DT = 0.01          # s, control, soil and sensor tick
SUBSTEPS = 10           # physics steps per tick (1 ms each)
DUMP_TIME = 0.6         # s to empty the bucket once it faces down
SOIL_PHASES = ("penetrate", "drag", "curl", "lift")


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product without np.cross's per-call overhead (this runs every tick)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def default_dig_region(lk: Linkage, digs) -> list[list[float]]:
    """Axis-aligned box around every dig's swept footprint: the bucket's back reaches 0.35 m past the
    entry point, its curl 0.2 m behind the drag's end; 0.3 m aside for the spill."""
    pts = []
    bf = float(lk.boom_foot[0])
    for d in digs:
        psi, r0 = plan.plane_coords(lk, d.x, d.y)
        for r in (r0 + 0.35, r0 - d.drag_length - 0.2):
            for lat in (-0.3, 0.3):
                pts.append(((bf + r) * math.cos(psi) - lat * math.sin(psi),
                            (bf + r) * math.sin(psi) + lat * math.cos(psi)))
    p = np.asarray(pts)
    (x0, y0), (x1, y1) = p.min(0), p.max(0)
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


@dataclass
class DigTruth:
    index: int
    bank_volume_cut_m3: float = 0.0
    cut_mass_kg: np.ndarray | None = None
    loose_volume_carried_m3: float = 0.0
    carried_mass_kg: float = 0.0
    spilled_bank_m3: float = 0.0
    contact_point: list = field(default_factory=lambda: [0.0, 0.0, math.inf])
    contact_depth_m: float = 0.0
    peak_bucket_force_n: float = 0.0
    peak_bucket_net_force_measured_n: float = 0.0
    ground_volume_truth_m3: float = 0.0
    material: str = ""
    t_start: float = 0.0
    t_end: float = 0.0


@dataclass
class SimResult:
    digs: list[DigTruth]
    sim_time_s: float
    wall_time_s: float
    physics_wall_s: float
    out_dir: Path | None


class Twin:
    """The excavator, its soil and its sensors, stepped together at the control rate."""

    def __init__(self, sc: Scenario, record_path: Path | None = None, cameras: bool = True):
        self.sc = sc
        self.cameras = cameras
        self.machine = Machine.load()
        self.lk = Linkage.from_machine(self.machine)
        self.cyl = self.machine.cylinders
        self.head_area = np.array([self.cyl[c].head_area for c in CYLINDERS])
        self.rod_area = np.array([self.cyl[c].rod_area for c in CYLINDERS])
        hyd = self.machine.hydraulics
        self.p_return = hyd.return_pressure
        seed_seq = np.random.SeedSequence(sc.seed)
        terrain_ss, sensor_ss, camera_ss, texture_ss = seed_seq.spawn(4)
        self.rng = np.random.default_rng(sensor_ss)
        self.cam_rng = np.random.default_rng(camera_ss)
        self.materials = load_materials(overrides=sc.materials)
        t = sc.terrain
        self.soil: Soil = build_soil(t, sc.piles, self.materials, np.random.default_rng(terrain_ss))
        ny, nx = self.soil.shape
        z0 = t.ground_z - HFIELD_BELOW
        self.model = build_model(nx, ny, t.x0, t.y0, t.cell, z0, HFIELD_RANGE)
        self.ex = Excavator(self.model)
        self.soil.attach_hfield(self.model, self.ex.hfield_id, z0)
        width = self.machine.bucket_width
        self.profile = self.machine.bucket_profile
        self.capacity = heaped_capacity(self.profile, width)
        self.struck = struck_capacity(self.profile, width)
        self.width = width
        self.envelope = bucket_envelope(self.profile, width, 0.7 * t.cell)
        lo, hi = self.envelope.min(0), self.envelope.max(0)
        self.box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        pc = self.profile.mean(axis=0)
        self.cavity_centre = np.array([pc[0], 0.0, pc[1]])
        self.plate = np.array([*(self.profile[-2] - self.profile[-1])])
        self.plate = np.array([self.plate[0], 0.0, self.plate[1]]) / np.linalg.norm(self.plate)
        self._colliders = [(g, int(self.model.geom_contype[g])) for g in range(self.model.ngeom)
                           if self.model.geom_contype[g] and self.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE]
        self.load = np.zeros(len(self.materials))  # bucket contents, kg per material
        self._dumped = 0
        self.servo = StrokeServo(self.cyl, hyd.swing_speed_max)
        self.v_limit = np.minimum(self.servo.v_out, self.servo.v_in)
        self.X, self.Y = cell_centres(t)
        self.region = sc.dig_region or default_dig_region(self.lk, sc.digs)
        self.region_mask = polygon_mask(self.X, self.Y, self.region)
        self.t = 0.0
        self.physics_wall = 0.0
        self.mark_dig_start()
        self.initial_mass = self.soil.total_mass()
        self.writer = None
        self.traj: list[np.ndarray] = []
        sens = sc.sensors
        self._next_sensor, self._next_tf = 0.0, 0.0
        if record_path is not None:
            meta = {"scenario": sc.name, "seed": sc.seed, "dig_region": self.region,
                    "machine": self.machine.raw,
                    "scenario_config": to_dict(sc), "units": "SI", "frame": "world"}
            self.writer = RecordingWriter(record_path, meta)
            self._write_static()
        self.sens = sens
        self.camera = StereoCamera(sens.stereo)
        # a fixed texture per cell: the ground's pattern stays put while the camera looks again
        self.texture = np.random.default_rng(texture_ss).standard_normal(self.soil.shape)
        self.mat_rgb = np.array([m.color for m in self.materials])
        self.mat_contrast = np.array([m.texture_contrast for m in self.materials])
        self.camera_poses: list[dict] = []

    # --- setup ------------------------------------------------------------------------------------
    def mark_dig_start(self) -> None:
        """Remember the ground as a dig begins: the cutting resistance counts depth from it."""
        self.ref_height = self.soil.height()
        self.ref_mat = self.soil.top_material()
        self.ref_loose = self.soil.loose_mass > 0
    def home(self) -> plan.Waypoint:
        return plan.Waypoint(0.0, 1.15, 0.05, plan.CURL_PHI)

    def reset(self) -> None:
        w = self.home()
        phi = plan.clip_bucket_angle(self.lk, w.r, w.z, w.phi)
        q = self.lk.angles_from_tip(np.array([[w.r, w.z]]), phi)[0]
        self.ex.set_pose(w.swing, q)
        s = self.ex.cylinder_lengths() - self.lk.l0
        self.servo.reset(s, w.swing)
        self._apply_ctrl(s, w.swing)
        for _ in range(50):  # settle the loop constraint and the servos under gravity
            self._step_physics()

    def _write_static(self) -> None:
        st = self.sc.sensors.stereo
        li = self.sc.sensors.lidar
        self.writer.tf(0.0, [
            ("world", "stereo_left_optical", np.asarray(st.position), quat_from_matrix(
                optical_frame(st.position, st.look_at, st.roll_deg))),
            ("world", "lidar", np.asarray(li.position), quat_from_matrix(rpy_matrix(li.rpy_deg))),
        ], static=True)

    # --- stepping ---------------------------------------------------------------------------------
    def _apply_ctrl(self, strokes: np.ndarray, swing: float) -> None:
        d = self.ex.data
        d.ctrl[self.ex.act["swing"]] = swing
        for k, c in enumerate(CYLINDERS):
            d.ctrl[self.ex.act[c]] = self.lk.l0[k] + strokes[k]

    def _cull_ground_contacts(self) -> None:
        """Switch off a link's ground collision while it is entirely above the highest soil point.

        Exact (no contact is possible there) and it matters: the hfield narrow phase costs per covered
        cell, and would otherwise run for the boom on every step.
        """
        d, m = self.ex.data, self.model
        top = self.soil.top + 0.1  # margin for the motion within one control period
        for g, on in self._colliders:
            r, half = m.geom_size[g, 0], m.geom_size[g, 1]
            lowest = d.geom_xpos[g, 2] - abs(d.geom_xmat[g, 8]) * half - r
            m.geom_contype[g] = on if lowest < top else 0

    def _step_physics(self) -> None:
        self._cull_ground_contacts()
        t0 = time.perf_counter()
        mujoco.mj_step(self.model, self.ex.data, nstep=SUBSTEPS)
        self.physics_wall += time.perf_counter() - t0

    def _external_forces(self, phase: str) -> None:
        """Weight of the bucket contents and the FEE cutting resistance, applied to the bucket body."""
        ex, d = self.ex, self.ex.data
        b = ex.body["bucket"]
        R, p = ex.bucket_frame()
        com = d.xipos[b]
        force, torque = np.zeros(3), np.zeros(3)
        mass = float(self.load.sum())
        if mass > 0:
            f = np.array([0.0, 0.0, -mass * G])
            force += f
            torque += _cross(p + R @ self.cavity_centre - com, f)
        tip = ex.tip()
        v = ex.tip_velocity()
        speed = float(np.linalg.norm(v))
        if phase in SOIL_PHASES and speed > 1e-6:
            ref = self.soil_ref_at(tip[:2])
            depth = ref[0] - tip[2]
            if depth > 0:
                mat = self.materials[ref[1]]
                u = v / speed
                rake = math.acos(float(np.clip(np.dot(R @ self.plate, u), -1.0, 1.0)))
                vol = float((self.load / self.soil.rho_loose).sum())
                q = mat.loose_density * G * vol / (self.width * 0.3)
                fee = fee_resistance(mat, depth, self.width, rake, q, loose=ref[2])
                f = -u * fee * math.tanh(speed / 0.02)
                force += f
                torque += _cross(tip - com, f)
        d.xfrc_applied[b, :3] = force
        d.xfrc_applied[b, 3:] = torque

    def soil_ref_at(self, xy: np.ndarray) -> tuple[float, int, bool]:
        j, i, ok = self.soil.cell_index(xy[None])
        if not ok[0]:
            return -math.inf, 0, False
        j, i = int(j[0]), int(i[0])
        return float(self.ref_height[j, i]), int(self.ref_mat[j, i]), bool(self.ref_loose[j, i])

    def _carve(self, truth: DigTruth | None) -> None:
        R, p = self.ex.bucket_frame()
        box = self.box @ R.T + p  # cheap test on the bucket's bounding box before the full envelope
        lo = box[:, 2].min()
        s = self.soil
        if lo >= s.top:
            return
        j, i, ok = s.cell_index(np.stack([box[:, :2].min(0), box[:, :2].max(0)]))
        ny, nx = s.shape
        rows = slice(int(np.clip(j[0], 0, ny)), int(np.clip(j[1] + 1, 0, ny)))
        cols = slice(int(np.clip(i[0], 0, nx)), int(np.clip(i[1] + 1, 0, nx)))
        if rows.start >= rows.stop or cols.start >= cols.stop or lo >= s.height(rows, cols).max():
            return
        pts = self.envelope @ R.T + p
        cut = s.carve(pts)
        if cut.mass.sum() <= 0:
            return
        self.load += cut.mass
        vol = float((self.load / s.rho_loose).sum())
        if vol > self.capacity:
            frac = (vol - self.capacity) / vol
            spill = self.load * frac
            self.load -= spill
            rj, ri = s.ring(*cut.footprint, 2)
            s.deposit(rj, ri, np.ones(len(rj)), float(spill.sum()), int(np.argmax(spill)))
        if truth is not None:
            truth.bank_volume_cut_m3 += cut.bank_volume
            truth.cut_mass_kg = cut.mass if truth.cut_mass_kg is None else truth.cut_mass_kg + cut.mass

    def _dump(self, rate_kg: float) -> None:
        R, p = self.ex.bucket_frame()
        opening = -R[:, 2]
        if opening[2] > -0.3 or self.load.sum() <= 0:
            return
        self._release(min(rate_kg * CTRL_DT, float(self.load.sum())), R, p)

    def _release(self, kg: float, R: np.ndarray, p: np.ndarray) -> None:
        if kg <= 0:
            return
        lip = p + R @ np.array([(self.profile[0, 0] + self.profile[-1, 0]) / 2, 0.0, 0.0])
        total = float(self.load.sum())
        part = self.load * (kg / total)
        xy = (float(lip[0]), float(lip[1]))
        self.soil.deposit_disk(xy, 0.12, float(part.sum()), int(np.argmax(part)))
        self._dumped += 1
        if self._dumped % 10 == 0:  # let the growing heap slump while it is poured, coarsely
            j, i, _ = self.soil.cell_index(np.array([xy]))
            self.soil.relax(*self.soil.window(j, i, 30), tol=2e-3, max_iter=200)
        self.load -= part
        self.load[self.load < 1e-12] = 0.0

    def tick(self, swing_target: float, s_target: np.ndarray, phase: str, truth: DigTruth | None,
             dump_rate: float = 0.0) -> None:
        """One control period: servo references from the stroke targets (m), physics, soil, sensors."""
        s_ref, sw_ref = self.servo.update(s_target, swing_target, CTRL_DT)
        self._apply_ctrl(s_ref, sw_ref)
        self._external_forces(phase)
        self._step_physics()
        self.t += CTRL_DT
        self._carve(truth)
        if phase == "dump":
            self._dump(dump_rate)
        tip = self.ex.tip()
        if truth is not None and phase in ("penetrate", "drag", "curl"):
            if tip[2] < truth.contact_point[2]:
                truth.contact_point = tip.tolist()
            truth.peak_bucket_force_n = max(truth.peak_bucket_force_n, float(self.ex.cylinder_forces()[2]))
        self._sense(phase, truth)

    def _sense(self, phase: str, truth: DigTruth | None) -> None:
        sens = self.sens
        t = self.t
        if t + 1e-9 >= self._next_sensor:
            self._next_sensor += 1.0 / sens.lvdt_rate_hz
            strokes = self.ex.cylinder_lengths() - self.lk.l0
            lvdt = read_lvdt(strokes, self.lk.stroke_max, sens.lvdt_noise_m, self.rng)
            swing = read_swing(self.ex.swing(), sens.swing_noise_rad, self.rng)
            ph, pr = chamber_pressures(self.ex.cylinder_forces(), self.head_area, self.rod_area, self.p_return)
            ph = read_pressure(ph, sens.pressure_noise_pa, sens.pressure_max_pa, self.rng)
            pr = read_pressure(pr, sens.pressure_noise_pa, sens.pressure_max_pa, self.rng)
            if truth is not None and phase in ("penetrate", "drag", "curl"):
                fnet = float(net_force(ph[2], pr[2], self.head_area[2], self.rod_area[2]))
                truth.peak_bucket_net_force_measured_n = max(truth.peak_bucket_net_force_measured_n, fnet)
            self.traj.append(np.concatenate([[t, self.ex.swing()], self.ex.joint_angles(), self.ex.tip(),
                                             strokes]))
            w = self.writer
            if w is not None:
                w.joint_state(t, ["swing", "boom_stroke", "arm_stroke", "bucket_stroke"], [swing, *lvdt])
                var = sens.pressure_noise_pa ** 2
                for k, c in enumerate(CYLINDERS):
                    w.pressure(t, f"/hydraulics/{c}/head_pressure", f"{c}_cylinder", ph[k], var)
                    w.pressure(t, f"/hydraulics/{c}/rod_pressure", f"{c}_cylinder", pr[k], var)
                if t + 1e-9 >= self._next_tf:
                    self._next_tf += 1.0 / sens.tf_rate_hz
                    self._write_tf(t, swing, lvdt)
                w.flush()

    def _write_tf(self, t: float, swing: float, lvdt: np.ndarray) -> None:
        """Link poses from the measured strokes, as a robot_state_publisher on the field rig would."""
        q = self.lk.joint_angles(lvdt[None])[0]
        bc, ad = self.lk.boom_c, self.lk.arm_d
        self.writer.tf(t, [
            ("world", "house", np.zeros(3), quat_z(swing)),
            ("house", "boom", self.lk.boom_foot, quat_hinge(q[0])),
            ("boom", "arm", np.array([bc[0], 0.0, bc[1]]), quat_hinge(q[1])),
            ("arm", "bucket", np.array([ad[0], 0.0, ad[1]]), quat_hinge(q[2])),
        ])

    def run_phase(self, name: str, dig_index: int, sw: np.ndarray, q: np.ndarray, truth: DigTruth | None,
                  settle: float = 0.3) -> None:
        if self.writer is not None:
            self.writer.dig_event(self.t, dig_index, name)
        rate = float(self.load.sum()) / DUMP_TIME
        strokes = self.lk.strokes(q)
        for k in range(len(sw)):
            self.tick(sw[k], strokes[k], name, truth, rate)
        for _ in range(int(settle / CTRL_DT)):
            self.tick(sw[-1], strokes[-1], name, truth, rate)

    def _colour_of(self, pts: np.ndarray, normals: np.ndarray) -> np.ndarray:
        j, i, ok = self.soil.cell_index(pts[:, :2])
        j, i = np.clip(j, 0, self.soil.shape[0] - 1), np.clip(i, 0, self.soil.shape[1] - 1)
        mat = self.soil.top_material()[j, i]
        base = self.mat_rgb[mat] * (1.0 + self.mat_contrast[mat] * self.texture[j, i])[:, None]
        return shade(base, normals)

    def capture(self, kind: str, index: int) -> None:
        """A burst of stereo frames at the camera's rate, the machine holding still."""
        if not self.cameras:
            return
        cam = self.camera
        if self.writer is not None:
            self.writer.dig_event(self.t, index, kind)
        scene = terrain_scene(self.soil.height(), self.soil.x0, self.soil.y0, self.soil.cell)
        pose = cam.true_pose(self.cam_rng)
        self.camera_poses.append({"kind": kind, "index": index, "t": self.t,
                                  "rotation": pose[0].tolist(), "position": pose[1].tolist()})
        hold = self.ex.cylinder_lengths() - self.lk.l0
        sw = self.ex.swing()
        for k in range(cam.cfg.burst_frames):
            pts, rgb, img = cam.capture(scene, self._colour_of, pose, self.cam_rng)
            if self.writer is not None:
                w = self.writer
                w.camera_info(self.t, "/stereo/left/camera_info", "stereo_left_optical", cam.K.matrix(),
                              cam.K.width, cam.K.height)
                w.image(self.t, "/stereo/left/image_raw", "stereo_left_optical", img)
                w.pointcloud(self.t, "/stereo/points", "stereo_left_optical", pts, rgb)
            for _ in range(max(int(round(1.0 / (cam.cfg.rate_hz * CTRL_DT))), 1)):
                self.tick(sw, hold, kind, None)

    def current_waypoint(self) -> plan.Waypoint:
        q = self.ex.joint_angles()
        r, z = self.lk.tip(q[None])[0]
        return plan.Waypoint(self.ex.swing(), float(r), float(z), float(q.sum()))

    def surface_max(self, x: float, y: float, radius: float = 0.3) -> float:
        d = np.hypot(self.X - x, self.Y - y) <= radius
        return float(self.soil.height()[d].max()) if d.any() else self.sc.terrain.ground_z

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def simulate(sc: Scenario, out_dir: str | Path | None = None, progress: bool = True,
             cameras: bool = True) -> SimResult:
    """Run every dig of a scenario; with out_dir, write recording.mcap, truth.json, truth_terrain.npz.

    cameras=False skips the stereo captures (for benchmarks of the physics and the soil alone).
    """
    wall0 = time.perf_counter()
    out = Path(out_dir) if out_dir is not None else None
    partial = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        partial = out / "recording.mcap.partial"
    twin = Twin(sc, partial, cameras)
    lk = twin.lk
    try:
        plan.check_reachable(lk, sc.digs, sc.dump, twin.soil.height_at)
    except plan.UnreachableDig:
        twin.close()
        if partial is not None:
            partial.unlink()  # nothing was simulated: leave no stray file beside earlier outputs
        raise
    twin.reset()
    twin.capture("reference", 0)
    soil = twin.soil
    h0 = soil.height()
    heights, mats = [h0], [soil.top_material()]
    truths: list[DigTruth] = []
    bar = tqdm(total=len(sc.digs), unit="dig", disable=not progress, leave=False)
    try:
        for i, d in enumerate(sc.digs):
            tr = DigTruth(index=i, t_start=twin.t)
            twin.mark_dig_start()
            dump_ground = twin.surface_max(sc.dump.x, sc.dump.y, 0.35)
            wps = plan.dig_waypoints(lk, d, soil.height_at,
                                     max(0.35, dump_ground - twin.surface_max(d.x, d.y) + 0.25))
            wps.update(plan.dump_waypoints(lk, sc.dump, dump_ground))
            label = f"digs[{i}]"
            for name in ("approach", "penetrate", "drag", "curl", "lift", "swing", "dump"):
                a = twin.current_waypoint()
                tool = plan.TOOL_SPEED if name in SOIL_PHASES else None
                sw, q = plan.interpolate(lk, a, wps[name], CTRL_DT, tool, twin.v_limit,
                                         twin.servo.swing_speed, f"{label} {name}")
                twin.run_phase(name, i, sw, q, tr)
                bar.set_postfix_str(f"{name} t={twin.t:.1f}s")
                if name == "lift":
                    tr.loose_volume_carried_m3 = float((twin.load / soil.rho_loose).sum())
                    tr.carried_mass_kg = float(twin.load.sum())
                    tr.spilled_bank_m3 = tr.bank_volume_cut_m3 - float((twin.load / soil.rho_bank).sum())
            R, p = twin.ex.bucket_frame()
            twin._release(float(twin.load.sum()), R, p)  # what still clings falls off as the bucket shakes
            # the poured heap and anything pushed aside while digging slump to their angle of repose
            dj, di, _ = soil.cell_index(np.array([[sc.dump.x, sc.dump.y]]))
            soil.settle(*soil.window(dj, di, int(1.0 / soil.cell)))
            rj, ri = np.nonzero(twin.region_mask)
            if len(rj):
                soil.settle(*soil.window(rj, ri, 2))
            twin.capture("capture", i)
            h = soil.height()
            tr.ground_volume_truth_m3 = float(((h0 - h) * twin.region_mask).sum() * soil.cell_area)
            cp = np.asarray(tr.contact_point)
            ref = twin.soil_ref_at(cp[:2])[0]
            tr.contact_depth_m = float(ref - cp[2]) if np.isfinite(ref) else 0.0
            tr.material = twin.materials[int(np.argmax(tr.cut_mass_kg))].name if tr.cut_mass_kg is not None else ""
            tr.t_end = twin.t
            truths.append(tr)
            heights.append(h)
            mats.append(soil.top_material())
            bar.update(1)
        a = twin.current_waypoint()
        sw, q = plan.interpolate(lk, a, twin.home(), CTRL_DT, None, twin.v_limit, twin.servo.swing_speed, "return")
        twin.run_phase("return", len(sc.digs), sw, q, None)
    finally:
        bar.close()
        twin.close()
    if out is not None:
        os.replace(partial, out / "recording.mcap")
        write_truth(out, twin, truths, np.stack(heights), np.stack(mats))
    return SimResult(truths, twin.t, time.perf_counter() - wall0, twin.physics_wall, out)


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def write_truth(out: Path, twin: Twin, truths: list[DigTruth], heights: np.ndarray, mats: np.ndarray) -> None:
    """truth.json, truth_terrain.npz and truth_trajectory.npz beside the recording."""
    sc, soil = twin.sc, twin.soil
    digs = []
    acc_bank = 0.0
    for tr in truths:
        acc_bank += tr.bank_volume_cut_m3
        digs.append({
            "index": tr.index, "material": tr.material,
            "bank_volume_cut_m3": tr.bank_volume_cut_m3, "bank_volume_truth_m3": acc_bank,
            "bucket_volume_truth_m3": tr.loose_volume_carried_m3, "bucket_mass_kg": tr.carried_mass_kg,
            "spilled_bank_m3": tr.spilled_bank_m3,
            "ground_volume_truth_m3": tr.ground_volume_truth_m3,
            "contact_point": tr.contact_point, "contact_depth_m": tr.contact_depth_m,
            "peak_bucket_force_n": tr.peak_bucket_force_n,
            "peak_bucket_net_force_measured_n": tr.peak_bucket_net_force_measured_n,
            "t_start_s": tr.t_start, "t_end_s": tr.t_end,
        })
    truth = {
        "scenario": sc.name, "seed": sc.seed, "dig_region": twin.region,
        "bucket": {"struck_capacity_m3": twin.struck, "heaped_capacity_m3": twin.capacity},
        "digs": digs,
        "camera_poses": twin.camera_poses,
        "segments": [{"name": f"segment_{k}", "material": s.material, "x": s.x, "y": s.y}
                     for k, s in enumerate(sc.terrain.segments)],
        "materials": [m.name for m in twin.materials],
        "mass_kg": {"initial": twin.initial_mass, "ground": soil.total_mass(), "bucket": float(twin.load.sum())},
        "duration_s": twin.t,
    }
    _atomic(out / "truth.json", lambda p: p.write_text(json.dumps(truth, indent=1)))
    _atomic(out / "truth_terrain.npz", lambda p: np.savez_compressed(
        open(p, "wb"), x0=soil.x0, y0=soil.y0, cell=soil.cell, height=heights, material=mats,
        material_names=np.array(twin.materials and [m.name for m in twin.materials])))
    traj = np.asarray(twin.traj)
    _atomic(out / "truth_trajectory.npz", lambda p: np.savez_compressed(
        open(p, "wb"), t=traj[:, 0], swing=traj[:, 1], angles=traj[:, 2:5], tip_world=traj[:, 5:8],
        strokes=traj[:, 8:11]))
