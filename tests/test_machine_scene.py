"""The whole machine in the ray-cast scene (issue 9, simulator side): the stereo camera and the LiDAR see the
machine and the bucket at their true pose, the bodies' scene follows the machine without the terrain being
rebuilt, sensors.machine_in_view turns it off, the continuous capture mode, and the truth's machine pixels."""
import json

import mujoco
import numpy as np
import open3d as o3d
import pytest
import yaml

from perception.contract import CAPTURE, DIG_EVENTS, REFERENCE, STEREO_POINTS
from perception.machine_model import MachineModel
from pipeline.recording import iter_messages
from sim import dig as plan
from sim.cycle import home_pose
from sim.run import BUCKET_GEOM, prepare, simulate
from sim.scenario import ScenarioError, estimate_recording_size, load_scenario
from sim.scene import BUCKET, MACHINE, MOVED_RAD, TERRAIN, Scene
from sim.sensors.lidar import PAINT_REFLECTIVITY, LidarSensor
from sim.sensors.stereo import StereoSensor
from sim.world import CTRL_DT, World


@pytest.fixture(scope="module")
def world():
    w = World(load_scenario())
    w.reset(0, home_pose(w.lk))
    return w


def pose_at(w, swing: float, r: float, z: float, phi: float = plan.DRAG_PHI) -> None:
    """Put the machine kinematically (no physics) with its tip at (r, z) in the boom plane, swing rad."""
    ph = plan.clip_bucket_angle(w.lk, r, z, phi)
    w.ex.set_pose(swing, w.lk.angles_from_tip(np.array([[r, z]]), ph)[0])
    mujoco.mj_forward(w.model, w.ex.data)


def machine_scene(w) -> Scene:
    return Scene(w.soil, w.materials, np.random.default_rng(0), w.bucket, w.ex.bucket_rgb(),
                 MachineModel(w.model, exclude=(BUCKET_GEOM,)))


def cast_t(scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray) -> np.ndarray:
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()


def test_stereo_rays_hit_the_machine_and_the_bucket_where_their_meshes_are(world):
    w = world
    pose_at(w, 0.0, 1.8, -0.15)  # bucket near the ground in front, boom and arm reaching towards the camera
    sc = machine_scene(w)
    sc.place_bodies(w)
    cam = StereoSensor(w.sc.sensors.stereo, sc, np.random.default_rng(0), CTRL_DT, sees_bodies=True).cam
    rays = cam.rays((cam.R, cam.t))
    t, rgb, label = sc.cast_labels(rays, True)
    on_m, on_b = label == MACHINE, label == BUCKET
    assert on_m.sum() > 2000 and on_b.sum() > 500
    # the same rays against the posed machine mesh alone and the bucket's CAD mesh at the bucket's true pose
    t_machine = cast_t(MachineModel(w.model, exclude=(BUCKET_GEOM,)).mesh_at(w.ex.data).scene(), rays)
    R, p = w.ex.bucket_frame()
    bs = o3d.t.geometry.RaycastingScene()
    bs.add_triangles(o3d.core.Tensor((np.asarray(w.bucket.mesh.vertices) @ R.T + p).astype(np.float32)),
                     o3d.core.Tensor(np.asarray(w.bucket.mesh.faces, np.uint32)))
    t_bucket = cast_t(bs, rays)
    t_terrain = cast_t(sc.raycaster(), rays)
    assert np.abs(t[on_m] - t_machine[on_m]).max() < 1e-5   # the depth is the ray/mesh distance (z = 1 rays)
    assert np.abs(t[on_b] - t_bucket[on_b]).max() < 1e-5
    assert np.all(t_terrain[on_m | on_b] > t[on_m | on_b])  # nearest first: the machine hides the ground
    # elsewhere the terrain, as without the bodies
    t0, _, label0 = sc.cast_labels(rays, False)
    ground = label == TERRAIN
    assert np.array_equal(t[ground], t0[ground]) and not np.isin(label0, (MACHINE, BUCKET)).any()
    # textured in the part's colour: enough contrast to match on the yellow boom and arm
    yellow = on_m & (rgb[:, 0] > 1.5 * rgb[:, 2] + 0.05)
    assert yellow.sum() > 500 and rgb[yellow].std(axis=0).max() > 0.02


