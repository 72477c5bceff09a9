"""The bucket camera and the show phase (issue 8, items 1, 2 and 4): the bucket and its load in the ray-cast
scene, the show holds in the dig cycle, the truth of each show, the bucket pose from the recorded strokes,
and the pipeline's bucket volume against the simulator's loose volume."""
import json
import math

import mujoco
import numpy as np
import pytest

from perception.bucket import Bucket
from perception.contract import (BUCKET_CAM_FRAME, BUCKET_CAM_POINTS, BUCKET_POSE_ROTATION_DEG, BUCKET_POSE_TRANSLATION_M,
                                 BUCKET_VOLUME, DIG_EVENTS, SHOW, TF_STATIC)
from pipeline.recording import iter_messages
from sim import dig as plan
from sim.cycle import home_pose, show_waypoints
from sim.scenario import load_scenario
from sim.scene import Scene
from sim.world import World


@pytest.fixture(scope="module")
def world():
    w = World(load_scenario())
    w.reset(0, home_pose(w.lk))
    return w


def pose_at(w, wp):
    """Put the machine kinematically (no physics) at a waypoint; the bucket's (R, p) in world."""
    ph = plan.clip_bucket_angle(w.lk, wp.r, wp.z, wp.phi)
    w.ex.set_pose(wp.swing, w.lk.angles_from_tip(np.array([[wp.r, wp.z]]), ph)[0])
    mujoco.mj_forward(w.model, w.ex.data)
    return w.ex.bucket_frame()


