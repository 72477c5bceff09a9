"""Rasterise point clouds into world-aligned height grids (2.5D), vectorised with bincount."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# largest grid any height map may have: 5000 x 5000 cells (250 m x 250 m at 5 cm) keeps each of the few
# per-cell arrays of a rasterisation at 200 MB
MAX_GRID_CELLS = 25_000_000


@dataclass(frozen=True)
class Grid:
    """Cell (j, i) is the square centred at (x0 + i*cell, y0 + j*cell); shape (ny, nx)."""
    x0: float
    y0: float
    cell: float
    nx: int
    ny: int

    @classmethod
    def covering(cls, xmin: float, xmax: float, ymin: float, ymax: float, cell: float) -> "Grid":
        """Smallest grid of cell-aligned squares covering a box, m.

        Refuses (ValueError, one line saying how to go on) a grid of more than MAX_GRID_CELLS cells.
        """
        if not (np.isfinite([xmin, xmax, ymin, ymax, cell]).all() and cell > 0 and xmax >= xmin
                and ymax >= ymin):
            raise ValueError(f"grid: bad extent or cell ({xmin}, {xmax}, {ymin}, {ymax}, {cell})")
        with np.errstate(over="ignore", invalid="ignore"):
            x0 = np.floor(xmin / cell + 0.5) * cell
            y0 = np.floor(ymin / cell + 0.5) * cell
            fx = np.floor((xmax - x0) / cell + 0.5) + 1
            fy = np.floor((ymax - y0) / cell + 0.5) + 1
        if not (np.isfinite([x0, y0, fx, fy]).all() and fx * fy <= MAX_GRID_CELLS):
            w, h = float(xmax) - float(xmin), float(ymax) - float(ymin)
            raise ValueError(f"grid: {w:.4g} m x {h:.4g} m in cells of {cell:g} m is {float(fx) * float(fy):.3g} "
                             f"cells, more than {MAX_GRID_CELLS:,}; use a coarser cell (at least "
                             f"{_cell_for(w, h, MAX_GRID_CELLS):.2g} m) or a smaller region (ROI)")
        return cls(float(x0), float(y0), float(cell), int(fx), int(fy))

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x, y of every cell centre, each (ny, nx), m."""
        return np.meshgrid(self.x0 + np.arange(self.nx) * self.cell, self.y0 + np.arange(self.ny) * self.cell)


def _cell_for(w: float, h: float, cells: int) -> float:
    """The smallest cell, m, at which a w x h m box needs at most `cells` cells: (w/c + 1)(h/c + 1) <= cells,
    rounded up to two significant digits."""
    scale = max(w, h)
    if not (math.isfinite(scale) and scale > 0):
        return math.inf
    a, b, m = (w / scale) * (h / scale), (w + h) / scale, cells - 1.0
    u = 2.0 * m / (b + math.sqrt(b * b + 4.0 * a * m))  # scale / cell, the positive root
    x = scale / u * 1.01  # a margin for the rounding of the cell-aligned origin
    step = 10.0 ** (math.floor(math.log10(x)) - 1)
    return math.ceil(x / step) * step


@dataclass
class HeightGrid:
    """Per-cell statistics of the points' z (m); NaN where a cell has no point."""
    grid: Grid
    mean: np.ndarray
    count: np.ndarray
    var: np.ndarray
    min: np.ndarray | None = None
    max: np.ndarray | None = None
    filled: np.ndarray | None = None  # cells whose mean was interpolated, not measured

    @property
    def known(self) -> np.ndarray:
        return np.isfinite(self.mean)


