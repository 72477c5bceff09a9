"""The ground-vs-bucket calibration (pipeline/calibration.py) and the bucket parts of metrics, report and plots,
on hand-built run states (no simulation)."""
import dataclasses
import json

import numpy as np
import pytest

from perception.bucket_volume import BucketVolume
from perception.contract import (BUCKET_VOLUME, CALIBRATED_GROUND_VOLUME, CAPTURE, DIG_KEYS, PAPER_CALIBRATION_OFFSET_M3,
                                 REFERENCE)
from perception.heightmap import Grid, HeightGrid
from perception.registration import Registration
from perception.volume import VolumeResult
from pipeline import calibration as cal
from pipeline.calibration import CalibrationError, fit_calibration, load_calibration, predict_ground
from pipeline.metrics import metrics_dict
from pipeline.plots import scan_in_bucket_frame, write_plots
from pipeline.report import write_report
from pipeline.state import (BucketEstimate, BucketScan, BucketVolumes, Capture, Captures, DigRegion, GroundVolume,
                            GroundVolumes, Metadata, MonitorConfig, RegistrationCheck, RunState, Truth, TruthDig)

BUCKET_KEYS = ("bucket_volume_m3", "bucket_volume_sigma_m3", "bucket_volume_accumulated_m3", "bucket_registration",
               "bucket_coverage")
BUCKET_PLOTS = {"bucket_vs_ground.png", "calibration_fit.png", "bucket_registration.png"}


# --- the fit ----------------------------------------------------------------------------------------------

def test_fit_recovers_a_known_slope_and_offset_through_noise():
    rng = np.random.default_rng(3)
    b = np.cumsum(rng.uniform(0.01, 0.03, 15))          # accumulated loose volume, m³
    g = 0.8 * b + 0.012 + rng.normal(0, 2e-4, b.size)   # swell 0.25, a one-time offset of 0.012 m³
    f = fit_calibration(g, b)
    assert f.slope == pytest.approx(0.8, abs=0.01) and f.offset_m3 == pytest.approx(0.012, abs=5e-4)
    assert f.n == 15 and f.source == cal.THIS_RUN
    assert f.swell == pytest.approx(1 / f.slope - 1) and f.swell == pytest.approx(0.25, abs=0.02)
    # r² as its definition gives it, and as the squared correlation (the same for a least-squares line)
    res = g - (f.slope * b + f.offset_m3)
    assert f.r2 == pytest.approx(1 - res @ res / ((g - g.mean()) ** 2).sum(), rel=1e-12)
    assert f.r2 == pytest.approx(np.corrcoef(b, g)[0, 1] ** 2, rel=1e-9)
    assert 0.99 < f.r2 < 1.0
    slope, offset = np.polyfit(b, g, 1)
    assert (f.slope, f.offset_m3) == pytest.approx((slope, offset), rel=1e-9)
    assert predict_ground(f, [0.0, 1.0]) == pytest.approx([f.offset_m3, f.slope + f.offset_m3])


def test_fit_uses_only_digs_with_both_numbers_and_refuses_too_few_or_degenerate():
    f = fit_calibration([0.1, None, 0.3, 0.5, float("nan")], [0.1, 0.2, None, 0.5, 0.7])
    assert f.n == 2 and f.slope == pytest.approx(1.0) and f.offset_m3 == pytest.approx(0.0, abs=1e-12)
    assert f.r2 == 1.0
    with pytest.raises(CalibrationError, match="1 dig.*at least 2"):
        fit_calibration([0.1, None], [0.1, 0.2])
    with pytest.raises(CalibrationError, match="0 dig"):
        fit_calibration([], [])
    with pytest.raises(CalibrationError, match="same accumulated bucket volume"):
        fit_calibration([0.1, 0.12, 0.11], [0.2, 0.2, 0.2])
    with pytest.raises(CalibrationError, match="3 ground volumes but 2"):
        fit_calibration([0.1, 0.2, 0.3], [0.1, 0.2])
    # a falling line: no swell explains it, so none is given (and it is not written as NaN into JSON)
    f = fit_calibration([0.3, 0.2, 0.1], [0.1, 0.2, 0.3])
    assert f.slope == pytest.approx(-1.0) and np.isnan(f.swell)


# --- reading a calibration ------------------------------------------------------------------------------

