"""The dig-cycle script: for each dig, approach -> penetrate -> drag -> curl -> lift -> show -> swing -> dump,
then a camera capture; finally the return home. In the show phase (with a bucket camera) the loaded bucket is
held, opening up, at each of the bucket camera's show swing angles for a burst of its frames. It drives the world only through World's API, polls the
sensors after every tick and tells the truth recorder where in the cycle it is.
"""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from perception.contract import CAPTURE, REFERENCE, SHOW
from sim import dig as plan
from sim.recording import DigEventMsg
from sim.world import CTRL_DT, Command, World

SOIL_PHASES = ("penetrate", "drag", "curl", "lift")  # planned at the tool speed, straight through the soil

DIG_PHASES = ("approach", "penetrate", "drag", "curl", "lift", "swing", "dump")
# a phase that runs on into the next without stopping, as an operator drags into the curl: the bucket does not
# come to rest at its lowest point (where the paper reads the force index) but passes it under load
RUNS_ON = {"drag": "curl"}
SETTLE_S = 0.3           # s the servos get to settle at the end of each phase
SHOW_SETTLE_S = 0.6      # s a show hold settles before its burst: after 0.3 s the loaded bucket still moved 6 mm/s


HOME_CLEARANCE_M = 0.05  # the parked bucket's box stays this far above the ground under it


def home_waypoint(lift: float = 0.0) -> plan.Waypoint:
    """Where the machine starts and ends: bucket curled in, close to the house; `lift` m higher (home_lift)."""
    return plan.Waypoint(0.0, 1.15, 0.05 + lift, plan.CURL_PHI)


def home_pose(lk, lift: float = 0.0) -> tuple[float, np.ndarray]:
    """(swing rad, joint angles rad) of the home waypoint."""
    w = home_waypoint(lift)
    phi = plan.clip_bucket_angle(lk, w.r, w.z, w.phi)
    return w.swing, lk.angles_from_tip(np.array([[w.r, w.z]]), phi)[0]


def home_lift(world) -> float:
    """m to raise the home waypoint so that the parked bucket's bounding box clears the ground under it by
    HOME_CLEARANCE_M (0 where it already does): parked in raised ground (a dumped layer beside the machine),
    the bucket would dig there while the reference is captured, hidden under itself. Poses world.ex (the
    caller places the machine afterwards: reset_at_home)."""
    s, lift = world.soil, 0.0
    for _ in range(3):  # the bucket angle's clipping moves the box a little with the lift
        world.ex.set_pose(*home_pose(world.lk, lift))
        R, p = world.ex.bucket_frame()
        box = world.tool.box @ R.T + p
        j, i, ok = s.cell_index(box[:, :2])
        if not ok.any():
            break
        rows, cols = s.window(j[ok], i[ok], 1)
        need = float(s.height(rows, cols).max()) + HOME_CLEARANCE_M - float(box[:, 2].min())
        if need <= 1e-4:
            break
        lift += need
    return lift


def reset_at_home(world, seed: int) -> float:
    """New ground from the seed, the machine settled at its home pose raised over it where needed; returns
    the lift, m (home_lift)."""
    world.build_ground(seed)
    lift = home_lift(world)
    world.place(home_pose(world.lk, lift))
    return lift


