"""Issue 7, volumes: no volume without coverage, partial cells by their covered area, cut and fill beyond a
level of detection under noise, and the cloud readers fuzzed (a result or a CloudError, nothing else)."""
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from perception.volume import LOD_K, cloud_cut_fill
from pipeline.cli import main
from pipeline.clouds import CloudError, read_cloud
from pipeline.monitor import MonitorConfig, run_pipeline
from pipeline.metrics import metrics_dict
from test_pipeline_fieldlog import CAM, R_CAM, REGION, FieldLog, ground, write_field_log
from test_volume_cli import write


def cloud(rng, fn, n, half, noise):
    xy = rng.uniform(-half, half, (n, 2))
    return np.column_stack([xy, fn(xy[:, 0], xy[:, 1]) + rng.normal(0, noise, n)])


FLAT = lambda x, y: np.zeros_like(x)


# --- 5. no volume without coverage --------------------------------------------------------------------
def _volume_case(tmp_path, case):
    rng = np.random.default_rng(5)
    a = write(tmp_path / "a.xyz", cloud(rng, FLAT, 2000, 1.0, 0.001))
    if case == "clouds_apart":
        b = write(tmp_path / "b.xyz", cloud(rng, FLAT, 2000, 1.0, 0.001) + [5.0, 0.0, 0.0])
        return ["volume", str(a), str(b)], "do not overlap"
    if case == "clouds_apart_filled":
        b = write(tmp_path / "b.xyz", cloud(rng, FLAT, 2000, 1.0, 0.001) + [5.0, 0.0, 0.0])
        return ["volume", str(a), str(b), "--fill"], "do not overlap"
    if case == "roi_between_the_clouds":  # each cloud reaches into the ROI, but they meet nowhere
        b = write(tmp_path / "b.xyz", cloud(rng, FLAT, 2000, 1.0, 0.001) + [2.5, 0.0, 0.0])
        return ["volume", str(a), str(b), "--roi", "0.5,2,-1,1"], "do not overlap"
    if case == "interleaved":  # bounding boxes overlap, no cell is measured by both
        xy = np.stack(np.meshgrid(np.arange(20) * 0.1, np.arange(20) * 0.1), -1).reshape(-1, 2)
        even = (np.round(xy[:, 0] / 0.1) % 2) == 0
        np.savetxt(tmp_path / "a.xyz", np.column_stack([xy[even], np.zeros(even.sum())]))
        b = tmp_path / "b.xyz"
        np.savetxt(b, np.column_stack([xy[~even], np.zeros((~even).sum())]))
        return ["volume", str(a), str(b), "--cell", "0.1"], "no cell of 0.1 m is measured in both"
    log = write_field_log(tmp_path / "f.mcap", metadata={"dig_region": [[40, 40], [41, 40], [41, 41], [40, 41]]}
                          if case == "metadata_region_off_the_terrain" else None)
    args = ["monitor", str(log), "--out", str(tmp_path / "o")]
    if case == "region_outside_the_clouds":
        return args + ["--region", "20,20;21,20;21,21;20,21"], "no reference point falls inside it"
    if case == "metadata_region_off_the_terrain":
        return args, "no reference point falls inside it"
    if case == "region_of_zero_area":
        return args + ["--region", "0,0;1,1;2,2"], "zero area"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["clouds_apart", "clouds_apart_filled", "roi_between_the_clouds", "interleaved",
                                  "region_outside_the_clouds", "metadata_region_off_the_terrain",
                                  "region_of_zero_area"])
def test_a_region_without_coverage_is_an_error_never_a_volume(tmp_path, capsys, case):
    args, says = _volume_case(tmp_path, case)
    assert main(args) == 2
    cap = capsys.readouterr()
    err = cap.err.strip()
    assert len(err.splitlines()) == 1 and says in err, err
    assert "within" not in cap.out and not (tmp_path / "o").exists()


