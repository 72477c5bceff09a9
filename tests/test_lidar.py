"""The VLP-16-like LiDAR (sim/sensors/lidar.py): beams, range noise, the intensity model and its inversion,
quantisation, the PointCloud2 it records, seeded reproducibility, and what the default mount sees."""
import copy
import math

import numpy as np
import pytest

from conftest import write_scenario
from perception.contract import LIDAR_FRAME, LIDAR_POINTS, TF_STATIC
from sim.frames import rpy_matrix
from sim.recording import LidarCloudMsg, RecordingWriter, TfMsg
from sim.scenario import Lidar as LidarConfig
from sim.scenario import ScenarioError, Segment, Terrain, load_scenario
from sim.scene import Scene
from sim.sensors.lidar import Lidar, LidarSensor, Trace
from sim.soil import load_materials
from sim.terrain import build_soil

MATERIALS = load_materials()
RHO = {m.name: m.reflectivity for m in MATERIALS}


def flat_sensor(cfg: LidarConfig, seed: int = 0, segments=(), z: float = 0.0) -> LidarSensor:
    """A LiDAR over a flat 10 x 10 m ground at height z (natural ground 1 unless segments say otherwise)."""
    t = Terrain(x0=-5.0, y0=-5.0, size_x=10.0, size_y=10.0, cell=0.05, ground_z=z, roughness=0.0,
                segments=list(segments))
    soil = build_soil(t, [], MATERIALS, np.random.default_rng(0))
    return LidarSensor(cfg, Scene(soil, MATERIALS, np.random.default_rng(1)), np.random.default_rng(seed), 0.01)


def down(height: float = 2.0, **kw) -> LidarConfig:
    """A LiDAR at (0, 0, height) with its x axis straight down: the rings sweep the ground from nadir outwards."""
    return LidarConfig(position=[0.0, 0.0, height], rpy_deg=[0.0, 90.0, 0.0], **kw)


def world_dirs(cfg: LidarConfig, xyz: np.ndarray) -> np.ndarray:
    """Unit beam directions in world of points in the lidar frame (what a user gets from /tf_static)."""
    p = xyz.astype(float)
    return (p / np.linalg.norm(p, axis=1, keepdims=True)) @ rpy_matrix(cfg.rpy_deg).T


# --- beam geometry ---------------------------------------------------------------------------------------
def test_sixteen_rings_two_degrees_apart_and_a_fifth_of_a_degree_in_azimuth():
    li = Lidar(LidarConfig())
    assert li.n_az == 1800 and li.n_rays == 1800 * 16
    el = np.degrees(np.arcsin(li.dirs[:, 2]))
    az = np.degrees(np.arctan2(li.dirs[:, 1], li.dirs[:, 0])) % 360.0
    rings = np.unique(li.ring)
    assert rings.tolist() == list(range(16))
    for r in rings:  # each ring one elevation, -15 + 2 r deg
        assert np.allclose(el[li.ring == r], -15.0 + 2.0 * r, atol=1e-9)
    # the VLP-16's firing order: laser ids 0, 1, 2, 3 ... at -15, +1, -13, +3 ... deg
    assert np.allclose(li.elevation_deg[:4], [-15.0, 1.0, -13.0, 3.0])
    a = az.reshape(1800, 16)
    assert np.allclose(a[:, 0], a[:, 15]) and np.allclose(np.diff(a[:, 0]), 0.2, atol=1e-9)
    # time: firing k at k/1800 of the 0.1 s revolution, 2.304 us per laser id within a firing
    t = li.time.reshape(1800, 16).astype(float)
    assert t[0, 0] == 0.0 and t[-1, -1] < 0.1
    assert np.allclose(t[1, 0] - t[0, 0], 0.1 / 1800, rtol=1e-5)
    assert np.allclose(np.diff(t[0]), 2.304e-6, rtol=1e-3)


def test_ring_of_a_return_matches_its_elevation():
    cfg = down()
    s = flat_sensor(cfg)
    xyz, _, ring, _ = s.lidar.measure(s.current_trace(), s.rng)
    el = np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))
    assert np.allclose(el, -15.0 + 2.0 * ring, atol=1e-3)
    assert ring.dtype == np.uint16