class Loop:
    """World, sensors, recorder and truth, advanced together one control tick at a time."""

    def __init__(self, world: World, sensors: list, truth, outputs=None, cameras: list = (), bucket_cam=None,
                 home_lift_m: float = 0.0):
        self.world = world
        self.sensors = sensors
        self.truth = truth
        self.outputs = outputs
        self.cameras = list(cameras)
        self.bucket_cam = bucket_cam  # a BucketCamSensor, shown the bucket after each dig; None: no show phase
        self.command: Command | None = None  # the last command: what a hold keeps
        self.home_lift_m = home_lift_m  # how much higher than the default the home waypoint is (home_lift)

    def emit(self, msgs: list) -> None:
        if msgs:
            self.truth.on_messages(msgs)
            if self.outputs is not None:
                self.outputs.write(msgs)

    def poll(self, sensors: list | None = None) -> None:
        """Every sensor (of `sensors`, default all) that is due now reads the world."""
        t = self.world.t
        wrote = False
        for s in self.sensors if sensors is None else sensors:
            if s.due(t):
                self.emit(s.read(self.world, t))
                wrote = True
        if wrote and self.outputs is not None:
            self.outputs.flush()

    def tick(self, cmd: Command) -> None:
        self.command = cmd
        rep = self.world.step(cmd)
        self.truth.on_step(rep)
        self.poll()

    def phase(self, name: str, index: int, swing: np.ndarray, angles: np.ndarray, settle: float = SETTLE_S) -> None:
        """Follow a joint trajectory, then hold its end for `settle` s."""
        w = self.world
        self.emit([DigEventMsg(w.t, index, name)])
        strokes = w.lk.strokes(angles)
        for k in range(len(swing)):
            self.tick(Command(strokes[k], swing[k]))
        for _ in range(int(settle / CTRL_DT)):
            self.tick(Command(strokes[-1], swing[-1]))

    def capture(self, kind: str, index: int, cameras: list | None = None, marker: bool = True) -> None:
        """A burst of frames of `cameras` (default: the ground cameras), the machine holding still."""
        cameras = self.cameras if cameras is None else cameras
        if not cameras:
            return
        w = self.world
        if marker:
            self.emit([DigEventMsg(w.t, index, kind)])
        for cam in cameras:  # the burst's view is rendered at once: its truth note counts the machine's pixels
            self.emit(cam.trigger(kind, index, w.t, w))
        self.poll(cameras)  # the first frame now; the other sensors already read at this tick
        # keep the last command: the measured strokes sag below it under the load (the servo's steady-state
        # error), and commanding them dropped the shown bucket 17 mm during its burst
        hold = self.command or Command(w.strokes(), w.ex.swing())
        n = int(round(max(cam.burst_s for cam in cameras) / CTRL_DT))
        for _ in range(n):
            self.tick(hold)

    def show(self, index: int) -> None:
        """The show phase: the loaded bucket held at each show swing angle, a bucket-camera burst at each."""
        cam = self.bucket_cam
        if cam is None:
            return
        for wp in show_waypoints(self.world.lk, cam.cam.cfg):
            self.move(SHOW, index, wp, f"digs[{index}] show", SHOW_SETTLE_S)  # emits this hold's show marker
            self.capture(SHOW, index, [cam], marker=False)

    def current_waypoint(self) -> plan.Waypoint:
        w = self.world
        q = w.ex.joint_angles()
        r, z = w.lk.tip(q[None])[0]
        return plan.Waypoint(w.ex.swing(), float(r), float(z), float(q.sum()))

    def move(self, name: str, index: int, target: plan.Waypoint, label: str, settle: float = SETTLE_S) -> None:
        """One phase from where the bucket is to target; outside the soil phases, clear of the ground."""
        sw, q = phase_trajectory(self.world, name, self.current_waypoint(), target, label)
        self.phase(name, index, sw, q, settle)


def phase_trajectory(w: World, name: str, start: plan.Waypoint, target: plan.Waypoint,
                     label: str) -> tuple[np.ndarray, np.ndarray]:
    """(swing (n,) rad, joint angles (n, 3) rad) at the control tick of one dig-cycle phase from start to target:
    straight at the tool speed in the soil phases, else over the path that clears the ground and piles."""
    if name in SOIL_PHASES:
        path, tool = [target], plan.TOOL_SPEED
    else:
        path, tool = plan.clear_path(w.lk, start, target, w.soil.height_at, w.bucket.profile, w.bucket.width), None
    sws, qs, a = [], [], start
    for b in path:
        sw, q = plan.interpolate(w.lk, a, b, CTRL_DT, tool, w.v_limit, w.servo.swing_speed, label)
        sws.append(sw)
        qs.append(q)
        a = b
    return np.concatenate(sws), np.concatenate(qs)