def test_a_dig_the_camera_did_not_see_gets_no_volume_and_a_note(tmp_path):
    """One capture sees everything but the dig region: null, a note, no score, never within target."""
    rng = np.random.default_rng(9)
    log = FieldLog(tmp_path / "blind.mcap", {"scenario": "blind", "dig_region": REGION})
    log.extrinsic(0.0, R_CAM, CAM)
    log.cloud(1.0, (ground(rng, False) - CAM) @ R_CAM)
    blind = ground(rng, True)
    blind = blind[~((np.abs(blind[:, 0]) < 0.85) & (np.abs(blind[:, 1]) < 0.75))]
    log.cloud(2.0, (blind - CAM) @ R_CAM)
    log.close()
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps({"digs": [{"index": 0, "ground_volume_truth_m3": 0.0, "bank_volume_truth_m3": 0,
                                           "bucket_volume_truth_m3": 0, "material": "soil"}]}))
    st = run_pipeline(tmp_path / "blind.mcap", truth)
    d = metrics_dict(st)["digs"][0]
    assert d["ground_volume_m3"] is None and "coverage" in d["note"] and "within_target" not in d
    assert st.scores == {}


# --- 6. partial cells ---------------------------------------------------------------------------------
PIT_01 = lambda x, y: np.where((np.abs(x) < 0.25) & (np.abs(y) < 0.25), -0.4, 0.0)  # 0.1 m³ on a 2 x 2 m site


@pytest.mark.parametrize("cell, roi", [(0.05, None), (0.3, None), (3.0, None), (10.0, None), (1e6, None),
                                       (3.0, "-5,5,-5,5"), (0.7, "-0.9,0.9,-0.9,0.9")])
def test_cells_past_the_clouds_count_by_their_covered_area(tmp_path, capsys, cell, roi):
    rng = np.random.default_rng(6)
    ref = write(tmp_path / "r.xyz", cloud(rng, FLAT, 100_000, 1.0, 0.0))
    cur = write(tmp_path / "c.xyz", cloud(rng, PIT_01, 100_000, 1.0, 0.0))
    args = ["volume", str(ref), str(cur), "--cell", str(cell), "--json"] + (["--roi", roi] if roi else [])
    assert main(args) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["net_m3"] == pytest.approx(0.1, rel=0.03)  # the pit lies inside every ROI here
    assert r["cut_m3"] == pytest.approx(0.1, rel=0.03)


# --- 13. level of detection ---------------------------------------------------------------------------
PIT = lambda x, y: np.where((np.abs(x + 0.9) < 0.3) & (np.abs(y) < 0.3), -0.2, 0.0)      # 0.072 m³ cut
MOUND = lambda x, y: np.clip(0.15 * (1 - np.hypot(x - 0.9, y) / 0.5), 0, None)             # 0.03927 m³ fill
CUT_M3, FILL_M3 = 0.6 * 0.6 * 0.2, np.pi * 0.5 ** 2 * 0.15 / 3


@pytest.mark.parametrize("seed", [0, 1])
def test_cut_and_fill_within_3_percent_on_noisy_analytic_clouds(seed):
    rng = np.random.default_rng(seed)
    ref = cloud(rng, FLAT, 600_000, 2.0, 0.003)
    cur = cloud(rng, lambda x, y: PIT(x, y) + MOUND(x, y), 600_000, 2.0, 0.003)
    raw = cloud_cut_fill(ref, cur, 0.05, lod_k=0.0)
    v = cloud_cut_fill(ref, cur, 0.05)
    assert raw.fill_m3 > 1.05 * FILL_M3  # the defect: noise on flat ground counted as fill
    assert v.lod_k == LOD_K and v.below_lod_cells > 0.5 * v.cells
    assert v.cut_m3 == pytest.approx(CUT_M3, rel=0.03) and v.fill_m3 == pytest.approx(FILL_M3, rel=0.03)
    assert v.net_m3 == raw.net_m3 == pytest.approx(CUT_M3 - FILL_M3, rel=0.02)  # the net is never thresholded
    d = v.as_dict()
    assert {"cut_m3", "fill_m3", "net_m3", "lod_k", "below_lod_cells"} <= set(d)
    assert f"beyond {LOD_K:g} sigma" in v.summary()


