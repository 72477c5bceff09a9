"""Registration stage: each dig capture aligned to the reference on the ground that does not change.

The clouds outside the dig region (grown by cfg.stable_margin) are averaged into an elevation model first:
stereo depth noise per point swamps point-to-plane normals, the cell means do not.
"""
from __future__ import annotations

import numpy as np

from perception.heightmap import elevation_points
from perception.registration import register
from perception.volume import polygon_mask
from perception.contract import REFERENCE
from pipeline.recording import RecordingError
from pipeline.state import RegistrationCheck, RunState

MIN_POINTS = 10  # elevation cells below which there is nothing to register on


def stable_points(points: np.ndarray, polygon: list[list[float]], margin: float) -> np.ndarray:
    """(N,3) points (m) outside the polygon grown by margin m about its centroid."""
    p = np.asarray(polygon, float)
    c = p.mean(axis=0)
    grown = c + (p - c) * (1.0 + margin / max(np.linalg.norm(p - c, axis=1).min(), 1e-6))
    return points[~polygon_mask(points[:, 0], points[:, 1], grown)]


def _elevation(state: RunState, cap, polygon) -> np.ndarray:
    """The capture's stable ground as elevation points; a cloud too wide to grid is the recording's error."""
    cfg = state.cfg
    try:
        return elevation_points(stable_points(cap.points, polygon, cfg.stable_margin), cfg.registration_cell)
    except ValueError as exc:
        what = "the reference capture" if cap.kind == REFERENCE else f"the capture after dig {cap.index}"
        raise RecordingError(f"{state.recording}: {what}: {exc}") from None


def registrations(state: RunState) -> dict[int, RegistrationCheck]:
    """Per dig index: the capture's registration to the reference and the fitness / RMSE (m) verdict."""
    cfg, caps, polygon = state.cfg, state.captures, state.region.polygon
    target = _elevation(state, caps.reference, polygon)
    out = {}
    for cap in caps.digs:
        src = _elevation(state, cap, polygon)
        if len(src) < MIN_POINTS or len(target) < MIN_POINTS:
            raise RecordingError(f"{state.recording}: capture after dig {cap.index} sees too little ground "
                                 f"outside the dig region to register")
        r = register(src, target, cfg.registration, max_distance=cfg.max_distance,
                     voxel=cfg.registration_cell / 2)
        out[cap.index] = RegistrationCheck(r, r.fitness >= cfg.min_fitness and r.rmse <= cfg.max_rmse)
    return out