def pose_error(T, T_true, vertices):
    """(deg, m): rotation angle and the largest displacement of the mesh's vertices between two poses."""
    D = np.linalg.inv(T_true) @ T
    ang = math.degrees(math.acos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    return ang, float(np.linalg.norm(vertices @ D[:3, :3].T + D[:3, 3] - vertices, axis=1).max())


def test_kinematic_link_poses_are_the_mujoco_body_frames(world):
    w = world
    for wp in show_waypoints(w.lk, w.sc.sensors.bucket_cam) + [plan.Waypoint(-0.4, 1.6, -0.2, plan.DRAG_PHI)]:
        R, p = pose_at(w, wp)
        T = w.lk.bucket_pose(w.ex.joint_angles()[None], w.ex.swing())[0]
        assert np.abs(T[:3, :3] - R).max() < 1e-9 and np.abs(T[:3, 3] - p).max() < 1e-9
        for link in ("boom", "arm"):  # the arm-mounted camera rides on the arm's frame
            b = w.ex.body[link]
            T = w.lk.link_pose(link, w.ex.joint_angles()[None], w.ex.swing())[0]
            assert np.abs(T[:3, :3] - w.ex.data.xmat[b].reshape(3, 3)).max() < 1e-9
            assert np.abs(T[:3, 3] - w.ex.data.xpos[b]).max() < 1e-9
    with pytest.raises(ValueError, match="unknown link"):
        w.lk.link_pose("stick", np.zeros((1, 3)), 0.0)


def test_show_holds_tilt_the_opening_as_asked_and_swing_moves_the_bucket_rigidly(world):
    w = world
    cfg = w.sc.sensors.bucket_cam
    poses = [pose_at(w, wp) for wp in show_waypoints(w.lk, cfg)]
    assert len(poses) == len(cfg.show_holds) >= 2
    for (R, _), (sw, tilt) in zip(poses, cfg.show_holds):
        opening = -R[:, 2]
        assert opening[2] == pytest.approx(math.cos(math.radians(tilt)), abs=1e-9)
        radial = np.array([math.cos(math.radians(sw)), math.sin(math.radians(sw)), 0.0])
        assert np.sign(-opening @ radial) == np.sign(tilt) or tilt == 0  # positive: towards the machine
    # the same hold at another swing angle: the bucket turned rigidly about the swing axis
    a = math.radians(17.0)
    (R0, p0) = poses[0]
    wp = show_waypoints(w.lk, cfg)[0]
    R1, p1 = pose_at(w, plan.Waypoint(wp.swing + a, wp.r, wp.z, wp.phi))
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    assert np.abs(Rz @ R0 - R1).max() < 1e-9 and np.abs(Rz @ p0 - p1).max() < 1e-9


def test_scene_holds_the_bucket_and_its_load_nearest_hit_first(world):
    """A ray straight down into the opening meets the load's surface (level at the height that holds the
    volume), a ray beside the bucket the ground; with the load gone the same ray reaches the floor."""
    w = world
    R, p = pose_at(w, show_waypoints(w.lk, w.sc.sensors.bucket_cam)[0])
    bucket = w.bucket
    sc = Scene(w.soil, w.materials, np.random.default_rng(0), bucket, (0.3, 0.3, 0.3))
    centre = p + R @ np.array([0.22, 0.0, 0.0])     # on the strike plane over the cavity
    rays = np.array([[*(centre + [0, 0, 1.0]), 0, 0, -1], [*(p + [0, 0.8, 1.0]), 0, 0, -1]], np.float32)
    t_ground, _ = sc.cast(rays, with_bucket=False)
    for v in (0.012, 0.020):  # below the strike plane: a flat surface
        sc.place_bucket(R, p, v, 0)
        t, rgb = sc.cast(rays, with_bucket=True)
        from sim.bucket_load import load_volume
        from scipy.optimize import brentq
        level = brentq(lambda h: load_volume(bucket, w.materials[0].repose_deg, h, R) - v, -0.5, 0.5)
        assert centre[2] + 1.0 - t[0] == pytest.approx(p[2] + level, abs=1e-4)   # world z of the surface
        assert t[1] == pytest.approx(t_ground[1], abs=1e-6) and np.all(rgb[0] > 0)
    sc.place_bucket(R, p, 0.0, 0)
    t_empty, _ = sc.cast(rays, with_bucket=True)
    floor = bucket.mesh.bounds[1][2]  # the floor is the cavity's deepest point, bucket z up to it
    assert t_empty[0] > t[0] and centre[2] + 1.0 - t_empty[0] > centre[2] - floor - 0.01
    version = sc.bucket_version
    sc.place_bucket(R, p + 1e-6, 0.0, 0)  # a servo's tremor: not a new scene
    assert sc.bucket_version == version


def test_show_phase_in_the_recording_and_truth(short_run):
    """Per dig: one show marker per hold, bucket-camera frames after them in the camera's own frame on
    /tf_static, and truth of each frame's bucket pose and the loose volume shown."""
    rec, truth = short_run["dir"] / "recording.mcap", short_run["truth"]
    sc = load_scenario(short_run["scenario"])
    holds, frames = len(sc.sensors.bucket_cam.show_holds), sc.sensors.bucket_cam.burst_frames
    shows, clouds, static = [], [], set()
    for m in iter_messages(rec, {DIG_EVENTS, BUCKET_CAM_POINTS, TF_STATIC}):
        if m.topic == DIG_EVENTS and m.msg.phase == SHOW:
            shows.append(int(m.msg.index))
        elif m.topic == BUCKET_CAM_POINTS:
            assert m.msg.header.frame_id == BUCKET_CAM_FRAME
            clouds.append(m.t)
        elif m.topic == TF_STATIC:
            static |= {tf.child_frame_id for tf in m.msg.transforms}
    assert BUCKET_CAM_FRAME in static
    n = len(truth["digs"])
    assert shows == [i for i in range(n) for _ in range(holds)] and len(clouds) == n * holds * frames
    for d in truth["digs"]:
        assert len(d["bucket_show"]) == holds * frames
        assert d["bucket_volume_truth_m3"] == d["bucket_show"][0]["loose_volume_m3"] > 0.005
        # nothing pours out between the lift and the show: the bucket is held level
        assert d["bucket_volume_truth_m3"] == pytest.approx(d["bucket_volume_after_lift_m3"], abs=1e-9)
        for k, (_, tilt) in enumerate(sc.sensors.bucket_cam.show_holds):
            hold = d["bucket_show"][k * frames:(k + 1) * frames]
            R = np.asarray(hold[0]["rotation"])
            assert -R[2, 2] == pytest.approx(math.cos(math.radians(tilt)), abs=0.01)  # the opening as planned
            # held still through its burst (it once sagged 17 mm: the hold commanded the sagged strokes)
            p = np.array([sh["position"] for sh in hold])
            assert np.abs(p - p[0]).max() < 0.001, np.abs(p - p[0]).max()


@pytest.fixture(scope="module")
def monitored(short_run):
    from pipeline.monitor import run_pipeline
    d = short_run["dir"]
    return run_pipeline(d / "recording.mcap", d / "truth.json")


def test_bucket_volume_and_pose_against_truth(monitored, short_run):
    """The pipeline's loose volume per dig within contract.BUCKET_VOLUME of the simulator's, and the registered
    bucket pose within the contract's 2 mm / 0.2 deg of the true one."""
    st, truth = monitored, short_run["truth"]
    V = np.asarray(Bucket.load().mesh.vertices)
    acc = 0.0
    for d in truth["digs"]:
        e = st.bucket_volumes.digs[d["index"]]
        assert e.volume is not None and e.volume.accepted, e.note
        v_true = d["bucket_volume_truth_m3"]
        assert BUCKET_VOLUME.within(e.volume_m3, v_true), (e.volume_m3, v_true)
        acc += e.volume_m3
        assert e.accumulated_m3 == pytest.approx(acc, rel=1e-12)
        sh = d["bucket_show"][0]
        T_true = np.eye(4)
        T_true[:3, :3], T_true[:3, 3] = sh["rotation"], sh["position"]
        ang, dmax = pose_error(e.pose, T_true, V)
        assert ang <= BUCKET_POSE_ROTATION_DEG and dmax <= BUCKET_POSE_TRANSLATION_M, (ang, dmax)
        assert 0 < e.volume.sigma_m3 < BUCKET_VOLUME.tolerance(v_true)


def test_metrics_carry_the_bucket_keys(monitored):
    from pipeline.metrics import metrics_dict
    m = metrics_dict(monitored)
    for row in m["digs"]:
        assert row["bucket_volume_m3"] > 0 and row["bucket_volume_sigma_m3"] > 0
        assert row["bucket_registration"]["accepted"] is True and row["bucket_registration"]["rmse_m"] < 0.006
    assert m["digs"][-1]["bucket_volume_accumulated_m3"] == pytest.approx(
        sum(r["bucket_volume_m3"] for r in m["digs"]), rel=1e-12)
    cal = m["calibration"]
    assert cal["fit"]["n"] == len(m["digs"]) and cal["paper_offset_m3"] == 0.018


CAL_SITE = {"terrain": {"x0": -0.5, "y0": -1.0, "size_x": 3.5, "size_y": 3.5, "material": "natural_ground_2"},
            "dump": {"x": 0.3, "y": 1.9}}
CAL_FIT = {**CAL_SITE, "name": "cal_fit", "seed": 11,
           "digs": [{"x": 2.0, "y": -0.45, "depth": 0.08, "drag_length": 0.40},
                    {"x": 2.0, "y": -0.05, "depth": 0.05, "drag_length": 0.30},
                    {"x": 2.05, "y": 0.35, "depth": 0.11, "drag_length": 0.45}]}
CAL_APPLY = {**CAL_SITE, "name": "cal_apply", "seed": 12,
             "digs": [{"x": 2.1, "y": 0.3, "depth": 0.06, "drag_length": 0.35},
                      {"x": 1.95, "y": -0.35, "depth": 0.10, "drag_length": 0.40}]}


def test_calibration_fitted_on_one_run_predicts_another_out_of_sample(tmp_path_factory):
    """The paper's Scenario 3 procedure in small: fit ground against accumulated bucket volume on one run, then
    predict another run's ground volume (same site, other digs) from its bucket volumes alone, within
    contract.CALIBRATED_GROUND_VOLUME of the truth; the fitted slope is the twin's true one within a few %."""
    import json
    from conftest import write_scenario
    from perception.contract import CALIBRATED_GROUND_VOLUME
    from pipeline.calibration import predictions
    from pipeline.cli import main
    from pipeline.monitor import MonitorConfig, run_pipeline
    d = tmp_path_factory.mktemp("cal")
    runs = {}
    for data in (CAL_FIT, CAL_APPLY):
        out = d / data["name"]
        assert main(["sim", str(write_scenario(d / f"{data['name']}.yaml", data)), "--out", str(out), "--quiet"]) == 0
        runs[data["name"]] = out
    fit_state = run_pipeline(runs["cal_fit"] / "recording.mcap", runs["cal_fit"] / "truth.json", out=d / "fit_mon")
    fit, truth_fit = fit_state.calibration.fit, json.loads(fit_state.metrics_file.read_text())["calibration"]["truth_fit"]
    assert fit.n == 3 and fit.r2 > 0.99
    assert fit.slope == pytest.approx(truth_fit["slope"], rel=0.05)
    st = run_pipeline(runs["cal_apply"] / "recording.mcap", runs["cal_apply"] / "truth.json",
                      MonitorConfig(calibration=fit_state.metrics_file))
    assert st.calibration.applied.slope == pytest.approx(fit.slope, rel=1e-12) and "out of sample" in st.calibration.note
    preds = predictions(st)
    assert len(preds) == 2
    for p in preds:
        assert p.within_target, (p.ground_predicted_m3, p.ground_volume_truth_m3, CALIBRATED_GROUND_VOLUME.text)


def test_monitor_cli_applies_a_calibration_and_refuses_a_bad_one(short_run, tmp_path, capsys):
    import json
    from pipeline.cli import main
    d = short_run["dir"]
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"slope": 0.75, "offset_m3": 0.001}))
    assert main(["monitor", str(d / "recording.mcap"), "--truth", str(d / "truth.json"), "--out",
                 str(tmp_path / "m"), "--calibration", str(cal)]) == 0
    m = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert m["calibration"]["applied"]["slope"] == 0.75 and m["calibration"]["in_sample"] is False
    acc = [r["bucket_volume_accumulated_m3"] for r in m["digs"]]
    assert [p["ground_predicted_m3"] for p in m["calibration"]["predicted"]] == pytest.approx(
        [0.75 * a + 0.001 for a in acc], rel=1e-12)
    capsys.readouterr()
    cal.write_text(json.dumps({"slope": "steep"}))
    assert main(["monitor", str(d / "recording.mcap"), "--out", str(tmp_path / "m2"), "--calibration", str(cal)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cal.json" in err and "slope" in err and not (tmp_path / "m2").exists()


ARM = {"name": "arm_cam", "seed": 3, "terrain": {"material": "natural_ground_2"},
       # a dig that fills the bucket to its heaped capacity (0.0326 of 0.0332 m3): seen from the arm, only the
       # rims' plane and the soil (at 0.08 m, 79 % full, its inner walls show and the pose is fixed without help)
       "digs": [{"x": 2.0, "y": -0.3, "depth": 0.10, "drag_length": 0.4}], "dump": {"x": 0.3, "y": 1.9},
       "sensors": {"lidar": {"enabled": False}, "bucket_cam": {"mount": "arm", "show_holds": [[25, 10]]}}}


def test_an_arm_mounted_bucket_camera_rides_on_the_arm_and_measures_the_load(tmp_path):
    """mount 'arm': the camera's mount on /tf_static under the arm link, its world pose through the link chain;
    a full bucket seen from the arm shows only its rims' plane, the rest of the pose comes from the kinematics."""
    import yaml
    from pipeline.monitor import run_pipeline
    from sim import simulate
    (tmp_path / "arm.yaml").write_text(yaml.safe_dump(ARM))
    simulate(load_scenario(tmp_path / "arm.yaml"), tmp_path / "run", progress=False)
    rec = tmp_path / "run" / "recording.mcap"
    parents = {tf.child_frame_id: tf.header.frame_id for m in iter_messages(rec, {TF_STATIC})
               for tf in m.msg.transforms}
    assert parents[BUCKET_CAM_FRAME] == "arm"
    truth = json.loads((tmp_path / "run" / "truth.json").read_text())
    st = run_pipeline(rec, tmp_path / "run" / "truth.json")
    V = np.asarray(Bucket.load().mesh.vertices)
    for d in truth["digs"]:
        e = st.bucket_volumes.digs[d["index"]]
        assert e.volume is not None and e.volume.accepted, e.note
        assert BUCKET_VOLUME.within(e.volume_m3, d["bucket_volume_truth_m3"]), (e.volume_m3, d)
        sh = d["bucket_show"][0]
        T_true = np.eye(4)
        T_true[:3, :3], T_true[:3, 3] = sh["rotation"], sh["position"]
        ang, dmax = pose_error(e.pose, T_true, V)
        assert ang <= BUCKET_POSE_ROTATION_DEG and dmax <= BUCKET_POSE_TRANSLATION_M, (ang, dmax)
    # without a trusted prior, the same rims-only fit is refused, never a number from an unfixed pose
    from pipeline.state import MonitorConfig
    st = run_pipeline(rec, None, MonitorConfig(bucket_link_prior_m=0.05))
    e = st.bucket_volumes.digs[0]
    assert e.volume_m3 is None and "one plane or two" in e.note


def _bucket_state(extrinsic=True, joints=True, show=True, note=None):
    """A run state whose captures hold one bucket-camera frame: its /tf_static transform, the joint states
    and a show marker each present or not."""
    from types import SimpleNamespace as NS
    from perception.contract import CAPTURE, REFERENCE, SHOW, WORLD
    from pipeline.recording import Proprio
    from pipeline.state import BucketFrames, Capture, Captures, MonitorConfig, RunState
    tf = NS(child_frame_id=BUCKET_CAM_FRAME, header=NS(frame_id=WORLD),
            transform=NS(translation=NS(x=3.0, y=0.5, z=1.2), rotation=NS(w=1.0, x=0.0, y=0.0, z=0.0)))
    events = [(10.0, 0, SHOW if show else "lift"), (12.0, 0, "swing")]
    pro = Proprio(np.array([9.0, 13.0]), np.zeros(2), np.full((2, 3), 0.5), events=events) if joints else None
    pts = np.zeros((10, 3))
    caps = Captures(Capture(REFERENCE, 0, 0.0, pts), [Capture(CAPTURE, 0, 20.0, pts)], joints=pro,
                    self_filter_note=note,
                    bucket=BucketFrames([(11.0, np.random.default_rng(0).normal(size=(300, 3)) + [0, 0, 1])],
                                        tf if extrinsic else None, 700.0))
    st = RunState("field.mcap", None, MonitorConfig(self_filter=False), None)
    st.captures = caps
    return st


def test_bucket_frames_without_their_transform_or_a_show_are_one_line_errors():
    from pipeline.bucket import bucket_scans
    from pipeline.recording import RecordingError
    with pytest.raises(RecordingError, match=f"no transform .* -> {BUCKET_CAM_FRAME}"):
        bucket_scans(_bucket_state(extrinsic=False))
    with pytest.raises(RecordingError, match="no 'show' marker"):
        bucket_scans(_bucket_state(show=False))


def test_bucket_frames_without_usable_joint_states_say_why():
    """The captures stage refused the joint states: no scans, and the bucket stage's note gives its reason."""
    from pipeline.bucket import bucket_scans, bucket_volumes
    st = _bucket_state(joints=False, note="no self-filter: field.mcap: /joint_states: missing joints boom")
    st.bucket_scans = bucket_scans(st)
    assert st.bucket_scans == {}
    note = bucket_volumes(st).note
    assert "missing joints boom" in note and "no bucket volume" in note and "\n" not in note


def _hold_rms(sag_m_per_s: float, seeds: int = 300):
    """RMS (m) of the strokes that `_hold_joints` gives three frames of a show hold, and of the window's plain
    mean, against the true strokes, over seeded draws of 0.1 mm LVDT noise at 100 Hz."""
    from pipeline.bucket import HOLD_MARGIN_S, _hold_joints
    from pipeline.recording import Proprio
    frames = np.array([20.0, 20.07, 20.14])
    t = np.arange(19.0, 21.0, 0.01)
    true = np.array([0.30, 0.25, 0.20])[None, :] + sag_m_per_s * (t - 20.07)[:, None]
    err, err_mean = [], []
    for s in range(seeds):
        g = np.random.default_rng(s)
        pro = Proprio(t, 0.4 + g.normal(0.0, 1e-4, len(t)), true + g.normal(0.0, 1e-4, true.shape))
        q = _hold_joints(pro, frames, "hold.mcap")
        q_true = np.column_stack([np.interp(frames, t, true[:, j]) for j in range(3)])
        err.append(q[:, :3] - q_true)
        w = (t >= frames[0] - HOLD_MARGIN_S) & (t <= frames[-1] + HOLD_MARGIN_S)
        err_mean.append(pro.strokes[w].mean(0) - true[w].mean(0))
    return float(np.sqrt(np.mean(np.square(err)))), float(np.sqrt(np.mean(np.square(err_mean))))


def test_a_still_hold_gives_its_frames_the_mean_pose_not_a_fitted_slope():
    """A bucket held still: the line through the hold's noisy strokes had a slope of noise alone, which tilted
    the frames at the hold's ends by up to 0.1 deg against each other and blurred the merged scan. A slope the
    noise explains is left out: each frame is as good as the window's mean."""
    rms, rms_mean = _hold_rms(0.0)
    assert rms <= 1.1 * rms_mean, (rms, rms_mean)


def test_a_sagging_hold_is_followed_by_its_frames():
    """A bucket sagging 2 mm/s through its hold: the frames follow the sag, within a few times the mean's noise."""
    rms, rms_mean = _hold_rms(2e-3)
    assert rms <= 1.5 * rms_mean, (rms, rms_mean)
