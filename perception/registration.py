"""Rigid registration of point clouds behind one interface: `register(source, target, method=...)`.

Methods (METHODS), each returning the 4x4 transform that maps source into target:
- icp_point_to_plane (the default): Open3D point-to-plane ICP, coarse to fine with a Tukey kernel;
- icp_point_to_point: Open3D point-to-point ICP over the same stages;
- gicp: generalized ICP (Segal 2009) by small_gicp, plain distance threshold then a tight one, finished by
  the same cost without the pairs at either cloud's boundary (Gauss-Newton, here in numpy);
- ndt: the point-to-distribution normal distributions transform (Magnusson 2009), here in numpy: a voxel grid
  of Gaussians over the target, the source's points scored by the Gaussian + uniform-outlier likelihood of the
  voxels around them, maximised by Gauss-Newton steps (iteratively reweighted least squares on the NDT kernel),
  coarse grid to fine;
- cpd: rigid coherent point drift (Myronenko & Song 2010) by probreg, an optional extra
  (`pip install '.[cpd]'`, README); without it, `cpd` is a reported failure, not an import error.

A method that fails (a library error, a diverged or non-finite result) returns a Registration with
`converged=False`, fitness 0 and a one-line `note`, never a traceback; bad input is a one-line ValueError.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from perception.heightmap import Grid, cell_index, rasterize_heights

METHODS = ("icp_point_to_plane", "icp_point_to_point", "gicp", "ndt", "cpd")
THREADS = 1  # small_gicp's worker threads: its parallel sums differ run to run in the last digits, and a rerun must give
# the same numbers (the same recording, the same metrics)
CPD_MAX_POINTS = 1500   # CPD costs N x M per iteration: ~1 s at 1.5k points a cloud, ~40 s at 5k (DEPENDENCIES.md)
GICP_NEIGHBOURS = 20    # points a GICP covariance (and the boundary test) is taken over
GICP_EDGE = 0.2         # a point is on its cloud's boundary when its neighbours' centroid lies this fraction of
# their radius off it, in the tangent plane (an interior point's neighbours surround it: ~0.05; an edge's ~0.4)
GICP_MAX_BOUNDARY = 0.2  # the boundary test needs a surface sampled evenly (a stereo elevation model: ~10 %
# flagged); where it flags more of a cloud (a LiDAR scan's rings at 10 cm: 25-30 %) the finish is skipped
NDT_MIN_POINTS = 5      # points a voxel needs for a Gaussian
NDT_OUTLIER = 0.55      # NDT's outlier ratio (Magnusson 2009; PCL's default)
NDT_NEIGHBOURS = 5      # voxel Gaussians a source point is scored against (the nearest means within a cell)


@dataclass
class Registration:
    """transform: 4x4 that maps source into target; fitness: inlier fraction; rmse: of inliers, m;
    converged: False when the method failed (then note says why, in one line)."""
    transform: np.ndarray
    fitness: float
    rmse: float
    method: str
    converged: bool = True
    note: str | None = None


def _cloud(points: np.ndarray):
    import open3d as o3d
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    return pc


def _check(name: str, p, who: str = "register") -> np.ndarray:
    """An (N>=10, 3) finite float array, or a one-line ValueError naming the function and the argument."""
    if np.ndim(p) != 2 or np.shape(p)[1] != 3 or len(p) < 10:
        raise ValueError(f"{who}: {name} needs at least 10 points as an (N, 3) array")
    a = np.asarray(p, float)
    if not np.isfinite(a).all():
        raise ValueError(f"{who}: {name} has {int((~np.isfinite(a)).any(axis=1).sum())} points with NaN or "
                         f"infinite coordinates")
    return a


def register(source: np.ndarray, target: np.ndarray, method: str = "icp_point_to_plane",
             init: np.ndarray | None = None, max_distance: float = 0.05, voxel: float = 0.02,
             iterations: int = 60) -> Registration:
    """Align (N,3) source to (M,3) target (m) with `method` (METHODS); returns the transform, fitness and RMSE.

    max_distance (m) is the widest correspondence (ICP, GICP) or the coarsest NDT cell's half; voxel (m) the
    down-sampling grid; iterations per stage. The default, point-to-plane ICP, runs coarse to fine: plain least
    squares within max_distance, then two rounds with a Tukey kernel (scales 2 and 1 voxels) so that what changed
    between the clouds — a growing dump pile, spill, the dig itself if it was not masked — stops pulling on the
    fit. For every method fitness and RMSE are those of the last stage's distance, min(max_distance, 0.6 voxel).
    """
    if method not in METHODS:
        raise ValueError(f"register: unknown method '{method}' (known: {', '.join(METHODS)})")
    source, target = _check("source", source), _check("target", target)
    T = np.eye(4) if init is None else np.asarray(init, float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError("register: init must be a finite 4x4 transform")
    if not (max_distance > 0 and voxel > 0 and iterations >= 1):
        raise ValueError("register: max_distance and voxel must be > 0 m, iterations >= 1")
    if method == "icp_point_to_plane":
        return _icp_point_to_plane(source, target, T, max_distance, voxel, iterations)
    try:
        T1 = _METHODS[method](source, target, T, max_distance, voxel, iterations)
    except (RuntimeError, ValueError, np.linalg.LinAlgError, MemoryError, ImportError) as exc:
        why = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        return Registration(T, 0.0, math.inf, method, False, f"{method} failed: {why}")
    if not np.isfinite(T1).all() or abs(np.linalg.det(T1[:3, :3]) - 1.0) > 1e-6:
        return Registration(T, 0.0, math.inf, method, False, f"{method} diverged (non-finite or non-rigid result)")
    fit, rmse = _evaluate(source, target, T1, min(max_distance, 0.6 * voxel), voxel)
    return Registration(np.round(T1, 12), round(fit, 12), round(rmse, 12), method)


def _icp_point_to_plane(source, target, T, max_distance, voxel, iterations) -> Registration:
    import open3d as o3d
    src = _cloud(source).voxel_down_sample(voxel)
    tgt = _cloud(target).voxel_down_sample(voxel)
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=iterations)
    stages = [(max_distance, None), (min(max_distance, 0.8 * voxel), 0.4 * voxel),
              (min(max_distance, 0.6 * voxel), 0.2 * voxel)]
    for dist, k in stages:
        est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=k)) if k else \
            reg.TransformationEstimationPointToPlane()
        res = reg.registration_icp(src, tgt, dist, T, est, crit)
        T = np.asarray(res.transformation)
    # Open3D's parallel sums differ run to run in the last bits (~1e-18); rounding far below any physical
    # meaning (1e-12 m, rad) makes reruns of the same data bit-identical
    return Registration(np.round(T, 12), round(float(res.fitness), 12), round(float(res.inlier_rmse), 12),
                        "icp_point_to_plane")


def _evaluate(source, target, T, dist, voxel) -> tuple[float, float]:
    """Fitness (inlier fraction) and inlier RMSE (m) of T on the down-sampled clouds within dist m."""
    import open3d as o3d
    r = o3d.pipelines.registration.evaluate_registration(
        _cloud(source).voxel_down_sample(voxel), _cloud(target).voxel_down_sample(voxel), dist, T)
    return float(r.fitness), float(r.inlier_rmse)


def _icp_point_to_point(source, target, T, max_distance, voxel, iterations) -> np.ndarray:
    import open3d as o3d
    src = _cloud(source).voxel_down_sample(voxel)
    # the target finer than the source: two clouds of voxel means each sit on their own frame's grid, and
    # point-to-point pairs them grid to grid, locking the estimate near the identity (2 deg -> 0.9 deg found)
    tgt = _cloud(target).voxel_down_sample(voxel / 4)
    reg = o3d.pipelines.registration
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=iterations)
    for dist in (max_distance, min(max_distance, 0.8 * voxel), min(max_distance, 0.6 * voxel)):
        T = np.asarray(reg.registration_icp(src, tgt, dist, T, reg.TransformationEstimationPointToPoint(),
                                            crit).transformation)
    return T


def _gicp(source, target, T, max_distance, voxel, iterations) -> np.ndarray:
    import small_gicp
    tgt, tree = small_gicp.preprocess_points(target, downsampling_resolution=voxel, num_neighbors=GICP_NEIGHBOURS,
                                             num_threads=THREADS)
    src, _ = small_gicp.preprocess_points(source, downsampling_resolution=voxel, num_neighbors=GICP_NEIGHBOURS,
                                          num_threads=THREADS)
    # a wide first stage for the capture range, then one within two voxels so changed ground stops pulling
    fine = min(max_distance, 2.0 * voxel)
    for dist in (max_distance, fine):
        r = small_gicp.align(tgt, src, tree, init_T_target_source=T, registration_type="GICP",
                             max_correspondence_distance=dist, num_threads=THREADS, max_iterations=iterations,
                             rotation_epsilon=1e-5, translation_epsilon=1e-6)
        T = np.asarray(r.T_target_source)
    # finish without the pairs at either cloud's boundary: a stereo elevation model's rim cells read low (the
    # twin's outer row by 9 mm on average, 25 mm at the far edge: depth noise cut off where the ground ends), the
    # other cloud's grid, in another frame, cuts the rim elsewhere, and those pairs biased yaw and the horizontal
    # shift by 0.1-0.2 deg and 3-8 mm at 2 deg / 5 cm, from any start, the true pose included (the same minimum)
    return _gicp_interior(np.asarray(src.points())[:, :3], np.asarray(tgt.points())[:, :3],
                          np.asarray(src.covs())[:, :3, :3], np.asarray(tgt.covs())[:, :3, :3], T, fine,
                          iterations)


def _boundary(points: np.ndarray, k: int = GICP_NEIGHBOURS) -> np.ndarray:
    """Per point whether it lies on the cloud's boundary: the centroid of its k nearest neighbours off it, in
    their tangent plane, by more than GICP_EDGE of the k-th neighbour's distance."""
    from scipy.spatial import cKDTree
    k = min(k, len(points))
    d, nb = cKDTree(points).query(points, k)
    nbp = points[nb]
    mu = nbp.mean(axis=1)
    X = nbp - mu[:, None]
    n = np.linalg.eigh(np.einsum("nki,nkj->nij", X, X))[1][:, :, 0]  # the normal: the least spread
    off = mu - points
    off -= (off * n).sum(1, keepdims=True) * n
    return np.linalg.norm(off, axis=1) > GICP_EDGE * np.maximum(d[:, -1], 1e-12)


