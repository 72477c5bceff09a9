"""Cut / fill volume between two height grids over a region of interest (the 2.5D stockpile method)."""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from perception.heightmap import HeightGrid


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
