"""Reading stages: the recording's metadata, the dig region and its grid, the stereo captures in world.

Captures are the burst of clouds after each dig marker; a field log without markers makes every cloud a
capture, the first the reference. The camera extrinsic comes from /tf_static.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from perception.contract import CAPTURE, DIG_EVENTS, REFERENCE, STEREO_FRAME, STEREO_POINTS, TF_STATIC, WORLD
from perception.heightmap import Grid
from perception.volume import polygon_mask
from pipeline.clouds import pointcloud2_xyz
from pipeline.recording import RecordingError, iter_messages, read_metadata
from pipeline.state import Capture, Captures, DigRegion, Metadata, RunState

GRID_PAD_CELLS = 4  # cells of margin around the dig region, so its rim cells have neighbours to fill from


def metadata(state: RunState) -> Metadata:
    """The recording's metadata record (scenario, seed, dig region)."""
    meta = read_metadata(state.recording)
    return Metadata(meta.get("scenario", Path(state.recording).stem), meta.get("seed"), meta.get("dig_region"),
                    meta)


def dig_region(state: RunState) -> DigRegion:
    """The configured or recorded dig region (m), with a grid of cfg.cell m covering it."""
    polygon = state.cfg.region or state.metadata.dig_region
    if not polygon:
        raise RecordingError(f"{state.recording}: no dig region in the metadata; give one with --region")
    p = np.asarray(polygon, float)
    pad = GRID_PAD_CELLS * state.cfg.cell
    grid = Grid.covering(p[:, 0].min() - pad, p[:, 0].max() + pad, p[:, 1].min() - pad, p[:, 1].max() + pad,
                         state.cfg.cell)
    X, Y = grid.centres()
    return DigRegion(polygon, grid, polygon_mask(X, Y, polygon))


def captures(state: RunState) -> Captures:
    """The reference and per-dig stereo captures of the recording, in world (m)."""
    return read_captures(state.recording)


def quat_matrix(q: Any) -> np.ndarray:
    """Rotation matrix of a unit quaternion with fields w, x, y, z."""
    w, x, y, z = q.w, q.x, q.y, q.z
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read_captures(path: str | Path) -> Captures:
    """Stereo captures of a recording in world coordinates (m), extrinsic from /tf_static."""
    extr = None
    events: list[tuple[float, str | None, int]] = []   # phase None: a marker that only ends a burst
    clouds: list[tuple[float, np.ndarray]] = []
    for m in iter_messages(path, {TF_STATIC, DIG_EVENTS, STEREO_POINTS}):
        if m.topic == TF_STATIC:
            for tf in m.msg.transforms:
                if tf.child_frame_id == STEREO_FRAME:
                    if tf.header.frame_id != WORLD:
                        raise RecordingError(f"{path}: {TF_STATIC}: {STEREO_FRAME} is not given in {WORLD}")
                    tr = tf.transform.translation
                    extr = (quat_matrix(tf.transform.rotation), np.array([tr.x, tr.y, tr.z]))
        elif m.topic == DIG_EVENTS:
            events.append((m.t, m.msg.phase if m.msg.phase in (REFERENCE, CAPTURE) else None, int(m.msg.index)))
        else:
            if m.msg.header.frame_id != STEREO_FRAME:
                raise RecordingError(f"{path}: {STEREO_POINTS}: frame '{m.msg.header.frame_id}', "
                                     f"expected {STEREO_FRAME}")
            clouds.append((m.t, pointcloud2_xyz(m.msg)))
    if not clouds:
        raise RecordingError(f"{path}: topic {STEREO_POINTS} is missing or empty")
    if extr is None:
        raise RecordingError(f"{path}: {TF_STATIC} has no transform {WORLD} -> {STEREO_FRAME}")
    R, t = extr
    caps: list[Capture] = []
    if not any(e[1] == REFERENCE for e in events):
        for k, (tc, p) in enumerate(clouds):
            caps.append(Capture(REFERENCE if k == 0 else CAPTURE, k - 1 if k else 0, tc, p @ R.T + t, 1))
    else:
        for k, (te, kind, idx) in enumerate(events):
            if kind is None:
                continue
            t_next = events[k + 1][0] if k + 1 < len(events) else math.inf
            pts = [p for tc, p in clouds if te <= tc < t_next]
            if pts:
                caps.append(Capture(kind, idx, te, np.concatenate(pts) @ R.T + t, len(pts)))
    ref = next((c for c in caps if c.kind == REFERENCE), None)
    if ref is None:
        raise RecordingError(f"{path}: no reference capture before the first dig")
    digs = [c for c in caps if c.kind == CAPTURE]
    seen: set[int] = set()
    for c in digs:
        if c.index in seen:
            raise RecordingError(f"{path}: {DIG_EVENTS}: two captures for dig {c.index}")
        seen.add(c.index)
    return Captures(ref, digs)
