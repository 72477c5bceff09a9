"""Ground the camera did not see (paper §4): why each unseen cell is unseen, and the surface the bucket left.

A cell of a capture's height grid with no point is one of three things, told apart from the rays:
- out of view: its ground lies outside the camera's image or range;
- a shadow: the straight line from the camera to its ground meets something first (a pile, a trench wall,
  the machine);
- a dropout: the line of sight is clear, but stereo matching found nothing (poor texture).
Only small dropouts are interpolated; shadows and cells out of view stay unknown until something else tells
where the ground is. That something is the bucket: where it dug, its cutting edge and its lower outer
surface (the CAD mesh), posed along the recorded trajectory (LVDT strokes and swing through the kinematics),
sweep a surface, and the lowest of it per cell is where the bucket left the ground.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.ndimage import binary_dilation, label, uniform_filter1d

from perception.heightmap import Grid, HeightGrid, cell_index, fill_holes
from perception.kinematics import Linkage

# labels of a fused map's cells
SEEN, FILLED, REBUILT, CARRIED, UNKNOWN, PLANE = 0, 1, 2, 3, 4, 5
LABELS = {SEEN: "seen", FILLED: "filled", REBUILT: "rebuilt", CARRIED: "carried", UNKNOWN: "unknown",
          PLANE: "ground plane"}
# why an unseen cell is unseen (WALL_READING: its points were a trench wall's, see wall_readings; RIM_READING:
# a rim behind the far wall that read the wall's points, see rim_readings)
DROPOUT, SHADOW, OUT_OF_VIEW, WALL_READING, RIM_READING = 1, 2, 3, 4, 5
SMOOTH_SAMPLES = 5       # joint-state samples averaged (centred) before the kinematics: 50 ms at 100 Hz


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera in `world`: origin (3,) m, rotation world <- optical (3,3), intrinsics (3,3) px, image
    size px and the range beyond which it reports nothing, m."""
    origin: np.ndarray
    R: np.ndarray
    K: np.ndarray | None
    width: int | None
    height: int | None
    max_range: float = np.inf

    def pixels(self, points: np.ndarray, min_depth_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """((N,) u, (N,) v px, pixel centres at integers; (N,) bool: deeper than min_depth_m in front of the
        camera) of (N,3) world points (m). Needs the intrinsics."""
        c = (np.asarray(points, float) - self.origin) @ self.R  # optical frame
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.K[0, 0] * c[:, 0] / c[:, 2] + self.K[0, 2]
            v = self.K[1, 1] * c[:, 1] / c[:, 2] + self.K[1, 2]
        return u, v, c[:, 2] > min_depth_m

    def footprint_px(self, centres: np.ndarray, cell: float) -> np.ndarray:
        """(N,) area in px² of the horizontal square cells of side `cell` m centred at (N,3) world points, as
        the image sees them (their projected corners); +inf without intrinsics, 0 behind the camera."""
        c = np.asarray(centres, float)
        if self.K is None:
            return np.full(len(c), np.inf)
        h = cell / 2.0
        corners = [c + np.array([dx, dy, 0.0]) for dx, dy in ((-h, -h), (h, -h), (h, h), (-h, h))]
        uv = [self.pixels(k, 1e-6) for k in corners]
        u, v = np.stack([q[0] for q in uv]), np.stack([q[1] for q in uv])
        area = 0.5 * np.abs(sum(u[i] * v[(i + 1) % 4] - u[(i + 1) % 4] * v[i] for i in range(4)))
        front = np.logical_and.reduce([q[2] for q in uv])
        return np.where(front, np.nan_to_num(area), 0.0)

    def in_view(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: which (N,3) world points (m) fall inside the image and the range (all, without intrinsics)."""
        ok = np.linalg.norm(np.asarray(points, float) - self.origin, axis=1) <= self.max_range
        if self.K is None or self.width is None or self.height is None:
            return ok
        u, v, front = self.pixels(points)
        return ok & front & (u >= -0.5) & (u < self.width - 0.5) & (v >= -0.5) & (v < self.height - 0.5)


def surface_triangles(grid: Grid, height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (V,3) m, (F,3) through the cell centres of a height grid, only where all four corners of a
    quad are known (NaN elsewhere): the surface the camera measured."""
    X, Y = grid.centres()
    v = np.stack([X.ravel(), Y.ravel(), np.nan_to_num(height.ravel())], 1)
    k = np.isfinite(height)
    q = k[:-1, :-1] & k[:-1, 1:] & k[1:, :-1] & k[1:, 1:]
    idx = np.arange(height.size).reshape(height.shape)
    a, b, c, d = (idx[:-1, :-1][q], idx[:-1, 1:][q], idx[1:, 1:][q], idx[1:, :-1][q])
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def classify_unseen(seen: HeightGrid, roi: np.ndarray, cam: CameraModel, guess: np.ndarray,
                    blockers: list[tuple[np.ndarray, np.ndarray]] = (), tol_m: float | None = None) -> np.ndarray:
    """(ny, nx) int8 over the ROI's unseen cells: DROPOUT, SHADOW or OUT_OF_VIEW (0 elsewhere).

    guess: (ny, nx) m, where the ground is believed to be (the previous map, lowered where the bucket dug);
    cells without a guess are tested at their lowest measured neighbour's height (5 x 5 cells).
    blockers: extra (V,3), (F,3) triangles in world (the machine at the capture's pose). A line of sight is
    blocked when it meets the measured surface or a blocker more than tol_m (default two cells) before the
    guessed ground. At a step's far edge the test fails on the cells nearest it (their only measured neighbours
    read the top, or the sight line crosses the edge within tol_m): see dropouts_beside_shadows.
    """
    g = seen.grid
    unseen = roi & ~seen.known
    out = np.zeros(unseen.shape, np.int8)
    if not unseen.any():
        return out
    X, Y = g.centres()
    z = np.where(np.isfinite(guess), guess, np.nan)
    if not np.isfinite(z[unseen]).all():  # no belief: the lowest measured neighbour's height
        from scipy.ndimage import grey_erosion
        low = grey_erosion(np.where(seen.known, seen.mean, np.inf), size=(5, 5))
        fallback = float(np.nanmedian(seen.mean)) if seen.known.any() else 0.0
        z = np.where(np.isfinite(z), z, np.where(np.isfinite(low), low, fallback))
    target = np.stack([X[unseen], Y[unseen], z[unseen]], 1)
    view = cam.in_view(target)
    sc = _blocker_scene(seen, blockers)
    d = target - cam.origin
    r = np.linalg.norm(d, axis=1)
    rays = np.concatenate([np.broadcast_to(cam.origin, d.shape), d / r[:, None]], 1).astype(np.float32)
    t = sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    tol = 2.0 * g.cell if tol_m is None else tol_m
    blocked = t < r - tol
    cls = np.where(~view, OUT_OF_VIEW, np.where(blocked, SHADOW, DROPOUT)).astype(np.int8)
    out[unseen] = cls
    return out


def dropouts_beside_shadows(why: np.ndarray) -> np.ndarray:
    """(ny, nx) bool: the dropout holes (4-connected) that touch a shadow (4-neighbours), whole. Interpolated,
    such a hole takes the heights on its seen side only: at a raised layer's far edge, the top's."""
    drop = why == DROPOUT
    if not drop.any() or not (why == SHADOW).any():
        return np.zeros(why.shape, bool)
    lab, _ = label(drop)
    touching = np.unique(lab[binary_dilation(why == SHADOW) & drop])
    return np.isin(lab, touching[touching > 0])


def wall_readings(seen: HeightGrid, lowest_pass_top: np.ndarray,
                  max_layer_m: float | np.ndarray | None = None) -> np.ndarray:
    """(ny, nx) bool: the known cells measured more than max_layer_m (m, or (ny, nx) m per cell; default
    FALLBACK_MAX_M) above the highest point of the bucket's lowest pass over them (lowest_pass_top, m:
    swept_envelope's `highest`, +inf where the bucket cut only part of a cell, NaN where it never passed; or
    centre_pass_top's, the pass over the centre of a cell cut in part). The bucket cut such a cell's ground and
    no more than that layer fell back on it, so its points are not its floor but a wall's: seen from above at an
    angle, a trench's far wall spreads its points over the floor in front of it, which the near wall hides."""
    top = FALLBACK_MAX_M if max_layer_m is None else max_layer_m
    with np.errstate(invalid="ignore"):
        return seen.known & (seen.mean > lowest_pass_top + top)


SPIKE_M = 0.08          # m above the median of the ground around it (a pile's summit at the angle of repose,
                        # 35 deg, stands ~4 cm over the median of the cells within 0.1 m)
SPIKE_REACH_CELLS = 5   # cells: the median over a square 2 x this + 1 cells wide
SPIKE_MAX_CELLS = 25    # cells: a larger cluster is ground (a pile, a mound), not strays (0.01 m2 at 2 cm)
SPIKE_MIN_KNOWN = 9     # known cells: a square holding fewer (itself included) says nothing of the ground around
SPIKE_WIDEN = 4         # ... and its ground is then the nearest as many within this many times the reach
SPIKE_SLOPE = 0.8       # a pile's flank at the steepest angle of repose of the material table (39 deg)


def isolated_spikes(hg: HeightGrid, height_m: float = SPIKE_M, reach_cells: int = SPIKE_REACH_CELLS,
                    max_cells: int = SPIKE_MAX_CELLS) -> np.ndarray:
    """(ny, nx) bool: the known cells more than height_m (m) above the median of the known cells within
    reach_cells (where that square holds fewer than SPIKE_MIN_KNOWN, of the SPIKE_MIN_KNOWN known cells nearest
    it within SPIKE_WIDEN times that reach, and by SPIKE_SLOPE times their median distance more; where there are
    fewer, the small square's verdict), in 8-connected clusters of at most max_cells. On undisturbed ground these
    are no soil: the stray points of a silhouette (the machine's, past the self-filter's margin by the depth noise) stand up to
    35 cm over single cells, and the dropouts around them would be filled from them."""
    from scipy import ndimage
    known = hg.known
    high = np.zeros(known.shape, bool)
    if not known.any():
        return high
    # the median over the known cells alone: filling the unknown ones from their nearest would let a spike in
    # sparse ground raise its own median
    r = reach_cells
    pad = np.pad(np.where(known, hg.mean, np.nan), r, constant_values=np.nan)
    rows = np.flatnonzero(known.any(axis=1))
    for a in range(0, len(rows), 16):   # a band of rows at a time: (rows, nx, (2r+1)^2) floats
        j = rows[a:a + 16]
        win = np.lib.stride_tricks.sliding_window_view(pad[j[0]:j[-1] + 2 * r + 1], (2 * r + 1, 2 * r + 1))
        with warnings.catch_warnings():   # the windows of unknown cells may hold no known one
            warnings.simplefilter("ignore", RuntimeWarning)
            med = np.nanmedian(win[j - j[0]].reshape(len(j), known.shape[1], -1), axis=2)
        with np.errstate(invalid="ignore"):
            high[j] = known[j] & (hg.mean[j] - med > height_m)
    # a cell alone in a shadow (the machine's, a stray of its silhouette) is the median of its own square: it is
    # judged against the SPIKE_MIN_KNOWN known cells nearest it within SPIKE_WIDEN times the reach, over which
    # real ground may stand higher the farther they lie (a pile's summit: SPIKE_SLOPE times their median distance)
    n_known = ndimage.uniform_filter(known.astype(float), 2 * r + 1, mode="constant") * (2 * r + 1) ** 2
    w = SPIKE_WIDEN * r
    for j, i in zip(*np.nonzero(known & (n_known < SPIKE_MIN_KNOWN - 0.5))):
        sj, si = slice(max(j - w, 0), j + w + 1), slice(max(i - w, 0), i + w + 1)
        ok = np.isfinite(hg.mean[sj, si])
        ok[j - sj.start, i - si.start] = False
        jj, ii = np.nonzero(ok)
        if len(jj) < SPIKE_MIN_KNOWN:
            continue   # nothing known near enough: the small square's verdict
        d = np.hypot(jj + sj.start - j, ii + si.start - i)
        near = np.argsort(d, kind="stable")[:SPIKE_MIN_KNOWN]
        ground = np.median(hg.mean[jj[near] + sj.start, ii[near] + si.start])
        high[j, i] = hg.mean[j, i] - ground > height_m + SPIKE_SLOPE * np.median(d[near]) * hg.grid.cell
    lab, n = ndimage.label(high, structure=np.ones((3, 3), bool))
    if not n:
        return high
    return high & (np.bincount(lab.ravel())[lab] <= max_cells)


def centre_pass_top(highest: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(ny, nx) m: swept_envelope's `highest`, and where the bucket cut only part of a cell (+inf there) but
    passed over its centre, its lowest pass there (`centre`, m): a cell is the ground at its centre, so a
    reading far above that pass is a wall's (wall_readings), as in a cell cut whole."""
    return np.where(np.isinf(highest) & np.isfinite(centre), centre, highest)


BESIDE_MIN_SLOPE = 0.25   # cells per cell: a flatter distance to the cut (a cell between two cuts) has no way away


def beside_cut_heights(seen: HeightGrid, points: np.ndarray, passed: np.ndarray) -> HeightGrid:
    """A copy of `seen` (its (N,3) world points m, in the columns they were counted in) where each known cell
    beside the `passed` cells ((ny, nx) bool: the bucket passed over their centres) but not one of them reads the
    mean z (m), count and variance of its points in the half of its square away from them; cells with no point
    there, or between two cuts (no one way away), keep theirs.

    A cell is the ground at its centre. The surface runs from a cut cell's centre to its neighbour's, so the near
    half of the neighbour's square holds the trench wall and its points read the rim low; the far half is the
    ground around the centre. (Its cut side: wall_readings against the pass over the centre.)"""
    from scipy import ndimage
    out = HeightGrid(seen.grid, seen.mean.copy(), seen.count.copy(), seen.var.copy(), seen.min, seen.max,
                     seen.filled)
    passed = np.asarray(passed, bool)
    beside = seen.known & ~passed & ndimage.binary_dilation(passed, structure=np.ones((3, 3), bool))
    p = np.asarray(points, float)
    if not beside.any() or not len(p):
        return out
    g = seen.grid
    # away from the cut: up the (smoothed) distance to the passed cells, in cells per cell (~1 beside one cut)
    dy, dx = np.gradient(ndimage.gaussian_filter(ndimage.distance_transform_edt(~passed), 1.0))
    beside &= np.hypot(dx, dy) >= BESIDE_MIN_SLOPE
    j, i, inside = cell_index(g, p)
    sel = np.flatnonzero(inside & np.isfinite(p[:, :3]).all(axis=1))
    sel = sel[beside[j[sel], i[sel]]]
    jj, ii = j[sel], i[sel]
    away = ((p[sel, 0] - (g.x0 + ii * g.cell)) * dx[jj, ii] + (p[sel, 1] - (g.y0 + jj * g.cell)) * dy[jj, ii]) >= 0
    flat = (jj * g.nx + ii)[away]
    z = p[sel[away], 2]
    n = np.bincount(flat, minlength=g.nx * g.ny)
    mean = np.bincount(flat, z, minlength=g.nx * g.ny) / np.maximum(n, 1)
    dz = z - mean[flat]
    var = np.bincount(flat, dz * dz, minlength=g.nx * g.ny) / np.maximum(n, 1)
    use = beside & (n.reshape(g.ny, g.nx) > 0)
    out.mean[use], out.count[use], out.var[use] = (a.reshape(g.ny, g.nx)[use] for a in (mean, n, var))
    return out


WALL_MARGIN_M = 0.03      # m over the thickest layer a dig's spill can leave: the cell means' and the path's noise
WALL_LAYER_PEAK = 3.0     # the spill's layer at its thickest against its mean over the cut (room for the station
                          # rule, which heaps it where the bucket was full)
FAR_WALL_BAND_M = 0.1     # m in front of a cut's far wall (seen from the camera) where its points land


def wall_layer_m(spill_m3: float, cut_area_m2: float) -> float:
    """The most soil (m) a dig's cut cells can hold over the bucket's lowest pass: its spill's layer at its
    thickest (WALL_LAYER_PEAK times its mean over the cut) and the noise margin, at most layer_cap_m."""
    mean = spill_m3 / cut_area_m2 if cut_area_m2 > 0 else 0.0
    return min(layer_cap_m(spill_m3, cut_area_m2), WALL_MARGIN_M + WALL_LAYER_PEAK * mean)


SPILL_HEAP = 1.5   # a spill's thickest layer against its mean over the cut, where that mean alone nears FALLBACK_MAX_M


def layer_cap_m(spill_m3: float, cut_area_m2: float) -> float:
    """The thickest layer (m) of fallen soil a cut cell may hold over the bucket's lowest pass: FALLBACK_MAX_M, or
    SPILL_HEAP times the spill's mean layer over the cut (spill_m3 loose over cut_area_m2) where that is more.

    Why: the spill must fit on the cut. A 0.24 m deep dig in soil overflowed by 25 L onto 0.26 m² of cut, 97 mm
    on average and 125 mm over the cells a side camera did not see; held to 0.1 m, the hidden cells took 62 mm,
    the seen ones over 0.1 m were judged walls, and the dig read +8 L (target 2 L)."""
    mean = spill_m3 / cut_area_m2 if cut_area_m2 > 0 else 0.0
    return max(FALLBACK_MAX_M, SPILL_HEAP * mean)


def beyond_spill_layers(layer: np.ndarray | float, cut: np.ndarray, reach_cells: int) -> np.ndarray:
    """(ny, nx) m: `layer` (the most soil a cell may hold over the top wall_readings checks it against) on the
    dig's `cut` cells (ny, nx bool) and within reach_cells of them (a square reach: 8-connected steps),
    WALL_MARGIN_M farther off.

    Why: a cell of an earlier trench is checked against what the last map knew of it, and only this dig's spill,
    which falls beside its own cut, can raise it. A low camera across an older trench reads its far wall's top
    in the cells in front of it, 5-10 cm over a floor that its near wall hides: within FALLBACK_MAX_M."""
    from scipy import ndimage
    cut = np.asarray(cut, bool)
    near = ndimage.binary_dilation(cut, np.ones((3, 3), bool), iterations=reach_cells) if reach_cells > 0 else cut
    return np.where(near, layer, WALL_MARGIN_M)


def before_far_wall(grid: Grid, cut: np.ndarray, camera_xy: np.ndarray, band_m: float) -> np.ndarray:
    """(ny, nx) bool: the cells from which, looking away from the camera (x, y m), the `cut` (ny, nx bool) ends
    within band_m: the floor in front of the wall that faces the camera, where its points fall."""
    out = np.zeros(cut.size, bool)
    for j, i, inside in _steps_along_view(grid, camera_xy, band_m, away=True):
        out |= inside & ~cut[j, i]
    return out.reshape(cut.shape)


def _steps_along_view(grid: Grid, camera_xy: np.ndarray, band_m: float, away: bool):
    """For each step of one cell out to band_m (m) from every cell centre, away from the camera (x, y m) or
    toward it: (j, i, inside), the cells reached (perception.heightmap.cell_index, flattened grid order)."""
    X, Y = grid.centres()
    xy = np.stack([X.ravel(), Y.ravel()], 1)
    d = (xy - np.asarray(camera_xy, float)[:2]) * (1.0 if away else -1.0)
    d /= np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
    for s in np.arange(grid.cell, band_m + 1e-9, grid.cell):
        yield cell_index(grid, xy + s * d)


RIM_DROP_M = 0.05   # m under the last measurement: a rim cell behind a far wall reading this low holds the wall's points
RIM_MAX_SHARE = 0.8  # ... but a drop of this share of the wall in front or more is the cut itself, reaching past
# the bucket's path as the kinematics place it (its floor: ~100 %); the wall's points read most rims 20-45 % of the
# wall low, some to 80 % (0.6 gave back a third of the gain on occlusion_sideview.yaml)


def far_wall_floor(grid: Grid, floor: np.ndarray, camera_xy: np.ndarray, band_m: float) -> np.ndarray:
    """(ny, nx) m: for each cell the bucket never passed over (floor NaN), the floor (floor, (ny, nx) m: its
    lowest pass, NaN where none) of the nearest passed cell within band_m toward the camera (x, y m): the foot of
    the wall that faces the camera, seen from the rim behind it; NaN elsewhere."""
    f = np.asarray(floor, float)
    out = np.full(f.size, np.nan)
    for j, i, inside in _steps_along_view(grid, camera_xy, band_m, away=False):
        hit = inside & np.isnan(out) & np.isfinite(f[j, i])
        out[hit] = f[j, i][hit]
    out[np.isfinite(f.ravel())] = np.nan
    return out.reshape(f.shape)


def rim_readings(seen: HeightGrid, last: np.ndarray, floor: np.ndarray, camera_xy: np.ndarray,
                 band_m: float = FAR_WALL_BAND_M, drop_m: float = RIM_DROP_M,
                 max_share: float = RIM_MAX_SHARE) -> np.ndarray:
    """(ny, nx) bool: the known cells behind a trench's far wall (far_wall_floor of the bucket's lowest pass so
    far, `floor`, (ny, nx) m, NaN where it never passed) measured more than drop_m (m) under their last
    measurement (last, (ny, nx) m), by less than max_share of the wall in front (last - its floor). No bucket
    went down there, so the ground did not either (assumed: a rim that truly slumps into the trench by as much
    is taken for the wall's points, and kept); but the wall that faces the camera, seen at an angle, throws
    its points past its top along their rays (the range noise: it images the wall densely, the rim behind it
    sparsely), and they read the rim low: 65-135 mm, 2-8 cm behind a wall 0.3 m high (held-out side views of
    trenches dug three times in place). Such a cell is unknown, so carried, as a wall reading in the cut is."""
    front = far_wall_floor(seen.grid, floor, camera_xy, band_m)
    with np.errstate(invalid="ignore"):
        drop = last - seen.mean
        return seen.known & np.isfinite(front) & (drop > drop_m) & (drop < max_share * (last - front))


def without_cells(hg: HeightGrid, cells: np.ndarray) -> HeightGrid:
    """A copy of the grid with `cells` (ny, nx bool) unknown."""
    def blank(a, fill):
        if a is None:
            return None
        a = a.copy()
        a[cells] = fill
        return a
    return HeightGrid(hg.grid, blank(hg.mean, np.nan), blank(hg.count, 0), blank(hg.var, np.nan),
                      blank(hg.min, np.nan), blank(hg.max, np.nan), blank(hg.filled, False))


def coarse_surface(points: np.ndarray, cell: float, centre: np.ndarray, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangles (V,3), (F,3) m through the mean heights of (N,3) world points on a `cell` m grid, within
    reach_m of centre (x, y): the terrain around the work (piles, walls) that can block a line of sight."""
    p = np.asarray(points, float)
    p = p[np.isfinite(p).all(axis=1) & (np.abs(p[:, :2] - np.asarray(centre)[:2]) <= reach_m).all(axis=1)]
    if len(p) < 3:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    g = Grid.covering(p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max(), cell)
    from perception.heightmap import rasterize_heights
    return surface_triangles(g, rasterize_heights(p, g).mean)


def behind_patch(grid: Grid, cells: np.ndarray, patch: np.ndarray, eye_xy: np.ndarray, reach_m: float,
                 towards: bool = True) -> np.ndarray:
    """(ny, nx) bool: the `cells` beyond the `patch` (both (ny, nx) bool) as seen from eye_xy (x, y m): a walk
    of at most reach_m from the cell towards it enters the patch (towards=False: away from it, the cells in
    front of the patch). The ground going on behind what hid the patch, and not the hider's own edge: a camera
    diagonal to a raised segment's step has the step's top farther away than the shadow behind it too (by
    distance alone that top tilted the plane of the base ground behind it up to the step: +80 mm over 332
    cells, 80 of which the bucket then passed over)."""
    j, i = np.nonzero(cells)
    out = np.zeros(cells.shape, bool)
    if not len(j):
        return out
    X, Y = grid.centres()
    xy = np.stack([X[j, i], Y[j, i]], 1)
    d = np.asarray(eye_xy, float)[:2] - xy
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    u = (d if towards else -d) / np.maximum(dist, 1e-9)
    hit = np.zeros(len(j), bool)
    for t in np.arange(0.5 * grid.cell, reach_m + grid.cell, 0.5 * grid.cell):
        jj, ii, inside = cell_index(grid, xy + u * (np.minimum(t, dist) if towards else t))
        hit |= inside & patch[jj, ii]
    out[j[hit], i[hit]] = True
    return out


PLANE_RING_M = 0.3        # m of known ground around an unseen patch that its plane is fitted to
PLANE_REJECT_MAD = 2.5    # cells farther than this many MADs from the plane are not ground (a pile, a wall)
ONE_SURFACE_M = 0.015     # m: a ring whose robust fit's kept residuals spread less is one surface, no step in it
# (the ground's relief and the stereo noise: a few mm; a 0.2 m layer's step in a ring: several cm) ...
ONE_SURFACE_NOISE = 3.0   # ... or less than this many times the ring's own cell-to-cell noise (a noisy capture's
# ring is no step: one frame at 0.2 px of disparity noise reads 21 mm rms per cell)
ONE_SURFACE_KEPT = 0.75  # ... and whose fit kept at least this share of its cells
NARROW_RING_CELLS = 30    # a narrower ring is fitted only with this many cells (a plane through 12 extrapolates)
FAR_FLOOR_PCT = 10.0  # the far side's plane is no ground where it lies, over the patch, ONE_SURFACE_M under this
# percentile of both the whole ring and its own cells (their low levels: a step's foot stays below a ring of its top)
ENCLOSING_SECTORS = 11    # of 12 sectors of 30 deg round a patch's centroid holding ring cells: the ring encloses it


def _surface_terms(X: np.ndarray, Y: np.ndarray, quadratic: bool) -> np.ndarray:
    cols = [np.ones(len(X)), X, Y]
    if quadratic:
        cols += [X * X, X * Y, Y * Y]
    return np.stack(cols, 1)


@dataclass
class _Surface:
    """A robust plane or quadric, in coordinates centred on its cells (no slope invented from absolute ones)."""
    coef: np.ndarray
    centre: tuple[float, float]
    quadratic: bool
    residuals: np.ndarray   # of the cells kept, m
    one: bool               # one surface: its residuals spread within ONE_SURFACE_M or the ring's noise

    def at(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        return _surface_terms(X - self.centre[0], Y - self.centre[1], self.quadratic) @ self.coef


def cell_noise(z: np.ndarray, cells: np.ndarray) -> float:
    """Robust cell-to-cell noise (m) of the heights z (ny, nx) m over the `cells`: 1.4826 MAD of the height
    differences between 4-neighbours both in `cells`, each direction's about its own median (a slope's steady
    difference is no noise), over sqrt 2. A step in them moves only the pairs across it: the median stays the
    noise. 0 with no such pair."""
    parts = []
    for d in ((z[:, 1:] - z[:, :-1])[cells[:, 1:] & cells[:, :-1]], (z[1:] - z[:-1])[cells[1:] & cells[:-1]]):
        d = d[np.isfinite(d)]
        if len(d):
            parts.append(d - np.median(d))
    if not parts:
        return 0.0
    return float(1.4826 * np.median(np.abs(np.concatenate(parts))) / np.sqrt(2.0))


def _robust_surface(X: np.ndarray, Y: np.ndarray, z: np.ndarray, quadratic: bool = False,
                    noise_m: float = 0.0) -> _Surface | None:
    """The plane (or quadric) through (x, y, z) m, refitted without the cells beyond PLANE_REJECT_MAD; None where
    too few cells are left (3 for a plane, 12 for a quadric) or a quadric's cells do not span one. A plane whose
    cells lie on a line is their median height (no slope across the line can be told)."""
    cols = 6 if quadratic else 3
    least = 2 * cols if quadratic else 3
    if len(z) < least:
        return None
    cx, cy = float(np.mean(X)), float(np.mean(Y))
    A = _surface_terms(X - cx, Y - cy, quadratic)
    use = np.ones(len(z), bool)
    for _ in range(3):
        c, _, rank, _ = np.linalg.lstsq(A[use], z[use], rcond=None)
        if rank < cols:
            if quadratic:
                return None
            c = np.array([float(np.median(z[use])), 0.0, 0.0])
        r = z - A @ c
        mad = float(np.median(np.abs(r[use] - np.median(r[use])))) + 1e-6
        use = np.abs(r) <= PLANE_REJECT_MAD * 1.4826 * mad
        if use.sum() < least:
            return None
    # a ring is one surface where its kept cells are and spread little: a fit that had to drop a large share of
    # them (a raised layer's rim round a patch, outnumbered by the base beyond it) found one of two levels
    one = bool(np.std(r[use]) <= max(ONE_SURFACE_M, ONE_SURFACE_NOISE * noise_m)) and use.mean() >= ONE_SURFACE_KEPT
    return _Surface(c, (cx, cy), quadratic, r[use], one)


def _encloses(X: np.ndarray, Y: np.ndarray, ring: np.ndarray, patch: np.ndarray) -> bool:
    """Whether the ring's cells lie all round the patch (ENCLOSING_SECTORS of 12 around its centroid): a quadric
    interpolates there, and beyond a one-sided ring it extrapolates without bound."""
    cx, cy = float(X[patch].mean()), float(Y[patch].mean())
    ang = np.arctan2(Y[ring] - cy, X[ring] - cx)
    return len(np.unique(np.floor((ang + np.pi) / (np.pi / 6)).astype(int) % 12)) >= ENCLOSING_SECTORS


def plane_fill(hg: HeightGrid, mask: np.ndarray, known: np.ndarray, ring_m: float = PLANE_RING_M,
               far_from: np.ndarray | None = None, hides=None) -> np.ndarray:
    """(ny, nx) bool: the cells of `mask` given a height, each connected patch from a robust plane through the
    `known` cells within ring_m of it (fitted, then refitted without the cells beyond PLANE_REJECT_MAD: the
    visible face of the pile that hid it is not the ground under it). Where that ring is not one surface (a
    step in it beyond ONE_SURFACE_M and the ring's own noise), the widest of 2/3 and 1/3 of it that is, with
    NARROW_RING_CELLS cells or more; else the narrowest such, else the whole ring: the ground nearest the patch
    (a strip between two raised layers 0.25 m apart: the 0.3 m ring's plane through both levels read 61 mm low).

    With far_from (x, y of the camera, m), the ring behind the patch along the sight lines (behind_patch)
    where it has 10 cells or more (else, at the whole width only, the ring's half farther from the camera): the
    near side is what hid the patch, the far side is the ground going on, unless its plane lies, over the patch,
    ONE_SURFACE_M under both the whole ring's and its own cells' low level (FAR_FLOOR_PCT): a far side rising
    away, extrapolated. With hides too (hides(cells (ny, nx)
    bool, z (K,) m) -> (K,) bool: the terrain lies across the sight line to each cell at that height), that
    holds only for a patch the terrain hides, over half of its cells, at the far side's plane. One it does not
    (the machine stood over it, a stereo dropout) lies at the level of the ground in front of it:
    - a ring that encloses it (_encloses) and is one surface to a robust quadric takes that quadric, which
      interpolates curved ground (a camera over the parked arm, ground rising towards it: the far side's plane,
      extrapolated, read 9.6 mm low over 408 cells; a plane through a 0.3 m ring round a crest stands under it
      by the curvature times the ring's squared reach);
    - else a ring that is one surface to a plane takes that plane;
    - else (a step in it) the plane of the ring in front of the patch (a step behind it rises beyond it; one
      falling away would have hidden it).
    Each patch works on its own box of the grid. Writes mean, var (the fit's residual variance), count 1 and
    filled into hg."""
    from scipy.ndimage import binary_dilation, find_objects
    lab, n = label(mask)
    known = np.asarray(known, bool) & np.isfinite(hg.mean)
    done = np.zeros(mask.shape, bool)
    if hg.filled is None:
        hg.filled = np.zeros(mask.shape, bool)
    g = hg.grid
    widths = [w for w in (ring_m, ring_m * 2 / 3, ring_m / 3) if w >= g.cell] or [g.cell]
    pad = max(int(round(widths[0] / g.cell)), 1) + 1
    for k, box in enumerate(find_objects(lab), start=1):
        if box is None:
            continue
        sj = slice(max(box[0].start - pad, 0), min(box[0].stop + pad, mask.shape[0]))
        si = slice(max(box[1].start - pad, 0), min(box[1].stop + pad, mask.shape[1]))
        sub = Grid(g.x0 + si.start * g.cell, g.y0 + sj.start * g.cell, g.cell, si.stop - si.start, sj.stop - sj.start)
        X, Y = sub.centres()
        patch, kn, z = lab[sj, si] == k, known[sj, si], hg.mean[sj, si]

        def surface(cells: np.ndarray, quadratic: bool = False, least: int = 10) -> _Surface | None:
            if cells.sum() < least:
                return None
            return _robust_surface(X[cells], Y[cells], z[cells], quadratic, cell_noise(z, cells))

        rings = [binary_dilation(patch, iterations=max(int(round(w / g.cell)), 1)) & kn & ~patch for w in widths]

        def nearest_surface(side=None) -> _Surface | None:
            last = None
            for n_w, (w, ring) in enumerate(zip(widths, rings)):
                fit = surface(ring if side is None else side(ring, w, n_w == 0),
                              least=10 if n_w == 0 else NARROW_RING_CELLS)
                if fit is not None:
                    if fit.one:
                        return fit
                    last = fit
            return last
        whole_ring = rings[0]
        fit = nearest_surface()
        if fit is None:
            continue
        if far_from is not None:
            def behind(cells: np.ndarray, w: float, widest: bool) -> np.ndarray:
                far = behind_patch(sub, cells, patch, far_from, w)
                if far.sum() < 10 and widest:
                    dist = np.hypot(X - far_from[0], Y - far_from[1])
                    far = cells & (dist > np.median(dist[patch]))
                return far
            fit_far = nearest_surface(behind)
            far_cells = behind(whole_ring, widths[0], True) if fit_far is not None else None
            if far_cells is not None and far_cells.any() and np.mean(fit_far.at(X[patch], Y[patch])) < min(
                    np.percentile(z[whole_ring], FAR_FLOOR_PCT), np.percentile(z[far_cells], FAR_FLOOR_PCT)) - \
                    ONE_SURFACE_M:
                # a far side that rises away (a pile's flank behind the patch), extrapolated, dives under all the
                # ground round it, its own cells too: the ground going on does not (occlusion_opposite: 82 mm
                # low on average over 38 cells). A step's foot behind a patch stays: its own cells are as low
                fit_far = None
            full = np.zeros(mask.shape, bool)
            full[sj, si] = patch
            if fit_far is not None and (hides is None or np.mean(hides(full, fit_far.at(X[patch], Y[patch]))) > 0.5):
                fit = fit_far
            elif hides is not None:   # not the terrain's shadow (or no far side to tell)
                quad = surface(whole_ring, True) if _encloses(X, Y, whole_ring, patch) else None
                plane = surface(whole_ring)
                if quad is not None and quad.one:
                    fit = quad
                elif plane is not None and plane.one:
                    fit = plane
                else:
                    front = nearest_surface(lambda cells, w, widest: behind_patch(sub, cells, patch, far_from, w,
                                                                                 towards=False))
                    fit = front or fit
        hg.mean[sj, si][patch] = fit.at(X[patch], Y[patch])
        hg.var[sj, si][patch] = float(np.var(fit.residuals))
        hg.count[sj, si][patch] = 1
        hg.filled[sj, si][patch] = True
        done[sj, si] |= patch
    return done


def _blocker_scene(seen: HeightGrid, blockers) -> o3d.t.geometry.RaycastingScene:
    sc = o3d.t.geometry.RaycastingScene()
    v, f = surface_triangles(seen.grid, seen.mean)
    for bv, bf in [(v, f), *blockers]:
        if len(bf):
            sc.add_triangles(o3d.core.Tensor(np.asarray(bv, np.float32)), o3d.core.Tensor(np.asarray(bf, np.uint32)))
    return sc


def _hidden_in(sc: o3d.t.geometry.RaycastingScene, cam: CameraModel, xy: np.ndarray, z: np.ndarray,
               tol: float) -> np.ndarray:
    target = np.column_stack([xy, z])
    d = target - cam.origin
    r = np.linalg.norm(d, axis=1)
    rays = np.concatenate([np.broadcast_to(cam.origin, d.shape), d / r[:, None]], 1).astype(np.float32)
    return sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() < r - tol


def terrain_hider(seen: HeightGrid, cam: CameraModel, blockers: list[tuple[np.ndarray, np.ndarray]] = (),
                  tol_m: float | None = None):
    """hides(cells (ny, nx) bool, z (K,) m) -> (K,) bool: terrain_hides over one ray-casting scene, built at the
    first call and kept (plane_fill asks once a patch)."""
    scene = []
    X, Y = seen.grid.centres()
    tol = 2.0 * seen.grid.cell if tol_m is None else tol_m

    def hides(cells: np.ndarray, z: np.ndarray) -> np.ndarray:
        if not scene:
            scene.append(_blocker_scene(seen, blockers))
        return _hidden_in(scene[0], cam, np.stack([X[cells], Y[cells]], 1), np.asarray(z, float), tol)
    return hides


def terrain_hides(seen: HeightGrid, cells: np.ndarray, cam: CameraModel, z: np.ndarray,
                  blockers: list[tuple[np.ndarray, np.ndarray]] = (), tol_m: float | None = None) -> np.ndarray:
    """(K,) bool: the surface of `seen` (and the blockers' triangles) lies across the camera's sight line to
    each of the `cells` (ny, nx bool, K of them) at height z (K,) m, more than tol_m (default 2 cells) before
    it: the terrain, not the machine, hides that ground."""
    return terrain_hider(seen, cam, blockers, tol_m)(cells, z)


def shadow_ceiling(seen: HeightGrid, cells: np.ndarray, cam: CameraModel, z_top: np.ndarray,
                   blockers: list[tuple[np.ndarray, np.ndarray]] = (), depth_m: float = 1.0,
                   tol_m: float | None = None, iters: int = 12) -> np.ndarray:
    """(K,) the highest ground (m) each of the `cells` (ny, nx bool, K of them) can have and still be hidden from
    the camera: the sight line over what hid it, found by bisection between z_top (K,) and depth_m below it
    (z_top where even that is hidden, or where nothing hides depth_m below it). A shadow's ground lies below it."""
    g = seen.grid
    X, Y = g.centres()
    sc = _blocker_scene(seen, blockers)
    tol = 2.0 * g.cell if tol_m is None else tol_m
    xy = np.stack([X[cells], Y[cells]], 1)
    hi = np.asarray(z_top, float).copy()
    lo = hi - depth_m

    def hidden(z):
        return _hidden_in(sc, cam, xy, z, tol)

    # z_top where even that is hidden, and where nothing hides even depth_m below it: such a cell went unseen
    # for another reason (a dropout), and no sight line bounds it
    free = hidden(hi) | ~hidden(lo)
    for _ in range(iters):  # invariant: lo hidden, hi visible (where neither is free)
        mid = 0.5 * (lo + hi)
        h = hidden(mid)
        lo, hi = np.where(h, mid, lo), np.where(h, hi, mid)
    return np.where(free, z_top, lo)


def fill_dropouts(seen: HeightGrid, why: np.ndarray, max_hole_cells: int,
                  keep: np.ndarray | None = None) -> HeightGrid:
    """The grid with its dropouts interpolated where they form holes of at most max_hole_cells cells
    (4-connected); shadows, cells out of view and the `keep` cells (those the bucket just cut: its path tells
    their height better than the rims around them) stay unknown."""
    drop = (why == DROPOUT) if keep is None else (why == DROPOUT) & ~keep
    lab, n = label(drop)
    if n == 0:
        return fill_holes(seen, np.zeros_like(drop), edge_low=False)
    sizes = np.bincount(lab.ravel())
    small = drop & (sizes[lab] <= max_hole_cells)
    return fill_holes(seen, small, edge_low=False)


def smooth_joints(strokes: np.ndarray, swing: np.ndarray, samples: int = SMOOTH_SAMPLES) -> tuple[np.ndarray, np.ndarray]:
    """Centred moving averages of (N,3) strokes m and (N,) swing rad over `samples` samples: the LVDT noise
    would otherwise pull the lowest envelope below the true path."""
    if samples <= 1 or len(swing) < 2:
        return np.asarray(strokes, float), np.asarray(swing, float)
    return (uniform_filter1d(np.asarray(strokes, float), samples, axis=0, mode="nearest"),
            uniform_filter1d(np.asarray(swing, float), samples, mode="nearest"))


def swept_envelope(grid: Grid, vertices: np.ndarray, faces: np.ndarray, poses: np.ndarray,
                   edge: np.ndarray, sub_samples: int = 3, highest: bool = False):
    """(ny, nx) lowest height (m) that the bucket's surface reached over each cell, NaN where it never passed:
    the bucket mesh (V,3), (F,3) in its frame, at each of (K,4,4) poses (bucket -> world), and the swept
    surface of its cutting edge (2,3) (bucket frame) between consecutive poses, cast from below at
    sub_samples^2 points of each cell's footprint. highest: also the highest of those points' lowest heights
    (m; +inf where the bucket passed over only part of the cell): below it, the whole cell was cut; and the
    lowest height it reached over the cell's centre (m; NaN where it did not pass there)."""
    P = np.asarray(poses, float)
    if P.ndim != 3 or P.shape[1:] != (4, 4) or not len(P):
        raise ValueError(f"swept_envelope: poses must be (K, 4, 4), got {P.shape}")
    V = np.asarray(vertices, float)
    posed = np.einsum("kij,vj->kvi", P[:, :3, :3], V) + P[:, None, :3, 3]
    F = np.asarray(faces, np.int64)
    tri_v = [posed.reshape(-1, 3)]
    tri_f = [(F[None] + (np.arange(len(P)) * len(V))[:, None, None]).reshape(-1, 3)]
    if len(P) > 1:
        e = np.einsum("kij,vj->kvi", P[:, :3, :3], np.asarray(edge, float)) + P[:, None, :3, 3]  # (K,2,3)
        base = len(tri_v[0])
        tri_v.append(e.reshape(-1, 3))
        k = np.arange(len(P) - 1) * 2 + base
        # quad (edge k left, right) -> (edge k+1 left, right) as two triangles
        tri_f.append(np.concatenate([np.stack([k, k + 1, k + 3], 1), np.stack([k, k + 3, k + 2], 1)]))
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(np.concatenate(tri_v).astype(np.float32)),
                     o3d.core.Tensor(np.concatenate(tri_f).astype(np.uint32)))
    X, Y = grid.centres()
    z0 = float(np.concatenate(tri_v)[:, 2].min()) - 1.0
    # sub_samples x sub_samples rays over each cell's footprint (the lowest point the bucket reached anywhere
    # over it: a tilted plate is lower at one edge of the cell than at its centre), and with `highest` the ray
    # through its centre, which the pipeline takes by default (MonitorConfig.envelope_at_centre)
    off = (np.arange(sub_samples) + 0.5) / sub_samples - 0.5
    ox, oy = (a.ravel() * grid.cell for a in np.meshgrid(off, off))
    if highest:   # and the centre, last
        ox, oy = np.append(ox, 0.0), np.append(oy, 0.0)
    rays = np.zeros((X.size * len(ox), 6), np.float32)
    rays[:, 0] = (X.ravel()[:, None] + ox[None]).ravel()
    rays[:, 1] = (Y.ravel()[:, None] + oy[None]).ravel()
    rays[:, 2], rays[:, 5] = z0, 1.0
    t = sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(X.size, len(ox))
    centre = None
    if highest:
        centre = np.where(np.isfinite(t[:, -1]), z0 + t[:, -1], np.nan).reshape(X.shape)
        t = t[:, :-1]
    with np.errstate(invalid="ignore"):
        low = np.where(np.isfinite(t), t, np.nan)
        hit = np.isfinite(low).any(axis=1)
        z = np.full(X.size, np.nan)
        z[hit] = z0 + np.nanmin(low[hit], axis=1)
    if not highest:
        return z.reshape(X.shape)
    hi = np.full(X.size, np.nan)
    whole = np.isfinite(low).all(axis=1)
    hi[whole] = z0 + low[whole].max(axis=1)
    hi[hit & ~whole] = np.inf
    return z.reshape(X.shape), hi.reshape(X.shape), centre


def tip_height_sigma(lk: Linkage, strokes: np.ndarray, sigma_stroke_m: float, samples: int = SMOOTH_SAMPLES,
                     step_m: float = 1e-5) -> float:
    """1-sigma (m) of the bucket tip's height from the LVDT noise through the kinematics' Jacobian, averaged
    over `samples` smoothed samples, at the median of (N,3) strokes."""
    s = np.median(np.asarray(strokes, float), axis=0)
    base = lk.tip(lk.joint_angles(s[None]))[0, 1]
    J = np.array([(lk.tip(lk.joint_angles((s + step_m * np.eye(3)[i])[None]))[0, 1] - base) / step_m
                  for i in range(3)])
    return float(np.sqrt(np.sum((J * sigma_stroke_m) ** 2) / max(samples, 1)))


FALLBACK_MAX_M = 0.1   # m: a thicker layer over the bucket's lowest pass is a wall in the cell, not fallen soil


def cut_cells(prev: np.ndarray, envelope: np.ndarray, min_cut_m: float = 0.01) -> np.ndarray:
    """(ny, nx) bool: the cells the bucket's lowest pass (m) went more than min_cut_m below the previous map
    (m; both NaN where unknown)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(envelope) & np.isfinite(prev) & (envelope < prev - min_cut_m)


def overflow_m3(prev: np.ndarray, envelope: np.ndarray, cell_area: float, capacity_m3: float, swell: float,
                min_cut_m: float = 0.01, loose: np.ndarray | None = None) -> tuple[float, float]:
    """(loose m³ a full bucket spilled, m² of ground it cut): the volume the bucket's path swept out of the
    previous map ((ny, nx) m, both), the bank part loosened by `swell`, beyond its heaped capacity (0 when it
    fits). loose: (ny, nx) m of loose soil on top of the previous map (an earlier spill), which does not swell
    again when it is dug."""
    swept = swept_loose_m3(prev, envelope, cell_area, swell, min_cut_m, loose)
    return max(float(swept.sum()) - capacity_m3, 0.0), float((swept > 0).sum() * cell_area)


def swept_loose_m3(prev: np.ndarray, envelope: np.ndarray, cell_area: float, swell: float,
                   min_cut_m: float = 0.01, loose: np.ndarray | None = None) -> np.ndarray:
    """(ny, nx) loose m³ the bucket's path took out of each cell of the previous map (both (ny, nx) m): the bank
    part loosened by `swell`, the `loose` soil on top of it (m, an earlier spill) as it lies; 0 where not cut."""
    cut = cut_cells(prev, envelope, min_cut_m)
    out = np.zeros(prev.shape)
    removed = (prev - envelope)[cut]
    on_top = np.zeros_like(removed) if loose is None else np.clip(np.nan_to_num(loose[cut]), 0.0, removed)
    out[cut] = ((removed - on_top) * (1.0 + swell) + on_top) * cell_area
    return out


def station_spills(swept: np.ndarray, stations: np.ndarray, capacity_m3: float) -> dict[int, float]:
    """Loose m³ spilled at each station of one dig's path (stations (ny, nx) int from path_stations, in the
    order the bucket passed them): the bucket fills from the path's start, and what each station adds once the
    heaped capacity is reached overflows there. swept: (ny, nx) loose m³ per cell (swept_loose_m3)."""
    ok = stations >= 0
    ids = np.unique(stations[ok])
    vol = np.array([float(swept[ok & (stations == b)].sum()) for b in ids])
    after = np.cumsum(vol)
    spilled = np.clip(after - capacity_m3, 0.0, None) - np.clip(after - vol - capacity_m3, 0.0, None)
    return {int(b): float(v) for b, v in zip(ids, spilled)}


def add_fallback(fused: HeightGrid, labels: np.ndarray, prev: np.ndarray, envelope: np.ndarray,
                 radius_cells: int, min_cut_m: float = 0.03, max_m: float = FALLBACK_MAX_M) -> np.ndarray:
    """Raise the rebuilt cells that the bucket cut by the layer of soil that fell back behind it (overflow
    spilled from a full bucket, a wall's slump), as the camera measures it over the bucket's lowest pass: per
    connected patch of rebuilt cells, the median over the seen cells within radius_cells that the bucket cut
    by at least min_cut_m (shallower ones are the trench's rim, whose cells hold the wall), at most max_m.
    Returns the (ny, nx) layer added, m (0 where none)."""
    from scipy.ndimage import binary_dilation
    base = np.fmin(prev, envelope)
    cut = cut_cells(prev, envelope)
    deep = cut & cut_cells(prev, envelope, min_cut_m) & (labels == SEEN)
    out = np.zeros(labels.shape)
    target = cut & (labels == REBUILT)
    if not deep.any() or not target.any():
        return out
    res = np.clip(fused.mean - base, 0.0, FALLBACK_MAX_M)
    lab, n = label(target)
    for k in range(1, n + 1):
        patch = lab == k
        near = binary_dilation(patch, iterations=radius_cells) & deep
        if near.sum() < 3:
            continue
        out[patch] = min(float(np.median(res[near])), max_m)
    m = out > 0
    fused.mean[m] = np.fmin(base[m] + out[m], prev[m])
    return out


def path_stations(grid: Grid, cells: np.ndarray, tip_xy: np.ndarray, bin_m: float) -> np.ndarray:
    """(ny, nx) int: for each of the `cells`, its bin_m-long station along the bucket's path (K,2) m: the
    cell's projection on the path's main axis (its principal direction, pointing from the path's start to its
    end), from the path's first point, in bins, clipped to the path's extent; -1 elsewhere and where fewer
    than two finite path points are given. Cells across a trench at one station were cut at the same moment
    of the fill; a projection, because the curl brings the tip back over the drag's last stations."""
    if not bin_m > 0:
        raise ValueError(f"path_stations: bin_m must be > 0 m, got {bin_m}")
    out = np.full(cells.shape, -1, np.int64)
    p = np.asarray(tip_xy, float).reshape(-1, 2)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) < 2 or not cells.any():
        return out
    c = p - p.mean(axis=0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]
    if np.dot(p[-1] - p[0], axis) < 0:
        axis = -axis
    along = p @ axis
    X, Y = grid.centres()
    s = np.clip(np.stack([X[cells], Y[cells]], 1) @ axis, along.min(), along.max()) - along.min()
    out[cells] = (s // bin_m).astype(np.int64)
    return out


EDGE_CELLS = 1   # cells: the rim of a cut whose measured cells read their wall


def station_fallback(fused: HeightGrid, labels: np.ndarray, prev: np.ndarray, envelope: np.ndarray,
                     stations: np.ndarray, spill_m3: float, ring_cells: int, min_cut_m: float = 0.03,
                     max_m: float = FALLBACK_MAX_M, min_samples: int = 3,
                     keep: np.ndarray | None = None, spilled_at: dict[int, float] | None = None) -> np.ndarray:
    """Raise the rebuilt cells that the bucket cut by the soil that fell back behind it, station by station
    along its path (`stations`, (ny, nx) int from path_stations, -1: none). A bucket spills once it is full,
    so the layer grows along the drag and is alike across it: where the camera saw (SEEN, not interpolated)
    at least min_samples cells of the same station cut by min_cut_m or more, their median layer over the
    lowest pass. The other hidden cells take what is left of the spill (loose m³, from the bank the path
    swept), spread evenly: the spill less the measured layers
    of the cells cut by min_cut_m or more (shallower ones are the trench's rim, whose cells hold the wall), the
    rise of the seen ground within ring_cells of the cut (signed sums: noise cancels), and the layers already
    given. A seen cell on the cut's edge (EDGE_CELLS from uncut ground) holds part of the wall beside it: it is
    no sample, and counts as holding its station's layer. The carried cells within ring_cells of the cut share
    the rest too, as much per cell as the even share: the camera did not see them, and the soil fell there (an
    older trench beside the cut; left off the map, as before, it read 13 mm low over occlusion_farend.yaml's
    first trench at its last dig).
    With spilled_at (station -> loose m³ the bucket spilled there: station_spills) the rest goes to the hidden
    stations in proportion to what each spilled, spread over its cells (a bucket fills before it spills: the
    path's first stations get none), else evenly. A seen station's layer is at most the spill spread over the
    cut (its cells read their walls too), every layer at most max_m; when the seen stations' layers together
    hold more than the spill less what was measured, they are scaled down to it. `keep` cells are never raised
    (the reference did not know them yet: settle_blind_cells redoes them; a rim's wall reading, rim_readings: the
    camera saw it and no layer). Returns the (ny, nx) layer added, m
    (0 where none)."""
    from scipy.ndimage import binary_dilation, binary_erosion
    cut = cut_cells(prev, envelope)
    out = np.zeros(labels.shape)
    target = cut & (labels == REBUILT) & (True if keep is None else ~keep)
    if not target.any() or spill_m3 <= 0:
        return out
    base = np.fmin(prev, envelope)
    area = fused.grid.cell ** 2
    cap = min(spill_m3 / (cut.sum() * area), max_m)
    measured = np.isin(labels, (SEEN, FILLED))
    deep = cut & measured & cut_cells(prev, envelope, min_cut_m)
    # a measured cell on the cut's edge holds part of the wall beside it (the envelope is the lowest point over
    # the cell): its reading is no layer; it is counted as holding its station's layer, as a hidden cell does
    edge = deep & ~binary_erosion(cut, iterations=EDGE_CELLS) if EDGE_CELLS else np.zeros_like(deep)
    samples = deep & ~edge & (labels == SEEN)
    res = np.clip(fused.mean - base, 0.0, max_m)
    unresolved = target & (stations < 0)
    edge_unres = edge & (stations < 0)
    held = 0.0   # m³ the edge cells hold at their resolved stations
    for b in np.unique(stations[(target | edge) & (stations >= 0)]):
        cells = target & (stations == b)
        near = samples & (stations == b)
        if near.sum() >= min_samples:
            layer = min(float(np.median(res[near])), cap)
            out[cells] = layer
            held += layer * float((edge & (stations == b)).sum()) * area
        else:
            unresolved |= cells
            edge_unres |= edge & (stations == b)
    grown = binary_dilation(cut, iterations=ring_cells) & ~cut & np.isfinite(prev)
    on_cut = float((fused.mean - base)[deep & ~edge].sum() * area)
    on_ring = float((fused.mean - prev)[grown & measured].sum() * area)
    given = held + float(out[target].sum() * area)
    rest = spill_m3 - on_cut - on_ring - given
    if rest < 0 and given > 0:
        # the seen stations' layers, spread over their hidden cells, hold more soil than the bucket spilled
        # beyond what the camera measured: their seen cells read the trench's walls (a low side view of a trench
        # dug again in place); together they are scaled to the spill that is left
        out[target] *= max(spill_m3 - on_cut - on_ring, 0.0) / given
    spent = 0.0   # m³ of the rest given to the unresolved stations and the carried cells beside the cut
    if unresolved.any() and rest > 0:
        beside = grown & (labels == CARRIED) & (True if keep is None else ~keep)
        n_all = unresolved.sum() + edge_unres.sum() + beside.sum()
        ids = np.unique(stations[unresolved & (stations >= 0)])
        w = np.array([max(spilled_at.get(int(b), 0.0), 0.0) for b in ids]) if spilled_at is not None else None
        share = min(rest / (n_all * area), cap)
        if w is None or not w.sum() > 0:
            out[unresolved] = share
        else:
            # the station cells' part of the rest, in proportion to what the bucket spilled at each station
            part = rest * (n_all - beside.sum()) / n_all
            for b, wb in zip(ids, w / w.sum()):
                n_b = (unresolved & (stations == b)).sum() + (edge_unres & (stations == b)).sum()
                out[unresolved & (stations == b)] = min(part * wb / (n_b * area), max_m)
        out[beside] = share
        fused.mean[beside] = prev[beside] + share
        # the unresolved edge cells count as holding their station's layer (their own reading is no sample)
        edge_layer = np.where(edge_unres, 0.0, np.nan)
        for b in np.unique(stations[edge_unres & (stations >= 0)]):
            on_b = unresolved & (stations == b)
            edge_layer[edge_unres & (stations == b)] = float(out[on_b].max()) if on_b.any() else share
        edge_layer[edge_unres & (stations < 0)] = share
        spent = float(out[unresolved].sum() + out[beside].sum() + np.nansum(edge_layer)) * area
    resolved = target & ~unresolved
    if rest - spent > 0 and resolved.any() and layer_cap_m(spill_m3, float(cut.sum()) * area) > FALLBACK_MAX_M:
        # a spill too thick to fit on the cut at FALLBACK_MAX_M refills the trench: what is left of it lies on the
        # seen stations' hidden cells too. It heaps against the side walls that hid those cells from the camera,
        # and the seen middle holds less (a 0.24 m deep dig seen from the side: 66 mm seen, 125 mm hidden; with
        # its stations' medians alone the dig read +4.0 L, target 2 L). A thinner spill's rest is left off: it
        # lands beyond the ring, or is the error of the swept bank's estimate
        out[resolved] = np.minimum(out[resolved] + (rest - spent) / (float(resolved.sum()) * area), max_m)
    m = target & (out > 0)
    fused.mean[m] = np.fmin(base[m] + out[m], prev[m])
    return out


def settle_blind_cells(start: np.ndarray, maps: list[np.ndarray], blind: list[np.ndarray],
                       carried: list[np.ndarray], envelopes: list[np.ndarray | None],
                       layers: list[np.ndarray | None] | None = None) -> int:
    """Redo, in dig order, the cells each fused map took while its previous map did not know them (the
    reference's cells that only a later view or the ground plane filled): where the bucket passed unseen
    (blind) the lower of the now-known previous height and the bucket's envelope (alone, the envelope is only
    an upper bound: a bucket lowered through the air over the cell leaves it there); where the map carried
    the previous height (carried), that height plus the map's layer over it (`layers`, each (ny, nx) m or
    None: the spill station_fallback gave the carried cells beside a cut; else none). start: the completed
    reference; maps (each (ny, nx) m) are changed in place. Returns the cells changed."""
    if layers is not None and len(layers) != len(maps):
        raise ValueError(f"settle_blind_cells: {len(layers)} layers for {len(maps)} maps")
    prev, changed = start, 0
    for k, (m, b, c, env) in enumerate(zip(maps, blind, carried, envelopes)):
        b = b & np.isfinite(prev)
        if env is not None and b.any():
            new = np.fmin(prev[b], env[b])
            changed += int((new != m[b]).sum())
            m[b] = new
        lay = None if layers is None else layers[k]
        want = prev if lay is None else prev + np.nan_to_num(lay)
        c = c & np.isfinite(prev) & (m != want)
        changed += int(c.sum())
        m[c] = want[c]
        prev = m
    return changed


def fuse(seen: HeightGrid, prev: np.ndarray, envelope: np.ndarray | None, roi: np.ndarray,
         envelope_var: float = 0.0, prev_var: np.ndarray | None = None) -> tuple[HeightGrid, np.ndarray]:
    """The map after a dig, and its (ny, nx) labels: measured cells as the capture saw them (SEEN, or FILLED
    where a dropout was interpolated); unseen cells where the bucket passed at the lower of the previous map
    and the swept envelope (REBUILT); other unseen cells that the previous map knew keep it (CARRIED: the
    trajectory says nothing was dug there); the rest UNKNOWN. Without an envelope (no trajectory: the bucket
    may have dug anywhere) no cell is carried. Heights m, variances m² (of the cell's mean: count 1)."""
    known = seen.known
    filled = np.zeros_like(known) if seen.filled is None else seen.filled
    env = np.full(known.shape, np.nan) if envelope is None else envelope
    passed = ~known & np.isfinite(env)
    with np.errstate(invalid="ignore"):
        rebuilt_z = np.where(np.isfinite(prev), np.fmin(prev, env), env)
    carried = ~known & ~passed & np.isfinite(prev) & (envelope is not None)
    mean = seen.mean.copy()
    mean[passed] = rebuilt_z[passed]
    mean[carried] = prev[carried]
    var = seen.var.copy()
    count = seen.count.copy()
    pv = np.zeros(known.shape) if prev_var is None else np.nan_to_num(prev_var)
    var[passed] = envelope_var
    var[carried] = pv[carried]
    count[passed | carried] = 1
    labels = np.full(known.shape, UNKNOWN, np.int8)
    labels[known & ~filled] = SEEN
    labels[filled] = FILLED
    labels[passed] = REBUILT
    labels[carried] = CARRIED
    out = HeightGrid(seen.grid, mean, count, var, seen.min, seen.max, filled | passed | carried)
    return out, np.where(roi, labels, UNKNOWN).astype(np.int8)
