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


def cell_index(grid: Grid, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row j, column i, inside mask) of each (N, 2) world xy, m; j, i are clipped to the grid where outside."""
    i = np.floor((xy[:, 0] - grid.x0) / grid.cell + 0.5).astype(np.int64)
    j = np.floor((xy[:, 1] - grid.y0) / grid.cell + 0.5).astype(np.int64)
    inside = (i >= 0) & (i < grid.nx) & (j >= 0) & (j < grid.ny)
    return np.clip(j, 0, grid.ny - 1), np.clip(i, 0, grid.nx - 1), inside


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


RAY_WINDOW_SIGMAS = 4.0   # a ray is followed this many range sigmas either side of its measured point (3: the
# estimate's own bias at a wall puts some crossings past 3 sigma, and the floor in front of it stays 50 % higher)
RAY_STEP_CELLS = 1.0      # samples along a ray this many cells apart, outward from the measured point
RAY_REFINE = 1            # false-position steps inside the bracketing samples (more moved nothing measurable)
RAY_CHUNK = 200_000       # rays per block of the search
RAY_MAX_WINDOW_M = 0.5    # m: no window longer (a stereo sigma of 12 cm is a range of ~8 m at the twin's ZED)
RAY_RELIEF_M = 0.02       # m: a 3 x 3 block of the estimate spanning more than this is relief (a plane to 19 deg
# at 2 cm cells spans less); on a plane a range error moves a point along the plane and biases no cell's mean


def ray_attributed_heights(points: np.ndarray, origin: np.ndarray, sigma_m: np.ndarray | float, grid: Grid,
                           iterations: int = 1) -> HeightGrid:
    """(N,3) world points (m) seen from origin (3,) m with range noise sigma_m (1 sigma along each ray, m) ->
    their height grid with each point counted in the column its ray meets the surface (ray_attributed_points)."""
    return rasterize_heights(ray_attributed_points(points, origin, sigma_m, grid, iterations), grid)


def ray_attributed_points(points: np.ndarray, origin: np.ndarray, sigma_m: np.ndarray | float, grid: Grid,
                          iterations: int = 1) -> np.ndarray:
    """(N,3) world points (m) seen from origin (3,) m with range noise sigma_m (1 sigma along each ray, m) ->
    a copy (N,3) m with each point's x, y moved to the column its ray meets the surface, not where its noise put it.

    A range error moves a point along its ray, so at a grazing ray it lands cells away from the ground it hit: a
    wall that faces the camera spreads its points over the floor in front of it and under the rim behind it, and
    the plain per-cell mean reads the floor shallow and the rim deep. Each point's height is unbiased along its
    ray; its column is not. So the grid is estimated, each ray is followed over +-RAY_WINDOW_SIGMAS sigma of its
    measured range across the estimate (bilinear between cell centres), and the point is counted, with its
    measured z, where the ray goes below the estimate nearest its measured range; the grid is re-estimated,
    `iterations` times. A ray that meets no known surface in that window stays where it was measured."""
    p = np.array(points, dtype=np.float64, copy=True)
    hg = rasterize_heights(p, grid)
    sig = np.broadcast_to(np.asarray(sigma_m, float), (len(p),))
    if not len(p) or iterations <= 0 or not np.any(sig > 0) or grid.nx < 2 or grid.ny < 2:
        return p   # (a grid one cell wide has no bilinear surface to meet)
    o = np.asarray(origin, float)
    with np.errstate(invalid="ignore"):
        mu = np.where(np.isfinite(sig) & (sig > 0), np.minimum(RAY_WINDOW_SIGMAS * sig, RAY_MAX_WINDOW_M), 0.0)
    # only rays whose window reaches the grid can move
    lo_x, hi_x = grid.x0 - 0.5 * grid.cell, grid.x0 + (grid.nx - 0.5) * grid.cell
    lo_y, hi_y = grid.y0 - 0.5 * grid.cell, grid.y0 + (grid.ny - 0.5) * grid.cell
    with np.errstate(invalid="ignore"):
        idx = np.flatnonzero((mu > 0) & np.isfinite(p[:, 2]) & (p[:, 0] >= lo_x - mu) & (p[:, 0] < hi_x + mu)
                             & (p[:, 1] >= lo_y - mu) & (p[:, 1] < hi_y + mu))
    if idx.size:
        idx = idx[_near_relief(hg, p[idx], float(np.median(mu[idx])))]
    if not idx.size:
        return p
    d = p[idx] - o
    rho = np.linalg.norm(d, axis=1)
    keep = rho > 0
    idx, d, rho = idx[keep], d[keep], rho[keep]
    u = d / rho[:, None]
    mu = mu[idx]
    xy0 = p[idx, :2].copy()
    step = RAY_STEP_CELLS * grid.cell
    for k in range(iterations):
        h = hg.mean
        p[idx, :2] = xy0
        for a in range(0, idx.size, RAY_CHUNK):
            blk = slice(a, a + RAY_CHUNK)
            rows, xy = _crossings(h, grid, o, u[blk], rho[blk], mu[blk], step)
            p[idx[blk][rows], :2] = xy
        if k + 1 < iterations:
            hg = rasterize_heights(p, grid)
    return p


def _crossings(h: np.ndarray, grid: Grid, o: np.ndarray, u: np.ndarray, rho: np.ndarray, mu: np.ndarray,
               step: float) -> tuple[np.ndarray, np.ndarray]:
    """(rows, (r,2) x, y m): for the rays o + s u (u (m,3)) that go from above the bilinear surface h to below it
    within mu m of their measured ranges rho m, where they do so nearest rho. Searched outward in samples `step`
    m apart: most rays meet the surface within a step, and only the rest are followed further."""
    g_c = _gap(h, grid, o, u, rho)
    lo_s, hi_s = rho.copy(), rho.copy()        # the outermost samples so far, each side, and their gaps
    lo_g, hi_g = g_c.copy(), g_c.copy()
    out_rows, out_s = [], []
    ring = 1
    live = np.arange(len(rho))
    while live.size:
        off = ring * step
        live = live[mu[live] >= off - step]   # a ray is followed to its window's edge
        if not live.size:
            break
        s_lo, s_hi = rho[live] - off, rho[live] + off
        g_lo, g_hi = _gap(h, grid, o, u[live], s_lo), _gap(h, grid, o, u[live], s_hi)
        with np.errstate(invalid="ignore"):
            near = (g_lo >= 0) & (lo_g[live] < 0)     # toward the camera: above at s_lo, below one step later
            far = (hi_g[live] >= 0) & (g_hi < 0)      # away: above one step before s_hi, below at s_hi
        # both: the chords' zeros decide which is nearer the measured range
        with np.errstate(invalid="ignore", divide="ignore"):
            z_lo = s_lo + step * g_lo / (g_lo - lo_g[live])
            z_hi = hi_s[live] + step * hi_g[live] / (hi_g[live] - g_hi)
        use_far = far & (~near | (np.abs(z_hi - rho[live]) < np.abs(rho[live] - z_lo)))
        use_near = near & ~use_far
        for pick, s0, s1, g0, g1 in ((use_near, s_lo, lo_s[live], g_lo, lo_g[live]),
                                     (use_far, hi_s[live], s_hi, hi_g[live], g_hi)):
            if pick.any():
                r = live[pick]
                out_rows.append(r)
                out_s.append(_refined(h, grid, o, u[r], s0[pick], s1[pick], g0[pick], g1[pick]))
        hit = use_near | use_far
        lo_s[live], hi_s[live], lo_g[live], hi_g[live] = s_lo, s_hi, g_lo, g_hi
        live = live[~hit]
        ring += 1
    if not out_rows:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    rows, sm = np.concatenate(out_rows), np.concatenate(out_s)
    inside = np.abs(sm - rho[rows]) <= mu[rows]   # the last ring reaches up to a step past the window
    rows, sm = rows[inside], sm[inside]
    return rows, o[None, :2] + sm[:, None] * u[rows, :2]


def _near_relief(hg: HeightGrid, p: np.ndarray, reach_m: float) -> np.ndarray:
    """(N,) bool: which points (N,3) m lie within reach_m of relief in the estimate (RAY_RELIEF_M over a 3 x 3
    block) or of the edge of its unknown cells, where a ray's window may cross ground of another height."""
    from scipy import ndimage
    known = hg.known
    lo = ndimage.minimum_filter(np.where(known, hg.mean, np.inf), size=3, mode="nearest")
    hi = ndimage.maximum_filter(np.where(known, hg.mean, -np.inf), size=3, mode="nearest")
    with np.errstate(invalid="ignore"):
        relief = known & (hi - lo > RAY_RELIEF_M)
    relief |= known & ndimage.binary_dilation(~known)
    r = max(int(np.ceil(reach_m / hg.grid.cell)), 1)
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    zone = ndimage.binary_dilation(relief, structure=xx * xx + yy * yy <= r * r)
    j, i, _ = cell_index(hg.grid, p)
    return zone[j, i]