def rasterize_heights(points: np.ndarray, grid: Grid, extrema: bool = False) -> HeightGrid:
    """(N,3) points in world, m -> per-cell mean, count, variance (and min, max) of z on `grid`.

    Points outside the grid or with a non-finite coordinate are ignored.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points: expected an (N, 3) array, got shape {p.shape}")
    inv = 1.0 / grid.cell
    with np.errstate(invalid="ignore"):
        fi = (p[:, 0] - grid.x0) * inv + 0.5
        fj = (p[:, 1] - grid.y0) * inv + 0.5
        z = np.ascontiguousarray(p[:, 2], dtype=np.float64)
        # NaN compares false, so non-finite points drop out here too
        valid = (fi >= 0) & (fi < grid.nx) & (fj >= 0) & (fj < grid.ny) & np.isfinite(z)
        n = grid.nx * grid.ny
        # invalid points go to an extra bin n that is dropped: no masked copies of the cloud
        flat = np.where(valid, fj.astype(np.int64) * grid.nx + fi.astype(np.int64), n)
    sample = z[::max(len(z) // 1000, 1)]
    sample = sample[np.isfinite(sample)]
    z0 = float(sample.mean()) if sample.size else 0.0  # shift so the variance sums keep their digits
    dz = np.where(valid, z - z0, 0.0)
    count = np.bincount(flat, minlength=n + 1)[:n]
    s1 = np.bincount(flat, dz, minlength=n + 1)[:n]
    s2 = np.bincount(flat, dz * dz, minlength=n + 1)[:n]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / count
        var = np.maximum(s2 / count - mean * mean, 0.0)
    mean = np.where(count > 0, mean + z0, np.nan)
    var = np.where(count > 0, var, np.nan)
    shape = (grid.ny, grid.nx)
    out = HeightGrid(grid, mean.reshape(shape), count.reshape(shape), var.reshape(shape))
    if extrema:
        lo = np.full(n + 1, np.inf)
        hi = np.full(n + 1, -np.inf)
        np.minimum.at(lo, flat, np.where(valid, z, np.inf))
        np.maximum.at(hi, flat, np.where(valid, z, -np.inf))
        out.min = np.where(count > 0, lo[:n], np.nan).reshape(shape)
        out.max = np.where(count > 0, hi[:n], np.nan).reshape(shape)
    return out


def elevation_points(points: np.ndarray, cell: float, min_count: int = 3) -> np.ndarray:
    """(N,3) noisy points -> (M,3) cell centres with their mean height, where >= min_count points fell.

    Averaging first lets a point-to-plane registration see the surface, not the per-point depth noise.
    """
    p = np.asarray(points, float)
    if len(p) == 0:
        return np.zeros((0, 3))
    g = Grid.covering(p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max(), cell)
    h = rasterize_heights(p, g)
    X, Y = g.centres()
    ok = h.count >= min_count
    return np.stack([X[ok], Y[ok], h.mean[ok]], 1)


EDGE_RADIUS = 2        # cells around a hole searched for a drop
EDGE_RELIEF_SIGMAS = 4.0
EDGE_RELIEF_MIN = 0.01  # m: a drop smaller than this is roughness, not a wall


def fill_holes(hg: HeightGrid, mask: np.ndarray, edge_low: bool = True) -> HeightGrid:
    """Interpolate unknown cells inside `mask` from the known cells (linear, nearest at the rim).

    With edge_low, a hole beside a drop (known heights within EDGE_RADIUS cells differing by more than
    EDGE_RELIEF_SIGMAS cell-mean sigmas, and at least EDGE_RELIEF_MIN) takes the lowest of them when that
    is below the interpolation: such a hole is ground hidden behind a rim from the camera (a trench floor
    in its wall's shadow), which lies below the line of sight, so the blend with the rim reads it too
    high and the excavated volume too low.

    The result says which cells were filled (`filled`), and gives them the mean variance of their
    neighbours so the volume uncertainty does not pretend they were measured.
    """
    from scipy.interpolate import LinearNDInterpolator, NearestNDInterpolator
    known = hg.known
    holes = mask & ~known
    out = HeightGrid(hg.grid, hg.mean.copy(), hg.count.copy(), hg.var.copy(), hg.min, hg.max,
                     np.zeros_like(known))
    if not holes.any() or known.sum() < 3:
        return out
    X, Y = hg.grid.centres()
    # interpolate from a ring of known cells around the holes, not the whole grid
    from scipy.ndimage import binary_dilation
    support = binary_dilation(holes, iterations=4) & known
    if support.sum() < 3:
        support = known
    pts = np.stack([X[support], Y[support]], 1)
    q = np.stack([X[holes], Y[holes]], 1)
    vals = LinearNDInterpolator(pts, hg.mean[support])(q)
    bad = ~np.isfinite(vals)
    if bad.any():
        vals[bad] = NearestNDInterpolator(pts, hg.mean[support])(q[bad])
    if edge_low:
        from scipy.ndimage import grey_dilation, grey_erosion
        size = (2 * EDGE_RADIUS + 1,) * 2
        lo = grey_erosion(np.where(known, hg.mean, np.inf), size=size)[holes]
        hi = grey_dilation(np.where(known, hg.mean, -np.inf), size=size)[holes]
        sigma = float(np.nanmedian(np.sqrt(hg.var[known] / np.maximum(hg.count[known], 1))))
        edge = np.isfinite(lo) & (hi - lo > max(EDGE_RELIEF_SIGMAS * sigma, EDGE_RELIEF_MIN))
        vals[edge] = np.minimum(vals[edge], lo[edge])
    out.mean[holes] = vals
    v = hg.var[support] / np.maximum(hg.count[support], 1)
    out.var[holes] = float(np.nanmean(v)) if v.size else 0.0
    out.count[holes] = 1
    out.filled = holes
    return out