def test_load_calibration_from_a_metrics_file_and_from_a_bare_json(tmp_path):
    m = tmp_path / "metrics.json"
    m.write_text(json.dumps({"scenario": "a", "calibration": {
        "fit": {"slope": 0.8, "offset_m3": 0.01, "r2": 0.99, "n": 5, "swell": 0.25, "source": cal.THIS_RUN},
        "applied": {"slope": 2.0, "offset_m3": 0.5, "r2": None, "n": 0, "swell": None, "source": "other"}}}))
    f = load_calibration(m)
    assert (f.slope, f.offset_m3, f.r2, f.n, f.source) == (0.8, 0.01, 0.99, 5, str(m))  # the run's own fit
    assert f.swell == pytest.approx(0.25)
    bare = tmp_path / "cal.json"
    bare.write_text(json.dumps({"slope": 0.9, "offset_m3": -0.002}))
    f = load_calibration(bare)
    assert (f.slope, f.offset_m3, f.n, f.source) == (0.9, -0.002, 0, str(bare)) and np.isnan(f.r2)
    assert f.swell == pytest.approx(1 / 0.9 - 1)
    nested = tmp_path / "nested.json"
    nested.write_text(json.dumps({"calibration": {"slope": 0.7, "offset_m3": 0.0, "r2": 0.9}}))
    assert load_calibration(nested).slope == 0.7