def test_moving_the_machine_moves_its_hits_and_never_rebuilds_the_terrain(world):
    w = world
    pose_at(w, 0.0, 1.8, -0.15)
    sc = machine_scene(w)
    cam = StereoSensor(w.sc.sensors.stereo, sc, np.random.default_rng(0), CTRL_DT, sees_bodies=True).cam
    rays = cam.rays((cam.R, cam.t))
    sc.place_bodies(w)
    _, _, before = sc.cast_labels(rays, True)
    terrain, version = sc.raycaster(), sc.terrain_version
    mv = sc.machine_version
    w.ex.data.qpos[:] += 0.3 * MOVED_RAD   # a servo's tremor: not a new machine pose
    mujoco.mj_kinematics(w.model, w.ex.data)
    sc.place_machine(w.ex.data)
    assert sc.machine_version == mv
    pose_at(w, 0.25, 1.5, -0.05)          # swung and pulled in
    sc.place_bodies(w)
    t, _, after = sc.cast_labels(rays, True)
    assert sc.machine_version == mv + 1 and sc.raycaster() is terrain and sc.terrain_version == version
    moved = (before == MACHINE) != (after == MACHINE)
    assert moved.sum() > 500
    # where the machine left, the rays reach the ground, at the terrain's own distance
    freed = (before == MACHINE) & (after == TERRAIN)
    assert freed.sum() > 100
    assert np.array_equal(t[freed], cast_t(terrain, rays)[freed])


def test_lidar_sees_the_machine_with_its_paint_reflectivity(world):
    w = world
    pose_at(w, 0.0, 2.0, -0.1)
    sc = machine_scene(w)
    cfg = w.sc.sensors.lidar
    seen = LidarSensor(cfg, sc, np.random.default_rng(0), CTRL_DT, sees_bodies=True)
    plain = LidarSensor(cfg, sc, np.random.default_rng(0), CTRL_DT, sees_bodies=False)
    tr, tr0 = seen.current_trace(w), plain.current_trace(w)
    t_machine = cast_t(MachineModel(w.model, exclude=(BUCKET_GEOM,)).mesh_at(w.ex.data).scene(), seen.lidar.rays)
    on = np.isclose(tr.range, t_machine[tr.index], atol=1e-5)
    assert on.sum() > 20
    assert np.any(tr.reflectivity[on] == PAINT_REFLECTIVITY)
    # the terrain-only LiDAR reaches the ground behind: farther, and no machine reflectivity anywhere
    r0 = dict(zip(tr0.index.tolist(), tr0.range))
    behind = [r0[i] for i in tr.index[on] if i in r0]
    assert behind and np.all(np.asarray(behind) > tr.range[on][np.isin(tr.index[on], list(r0))])
    assert not np.any(tr0.reflectivity == PAINT_REFLECTIVITY)


def test_machine_in_view_off_gives_the_terrain_only_camera(tmp_path):
    sc = load_scenario()
    sc.sensors.machine_in_view = False
    loop = prepare(sc, cameras=True)
    stereo = loop.cameras[0]
    assert stereo.scene.machine is None and not stereo.sees_bodies
    note = stereo.trigger(REFERENCE, 0, 0.0, loop.world)[0]
    assert note.machine_pixels == 0
    lidar = next(s for s in loop.sensors if isinstance(s, LidarSensor))
    assert not lidar.sees_bodies
    sc.sensors.machine_in_view = True
    loop = prepare(sc, cameras=True)
    note = loop.cameras[0].trigger(REFERENCE, 0, 0.0, loop.world)[0]
    assert loop.cameras[0].sees_bodies and note.machine_pixels > 1000


