"""`extwin sim` end to end on a short scenario, scored against the simulator's exact truth."""
import hashlib
import json

import numpy as np
import pytest

from conftest import SHORT, write_scenario
from perception.contract import TIP_NOISE_FREE_M, TIP_RMS_WITH_NOISE_M
from perception.kinematics import Linkage
from perception.machine import Machine
from pipeline.cli import main
from perception.volume import polygon_mask
from pipeline.recording import load_proprio
from sim.soil import load_materials


def test_outputs_and_mass_conservation(short_run):
    d = short_run["dir"]
    for f in ("recording.mcap", "truth.json", "truth_terrain.npz", "truth_trajectory.npz"):
        assert (d / f).is_file()
    assert not list(d.glob("*.partial")) and not list(d.glob("*.tmp"))
    m = short_run["truth"]["mass_kg"]
    assert abs(m["ground"] + m["bucket"] - m["initial"]) / m["initial"] <= 1e-9
    assert m["bucket"] == 0.0  # everything was dumped


def test_ground_lost_in_the_region_is_the_bank_cut(short_run):
    """Two truths computed apart agree: the carve tally and the true terrain before and after each dig."""
    t, truth = short_run["terrain"], short_run["truth"]
    h = t["height"]
    assert h.shape[0] == len(truth["digs"]) + 1
    ny, nx = h.shape[1:]
    X, Y = np.meshgrid(t["x0"] + np.arange(nx) * t["cell"], t["y0"] + np.arange(ny) * t["cell"])
    region = polygon_mask(X, Y, truth["dig_region"])
    rho = {m.name: m for m in load_materials()}
    for k, dig in enumerate(truth["digs"]):
        lost = float(((h[k] - h[k + 1]) * region).sum() * t["cell"] ** 2)
        # the overflow, loose, may stay in the region: the loss lies between cut - spill (loose) and cut
        spill_loose = dig["spilled_bank_m3"] * rho[dig["material"]].swell
        assert dig["bank_volume_cut_m3"] - spill_loose - 1e-9 <= lost <= dig["bank_volume_cut_m3"] + 1e-9
        if dig["spilled_bank_m3"] == 0.0:
            assert lost == pytest.approx(dig["bank_volume_cut_m3"], rel=1e-9)
        assert 0.0 < dig["bucket_volume_truth_m3"] <= truth["bucket"]["heaped_capacity_m3"] + 1e-12
        spec = SHORT["digs"][k]
        assert dig["contact_depth_m"] == pytest.approx(spec["depth"], abs=0.03)
    assert truth["digs"][0]["material"] == "natural_ground_2"
    assert truth["digs"][1]["material"] == "sand"


def test_carried_plus_spilled_is_what_was_cut(short_run):
    for dig in short_run["truth"]["digs"]:
        assert dig["spilled_bank_m3"] >= 0.0 and dig["spilled_mass_kg"] >= 0.0
        # loose material picked up on the way counts in the cut mass, not in the bank volume
        assert dig["bucket_mass_kg"] + dig["spilled_mass_kg"] == pytest.approx(dig["cut_mass_kg"], rel=1e-9)
        rho = {m.name: m.density for m in load_materials()}[dig["material"]]
        assert dig["cut_mass_kg"] >= dig["bank_volume_cut_m3"] * rho * (1 - 1e-9)


def test_tip_from_recorded_lvdt_within_5mm_rms(short_run):
    lk = Linkage.default()
    p = load_proprio(short_run["dir"] / "recording.mcap")
    tr = short_run["traj"]
    est = lk.tip_world(lk.joint_angles(p.strokes), p.swing)
    true = np.stack([np.interp(p.t, tr["t"], tr["tip_world"][:, k]) for k in range(3)], 1)
    err = np.linalg.norm(est - true, axis=1)
    assert np.sqrt(np.mean(err ** 2)) <= TIP_RMS_WITH_NOISE_M
    # noise-free strokes from the physics reproduce the MuJoCo tip to 1 mm
    exact = lk.tip_world(lk.joint_angles(tr["strokes"]), tr["swing"])
    assert np.abs(exact - tr["tip_world"]).max() <= TIP_NOISE_FREE_M


def test_pressures_give_the_cylinder_force(short_run):
    m = Machine.load()
    cyl = m.cylinders["bucket"]
    p = load_proprio(short_run["dir"] / "recording.mcap")
    f = p.pressure["bucket/head"] * cyl.head_area - p.pressure["bucket/rod"] * cyl.rod_area
    tp = p.pressure_t["bucket/head"]
    starts = {(i, ph): t for t, i, ph in p.events}
    for dig in short_run["truth"]["digs"]:
        # the truth's peak is taken while the bucket is in contact: from penetration to the lift
        sel = (tp >= starts[(dig["index"], "penetrate")]) & (tp < starts[(dig["index"], "lift")])
        assert f[sel].max() == pytest.approx(dig["peak_bucket_force_n"], rel=0.05, abs=300.0)
        assert 0.0 < dig["peak_bucket_force_n"] <= m.hydraulics.relief_pressure * cyl.head_area
    # the passive side sits at the return pressure give or take the sensor noise
    head, rod = p.pressure["bucket/head"], p.pressure["bucket/rod"]
    passive = np.where(head * cyl.head_area > rod * cyl.rod_area, rod, head)
    assert np.median(passive) == pytest.approx(m.hydraulics.return_pressure, abs=2e4)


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
