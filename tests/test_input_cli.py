"""Issue 7, item 4 (CLI numbers, grids beyond a stated cell count) and item 7's last bullet (`extwin run` names
the scenario file in an unreachable-dig error): one line, exit code 2, no traceback, nothing written."""
import copy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import SHORT, write_scenario
from perception.heightmap import MAX_GRID_CELLS, Grid
from pipeline.cli import main
from test_pipeline_fieldlog import REGION, write_field_log

ROOT = Path(__file__).resolve().parents[1]


def cli(capsys, argv):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    return code, capsys.readouterr().err.strip()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Two 2 x 2 m clouds, the second with a point 1e9 m away, and a small field log."""
    d = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1.0, 1.0, (20_000, 2))
    flat = np.column_stack([xy, rng.normal(0, 0.002, len(xy))])
    np.savetxt(d / "ref.xyz", flat, fmt="%.5f")
    np.savetxt(d / "cur.xyz", flat - [0, 0, 0.01], fmt="%.5f")
    np.savetxt(d / "far.xyz", np.vstack([flat, [1e9, 0.0, 0.0]]), fmt="%.5f")
    rec = write_field_log(d / "rec.mcap", pits=(False, True), markers=True,
                          metadata={"scenario": "pit", "seed": 5, "dig_region": REGION})
    sc = write_scenario(d / "short.yaml", SHORT)
    return d, rec, sc


@pytest.mark.parametrize("argv, option, says", [
    (["sim", "{sc}", "--seed", "-1"], "--seed", "out of range"),
    (["run", "{sc}", "--seed", "4294967296"], "--seed", "out of range"),
    (["sim", "{sc}", "--seed", "12345678901234567890123"], "--seed", "out of range"),
    (["sim", "{sc}", "--seed", "1.5"], "--seed", "integer"),
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--cell", "nan"], "--cell", "finite"),
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--cell", "inf"], "--cell", "finite"),
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--cell", "0"], "--cell", "> 0"),
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--cell", "-1"], "--cell", "> 0"),
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--roi", "nan,1,0,1"], "--roi", "finite"),
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--roi", "1,0,0,1"], "--roi", "min must be below max"),
    (["monitor", "{rec}", "--out", "{d}/m", "--region", "0,0;1,nan;1,1"], "--region", "finite"),
    # grids beyond MAX_GRID_CELLS: say how to go on
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--cell", "1e-5"], "grid", "coarser cell (at least 0.00041 m)"),
    (["volume", "{d}/ref.xyz", "{d}/cur.xyz", "--roi", "-1e5,1e5,-1e5,1e5"], "grid", "smaller region"),
    (["volume", "{d}/ref.xyz", "{d}/far.xyz"], "grid", "coarser cell"),
    (["monitor", "{rec}", "--out", "{d}/m", "--region", "-1000,-1000;1000,-1000;1000,1000;-1000,1000"],
     "grid", "smaller region"),
])
def test_bad_cli_numbers_are_one_line_errors(files, capsys, argv, option, says):
    d, rec, sc = files
    argv = [a.format(d=d, rec=rec, sc=sc) for a in argv]
    code, err = cli(capsys, argv)
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert option in err and says in err, err
    assert not (d / "m").exists() and not Path("runs/short").exists()


def test_grid_guard_is_where_grids_are_made():
    g = Grid.covering(0, 10, 0, 10, 0.01)
    assert g.nx * g.ny <= MAX_GRID_CELLS
    with pytest.raises(ValueError, match="coarser cell"):
        Grid.covering(0, 1e9, 0, 1, 0.05)
    with pytest.raises(ValueError, match="bad extent"):
        Grid.covering(0, 1, 0, 1, float("nan"))


def test_console_script_usage_error_is_one_line():
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "volume", "a", "b", "--cell", "nan"],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--cell" in p.stderr


def test_run_names_the_scenario_file_for_an_unreachable_dig(tmp_path, capsys):
    data = copy.deepcopy(SHORT)
    data["digs"][1].update(x=2.9, y=0.0)  # beyond the 2.4 m reach from the boom foot
    data["terrain"]["size_x"] = 4.0
    path = write_scenario(tmp_path / "far.yaml", data)
    for cmd in ("run", "sim"):
        code, err = cli(capsys, [cmd, str(path), "--out", str(tmp_path / "out"), "--quiet"])
        assert code == 2 and len(err.splitlines()) == 1, err
        assert str(path) in err and "digs[1]" in err and "out of reach" in err, err
    assert not (tmp_path / "out").exists()


def test_lod_k_reaches_the_volume_and_is_checked(tmp_path, capsys):
    import json
    import numpy as np
    from pipeline.cli import main
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 2, (20000, 2))
    ref = np.column_stack([xy, rng.normal(0, 0.003, len(xy))])
    cur = np.column_stack([xy, rng.normal(0, 0.003, len(xy))])
    for name, p in (("r.xyz", ref), ("c.xyz", cur)):
        np.savetxt(tmp_path / name, p)
    args = [str(tmp_path / "r.xyz"), str(tmp_path / "c.xyz"), "--cell", "0.1", "--json"]
    assert main(["volume", *args, "--lod-k", "0"]) == 0
    raw = json.loads(capsys.readouterr().out)
    assert main(["volume", *args]) == 0
    lod = json.loads(capsys.readouterr().out)
    assert raw["lod_k"] == 0.0 and lod["lod_k"] == 1.96
    assert lod["fill_m3"] < raw["fill_m3"]  # pure noise: the threshold removes most of the false fill
    assert lod["net_m3"] == pytest.approx(raw["net_m3"])
    with pytest.raises(SystemExit) as exit_:
        main(["volume", *args, "--lod-k", "nan"])
    assert exit_.value.code == 2 and capsys.readouterr().err.count("\n") == 1
