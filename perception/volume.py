"""Cut / fill volume between two height grids over a region of interest (the 2.5D stockpile method)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from perception.heightmap import Grid, HeightGrid, fill_holes, rasterize_heights


@dataclass
class VolumeResult:
    """Volumes in m^3 (cut: ground removed, fill: ground added, net = cut - fill), coverage 0-1."""
    cut_m3: float
    fill_m3: float
    net_m3: float
    coverage: float
    sigma_m3: float
    cells: int
    filled_cells: int

    def as_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """One line for people: the reference is the earlier surface, so cut is what was removed."""
        return (f"cut {self.cut_m3:.4f} m3   fill {self.fill_m3:.4f} m3   net (cut - fill) {self.net_m3:.4f} m3   "
                f"coverage {self.coverage:.3f}   1-sigma {self.sigma_m3:.4f} m3   ({self.cells} cells, "
                f"{self.filled_cells} filled)")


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


def cut_fill_volume(ref: HeightGrid, cur: HeightGrid, roi: np.ndarray | None = None) -> VolumeResult:
    """Sum of cell area x height change over the ROI cells known (measured or filled) in both grids.

    coverage: fraction of ROI cells measured in both; filled_cells: ROI cells interpolated in either.
    sigma: 1-sigma of the net volume from the per-cell variances of the means (var / count).
    """
    if ref.grid != cur.grid:
        raise ValueError("cut_fill_volume: the two height grids are on different grids")
    roi = np.ones(ref.mean.shape, bool) if roi is None else np.asarray(roi, bool)
    both = roi & ref.known & cur.known
    area = ref.grid.cell ** 2
    d = np.where(both, ref.mean - cur.mean, 0.0)
    cut = float(d[d > 0].sum() * area)
    fill = float(-d[d < 0].sum() * area)
    with np.errstate(invalid="ignore", divide="ignore"):
        v = np.where(both, ref.var / np.maximum(ref.count, 1) + cur.var / np.maximum(cur.count, 1), 0.0)
    sigma = float(area * np.sqrt(np.nansum(v)))
    n_roi = int(roi.sum())
    interpolated = np.zeros_like(both)
    for g in (ref, cur):
        if g.filled is not None:
            interpolated |= g.filled
    measured = both & ~interpolated  # coverage counts what was seen, not what was filled in
    return VolumeResult(cut, fill, cut - fill, float(measured.sum() / n_roi) if n_roi else 0.0, sigma,
                        int(both.sum()), int((both & interpolated).sum()))


def cloud_cut_fill(ref_pts: np.ndarray, cur_pts: np.ndarray, cell: float,
                   roi: tuple[float, float, float, float] | None = None, fill: bool = False,
                   names: tuple[str, str] = ("reference", "current")) -> VolumeResult:
    """Cut/fill/net volume (m³) of cur against the earlier ref, (N,3) clouds in m, on a `cell` m grid.

    roi is (xmin, xmax, ymin, ymax) in m; without it the region is the cells either cloud measured (their
    joint footprint). fill interpolates the region's empty cells and counts them. Unusable input raises a
    ValueError naming the cloud (by `names`) or the argument.
    """
    if not cell > 0:
        raise ValueError(f"cell: must be positive, got {cell}")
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
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"roi: min must be below max, got {tuple(roi)}")
    else:
        both = np.vstack([ref[:, :2], cur[:, :2]])
        (x0, y0), (x1, y1) = both.min(0), both.max(0)
    grid = Grid.covering(x0, x1, y0, y1, cell)
    X, Y = grid.centres()
    box = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    g_ref, g_cur = rasterize_heights(ref, grid), rasterize_heights(cur, grid)
    for name, g in zip(names, (g_ref, g_cur)):
        if not (g.known & box).any():
            raise ValueError(f"{name}: no point inside the region of interest")
    region = box if roi is not None else box & (g_ref.known | g_cur.known)
    if fill:
        g_ref, g_cur = fill_holes(g_ref, region), fill_holes(g_cur, region)
    return cut_fill_volume(g_ref, g_cur, region)
