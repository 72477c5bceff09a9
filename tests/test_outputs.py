"""All-or-nothing output folders (issue 7, items 8 and 9): staging, rollback, locking, interrupts."""
import os
import subprocess
import sys

import pytest

from pipeline.outdir import Interrupted, OutputError, staged_output


def old_run(d):
    d.mkdir()
    (d / "metrics.json").write_text("old metrics")
    (d / "report.md").write_text("old report")
    (d / "notes.txt").write_text("mine")
    return {p.name: p.read_text() for p in d.iterdir()}


def contents(d):
    return {p.name: p.read_text() for p in d.iterdir()} if d.exists() else None


def leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


def test_a_good_run_replaces_its_files_and_keeps_the_others(tmp_path):
    out = tmp_path / "run"
    old_run(out)
    with staged_output(out) as stage:
        (stage / "metrics.json").write_text("new metrics")
        (stage / "plots").mkdir()
        (stage / "plots" / "a.png").write_text("png")
        assert contents(out)["metrics.json"] == "old metrics"  # nothing moves before the end
    assert (out / "metrics.json").read_text() == "new metrics"
    assert (out / "plots" / "a.png").read_text() == "png"
    # the old report belonged to the old metrics: it goes with them; files that are not outputs stay
    assert not (out / "report.md").exists() and (out / "notes.txt").read_text() == "mine"
    assert leftovers(tmp_path) == []


def test_a_new_recording_supersedes_everything_derived_from_the_old_one(tmp_path):
    out = tmp_path / "run"
    old_run(out)
    (out / "plots").mkdir()
    (out / "plots" / "old.png").write_text("old plot")
    (out / "recording.mcap").write_text("old recording")
    with staged_output(out) as stage:  # what `extwin sim` writes
        (stage / "recording.mcap").write_text("new recording")
        (stage / "truth.json").write_text("new truth")
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "recording.mcap", "truth.json"]
    with staged_output(out) as stage:  # what `extwin monitor` writes into the folder of its recording
        (stage / "metrics.json").write_text("metrics")
    assert (out / "recording.mcap").read_text() == "new recording"  # monitoring keeps its input
    assert (out / "metrics.json").read_text() == "metrics"


@pytest.mark.parametrize("target", ["", ".", "..", "/proc/sys/extwin_out"])
def test_an_out_that_is_no_folder_of_its_own_is_one_line(tmp_path, monkeypatch, target):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(OutputError) as e:
        with staged_output(target):
            pass
    assert "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == []


def test_an_empty_lock_of_a_run_just_starting_is_respected(tmp_path):
    (tmp_path / ".run.lock").write_text("")
    with pytest.raises(OutputError, match="another extwin run"):
        with staged_output(tmp_path / "run"):
            pass


@pytest.mark.parametrize("fail", [ValueError("region has a NaN"), OSError("disk"), RuntimeError("diverged")])
def test_a_failed_run_leaves_the_old_results_untouched(tmp_path, fail):
    out = tmp_path / "run"
    before = old_run(out)
    with pytest.raises(type(fail)):
        with staged_output(out) as stage:
            (stage / "recording.mcap.partial").write_text("half")
            (stage / "metrics.json").write_text("new")
            raise fail
    assert contents(out) == before
    assert leftovers(tmp_path) == []
    fresh = tmp_path / "fresh"
    with pytest.raises(ValueError):
        with staged_output(fresh):
            raise ValueError("refused")
    assert not fresh.exists()  # a refused run leaves no empty folder


def test_a_failure_while_moving_in_puts_everything_back(tmp_path):
    out = tmp_path / "run"
    before = old_run(out)
    (out / "zz.json").mkdir()  # a folder where the run wants a file, after metrics.json in the move order
    with pytest.raises(OutputError, match="earlier results are untouched"):
        with staged_output(out) as stage:
            (stage / "metrics.json").write_text("new")
            (stage / "zz.json").write_text("x")
    after = {p.name: p.read_text() for p in out.iterdir() if p.is_file()}
    assert after == before
    assert leftovers(tmp_path) == []


@pytest.mark.parametrize("make", ["file", "under_file"])
def test_an_out_that_is_a_file_is_one_line(tmp_path, make):
    f = tmp_path / "f"
    f.write_text("x")
    target = f if make == "file" else f / "sub"
    with pytest.raises(OutputError, match="is a file"):
        with staged_output(target):
            pass
    assert f.read_text() == "x"


def test_a_second_run_into_the_same_folder_refuses_at_once(tmp_path):
    out = tmp_path / "run"
    with staged_output(out) as stage:
        (stage / "metrics.json").write_text("first")
        with pytest.raises(OutputError, match="another extwin run"):
            with staged_output(out):
                pass
    assert (out / "metrics.json").read_text() == "first"


def test_a_lock_left_by_a_killed_run_is_taken_over(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    (tmp_path / ".run.lock").write_text(dead)
    with staged_output(tmp_path / "run") as stage:
        (stage / "m").write_text("ok")
    assert (tmp_path / "run" / "m").read_text() == "ok"


def test_an_interrupted_run_keeps_its_staging_aside(tmp_path):
    out = tmp_path / "run"
    before = old_run(out)
    with pytest.raises(Interrupted):
        with staged_output(out) as stage:
            (stage / "recording.mcap.partial").write_text("up to the interrupt")
            raise Interrupted("SIGTERM", 143)
    assert contents(out) == before
    assert (tmp_path / "run.interrupted" / "recording.mcap.partial").read_text() == "up to the interrupt"
    assert not (tmp_path / ".run.lock").exists()
    assert os.getpid()  # the process goes on: the CLI turns this into one line and exit 143


def test_extwin_run_failing_after_the_simulation_keeps_the_old_results(tmp_path, monkeypatch, capsys):
    import pipeline.monitor
    from conftest import SHORT, write_scenario
    from pipeline.cli import main
    from pipeline.recording import RecordingError
    out = tmp_path / "run"
    before = old_run(out)

    def fail(*a, **k):
        raise RecordingError("recording.mcap: the monitoring failed")

    monkeypatch.setattr(pipeline.monitor, "run_pipeline", fail)
    sc = write_scenario(tmp_path / "s.yaml", SHORT)
    assert main(["run", str(sc), "--out", str(out), "--quiet"]) == 2
    assert contents(out) == before  # no new recording or truth beside the old metrics
    assert leftovers(tmp_path) == []
    assert capsys.readouterr().err.count("\n") == 1


def test_a_second_extwin_run_into_a_busy_folder_refuses_in_one_line(tmp_path, capsys):
    from pipeline.cli import main
    out = tmp_path / "run"
    with staged_output(out):
        assert main(["monitor", str(tmp_path / "any.mcap"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another extwin run" in err


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_an_atomically_written_output_gets_the_mode_the_umask_gives(tmp_path, umask):
    """mkstemp's temporary is owner-only: metrics.json, truth.json and map5d.las came out 0600 beside a 0644
    recording.mcap."""
    import os

    from perception.files import atomic_write
    old = os.umask(umask)
    try:
        p = atomic_write(tmp_path / "metrics.json", lambda t: t.write_text("{}"))
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == plain.stat().st_mode & 0o777 == 0o666 & ~umask