def _refined(h: np.ndarray, grid: Grid, o: np.ndarray, u: np.ndarray, s0, s1, g0, g1) -> np.ndarray:
    """(m,) ranges m where the rays o + s u cross the surface h inside their brackets [s0, s1] (gap g0 >= 0
    above, g1 < 0 below): RAY_REFINE steps of false position, then the last chord's zero."""
    for _ in range(RAY_REFINE):
        sm = s0 + (s1 - s0) * (g0 / (g0 - g1))
        gm = _gap(h, grid, o, u, sm)
        up = ~(gm < 0)           # above, or not known: the bracket's near side moves
        gm = np.where(np.isfinite(gm), gm, 0.0)
        s0, g0, s1, g1 = np.where(up, sm, s0), np.where(up, gm, g0), np.where(up, s1, sm), np.where(up, g1, gm)
    return s0 + (s1 - s0) * (g0 / (g0 - g1))


def _gap(h: np.ndarray, grid: Grid, o: np.ndarray, u: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Height of the points o + s u above the bilinear surface h (m); NaN where it is not known."""
    x = o[0] + s * u[..., 0]
    y = o[1] + s * u[..., 1]
    return o[2] + s * u[..., 2] - _bilinear(h, grid, x, y)


def _bilinear(h: np.ndarray, grid: Grid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Heights h (ny, nx) m interpolated bilinearly between cell centres at world x, y m; NaN off the grid or
    where a corner is unknown."""
    fi = (x - grid.x0) * (1.0 / grid.cell)
    fj = (y - grid.y0) * (1.0 / grid.cell)
    with np.errstate(invalid="ignore"):
        ok = (fi >= 0) & (fi < grid.nx - 1) & (fj >= 0) & (fj < grid.ny - 1)
    fi, fj = np.where(ok, fi, 0.0), np.where(ok, fj, 0.0)
    i0, j0 = fi.astype(np.int64), fj.astype(np.int64)   # floor: both are >= 0 here
    a, b = fi - i0, fj - j0
    flat = h.ravel()
    c = j0 * grid.nx + i0
    z0 = flat.take(c) * (1 - a) + flat.take(c + 1) * a
    z1 = flat.take(c + grid.nx) * (1 - a) + flat.take(c + grid.nx + 1) * a
    z = z0 * (1 - b) + z1 * b
    z[~ok] = np.nan
    return z
