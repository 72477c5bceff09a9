"""Every method behind perception.registration.register(): a known 2 deg / 5 cm perturbation of a synthetic
terrain recovered, failures reported (not raised), bad input refused in one line, and the NDT's parts."""
import math
import sys

import numpy as np
import pytest

from perception import registration as reg
from perception.registration import METHODS, NdtGrid, Registration, register, rotation_error_deg

from test_registration import rot, terrain

# stated tolerances (deg, m): the default must meet the project's target (DESIGN.md: 0.1 deg, 5 mm); each other
# method is held to what it reaches here with margin (measured: p2p 0.009 deg / 0.1 mm, GICP 0.004 / 0.04,
# NDT 0.002 / 0.08, CPD 0.006 / 0.04)
TOLERANCE = {"icp_point_to_plane": (0.1, 0.005), "icp_point_to_point": (0.1, 0.005), "gicp": (0.1, 0.005),
             "ndt": (0.1, 0.005), "cpd": (0.1, 0.005)}


def has_probreg() -> bool:
    try:
        import probreg  # noqa: F401
        return True
    except ImportError:
        return False


@pytest.fixture(scope="module")
def perturbed():
    rng = np.random.default_rng(4)
    target = terrain(rng)
    R, t = rot([0.3, 1.0, 0.5], 2.0), np.array([0.03, -0.03, 0.025])  # |t| = 4.9 cm
    source = (target - t) @ R + rng.normal(0, 0.002, target.shape)  # target = R source + t
    return source, target, R, t


@pytest.mark.parametrize("method", METHODS)
def test_each_method_recovers_two_degrees_and_five_centimetres(perturbed, method):
    if method == "cpd" and not has_probreg():
        pytest.skip("probreg (the optional cpd extra) is not installed")
    source, target, R, t = perturbed
    r = register(source, target, method, max_distance=0.15, voxel=0.03)
    assert r.converged and r.note is None and r.method == method
    deg, m = TOLERANCE[method]
    assert rotation_error_deg(r.transform[:3, :3], R) <= deg
    assert np.linalg.norm(r.transform[:3, 3] - t) <= m
    assert r.fitness > 0.9 and r.rmse < 0.02


def test_the_default_is_unchanged_point_to_plane_icp(perturbed):
    source, target, R, t = perturbed
    a = register(source, target, max_distance=0.15, voxel=0.03)
    b = register(source, target, "icp_point_to_plane", max_distance=0.15, voxel=0.03)
    assert a.method == "icp_point_to_plane" and np.array_equal(a.transform, b.transform)
    assert rotation_error_deg(a.transform[:3, :3], R) <= 0.1 and np.linalg.norm(a.transform[:3, 3] - t) <= 0.005


def test_a_failing_method_is_reported_not_raised():
    rng = np.random.default_rng(1)
    a = terrain(rng, 5000)
    far = a + [50.0, 0.0, 0.0]  # nothing of the target within any NDT cell of the source
    r = register(a, far, "ndt", max_distance=0.1, voxel=0.03)
    assert isinstance(r, Registration) and not r.converged and r.fitness == 0.0 and math.isinf(r.rmse)
    assert r.note.startswith("ndt failed:") and "\n" not in r.note
    assert np.array_equal(r.transform, np.eye(4))  # the initial guess, untouched


def test_a_library_error_is_reported(monkeypatch):
    def boom(*a):
        raise RuntimeError("solver exploded\nsecond line")
    monkeypatch.setitem(reg._METHODS, "gicp", boom)
    rng = np.random.default_rng(2)
    a = terrain(rng, 2000)
    r = register(a, a, "gicp")
    assert not r.converged and r.note == "gicp failed: solver exploded"


def test_a_non_rigid_or_non_finite_result_is_reported(monkeypatch):
    monkeypatch.setitem(reg._METHODS, "icp_point_to_point", lambda *a: np.diag([2.0, 1.0, 1.0, 1.0]))
    a = terrain(np.random.default_rng(3), 2000)
    r = register(a, a, "icp_point_to_point")
    assert not r.converged and "diverged" in r.note


def test_cpd_without_probreg_is_a_reported_failure(monkeypatch):
    monkeypatch.setitem(sys.modules, "probreg", None)  # import probreg now raises ImportError
    a = terrain(np.random.default_rng(5), 2000)
    r = register(a, a, "cpd")
    assert not r.converged and "probreg is not installed" in r.note


@pytest.mark.parametrize("src, tgt, says", [
    (np.zeros((0, 3)), np.zeros((20, 3)), "source needs at least 10 points"),
    (np.zeros((20, 3)), np.zeros((20, 2)), "target needs at least 10 points"),
    (np.full((20, 3), np.nan), np.zeros((20, 3)), "source has 20 points with NaN"),
    (np.zeros((20, 3)), np.r_[np.zeros((19, 3)), [[0.0, np.inf, 0.0]]], "target has 1 points with NaN"),
])
@pytest.mark.parametrize("method", METHODS)
def test_bad_input_is_a_one_line_value_error(src, tgt, says, method):
    with pytest.raises(ValueError) as e:
        register(src, tgt, method)
    assert says in str(e.value) and "\n" not in str(e.value)


