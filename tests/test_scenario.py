"""Scenario validation: one line naming the file and the key, exit code 2, no traceback."""
import copy
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import SHORT, write_scenario
from pipeline.cli import main
from sim import load_scenario, schema_rows

ROOT = Path(__file__).resolve().parents[1]


def run_cli(capsys, path, out):
    code = main(["sim", str(path), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d.update(bogus=1), "bogus"),
    (lambda d: d["terrain"].update(cel=0.02), "terrain.cel"),
    (lambda d: d["terrain"].update(cell="fine"), "terrain.cell"),
    (lambda d: d["terrain"].update(cell=-0.02), "terrain.cell"),
    (lambda d: d["digs"][1].update(depth=3.0), "digs[1].depth"),
    (lambda d: d["digs"][0].update(x=[1, 2]), "digs[0].x"),
    (lambda d: d.update(seed=1.5), "seed"),
    (lambda d: d["terrain"].update(material="granite"), "terrain.material"),
    (lambda d: d["terrain"]["segments"][0].update(x=[2.0, 1.0]), "terrain.segments[0].x"),
    (lambda d: d.update(materials={"sand": {"densty": 1.0}}), "materials.sand.densty"),
    (lambda d: d.update(digs=[]), "digs"),
    (lambda d: d["piles"][0].update(material=7), "piles[0].material"),
    (lambda d: d["terrain"].update(size_x=20.0, size_y=20.0, cell=0.005), "terrain.cell"),
])
def test_bad_scenarios_fail_on_one_line(tmp_path, capsys, mutate, key):
    data = copy.deepcopy(SHORT)
    mutate(data)
    path = write_scenario(tmp_path / "bad.yaml", data)
    code, err = run_cli(capsys, path, tmp_path / "out")
    assert code == 2
    assert len(err.splitlines()) == 1
    assert str(path) in err and key in err
    assert not (tmp_path / "out" / "recording.mcap").exists()


def test_unreachable_dig_is_named(tmp_path, capsys):
    data = copy.deepcopy(SHORT)
    data["digs"][1].update(x=2.9, y=0.0)  # beyond the 2.4 m reach from the boom foot
    data["terrain"]["size_x"] = 4.0
    path = write_scenario(tmp_path / "far.yaml", data)
    code, err = run_cli(capsys, path, tmp_path / "out")
    assert code == 2 and len(err.splitlines()) == 1
    assert "digs[1]" in err and "out of reach" in err


def test_not_yaml_and_missing_file(tmp_path, capsys):
    bad = tmp_path / "broken.yaml"
    bad.write_text("terrain: [1, 2\n")
    code, err = run_cli(capsys, bad, tmp_path / "o")
    assert code == 2 and str(bad) in err and len(err.splitlines()) == 1
    code, err = run_cli(capsys, tmp_path / "nope.yaml", tmp_path / "o")
    assert code == 2 and "nope.yaml" in err


def test_no_traceback_from_the_console_script(tmp_path):
    data = copy.deepcopy(SHORT)
    data["terrain"]["roughness"] = "high"
    path = write_scenario(tmp_path / "bad.yaml", data)
    p = subprocess.run([sys.executable, "-m", "pipeline.cli", "sim", str(path), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, cwd=ROOT)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    assert "terrain.roughness" in p.stderr


def test_defaults_fill_in_and_bundled_scenarios_load():
    sc = load_scenario()
    assert sc.name == "default" and len(sc.digs) == 5
    assert sc.terrain.cell == 0.02 and sc.sensors.lvdt_noise_m == 1e-4
    for p in (ROOT / "experiments" / "scenarios").glob("*.yaml"):
        load_scenario(p)


def test_readme_documents_every_scenario_key(capsys):
    readme = (ROOT / "README.md").read_text()
    for key, unit, default, doc in schema_rows():
        assert f"`{key}`" in readme, key
    assert main(["schema"]) == 0
    table = capsys.readouterr().out.strip().splitlines()
    lines = readme.splitlines()
    start = lines.index(table[0])
    assert lines[start:start + len(table)] == table  # the README's table is `extwin schema`'s, row for row
