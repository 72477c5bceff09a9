"""The 5D map (paper §5, §6.4): a layered grid, elevation_mapping / grid_map style.

One world-aligned grid (perception.heightmap.Grid: cell (j, i) centred at (x0 + i*cell, y0 + j*cell)) carries
named float layers of shape (ny, nx):

    elevation       mean z of the points in the cell, m (NaN: never seen)
    count           points seen in the cell
    variance        sample variance of z, m^2 (NaN below 2 points)
    intensity_mean  reflectivity estimate after range and incidence correction, VLP-16 counts 0-100
    intensity_std   weighted spread of the per-point estimates in the cell, counts
    force_index     the bucket cylinder's net force at the contact point of the dig that cut the cell, N
                    (NaN: not dug)
    soil_class      CNN class code, -1 unknown (stored as float; the CNN issue fills it)

Running sums live in Grid5D.acc, not among the layers: z moments merged per scan with Chan's parallel form of
Welford's update (one vectorised step per scan), and per-cell intensity sums that do not depend on the normal
(refresh_intensity re-corrects every cell with the latest elevation's normals).

The LiDAR model inverted here is the simulator's (sim/sensors/lidar.py, and a VLP-16's calibrated
reflectivity): I = clip(round(rho cos(theta) g(r) + n), 0, 255), g(r) = min(1, (r_ref / r)^2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from perception.heightmap import Grid, cell_index

LAYERS = ("elevation", "count", "variance", "intensity_mean", "intensity_std", "force_index", "soil_class")
UNKNOWN_CLASS = -1

# Points whose gain cos(theta) g(r) is below this are dropped from the intensity layers. The per-point estimate
# rho_hat = I / gain has noise sigma_I / gain, and I is clipped at 0: at gain 0.2 a dark surface (rho 14, the
# darkest of Table 3) still returns 2.8 sigma (sigma_I = 1 count) above the clip, so the clip's bias is under
# 0.001 count, and the noise is amplified at most 5x. Grazing or far points below it carry mostly noise.
MIN_GAIN = 0.2

# Classification: the stated sigma of each feature's Gaussian likelihood (classify_segments).
SIGMA_INTENSITY = 3.0     # counts: the per-segment target (a segment mean within +-3 of the reflectivity)
SIGMA_FORCE_N = 300.0     # N: Table 3's force indices lie 50-350 N apart, but they are the paper's digs': one
# material's index moves by several hundred N with the dig's reach and depth (the twin, held out: natural ground 1
# 1920 N at scenario5d's 0.065 m, 3200 N dug 0.085 m at 2.3 m), so the force only decides between materials
# that intensity and the CNN cannot tell apart ...
FORCE_T_NU = 3.0          # ... and its likelihood is a Student t (3 degrees of freedom), not a Gaussian: an index
# far from every table value (a deeper dig's) says little about which of them it is; a Gaussian made it outvote
# a clear intensity (a 3.2 kN index in natural ground 1 read as natural ground 2)
SIGMA_DEPTH_M = 0.10      # m: Table 3's dig depths are 'surface' (dumped) or 0.55-0.65 m (natural ground)
CNN_P_CLIP = (0.02, 0.98)  # a CNN confidence never makes a material impossible or certain
# Segmentation: an edge steeper than this between two undug cells splits regions. A dumped layer's edge stands
# at its repose angle (34-39 deg in models/materials.yaml: slope 0.67-0.81); undisturbed ground and the map's
# noise stay well below 0.4 (22 deg).
LAYER_EDGE_SLOPE = 0.4
EDGE_SIGMAS = 3.0  # ... and only where the step is this many sigmas of its own noise (cell variance / count)
# Region merging: two adjacent regions join while their mean log intensities differ by under MERGE_Z standard
# errors (Welch); a region's variance starts from the map's cell scatter, held as MERGE_PRIOR_DOF cells.
MERGE_Z = 3.0
MERGE_PRIOR_DOF = 4.0
# ... and the test's floor: the relative accuracy of a region's mean (normals, range gain, calibration), 4 %.
# A region's i.i.d. standard error falls below it as the region grows, while the map's errors are spatially
# correlated (a slow drift across the ground); with z = 3 regions differing by under ~12 % merge (Table 3's
# different reflectivities differ by 25 % or more).
MERGE_TAU = 0.04
# A segment needs a core (2x2 opening of its non-edge cells) of this area, m^2: a third of a 0.55 x 0.6 m patch,
# what is left of one when its mixed boundary and its layer edges are trimmed.
MIN_SEGMENT_AREA_M2 = 0.1
# ... or, for a region the layer edges isolate (_stands_alone), an interior that holds a square this wide, m (half
# a bucket's width)
MIN_ALONE_WIDTH_M = 0.2
INTENSITY_ONLY = ("intensity",)
FUSED = ("intensity", "force", "depth", "cnn")
# Splitting a segment by its digs' force indices (split_by_force): two groups of digs split it where their indices
# lie this share of the two materials' table gap apart at least (indices either side of the midpoint but close
# together are one material's scatter, not two materials)
SPLIT_GAP_SHARE = 0.5
# ... each dig's material as many times likelier than any other's at least, from the segment's intensity, the
# dig's index and the CNN on its ground (the index alone never is between the mixture and natural ground 2: with
# SIGMA_FORCE_N a dig at one's table value is 1.5 times likelier that one; a held-out mixture dug 0.1 m deep read
# 3867 N, nearer natural ground 2's) ...
SURE_LIKELIHOOD_RATIO = 3.0
# ... and the undug rest joins the group whose material its own intensity and CNN make this many times likelier
# than any other group's (join_remainders); where nothing tells, each of its cells takes the group nearest it
# through the segment: grounds come in patches
JOIN_LIKELIHOOD_RATIO = 3.0
# ... or, where no two digs are that sure (the index alone never is between the mixture and natural ground 2, and a
# small patch gives the CNN no window), two digs on fresh ground (no earlier dig's contact point within
# PAIR_FRESH_M) at the same depth (within PAIR_DEPTH_SHARE) and reach (within PAIR_REACH_M): one material's index
# moves by hundreds of N with depth and reach, but at equal depth and reach it repeats within 6 % (47 pairs of
# held-out twin digs: p4, p5, q2, q5, z3 ...), so indices PAIR_RATIO apart are two materials; the segment's
# intensity admits exactly two (each within SURE_LIKELIHOOD_RATIO of the likeliest), the harder dig takes the one
# of the higher table index (held-out q3: a level natural ground 2 beside a level mixture, 1857 N against 1379 N)
PAIR_RATIO = 1.2
PAIR_DEPTH_SHARE = 0.05
PAIR_REACH_M = 0.1
PAIR_FRESH_M = 0.3


@dataclass
class Grid5D:
    """A grid with named (ny, nx) float layers and the running moments behind them."""
    grid: Grid
    layers: dict[str, np.ndarray] = field(default_factory=dict)
    acc: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        """(ny, nx), cells."""
        return (self.grid.ny, self.grid.nx)


def add_layer(g: Grid5D, name: str, fill: float = math.nan) -> np.ndarray:
    """Add (or reset) a float layer filled with `fill`; returns it."""
    g.layers[name] = np.full(g.shape, fill, dtype=np.float64)
    return g.layers[name]


def make_grid(x_range: tuple[float, float], y_range: tuple[float, float], cell: float) -> Grid5D:
    """An empty 5D map covering x_range x y_range, m, in square cells of `cell` m."""
    g = Grid5D(Grid.covering(float(x_range[0]), float(x_range[1]), float(y_range[0]), float(y_range[1]),
                             float(cell)))
    for name in LAYERS:
        add_layer(g, name, 0.0 if name == "count" else UNKNOWN_CLASS if name == "soil_class" else math.nan)
    for name in ("z_m2", "ii", "w", "ai"):
        g.acc[name] = np.zeros(g.shape)
    g.acc["b"] = np.zeros(g.shape + (3,))
    g.acc["C"] = np.zeros(g.shape + (6,))
    return g


# ---------------------------------------------------------------------------------------------- validation

def _points(a, name: str) -> np.ndarray:
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array, got shape {p.shape}")
    if len(p) == 0:
        raise ValueError(f"{name}: empty cloud")
    if not np.isfinite(p).all():
        raise ValueError(f"{name}: {int((~np.isfinite(p).all(1)).sum())} points with NaN or inf")
    return p


def _vector(a, name: str, n: int | None = None, finite: bool = True) -> np.ndarray:
    v = np.asarray(a, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D array, got shape {v.shape}")
    if n is not None and len(v) != n:
        raise ValueError(f"{name}: length {len(v)} does not match the {n} points")
    if finite and not np.isfinite(v).all():
        raise ValueError(f"{name}: NaN or inf in {int((~np.isfinite(v)).sum())} entries")
    return v


def _positive(x, name: str) -> float:
    x = float(x)
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name}: must be a positive finite number, got {x}")
    return x


# ---------------------------------------------------------------------------------------------- intensity

def range_gain(ranges_m: np.ndarray, ref_range_m: float) -> np.ndarray:
    """g(r) = min(1, (r_ref / r)^2) of the LiDAR model, dimensionless (r, r_ref in m)."""
    r = np.asarray(ranges_m, dtype=np.float64)
    return np.minimum(1.0, (ref_range_m / np.maximum(r, 1e-9)) ** 2)


def corrected_intensity(intensity: np.ndarray, ranges_m: np.ndarray, cos_incidence: np.ndarray,
                        ref_range_m: float, min_gain: float = MIN_GAIN) -> np.ndarray:
    """Reflectivity estimate rho_hat = I / (|cos theta| g(r)), counts 0-100; NaN where the gain < min_gain."""
    i = _vector(intensity, "intensity")
    r = _vector(ranges_m, "ranges_m", len(i))
    c = _vector(cos_incidence, "cos_incidence", len(i))
    gain = np.abs(c) * range_gain(r, _positive(ref_range_m, "ref_range_m"))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(gain >= min_gain, i / gain, np.nan)


def intensity_weight(ranges_m: np.ndarray, cos_incidence: np.ndarray, ref_range_m: float,
                     min_gain: float = MIN_GAIN) -> np.ndarray:
    """Inverse-variance weight (cos theta g(r))^2 of each rho_hat (its noise is sigma_I / gain); 0 below min_gain."""
    gain = np.abs(np.asarray(cos_incidence, float)) * range_gain(ranges_m, ref_range_m)
    return np.where(gain >= min_gain, gain * gain, 0.0)


def _weighted_plane_slopes(z: np.ndarray, weight: np.ndarray, cell: float,
                           k: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(dz/dx, dz/dy) of the weighted least-squares plane through the known cells' (centre, z) about each cell:
    weights `weight` (a cell's point count) times k-tap binomial ones (a 1-cell sigma for k = 5, which keeps a
    pit's wall as sharp as the averaged slopes do); NaN where the known cells span no plane; None where no
    cell has weight."""
    w = np.where(np.isfinite(z) & (weight > 0), weight, 0.0)
    if not (w > 0).any():
        return None
    zz = np.where(w > 0, z, 0.0)
    j, i = np.indices(z.shape, dtype=np.float64)
    x, y = i * cell, j * cell

    taps = np.array([math.comb(k - 1, m) for m in range(k)], float)
    taps /= taps.sum()

    def box(a):
        return ndimage.correlate1d(ndimage.correlate1d(a, taps, 0, mode="constant"), taps, 1, mode="constant")

    s = box(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        mx, my, mz = box(w * x) / s, box(w * y) / s, box(w * zz) / s
        cxx, cyy, cxy = box(w * x * x) / s - mx * mx, box(w * y * y) / s - my * my, box(w * x * y) / s - mx * my
        cxz, cyz = box(w * x * zz) / s - mx * mz, box(w * y * zz) / s - my * mz
        det = cxx * cyy - cxy * cxy
        # known cells on one line (or one cell) span no plane: det ~ 0 against a full window's, whose binomial
        # taps' variance is (k - 1) / 4 cell^2 along each axis
        ok = (s > 0) & (det > 0.05 * ((k - 1) / 4 * cell * cell) ** 2)
        sx = np.where(ok, (cyy * cxz - cxy * cyz) / det, np.nan)
        sy = np.where(ok, (cxx * cyz - cxy * cxz) / det, np.nan)
    return sx, sy


def elevation_normals(elevation: np.ndarray, cell: float, smooth: int = 1,
                      weight: np.ndarray | None = None) -> np.ndarray:
    """(ny, nx, 3) unit upward surface normals from the elevation layer's gradients (m, cell in m).

    Central differences where both neighbours are known, one-sided at a known one, flat where neither (an
    unknown slope reads as level ground). The slopes are then averaged over a (2 smooth + 1)^2 box of known
    cells: a cell's mean z carries the range noise, and the slope of a difference of two noisy means is
    noisier still.

    With `weight` (the cells' point counts, the layer's shape) and smooth > 0, the slopes are instead those of
    the count-weighted least-squares plane through the cell means about each cell, over the same support (the
    averaged slopes where the known cells there span no plane, or no cell has weight). A LiDAR ring's returns
    scatter along their rays by the range noise; a cell that catches only the tail of a ring (the rim of a
    shadow, a cell between rings) holds a few points all long or all short, i.e. low or high by centimetres.
    Weighted by count, those few points tilt the plane little; as equal cells they tilted the rim's normals by
    10-20 deg and its corrected intensity by +4 to +8 counts.
    """
    z = np.asarray(elevation, dtype=np.float64)
    known = np.isfinite(z)
    wt = None if weight is None else np.asarray(weight, dtype=np.float64)
    if wt is not None and wt.shape != z.shape:
        raise ValueError(f"elevation_normals: weight {wt.shape} must match the elevation layer {z.shape}")

    def slope(axis: int) -> np.ndarray:
        zp = np.pad(z, [(1, 1) if a == axis else (0, 0) for a in range(2)], constant_values=np.nan)
        sl = [slice(None)] * 2
        sl[axis] = slice(2, None)
        fwd = zp[tuple(sl)]
        sl[axis] = slice(0, -2)
        bwd = zp[tuple(sl)]
        central = (fwd - bwd) / (2 * cell)
        s = np.where(np.isfinite(central), central, (fwd - z) / cell)
        s = np.where(np.isfinite(s), s, (z - bwd) / cell)
        return np.where(np.isfinite(s), s, 0.0)

    sx, sy = slope(1), slope(0)
    if smooth > 0:
        k = 2 * smooth + 1
        w = ndimage.uniform_filter(known.astype(float), k, mode="constant")
        with np.errstate(invalid="ignore", divide="ignore"):
            sx = np.where(w > 0, ndimage.uniform_filter(np.where(known, sx, 0.0), k, mode="constant") / w, 0.0)
            sy = np.where(w > 0, ndimage.uniform_filter(np.where(known, sy, 0.0), k, mode="constant") / w, 0.0)
        # the same support as the averaged slopes (a difference over 3 cells, averaged over k): k + 2 taps
        fit = None if weight is None else _weighted_plane_slopes(z, wt, cell, k + 2)
        if fit is not None:
            sx = np.where(np.isfinite(fit[0]), fit[0], sx)
            sy = np.where(np.isfinite(fit[1]), fit[1], sy)
    n = np.stack([-sx, -sy, np.ones_like(sx)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------------- accumulation

def _merge(n_a, mean_a, m2_a, n_b, mean_b, m2_b):
    """Chan et al.'s merge of (weight, mean, M2) moments; weights may be counts or sums of weights."""
    n = n_a + n_b
    with np.errstate(invalid="ignore", divide="ignore"):
        delta = np.where(n_b > 0, mean_b - np.nan_to_num(mean_a), 0.0)
        frac = np.where(n > 0, n_b / n, 0.0)
    mean = np.where(n_a > 0, np.nan_to_num(mean_a) + delta * frac, mean_b)
    m2 = m2_a + m2_b + delta * delta * n_a * frac
    return n, np.where(n > 0, mean, np.nan), m2


def _cell_moments(flat: np.ndarray, values: np.ndarray, weights: np.ndarray, ncell: int):
    """Per-cell (weight sum, weighted mean, weighted M2) of one batch, flat cell ids."""
    w = np.bincount(flat, weights, minlength=ncell)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(flat, weights * values, minlength=ncell) / w
    dev = values - mean[flat]
    m2 = np.bincount(flat, weights * dev * dev, minlength=ncell)
    return w, np.where(w > 0, mean, np.nan), m2


_SYM = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # the 6 entries of a symmetric 3x3, as stored


def refresh_intensity(g: Grid5D, normals: np.ndarray | None = None) -> Grid5D:
    """Recompute intensity_mean / intensity_std (counts) from the stored sums with the current elevation's
    normals ((ny, nx, 3) unit vectors where the caller has them; else elevation_normals); in place, returns g."""
    A, L = g.acc, g.layers
    n = elevation_normals(L["elevation"], g.grid.cell, weight=L["count"]) if normals is None else normals
    C = A["C"]
    quad = (n[..., 0] ** 2 * C[..., 0] + n[..., 1] ** 2 * C[..., 1] + n[..., 2] ** 2 * C[..., 2]
            + 2 * (n[..., 0] * n[..., 1] * C[..., 3] + n[..., 0] * n[..., 2] * C[..., 4]
                   + n[..., 1] * n[..., 2] * C[..., 5]))
    A["w"] = quad                                   # sum a^2
    A["ai"] = -np.einsum("...k,...k->...", n, A["b"])  # sum a I
    ok = A["w"] > 0
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = A["ai"] / A["w"]
        var = (A["ii"] - 2 * mean * A["ai"] + mean * mean * A["w"]) / A["w"]
    L["intensity_mean"] = np.where(ok, mean, np.nan)
    L["intensity_std"] = np.where(ok, np.sqrt(np.maximum(var, 0.0)), np.nan)
    return g


def accumulate_scan(g: Grid5D, points_world: np.ndarray, intensity: np.ndarray, sensor_origin: np.ndarray,
                    ref_range_m: float, min_gain: float = MIN_GAIN) -> Grid5D:
    """Add one registered scan ((N,3) world points, m; (N,) raw intensity, counts; sensor origin in world, m).

    Geometry first: the scan's z updates elevation/count/variance. Then each point's gain cos(theta) g(r) is
    taken against the normals of the updated elevation layer; points under min_gain are dropped, the others
    add to per-cell sums from which intensity_mean/std are recomputed with the current normals (all scans so
    far, refresh_intensity). Points outside the grid are ignored. Updates g in place and returns it.
    """
    p = _points(points_world, "points_world")
    inten = _vector(intensity, "intensity", len(p))
    o = np.asarray(sensor_origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.isfinite(o).all():
        raise ValueError(f"sensor_origin: expected 3 finite numbers, got {np.asarray(sensor_origin).tolist()}")
    ref = _positive(ref_range_m, "ref_range_m")
    j, i, inside = cell_index(g.grid, p[:, :2])
    if not inside.any():
        return g
    p, inten, j, i = p[inside], inten[inside], j[inside], i[inside]
    ncell = g.grid.nx * g.grid.ny
    flat = j * g.grid.nx + i
    L, A = g.layers, g.acc

    # geometry
    nb, mb, m2b = _cell_moments(flat, p[:, 2], np.ones(len(p)), ncell)
    n, mean, m2 = _merge(L["count"].ravel(), L["elevation"].ravel(), A["z_m2"].ravel(), nb, mb, m2b)
    L["count"] = n.reshape(g.shape)
    L["elevation"] = mean.reshape(g.shape)
    A["z_m2"] = m2.reshape(g.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        L["variance"] = np.where(L["count"] >= 2, A["z_m2"] / (L["count"] - 1), np.nan)

    # intensity: per point, its gain a = -(d . n) g(r) against the cell's normal n; the cell's estimate is the
    # inverse-variance (a^2) weighted mean of rho_hat = I / a, i.e. sum(a I) / sum(a^2). Both sums are linear
    # and quadratic in n: n . sum(g I d) and n^T sum(g^2 d d^T) n. Keeping those sums lets every cell be
    # re-corrected with the normals of the latest (better) elevation, not only those of the scan that saw it.
    grid_normals = elevation_normals(L["elevation"], g.grid.cell, weight=L["count"])  # once: refresh reuses it
    normals = grid_normals[j, i]
    d = p - o
    r = np.linalg.norm(d, axis=1)
    d = d / np.maximum(r, 1e-9)[:, None]
    gain = -np.einsum("ij,ij->i", d, normals) * range_gain(r, ref)  # > 0 facing the sensor
    keep = gain >= min_gain  # also drops surfaces the map says face away
    if keep.any():
        fk, dk, gr, ik = flat[keep], d[keep], range_gain(r[keep], ref), inten[keep]
        gi = gr * ik
        for c in range(3):
            A["b"][..., c] += np.bincount(fk, gi * dk[:, c], minlength=ncell).reshape(g.shape)
        g2 = gr * gr
        for c, (u, v) in enumerate(_SYM):
            A["C"][..., c] += np.bincount(fk, g2 * dk[:, u] * dk[:, v], minlength=ncell).reshape(g.shape)
        A["ii"] += np.bincount(fk, ik * ik, minlength=ncell).reshape(g.shape)
    refresh_intensity(g, grid_normals)
    return g


# ---------------------------------------------------------------------------------------------- force index

def polygon_mask(grid: Grid, polygon_xy: np.ndarray) -> np.ndarray:
    """(ny, nx) bool: cells whose centre lies inside a world polygon ((K,2) vertices, m)."""
    from matplotlib.path import Path as MplPath  # a point-in-polygon test without a new dependency

    poly = np.asarray(polygon_xy, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3 or not np.isfinite(poly).all():
        raise ValueError(f"polygon_xy: expected (K>=3, 2) finite vertices, got shape {poly.shape}")
    X, Y = grid.centres()
    return MplPath(poly).contains_points(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)


def assign_force_index(g: Grid5D, cells: np.ndarray, force_n: float) -> Grid5D:
    """Write one dig's force index, N, to the cells it cut: an (ny, nx) bool mask or a (K,2) world polygon, m.

    A later dig over the same cells overwrites them: the map holds the ground's latest resistance.
    """
    f = float(force_n)
    if not math.isfinite(f):
        raise ValueError(f"force_n: must be finite, got {force_n}")
    c = np.asarray(cells)
    if c.dtype == bool:
        if c.shape != g.shape:
            raise ValueError(f"cells: mask shape {c.shape} does not match the grid {g.shape}")
        mask = c
    else:
        mask = polygon_mask(g.grid, c)
    g.layers["force_index"] = np.where(mask, f, g.layers["force_index"])
    return g


# ---------------------------------------------------------------------------------------------- segmentation

def _nan_median3(v: np.ndarray) -> np.ndarray:
    """3x3 median of the known cells around each known cell (edge-preserving smoothing); NaN stays NaN."""
    vp = np.pad(v, 1, constant_values=np.nan)
    ny, nx = v.shape
    stack = np.stack([vp[a:a + ny, b:b + nx] for a in range(3) for b in range(3)])
    # an unknown cell's neighbourhood may be all NaN: nanmedian warns there, and the result is masked anyway
    stack[4] = np.where(np.isfinite(v), v, 0.0)
    return np.where(np.isfinite(v), np.nanmedian(stack, axis=0), np.nan)


def layer_edges(g: Grid5D, max_slope: float | None = LAYER_EDGE_SLOPE) -> tuple[np.ndarray, np.ndarray]:
    """Breaks between 4-neighbours, (ny, nx-1) along x and (ny-1, nx) along y, at a layer's edge: a step
    |dz| / cell above `max_slope` between two undug cells (a dig's own pit, where the force index is set, does
    not break) by more than EDGE_SIGMAS of the step's noise (cells of one or few returns never break), where
    the slope across two cells (the central difference at either cell) is as steep and as sure. A single step
    on rough ground, its neighbours level again, is the cells' relief and no edge."""
    bx = np.zeros((g.shape[0], g.shape[1] - 1), bool)
    by = np.zeros((g.shape[0] - 1, g.shape[1]), bool)
    if max_slope is None:
        return bx, by
    z = g.layers["elevation"]
    undug = ~np.isfinite(g.layers["force_index"])
    with np.errstate(invalid="ignore", divide="ignore"):
        s2 = g.layers["variance"] / g.layers["count"]  # squared standard error of each cell's mean z
    step = max_slope * g.grid.cell

    def sure(dz, sa, sb, span):
        with np.errstate(invalid="ignore"):
            return (np.abs(dz) > span * step) & (np.abs(dz) > EDGE_SIGMAS * np.sqrt(sa + sb))  # NaN: no

    def steep(axis: int) -> np.ndarray:
        """Cells whose central difference along `axis` is a sure slope above max_slope."""
        zp = np.pad(z, [(1, 1) if a == axis else (0, 0) for a in range(2)], constant_values=np.nan)
        sp = np.pad(s2, [(1, 1) if a == axis else (0, 0) for a in range(2)], constant_values=np.nan)
        hi = [slice(None)] * 2
        lo = [slice(None)] * 2
        hi[axis], lo[axis] = slice(2, None), slice(0, -2)
        return sure(zp[tuple(hi)] - zp[tuple(lo)], sp[tuple(hi)], sp[tuple(lo)], 2.0)

    cx, cy = steep(1), steep(0)
    bx |= sure(z[:, 1:] - z[:, :-1], s2[:, 1:], s2[:, :-1], 1.0) & undug[:, :-1] & undug[:, 1:] \
        & (cx[:, :-1] | cx[:, 1:])
    by |= sure(z[1:, :] - z[:-1, :], s2[1:, :], s2[:-1, :], 1.0) & undug[:-1, :] & undug[1:, :] \
        & (cy[:-1, :] | cy[1:, :])
    return bx, by


def edge_cells(g: Grid5D, max_slope: float | None = LAYER_EDGE_SLOPE) -> np.ndarray:
    """(ny, nx) bool: cells whose intensity the normals bias. The normals are smoothed over a few cells (the
    count-weighted plane of elevation_normals, a 5-cell binomial window), so (a) on either side of a layer-edge
    break (layer_edges) a ramp facing the sensor reads high, one facing away low, and the flat cells beside it
    inherit part of its tilt; (b) on a slope steeper than max_slope (a pit's wall), an error of the normal moves
    cos(theta) the most. A wide area of breaks, cells all round (3x3) on breaks too, is a dug surface the map
    holds no force index for, not a rim: its inner cells stay unless steep."""
    e = np.zeros(g.shape, bool)
    if max_slope is None:
        return e
    bx, by = layer_edges(g, max_slope)
    e[:, :-1] |= bx
    e[:, 1:] |= bx
    e[:-1, :] |= by
    e[1:, :] |= by
    # an unknown cell (a hole in a pit's returns) counts as on a break here: it does not end a wide area
    e &= ~ndimage.binary_erosion(e | ~np.isfinite(g.layers["elevation"]), np.ones((3, 3), bool), border_value=0)
    # steepness from the averaged slopes, not the count-weighted plane the intensity is corrected with: the
    # weighted plane leans on a ramp's well-filled cells and reads it gentler, and a raised layer's ramp cells
    # facing the sensor (sand, layout d: 70 -> 73) stayed in their segment
    n = elevation_normals(g.layers["elevation"], g.grid.cell)
    with np.errstate(invalid="ignore", divide="ignore"):
        tilt = np.hypot(n[..., 0], n[..., 1]) / n[..., 2]  # |grad z| of the smoothed surface
    return e | ((tilt > max_slope) & np.isfinite(g.layers["elevation"]))


def _region_core(m: np.ndarray) -> np.ndarray:
    """A region's core: its opening by a 2x2 square (the union of the 2x2 blocks inside it). A one-cell strip
    (a patch's mixed boundary row, a layer's ramp) has none; a compact patch keeps nearly all its cells."""
    return ndimage.binary_opening(m, np.ones((2, 2), bool), border_value=0)


def _log_scale(u: np.ndarray, ex: np.ndarray, ey: np.ndarray) -> float:
    """Robust sigma of one cell's log intensity about its region's: 1.4826 MAD of the 4-neighbour differences
    over sqrt 2. Most neighbour pairs lie inside one material, so the median sees the within-material scatter
    (the boundary pairs are outliers to it)."""
    d = np.concatenate([np.abs(u[:, 1:] - u[:, :-1])[ex], np.abs(u[1:, :] - u[:-1, :])[ey]])
    return float(1.4826 * np.median(d) / math.sqrt(2)) if d.size else 0.0


def _merge_regions(u: np.ndarray, ex: np.ndarray, ey: np.ndarray, sigma0: float, z: float,
                   init: np.ndarray | None = None, prior_dof: float = MERGE_PRIOR_DOF,
                   tau: float = MERGE_TAU) -> np.ndarray:
    """Greedy region merging on the 4-neighbour graph (ex, ey: usable edges) from the regions `init` (-1:
    none; default every cell its own): repeatedly join the adjacent pair whose means of u differ least in
    Welch's t, until the smallest t exceeds z; tau^2 adds to the squared standard error of the difference. A
    region's variance is its cells' sample variance shrunk toward sigma0^2 by prior_dof pseudo-cells (a single
    cell has no variance of its own). Returns (ny, nx) region ids (-1 where init is -1 or, by default, u NaN)."""
    import heapq

    ny, nx = u.shape
    idx = np.arange(ny * nx).reshape(ny, nx)
    start = np.where(np.isfinite(u), idx, -1) if init is None else np.asarray(init)
    lab0 = start.ravel()
    a = np.concatenate([lab0.reshape(ny, nx)[:, :-1][ex], lab0.reshape(ny, nx)[:-1, :][ey]])
    b = np.concatenate([lab0.reshape(ny, nx)[:, 1:][ex], lab0.reshape(ny, nx)[1:, :][ey]])
    keep = (a >= 0) & (b >= 0) & (a != b)
    pairs = {(int(min(p, q)), int(max(p, q))) for p, q in zip(a[keep], b[keep])}
    uf = u.ravel()
    has = (lab0 >= 0) & np.isfinite(uf)
    size = ny * nx if init is None else max(int(lab0.max()) + 1, 1)
    n = np.bincount(lab0[has], minlength=size).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.bincount(lab0[has], uf[has], minlength=size) / n, 0.0)
    m2 = np.bincount(lab0[has], (uf[has] - mean[lab0[has]]) ** 2, minlength=size)
    parent = np.arange(size)
    nbrs: dict[int, set[int]] = {int(k): set() for k in np.unique(lab0[lab0 >= 0])}
    for p, q in pairs:
        nbrs[p].add(q)
        nbrs[q].add(p)
    s0 = prior_dof * sigma0 * sigma0

    def cost(p: int, q: int) -> float:
        if n[p] == 0 or n[q] == 0:
            return math.inf  # a region without a value is never judged
        vp = (s0 + m2[p]) / (prior_dof + n[p] - 1)
        vq = (s0 + m2[q]) / (prior_dof + n[q] - 1)
        se = math.sqrt(vp / n[p] + vq / n[q] + tau * tau)
        return abs(mean[p] - mean[q]) / se

    version = np.zeros(size, np.int64)
    heap = [(cost(p, q), p, q, 0, 0) for p, q in sorted(pairs)]
    heapq.heapify(heap)
    while heap:
        t, p, q, vp, vq = heapq.heappop(heap)
        if t > z:
            break
        if parent[p] != p or parent[q] != q or version[p] != vp or version[q] != vq:
            continue  # stale: one side has merged since
        # Chan's merge of the two regions' moments; q joins p
        nn = n[p] + n[q]
        delta = mean[q] - mean[p]
        mean[p] += delta * n[q] / nn
        m2[p] += m2[q] + delta * delta * n[p] * n[q] / nn
        n[p] = nn
        parent[q] = p
        version[p] += 1
        nbrs[p] |= nbrs.pop(q)
        nbrs[p].discard(p)
        nbrs[p].discard(q)
        for r in list(nbrs[p]):
            nbrs[r].discard(q)
            nbrs[r].add(p)
            heapq.heappush(heap, (cost(p, r), p, r, int(version[p]), int(version[r])))

    def root(k: int) -> int:
        while parent[k] != k:
            k = parent[k]
        return k

    roots = np.array([root(k) for k in range(size)])
    return np.where(start >= 0, roots[np.maximum(start, 0)], -1)


def _dense(lab: np.ndarray) -> np.ndarray:
    """Labels renumbered 0..K-1 in raster order of first appearance (deterministic); -1 stays."""
    u, first = np.unique(lab[lab >= 0], return_index=True)
    remap = np.full(int(lab.max()) + 1 if lab.size and lab.max() >= 0 else 1, -1)
    remap[u[np.argsort(first)]] = np.arange(len(u))
    return np.where(lab >= 0, remap[np.maximum(lab, 0)], -1)


def _region_means(lab: np.ndarray, u: np.ndarray, use: np.ndarray) -> dict[int, float]:
    """Mean of u over each region's `use` cells (all its cells where it has none usable)."""
    out = {}
    for k in np.unique(lab[lab >= 0]):
        m = lab == k
        mu = m & use & np.isfinite(u)
        out[int(k)] = float(np.mean(u[mu])) if mu.any() else float(np.nanmean(np.where(m, u, np.nan))) \
            if np.isfinite(u[m]).any() else math.nan
    return out


def _attach(lab: np.ndarray, u: np.ndarray, free: np.ndarray, means: dict[int, float],
            bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    """Give each `free` cell, nearest first, the touching region whose mean is nearest its own value (a
    cell without a value: the region it touches most), never across a split_by break (bx, by)."""
    lab = lab.copy()
    ny, nx = lab.shape
    while True:
        todo = free & (lab < 0)
        cand = []  # (row, col, neighbour label) of every free cell beside a labelled one
        for dj, di, br in ((0, 1, bx), (0, -1, bx), (1, 0, by), (-1, 0, by)):
            nb = np.full(lab.shape, -1)
            ok = np.zeros(lab.shape, bool)
            if di == 1:
                nb[:, :-1], ok[:, :-1] = lab[:, 1:], ~br
            elif di == -1:
                nb[:, 1:], ok[:, 1:] = lab[:, :-1], ~br
            elif dj == 1:
                nb[:-1, :], ok[:-1, :] = lab[1:, :], ~br
            else:
                nb[1:, :], ok[1:, :] = lab[:-1, :], ~br
            jj, ii = np.nonzero(todo & ok & (nb >= 0))
            cand += list(zip(jj.tolist(), ii.tolist(), nb[jj, ii].tolist()))
        if not cand:
            return lab
        by_cell: dict[tuple[int, int], list[int]] = {}
        for j, i, k in cand:
            by_cell.setdefault((j, i), []).append(k)
        for (j, i), ks in by_cell.items():  # one ring at a time: a cell's choice never sees this ring's others
            if np.isfinite(u[j, i]) and any(np.isfinite(means[k]) for k in ks):
                lab[j, i] = min(ks, key=lambda k: (abs(means[k] - u[j, i]) if np.isfinite(means[k])
                                                   else math.inf, k))
            else:
                lab[j, i] = max(set(ks), key=lambda k: (ks.count(k), -k))


def _stands_alone(m: np.ndarray, width_cells: int) -> bool:
    """Whether an isolated region `m` (no labelled 4-neighbour: edge or unknown cells all round) is the interior
    of a patch of its own: it holds a square of width_cells. A lone raised layer loses two cells each side to
    its edges (the cells either side of the break, and the smoothed normals' cell beside them): a 0.55 x 0.6 m
    one at 0.1 m cells keeps a 3 x 3 interior; a narrow strip between two layers (a gap of the ground beneath)
    is no patch."""
    w = max(int(width_cells), 1)
    return bool(ndimage.binary_erosion(m, np.ones((w, w), bool), border_value=0).any())


def _merge_small(lab: np.ndarray, u: np.ndarray, interior: np.ndarray, min_cells: float,
                 width_cells: int) -> np.ndarray:
    """Fold every region whose core (_region_core of its interior cells) holds fewer than min_cells cells into
    the touching region of nearest mean, smallest first, until none is left; isolated ones are dropped (-1)
    unless they stand alone (_stands_alone: a square of width_cells)."""
    lab = lab.copy()
    four = ndimage.generate_binary_structure(2, 1)
    while True:
        ids = np.unique(lab[lab >= 0])
        cores = {int(k): int(_region_core((lab == k) & interior).sum()) for k in ids}
        small = sorted((c, k) for k, c in cores.items() if c < min_cells)
        if not small:
            break
        means = _region_means(lab, u, interior)
        merged = False
        for _, k in small:
            m = lab == k
            ring = ndimage.binary_dilation(m, four) & ~m & (lab >= 0)
            nbrs = np.unique(lab[ring])
            if nbrs.size == 0:
                continue
            mk = means[k]
            if np.isfinite(mk) and any(np.isfinite(means[int(q)]) for q in nbrs):
                best = min(nbrs.tolist(), key=lambda q: (abs(means[q] - mk) if np.isfinite(means[q]) else math.inf))
            else:
                best = int(nbrs[np.argmax([np.sum(lab[ring] == q) for q in nbrs])])
            lab[m] = best
            merged = True
            break  # one at a time: the next smallest sees the merged means
        if not merged:
            break
    for k in np.unique(lab[lab >= 0]):
        m = lab == k
        if _region_core(m & interior).sum() < min_cells and not (ndimage.binary_dilation(m, four) & ~m
                                                                  & (lab >= 0)).any() \
                and not _stands_alone(m & interior, width_cells):
            lab[m] = -1
    return _dense(lab)


def _segment_cells(logv: np.ndarray, interior: np.ndarray, ex: np.ndarray, ey: np.ndarray, z: float,
                   need: float, width_cells: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Regions of the interior cells (merge, fold the small, merge again) and the smoothed log values behind
    them, with the cell scatter sigma0 (log) they were tested against."""
    u = _nan_median3(np.where(interior, logv, np.nan))
    # the scatter of the raw cells: the smoothed ones are equal to their neighbours too often to show it;
    # floored so that a noiseless synthetic map still merges its equal cells
    sigma0 = max(_log_scale(np.where(interior, logv, np.nan), ex, ey), 1e-3)
    lab = _merge_regions(u, ex, ey, sigma0, z)
    lab = _merge_small(lab, u, interior, need, width_cells)
    # the folds join regions that touched only through small ones: test those pairs too
    return _dense(_merge_regions(u, ex, ey, sigma0, z, init=lab)), u, sigma0


def segment_intensity(g: Grid5D, min_area_m2: float = MIN_SEGMENT_AREA_M2, z: float = MERGE_Z,
                      max_slope: float | None = LAYER_EDGE_SLOPE, split_by: np.ndarray | None = None,
                      min_cells: int | None = None, trim_slope: float | None = LAYER_EDGE_SLOPE) -> np.ndarray:
    """(ny, nx) int segment label from the map alone: regions of one intensity (-1: no intensity, or an
    isolated region without a core of min_area_m2).

    1. edge cells (edge_cells at trim_slope; None: none): their intensity is biased by the normals, so they
       neither seed nor measure regions;
    2. robust cell values: log intensity_mean, each interior cell the median of the interior cells of its 3x3
       (a cell of a few returns does not stand alone); log, as the cells' scatter grows with the reflectivity
       (the normals' errors scale it);
    3. region merging of the interior cells: adjacent regions join while Welch's t of their means stays under
       z, each region's variance shrunk toward the map's own cell scatter (_log_scale) and floored by
       MERGE_TAU; never across a layer edge, nor between cells of different non-negative `split_by` codes
       (e.g. the CNN's soil_class);
    4. regions whose core (the 2x2 opening of their interior cells: a one-cell strip has none) is under
       min_area_m2 (min_cells cells, if given) fold into the touching region of nearest mean; one that touches
       none (the layer edges isolate it: a lone raised layer) stays where it holds a MIN_ALONE_WIDTH_M square
       (_stands_alone), else it is dropped;
    5. each edge cell joins the touching segment nearest its value (a patch that is all edge cells, e.g.
       one dug all over where the map holds no force index, is not found: it has no interior); then segments
       that meet, not across a break (layer_edges at max_slope; None: none) nor a split_by code, along
       MIN_ALONE_WIDTH_M at least, merge by the same test as in 3.
    """
    raw = g.layers["intensity_mean"]
    known = np.isfinite(raw) & (raw > 0)
    if not known.any():
        raise ValueError("intensity_mean: no cell has an intensity; accumulate a scan first")
    cell = g.grid.cell
    need = float(min_cells) if min_cells is not None else _positive(min_area_m2, "min_area_m2") / (cell * cell)
    bx, by = layer_edges(g, max_slope)
    sx = np.zeros_like(bx)
    sy = np.zeros_like(by)
    if split_by is not None:
        s = np.asarray(split_by)
        if s.shape != g.shape:
            raise ValueError(f"split_by: shape {s.shape} does not match the grid {g.shape}")
        sx = (s[:, 1:] != s[:, :-1]) & (s[:, 1:] >= 0) & (s[:, :-1] >= 0)
        sy = (s[1:, :] != s[:-1, :]) & (s[1:, :] >= 0) & (s[:-1, :] >= 0)
    edge = edge_cells(g, trim_slope)
    interior = known & ~edge
    if not interior.any():  # all edge: measure what there is
        interior = known
    with np.errstate(invalid="ignore", divide="ignore"):
        logv = np.where(known, np.log(np.where(known, raw, 1.0)), np.nan)
    ex = interior[:, :-1] & interior[:, 1:] & ~bx & ~sx
    ey = interior[:-1, :] & interior[1:, :] & ~by & ~sy
    lab, u, sigma0 = _segment_cells(logv, interior, ex, ey, z, need, math.ceil(MIN_ALONE_WIDTH_M / cell - 1e-9))
    means = _region_means(lab, u, interior)
    measured = interior & (lab >= 0)  # what each segment's mean stands on; attached cells do not move it
    lab = _attach(lab, logv, known & (lab < 0), means, sx, sy)
    # edge cells no longer cut: regions they alone kept apart (a dig's walls around its floor, a step with no
    # sure break) meet now; test those pairs too, on the interior cells' values, never across a break
    # ... where most of their shared boundary is no break: a layer's ramp is breaks nearly all along, and a
    # few gentle pairs at its foot do not join what it separates
    # ... and where they meet along half a bucket's width at least: the edge cells at a raised layer's foot
    # join the layer, and the gap's cells beside them another patch, which then touch through a cell or two of
    # gentle ground with the layer's break inside the first (a held-out layout's natural ground 2 merged into
    # the raised mixture 0.25 m from it, both reflecting 27)
    ax, ay = _open_boundaries(lab, bx | sx, by | sy, math.ceil(MIN_ALONE_WIDTH_M / cell - 1e-9))
    return _dense(_merge_regions(np.where(measured, u, np.nan), ax, ay, sigma0, z, init=lab))


def _open_boundaries(lab: np.ndarray, bx: np.ndarray, by: np.ndarray,
                     min_pairs: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """4-neighbour pairs (along x, along y) of two labelled cells, not a break, between regions whose shared
    boundary has more such pairs than breaks, and min_pairs of them at least (a contact narrower than that is
    a leak through attached cells, not shared ground)."""
    pa = np.concatenate([lab[:, :-1].ravel(), lab[:-1, :].ravel()])
    pb = np.concatenate([lab[:, 1:].ravel(), lab[1:, :].ravel()])
    brk = np.concatenate([bx.ravel(), by.ravel()])
    ok = (pa >= 0) & (pb >= 0) & (pa != pb)
    key = np.minimum(pa, pb) * (int(lab.max()) + 1) + np.maximum(pa, pb)
    votes: dict[int, int] = {}
    opens: dict[int, int] = {}
    for k, b in zip(key[ok].tolist(), brk[ok].tolist()):
        votes[k] = votes.get(k, 0) + (-1 if b else 1)
        opens[k] = opens.get(k, 0) + (0 if b else 1)
    openk = np.array([k for k, v in votes.items() if v > 0 and opens[k] >= min_pairs], dtype=np.int64)
    good = ok & ~brk & np.isin(key, openk)
    nx1 = lab[:, :-1].size
    return good[:nx1].reshape(lab[:, :-1].shape), good[nx1:].reshape(lab[:-1, :].shape)


def _weighted_median(ai: np.ndarray, w: np.ndarray) -> float:
    """Weighted median of the cells' mean intensities ai / w, each weighted by its w (where the cumulative
    weight reaches exactly half, the mean of the two values there); NaN where no finite cell has weight."""
    ok = (w > 0) & np.isfinite(ai) & np.isfinite(w)
    if not ok.any():
        return math.nan
    v, ww = ai[ok] / w[ok], w[ok]
    o = np.argsort(v, kind="stable")
    v, c = v[o], np.cumsum(ww[o])
    half = 0.5 * c[-1]
    k = int(np.searchsorted(c, half))
    if k + 1 < len(v) and math.isclose(c[k], half, rel_tol=1e-12):
        return float(0.5 * (v[k] + v[k + 1]))
    return float(v[k])


def dig_owned(labels: np.ndarray, force: np.ndarray) -> np.ndarray:
    """(ny, nx) bool: the dug cells (finite force, N) of a segment that holds most of their dig's cells.

    A dig is told by its index (its cells share it); the unlabelled cells (-1) vote too, so a dig lying mostly
    outside every segment belongs to none. Two digs of bit-equal indices count as one."""
    lab = np.asarray(labels)
    K = int(lab.max()) + 1 if (lab >= 0).any() else 0
    own = np.zeros(lab.shape, bool)
    on = np.isfinite(force) & (lab >= -1)
    if on.any() and K:
        vals, inv = np.unique(force[on], return_inverse=True)
        voter = lab[on] + 1
        n = np.bincount(voter * len(vals) + inv, minlength=(K + 1) * len(vals)).reshape(K + 1, len(vals))
        own[on] = (np.argmax(n, axis=0)[inv] == voter) & (voter > 0)
    return own


def segment_features(g: Grid5D, labels: np.ndarray, reference_z: float | None = None,
                     class_names: tuple[str, ...] | None = None,
                     trim_slope: float | None = LAYER_EDGE_SLOPE,
                     force: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per segment k (label k): columns of (K,) arrays, units in the names.

    cells; centroid_xy (K,2) m; intensity_mean: the median of the corrected intensities of the cells of the
    segment's interior (itself eroded by one cell, less its edge cells (edge_cells at trim_slope), where that
    holds any), each cell weighted by its inverse-variance weight (a median: a strip of other ground the
    segment took at its side does not pull it), intensity_std: the pooled spread of their points about their
    (weighted) mean,
    counts; force_index_n: median over the cells of the digs it holds most of (a dig's cells share its index), NaN
    if none; depth_m: reference_z minus the lowest elevation of those cells (the dig's bottom: Table 3's
    digging depth; a cell's mean of tens of returns is steady to about a cm), or the median of all its cells
    when it holds no dig, NaN without a
    reference; cnn_class: the majority known soil_class code (-1 none) and cnn_confidence its share of the
    segment's classified cells; cnn_name (class_names[code], "" unknown) where class_names is given.
    force: the (ny, nx) force-index layer the digs' cells hold (N, NaN not dug), default g's own; another map's
    (the final map's, for segments of the ground before the digs) leaves g's layer edges as they were there.
    """
    lab = np.asarray(labels)
    if lab.shape != g.shape:
        raise ValueError(f"labels: shape {lab.shape} does not match the grid {g.shape}")
    K = int(lab.max()) + 1 if (lab >= 0).any() else 0
    X, Y = g.grid.centres()
    L, A = g.layers, g.acc
    out = {k: np.full(K, np.nan) for k in ("intensity_mean", "intensity_std", "force_index_n", "depth_m",
                                             "cnn_confidence")}
    out["label"] = np.arange(K)
    out["cells"] = np.zeros(K, int)
    out["centroid_xy"] = np.full((K, 2), np.nan)
    out["cnn_class"] = np.full(K, UNKNOWN_CLASS)
    edge = edge_cells(g, trim_slope)
    # each dig's cells hold its own force index: a dig belongs to the segment that holds most of its cells, so
    # that the few edge cells it swept in a neighbour give that neighbour no index and no depth
    # (dig_owned)
    fl = L["force_index"] if force is None else np.asarray(force, float)
    if fl.shape != g.shape:
        raise ValueError(f"force: shape {fl.shape} does not match the grid {g.shape}")
    own = dig_owned(lab, fl)
    for k in range(K):
        m = lab == k
        out["cells"][k] = int(m.sum())
        out["centroid_xy"][k] = X[m].mean(), Y[m].mean()
        # intensity from the interior (the segment eroded by one cell) where it has one: a boundary cell's
        # returns straddle two materials
        core = ndimage.binary_erosion(m, ndimage.generate_binary_structure(2, 1), border_value=1)
        # ... and not on an edge cell, whose normal biases it (edge_cells), where that leaves any
        mi = next((c for c in (core & ~edge, m & ~edge, core) if (c & (A["w"] > 0)).any()), m)
        W, AI, II = A["w"][mi].sum(), A["ai"][mi].sum(), A["ii"][mi].sum()
        if W > 0:
            mean = AI / W
            out["intensity_mean"][k] = _weighted_median(A["ai"][mi], A["w"][mi])
            # pooled over the points about their mean: sum w (rho_hat - mean)^2 = sum (I - mean a)^2
            out["intensity_std"][k] = math.sqrt(max((II - 2 * mean * AI + mean * mean * W) / W, 0.0))
        f = fl[m & own]
        dug = np.isfinite(f)
        if dug.any():
            out["force_index_n"][k] = float(np.median(f[dug]))
        if reference_z is not None:
            z = L["elevation"][m & own] if dug.any() else L["elevation"][m]
            z = z[np.isfinite(z)]
            if z.size:
                out["depth_m"][k] = float(reference_z) - float(z.min() if dug.any() else np.median(z))
        c = L["soil_class"][m]
        c = c[c >= 0].astype(int)
        if c.size:
            counts = np.bincount(c)
            out["cnn_class"][k] = int(np.argmax(counts))
            out["cnn_confidence"][k] = counts.max() / c.size
    if class_names is not None:
        out["cnn_name"] = np.array([class_names[c] if 0 <= c < len(class_names) else "" for c in out["cnn_class"]],
                                   dtype=object)
    return out


# ---------------------------------------------------------------------------------------------- classification

def load_material_table(path: str | Path) -> dict[str, dict]:
    """name -> fields (reflectivity, and optional force_index_n, depth_m, cnn_class) from a materials YAML."""
    import yaml

    raw = yaml.safe_load(Path(path).read_text())
    if not isinstance(raw, dict) or not raw:
        raise ValueError(f"material table: {path} holds no materials")
    for name, f in raw.items():
        if not isinstance(f, dict) or "reflectivity" not in f:
            raise ValueError(f"material table: {name} has no reflectivity")
    return raw


def _interval(v) -> tuple[float, float]:
    """An expectation as [lo, hi]: a scalar is a point, a pair a range."""
    a = np.asarray(v, dtype=float).reshape(-1)
    return (float(a[0]), float(a[-1])) if a.size in (1, 2) else (math.nan, math.nan)


def _gauss_ll(x: np.ndarray, lo: float, hi: float, sigma: float) -> np.ndarray:
    """log of an unnormalised Gaussian in the distance from x to [lo, hi]; 0 where x is unknown."""
    d = np.where(x < lo, lo - x, np.where(x > hi, x - hi, 0.0))
    return np.where(np.isfinite(x), -0.5 * (d / sigma) ** 2, 0.0)


def _student_ll(x: np.ndarray, lo: float, hi: float, sigma: float, nu: float) -> np.ndarray:
    """log of an unnormalised Student t (nu degrees of freedom, scale sigma) in the distance from x to [lo, hi];
    0 where x is unknown. Near the expectation it is a Gaussian's (nu+1)/nu times; far from it, logarithmic."""
    d = np.where(x < lo, lo - x, np.where(x > hi, x - hi, 0.0))
    return np.where(np.isfinite(x), -0.5 * (nu + 1.0) * np.log1p((d / sigma) ** 2 / nu), 0.0)


def segment_log_likelihood(features: dict[str, np.ndarray], table: dict[str, dict],
                           use: tuple[str, ...] = FUSED, sigmas: dict[str, float] | None = None) -> np.ndarray:
    """(K, M) log-likelihood of each segment under each material of the table (materials in table order).

    Independent features, each a Gaussian of stated sigma in the distance to the material's expectation
    (a scalar or a [lo, hi] range): 'intensity' against reflectivity (SIGMA_INTENSITY), 'force' against
    force_index_n (SIGMA_FORCE_N, a Student t of FORCE_T_NU degrees of freedom: heavy-tailed), 'depth' against
    depth_m (SIGMA_DEPTH_M); 'cnn': log p with p the CNN's
    confidence where the material's cnn_class is the segment's cnn_name, 1 - p where it is another, clipped
    to CNN_P_CLIP. A feature the segment lacks (NaN) or the material does not state adds 0: no evidence. With
    'force', a segment that split_by_force made of a pair of digs (features' optional "split_material", "" for
    none; _paired) counts that material SURE_LIKELIHOOD_RATIO times likelier: the split was the pair's evidence
    together, which each one's index alone does not carry.
    """
    s = {"intensity": SIGMA_INTENSITY, "force": SIGMA_FORCE_N, "depth": SIGMA_DEPTH_M, **(sigmas or {})}
    bad = set(use) - {"intensity", "force", "depth", "cnn"}
    if bad:
        raise ValueError(f"use: unknown features {sorted(bad)}")
    if not table:
        raise ValueError("material table: empty")
    K = len(features["intensity_mean"])
    ll = np.zeros((K, len(table)))
    cols = {"intensity": ("intensity_mean", "reflectivity"), "force": ("force_index_n", "force_index_n"),
            "depth": ("depth_m", "depth_m")}
    for m, (name, f) in enumerate(table.items()):
        for feat in use:
            if feat == "cnn":
                if "cnn_class" not in f or "cnn_name" not in features:
                    continue
                p = np.clip(np.nan_to_num(features["cnn_confidence"], nan=0.5), *CNN_P_CLIP)
                names = features["cnn_name"]
                known = np.array([bool(n) for n in names])
                match = np.array([n == f["cnn_class"] for n in names])
                ll[:, m] += np.where(known, np.log(np.where(match, p, 1 - p)), 0.0)
                continue
            if feat == "force" and "split_material" in features:
                ll[:, m] += np.where(np.asarray(features["split_material"], object) == name,
                                     math.log(SURE_LIKELIHOOD_RATIO), 0.0)
            col, key = cols[feat]
            if key not in f or f[key] is None:
                continue
            lo, hi = _interval(f[key])
            x = np.asarray(features[col], float)
            ll[:, m] += _student_ll(x, lo, hi, s[feat], FORCE_T_NU) if feat == "force" else \
                _gauss_ll(x, lo, hi, s[feat])
    return ll


def classify_segments(features: dict[str, np.ndarray], table: dict[str, dict], use: tuple[str, ...] = FUSED,
                      sigmas: dict[str, float] | None = None) -> tuple[list[str], np.ndarray]:
    """Maximum-likelihood material per segment and the (K, M) posterior over the table (equal priors).

    use=INTENSITY_ONLY is the corrected-intensity classifier; FUSED adds force index, depth and the CNN.
    Ties go to the material listed first, so equal reflectivities under intensity alone are not separated.
    """
    ll = segment_log_likelihood(features, table, use, sigmas)
    names = list(table)
    post = np.exp(ll - ll.max(axis=1, keepdims=True)) if len(ll) else ll
    post = post / post.sum(axis=1, keepdims=True) if len(ll) else post
    return [names[k] for k in np.argmax(ll, axis=1)], post


# ------------------------------------------------------------------------------------ splitting by the force index

def segment_digs(labels: np.ndarray, force: np.ndarray, own: np.ndarray | None = None,
                 least: int = 2) -> dict[int, np.ndarray]:
    """Per segment holding `least` digs or more: the force indices (N) of the digs it owns (own, default
    dig_owned's), sorted."""
    lab = np.asarray(labels)
    own = dig_owned(lab, force) if own is None else own
    out = {}
    for k in np.unique(lab[own]):
        v = np.unique(force[own & (lab == k)])
        if len(v) >= least:
            out[int(k)] = v
    return out


def split_by_force(g: Grid5D, labels: np.ndarray, table: dict[str, dict], force: np.ndarray | None = None,
                   dig_cnn: dict[float, tuple[str, float]] | None = None,
                   dig_geometry: dict[float, tuple[float, float, bool]] | None = None,
                   rest_cnn: dict[int, tuple[str, float]] | None = None,
                   borrowed_cnn: set[float] | frozenset = frozenset()
                   ) -> tuple[np.ndarray, list[tuple[int | None, list[int], list[str]]]]:
    """Segments whose digs read different materials, split: labels and, per split segment, (the label of its
    undug rest or None, the labels of its dig groups, their materials).

    The intensity segmentation makes one segment of level grounds of one reflectivity (Table 3's sand+soil
    mixture and natural ground 2 both reflect 27); the paper's case for the force index is that it tells them
    apart. Each dig a segment owns (segment_digs) is classified by the segment's intensity, the dig's index (N,
    the (ny, nx) layer `force`, default g's) and, where dig_cnn gives one (a dig's index -> the CNN's class and
    confidence on the ground it dug; borrowed_cnn: the indices whose reading is its segment's undug ground's, not
    its own), the CNN's reading of its ground: one material's index moves by hundreds of
    N with the dig's depth and reach, so the index alone may put two grounds' digs on the same side of their
    table values. The digs SURE_LIKELIHOOD_RATIO sure of one material make a group. Where two groups or more
    result, and each pair's median indices lie in their materials' table order, SPLIT_GAP_SHARE of the table gap
    apart at least (a CNN reading against the index splits nothing; except between groups of unlike geometry,
    _unlike, whose every dig the CNN on its own ground reads as its group's material, and whose indices, where
    they run against the table, do so by less than its gap), each group's cells become a segment and the
    segment's undug rest (with the digs no group took) another: join_remainders rejoins it. A dig's cells are
    where the map knows the material; the boundary between the grounds across undug cells it does not. Where no
    two groups are sure, dig_geometry (a dig's index -> its depth m, its reach m from the swing axis, whether its
    ground was fresh) may still pair two digs (_paired: PAIR_RATIO). A segment with one dig (_lone), or whose digs
    are all sure of one material (each read by the CNN), splits where its undug ground (its intensity and rest_cnn,
    a label -> the CNN's class and confidence on the segment's undug cells) is sure of another (_against_rest):
    the digs' cells and the rest become two segments (no undug rest to rejoin)."""
    lab = np.asarray(labels).copy()
    fl = g.layers["force_index"] if force is None else np.asarray(force, float)
    if lab.shape != g.shape or fl.shape != g.shape:
        raise ValueError(f"labels, force: shapes {lab.shape}, {fl.shape} do not match the grid {g.shape}")
    own = dig_owned(lab, fl)
    many = segment_digs(lab, fl, own)
    lone = {k: v for k, v in segment_digs(lab, fl, own, least=1).items() if k not in many} if rest_cnn else {}
    if not many and not lone:
        return lab, []
    feats = segment_features(g, lab, force=fl)
    stated = {n: float(np.mean(_interval(f["force_index_n"]))) for n, f in table.items()
              if f.get("force_index_n") is not None}
    nxt, split = int(lab.max()) + 1, []
    def split_off(k: int, mk: np.ndarray, got: tuple[str, str] | None) -> bool:
        # the digs' cells (mk) one segment, the undug rest of segment k another
        nonlocal nxt
        if got is None or not ((lab == k) & ~mk).any():
            return False
        lab[mk] = nxt
        lab[lab == k] = nxt + 1
        split.append(Split(None, [nxt, nxt + 1], list(got), "undug"))
        nxt += 2
        return True

    for k, digs in lone.items():
        split_off(k, (lab == k) & own, _lone(float(digs[0]), feats["intensity_mean"][k],
                                             (dig_cnn or {}).get(float(digs[0])), rest_cnn.get(k), table, stated))
    for k, digs in many.items():
        if not math.isfinite(feats["intensity_mean"][k]):
            continue
        cnn = [(dig_cnn or {}).get(float(v), ("", math.nan)) for v in digs]
        names, sure = _dig_materials(feats["intensity_mean"][k], digs, cnn, table)
        groups = {n: digs[sure & (names == n)] for n in dict.fromkeys(names[sure])}
        kind = "sure"
        mk = (lab == k) & own
        (a,) = groups if len(groups) == 1 else ("",)
        if a and sure.all() and rest_cnn and all(c[0] == table[a].get("cnn_class") for c in cnn):
            # every dig sure of one material, and the CNN on each dig's ground reading that material's class (a
            # dig without a reading of its own borrows its segment's, which is the rest's): the lone rule's case
            # with more digs
            if split_off(k, mk, _against_rest(a, float(np.median(fl[mk])), feats["intensity_mean"][k],
                                              rest_cnn.get(k), table, stated)):
                continue
        if len(groups) < 2 and dig_geometry:
            groups, kind = _paired(digs, feats["intensity_mean"][k], table, stated, dig_geometry), "pair"
        if len(groups) < 2 or not all(n in stated for n in groups):
            continue
        med = {n: float(np.median(fl[mk & np.isin(fl, v)])) for n, v in groups.items()}
        gn = list(groups)
        read = {float(v): c[0] for v, c in zip(digs, cnn)}

        def told(m: str, n: str) -> bool:
            # the groups' indices in their table order, half the gap apart; or, where kind is 'sure', the digs'
            # geometry unlike (the index order tells little) and the CNN on each dig's own ground reading its
            # group's material: the readings split, where the indices run against the table by less than its gap
            gap = stated[m] - stated[n]
            if (med[m] - med[n]) * gap >= SPLIT_GAP_SHARE * gap ** 2 > 0:
                return True
            return kind == "sure" and _unlike(groups[m], groups[n], dig_geometry) and \
                -(med[m] - med[n]) * gap < gap ** 2 and all(
                    read[float(v)] == table[q].get("cnn_class") and float(v) not in borrowed_cnn
                    for q in (m, n) for v in groups[q])
        if not all(told(m, n) for i, m in enumerate(gn) for n in gn[i + 1:]):
            continue
        parts = []
        for n in gn:
            lab[mk & np.isin(fl, groups[n])] = nxt
            parts.append(nxt)
            nxt += 1
        split.append(Split((k if (lab == k).any() else None), parts, gn, kind))
    return _relabel(lab, split)


class Split(tuple):
    """One split of split_by_force: (the label of the segment's undug rest or None, the labels of its parts, their
    materials), and `kind`, how it was found: 'sure' (dig groups each sure of its material), 'pair' (_paired: the
    pair's evidence, which neither dig's index carries, is the classifier's too) or 'undug' (_lone,
    _against_rest: the parts are the segment's digs, all sure of one material, and its undug cells, sure of
    another; the first field is None, as the undug cells are a part)."""
    kind: str

    def __new__(cls, rest, parts, materials, kind: str = "sure"):
        t = super().__new__(cls, (rest, parts, materials))
        t.kind = kind
        return t


def _lone(force_n: float, intensity: float, dig_cnn: tuple[str, float] | None, rest_cnn: tuple[str, float] | None,
          table: dict[str, dict], stated: dict[str, float]) -> tuple[str, str] | None:
    """(the dig's material, its segment's undug ground's) where each is SURE_LIKELIHOOD_RATIO sure of its own and
    they differ (_against_rest): the dig by the segment's intensity, its index (N) and the CNN on its ground. None
    otherwise (either unread, unsure, both one material, a class no material has, or the index against them)."""
    if dig_cnn is None or dig_cnn[0] not in {f.get("cnn_class") for f in table.values()} \
            or not math.isfinite(intensity) or len(table) < 2:
        return None
    names, sure = _dig_materials(intensity, np.array([force_n]), [dig_cnn], table)
    return _against_rest(names[0], force_n, intensity, rest_cnn, table, stated) if sure[0] else None


def _dig_materials(intensity: float, forces: np.ndarray, cnn: list[tuple[str, float]],
                   table: dict[str, dict]) -> tuple[np.ndarray, np.ndarray]:
    """(each dig's likeliest material, whether it is SURE_LIKELIHOOD_RATIO likelier than the next): by its segment's
    intensity, its index (N) and the CNN's (class, confidence) on its ground ("" where unread); every dig is sure
    in a table of one material."""
    ll = segment_log_likelihood({"intensity_mean": np.full(len(forces), intensity),
                                 "force_index_n": np.asarray(forces, float),
                                 "cnn_name": np.array([c[0] or "" for c in cnn], dtype=object),
                                 "cnn_confidence": np.array([c[1] for c in cnn], float)},
                                table, ("intensity", "force", "cnn"))
    top = np.sort(ll, axis=1)
    sure = top[:, -1] - top[:, -2] >= math.log(SURE_LIKELIHOOD_RATIO) if ll.shape[1] > 1 else \
        np.ones(len(forces), bool)
    return np.array([list(table)[m] for m in np.argmax(ll, axis=1)], dtype=object), sure


def _against_rest(material: str, force_n: float, intensity: float, rest_cnn: tuple[str, float] | None,
                  table: dict[str, dict], stated: dict[str, float]) -> tuple[str, str] | None:
    """(material, the undug ground's) where a segment's digs are sure of `material` and its undug ground, by the
    segment's intensity and the CNN on it (rest_cnn), SURE_LIKELIHOOD_RATIO sure of another, and the digs' index
    (N; a group's median) lies on material's side of the other's table index, SPLIT_GAP_SHARE of their gap at
    least (the CNN reading 0.9 outweighs any index between the mixture and natural ground 2: a CNN reading against
    the index splits nothing). None otherwise."""
    if rest_cnn is None or rest_cnn[0] not in {f.get("cnn_class") for f in table.values()}:
        return None
    ll = segment_log_likelihood({"intensity_mean": np.array([intensity]),
                                 "cnn_name": np.array([rest_cnn[0]], dtype=object),
                                 "cnn_confidence": np.array([rest_cnn[1]], float)}, table, ("intensity", "cnn"))[0]
    top = np.sort(ll)
    if len(top) < 2 or top[-1] - top[-2] < math.log(SURE_LIKELIHOOD_RATIO):
        return None
    b = list(table)[int(np.argmax(ll))]
    if b == material or material not in stated or b not in stated:
        return None
    gap = stated[material] - stated[b]
    return (material, b) if (force_n - stated[b]) * gap >= SPLIT_GAP_SHARE * gap ** 2 > 0 else None


def _unlike(da: np.ndarray, db: np.ndarray, geometry: dict[float, tuple[float, float, bool]] | None) -> bool:
    """Whether every dig of da and every dig of db (indices, N) differ in depth by over PAIR_DEPTH_SHARE or in
    reach by over PAIR_REACH_M (geometry: a dig's index -> its depth m, reach m, fresh ground), all known: one
    material's index moves by hundreds of N with the depth and the reach (held-out a3: natural ground 2 at 1.43 m
    reach read 1993 N, the mixture at 2.0 m 2166 N, against their table order), so between such digs the
    indices' order tells little of their materials."""
    if not geometry:
        return False
    for a in da:
        for b in db:
            ga, gb = geometry.get(float(a)), geometry.get(float(b))
            if ga is None or gb is None or not np.all(np.isfinite([ga[0], ga[1], gb[0], gb[1]])) or \
                    min(ga[0], gb[0]) <= 0:
                return False
            if abs(ga[0] / gb[0] - 1) <= PAIR_DEPTH_SHARE and abs(ga[1] - gb[1]) <= PAIR_REACH_M:
                return False
    return True


def _paired(digs: np.ndarray, intensity: float, table: dict[str, dict], stated: dict[str, float],
            geometry: dict[float, tuple[float, float, bool]]) -> dict[str, np.ndarray]:
    """{material: the dig index (N) it takes} for the pair of digs split_by_force's PAIR rule finds (the widest
    apart), or {}: fresh ground, equal depth and reach, indices PAIR_RATIO apart, and the segment's intensity
    admitting exactly two materials that state an index."""
    ll = segment_log_likelihood({"intensity_mean": np.array([intensity])}, table, ("intensity",))[0]
    names = list(table)
    fits = [names[m] for m in np.flatnonzero(ll >= ll.max() - math.log(SURE_LIKELIHOOD_RATIO)) if names[m] in stated]
    if len(fits) != 2:
        return {}
    soft, hard = sorted(fits, key=lambda n: stated[n])
    best = None
    for i, a in enumerate(digs):
        for b in digs[i + 1:]:
            ga, gb = geometry.get(float(a)), geometry.get(float(b))
            if ga is None or gb is None or not (ga[2] and gb[2]) or min(a, b) <= 0:
                continue
            if abs(ga[0] / gb[0] - 1) > PAIR_DEPTH_SHARE or abs(ga[1] - gb[1]) > PAIR_REACH_M or min(ga[0], gb[0]) <= 0:
                continue
            r = max(a, b) / min(a, b)
            if r >= PAIR_RATIO and (best is None or r > best[0]):
                best = (r, min(a, b), max(a, b))
    return {} if best is None else {soft: np.array([best[1]]), hard: np.array([best[2]])}


def _relabel(lab: np.ndarray, split: list) -> tuple[np.ndarray, list]:
    """Labels renumbered densely (_dense) and the split list's labels with them."""
    new = _dense(lab)
    ok = lab >= 0
    to = dict(zip(*np.unique(np.stack([lab[ok], new[ok]]), axis=1).tolist()))
    return new, [Split(None if x[0] is None else to[x[0]], [to[q] for q in x[1]], list(x[2]), x.kind)
                 for x in split]


def _grow_within(lab: np.ndarray, free: np.ndarray) -> np.ndarray:
    """lab with each `free` cell given the label of the labelled cell nearest it through free cells (4-neighbour
    steps; ties to the larger label), where one reaches it."""
    out = lab.copy()
    todo = free & (out < 0)
    while todo.any():
        grown = ndimage.grey_dilation(out + 1, footprint=ndimage.generate_binary_structure(2, 1)) - 1
        take = todo & (grown >= 0)
        if not take.any():
            break
        out[take] = grown[take]
        todo &= ~take
    return out


def join_remainders(labels: np.ndarray, split: list[tuple[int | None, list[int], list[str]]],
                    features: dict[str, np.ndarray], table: dict[str, dict],
                    force: np.ndarray | None = None) -> tuple[np.ndarray, dict[int, int]]:
    """Labels with each split segment's undug rest joined to its dig groups, and new label -> the old label whose
    CNN reading it keeps. The rest joins whole the group whose material (split's) its own intensity and CNN
    (features, by label) make JOIN_LIKELIHOOD_RATIO times likelier than any other group's (it keeps the rest's
    reading where it has one: the ground around the digs; else the group's); where they do not, each of its
    cells joins the group nearest it within the segment (_grow_within; straight-line where the segment does not
    connect them), each group keeping its own reading. A dig in the rest (no group took it) goes whole to the
    group most of its cells went to: a dig is one index (force, (ny, nx) N), and one segment owns it."""
    lab = np.asarray(labels).copy()
    names = list(table)
    ll = segment_log_likelihood(features, table, ("intensity", "cnn")) if len(features["cells"]) else None
    has_cnn = [bool(n) for n in features.get("cnn_name", [""] * len(features["cells"]))]
    for rest, parts, materials in split:
        if rest is None:
            continue
        score = sorted(((ll[rest, names.index(m)], q) for q, m in zip(parts, materials) if m in names),
                       reverse=True) if ll is not None else []
        if len(score) >= 2 and score[0][0] - score[1][0] >= math.log(JOIN_LIKELIHOOD_RATIO):
            q = score[0][1]
            if has_cnn[rest]:
                lab[lab == q] = rest
            else:
                lab[lab == rest] = q
            continue
        r = lab == rest
        grown = _grow_within(np.where(np.isin(lab, parts), lab, -1), r)
        if (grown[r] < 0).any():
            _, (jj, ii) = ndimage.distance_transform_edt(grown < 0, return_indices=True)
            grown = np.where(grown < 0, grown[jj, ii], grown)
        lab[r] = grown[r]
        if force is not None:
            for v in np.unique(force[r & np.isfinite(force)]):
                c = r & (force == v)
                lab[c] = int(np.bincount(lab[c]).argmax())
    new = _dense(lab)
    keep = {}
    for o in np.unique(lab[lab >= 0]):
        keep[int(new[lab == o][0])] = int(o)
    return new, keep
