"""`extwin run` on the default scenario against truth; `extwin monitor` reproduces it (field logs and the
stages themselves: test_pipeline_*.py)."""
import json

import pytest

from perception.contract import DIG_KEYS, GROUND_VOLUME
from pipeline.cli import main
from pipeline.monitor import MonitorConfig, monitor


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
        assert set(DIG_KEYS) <= set(d)
        truth = d["ground_volume_truth_m3"]
        assert GROUND_VOLUME.within(d["ground_volume_m3"], truth), d["index"]
        assert d["within_target"] is True
        assert d["coverage"] >= 0.99
        assert 0 < d["ground_volume_sigma_m3"] < GROUND_VOLUME.abs  # the noise alone stays within the target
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
    assert not [k for d in m["digs"] for k in d if k.endswith("_truth_m3") or k in ("error_m3", "within_target")]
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
