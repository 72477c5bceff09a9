"""Issue 7, input classes of the scenario file: non-finite numbers (1), camera geometry (2), new materials (3),
names that are not paths (10), the recording size guard (12) and a property test of the loader (15).

Every bad scenario ends with one line naming the file and the key, exit code 2, nothing written.
"""
import copy
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import SHORT, write_scenario
from pipeline.cli import main
from sim import (RecordingEstimate, Scenario, ScenarioError, estimate_recording_size, load_scenario,
                 schema_rows)

NAN, INF = float("nan"), float("inf")


def sim_cli(capsys, path, out, *extra):
    code = main(["sim", str(path), "--out", str(out), "--quiet", *extra])
    return code, capsys.readouterr().err.strip()


def refused(tmp_path, capsys, data, key):
    path = write_scenario(tmp_path / "bad.yaml", data)
    code, err = sim_cli(capsys, path, tmp_path / "out")
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    assert str(path) in err and key in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()
    return err


def at(path):
    """A mutation setting the value at a dotted/indexed path of SHORT, e.g. 'sensors.stereo.position[0]'."""
    parts = [int(p) if p.isdigit() else p for p in path.replace("[", ".").replace("]", "").split(".")]

    def set_(value):
        def mutate(d):
            node = d
            for p in parts[:-1]:
                if isinstance(p, str):
                    node = node.setdefault(p, {})
                else:
                    node = node[p]
            node[parts[-1]] = value
        return mutate
    return set_


def short(**extra):
    d = copy.deepcopy(SHORT)
    d.update(copy.deepcopy(extra))
    return d


REGION = [[1.5, -0.6], [2.5, -0.6], [2.5, 0.8], [1.5, 0.8]]


# -- 1. non-finite numbers, numeric strings ----------------------------------------------------------------
@pytest.mark.parametrize("key, value, extra", [
    ("terrain.cell", NAN, {}),
    ("terrain.size_x", INF, {}),
    ("terrain.roughness", NAN, {}),
    ("terrain.ground_z", -INF, {}),
    ("terrain.x0", 10 ** 400, {}),                      # an integer beyond any float
    ("sensors.stereo.rate_hz", NAN, {}),
    ("sensors.stereo.position[0]", NAN, {"sensors": {"stereo": {"position": [3.0, 0.0, 2.4]}}}),
    ("sensors.lidar.rpy_deg[2]", -INF, {"sensors": {"lidar": {"rpy_deg": [0.0, 15.0, 60.0]}}}),
    ("digs[0].x", NAN, {}),
    ("piles[0].height", INF, {}),
    ("terrain.segments[0].x[1]", NAN, {}),
    ("dig_region[1][0]", INF, {"dig_region": REGION}),
    ("materials.sand.density", NAN, {"materials": {"sand": {"density": 1600.0}}}),
    ("materials.sand.color[1]", NAN, {"materials": {"sand": {"color": [0.5, 0.5, 0.5]}}}),
    ("seed", INF, {}),
    ("sensors.stereo.width", NAN, {}),
    ("terrain.cell", "abc", {}),                        # a string that is no number is still refused
    ("terrain.cell", "nan", {}),
    ("sensors.stereo.position[1]", "1e6x", {"sensors": {"stereo": {"position": [3.0, 0.0, 2.4]}}}),
    ("dig_region[0]", 1.5, {"dig_region": REGION}),     # a point that is not [x, y]
    ("materials.sand.density", [1.0], {"materials": {"sand": {"density": 1600.0}}}),
])
def test_non_finite_or_non_numbers_are_one_line_errors_naming_the_key(tmp_path, capsys, key, value, extra):
    data = short(**extra)
    at(key)(value)(data)
    refused(tmp_path, capsys, data, key)


def test_yaml_1_1_exponent_strings_are_numbers(tmp_path):
    """YAML 1.1 reads 1e6 and 2e-2 as strings: for a numeric key they are the numbers they look like."""
    text = yaml.safe_dump(SHORT, sort_keys=False) + (
        "sensors: {pressure_noise_pa: 2e4, stereo: {position: [3e0, 0, 24e-1], burst_frames: 3e0}}\n"
        "materials: {sand: {density: 1.6e3, cohesion: 1e3}}\n")
    text = text.replace("seed: 7", "seed: 7e0")
    p = tmp_path / "exp.yaml"
    p.write_text(text)
    assert isinstance(yaml.safe_load("a: 1e6")["a"], str)  # what the YAML library does
    sc = load_scenario(p)
    assert sc.seed == 7 and isinstance(sc.seed, int)
    assert sc.sensors.pressure_noise_pa == 2e4
    assert sc.sensors.stereo.position == [3.0, 0.0, 2.4]
    assert sc.sensors.stereo.burst_frames == 3
    assert sc.materials["sand"] == {"density": 1600.0, "cohesion": 1000.0}