def test_bad_init_and_parameters():
    a = terrain(np.random.default_rng(6), 100)
    with pytest.raises(ValueError, match="init must be a finite 4x4"):
        register(a, a, "ndt", init=np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="max_distance and voxel"):
        register(a, a, "gicp", voxel=0.0)


# --- the NDT's parts ------------------------------------------------------------------------------------
def test_ndt_grid_holds_each_voxels_gaussian():
    rng = np.random.default_rng(7)
    cov = np.array([[0.004, 0.001, 0.0], [0.001, 0.002, 0.0], [0.0, 0.0, 0.0005]])
    pts = rng.multivariate_normal([0.5, 0.5, 0.5], cov, 20_000)
    pts = pts[np.all((pts > 0) & (pts < 1), axis=1)]  # one 1 m voxel
    g = NdtGrid.build(pts, 1.0)
    assert len(g.means) == 1
    assert np.allclose(g.means[0], pts.mean(0))
    assert np.allclose(np.linalg.inv(g.icov[0]), np.cov(pts.T), rtol=1e-6, atol=1e-9)


def test_ndt_grid_regularises_a_flat_patch_and_drops_sparse_voxels():
    rng = np.random.default_rng(8)
    flat = np.column_stack([rng.uniform(0, 1, (500, 2)), np.full(500, 0.5)])  # singular covariance
    lone = np.array([[5.5, 5.5, 5.5]] * 3)  # 3 points: below NDT_MIN_POINTS
    g = NdtGrid.build(np.r_[flat, lone], 1.0)
    assert len(g.means) == 1
    w = np.linalg.eigvalsh(np.linalg.inv(g.icov[0]))
    assert w.min() == pytest.approx(0.01 * w.max(), rel=1e-6)  # eigenvalues kept >= 1 % of the largest


def test_ndt_constants_and_the_se3_step():
    d1, d2 = reg._ndt_constants(0.5)
    assert d1 < 0 < d2
    T = reg._exp_se3(np.array([0.1, -0.2, 0.3, 0.02, -0.01, 0.03]))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3)) and np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    assert np.allclose(T[:3, 3], [0.1, -0.2, 0.3])
    assert np.allclose(reg._skew(np.array([[1.0, 2.0, 3.0]]))[0] @ [4.0, 5.0, 6.0], np.cross([1, 2, 3], [4, 5, 6]))


def test_ndt_score_improves_and_alignment_converges():
    rng = np.random.default_rng(9)
    target = terrain(rng, 30_000)
    R, t = rot([0, 0, 1], 1.0), np.array([0.02, 0.01, -0.01])
    source = (target - t) @ R
    T0 = np.eye(4)
    _, s0 = reg.ndt_align(source, target, T0, [0.3], 0.03, iterations=1)  # the score at the start
    _, s1 = reg.ndt_align(source, target, T0, [0.3], 0.03)  # at the (last but one) step on the same grid
    assert s1 < s0 < 0
    T, _ = reg.ndt_align(source, target, T0, [0.3, 0.15], 0.03)
    assert rotation_error_deg(T[:3, :3], R) < 0.05 and np.linalg.norm(T[:3, 3] - t) < 0.002


# --- GICP at issue 10's check: the twin's own stereo clouds --------------------------------------------
def _table():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "experiments" / "registration_table.py"
    spec = importlib.util.spec_from_file_location("registration_table", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_gicp_meets_the_target_after_two_degrees_and_five_centimetres_on_the_heaped_ground():
    # the registration table's `--fixed 2,0.05` heaps / stereo 1x row: a stereo frame from a pose perturbed by
    # exactly 2 deg and 5 cm, mapped with the nominal extrinsic, into the reference map, 8 draws. Before the
    # boundary pairs were left out, 4 of 8 missed (0.11-0.18 deg, 3-8 mm: the map's rim cells read low)
    rt = _table()
    bench = rt.Bench(0, heaps=True)
    for _ in range(8):
        r = rt.trial(bench, "stereo", 1.0, ["gicp"], fixed=(2.0, 0.05))["gicp"]
        assert not r["failed"] and r["rot"] <= 0.1 and r["trans"] <= 0.005, r


def test_boundary_flags_a_grids_rim_and_hole_not_its_interior():
    i, j = (a.ravel() for a in np.meshgrid(np.arange(41), np.arange(41)))  # a 2 m field of 5 cm cells
    hole = np.maximum(abs(i - 20), abs(j - 20))  # Chebyshev distance (cells) from the centre: < 6 is the hole
    keep = hole >= 6
    i, j, hole = i[keep], j[keep], hole[keep]
    p = np.column_stack([0.05 * i, 0.05 * j, 0.01 * np.sin(0.35 * i)])
    b = reg._boundary(p)
    to_rim = np.minimum.reduce([i, 40 - i, j, 40 - j, hole - 6])  # cells to the outer rim or the hole's
    # the rim's cells but those at the hole's corners (three quarters of their neighbours around them), and
    # nothing two cells or more inside
    assert b[to_rim == 0].mean() > 0.95 and b[(i == 0) | (i == 40)].all() and not b[to_rim >= 2].any()