def _gicp_interior(src, tgt, Cs, Ct, T, dist, iterations, tol=1e-6) -> np.ndarray:
    """GICP (Segal 2009: residual r = t - T s weighted by (Ct + R Cs R^T)^-1, small_gicp's plane covariances)
    from T by Gauss-Newton, each source point paired with its nearest target point within dist m, the pairs
    with either point on its cloud's boundary left out; T unchanged when fewer than 6 pairs remain or either
    cloud has more than GICP_MAX_BOUNDARY of its points on a boundary."""
    from scipy.spatial import cKDTree
    T = np.asarray(T, float).copy()
    if min(len(src), len(tgt)) < GICP_NEIGHBOURS:
        return T  # too few points for a neighbourhood, let alone a boundary
    s_in, t_in = ~_boundary(src), ~_boundary(tgt)
    if min(s_in.mean(), t_in.mean()) < 1.0 - GICP_MAX_BOUNDARY:
        return T  # not an even sample of a surface: its "boundary" would be half the cloud
    tree = cKDTree(tgt)
    for _ in range(iterations):
        R = T[:3, :3]
        q = src @ R.T + T[:3, 3]
        d, j = tree.query(q, distance_upper_bound=dist)
        ok = np.isfinite(d) & s_in
        ok[ok] = t_in[j[ok]]
        if ok.sum() < 6:
            break
        q, j = q[ok], j[ok]
        xi = _gauss_newton_step(np.linalg.inv(Ct[j] + R @ Cs[ok] @ R.T), q - tgt[j], q)
        T = _exp_se3(xi) @ T
        if np.linalg.norm(xi[:3]) < tol and np.linalg.norm(xi[3:]) < tol:
            break
    return T


