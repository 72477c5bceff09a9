"""Rigid registration of point clouds behind one interface (point-to-plane ICP now; NDT, CPD later)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

METHODS = ("icp_point_to_plane",)


@dataclass
class Registration:
    """transform: 4x4 that maps source into target; fitness: inlier fraction; rmse: of inliers, m."""
    transform: np.ndarray
    fitness: float
    rmse: float
    method: str


def _cloud(points: np.ndarray):
    import open3d as o3d
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    return pc


def register(source: np.ndarray, target: np.ndarray, method: str = "icp_point_to_plane",
             init: np.ndarray | None = None, max_distance: float = 0.05, voxel: float = 0.02,
             iterations: int = 60) -> Registration:
    """Align (N,3) source to (M,3) target (m); returns the transform, fitness and RMSE.

    Point-to-plane ICP, coarse to fine: plain least squares within max_distance, then two rounds with a
    Tukey kernel (scales 2 and 1 voxels) so that what changed between the clouds — a growing dump pile,
    spill, the dig itself if it was not masked — stops pulling on the fit.
    """
    import open3d as o3d
    if method not in METHODS:
        raise ValueError(f"register: unknown method '{method}' (known: {', '.join(METHODS)})")
    for name, p in (("source", source), ("target", target)):
        if np.ndim(p) != 2 or np.shape(p)[1] != 3 or len(p) < 10:
            raise ValueError(f"register: {name} needs at least 10 points as an (N, 3) array")
    T = np.eye(4) if init is None else np.asarray(init, float)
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
    return Registration(np.round(T, 12), round(float(res.fitness), 12), round(float(res.inlier_rmse), 12), method)