# --- range -----------------------------------------------------------------------------------------------
def test_range_noise_against_the_true_distance_to_a_flat_ground():
    cfg = down(2.0)
    s = flat_sensor(cfg, seed=5)
    xyz, _, _, _ = s.lidar.measure(s.current_trace(), s.rng)
    d = world_dirs(cfg, xyz)
    true = (0.0 - 2.0) / d[:, 2]  # the beam from (0, 0, 2) meets z = 0 here, independent of the ray caster
    err = np.linalg.norm(xyz.astype(float), axis=1) - true
    n = len(err)
    assert n > 10_000
    assert abs(err.mean()) < 4 * 0.03 / math.sqrt(n)
    assert err.std() == pytest.approx(0.03, rel=4 / math.sqrt(2 * n))  # 4 standard errors of a std
    # the noise is along the beam only: the world points lie on the beams from the mount
    w = xyz.astype(float) @ rpy_matrix(cfg.rpy_deg).T + cfg.position
    off = np.cross(w - cfg.position, d)
    assert np.abs(off).max() < 1e-5


def test_returns_beyond_max_range_are_dropped():
    near = flat_sensor(down(2.0, max_range_m=3.0))
    xyz, *_ = near.lidar.measure(near.current_trace(), near.rng)
    r_true = near.current_trace().range
    assert r_true.max() <= 3.0 and len(xyz) > 1000
    far = flat_sensor(down(2.0))
    assert len(far.current_trace().range) > len(r_true)


# --- intensity -------------------------------------------------------------------------------------------
def two_materials(cfg):
    """Sand where y < 0, soil where y > 0: the same beam geometry over both (the pattern is symmetric in y)."""
    segs = [Segment(material="sand", x=[-5.0, 5.0], y=[-5.0, -0.05]),
            Segment(material="soil", x=[-5.0, 5.0], y=[0.05, 5.0])]
    s = flat_sensor(cfg, seed=3, segments=segs)
    xyz, inten, _, _ = s.lidar.measure(s.current_trace(), s.rng)
    w = xyz.astype(float) @ rpy_matrix(cfg.rpy_deg).T + cfg.position
    cos = np.abs(world_dirs(cfg, xyz)[:, 2])  # flat ground: the normal is z
    return w, inten.astype(float), cos, np.linalg.norm(xyz.astype(float), axis=1)


def test_intensity_orders_materials_by_reflectivity_and_falls_with_incidence():
    cfg = down(2.0, intensity_ref_range_m=100.0)  # no range falloff here: g = 1 within 100 m
    w, inten, cos, _ = two_materials(cfg)
    sand, soil = w[:, 1] < -0.2, w[:, 1] > 0.2
    assert inten[sand].mean() > 3 * inten[soil].mean()
    for mask, name in ((sand, "sand"), (soil, "soil")):
        corrected = inten[mask] / cos[mask]
        steep, grazing = mask & (cos > 0.9), mask & (cos > 0.35) & (cos < 0.55)
        assert steep.sum() > 500 and grazing.sum() > 500
        # Lambertian: the raw reading falls with cos(incidence); divided by it, the reflectivity comes back
        assert inten[grazing].mean() / inten[steep].mean() == pytest.approx(
            cos[grazing].mean() / cos[steep].mean(), rel=0.08)
        assert np.mean(inten[steep] / cos[steep]) == pytest.approx(RHO[name], abs=1.0)
        assert np.median(corrected) == pytest.approx(RHO[name], abs=2.0)


def test_range_falloff_is_inverse_square_beyond_the_reference_and_flat_within():
    cfg = down(1.5, intensity_ref_range_m=2.0)
    w, inten, cos, r = two_materials(cfg)
    sand = w[:, 1] < -0.2
    g = np.minimum(1.0, (2.0 / r) ** 2)
    near, far = sand & (r < 1.9), sand & (r > 2.6) & (r < 3.5)
    assert near.sum() > 500 and far.sum() > 500
    for m in (near, far):  # inverted with the documented model, both read the sand's reflectivity
        assert np.mean(inten[m] / (cos[m] * g[m])) == pytest.approx(RHO["sand"], abs=2.0)
    assert inten[far].mean() < 0.5 * inten[near].mean()