# -- 2. camera geometry --------------------------------------------------------------------------------
@pytest.mark.parametrize("stereo, key", [
    ({"position": [NAN, 0.0, 2.4]}, "sensors.stereo.position[0]"),
    ({"look_at": [1.9, INF, -0.4]}, "sensors.stereo.look_at[1]"),
    ({"position": [1.9, 0.0, -0.4], "look_at": [1.9, 0.0, -0.4]}, "sensors.stereo.look_at"),
    ({"position": [1.9, 0.0, 2.0], "look_at": [1.9, 0.0, 1.99]}, "sensors.stereo.look_at"),
    ({"roll_deg": NAN}, "sensors.stereo.roll_deg"),
])
def test_degenerate_camera_mounts_are_refused_at_validation(tmp_path, capsys, stereo, key):
    data = short(sensors={"stereo": stereo})
    refused(tmp_path, capsys, data, key)


@pytest.mark.parametrize("bucket_cam, key, words", [
    ({"look_at": [3.0, -2.0, 0.2]}, "sensors.bucket_cam", "outside the camera's view"),
    ({"max_range": 0.8}, "sensors.bucket_cam", "beyond sensors.bucket_cam.max_range"),
    ({"show_holds": [[40.0, 15.0]], "show_reach": 2.9, "show_height": 2.5}, "sensors.bucket_cam.show_holds[0]",
     "cannot reach"),
    ({"show_holds": [[40.0, 60.0]]}, "sensors.bucket_cam.show_holds[0]", "pour out"),
    ({"show_holds": []}, "sensors.bucket_cam.show_holds", "1 to 4"),
    ({"show_holds": [[40.0]]}, "sensors.bucket_cam.show_holds[0]", "2 numbers"),
    ({"enabled": "yes"}, "sensors.bucket_cam.enabled", "true or false"),
    ({"position": [1.19, 0.91, 0.25]}, "sensors.bucket_cam.look_at", "optical axis"),
    ({"mount": "roof"}, "sensors.bucket_cam.mount", "post, arm"),
    ({"mount": "arm", "arm_look_at": [0.0, 0.0, 0.3]}, "sensors.bucket_cam.arm_look_at", "optical axis"),
    ({"mount": "arm", "arm_look_at": [0.8, 0.9, 0.5]}, "sensors.bucket_cam", "aim sensors.bucket_cam.arm_look_at"),
])
def test_bucket_camera_that_cannot_see_the_show_is_refused(tmp_path, capsys, bucket_cam, key, words):
    err = refused(tmp_path, capsys, short(sensors={"bucket_cam": bucket_cam}), key)
    assert words in err, err


def test_bucket_camera_can_be_switched_off(tmp_path):
    from sim.scenario import load_scenario as load
    sc = load(write_scenario(tmp_path / "s.yaml", short(sensors={"bucket_cam": {"enabled": False,
                                                                               "look_at": [3.0, -2.0, 0.2]}})))
    assert sc.sensors.bucket_cam.enabled is False  # an unused camera's mount is not checked


def test_optical_frame_defined_for_a_vertical_axis_and_refused_when_degenerate():
    from sim.frames import optical_frame
    R = optical_frame([2.0, 0.0, 2.0], [2.0, 0.0, -0.4], 10.0)  # straight down: still a proper rotation
    assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(R[:, 2], [0, 0, -1])
    for pos, look in (([1, 2, 3], [1, 2, 3]), ([NAN, 0, 0], [1, 0, 0]), ([0, 0, 0], [INF, 0, 0])):
        with pytest.raises(ValueError):
            optical_frame(pos, look, 0.0)


def test_vertical_camera_scenario_loads(tmp_path):
    sc = load_scenario(write_scenario(tmp_path / "v.yaml", short(
        sensors={"stereo": {"position": [2.0, 0.0, 2.5], "look_at": [2.0, 0.0, -0.4]}})))
    assert sc.sensors.stereo.position == [2.0, 0.0, 2.5]


# -- 3. new materials need every key ---------------------------------------------------------------------
@pytest.mark.parametrize("materials, key, says", [
    ({"clay": {"density": 1600.0}}, "materials.clay", "missing: swell, cohesion"),
    ({"clay": {k: 1.0 for k in ("density", "swell", "cohesion", "friction_deg", "wall_friction_deg",
                                "repose_deg", "reflectivity", "texture_contrast")}}, "materials.clay", "missing: color"),
    ({"sand": {"density": 0.0}}, "materials.sand.density", "out of range"),
    ({"sand": {"swell": 0.5}}, "materials.sand.swell", "out of range"),
    ({"sand": {"repose_deg": 95.0}}, "materials.sand.repose_deg", "out of range"),
    ({"sand": {"color": [0.1, 0.2]}}, "materials.sand.color", "3 numbers"),
    ({"sand": 3}, "materials.sand", "mapping"),
    ({7: {"density": 1600.0}}, "materials.7", "name"),
])
def test_material_overrides_say_what_is_wrong(tmp_path, capsys, materials, key, says):
    err = refused(tmp_path, capsys, short(materials=materials), key)
    assert says in err