# --- voxels (NDT, the self-filter) and NDT ---------------------------------------------------------------
def voxel_keys(points: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    """Per point the index of its voxel (of size m) among the occupied ones, and the voxels' point counts."""
    ijk = np.floor(points / size).astype(np.int64)
    ijk -= ijk.min(axis=0)
    span = ijk.max(axis=0) + 1
    _, inv, n = np.unique((ijk[:, 0] * span[1] + ijk[:, 1]) * span[2] + ijk[:, 2], return_inverse=True,
                          return_counts=True)
    return inv.ravel(), n


def voxel_means(points: np.ndarray, size: float) -> np.ndarray:
    """(M,3) means of the points in each occupied voxel of the given size (m): a deterministic down-sample."""
    inv, n = voxel_keys(points, size)
    return np.stack([np.bincount(inv, points[:, k]) / n for k in range(3)], 1)


@dataclass
class NdtGrid:
    """The target as voxel Gaussians: means (V,3) m, inverse covariances (V,3,3) 1/m^2, the cell m."""
    means: np.ndarray
    icov: np.ndarray
    cell: float

    @classmethod
    def build(cls, points: np.ndarray, cell: float) -> "NdtGrid":
        """Gaussians of the voxels (cell m) with at least NDT_MIN_POINTS points; each covariance's eigenvalues
        are kept above 1 % of its largest (Magnusson's regularisation: a flat patch would be singular)."""
        inv, n = voxel_keys(points, cell)
        ok = n >= NDT_MIN_POINTS
        keep = ok[inv]
        inv, p = inv[keep], points[keep]
        remap = np.cumsum(ok) - 1
        inv = remap[inv]
        m = int(ok.sum())
        if m == 0:
            raise ValueError(f"ndt: no voxel of {cell:.3g} m holds {NDT_MIN_POINTS} target points")
        cnt = np.bincount(inv, minlength=m).astype(float)
        mean = np.stack([np.bincount(inv, p[:, k], m) for k in range(3)], 1) / cnt[:, None]
        d = p - mean[inv]
        cov = np.zeros((m, 3, 3))
        for a in range(3):
            for b in range(a, 3):
                cov[:, a, b] = cov[:, b, a] = np.bincount(inv, d[:, a] * d[:, b], m) / (cnt - 1)
        w, v = np.linalg.eigh(cov)
        w = np.maximum(w, np.maximum(0.01 * w[:, 2:], 1e-10))
        icov = np.einsum("nij,nj,nkj->nik", v, 1.0 / w, v)
        return cls(mean, icov, cell)


def _ndt_constants(cell: float) -> tuple[float, float]:
    """d1, d2 of the Gaussian + uniform likelihood fitted to a Gaussian (Magnusson 2009, eq. 6.8)."""
    c1 = 10.0 * (1.0 - NDT_OUTLIER)
    c2 = NDT_OUTLIER / cell ** 3
    d3 = -math.log(c2)
    d1 = -math.log(c1 + c2) - d3
    d2 = -2.0 * math.log((-math.log(c1 * math.exp(-0.5) + c2) - d3) / d1)
    return d1, d2


def _skew(v: np.ndarray) -> np.ndarray:
    """(N,3,3) cross-product matrices [v]x of (N,3) vectors: [v]x a = v x a."""
    K = np.zeros((len(v), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return K


def _gauss_newton_step(W: np.ndarray, x: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(6,) Gauss-Newton step (rho m, phi rad) on sum x^T W x over (N, 3) residuals x = q - target with (N, 3, 3)
    weights W, for the left perturbation q' = q + rho + phi x q, whose Jacobian is J = [I, -[q]x]: J^T W x =
    [Wx, q x Wx] and J^T W J = [[W, -W K], [K W, -K W K]], K = [q]x; a 1e-9 relative damping keeps H regular."""
    Wx = (W @ x[:, :, None])[:, :, 0]
    K = _skew(q)
    WK = W @ K
    H = np.empty((6, 6))
    H[:3, :3] = W.sum(0)
    H[:3, 3:] = -WK.sum(0)
    H[3:, :3] = H[:3, 3:].T
    H[3:, 3:] = -(K @ WK).sum(0)
    b = np.concatenate([Wx.sum(0), np.cross(q, Wx).sum(0)])
    return -np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(6), b)


def _exp_se3(xi: np.ndarray) -> np.ndarray:
    """4x4 of a twist (rho m, phi rad) applied on the left: rotation exp([phi]x), translation rho."""
    rho, phi = xi[:3], xi[3:]
    th = float(np.linalg.norm(phi))
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    R = np.eye(3) + K if th < 1e-12 else \
        np.eye(3) + math.sin(th) / th * K + (1 - math.cos(th)) / th ** 2 * K @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rho
    return T


def mean_pose_correction(relative: list[np.ndarray]) -> np.ndarray:
    """4x4 that moves the reference capture's frame onto the mean pose of all the camera's captures, from the
    (4,4) registrations of the others onto the reference (each maps a capture into the reference's frame).

    A post's sway scatters each capture's pose about the calibrated mount, the reference's too: the mean of
    n + 1 poses lies sqrt(n + 1) times nearer the mount than the reference alone (first order in the sway:
    the poses are averaged as (translation m, rotation vector rad))."""
    from scipy.spatial.transform import Rotation
    T = [np.asarray(t, float) for t in relative]
    if any(t.shape != (4, 4) or not np.isfinite(t).all() for t in T):
        raise ValueError("mean_pose_correction: each registration must be a finite 4x4")
    if not T:
        return np.eye(4)
    xi = np.array([np.r_[t[:3, 3], Rotation.from_matrix(t[:3, :3]).as_rotvec()] for t in T])
    # the reference's own registration is the identity: n + 1 poses, and the reference's is their mean's inverse
    return _exp_se3(-xi.sum(axis=0) / (len(T) + 1))


def ndt_align(source: np.ndarray, target: np.ndarray, init: np.ndarray, cells: list[float], voxel: float,
              iterations: int = 30, tol: float = 1e-6) -> tuple[np.ndarray, float]:
    """P2D-NDT of (N,3) source onto (M,3) target (m) from init (4x4), one stage per NDT cell size (m, coarse
    first); returns the 4x4 transform and the final score per scored point (lower is better, <= 0)."""
    from scipy.spatial import cKDTree
    src = voxel_means(source, voxel)
    T = np.asarray(init, float).copy()
    score = 0.0
    for cell in cells:
        g = NdtGrid.build(target, cell)
        tree = cKDTree(g.means)
        d1, d2 = _ndt_constants(cell)
        k = min(NDT_NEIGHBOURS, len(g.means))
        for _ in range(iterations):
            q = src @ T[:3, :3].T + T[:3, 3]
            dist, idx = tree.query(q, k=k, distance_upper_bound=cell)
            dist, idx = dist.reshape(len(q), -1), idx.reshape(len(q), -1)
            pi, vi = np.nonzero(np.isfinite(dist))
            if len(pi) < 6:
                raise ValueError(f"ndt: fewer than 6 source points lie within {cell:.3g} m of a target Gaussian")
            vox = idx[pi, vi]
            qp = q[pi]
            x = qp - g.means[vox]
            C = g.icov[vox]
            Cx = (C @ x[:, :, None])[:, :, 0]
            e = np.exp(-0.5 * d2 * (x * Cx).sum(1))
            score = float(d1 * e.sum() / len(src))  # d1 < 0: the more likely, the lower
            w = -d1 * d2 * e  # > 0: the NDT kernel's weight of each point-Gaussian pair
            xi = _gauss_newton_step(w[:, None, None] * C, x, qp)  # on sum w x^T C x
            T = _exp_se3(xi) @ T
            if np.linalg.norm(xi[:3]) < tol and np.linalg.norm(xi[3:]) < tol:
                break
    return T, score


def _ndt(source, target, T, max_distance, voxel, iterations) -> np.ndarray:
    # the coarsest cell spans the widest correspondence; halved down to four voxels (a Gaussian needs points)
    cells = [max(2.0 * max_distance, 4.0 * voxel)]
    while cells[-1] / 2 >= 4.0 * voxel:
        cells.append(cells[-1] / 2)
    return ndt_align(source, target, T, cells, voxel, iterations)[0]


# --- CPD ------------------------------------------------------------------------------------------------
def _thin(points: np.ndarray, cap: int) -> np.ndarray:
    """At most cap of the points, every k-th in their order (deterministic; not voxel means, whose grids
    would lock a point-to-point method such as CPD to the identity, as for point-to-point ICP)."""
    return points[::max(1, -(-len(points) // cap))]


def _cpd(source, target, T, max_distance, voxel, iterations) -> np.ndarray:
    try:
        from probreg import cpd
    except ImportError:
        raise ImportError("probreg is not installed (the optional extra: pip install '.[cpd]', README)") from None
    src = _thin(source @ T[:3, :3].T + T[:3, 3], CPD_MAX_POINTS)
    tgt = _thin(target, CPD_MAX_POINTS)
    # probreg 0.3.8's fixed-scale M-step updates sigma^2 with tr(A^T R) where 2 tr(A^T R) belongs, so sigma^2
    # never shrinks and the fit stalls (sigma^2 ~1 m^2 on a terrain): the scaled variant converges, and its scale
    # (1 within ~1e-4 on terrain) is dropped about the source's centroid
    res = cpd.RigidCPD(src, update_scale=True, use_cuda=False).registration(tgt, w=0.1, maxiter=iterations,
                                                                            tol=1e-6)
    tf = res.transformation
    R, s = np.asarray(tf.rot), float(tf.scale)
    D = np.eye(4)
    D[:3, :3], D[:3, 3] = R, np.asarray(tf.t) + (s - 1.0) * R @ src.mean(axis=0)
    return D @ T


_METHODS = {"icp_point_to_point": _icp_point_to_point, "gicp": _gicp, "ndt": _ndt, "cpd": _cpd}


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Angle of R_est^T R_true, degrees."""
    c = (np.trace(np.asarray(R_est).T @ np.asarray(R_true)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


CHANGE_NOISE_SIGMAS = 4.0   # a cell's height difference within this many robust sigmas of all the cells' is noise
CHANGE_MIN_POINTS = 3       # points a cell needs in both clouds to be judged at all


def _on_one_grid(s: np.ndarray, t: np.ndarray, cell: float):
    """(the grid of `cell` m covering both (N,3) clouds, m; each one's HeightGrid on it); ValueError (Grid.covering)
    where no grid may span them."""
    both = np.concatenate([s[:, :2], t[:, :2]])
    g = Grid.covering(both[:, 0].min(), both[:, 0].max(), both[:, 1].min(), both[:, 1].max(), cell)
    return g, rasterize_heights(s, g), rasterize_heights(t, g)


def changed_cells_mask(source: np.ndarray, target: np.ndarray, cell: float, min_change_m: float,
                       grow_cells: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(N,) and (M,) bool: the (N,3) source and (M,3) target points (m, aligned) outside the cells whose mean
    heights differ from the median difference by more than min_change_m and CHANGE_NOISE_SIGMAS robust sigmas
    of the differences (cells with CHANGE_MIN_POINTS points in both clouds judged), grown by grow_cells.

    Not a cell's own sigma from its points' spread: on a pile's skirt that spread is the slope across the cell,
    and the skirt stayed in the fit (occlusion_opposite's last dig -2.3 -> -3.2 L)."""
    from scipy.ndimage import binary_dilation
    s, t = np.asarray(source, float), np.asarray(target, float)
    g, hs, ht = _on_one_grid(s, t, cell)
    judged = (hs.count >= CHANGE_MIN_POINTS) & (ht.count >= CHANGE_MIN_POINTS)
    if not judged.any():
        return np.ones(len(s), bool), np.ones(len(t), bool)
    d = np.where(judged, hs.mean - ht.mean, 0.0)
    dev = np.abs(d - np.median(d[judged]))
    spread = 1.4826 * float(np.median(dev[judged]))
    changed = judged & (dev > max(min_change_m, CHANGE_NOISE_SIGMAS * spread))
    if grow_cells > 0 and changed.any():
        changed = binary_dilation(changed, np.ones((3, 3), bool), iterations=grow_cells)

    def outside(p: np.ndarray) -> np.ndarray:
        j, i, _ = cell_index(g, p[:, :2])
        return ~changed[j, i]
    return outside(s), outside(t)


def height_agreement(source: np.ndarray, target: np.ndarray, T: np.ndarray, cell: float,
                     within_m: float) -> tuple[float, float]:
    """(fitness, RMSE m) of the 4x4 T mapping (N,3) source points onto (M,3) target points (m) as elevation models:
    both clouds' mean heights on one grid of `cell` m, T applied to the source's points first. Fitness: the share
    of the source's cells (CHANGE_MIN_POINTS points or more) whose target cell has as many and a mean height within
    within_m of theirs; RMSE: of those cells' differences. (0, inf) where no grid spans both clouds.

    Nearest-neighbour distances between two elevation models, each on its own frame's lattice, measure where the
    shift falls within a cell as much as the heights: half a cell off, every pair lay that far apart however
    right the heights."""
    s, t = _check("source", source, "height_agreement"), _check("target", target, "height_agreement")
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError("height_agreement: T must be a finite 4x4 transform")
    try:
        _, hs, ht = _on_one_grid(s @ T[:3, :3].T + T[:3, 3], t, cell)
    except ValueError:
        return 0.0, math.inf
    mine = hs.count >= CHANGE_MIN_POINTS
    d = (hs.mean - ht.mean)[mine & (ht.count >= CHANGE_MIN_POINTS)]
    inl = d[np.abs(d) <= within_m]
    if not mine.any() or not len(inl):
        return 0.0, math.inf
    return round(len(inl) / int(mine.sum()), 12), round(float(np.sqrt(np.mean(inl ** 2))), 12)