@pytest.mark.parametrize("content, message", [
    (None, "cannot read"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ({"offset_m3": 0.01}, r"calibration\.json: slope: missing"),
    ({"slope": 0.8}, "offset_m3: missing"),
    ({"slope": "0.8", "offset_m3": 0.0}, "slope: expected a finite positive number"),
    ({"slope": -0.8, "offset_m3": 0.0}, "slope: expected a finite positive number"),
    ({"slope": 0.8, "offset_m3": True}, "offset_m3: expected a finite number"),
    ({"calibration": None}, "calibration: null"),
    ({"calibration": {"fit": None, "note": "no bucket camera"}}, r"calibration\.fit: null.*no bucket camera"),
    ({"calibration": {"fit": {"slope": 0.8}}}, r"calibration\.fit\.offset_m3: missing"),
])
def test_load_calibration_refuses_a_bad_file_in_one_line_naming_it_and_the_field(tmp_path, content, message):
    p = tmp_path / "calibration.json"
    if content is not None:
        p.write_text(content if isinstance(content, str) else json.dumps(content))
    with pytest.raises(CalibrationError, match=message) as e:
        load_calibration(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)
    assert isinstance(e.value, ValueError)  # the CLIs turn it into one line and exit 2


# --- hand-built run states ------------------------------------------------------------------------------

GRID = Grid(0.0, 0.0, 0.1, 4, 4)


def _height(z: float) -> HeightGrid:
    return HeightGrid(GRID, np.full((4, 4), z), np.ones((4, 4), int), np.zeros((4, 4)))


def _volume(net: float) -> VolumeResult:
    return VolumeResult(cut_m3=net, fill_m3=0.0, net_m3=net, coverage=1.0, sigma_m3=1e-4, cells=16, filled_cells=0)


def scenario(name, bucket_loose, slope, offset, noise=0.0, seed=0, ground_est=None, truth=True):
    """Digs with these loose bucket volumes (m³); true ground = slope * true accumulated bucket + offset; the
    estimates are the truths with a little noise (ground_est: the ground estimates, None = no ground)."""
    rng = np.random.default_rng(seed)
    n = len(bucket_loose)
    acc_t = np.cumsum(bucket_loose)
    ground_t = slope * acc_t + offset
    bucket_e = np.asarray(bucket_loose) * (1 + rng.normal(0, noise, n))
    acc_e = np.cumsum(bucket_e)
    ground_e = ground_t * (1 + rng.normal(0, noise, n)) if ground_est is None else ground_est
    pts = np.zeros((10, 3))
    caps = [Capture(CAPTURE, i, float(i), pts, 3) for i in range(n)]
    reg = {i: RegistrationCheck(Registration(np.eye(4), 0.95, 0.002, "icp_point_to_plane"), True) for i in range(n)}
    ground = GroundVolumes(_height(0.0), {i: GroundVolume(_height(-0.01 * (i + 1)), _volume(float(g)))
                                          for i, g in enumerate(ground_e) if g is not None})
    bucket = BucketVolumes({i: BucketEstimate(i, BucketVolume(float(bucket_e[i]), 2e-4, 0.97, 0.9, 0.0015, np.eye(4),
                                                              True, "ok"), float(acc_e[i]), frames=4)
                            for i in range(n)}, mesh="models/meshes/bucket.stl")
    st = RunState(recording=f"{name}.mcap",
                  metadata=Metadata(name, 1, [[0, 0], [0.4, 0], [0.4, 0.4]], {}, digs=n),
                  region=DigRegion([[0, 0], [0.4, 0], [0.4, 0.4]], GRID, np.ones((4, 4), bool)),
                  captures=Captures(Capture(REFERENCE, 0, 0.0, pts), caps), registration=reg, ground=ground,
                  bucket_volumes=bucket)
    if truth:
        st.truth = Truth({i: TruthDig(float(ground_t[i]), float(ground_t[i]), float(bucket_loose[i]), "soil")
                          for i in range(n)})
    return st


LOOSE_A = [0.020, 0.022, 0.018, 0.025, 0.021]
LOOSE_B = [0.015, 0.030, 0.012, 0.027, 0.019, 0.024]


def test_stage_fits_this_run_in_sample_and_scores_the_predictions():
    st = scenario("a", LOOSE_A, 0.8, 0.01)
    c = cal.calibration(st)
    assert c.fit is not None and c.applied is c.fit and "in sample" in c.note
    assert c.fit.slope == pytest.approx(0.8, rel=1e-9) and c.fit.offset_m3 == pytest.approx(0.01, abs=1e-12)
    assert c.fit.n == 5 and c.fit.swell == pytest.approx(0.25)
    assert sorted(c.predicted_m3) == list(range(5))
    st.calibration = c
    for p in cal.predictions(st):
        assert p.error_m3 == pytest.approx(0.0, abs=1e-12) and p.within_target is True
    tf = cal.truth_fit(st)
    assert tf.source == cal.TRUTH and tf.slope == pytest.approx(0.8) and tf.offset_m3 == pytest.approx(0.01)


def test_fitted_on_one_scenario_applied_to_another_out_of_sample(tmp_path):
    a = scenario("a", LOOSE_A, 0.8, 0.01, noise=0.01, seed=1)
    a.calibration = cal.calibration(a)
    (tmp_path / "a").mkdir()
    metrics_a = tmp_path / "a" / "metrics.json"
    metrics_a.write_text(json.dumps(metrics_dict(a), allow_nan=False))
    # scenario B loses 3 litres more at once than A (offset 0.013): A's line is 0.003 m³ low, over 5 % on the
    # small early volumes, within it on the later ones
    b = scenario("b", LOOSE_B, 0.8, 0.013, noise=0.01, seed=2)
    b.cfg = MonitorConfig(calibration=metrics_a)
    c = cal.calibration(b)
    b.calibration = c
    assert c.applied.source == str(metrics_a) and c.applied.slope == a.calibration.fit.slope
    assert c.fit.slope != c.applied.slope and "out of sample" in c.note
    acc = np.array([b.bucket_volumes.digs[i].accumulated_m3 for i in range(6)])
    expected = a.calibration.fit.slope * acc + a.calibration.fit.offset_m3
    assert [c.predicted_m3[i] for i in range(6)] == pytest.approx(expected, rel=1e-12)
    preds = cal.predictions(b)
    assert [p.index for p in preds] == list(range(6))
    for p, e in zip(preds, expected):
        t = b.truth.digs[p.index].ground_volume_truth_m3
        assert p.ground_volume_truth_m3 == t and p.error_m3 == pytest.approx(e - t, abs=1e-15)
        assert p.error_pct == pytest.approx(100 * (e - t) / t)
        assert p.within_target is bool(abs(e - t) <= CALIBRATED_GROUND_VOLUME.rel * t)
    # not vacuous: the verdicts differ between digs and within target agrees with the errors
    assert {p.within_target for p in preds} == {True, False}
    m = metrics_dict(b)["calibration"]
    assert m["in_sample"] is False and m["applied"]["source"] == str(metrics_a)
    assert [r["error_m3"] for r in m["predicted"]] == [p.error_m3 for p in preds]


def test_stage_without_bucket_part_too_few_digs_or_a_bad_file(tmp_path):
    st = scenario("a", LOOSE_A, 0.8, 0.01)
    st.bucket_volumes = None
    c = cal.calibration(st)
    assert c.fit is None and c.applied is None and c.predicted_m3 == {} and "no bucket camera" in c.note
    st.bucket_volumes = BucketVolumes({}, mesh="m.stl", note="the recording has no bucket camera")
    assert "the recording has no bucket camera" in cal.calibration(st).note
    one = scenario("one", LOOSE_A[:1], 0.8, 0.01)
    c = cal.calibration(one)
    assert c.fit is None and c.applied is None and "at least 2" in c.note
    bad = tmp_path / "cal.json"
    bad.write_text("{}")
    one.cfg = MonitorConfig(calibration=bad)
    with pytest.raises(CalibrationError, match="cal.json: slope: missing"):
        cal.calibration(one)
    bad.write_text(json.dumps({"slope": 0.8, "offset_m3": 0.01}))
    c = cal.calibration(one)  # one dig cannot be fitted, but it can be predicted with another run's line
    assert c.fit is None and c.predicted_m3 == {0: pytest.approx(0.8 * 0.02 + 0.01)}


def test_ground_hidden_is_still_predicted_from_the_bucket():
    st = scenario("hidden", LOOSE_A, 0.8, 0.01, ground_est=[0.026, 0.0436, None, None, None])
    c = cal.calibration(st)
    assert c.fit.n == 2 and sorted(c.predicted_m3) == list(range(5))


# --- metrics ----------------------------------------------------------------------------------------------

def test_metrics_bucket_keys_and_calibration():
    st = scenario("a", LOOSE_A, 0.8, 0.01, noise=0.02, seed=4)
    st.bucket_volumes.digs[2] = BucketEstimate(2, None, None, note="no show of this dig")
    st.bucket_volumes.digs[3] = dataclasses.replace(st.bucket_volumes.digs[3], accumulated_m3=None)
    st.bucket_volumes.digs[4] = dataclasses.replace(st.bucket_volumes.digs[4], accumulated_m3=None)
    st.calibration = cal.calibration(st)
    m = metrics_dict(st)
    json.dumps(m, allow_nan=False)
    d0, d2 = m["digs"][0], m["digs"][2]
    assert set(DIG_KEYS) <= set(d0)
    b0 = st.bucket_volumes.digs[0]
    assert d0["bucket_volume_m3"] == b0.volume_m3 and d0["bucket_volume_sigma_m3"] == 2e-4
    assert d0["bucket_volume_accumulated_m3"] == b0.accumulated_m3 and d0["bucket_coverage"] == 0.97
    assert d0["bucket_registration"]["fitness"] == 0.9 and d0["bucket_registration"]["rmse_m"] == 0.0015
    assert d0["bucket_registration"]["accepted"] is True and "bucket_note" not in d0
    assert d0["bucket_volume_truth_m3"] == LOOSE_A[0]
    assert d0["bucket_error_m3"] == pytest.approx(b0.volume_m3 - LOOSE_A[0])
    assert d0["bucket_within_target"] is BUCKET_VOLUME.within(b0.volume_m3, LOOSE_A[0])
    assert m["digs"][4]["bucket_volume_accumulated_truth_m3"] == pytest.approx(sum(LOOSE_A))
    assert d2["bucket_volume_m3"] is None and d2["bucket_registration"] is None
    assert d2["bucket_note"] == "no show of this dig"
    assert d2["bucket_error_m3"] is None and d2["bucket_within_target"] is None
    c = m["calibration"]
    assert set(c) >= {"fit", "applied", "predicted", "truth_fit", "paper_offset_m3", "note"}
    assert c["fit"]["n"] == 2 and c["paper_offset_m3"] == PAPER_CALIBRATION_OFFSET_M3 and c["in_sample"] is True
    assert [p["index"] for p in c["predicted"]] == [0, 1]  # only digs with an accumulated bucket volume
    assert c["truth_fit"]["slope"] == pytest.approx(0.8) and c["truth_fit"]["n"] == 5
    ground = [st.ground.digs[i].volume.net_m3 for i in (0, 1)]
    acc = [st.bucket_volumes.digs[i].accumulated_m3 for i in (0, 1)]
    assert c["mean_difference_m3"] == pytest.approx(np.mean(np.subtract(ground, acc)))


def test_metrics_without_bucket_part_have_the_keys_null_and_estimates_do_not_depend_on_truth():
    st = scenario("a", LOOSE_A, 0.8, 0.01, truth=False)
    st.bucket_volumes = None
    st.calibration = cal.calibration(st)
    m = metrics_dict(st)
    json.dumps(m, allow_nan=False)
    for d in m["digs"]:
        assert all(k in d and d[k] is None for k in BUCKET_KEYS), d
        assert d["bucket_note"] == "no bucket camera"
        assert not any(k.endswith("_truth_m3") or k.startswith("bucket_error") for k in d)
    c = m["calibration"]
    assert c["fit"] is None and c["applied"] is None and c["truth_fit"] is None and c["predicted"] == []
    assert c["mean_difference_m3"] is None and "no bucket camera" in c["note"]
    # without the stage there is no calibration at all
    st.calibration = None
    assert metrics_dict(st)["calibration"] is None
    # with truth, the estimate keys are the same
    a, b = scenario("a", LOOSE_A, 0.8, 0.01, truth=False), scenario("a", LOOSE_A, 0.8, 0.01)
    a.calibration, b.calibration = cal.calibration(a), cal.calibration(b)
    for da, db in zip(metrics_dict(a)["digs"], metrics_dict(b)["digs"]):
        assert {k: v for k, v in db.items() if k in da} == da


# --- report and plots -------------------------------------------------------------------------------------

def test_report_has_the_table2_rows_the_fits_and_the_out_of_sample_table(tmp_path):
    a = scenario("a", LOOSE_A, 0.8, 0.01)
    a.calibration = cal.calibration(a)
    f = tmp_path / "a.json"
    f.write_text(json.dumps({"slope": a.calibration.fit.slope, "offset_m3": a.calibration.fit.offset_m3}))
    b = scenario("b", LOOSE_B, 0.78, 0.01, noise=0.01, seed=2)
    b.cfg, b.out = MonitorConfig(calibration=f), tmp_path / "out"
    b.calibration = cal.calibration(b)
    text = write_report(b).read_text()
    assert "## Ground vs accumulated bucket volume (paper Table 2" in text
    for i in range(6):
        g, acc = b.ground.digs[i].volume.net_m3, b.bucket_volumes.digs[i].accumulated_m3
        gt = b.truth.digs[i].ground_volume_truth_m3
        bt = sum(LOOSE_B[:i + 1])
        assert f"| {i} | {g:.4f} | {gt:.4f} | {acc:.4f} | {bt:.4f} | {g - acc:.4f} | {gt - bt:.4f} |" in text
    assert f"{PAPER_CALIBRATION_OFFSET_M3:.3f} m³" in text
    assert f"| this run (estimates) | {b.calibration.fit.slope:.4f} |" in text
    assert f"| applied: {f} | {a.calibration.fit.slope:.4f} |" in text
    assert f"out of sample: fitted on {f}" in text and CALIBRATED_GROUND_VOLUME.text in text
    p0 = cal.predictions(b)[0]
    assert f"| 0 | {p0.bucket_accumulated_m3:.4f} | {p0.ground_predicted_m3:.4f} |" in text
    head, _, tail = BUCKET_VOLUME.text.partition(", ")
    assert f"within {head} of truth, {tail}" in text


def test_report_without_a_bucket_camera_says_so_in_one_line(tmp_path):
    st = scenario("a", LOOSE_A, 0.8, 0.01)
    st.bucket_volumes, st.out = None, tmp_path
    st.calibration = cal.calibration(st)
    text = write_report(st).read_text()
    assert "Table 2" not in text and "Calibration" not in text and "## Bucket" not in text
    assert len([ln for ln in text.splitlines() if "no bucket camera" in ln]) == 1
    assert "| dig | estimate m³ |" in text  # today's table is still there


def _bucket_scan(st, index, T):
    """A scan in the scan frame (p_scan = T p_bucket): points on the CAD mesh and a flat soil surface."""
    import trimesh

    from perception.bucket import Bucket
    mesh = Bucket.load().mesh
    p, _ = trimesh.sample.sample_surface(mesh, 3000, seed=1)
    lo, hi = mesh.bounds
    soil = np.column_stack([np.random.default_rng(0).uniform(lo[0], hi[0], 500),
                            np.random.default_rng(1).uniform(lo[1], hi[1], 500), np.full(500, 0.5 * hi[2])])
    pb = np.vstack([p, soil])
    return BucketScan(index, 1.0, pb @ T[:3, :3].T + T[:3, 3], np.eye(4), 4, 1), p


def _rot_z(deg, t):
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = t
    return T


def test_the_scan_is_mapped_into_the_bucket_frame_by_the_inverse_transform():
    st = scenario("a", LOOSE_A, 0.8, 0.01)
    T = _rot_z(3.0, [0.02, -0.01, 0.005])
    scan, on_mesh = _bucket_scan(st, 4, T)
    back = scan_in_bucket_frame(scan.points, T)
    assert back[:len(on_mesh)] == pytest.approx(on_mesh, abs=1e-12)
    assert not np.allclose(scan.points[:len(on_mesh)], on_mesh, atol=1e-3)  # the transform mattered


def test_plots_are_written_only_where_there_is_data(tmp_path):
    st = scenario("a", LOOSE_A, 0.8, 0.01, noise=0.01)
    st.calibration = cal.calibration(st)
    T = _rot_z(2.0, [0.01, 0.0, 0.0])
    st.bucket_volumes.digs[4] = dataclasses.replace(st.bucket_volumes.digs[4], volume=dataclasses.replace(
        st.bucket_volumes.digs[4].volume, transform=T))
    st.bucket_volumes.digs[3] = dataclasses.replace(st.bucket_volumes.digs[3], volume=dataclasses.replace(
        st.bucket_volumes.digs[3].volume, accepted=False, volume_m3=None))
    st.bucket_scans = {3: _bucket_scan(st, 3, T)[0], 4: _bucket_scan(st, 4, T)[0]}
    st.out = tmp_path / "full"
    paths = write_plots(st)
    names = [p.name for p in paths]
    assert BUCKET_PLOTS <= set(names) and len(names) == len(set(names)) == 6
    assert all(p.is_file() and p.stat().st_size > 1000 for p in paths)
    assert sorted(p.name for p in (tmp_path / "full" / "plots").iterdir()) == sorted(names)
    # the report shows them in the bucket section
    st.plots = paths
    text = write_report(st).read_text()
    assert text.index("![bucket_vs_ground.png]") > text.index("## Ground vs accumulated bucket")
    assert "![volume_vs_truth.png]" in text
    # no scan: no registration figure
    st.bucket_scans, st.out = None, tmp_path / "noscan"
    assert {p.name for p in write_plots(st)} & BUCKET_PLOTS == BUCKET_PLOTS - {"bucket_registration.png"}
    # no bucket part: today's three figures, nothing else
    st.bucket_volumes, st.out = None, tmp_path / "none"
    st.calibration = cal.calibration(st)
    assert len(write_plots(st)) == 3 and not (set(p.name for p in (tmp_path / "none" / "plots").iterdir())
                                              & BUCKET_PLOTS)


# --- in the pipeline ----------------------------------------------------------------------------------------

def test_the_stage_in_the_pipeline_on_a_log_without_a_bucket_camera(tmp_path):
    """After the bucket stage in monitor.STAGES: a calibration part with its note,
    metrics keys null, the report's one line; a bad calibration file stops the run with a one-line ValueError."""
    from pipeline.monitor import STAGES, run_pipeline
    from test_pipeline_fieldlog import REGION, write_field_log
    rec = write_field_log(tmp_path / "rec.mcap", pits=(False, True), markers=True,
                          metadata={"scenario": "pit", "seed": 5, "dig_region": REGION})
    assert [s.adds for s in STAGES].index("calibration") > [s.adds for s in STAGES].index("bucket_volumes")
    st = run_pipeline(rec, out=tmp_path / "o")
    assert st.calibration.fit is None and "no bucket camera" in st.calibration.note
    m = json.loads(st.metrics_file.read_text())
    assert m["calibration"]["fit"] is None and m["calibration"]["paper_offset_m3"] == PAPER_CALIBRATION_OFFSET_M3
    assert all(m["digs"][0][k] is None for k in BUCKET_KEYS)
    assert "no bucket camera" in st.report.read_text() and "Table 2" not in st.report.read_text()
    assert not {p.name for p in st.plots} & BUCKET_PLOTS
    bad = tmp_path / "cal.json"
    bad.write_text(json.dumps({"slope": 0}))
    with pytest.raises(ValueError, match=r"cal\.json: slope: expected a finite positive number"):
        run_pipeline(rec, cfg=MonitorConfig(calibration=bad))