def test_intensity_is_quantised_to_integers_within_0_255():
    s = flat_sensor(down(2.0, intensity_sigma=20.0), segments=[Segment(material="soil", x=[-5, 5], y=[-5, 5])])
    _, inten, _, _ = s.lidar.measure(s.current_trace(), s.rng)
    assert inten.dtype == np.float32
    assert np.all(inten == np.rint(inten)) and inten.min() == 0.0 and inten.max() <= 255.0
    n = 50
    hot = Trace(np.arange(n), np.full(n, 2.0), np.ones(n), np.full(n, 100.0), np.full(n, 400.0))
    _, inten, _, _ = s.lidar.measure(hot, np.random.default_rng(0))
    assert np.all(inten == 255.0)


# --- reproducibility, the scene following the soil --------------------------------------------------------
def test_seeded_scans_are_reproducible_and_seeds_differ():
    a = [flat_sensor(down(), seed=k) for k in (11, 11, 12)]
    scans = [s.read(None, 0.0)[0] for s in a]
    assert np.array_equal(scans[0].xyz, scans[1].xyz) and np.array_equal(scans[0].intensity, scans[1].intensity)
    assert not np.array_equal(scans[0].xyz, scans[2].xyz)
    assert np.array_equal(scans[0].ring, scans[2].ring)  # the same returns, other noise


def test_a_scan_follows_the_soil_as_it_changes():
    s = flat_sensor(down(2.0, range_sigma_m=0.0))
    before = s.current_trace()
    soil = s.scene.soil
    jj, ii = np.nonzero(np.ones(soil.shape, bool))
    soil.deposit(jj, ii, np.full(len(jj), 0.1), float(0.1 * soil.cell_area * len(jj) * MATERIALS[0].loose_density),
                 0)
    after = s.current_trace()
    assert s.trace_count == 2
    common, ib, ia = np.intersect1d(before.index, after.index, return_indices=True)
    assert len(common) > 5000
    assert np.median(before.range[ib] - after.range[ia]) > 0.05  # the ground came 0.1 m closer: ranges shrink
    assert np.isclose(np.median(after.reflectivity), MATERIALS[0].reflectivity)  # the new top material