def dig_phase_trajectories(w: World, name: str, start: plan.Waypoint, wps: dict[str, plan.Waypoint],
                           label: str) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """[(phase, swing rad, joint angles rad, settle s)] of one dig-cycle phase from start to wps[name], with the
    phases it runs on into (RUNS_ON) on one time law: those do not stop (settle 0) where the next begins."""
    names = [name]
    while names[-1] in RUNS_ON:
        names.append(RUNS_ON[names[-1]])
    if len(names) == 1:
        return [(name, *phase_trajectory(w, name, start, wps[name], label), SETTLE_S)]
    # one straight path at the tool speed: right only for soil phases (the others clear the ground and piles)
    assert set(names) <= set(SOIL_PHASES), names
    sw, q, cuts = plan.interpolate_path(w.lk, start, [wps[n] for n in names], CTRL_DT, plan.TOOL_SPEED, w.v_limit,
                                        w.servo.swing_speed, label)
    edges = [0, *cuts, len(sw)]
    return [(n, sw[a:b], q[a:b], SETTLE_S if n == names[-1] else 0.0)
            for n, a, b in zip(names, edges, edges[1:])]


def show_waypoints(lk, cfg) -> list[plan.Waypoint]:
    """The bucket camera's show holds: tip at (show_reach, show_height), the opening level (the bucket chord,
    which lies in the opening's plane, horizontal and pointing back at the machine: -pi) tilted by each
    hold's tilt, at its swing angle."""
    return [plan.Waypoint(float(np.radians(sw)), cfg.show_reach, cfg.show_height, float(-np.pi + np.radians(tilt)))
            for sw, tilt in cfg.show_holds]


def surface_max(world: World, x: float, y: float, radius: float = 0.3) -> float:
    """Highest ground within radius m of world (x, y), m."""
    s = world.soil
    X = s.x0 + np.arange(s.shape[1]) * s.cell
    Y = s.y0 + np.arange(s.shape[0]) * s.cell
    d = np.hypot(X[None, :] - x, Y[:, None] - y) <= radius
    return float(s.height()[d].max()) if d.any() else world.sc.terrain.ground_z


def run_digs(loop: Loop, progress: bool = True) -> None:
    """The scenario's digs, each followed by a capture, then back home."""
    w, sc, truth = loop.world, loop.world.sc, loop.truth
    lk = w.lk
    truth.begin_phase(REFERENCE)
    loop.capture(REFERENCE, 0)
    bar = tqdm(total=len(sc.digs), unit="dig", disable=not progress, leave=False)
    try:
        for i, d in enumerate(sc.digs):
            truth.begin_dig(i)
            w.tool.mark_ground()
            dump_ground = surface_max(w, sc.dump.x, sc.dump.y, 0.35)
            wps = plan.dig_waypoints(lk, d, w.soil.height_at,
                                     max(0.35, dump_ground - surface_max(w, d.x, d.y) + 0.25))
            wps.update(plan.dump_waypoints(lk, sc.dump, dump_ground))
            for name in DIG_PHASES:
                if name in RUNS_ON.values():
                    continue  # run on into from the phase before
                for nm, sw, q, settle in dig_phase_trajectories(w, name, loop.current_waypoint(), wps,
                                                                f"digs[{i}] {name}"):
                    truth.begin_phase(nm)
                    loop.phase(nm, i, sw, q, settle)
                bar.set_postfix_str(f"{name} t={w.t:.1f}s")
                if name == "lift":
                    truth.after_lift()
                    if loop.bucket_cam is not None:
                        truth.begin_phase(SHOW)
                        loop.show(i)
            truth.begin_phase(CAPTURE)
            w.empty_bucket()  # what still clings falls off as the bucket shakes
            # the poured heap and anything pushed aside while digging slump to their angle of repose
            dj, di, _ = w.soil.cell_index(np.array([[sc.dump.x, sc.dump.y]]))
            w.settle_soil(dj, di, int(1.0 / w.soil.cell))
            rj, ri = np.nonzero(truth.region_mask)
            if len(rj):
                w.settle_soil(rj, ri, 2)
            loop.capture(CAPTURE, i)
            truth.end_dig()
            bar.update(1)
        truth.begin_phase("return")
        loop.move("return", len(sc.digs), home_waypoint(loop.home_lift_m), "return")
    finally:
        bar.close()
