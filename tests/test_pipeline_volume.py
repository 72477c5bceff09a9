"""cloud_cut_fill (the library side of `extwin volume`): exact volumes on lattice clouds, and its clear errors."""
import numpy as np
import pytest

from perception.volume import cloud_cut_fill

CELL = 0.05
AREA = CELL * CELL


def lattice(fn, drop=None):
    """Noise-free points, 2 x 2 in each of 41 x 41 cells of 5 cm centred on the origin, never on a cell edge.

    z = fn(x, y); drop(x, y): the points left out.
    """
    s = (np.arange(-20, 21)[:, None] * CELL + [-CELL / 4, CELL / 4]).ravel()
    X, Y = np.meshgrid(s, s)
    x, y = X.ravel(), Y.ravel()
    keep = np.ones(x.shape, bool) if drop is None else ~drop(x, y)
    return np.column_stack([x[keep], y[keep], fn(x[keep], y[keep])])


# a pit whose walls lie on cell edges: 21 x 17 cells of 5 cm, 0.3 m deep
IN_PIT = lambda x, y: (np.abs(x) < 0.525) & (np.abs(y) < 0.425)
PIT_M3 = 21 * 17 * AREA * 0.3
FLAT = lambda x, y: np.zeros_like(x)
PIT = lambda x, y: np.where(IN_PIT(x, y), -0.3, 0.0)
MOUND = lambda x, y: np.where(IN_PIT(x, y), 0.2, 0.0)
HOLE = lambda x, y: (np.abs(x - 0.1) < 0.075) & (np.abs(y) < 0.075)   # 3 x 3 cells inside the pit floor


@pytest.mark.parametrize("roi", [None, (-0.81, 0.81, -0.71, 0.71)])
def test_box_pit_volume_is_exact(roi):
    v = cloud_cut_fill(lattice(FLAT), lattice(PIT), CELL, roi)
    assert v.cut_m3 == pytest.approx(PIT_M3, abs=1e-12) and v.fill_m3 == 0.0
    assert v.net_m3 == pytest.approx(PIT_M3, abs=1e-12)
    assert v.coverage == 1.0 and v.sigma_m3 == 0.0 and v.filled_cells == 0
    assert v.cells == (41 * 41 if roi is None else 33 * 29)


def test_a_stockpile_is_fill():
    v = cloud_cut_fill(lattice(FLAT), lattice(MOUND), CELL)
    assert v.fill_m3 == pytest.approx(21 * 17 * AREA * 0.2, abs=1e-12) and v.cut_m3 == 0.0
    assert v.net_m3 == pytest.approx(-v.fill_m3)


def test_holes_are_left_out_or_filled_and_counted():
    ref, cur = lattice(FLAT), lattice(PIT, drop=HOLE)
    roi = (-0.81, 0.81, -0.71, 0.71)
    left_out = cloud_cut_fill(ref, cur, CELL, roi)
    assert left_out.net_m3 == pytest.approx(PIT_M3 - 9 * AREA * 0.3, abs=1e-12)
    assert left_out.coverage == pytest.approx(1 - 9 / (33 * 29))
    filled = cloud_cut_fill(ref, cur, CELL, roi, fill=True)
    assert filled.filled_cells == 9 and filled.net_m3 == pytest.approx(PIT_M3, abs=1e-9)
    assert filled.coverage == left_out.coverage  # filling is not measuring


def test_without_roi_the_region_is_the_joint_footprint():
    ref = lattice(FLAT)
    cur = lattice(PIT, drop=lambda x, y: x > 0.625)  # the later survey stops 8 columns short
    v = cloud_cut_fill(ref, cur, CELL)
    assert v.net_m3 == pytest.approx(PIT_M3, abs=1e-12)
    assert v.coverage == pytest.approx(33 / 41) and v.cells == 33 * 41


@pytest.mark.parametrize("case, match", [
    ("cell", "cell: must be a finite number > 0"), ("empty", "current: the cloud is empty"),
    ("shape", r"reference: expected an \(N, 3\) array"), ("nan", "current: 1 of"),
    ("roi", "roi: min must be below max"), ("outside", "current: no point inside the region of interest")])
def test_clear_errors(case, match):
    ref, cur, cell, roi = lattice(FLAT), lattice(PIT), CELL, None
    if case == "cell":
        cell = 0.0
    elif case == "empty":
        cur = np.zeros((0, 3))
    elif case == "shape":
        ref = ref[:, :2]
    elif case == "nan":
        cur[3, 2] = np.nan
    elif case == "roi":
        roi = (1.0, 0.0, -1.0, 1.0)
    elif case == "outside":
        cur = cur + [5.0, 0.0, 0.0]
        roi = (-1.0, 1.0, -1.0, 1.0)
    with pytest.raises(ValueError, match=match):
        cloud_cut_fill(ref, cur, cell, roi)


def test_errors_name_the_clouds_as_told():
    with pytest.raises(ValueError, match="b.ply: the cloud is empty"):
        cloud_cut_fill(lattice(FLAT), np.zeros((0, 3)), CELL, names=("a.ply", "b.ply"))
