"""Registration stage: each dig capture aligned to the reference on the ground that does not change.

The clouds outside the dig region (grown by cfg.stable_margin) are averaged into an elevation model first:
stereo depth noise per point swamps point-to-plane normals, the cell means do not. That ground is not all
stable: the dump pile grows and the swing spills. After a first alignment the cells whose height changed
(cfg.change_mask_m, or their noise) are left out and the capture is aligned again (README, Monitoring).

Stage `mount`: the registrations align every capture to the reference, whose own pose the post's sway moved
as much as any other's. The calibrated extrinsic is where the camera sits on average, so the reference's frame
is put in world at the mean of all the captures' poses (perception.registration.mean_pose_correction); the
bucket's path, from the kinematics, is in world and meets the maps there.
"""
from __future__ import annotations

import numpy as np

from perception.heightmap import elevation_points
from perception.registration import (Registration, changed_cells_mask, height_agreement, mean_pose_correction,
                                     register)
from perception.volume import polygon_mask
from perception.contract import REFERENCE
from pipeline.recording import RecordingError
from pipeline.state import Mount, RegistrationCheck, RunState

MIN_POINTS = 10  # elevation cells below which there is nothing to register on
MIN_KEPT = 0.5   # of a cloud's stable points left after the change mask, below which the first alignment stands


def stable_points(points: np.ndarray, polygon: list[list[float]], margin: float) -> np.ndarray:
    """(N,3) points (m) outside the polygon grown by margin m about its centroid."""
    p = np.asarray(polygon, float)
    c = p.mean(axis=0)
    grown = c + (p - c) * (1.0 + margin / max(np.linalg.norm(p - c, axis=1).min(), 1e-6))
    return points[~polygon_mask(points[:, 0], points[:, 1], grown)]


def _elevation(state: RunState, cap, points: np.ndarray) -> np.ndarray:
    """A capture's stable (N,3) points as elevation points; a cloud too wide to grid is the recording's error."""
    try:
        return elevation_points(points, state.cfg.registration_cell)
    except ValueError as exc:
        what = "the reference capture" if cap.kind == REFERENCE else f"the capture after dig {cap.index}"
        raise RecordingError(f"{state.recording}: {what}: {exc}") from None


def registrations(state: RunState) -> dict[int, RegistrationCheck]:
    """Per dig index: the capture's registration to the reference and the fitness / RMSE (m) verdict."""
    cfg, caps, polygon = state.cfg, state.captures, state.region.polygon
    target_points = stable_points(caps.reference.points, polygon, cfg.stable_margin)
    target = _elevation(state, caps.reference, target_points)
    out = {}
    for cap in caps.digs:
        src_points = stable_points(cap.points, polygon, cfg.stable_margin)
        src = _elevation(state, cap, src_points)
        if len(src) < MIN_POINTS or len(target) < MIN_POINTS:
            raise RecordingError(f"{state.recording}: capture after dig {cap.index} sees too little ground "
                                 f"outside the dig region to register")
        r = register(src, target, cfg.registration, max_distance=cfg.max_distance,
                     voxel=cfg.registration_cell / 2)
        if cfg.change_mask_m > 0 and r.converged:
            r = _unchanged_again(state, cap, src_points, target_points, r)
        if r.converged:
            r = scored(cfg, r, src_points, target_points)
        out[cap.index] = RegistrationCheck(r, r.fitness >= cfg.min_fitness and r.rmse <= cfg.max_rmse)
    return out


def scored(cfg, r: Registration, src_points: np.ndarray, target_points: np.ndarray) -> Registration:
    """r with the fitness and RMSE (m) the gate judges: the whole stable ground's cell heights on one grid
    (perception.registration.height_agreement), within the distance register's last stage scores at (0.3 of a
    registration cell). Not the elevation points' nearest neighbours: each cloud's lie on its own frame's
    lattice, and a sway of half a cell put every pair that far apart (held-out layout v: 2 of 4 right alignments
    rejected at fitness 0.33). Not the kept cells alone: having dropped what disagreed, a fit passes them more
    easily."""
    within = min(cfg.max_distance, 0.3 * cfg.registration_cell)
    fit, rmse = height_agreement(src_points, target_points, r.transform, cfg.registration_cell, within)
    return Registration(r.transform, fit, rmse, r.method, r.converged, r.note)


def _unchanged_again(state: RunState, cap, src_points: np.ndarray, target_points: np.ndarray,
                     first: Registration) -> Registration:
    """The registration redone from `first` without the ground whose height changed between the two clouds'
    stable (N,3) points, m (perception.registration.changed_cells_mask); `first` where under MIN_KEPT of either
    cloud is left, or the second fit does not converge. The caller scores either on the whole stable ground."""
    cfg, T = state.cfg, first.transform
    try:
        keep_s, keep_t = changed_cells_mask(src_points @ T[:3, :3].T + T[:3, 3], target_points,
                                            cfg.registration_cell, cfg.change_mask_m)
    except ValueError:   # together the clouds span more cells than one grid may hold: nothing to compare
        return first
    if keep_s.mean() < MIN_KEPT or keep_t.mean() < MIN_KEPT:
        return first
    src, tgt = _elevation(state, cap, src_points[keep_s]), _elevation(state, cap, target_points[keep_t])
    if min(len(src), len(tgt)) < MIN_POINTS:
        return first
    again = register(src, tgt, cfg.registration, init=T, max_distance=cfg.max_distance,
                     voxel=cfg.registration_cell / 2)
    return again if again.converged else first


def mount(state: RunState) -> Mount:
    """Estimation stage: the reference capture's frame in world, at the mean pose of the reference and every
    capture whose registration was accepted (cfg.mount_mean; else the reference's recorded pose)."""
    if not state.cfg.mount_mean:
        return Mount(np.eye(4), 1, "MonitorConfig.mount_mean off: the maps on the reference capture's pose")
    used = [r.result.transform for r in (state.registration or {}).values() if r.accepted]
    if not used:
        return Mount(np.eye(4), 1, "no accepted registration: the maps on the reference capture's pose")
    return Mount(mean_pose_correction(used), len(used) + 1)
