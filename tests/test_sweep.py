"""extwin sweep (pipeline/sweep.py): parsing and validation, the grid's runs and names, a tiny real sweep that
resumes, a failing run among good ones, the rows against a single `extwin run`, and the Ray path."""
import csv
import importlib.util
import json
import socket
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import yaml

from pipeline.cli import main
from pipeline.sweep import SweepError, load_sweep, run_name

HAS_RAY = importlib.util.find_spec("ray") is not None

# one dig, no LiDAR, no bucket camera, one frame a burst: a run simulates ~32 s in a few seconds
TINY = {"digs": [{"x": 2.05, "y": 0.0, "depth": 0.10, "drag_length": 0.40}],
        "sensors.lidar.enabled": False, "sensors.bucket_cam.enabled": False, "sensors.stereo.burst_frames": 1}


def write(tmp_path: Path, data: dict, name: str = "sw.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def one_line_error(path: Path, capsys, *extra) -> str:
    """`extwin sweep` on bad input: exit 2, one non-empty line on stderr (no traceback), nothing written."""
    out = path.parent / "out_of_a_bad_sweep"
    argv = ["sweep", str(path), "--quiet", *extra] + ([] if "--out" in extra else ["--out", str(out)])
    assert main(argv) == 2
    if "--out" in extra:
        out = Path(extra[extra.index("--out") + 1])
    io = capsys.readouterr()
    lines = io.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and lines[0].strip() != "error:", io.err
    assert "Traceback" not in io.err + io.out
    assert not out.exists()
    return lines[0]


@pytest.mark.parametrize("data, field", [
    ({"base": "default", "grid": {"sensors.stereo.no_such_key": [1, 2]}}, "grid.sensors.stereo.no_such_key"),
    ({"base": "default", "fixed": {"terrain.colour": 3}}, "fixed.terrain.colour"),
    ({"base": "default", "grid": {"sensors.stereo.disparity_sigma_px": [0.1, 9.0]}},
     "sensors.stereo.disparity_sigma_px: 9.0 is out of range"),
    ({"base": "default", "grid": {"digs[7].depth": [0.1]}}, "digs[7].depth: index 7 is out of range"),
    ({"base": "default", "grid": {"sensors.stereo.fx": 350}}, "grid.sensors.stereo.fx: expected a non-empty list"),
    ({"base": "default", "seeds": "many"}, "seeds"),
    ({"base": "default", "seeds": [1, 1]}, "seeds: a seed is listed twice"),
    ({"base": "no_such_scenario"}, "base"),
    ({"base": "default", "sweeep": 1}, "sweeep: unknown key"),
    ({"grid": {"seed": [1]}}, "base: missing"),
    ({"base": "default", "grid": {"seed": [1, 2]}}, "grid.seed"),
    ({"base": "default", "grid": {"sensors.stereo.fx": [300]}, "runs": [{"sensors.stereo.fx": 300}]}, "grid"),
])
def test_bad_sweeps_are_one_line_errors_naming_the_file_and_field(tmp_path, capsys, data, field):
    p = write(tmp_path, data)
    err = one_line_error(p, capsys)
    assert str(p) in err and field in err, err


def test_an_override_the_schema_rejects_names_its_run(tmp_path):
    p = write(tmp_path, {"base": "default", "grid": {"sensors.stereo.disparity_sigma_px": [0.1, 9.0]},
                         "seeds": [4]})
    with pytest.raises(SweepError, match=r"run disparity_sigma_px=9.0__seed=4: sensors.stereo.disparity_sigma_px"):
        load_sweep(p)


def test_grid_expands_to_every_combination_with_stable_names(tmp_path):
    p = write(tmp_path, {"base": "default", "fixed": TINY,
                         "grid": {"sensors.stereo.disparity_sigma_px": [0.1, 0.4], "digs[0].depth": [0.08, 0.12]},
                         "seeds": 2})
    sw = load_sweep(p)
    assert len(sw.runs) == 8 and sw.keys == ["sensors.stereo.disparity_sigma_px", "digs[0].depth"]
    names = [r.name for r in sw.runs]
    assert names[0] == "disparity_sigma_px=0.1__depth=0.08__seed=0"
    assert len(set(names)) == 8 and names == [r.name for r in load_sweep(p).runs]   # stable between parses
    r = next(r for r in sw.runs if r.overrides == {"sensors.stereo.disparity_sigma_px": 0.4, "digs[0].depth": 0.12}
             and r.seed == 1)
    sc = yaml.safe_load(r.scenario_yaml)
    assert sc["seed"] == 1 and sc["digs"][0]["depth"] == 0.12 and sc["sensors"]["stereo"]["disparity_sigma_px"] == 0.4
    assert sc["sensors"]["lidar"]["enabled"] is False and len(sc["digs"]) == 1
    # a value that is not a plain word gets a short hash, the same each time
    assert run_name({"digs": [{"x": 1}]}, 0) == run_name({"digs": [{"x": 1}]}, 0) != run_name({"digs": [{"x": 2}]}, 0)


def test_the_bundled_example_sweep_parses():
    sw = load_sweep(Path(__file__).resolve().parents[1] / "experiments" / "sweeps" / "stereo_noise.yaml")
    assert len(sw.runs) == 6 and {r.seed for r in sw.runs} == {0, 1}


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """Two good runs and one that fails in the simulation (a drag that ends out of reach: the schema allows it,
    the world's planner refuses it before the first tick), workers=1."""
    d = tmp_path_factory.mktemp("sweep")
    p = write(d, {"name": "tiny", "base": "default", "fixed": TINY,
                  "runs": [{"sensors.stereo.disparity_sigma_px": 0.1}, {"sensors.stereo.disparity_sigma_px": 0.2},
                           {"digs[0].drag_length": 1.5}],
                  "seeds": [3]})
    out = d / "out"
    code = main(["sweep", str(p), "--workers", "1", "--out", str(out), "--quiet"])
    return {"path": p, "out": out, "code": code}


def read_csv(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_a_tiny_sweep_writes_every_result_and_lists_the_failure(tiny_sweep, capsys):
    out = tiny_sweep["out"]
    assert tiny_sweep["code"] == 1   # one run failed
    good = ["disparity_sigma_px=0.1__seed=3", "disparity_sigma_px=0.2__seed=3"]
    bad = "drag_length=1.5__seed=3"
    for g in good:
        m = json.loads((out / g / "metrics.json").read_text())
        assert m["seed"] == 3 and len(m["digs"]) == 1 and m["digs"][0]["ground_volume_m3"] > 0.005
    assert not (out / bad).exists()
    failures = json.loads((out / "failures.json").read_text())
    assert list(failures) == [bad] and "UnreachableDig" in failures[bad] and "\n" not in failures[bad]
    rows = read_csv(out / "results.csv")
    assert [r["run"] for r in rows] == good + [bad]
    assert rows[2]["status"] == "failed" and rows[2]["error"] == failures[bad]
    assert all(float(r["ground_volume_truth_m3"]) > 0 and r["within_target"] == "True" for r in rows[:2])
    assert rows[0]["sensors.stereo.disparity_sigma_px"] == "0.1" and rows[2]["digs[0].drag_length"] == "1.5"
    summary = read_csv(out / "summary.csv")
    assert len(summary) == 3 and (out / "summary.png").stat().st_size > 1000


def test_a_rerun_skips_the_finished_runs(tiny_sweep, capsys):
    out = tiny_sweep["out"]
    good = ["disparity_sigma_px=0.1__seed=3", "disparity_sigma_px=0.2__seed=3"]
    stamps = {g: (out / g / "metrics.json").stat().st_mtime_ns for g in good}
    capsys.readouterr()
    assert main(["sweep", str(tiny_sweep["path"]), "--workers", "1", "--out", str(out), "--quiet"]) == 1
    text = capsys.readouterr().out
    assert "3 runs: 0 succeeded now, 2 already complete (skipped), 1 failed" in text and "failed: drag_length=1.5__seed=3" in text
    assert {g: (out / g / "metrics.json").stat().st_mtime_ns for g in good} == stamps
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["skipped", "skipped", "failed"]


def test_a_rerun_of_an_edited_sweep_does_not_take_the_old_runs_for_its_own(tiny_sweep, tmp_path, capsys):
    """Same run names, another `fixed`: the finished folders hold another scenario, so they are run again (here
    the edit makes every run fail before its first tick) and the old results are neither listed nor touched."""
    import shutil
    out = tmp_path / "out"
    shutil.copytree(tiny_sweep["out"], out)
    data = yaml.safe_load(tiny_sweep["path"].read_text())
    data["fixed"] = {**data["fixed"], "digs[0].drag_length": 1.5}
    p = write(tmp_path, data)
    good = ["disparity_sigma_px=0.1__seed=3", "disparity_sigma_px=0.2__seed=3"]
    before = {g: (out / g / "metrics.json").read_bytes() for g in good}
    capsys.readouterr()
    assert main(["sweep", str(p), "--workers", "1", "--out", str(out), "--quiet"]) == 1
    assert "3 runs: 0 succeeded now, 0 already complete (skipped), 3 failed" in capsys.readouterr().out
    rows = read_csv(out / "results.csv")
    assert [r["status"] for r in rows] == ["failed"] * 3 and all("UnreachableDig" in r["error"] for r in rows)
    assert not (out / "summary.png").exists()          # the old plot went with the results it showed
    assert {g: (out / g / "metrics.json").read_bytes() for g in good} == before   # never corrupted


def test_out_on_a_folder_of_other_files_is_refused_and_left_as_it_was(tmp_path, capsys):
    d = tmp_path / "results_of_something_else"
    d.mkdir()
    (d / "results.csv").write_text("mine")
    p = write(tmp_path, {"base": "default", "fixed": TINY, "seeds": [3]})
    assert main(["sweep", str(p), "--out", str(d), "--quiet"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "not a sweep's" in err[0] and str(d) in err[0], err
    assert sorted(x.name for x in d.iterdir()) == ["results.csv"] and (d / "results.csv").read_text() == "mine"


def test_view_is_written_per_run_only_when_asked(tiny_sweep, tmp_path):
    assert not list(tiny_sweep["out"].glob("*/view.rrd"))          # the default: no view per run
    p = write(tmp_path, {"name": "one", "base": "default", "fixed": TINY, "seeds": [3]})
    assert main(["sweep", str(p), "--workers", "1", "--out", str(tmp_path / "o"), "--quiet", "--view"]) == 0
    views = list((tmp_path / "o").glob("*/view.rrd"))
    assert len(views) == 1 and views[0].stat().st_size > 100_000


def test_out_on_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("keep me")
    p = write(tmp_path, {"base": "default", "fixed": TINY, "seeds": [3]})
    assert main(["sweep", str(p), "--out", str(f), "--quiet"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "--out" in err[0] and str(f) in err[0] and "Traceback" not in err[0], err
    assert f.read_text() == "keep me"


def test_the_rows_match_a_single_extwin_run(tiny_sweep, tmp_path):
    out = tiny_sweep["out"]
    g = "disparity_sigma_px=0.2__seed=3"
    single = tmp_path / "single"
    assert main(["run", str(out / g / "scenario.yaml"), "--out", str(single), "--quiet", "--no-view"]) == 0
    a = json.loads((out / g / "metrics.json").read_text())["digs"]
    b = json.loads((single / "metrics.json").read_text())["digs"]
    assert [d["ground_volume_m3"] for d in a] == [d["ground_volume_m3"] for d in b]
    row = read_csv(out / "results.csv")[1]
    assert float(row["ground_volume_m3"]) == b[0]["ground_volume_m3"]
    assert float(row["error_m3"]) == b[0]["error_m3"]


def test_the_process_pool_reports_each_failure(tmp_path, capsys):
    # two runs that fail before their first tick, on two processes: no two simulations run at once
    p = write(tmp_path, {"base": "default", "fixed": TINY, "grid": {"digs[0].drag_length": [1.2, 1.5]}})
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--workers", "2", "--out", str(out), "--quiet"]) == 1
    failures = json.loads((out / "failures.json").read_text())
    assert sorted(failures) == ["drag_length=1.2__seed=0", "drag_length=1.5__seed=0"]
    assert all("UnreachableDig" in e for e in failures.values())


def test_ray_missing_is_one_line_naming_the_extra(tmp_path, capsys, monkeypatch):
    # run everywhere: where Ray is installed, it is hidden from the import (a None entry makes `import ray` fail)
    monkeypatch.setitem(sys.modules, "ray", None)
    p = write(tmp_path, {"base": "default", "fixed": TINY})
    err = one_line_error(p, capsys, "--ray", "auto", "--out", str(tmp_path / "out"))
    assert "pip install '.[ray]'" in err and "--ray" in err


@pytest.mark.skipif(not HAS_RAY, reason="Ray is not installed (pip install '.[ray]'): the Ray sweep is not run")
def test_a_sweep_on_a_local_ray_matches_the_local_one(tiny_sweep, tmp_path):
    p = write(tmp_path, {"name": "tiny", "base": "default", "fixed": TINY,
                         "runs": [{"sensors.stereo.disparity_sigma_px": 0.1}], "seeds": [3]})
    out = tmp_path / "out"
    assert main(["sweep", str(p), "--ray", "auto", "--out", str(out), "--quiet"]) == 0
    g = "disparity_sigma_px=0.1__seed=3"
    a = json.loads((out / g / "metrics.json").read_text())["digs"]
    b = json.loads((tiny_sweep["out"] / g / "metrics.json").read_text())["digs"]
    assert [d["ground_volume_m3"] for d in a] == [d["ground_volume_m3"] for d in b]


def closed_port() -> int:
    """A local TCP port that nothing listens on (bound, then closed)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_ray_address_that_refuses_is_one_line_within_30_s(tmp_path, capfd):
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[ray]'): the --ray address check is not run")
    p = write(tmp_path, {"base": "default", "fixed": TINY})
    addr = f"127.0.0.1:{closed_port()}"
    t0 = time.monotonic()
    err = one_line_error(p, capfd, "--ray", addr, "--out", str(tmp_path / "out"))
    assert time.monotonic() - t0 < 30
    assert f"--ray {addr}: cannot connect" in err and "refused" in err


@contextmanager
def silent_server():
    """A TCP port that takes every connection and never writes a byte (a wrong service, a hung head node);
    yields (port, the connections it took). On all interfaces: Ray rewrites 127.0.0.1 to the node's own
    address before it connects."""
    with socket.create_server(("0.0.0.0", 0), backlog=64) as srv:
        srv.settimeout(0.2)
        accepted, stop = [], threading.Event()

        def hold():
            while not stop.is_set():
                try:
                    accepted.append(srv.accept()[0])
                except OSError:
                    pass
        th = threading.Thread(target=hold, daemon=True)
        th.start()
        try:
            yield srv.getsockname()[1], accepted
        finally:
            stop.set()
            th.join(5)
            for c in accepted:
                c.close()


def test_a_ray_address_that_accepts_but_never_answers_is_one_line_within_30_s(tmp_path, capfd):
    """ray.init alone retries such an address for many minutes, writing each retry to stderr."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[ray]'): the --ray address check is not run")
    p = write(tmp_path, {"base": "default", "fixed": TINY})
    with silent_server() as (port, accepted):
        addr = f"127.0.0.1:{port}"
        t0 = time.monotonic()
        err = one_line_error(p, capfd, "--ray", addr, "--out", str(tmp_path / "out"))
        wall = time.monotonic() - t0
    assert accepted  # it was reached: the error is the silence, not a refusal
    assert wall < 30 and f"--ray {addr}: cannot connect" in err and "answered within" in err, (wall, err)


def test_ray_auto_naming_a_cluster_that_never_answers_is_one_line_within_30_s(tmp_path, capfd, monkeypatch):
    """`--ray auto` connects to RAY_ADDRESS (or the last `ray start`'s cluster, which a killed head node leaves
    behind); one that does not answer is the same one line, not a hang."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[ray]'): the --ray address check is not run")
    p = write(tmp_path, {"base": "default", "fixed": TINY})
    with silent_server() as (port, accepted):
        monkeypatch.setenv("RAY_ADDRESS", f"127.0.0.1:{port}")
        t0 = time.monotonic()
        err = one_line_error(p, capfd, "--ray", "auto", "--out", str(tmp_path / "out"))
        wall = time.monotonic() - t0
    assert accepted
    assert wall < 30 and "--ray auto: cannot connect" in err and "RAY_ADDRESS" in err, (wall, err)


@pytest.fixture(scope="module")
def grid_2x2(tmp_path_factory):
    """Issue 12's check: a 2 x 2 sweep (two disparity noises x two seeds) on two local processes."""
    d = tmp_path_factory.mktemp("grid")
    p = write(d, {"name": "grid", "base": "default", "fixed": TINY,
                  "grid": {"sensors.stereo.disparity_sigma_px": [0.1, 0.2]}, "seeds": [3, 4]})
    out = d / "out"
    code = main(["sweep", str(p), "--workers", "2", "--out", str(out), "--quiet"])
    return {"path": p, "out": out, "code": code}


GRID_RUNS = [f"disparity_sigma_px={s}__seed={k}" for s in (0.1, 0.2) for k in (3, 4)]


def test_a_2x2_sweep_gives_the_rows_of_four_single_runs(grid_2x2, tmp_path):
    out = grid_2x2["out"]
    assert grid_2x2["code"] == 0
    rows = {r["run"]: r for r in read_csv(out / "results.csv")}
    assert sorted(rows) == sorted(GRID_RUNS)
    for g in GRID_RUNS:
        single = tmp_path / g
        assert main(["run", str(out / g / "scenario.yaml"), "--out", str(single), "--quiet", "--no-view"]) == 0
        b = json.loads((single / "metrics.json").read_text())["digs"][0]
        assert float(rows[g]["ground_volume_m3"]) == b["ground_volume_m3"] and float(rows[g]["error_m3"]) == b["error_m3"]
    # the two seeds draw different noise: their estimates differ (at 0.2 px with one-frame bursts, seed 4 reads
    # 10 % high: its registration's fitness is 0.69; the sweep reports it, it does not hide it)
    assert rows[GRID_RUNS[0]]["ground_volume_m3"] != rows[GRID_RUNS[1]]["ground_volume_m3"]
    assert all(r["within_target"] in ("True", "False") for r in rows.values())
    summary = read_csv(out / "summary.csv")
    assert len(summary) == 2  # one row per override, its spread over the two seeds


@pytest.mark.skipif(not HAS_RAY, reason="Ray is not installed (pip install '.[ray]'): the 2 x 2 Ray sweep is not run")
def test_the_2x2_sweep_on_a_local_ray_gives_the_same_rows(grid_2x2, tmp_path):
    out = tmp_path / "ray"
    assert main(["sweep", str(grid_2x2["path"]), "--ray", "auto", "--out", str(out), "--quiet"]) == 0
    a = {r["run"]: r["ground_volume_m3"] for r in read_csv(out / "results.csv")}
    b = {r["run"]: r["ground_volume_m3"] for r in read_csv(grid_2x2["out"] / "results.csv")}
    assert a == b and len(a) == 4
