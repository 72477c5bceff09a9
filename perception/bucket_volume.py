"""The paper's indirect estimate (issue 8, item 3): a scan of the bucket registered to its CAD mesh, the
soil's surface in it, and the loose volume between that surface and the bucket's inner surface.

Frames: the bucket body frame of perception/bucket.py (opening on z = 0, cavity at z > 0, the opening faces
-z). `transform` maps the bucket frame into the scan's frame (p_scan = T p_bucket).

Registration uses the bucket, not the soil: point-to-plane ICP against points sampled on the mesh, with a
correspondence distance shrinking from the initial pose's uncertainty to a few noise widths, so that the
soil (farther from any wall than that) drops out of the fit, and a Tukey kernel down-weights what is left.
The soil's surface is then rasterised on a grid over the opening; cells where the scan sees bare bucket are
on the floor (no load), holes are filled by linear interpolation over a Delaunay triangulation of the
observed cells, and each column of the cavity (its floor and its near wall from ray casts of the mesh)
holds the soil between the floor and that surface, plus any heap above the opening.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MIN_POINTS = 200            # a scan with fewer finite points is not a bucket scan
MIN_BUCKET_POINTS = 150     # registered points on the mesh needed to trust the fit
MAX_RMSE_M = 0.008          # rejected above: the scan does not match the mesh
MIN_FITNESS = 0.6           # rejected below: much of what should be bucket is not
MIN_COVERAGE = 0.5          # below: the opening is partly out of view, no number
MODEL_POINTS = 40_000
HEAP_MAX_M = 0.25           # points farther above the opening than this are not soil in the bucket


@dataclass(frozen=True)
class BucketVolume:
    """Loose volume in the bucket (m^3, None when rejected) with its 1-sigma, opening coverage (0..1),
    registration fitness (0..1) and RMSE (m), the bucket -> scan transform (4x4) and a one-line note."""
    volume_m3: float | None
    sigma_m3: float | None
    coverage: float
    fitness: float
    rmse_m: float
    transform: np.ndarray
    accepted: bool
    note: str


def estimate_bucket_volume(scan: np.ndarray, bucket, init: np.ndarray | None = None, cell: float = 0.005,
                           noise_m: float = 0.003, max_offset_m: float = 0.05) -> BucketVolume:
    """Loose soil volume (m^3) in a scanned bucket: (N,3) points (m) in the scan frame, `init` the 4x4 guess of
    bucket -> scan (None: the scan is in the bucket frame), `noise_m` the depth noise (m)."""
    pts = _validate(scan)
    T0 = np.eye(4) if init is None else np.asarray(init, float)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError("bucket volume: init must be a finite 4x4 transform (bucket -> scan)")
    pb = (pts - T0[:3, 3]) @ T0[:3, :3]  # into the guessed bucket frame
    grid = _cavity_grid(bucket, cell)
    T_icp = _register(pb, bucket, grid, noise_m, max_offset_m)
    T = T0 @ np.linalg.inv(T_icp)
    p = pb @ T_icp[:3, :3].T + T_icp[:3, 3]  # in the registered bucket frame
    d = _distance_to_mesh(bucket, p)
    d_in = max(3.0 * noise_m, 0.006)
    on_mesh = d < d_in
    inside = grid.in_load_region(p)
    n_in = int(on_mesh.sum())
    rmse = float(np.sqrt(np.mean(d[on_mesh] ** 2))) if n_in else float("inf")
    should_be_bucket = ~inside | on_mesh
    fitness = n_in / max(int(should_be_bucket.sum()), 1)
    if n_in < MIN_BUCKET_POINTS or rmse > MAX_RMSE_M or fitness < MIN_FITNESS:
        return BucketVolume(None, None, 0.0, round(fitness, 6), round(rmse, 6), T, False,
                            f"registration rejected: {n_in} points on the bucket, fitness {fitness:.2f}, "
                            f"rmse {rmse * 1000:.1f} mm")
    vol, sigma, coverage = grid.volume(p, on_mesh, noise_m, rmse, n_in)
    if coverage < MIN_COVERAGE:
        return BucketVolume(None, None, round(coverage, 4), round(fitness, 6), round(rmse, 6), T, True,
                            f"the opening is partly out of view ({coverage:.0%} of it seen): no volume")
    return BucketVolume(vol, sigma, round(coverage, 4), round(fitness, 6), round(rmse, 6), T, True, "ok")


def _validate(scan) -> np.ndarray:
    a = np.asarray(scan, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"bucket volume: the scan must be an (N, 3) array of points (got shape {a.shape})")
    a = a[np.all(np.isfinite(a), axis=1)]
    if len(a) < MIN_POINTS:
        raise ValueError(f"bucket volume: the scan has {len(a)} finite points, at least {MIN_POINTS} are needed")
    return a


_CACHE: dict = {}


def _model(bucket):
    """Points on the CAD mesh with its face normals, and a ray-casting scene of it (cached per mesh)."""
    key = ("model", id(bucket.mesh))
    if key not in _CACHE:
        import open3d as o3d
        import trimesh
        pts, fi = trimesh.sample.sample_surface(bucket.mesh, MODEL_POINTS, seed=0)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, float)))
        pc.normals = o3d.utility.Vector3dVector(np.asarray(bucket.mesh.face_normals[fi], float))
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(np.asarray(bucket.mesh.vertices, np.float32), np.asarray(bucket.mesh.faces, np.uint32))
        _CACHE[key] = (pc, sc)
    return _CACHE[key]


def _distance_to_mesh(bucket, p: np.ndarray) -> np.ndarray:
    import open3d as o3d
    _, sc = _model(bucket)
    return sc.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy().astype(float)


def _register(pb: np.ndarray, bucket, grid, noise_m: float, max_offset_m: float) -> np.ndarray:
    """4x4 taking the scan (in the guessed bucket frame) onto the mesh; soil falls out as the distance shrinks."""
    import open3d as o3d
    target, _ = _model(bucket)
    src_all = np.asarray(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pb))
                         .voxel_down_sample(max(noise_m, 0.003)).points)
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-8, relative_rmse=1e-8, max_iteration=40)
    T = np.eye(4)
    floor = max(2.5 * noise_m, 0.005)
    dists = [max_offset_m, 0.6 * max_offset_m, 0.35 * max_offset_m, 0.2 * max_offset_m, floor * 1.6, floor]
    for dist in sorted(set(max(x, floor) for x in dists), reverse=True):
        # soil candidates out: points deeper than the pose's uncertainty inside the cavity or over the opening
        cur = src_all @ T[:3, :3].T + T[:3, 3]
        keep = ~grid.in_load_region(cur, erode=dist)
        if keep.sum() < MIN_BUCKET_POINTS:
            keep[:] = True
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_all[keep]))
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist / 2.0))
        T = np.asarray(reg.registration_icp(src, target, dist, T, est, crit).transformation)
    return np.round(T, 12)  # Open3D's parallel sums vary in the last bits: reruns stay bit-identical


@dataclass
class _Grid:
    """Columns of the cavity along bucket z on a cell grid: floor `hi`, near wall or opening `lo`, m."""
    xs: np.ndarray
    ys: np.ndarray
    hi: np.ndarray          # (nx, ny) the floor's z; nan: no cavity in the column
    lo: np.ndarray          # (nx, ny) the near side's z: 0 where the column opens through the opening
    opening: np.ndarray     # (nx, ny) bool
    cell: float
    margin: float

    def index(self, p: np.ndarray):
        i = np.floor((p[:, 0] - self.xs[0]) / self.cell + 0.5).astype(int)
        j = np.floor((p[:, 1] - self.ys[0]) / self.cell + 0.5).astype(int)
        ok = (i >= 0) & (i < len(self.xs)) & (j >= 0) & (j < len(self.ys))
        return np.clip(i, 0, len(self.xs) - 1), np.clip(j, 0, len(self.ys) - 1), ok

    def in_load_region(self, p: np.ndarray, erode: float = 0.0) -> np.ndarray:
        """Points in the cavity or over the opening (farther than `erode` m inside from the walls and rims)."""
        i, j, ok = self.index(p)
        hi, lo, op = self.hi[i, j], self.lo[i, j], self.opening[i, j]
        with np.errstate(invalid="ignore"):
            r = ok & np.isfinite(hi) & (p[:, 2] <= hi - erode) & (
                (p[:, 2] >= lo + erode) | (op & (p[:, 2] >= -HEAP_MAX_M)))
        if erode > 0:
            erode = min(erode, 0.01)  # across the rims only a little: the heap next to them is soil too
            xo = self.xs[self.opening.any(axis=1)]
            r &= ((p[:, 0] > xo[0] + erode) & (p[:, 0] < xo[-1] - erode)
                  & (p[:, 1] > self.ys[0] + erode) & (p[:, 1] < self.ys[-1] - erode))
        return r

    def volume(self, p, on_mesh, noise_m, rmse, n_in):
        """Volume (m^3), its 1-sigma and the opening's observed fraction from registered points."""
        from scipy.interpolate import griddata
        i, j, ok = self.index(p)
        x0, x1 = self.xs[self.opening.any(axis=1)][[0, -1]]
        y0, y1 = self.ys[0], self.ys[-1]
        m = self.margin
        # the side plates, rims and near walls are seen edge-on here: their points say nothing of the soil
        use = (ok & self.opening[i, j] & (p[:, 0] > x0 + m) & (p[:, 0] < x1 - m) & (p[:, 1] > y0 + m)
               & (p[:, 1] < y1 - m) & self.in_load_region(p))
        i, j = i[use], j[use]
        # a bare-bucket point puts the surface on the floor; a soil point is the surface
        z = np.where(on_mesh[use], self.hi[i, j], np.minimum(p[use, 2], self.hi[i, j]))
        shape = self.hi.shape
        n = np.zeros(shape)
        s = np.zeros(shape)
        np.add.at(n, (i, j), 1.0)
        np.add.at(s, (i, j), z)
        X, Y = np.meshgrid(self.xs, self.ys, indexing="ij")
        target = self.opening & (X > x0 + m) & (X < x1 - m) & (Y > y0 + m) & (Y < y1 - m)
        seen = n > 0
        coverage = float((seen & target).sum() / max(int(target.sum()), 1))
        if not seen.any():
            return 0.0, 0.0, coverage
        zs = np.full(shape, np.nan)
        zs[seen] = s[seen] / n[seen]
        pts, val = np.column_stack([X[seen], Y[seen]]), zs[seen]
        need = np.isfinite(self.hi) & ~seen
        q = np.column_stack([X[need], Y[need]])
        if len(q) and len(pts) >= 3:
            lin = griddata(pts, val, q, method="linear")
            near = griddata(pts, val, q, method="nearest")
            zs[need] = np.where(np.isfinite(lin), lin, near)
        elif len(q):
            zs[need] = np.nanmean(val)
        col = np.isfinite(self.hi)
        base = np.where(self.opening, -np.inf, self.lo)  # an opening column also holds the heap above it
        thick = np.where(col, np.clip(self.hi - np.maximum(base, zs), 0.0, None), 0.0)
        a = self.cell ** 2
        vol = float(thick.sum() * a)
        loaded = thick > 0
        # 1 sigma: depth noise per observed cell (independent), a shared offset of the registered surface over
        # the loaded area, and the filled cells' surface taken as uncertain by a few noise widths (correlated)
        var_cells = float(((noise_m ** 2 / np.maximum(n, 1)) * (seen & loaded)).sum() * a * a)
        var_reg = (loaded.sum() * a * rmse / np.sqrt(max(n_in, 1))) ** 2
        var_fill = ((need & loaded).sum() * a * 2.0 * noise_m) ** 2
        return vol, float(np.sqrt(var_cells + var_reg + var_fill)), coverage


