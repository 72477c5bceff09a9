"""`extwin sim` end to end on a short scenario, scored against the simulator's exact truth."""
import hashlib
import json

import numpy as np
import pytest

from conftest import SHORT, write_scenario
from perception.kinematics import Linkage
from perception.machine import Machine
from pipeline.cli import main
from pipeline.recording import load_proprio


def test_outputs_and_mass_conservation(short_run):
    d = short_run["dir"]
    for f in ("recording.mcap", "truth.json", "truth_terrain.npz", "truth_trajectory.npz"):
        assert (d / f).is_file()
    assert not list(d.glob("*.partial")) and not list(d.glob("*.tmp"))
    m = short_run["truth"]["mass_kg"]
    assert abs(m["ground"] + m["bucket"] - m["initial"]) / m["initial"] <= 1e-9
    assert m["bucket"] == 0.0  # everything was dumped


def test_per_dig_volumes_are_plausible_for_a_15_inch_bucket(short_run):
    truth = short_run["truth"]
    cap = truth["bucket"]["heaped_capacity_m3"]
    assert 0.025 < cap < 0.045
    for dig, spec in zip(truth["digs"], SHORT["digs"]):
        # a trench of the bucket's width, the asked depth and drag length, plus penetration and curl
        nominal = 0.381 * spec["depth"] * spec["drag_length"]
        assert 0.7 * nominal < dig["bank_volume_cut_m3"] < 3.0 * nominal
        assert 0.0 < dig["bucket_volume_truth_m3"] <= cap + 1e-12
        assert dig["contact_depth_m"] == pytest.approx(spec["depth"], abs=0.03)
        assert 1e3 < dig["peak_bucket_force_n"] < 40448.0 + 1.0  # below the relief-limited force
    assert truth["digs"][0]["material"] == "natural_ground_2"
    assert truth["digs"][1]["material"] == "sand"


def test_carried_mass_is_the_cut_mass_when_nothing_spills(short_run):
    dig = short_run["truth"]["digs"][0]
    rho = {"natural_ground_2": 1900.0}[dig["material"]]
    if dig["spilled_bank_m3"] > 1e-9:
        pytest.skip("bucket overflowed")
    assert dig["bucket_mass_kg"] == pytest.approx(dig["bank_volume_cut_m3"] * rho, rel=1e-9)


def test_truth_volumes_are_cell_sums(short_run):
    t, truth = short_run["terrain"], short_run["truth"]
    h = t["height"]
    assert h.shape[0] == len(truth["digs"]) + 1
    from perception.volume import polygon_mask
    ny, nx = h.shape[1:]
    X, Y = np.meshgrid(t["x0"] + np.arange(nx) * t["cell"], t["y0"] + np.arange(ny) * t["cell"])
    mask = polygon_mask(X, Y, truth["dig_region"])
    for k, dig in enumerate(truth["digs"]):
        v = ((h[0] - h[k + 1]) * mask).sum() * t["cell"] ** 2
        assert dig["ground_volume_truth_m3"] == pytest.approx(v, rel=1e-12)
    # the ground lost what the bucket carried away, in the dig region
    assert truth["digs"][-1]["ground_volume_truth_m3"] > 0.5 * sum(d["bank_volume_cut_m3"] for d in truth["digs"])


def test_tip_from_recorded_lvdt_within_5mm_rms(short_run):
    lk = Linkage.default()
    p = load_proprio(short_run["dir"] / "recording.mcap")
    tr = short_run["traj"]
    est = lk.tip_world(lk.joint_angles(p.strokes), p.swing)
    true = np.stack([np.interp(p.t, tr["t"], tr["tip_world"][:, k]) for k in range(3)], 1)
    err = np.linalg.norm(est - true, axis=1)
    assert np.sqrt(np.mean(err ** 2)) <= 5e-3
    # noise-free strokes from the physics reproduce the MuJoCo tip to 1 mm
    exact = lk.tip_world(lk.joint_angles(tr["strokes"]), tr["swing"])
    assert np.abs(exact - tr["tip_world"]).max() <= 1e-3


def test_pressures_give_the_cylinder_force(short_run):
    cyl = Machine.load().cylinders["bucket"]
    p = load_proprio(short_run["dir"] / "recording.mcap")
    f = p.pressure["bucket/head"] * cyl.head_area - p.pressure["bucket/rod"] * cyl.rod_area
    for dig in short_run["truth"]["digs"]:
        sel = (p.pressure_t["bucket/head"] >= dig["t_start_s"]) & (p.pressure_t["bucket/head"] <= dig["t_end_s"])
        assert f[sel].max() == pytest.approx(dig["peak_bucket_force_n"], rel=0.05, abs=300.0)
    # the passive side sits at the return pressure (0.3 MPa) give or take the sensor noise
    head, rod = p.pressure["bucket/head"], p.pressure["bucket/rod"]
    passive = np.where(head * cyl.head_area > rod * cyl.rod_area, rod, head)
    assert np.median(passive) == pytest.approx(3e5, abs=2e4)


def test_same_seed_same_bytes_other_seed_other_numbers(short_run, tmp_path):
    out = tmp_path / "again"
    assert main(["sim", str(short_run["scenario"]), "--out", str(out), "--quiet"]) == 0
    digest = lambda f: hashlib.sha256(f.read_bytes()).hexdigest()
    assert digest(out / "recording.mcap") == digest(short_run["dir"] / "recording.mcap")
    assert json.loads((out / "truth.json").read_text()) == short_run["truth"]
    other = tmp_path / "other"
    assert main(["sim", str(short_run["scenario"]), "--out", str(other), "--quiet", "--seed", "8"]) == 0
    t2 = json.loads((other / "truth.json").read_text())
    assert t2["digs"][0]["bank_volume_cut_m3"] != short_run["truth"]["digs"][0]["bank_volume_cut_m3"]


def test_failed_run_keeps_the_previous_output(short_run, tmp_path, capsys):
    import shutil
    out = tmp_path / "keep"
    shutil.copytree(short_run["dir"], out)
    before = (out / "recording.mcap").read_bytes()
    bad = dict(SHORT, digs=[{"x": 2.05, "y": 0.0, "depth": 5.0, "drag_length": 0.3}])
    path = write_scenario(tmp_path / "bad.yaml", bad)
    assert main(["sim", str(path), "--out", str(out), "--quiet"]) == 2
    assert (out / "recording.mcap").read_bytes() == before
    far = dict(SHORT, digs=[{"x": 2.9, "y": 0.0, "depth": 0.1, "drag_length": 0.3}])  # valid, out of reach
    path = write_scenario(tmp_path / "far.yaml", far)
    assert main(["sim", str(path), "--out", str(out), "--quiet"]) == 2
    assert (out / "recording.mcap").read_bytes() == before
    assert not (out / "recording.mcap.partial").exists()


def test_cli_prints_the_per_dig_table(short_run, capsys, tmp_path):
    assert main(["sim", str(short_run["scenario"]), "--out", str(tmp_path / "t"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "bank cut m3" in out and "peak bucket F N" in out
    rows = [l for l in out.splitlines() if l.strip().startswith(("0 ", "1 "))]
    assert len(rows) == 2
    assert f"{short_run['truth']['digs'][0]['bank_volume_cut_m3']:.4f}" in rows[0]