def test_a_complete_new_material_and_a_partial_override_load(tmp_path):
    from sim.soil import MATERIAL_KEYS
    clay = {k: 1.0 for k in MATERIAL_KEYS}
    clay.update(density=1600.0, swell=1.2, repose_deg=35.0, color=[0.5, 0.4, 0.3])
    data = short(materials={"clay": clay, "sand": {"density": 1650.0}})
    data["piles"][0]["material"] = "clay"
    sc = load_scenario(write_scenario(tmp_path / "clay.yaml", data))
    assert sc.materials["sand"] == {"density": 1650.0}


# -- 10. names are not paths -------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["../../../x", "", "a/b", "/abs", ".", "..", ".hidden", "two\nlines", "x" * 65,
                                  "with space"])
def test_names_that_are_not_plain_file_names_are_refused(tmp_path, capsys, monkeypatch, name):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    path = write_scenario(tmp_path / "bad.yaml", short(name=name))
    code = main(["run", str(path), "--quiet"])  # no --out: the default folder runs/<name>
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and str(path) in err and "name" in err, err
    assert list(work.iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["bad.yaml", "work"]


def test_plain_names_are_accepted(tmp_path):
    for name in ("default", "scenario_1", "site-3.b", "7"):
        assert load_scenario(write_scenario(tmp_path / "ok.yaml", short(name=name))).name == name


# -- 12. recording size guard --------------------------------------------------------------------------------
@pytest.mark.parametrize("extra, says", [
    ({"sensors": {"stereo": {"width": 4096, "height": 4096, "burst_frames": 100}}}, "GB"),
    ({"limits": {"max_recording_gb": 0.01}}, "0.01 GB"),
    ({"sensors": {"stereo": {"width": 2048, "height": 2048, "burst_frames": 20}}}, "--allow-large"),
])
def test_a_recording_estimated_above_the_limit_is_refused_before_the_run(tmp_path, capsys, extra, says):
    err = refused(tmp_path, capsys, short(**extra), "limits.max_recording_gb")
    assert says in err and "--allow-large" in err


def test_recording_estimate_matches_the_measured_default():
    """The default run (5 digs, 640 x 360, 3 frames a burst, two bucket-camera holds a dig, the LiDAR at 10 Hz)
    wrote 364.6 MB in 175.4 s of simulated time, 242.2 MB of it in 1754 LiDAR scans (122.4 MB without them);
    without the bucket camera and the LiDAR 82.3 MB in 149 s. The estimate is an upper bound (every pixel a point,
    the duration rounded up) within 1.6x of what was written."""
    est = estimate_recording_size(load_scenario())
    assert isinstance(est, RecordingEstimate)
    assert 0.365 <= est.gb <= 0.58
    simulated_s = est.duration_s  # simulated seconds of the run, not a wall-clock timing
    assert 175 <= simulated_s <= 200
    assert est.frames == 18 + 5 * 2 * 3
    assert 1754 <= est.scans <= 2000 and 0.242 <= est.lidar_bytes / 1e9 <= 0.30
    no_show = load_scenario()
    no_show.sensors.bucket_cam.enabled = False
    no_show.sensors.lidar.enabled = False
    est = estimate_recording_size(no_show)
    simulated_s = est.duration_s  # simulated seconds, not a wall-clock timing
    assert 0.082 <= est.gb <= 0.11 and 149 <= simulated_s <= 180 and est.frames == 18
    big = load_scenario()
    big.sensors.stereo.width = big.sensors.stereo.height = 4096
    big.sensors.stereo.burst_frames = 100
    assert estimate_recording_size(big).gb > 25  # the "about 30 GB"


def test_size_guard_in_simulate_and_its_override(tmp_path):
    from sim import simulate
    from sim.scenario import CONTROL_HZ
    from sim.world import CTRL_DT
    assert CONTROL_HZ * CTRL_DT == pytest.approx(1.0)  # the estimate's tick is the world's
    sc = load_scenario()
    sc.limits.max_recording_gb = 0.01
    with pytest.raises(ScenarioError, match="limits.max_recording_gb"):
        simulate(sc, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    from pipeline import cli
    ns = type("Args", (), {"scenario": None, "seed": None, "allow_large": True})
    assert cli._scenario(ns).limits.max_recording_gb == 2.0  # --allow-large: no check


def test_import_sim_exposes_the_estimate_without_mujoco():
    import subprocess
    import sys
    code = ("import sys, sim; sim.estimate_recording_size(sim.load_scenario()); "
            "assert 'mujoco' not in sys.modules and 'open3d' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


# -- 15. property test: any YAML-ish input ends in a Scenario or in one ScenarioError line ----------------------
SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 30, 10 ** 30),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
                    st.sampled_from(["1e6", "2e-2", "-3", ".5", "nan", "inf", "abc", "1e400", "", " 7 "]))
VALUES = st.recursive(SCALARS, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                      st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                      max_leaves=12)
KEYS = sorted({k for k, *_ in schema_rows()})


def _put(d: dict, key: str, value) -> None:
    """Set a schema key (e.g. 'digs[].depth', 'sensors.stereo.fx') in a SHORT-like mapping."""
    node = d
    parts = key.split(".")
    for p in parts[:-1]:
        if p.endswith("[]"):
            lst = node.get(p[:-2])
            if not isinstance(lst, list) or not lst or not isinstance(lst[0], dict):
                node[p[:-2]] = lst = [{}]
            node = lst[0]
        else:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
    last = parts[-1][:-2] if parts[-1].endswith("[]") else parts[-1]
    node[last] = value


@st.composite
def scenarios(draw):
    """SHORT with a few schema keys set to arbitrary values, or an arbitrary mapping."""
    if draw(st.integers(0, 4)) == 0:
        return draw(VALUES)
    d = copy.deepcopy(SHORT)
    for key in draw(st.lists(st.sampled_from(KEYS), min_size=1, max_size=4)):
        _put(d, key, draw(VALUES))
    return d


def _load_text(text: str):
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "fuzz.yaml"
        p.write_text(text)
        try:
            return load_scenario(p)
        except ScenarioError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg and "\r" not in msg, msg
            assert msg.startswith(str(p)), msg
            return exc


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_loader_ends_in_a_scenario_or_one_error_line(data):
    out = _load_text(yaml.safe_dump(data, sort_keys=False, allow_unicode=True))
    if isinstance(out, Scenario):
        t = out.terrain
        assert all(math.isfinite(v) for v in (t.x0, t.y0, t.size_x, t.size_y, t.cell, t.ground_z, t.roughness))
        assert out.name and "/" not in out.name


@settings(max_examples=100, deadline=None)
@given(st.text(alphabet="{}[]:,-#&*!|>'\"%@` \n\tab1e.9", max_size=60))
def test_loader_on_arbitrary_text(text):
    _load_text(text)


@pytest.mark.parametrize("stereo, says", [
    ({"max_range": 0.5}, "beyond sensors.stereo.max_range"),
    ({"look_at": [1.9, 0.0, 100.0]}, "outside the camera's view"),
    ({"position": [1e6, 0.0, 1.0]}, "beyond sensors.stereo.max_range"),
    ({"look_at": [1.9, 3.0, -0.4]}, "outside the camera's view"),
])
def test_a_camera_that_cannot_see_the_digs_is_refused_before_the_run(tmp_path, stereo, says):
    from sim import ScenarioError, load_scenario
    path = tmp_path / "cam.yaml"
    path.write_text(yaml.safe_dump({"digs": [{"x": 2.0, "y": 0.0}], "sensors": {"stereo": stereo}}))
    with pytest.raises(ScenarioError, match=says) as e:
        load_scenario(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("what", ["scenario", "sweep", "topic map", "machine table"])
def test_every_yaml_file_is_read_with_the_same_one_line_errors(tmp_path, what):
    """The four readers share perception.files.read_yaml: each bad file names itself and what is wrong."""
    from pipeline.logs import TopicMap
    from pipeline.sweep import load_sweep
    from perception.machine import Machine
    from sim import ScenarioError, load_scenario
    from pipeline.recording import RecordingError
    from pipeline.sweep import SweepError
    load, err = {"scenario": (load_scenario, ScenarioError), "sweep": (load_sweep, SweepError),
                 "topic map": (TopicMap.load, RecordingError), "machine table": (Machine.load, ValueError)}[what]
    bad = tmp_path / "bad.yaml"
    cases = [(tmp_path / "absent.yaml", f"absent.yaml: no such {what} file"), (tmp_path, "not a regular file")]
    for path, says in cases + [("broken", "bad.yaml: not valid YAML at line 2"), ("bytes", "bad.yaml: cannot read the"),
                               ("big", "is too large for a")]:
        if path == "broken":
            bad.write_text("a: 1\n  b: [\n")
        elif path == "bytes":
            bad.write_bytes(b"a: \xff\xfe\n")
        elif path == "big":
            bad.write_text("# " + "x" * 1_000_001 + "\n")
        with pytest.raises(err) as exc:
            load(bad if isinstance(path, str) else path)
        msg = str(exc.value)
        assert says in msg and "\n" not in msg, msg
