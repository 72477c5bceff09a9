"""Cut / fill volume between two height grids over a region of interest (the 2.5D stockpile method).

Cut and fill count a cell only where its height change exceeds the level of detection k * sigma_dh, sigma_dh
from the per-cell standard errors of the two means (DEM-of-difference practice): noise on unchanged ground is
then neither cut nor fill. The net is the plain sum of every cell's change, unthresholded.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from perception.heightmap import Grid, HeightGrid, fill_holes, rasterize_heights

LOD_K = 1.96  # level of detection in standard errors of the height change (95 % for a normal error)
_MEDIAN_BLOCK = 1 << 20  # cells per block of the 3 x 3 median of mean_variance


@dataclass
class VolumeResult:
    """Volumes in m^3 (cut: ground removed, fill: ground added, both beyond the level of detection;
    net: the unthresholded sum of the height change, what was removed), coverage 0-1, lod_k the level of
    detection in standard errors of each cell's height change."""
    cut_m3: float
    fill_m3: float
    net_m3: float
    coverage: float
    sigma_m3: float
    cells: int
    filled_cells: int
    lod_k: float = LOD_K
    below_lod_cells: int = 0   # cells counted in net but in neither cut nor fill

    def as_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """One line for people: the reference is the earlier surface, so cut is what was removed."""
        m3 = lambda v: f"{v:.4f}".replace("-0.0000", "0.0000")  # no negative zero for people
        return (f"cut {m3(self.cut_m3)} m3   fill {m3(self.fill_m3)} m3   (beyond {self.lod_k:g} sigma)   "
                f"net {m3(self.net_m3)} m3   coverage {self.coverage:.3f}   1-sigma {m3(self.sigma_m3)} m3   "
                f"({self.cells} cells, {self.below_lod_cells} below detection, {self.filled_cells} filled)")


def polygon_mask(x: np.ndarray, y: np.ndarray, poly) -> np.ndarray:
    """Even-odd point-in-polygon test for arrays of points; poly is [[x, y], ...] in m."""
    inside = np.zeros(np.shape(x), bool)
    p = np.asarray(poly, float)
    for (x1, y1), (x2, y2) in zip(p, np.roll(p, -1, axis=0)):
        cond = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = (x2 - x1) * (y - y1) / (y2 - y1) + x1
        inside ^= cond & (x < xc)
    return inside


def polygon_area(poly) -> float:
    """Area of a simple polygon [[x, y], ...] in m² (shoelace)."""
    p = np.asarray(poly, float)
    x, y = p[:, 0], p[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)