def test_bad_stereo_mode_is_a_one_line_error(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump({"name": "bad", "digs": [{"x": 2.0, "y": 0.0}],
                                 "sensors": {"stereo": {"mode": "always"}}}))
    with pytest.raises(ScenarioError, match=r"sensors\.stereo\.mode: expected one of burst, continuous") as e:
        load_scenario(p)
    assert "\n" not in str(e.value)


SMALL = {"name": "cont", "seed": 4, "terrain": {"x0": -0.5, "y0": -1.5, "size_x": 3.5, "size_y": 3.5},
         "digs": [{"x": 2.05, "y": 0.0, "depth": 0.08, "drag_length": 0.3}], "dump": {"x": 0.3, "y": 1.9},
         "sensors": {"stereo": {"width": 160, "height": 90, "fx": 87.5},
                     "bucket_cam": {"enabled": False}, "lidar": {"enabled": False}}}


def small_run(tmp_path, name: str, **stereo) -> dict:
    raw = json.loads(json.dumps(SMALL))
    raw["sensors"]["stereo"].update(stereo.pop("stereo", {}))
    raw["sensors"].update(stereo)
    p = tmp_path / f"{name}.yaml"
    p.write_text(yaml.safe_dump(raw))
    sc = load_scenario(p)
    out = tmp_path / name
    simulate(sc, out, progress=False)
    frames, events = [], []
    for m in iter_messages(out / "recording.mcap", {STEREO_POINTS, DIG_EVENTS}):
        (events.append((m.t, m.msg.phase)) if m.topic == DIG_EVENTS else frames.append(m.t))
    return {"sc": sc, "frames": np.array(frames), "events": events,
            "truth": json.loads((out / "truth.json").read_text()),
            "height": np.load(out / "truth_terrain.npz")["height"]}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("cont")
    return (small_run(d, "continuous", stereo={"mode": "continuous", "continuous_rate_hz": 2.0}),
            small_run(d, "burst_off", machine_in_view=False))


def test_continuous_mode_publishes_at_its_rate_and_keeps_the_markers_and_bursts(runs):
    cont, burst = runs
    assert [e[1] for e in cont["events"]] == [e[1] for e in burst["events"]]
    assert np.allclose([e[0] for e in cont["events"]], [e[0] for e in burst["events"]])
    # the sensors' draws and the capture mode never touch the physics: the same soil at every dig
    assert np.array_equal(cont["height"], burst["height"])
    ev = cont["events"]
    cfg = cont["sc"].sensors.stereo
    for k, (te, phase) in enumerate(ev):
        t_next = ev[k + 1][0] if k + 1 < len(ev) else np.inf
        inside = cont["frames"][(cont["frames"] >= te - 1e-9) & (cont["frames"] < t_next - 1e-9)]
        if phase in (REFERENCE, CAPTURE):   # the burst alone, as in burst mode
            want = burst["frames"][(burst["frames"] >= te - 1e-9) & (burst["frames"] < t_next - 1e-9)]
            assert len(inside) == cfg.burst_frames and np.allclose(inside, want)
        elif np.isfinite(t_next) and t_next - te > 2.0:   # a dig phase: one frame every 0.5 s while the machine moves
            gaps = np.diff(inside)
            assert len(inside) >= int((t_next - te) / 0.5) - 1 and np.allclose(gaps, 0.5, atol=1e-6)
    assert len(burst["frames"]) == cfg.burst_frames * 2
    est = estimate_recording_size(cont["sc"])
    assert abs(est.frames - len(cont["frames"])) <= 0.1 * len(cont["frames"])


def test_truth_counts_machine_pixels_per_burst(runs):
    cont, burst = runs
    on = [c["machine_pixels"] for c in cont["truth"]["camera_poses"]]
    off = [c["machine_pixels"] for c in burst["truth"]["camera_poses"]]
    assert len(on) == len(off) == 2 and min(on) > 50 and off == [0, 0]
    for c in cont["truth"]["camera_poses"]:   # the existing keys stay
        assert {"kind", "index", "t", "rotation", "position"} <= set(c)