# --- the recorded message ---------------------------------------------------------------------------------
def write_scan(path, n=500, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(0, 3, (n, 3)).astype(np.float32)
    inten = rng.integers(0, 256, n).astype(np.float32)
    ring = rng.integers(0, 16, n).astype(np.uint16)
    tm = np.sort(rng.uniform(0, 0.1, n)).astype(np.float32)
    w = RecordingWriter(path, {"scenario": "lidar-test"})
    w.write_message(TfMsg(0.0, [("world", LIDAR_FRAME, np.array([3.0, 0.0, 2.6]), np.array([1.0, 0, 0, 0]))],
                          static=True))
    w.write_message(LidarCloudMsg(0.5, LIDAR_POINTS, LIDAR_FRAME, xyz, inten, ring, tm))
    w.write_message(LidarCloudMsg(0.6, LIDAR_POINTS, LIDAR_FRAME, np.zeros((0, 3), np.float32),
                                  np.zeros(0), np.zeros(0, np.uint16), np.zeros(0)))
    w.close()
    return xyz, inten, ring, tm


def decode(msg) -> np.ndarray:
    """A structured array of a PointCloud2 from its declared fields (the reader's, not the writer's, layout)."""
    types = {7: "<f4", 4: "<u2", 2: "u1"}
    dt = np.dtype({"names": [f.name for f in msg.fields], "formats": [types[f.datatype] for f in msg.fields],
                   "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    return np.frombuffer(bytes(msg.data), dt, count=msg.width * msg.height)


def check_fields(msg, want):
    xyz, inten, ring, tm = want
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "ring", "time"]
    assert [f.datatype for f in msg.fields] == [7, 7, 7, 7, 4, 7]
    assert [f.offset for f in msg.fields] == [0, 4, 8, 12, 16, 18] and msg.point_step == 22
    assert msg.height == 1 and msg.width == len(xyz) and msg.header.frame_id == LIDAR_FRAME
    a = decode(msg)
    assert np.array_equal(np.stack([a["x"], a["y"], a["z"]], 1), xyz)
    assert np.array_equal(a["intensity"], inten) and np.array_equal(a["ring"], ring)
    assert np.array_equal(a["time"], tm)


def test_pointcloud2_fields_read_back_with_the_independent_and_the_project_reader(tmp_path):
    from mcap_ros2.reader import read_ros2_messages

    from pipeline.recording import iter_messages
    path = tmp_path / "lidar.mcap"
    want = write_scan(path)
    ind = [m.ros_msg for m in read_ros2_messages(str(path), topics=[LIDAR_POINTS])]
    assert len(ind) == 2 and ind[1].width == 0
    check_fields(ind[0], want)
    own = [m.msg for m in iter_messages(path, {LIDAR_POINTS})]
    assert len(own) == 2 and own[1].width == 0
    check_fields(own[0], want)


def test_a_short_run_records_scans_at_10_hz_in_the_lidar_frame_of_tf_static(short_run):
    from pipeline.recording import iter_messages
    path = short_run["dir"] / "recording.mcap"
    stamps, mounts = [], []
    for m in iter_messages(path, {LIDAR_POINTS, TF_STATIC}):
        if m.topic == TF_STATIC:
            mounts += [t for t in m.msg.transforms if t.child_frame_id == LIDAR_FRAME]
        else:
            stamps.append(m.t)
            last = m.msg
    assert len(mounts) == 1
    tr = mounts[0].transform.translation
    assert [tr.x, tr.y, tr.z] == LidarConfig().position
    assert len(stamps) > 100 and np.allclose(np.diff(stamps[1:]), 0.1, atol=1e-6)  # on the 10 Hz grid after the first
    a = decode(last)
    assert len(a) > 3000 and a["ring"].max() <= 15 and a["time"].max() < 0.1


# --- the scenario keys ------------------------------------------------------------------------------------
@pytest.mark.parametrize("lidar, key", [
    ({"fov_deg": [15.0, -15.0]}, "sensors.lidar.fov_deg"),
    ({"fov_deg": [-95.0, 15.0]}, "sensors.lidar.fov_deg"),
    ({"azimuth_step_deg": 0.01, "channels": 128}, "sensors.lidar.azimuth_step_deg"),
    ({"enabled": "yes"}, "sensors.lidar.enabled"),
    ({"rate_hz": 0.0}, "sensors.lidar.rate_hz"),
])
def test_bad_lidar_keys_are_one_line_errors(tmp_path, lidar, key):
    from conftest import SHORT
    data = copy.deepcopy(SHORT)
    data["sensors"] = {"lidar": lidar}
    with pytest.raises(ScenarioError) as e:
        load_scenario(write_scenario(tmp_path / "bad.yaml", data))
    assert key in str(e.value) and "\n" not in str(e.value)


# --- what the default mount sees -------------------------------------------------------------------------
def coverage(cell: float) -> float:
    """Fraction of the default scenario's default dig region's cells (of size cell, m) that one scan of the
    default mount hits on the scenario's initial ground (noise-free hits: what the beams reach)."""
    from perception.kinematics import Linkage
    from perception.machine import Machine
    from sim.run import default_dig_region
    from sim.world import seed_streams
    sc = load_scenario()
    mats = load_materials(overrides=sc.materials)
    soil = build_soil(sc.terrain, sc.piles, mats, np.random.default_rng(seed_streams(sc.seed)["terrain"]))
    s = LidarSensor(sc.sensors.lidar, Scene(soil, mats, np.random.default_rng(0)), np.random.default_rng(0), 0.01)
    tr = s.current_trace()
    rays = s.lidar.rays[tr.index].astype(float)
    w = rays[:, :3] + rays[:, 3:] * tr.range[:, None]
    (x0, y0), (x1, y1) = np.min(default_dig_region(Linkage.from_machine(Machine.load()), sc.digs), 0), \
        np.max(default_dig_region(Linkage.from_machine(Machine.load()), sc.digs), 0)
    nx, ny = int(np.ceil((x1 - x0) / cell - 1e-9)), int(np.ceil((y1 - y0) / cell - 1e-9))
    i, j = np.floor((w[:, 0] - x0) / cell).astype(int), np.floor((w[:, 1] - y0) / cell).astype(int)
    k = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    return len(np.unique(j[k] * nx + i[k])) / (nx * ny)


def test_default_mount_covers_the_dig_region():
    """A fixed 16-ring scanner draws 16 curves over the ground: in the 1.1 x 2.4 m default region no ring can
    cross more than ~2.6 m of it, so one scan (and every scan of a capture: the mount and its rays stay put)
    reaches at most ~16 x 2.6 / 0.02 = 2100 of its 6655 2-cm cells (~30 %). The default mount reaches 18 % of the
    2 cm cells and 97 % of 10 cm cells: the rings lie <= 10 cm apart over the whole region."""
    assert coverage(0.10) >= 0.95
    assert coverage(0.02) >= 0.16