def test_the_pipeline_reports_thresholded_cut_and_fill_and_k(tmp_path):
    log = write_field_log(tmp_path / "f.mcap", markers=True, metadata={"scenario": "pit", "dig_region": REGION})
    d = metrics_dict(run_pipeline(log))["digs"][0]
    every = metrics_dict(run_pipeline(log, cfg=MonitorConfig(lod_k=0.0)))["digs"][0]
    assert d["lod_k"] == LOD_K and every["lod_k"] == 0.0
    assert d["ground_volume_m3"] == every["ground_volume_m3"]
    assert d["fill_m3"] < every["fill_m3"] / 3  # noise is not fill
    assert d["cut_m3"] == pytest.approx(0.8 * 0.6 * 0.2, rel=0.03)


# --- 15. cloud readers, fuzzed ------------------------------------------------------------------------
def read_or_cloud_error(path):
    try:
        p = read_cloud(path)
    except CloudError as exc:
        assert len(str(exc).splitlines()) == 1 and str(path) in str(exc)
        return
    assert p.ndim == 2 and p.shape[1] == 3 and len(p) > 0 and np.isfinite(p).all()


EXTS = [".xyz", ".ply", ".pcd", ".las"]
HEADERS = {".ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
                   b"property float z\nend_header\n",
           ".pcd": b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5\n"
                   b"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 5\nDATA binary\n",
           ".xyz": b"", ".las": b"LASF"}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ext=st.sampled_from(EXTS), data=st.binary(max_size=600), header=st.booleans())
def test_fuzz_cloud_files_random_bytes(tmp_path, ext, data, header):
    p = tmp_path / f"c{ext}"
    p.write_bytes((HEADERS[ext] if header else b"") + data)
    read_or_cloud_error(p)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ext=st.sampled_from(EXTS), text=st.text(alphabet="0123456789 .-+eEnaifNI\n,\tplyvertex", max_size=300))
def test_fuzz_cloud_files_random_text(tmp_path, ext, text):
    p = tmp_path / f"t{ext}"
    p.write_text(text)
    read_or_cloud_error(p)


@pytest.mark.parametrize("ext, head", [
    (".ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000000\nproperty float x\n"
             b"property float y\nproperty float z\nend_header\n"),
    (".ply", b"ply\nformat ascii 1.0\nelement vertex 100000000000\nproperty float x\nproperty float y\n"
             b"property float z\nend_header\n1 2 3\n"),
    (".pcd", b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000000\n"
             b"HEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1000000000000\nDATA binary\n")])
def test_headers_that_claim_more_points_than_the_file_holds(tmp_path, ext, head):
    p = tmp_path / f"h{ext}"
    p.write_bytes(head + bytes(120))
    with pytest.raises(CloudError, match="more than its"):
        read_cloud(p)


def test_a_las_header_that_claims_more_points_than_the_file_holds(tmp_path):
    import struct
    p = write(tmp_path / "ok.las", cloud(np.random.default_rng(1), FLAT, 100, 1.0, 0.01))
    b = bytearray(p.read_bytes())
    struct.pack_into("<I", b, 107, 10 ** 9)  # LAS 1.2 legacy point count
    p.write_bytes(bytes(b))
    with pytest.raises(CloudError, match="more than its"):
        read_cloud(p)


@pytest.mark.parametrize("cell", [0.05, 0.3, 3.0, 10.0, 1e6])
def test_cells_past_a_round_footprint_count_by_the_covered_area(cell):
    """A disk-shaped site (no rectangle to clip to) with a 0.1 m^3 pit: cells count by what the clouds cover."""
    from perception.volume import cloud_cut_fill
    rng = np.random.default_rng(3)
    n = 150_000
    r, a = np.sqrt(rng.uniform(0, 1, n)), rng.uniform(0, 2 * np.pi, n)
    xy = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    pit = (np.abs(xy[:, 0]) < 0.25) & (np.abs(xy[:, 1]) < 0.2)  # 0.5 x 0.4 x 0.5 m
    ref = np.column_stack([xy, np.zeros(n)])
    cur = np.column_stack([xy, np.where(pit, -0.5, 0.0)])
    assert cloud_cut_fill(ref, cur, cell).net_m3 == pytest.approx(0.1, rel=0.03)
    # an ROI smaller than one cell: only the points inside it count
    assert cloud_cut_fill(ref, cur, cell, roi=(-0.5, 0.5, -0.5, 0.5)).net_m3 == pytest.approx(0.1, rel=0.03)