def _cavity_grid(bucket, cell: float) -> _Grid:
    key = ("grid", id(bucket.mesh), cell)
    if key in _CACHE:
        return _CACHE[key]
    import open3d as o3d
    _, sc = _model(bucket)
    lo_b, hi_b = bucket.mesh.bounds
    xs = np.arange(lo_b[0] + cell / 2, hi_b[0], cell)
    ys = np.arange(lo_b[1] + cell / 2, hi_b[1], cell)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    n = X.size
    top, bot = hi_b[2] + 1.0, lo_b[2] - 1.0
    rays_dn = np.column_stack([X.ravel(), Y.ravel(), np.full(n, top), np.zeros(n), np.zeros(n), -np.ones(n)])
    rays_up = np.column_stack([X.ravel(), Y.ravel(), np.full(n, bot), np.zeros(n), np.zeros(n), np.ones(n)])
    t_dn = sc.cast_rays(o3d.core.Tensor(rays_dn.astype(np.float32)))["t_hit"].numpy().astype(float)
    t_up = sc.cast_rays(o3d.core.Tensor(rays_up.astype(np.float32)))["t_hit"].numpy().astype(float)
    hi = np.where(np.isfinite(t_dn), top - t_dn, np.nan).reshape(X.shape)
    first = (bot + t_up).reshape(X.shape)
    z_open = float(np.mean(bucket.opening[:, 2]))
    # the mesh is a shell: a ray from outside the opening reaches the floor first, one behind a wall meets the wall
    opening = np.isfinite(hi) & (np.abs(first - hi) < 1e-5)
    lo = np.where(opening, z_open, first)
    g = _Grid(xs, ys, hi, lo, opening, cell, margin=max(1.6 * cell, 0.008))
    _CACHE[key] = g
    return g
