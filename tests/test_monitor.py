"""`extwin run` on the default scenario against truth; `extwin monitor` reproduces it; `extwin volume`."""
import json

import numpy as np
import pytest

from pipeline.cli import main
from pipeline.monitor import MonitorConfig, monitor

DIG_KEYS = {"index", "ground_volume_m3", "ground_volume_truth_m3", "bank_volume_truth_m3", "ground_volume_sigma_m3",
            "coverage", "bucket_volume_m3", "bucket_volume_truth_m3", "bucket_volume_accumulated_m3",
            "force_index_n", "contact_point", "material"}


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "default"
    assert main(["run", "--out", str(out), "--quiet"]) == 0
    return out, json.loads((out / "metrics.json").read_text())


def test_default_run_within_the_accuracy_target(default_run):
    out, m = default_run
    assert m["scenario"] == "default" and len(m["digs"]) == 5
    prev = 0.0
    for d in m["digs"]:
        assert DIG_KEYS <= set(d)
        truth = d["ground_volume_truth_m3"]
        assert abs(d["ground_volume_m3"] - truth) <= max(0.03 * truth, 0.002), d["index"]
        assert d["within_target"] is True
        assert d["coverage"] >= 0.99
        assert 0 < d["ground_volume_sigma_m3"] < 0.002
        assert d["registration"]["accepted"]
        assert truth > prev  # each dig adds volume
        prev = truth
    for f in ("report.md", "plots/volume_vs_truth.png", "plots/height_difference.png",
              "plots/cloud_before_after.png", "recording.mcap", "truth.json"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "| dig | estimate" in report and report.count("\n| ") >= 6  # header and five digs


def test_monitor_on_the_saved_recording_gives_exactly_the_run_metrics(default_run, tmp_path):
    out, m = default_run
    again = tmp_path / "mon"
    assert main(["monitor", str(out / "recording.mcap"), "--truth", str(out / "truth.json"),
                 "--out", str(again)]) == 0
    m2 = json.loads((again / "metrics.json").read_text())
    m.pop("timing_s"), m2.pop("timing_s")
    assert m2 == m


def test_monitor_without_truth_and_with_a_given_region(default_run, tmp_path, capsys):
    out, _ = default_run
    assert main(["monitor", str(out / "recording.mcap"), "--out", str(tmp_path / "m"),
                 "--region", "1.3,-1.2;2.4,-1.2;2.4,1.2;1.3,1.2"]) == 0
    m = json.loads((tmp_path / "m" / "metrics.json").read_text())
    assert m["dig_region"][0] == [1.3, -1.2]
    assert all("ground_volume_truth_m3" not in d for d in m["digs"])
    assert m["digs"][-1]["ground_volume_m3"] > 0.05


def test_poor_registration_is_reported_not_turned_into_a_volume(default_run):
    out, _ = default_run
    m = monitor(out / "recording.mcap", out / "truth.json", MonitorConfig(min_fitness=1.01))
    for d in m["digs"]:
        assert d["ground_volume_m3"] is None and "rejected" in d["note"]
        assert d["registration"]["accepted"] is False


def test_monitor_bad_recording(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"garbage")
    assert main(["monitor", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "x.mcap" in err
    assert main(["monitor", str(tmp_path / "none.mcap"), "--out", str(tmp_path / "o")]) == 2


def test_monitor_on_a_recording_without_camera_names_the_topic(tmp_path, capsys):
    from sim.recording import RecordingWriter
    w = RecordingWriter(tmp_path / "p.mcap", {"scenario": "p", "dig_region": [[0, 0], [1, 0], [1, 1]]})
    for k in range(3):
        w.pressure(0.01 * k, "/hydraulics/boom/head_pressure", "boom_cylinder", 1e6, 4e8)
    w.close()
    assert main(["monitor", str(tmp_path / "p.mcap"), "--out", str(tmp_path / "o")]) == 2
    assert "/stereo/points" in capsys.readouterr().err


def test_field_log_without_dig_markers(tmp_path):
    """A field rig's log: only the camera extrinsic and clouds; the first cloud is the reference."""
    from sim.frames import optical_frame, quat_from_matrix
    from sim.recording import RecordingWriter
    rng = np.random.default_rng(9)
    R = optical_frame([0.0, -3.0, 3.0], [0.0, 0.0, 0.0], 0.0)
    t = np.array([0.0, -3.0, 3.0])

    def ground(pit: bool) -> np.ndarray:
        xy = rng.uniform(-2.5, 2.5, (300_000, 2))
        z = 0.05 * np.sin(1.3 * xy[:, 0]) * np.cos(0.9 * xy[:, 1]) + rng.normal(0, 0.003, len(xy))
        if pit:
            z -= np.where((np.abs(xy[:, 0]) < 0.4) & (np.abs(xy[:, 1]) < 0.3), 0.2, 0.0)  # 0.8 x 0.6 x 0.2 = 0.096 m3
        return np.column_stack([xy, z])

    w = RecordingWriter(tmp_path / "field.mcap", {})  # no scenario, no dig region in the metadata
    w.tf(0.0, [("world", "stereo_left_optical", t, quat_from_matrix(R))], static=True)
    for k, pit in enumerate((False, True)):
        p_world = ground(pit)
        w.pointcloud(1.0 + k, "/stereo/points", "stereo_left_optical", (p_world - t) @ R, None)
    w.close()
    out = tmp_path / "out"
    assert main(["monitor", str(tmp_path / "field.mcap"), "--out", str(out),
                 "--region=-0.8,-0.7;0.8,-0.7;0.8,0.7;-0.8,0.7"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["digs"]) == 1
    assert m["digs"][0]["ground_volume_m3"] == pytest.approx(0.096, rel=0.02)
    # and without a region it says what is missing
    assert main(["monitor", str(tmp_path / "field.mcap"), "--out", str(tmp_path / "o2")]) == 2