def mean_variance(g: HeightGrid) -> np.ndarray:
    """Variance of each cell's mean height (m²): s² / n, s² the per-point variance as the 3 x 3 cells around
    it measure it (their median, so a wall or an edge through a cell, whose spread is shape not noise, does
    not count as noise); an interpolated cell keeps the variance fill_holes gave it. NaN where unknown."""
    n, v = g.count, g.var
    filled = np.zeros(n.shape, bool) if g.filled is None else g.filled
    measured = np.isfinite(g.mean) & ~filled
    many = measured & (n >= 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_point = np.where(many, v * n / np.maximum(n - 1, 1), np.nan).astype(np.float32)
    pooled = float(np.median(per_point[many])) if many.any() else 0.0
    p = np.pad(np.where(many, per_point, np.float32(pooled)), 1, mode="edge")
    ny, nx = n.shape
    local = np.empty((ny, nx))
    rows = max(1, _MEDIAN_BLOCK // max(nx, 1))  # row blocks keep the 9 shifted copies small
    for r in range(0, ny, rows):
        h = min(rows, ny - r)
        stack = np.stack([p[r + i:r + i + h, j:j + nx] for i in range(3) for j in range(3)])
        stack.partition(4, axis=0)
        local[r:r + h] = stack[4]
    out = np.where(measured, local / np.maximum(n, 1), np.nan)
    return np.where(filled, v, out)


def cut_fill_volume(ref: HeightGrid, cur: HeightGrid, roi: np.ndarray | None = None, lod_k: float = LOD_K,
                    area: np.ndarray | float | None = None) -> VolumeResult:
    """Sum of cell area x height change over the ROI cells known (measured or filled) in both grids.

    coverage: fraction of ROI cells measured in both; filled_cells: ROI cells interpolated in either.
    sigma: 1-sigma of the net volume from the per-cell variances of the means (var / count).
    cut, fill: cells whose change exceeds lod_k standard errors (0: every cell counts); net: all cells.
    area: per-cell area in m² (a partial cell at the region's edge), default cell².
    """
    if ref.grid != cur.grid:
        raise ValueError("cut_fill_volume: the two height grids are on different grids")
    if not (np.isfinite(lod_k) and lod_k >= 0):
        raise ValueError(f"lod_k: must be a finite number >= 0, got {lod_k}")
    roi = np.ones(ref.mean.shape, bool) if roi is None else np.asarray(roi, bool)
    both = roi & ref.known & cur.known
    A = np.broadcast_to(ref.grid.cell ** 2 if area is None else np.asarray(area, float), both.shape)
    d = np.where(both, ref.mean - cur.mean, 0.0)
    with np.errstate(invalid="ignore"):
        lod = lod_k * np.sqrt(np.where(both, mean_variance(ref) + mean_variance(cur), 0.0))
    beyond = both & (np.abs(d) > lod)
    cut = float((A * d)[beyond & (d > 0)].sum())
    fill = float(-(A * d)[beyond & (d < 0)].sum())
    net = float((A * d)[both].sum())
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(both, ref.var / np.maximum(ref.count, 1) + cur.var / np.maximum(cur.count, 1), 0.0)
    sigma = float(np.sqrt(np.nansum(A * A * v)))
    n_roi = int(roi.sum())
    interpolated = np.zeros_like(both)
    for g in (ref, cur):
        if g.filled is not None:
            interpolated |= g.filled
    measured = both & ~interpolated  # coverage counts what was seen, not what was filled in
    return VolumeResult(cut, fill, net, float(measured.sum() / n_roi) if n_roi else 0.0, sigma,
                        int(both.sum()), int((both & interpolated).sum()), float(lod_k),
                        int((both & ~beyond & (d != 0)).sum()))


def _bbox(p: np.ndarray) -> tuple[float, float, float, float]:
    (x0, y0), (x1, y1) = p[:, :2].min(0), p[:, :2].max(0)
    return float(x0), float(x1), float(y0), float(y1)


COVER_SPACINGS = 3.0       # sub-cell size in point spacings: ~9 points each, so an empty one is a real gap
COVER_MAX_SUBCELLS = 4_000_000


def covered_area(ref: np.ndarray, cur: np.ndarray, grid: Grid,
                 box: tuple[float, float, float, float]) -> np.ndarray | None:
    """Per cell of `grid`, the area (m²) inside box (xmin, xmax, ymin, ymax; m) where both (N,3) clouds have
    points; None when the cells are not much larger than the point spacing (then a cell counts whole).

    Measured on k x k sub-cells of each grid cell, a few point spacings wide, so a cell much larger than
    the point spacing counts by the part the clouds actually cover, whatever the footprint's shape.
    """
    x0, x1, y0, y1 = box
    spacing = float(np.sqrt(max((x1 - x0) * (y1 - y0), 1e-12) / min(len(ref), len(cur))))
    k = int(grid.cell // (COVER_SPACINGS * spacing))
    n_sub = (x1 - x0) * (y1 - y0) / (grid.cell / max(k, 1)) ** 2
    if n_sub > COVER_MAX_SUBCELLS:
        k = int(k / np.sqrt(n_sub / COVER_MAX_SUBCELLS))
    if k < 2:
        return None
    sub = grid.cell / k
    ox, oy = grid.x0 - grid.cell / 2, grid.y0 - grid.cell / 2  # the sub-cell lattice of the grid's cells
    i0, j0 = int(np.floor((x0 - ox) / sub)), int(np.floor((y0 - oy) / sub))
    nx, ny = int(np.ceil((x1 - ox) / sub)) - i0 or 1, int(np.ceil((y1 - oy) / sub)) - j0 or 1
    covered = np.ones(ny * nx, bool)
    for p in (ref, cur):
        i = np.clip(np.floor((p[:, 0] - ox) / sub).astype(np.int64) - i0, 0, nx - 1)
        j = np.clip(np.floor((p[:, 1] - oy) / sub).astype(np.int64) - j0, 0, ny - 1)
        covered &= np.bincount(j * nx + i, minlength=covered.size) > 0
    # each covered sub-cell's area, clipped to the box, goes to the grid cell it belongs to
    left, bottom = ox + (i0 + np.arange(nx)) * sub, oy + (j0 + np.arange(ny)) * sub
    wx = np.clip(np.minimum(left + sub, x1) - np.maximum(left, x0), 0, None)
    wy = np.clip(np.minimum(bottom + sub, y1) - np.maximum(bottom, y0), 0, None)
    gi = np.clip((i0 + np.arange(nx)) // k, 0, grid.nx - 1)
    gj = np.clip((j0 + np.arange(ny)) // k, 0, grid.ny - 1)
    flat = (gj[:, None] * grid.nx + gi[None, :]).ravel()
    w = (wy[:, None] * wx[None, :]).ravel()
    return np.bincount(flat[covered], w[covered], minlength=grid.nx * grid.ny).reshape(grid.ny, grid.nx)


def cloud_cut_fill(ref_pts: np.ndarray, cur_pts: np.ndarray, cell: float,
                   roi: tuple[float, float, float, float] | None = None, fill: bool = False,
                   names: tuple[str, str] = ("reference", "current"), lod_k: float = LOD_K) -> VolumeResult:
    """Cut/fill/net volume (m³) of cur against the earlier ref, (N,3) clouds in m, on a `cell` m grid.

    roi is (xmin, xmax, ymin, ymax) in m; without it the region is the cells either cloud measured (their
    joint footprint). A cell only partly inside the ROI or past the clouds' extent counts by the area of it
    that both clouds span. fill interpolates the region's empty cells within that extent and counts them.
    Unusable input, and clouds that share no measured cell, raise a ValueError naming the cloud (by `names`)
    or the argument.
    """
    if not (np.isfinite(cell) and cell > 0):
        raise ValueError(f"cell: must be a finite number > 0, got {cell}")
    clouds = []
    for name, p in zip(names, (ref_pts, cur_pts)):
        p = np.asarray(p, np.float64)
        if p.ndim != 2 or p.shape[1] < 3:
            raise ValueError(f"{name}: expected an (N, 3) array, got shape {p.shape}")
        if len(p) == 0:
            raise ValueError(f"{name}: the cloud is empty")
        bad = ~np.isfinite(p[:, :3]).all(axis=1)
        if bad.any():
            raise ValueError(f"{name}: {int(bad.sum())} of {len(p)} points have NaN or infinite coordinates")
        clouds.append(p)
    ref, cur = clouds
    if roi is not None:
        x0, x1, y0, y1 = (float(v) for v in roi)
        if not np.isfinite([x0, x1, y0, y1]).all():
            raise ValueError(f"roi: must be finite, got {tuple(roi)}")
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"roi: min must be below max, got {tuple(roi)}")
        # only points inside the ROI: a cell larger than it must not average ground outside it
        inside = [(p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1) for p in (ref, cur)]
        for name, k in zip(names, inside):
            if not k.any():
                raise ValueError(f"{name}: no point inside the region of interest")
        ref, cur = ref[inside[0]], cur[inside[1]]
    else:
        x0, x1, y0, y1 = _bbox(np.vstack([ref[:, :2], cur[:, :2]]))
    # the box both clouds span inside the region: where a height change can be measured at all
    (rx0, rx1, ry0, ry1), (cx0, cx1, cy0, cy1) = _bbox(ref), _bbox(cur)
    sx0, sx1, sy0, sy1 = max(x0, rx0, cx0), min(x1, rx1, cx1), max(y0, ry0, cy0), min(y1, ry1, cy1)
    grid = Grid.covering(x0, x1, y0, y1, cell)
    X, Y = grid.centres()
    h = cell / 2
    in_region = (np.clip(np.minimum(X + h, x1) - np.maximum(X - h, x0), 0, None) > 0) & \
        (np.clip(np.minimum(Y + h, y1) - np.maximum(Y - h, y0), 0, None) > 0) if roi is not None else \
        np.ones(X.shape, bool)
    if x1 == x0 or y1 == y0:  # a footprint of zero width (points on a line): no area to speak of
        raise ValueError(f"{names[0]}, {names[1]}: the clouds span no area (x {x0}..{x1}, y {y0}..{y1})")
    g_ref, g_cur = rasterize_heights(ref, grid), rasterize_heights(cur, grid)
    for name, g in zip(names, (g_ref, g_cur)):
        if not (g.known & in_region).any():
            raise ValueError(f"{name}: no point inside the region of interest")
    if not (sx1 > sx0 and sy1 > sy0):
        raise ValueError(f"{names[0]}, {names[1]}: the clouds do not overlap inside the region "
                         f"(x {rx0:.3f}..{rx1:.3f} / {cx0:.3f}..{cx1:.3f}, y {ry0:.3f}..{ry1:.3f} / "
                         f"{cy0:.3f}..{cy1:.3f})")
    area = np.clip(np.minimum(X + h, sx1) - np.maximum(X - h, sx0), 0, None) * \
        np.clip(np.minimum(Y + h, sy1) - np.maximum(Y - h, sy0), 0, None)
    cover = covered_area(ref, cur, grid, (sx0, sx1, sy0, sy1))
    if cover is not None:
        area = cover
    region = in_region if roi is not None else in_region & (g_ref.known | g_cur.known)
    if not (region & g_ref.known & g_cur.known).any():
        raise ValueError(f"{names[0]}, {names[1]}: no cell of {cell} m is measured in both clouds")
    if fill:
        spanned = region & (area > 0)
        g_ref, g_cur = fill_holes(g_ref, spanned), fill_holes(g_cur, spanned)
    return cut_fill_volume(g_ref, g_cur, region, lod_k, area)
