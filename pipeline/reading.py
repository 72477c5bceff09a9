"""Reading stages: the recording's integrity and metadata, the dig region and its grid, the stereo captures.

The file is checked first (what is readable, truncated or corrupt: `recording.check_recording`). Captures are
the burst of clouds after each dig marker; a field log without markers makes every cloud a capture, the first
the reference. A capture the markers announce but the file lacks is an error, unless the file was cut short
during it (then it is dropped and said so). The camera extrinsic comes from /tf_static.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from perception.contract import (BUCKET_CAM_FRAME, BUCKET_CAM_INFO, BUCKET_CAM_POINTS, CAPTURE, DIG_EVENTS,
                                 JOINT_STATES, REFERENCE, STEREO_FRAME, STEREO_INFO, STEREO_POINTS, TF, TF_STATIC,
                                 WORLD)
from perception.heightmap import Grid
from perception.machine import Machine
from perception.occlusion import CameraModel
from perception.volume import polygon_area, polygon_mask
from pipeline.clouds import CloudError, pointcloud2_xyz
from pipeline.recording import (LinkTfRows, ProprioRows, RecordingError, RecordingStatus, check_recording, iter_messages,
                                read_metadata)
from pipeline.state import BucketFrames, Capture, Captures, DigRegion, Metadata, RunState

MAX_RANGE_M = 1000.0  # no camera measures this far: a point beyond it is corrupt data, not ground
GRID_PAD_CELLS = 4  # cells of margin around the dig region, so its rim cells have neighbours to fill from


def recording_status(state: RunState) -> RecordingStatus:
    """The recording's framing walked through first: a file that is not MCAP or has nothing readable ends
    here, before anything is read from it."""
    return check_recording(state.recording)


def metadata(state: RunState) -> Metadata:
    """The recording's metadata record (scenario, seed, dig region, dig count)."""
    meta = read_metadata(state.recording)
    digs = meta.get("scenario_config", {}).get("digs") if isinstance(meta.get("scenario_config"), dict) else None
    return Metadata(meta.get("scenario", Path(state.recording).stem), meta.get("seed"), meta.get("dig_region"),
                    meta, len(digs) if isinstance(digs, list) else None)


def _polygon(polygon: Any, where: str) -> np.ndarray:
    """A dig region as an (N, 2) array of finite m with a positive area, or a one-line error."""
    try:
        p = np.asarray(polygon, float)
    except (TypeError, ValueError):
        raise RecordingError(f"{where}: expected [[x, y], ...] in m") from None
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise RecordingError(f"{where}: expected at least 3 [x, y] points, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise RecordingError(f"{where}: a coordinate is NaN or infinite")
    if polygon_area(p) <= 0:
        raise RecordingError(f"{where}: the polygon has zero area")
    return p


def dig_region(state: RunState) -> DigRegion:
    """The configured or recorded dig region (m), with a grid of cfg.cell m covering it."""
    given = state.cfg.region is not None
    polygon = state.cfg.region if given else state.metadata.dig_region
    if not polygon:
        raise RecordingError(f"{state.recording}: no dig region in the metadata; give one with --region")
    where = "--region" if given else f"{state.recording}: metadata dig_region"
    p = _polygon(polygon, where)
    pad = GRID_PAD_CELLS * state.cfg.cell
    try:
        grid = Grid.covering(p[:, 0].min() - pad, p[:, 0].max() + pad, p[:, 1].min() - pad, p[:, 1].max() + pad,
                             state.cfg.cell)
    except ValueError as exc:
        raise RecordingError(f"{where}: {exc}") from None
    X, Y = grid.centres()
    roi = polygon_mask(X, Y, p)
    if not roi.any():
        raise RecordingError(f"{where}: the polygon holds no cell centre of the {state.cfg.cell} m grid")
    return DigRegion(polygon, grid, roi)


def captures(state: RunState) -> Captures:
    """The reference and per-dig stereo captures of the recording, in world (m), the machine's own points
    removed (pipeline.occlusion.self_filter); at least one dig."""
    from pipeline.occlusion import self_filter
    caps = read_captures(state.recording, state.recording_status)
    if not caps.digs:
        raise RecordingError(f"{state.recording}: no dig capture after the reference{_why(state.recording_status)}")
    return self_filter(state, caps) if state.cfg.self_filter else caps


def quat_matrix(q: Any) -> np.ndarray:
    """Rotation matrix of a unit quaternion with fields w, x, y, z."""
    w, x, y, z = q.w, q.x, q.y, q.z
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def static_extrinsic(tf: Any, path, parents: tuple[str, ...] = (WORLD,)) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a sensor's /tf_static transform (parent <- sensor, m; the parent one of `parents`), or a
    one-line RecordingError."""
    child = tf.child_frame_id
    if tf.header.frame_id not in parents:
        raise RecordingError(f"{path}: {TF_STATIC}: {child} is given in '{tf.header.frame_id}', expected "
                             f"{' or '.join(parents)}")
    tr, q = tf.transform.translation, tf.transform.rotation
    v = np.array([tr.x, tr.y, tr.z, q.w, q.x, q.y, q.z])
    if not np.isfinite(v).all() or abs(np.linalg.norm(v[3:]) - 1) > 1e-3:
        raise RecordingError(f"{path}: {TF_STATIC}: {child}: not a finite rigid transform")
    return quat_matrix(q), v[:3]


def camera_cloud(m: Any, path, topic: str, frame: str) -> np.ndarray:
    """(N, 3) points (m, camera frame) of one recorded camera cloud; a wrong frame, an unreadable cloud or points
    no camera measures are a one-line RecordingError."""
    if m.msg.header.frame_id != frame:
        raise RecordingError(f"{path}: {topic}: frame '{m.msg.header.frame_id}', expected {frame}")
    try:
        p = pointcloud2_xyz(m.msg)
    except CloudError as exc:
        raise RecordingError(f"{path}: {topic} at {m.t:.3f} s: {exc}") from None
    far = int((np.abs(p) > MAX_RANGE_M).any(axis=1).sum())
    if far:
        raise RecordingError(f"{path}: {topic} at {m.t:.3f} s: {far} of {len(p)} points lie beyond "
                             f"{MAX_RANGE_M:g} m of the camera: the message is corrupt")
    return p


def read_captures(path: str | Path, status: RecordingStatus | None = None) -> Captures:
    """Stereo captures of a recording in world coordinates (m), extrinsic from /tf_static.

    status: the recording's check (check_recording), which says whether a missing capture was cut off by a
    truncation; without it the file is taken as whole.
    """
    extr = None
    events: list[tuple[float, str | None, int]] = []   # phase None: a marker that only ends a burst
    clouds: list[tuple[float, np.ndarray]] = []
    # each marker's and cloud's place in the file: a stamp tied with a marker's is on the side the file puts it
    # (a streaming camera's frame of the tick a capture is marked on, written before the marker, shows the
    # world before it)
    event_at: list[tuple[float, int]] = []
    cloud_at: list[tuple[float, int]] = []
    info = None
    pro, js_error = ProprioRows(path), None
    skipped: list = []
    # the bucket camera's frames in the same pass: a second pass over the file cost its stage more than its work
    bucket = BucketFrames([], None, None)
    for seq, m in enumerate(iter_messages(path, {TF_STATIC, STEREO_POINTS, STEREO_INFO, BUCKET_CAM_POINTS,
                                                 BUCKET_CAM_INFO, *pro.topics}, frozenset(pro.topics - {DIG_EVENTS}),
                                          skipped)):
        if m.topic == TF_STATIC:
            for tf in m.msg.transforms:
                if tf.child_frame_id == STEREO_FRAME:
                    extr = static_extrinsic(tf, path)
                elif tf.child_frame_id == BUCKET_CAM_FRAME:
                    bucket.extrinsic = tf
        elif m.topic == BUCKET_CAM_POINTS:
            bucket.frames.append((m.t, camera_cloud(m, path, BUCKET_CAM_POINTS, BUCKET_CAM_FRAME)))
        elif m.topic == BUCKET_CAM_INFO:
            if bucket.fx is None:
                bucket.fx = float(m.msg.k[0])
        elif m.topic == DIG_EVENTS:
            events.append((m.t, m.msg.phase if m.msg.phase in (REFERENCE, CAPTURE) else None, int(m.msg.index)))
            event_at.append((m.t, seq))
            pro.add(m)
        elif m.topic in pro.topics:
            if js_error is None or m.topic != JOINT_STATES:
                try:
                    pro.add(m)
                except RecordingError as exc:  # the captures stand without them; the self-filter says why not
                    js_error = str(exc)
        elif m.topic == STEREO_INFO:
            if info is None:
                info = m.msg
        else:
            clouds.append((m.t, camera_cloud(m, path, STEREO_POINTS, STEREO_FRAME)))
            cloud_at.append((m.t, seq))
    if not clouds:
        raise RecordingError(f"{path}: topic {STEREO_POINTS} is missing or empty{_why(status)}")
    if extr is None:
        raise RecordingError(f"{path}: {TF_STATIC} has no transform {WORLD} -> {STEREO_FRAME}{_why(status)}")
    R, t = extr
    caps: list[Capture] = []
    cut_off: list[int] = []
    truncated = status is not None and status.truncated
    if not any(e[1] == REFERENCE for e in events):
        for k, (tc, p) in enumerate(clouds):
            caps.append(Capture(REFERENCE if k == 0 else CAPTURE, k - 1 if k else 0, tc, p @ R.T + t, 1,
                                np.array([tc]), np.array([len(p)])))
    else:
        for k, (te, kind, idx) in enumerate(events):
            if kind is None:
                continue
            t_next = events[k + 1][0] if k + 1 < len(events) else math.inf
            end = event_at[k + 1] if k + 1 < len(events) else (math.inf, 0)
            burst = [(tc, p) for (tc, p), at in zip(clouds, cloud_at) if event_at[k] < at < end]
            if burst:
                caps.append(Capture(kind, idx, te, np.concatenate([p for _, p in burst]) @ R.T + t, len(burst),
                                    np.array([tc for tc, _ in burst]), np.array([len(p) for _, p in burst])))
            elif kind == CAPTURE:
                if t_next == math.inf and truncated:
                    cut_off.append(idx)   # the file ends during this burst
                else:
                    raise RecordingError(f"{path}: {DIG_EVENTS}: the capture after dig {idx} marked at {te:.3f} s "
                                         f"has no {STEREO_POINTS} cloud{_why(status)}")
        _check_announced(path, events, caps, cut_off, status)
    ref = next((c for c in caps if c.kind == REFERENCE), None)
    if ref is None:
        raise RecordingError(f"{path}: no reference capture before the first dig{_why(status)}")
    digs = [c for c in caps if c.kind == CAPTURE]
    seen: set[int] = set()
    for c in digs:
        if c.index in seen:
            raise RecordingError(f"{path}: {DIG_EVENTS}: two captures for dig {c.index}")
        seen.add(c.index)
    joints = pro.proprio(require_pressures=False) if pro.js.rows and js_error is None else None
    why_not = js_error or (None if joints is not None else f"{path}: topic {JOINT_STATES} is missing or empty")
    links = None
    if joints is None:  # the link chain on /tf can still pose the machine for the self-filter: a second pass, rare
        links = LinkTfRows(path)
        try:
            for m in iter_messages(path, {TF}, frozenset({TF}), skipped):
                links.add(m)
        except RecordingError as exc:
            links = None
            why_not = f"{why_not}; {exc}"
        if links is not None and not any(links.t.values()):
            links = None
    if skipped:
        note = (f"{path}: {len(skipped)} undecodable proprioceptive message(s) left out (first {skipped[0][0]} at "
                f"{skipped[0][1]:.3f} s)")
        why_not = f"{why_not}; {note}" if why_not else note
    return Captures(ref, digs, cut_off, camera_model(R, t, info), joints, why_not,
                    bucket if bucket.frames else None, links)


def camera_model(R: np.ndarray, t: np.ndarray, info: Any) -> CameraModel:
    """The stereo camera in world from its extrinsic (R world <- optical, t m) and a camera_info message (None:
    no intrinsics, so no image-bounds test)."""
    K, w, h = None, None, None
    if info is not None:
        k = np.asarray(getattr(info, "k", getattr(info, "K", ())), float)
        if k.size == 9 and np.isfinite(k).all() and k[0] > 0 and k[4] > 0:
            K, w, h = k.reshape(3, 3), int(info.width), int(info.height)
    return CameraModel(np.asarray(t, float), np.asarray(R, float), K, w, h)


def _why(status: RecordingStatus | None) -> str:
    notice = None if status is None else status.notice()
    return f" ({notice})" if notice else ""


def _check_announced(path, events, caps: list[Capture], cut_off: list[int], status) -> None:
    """A dig whose cycle markers are followed by a later dig's (or the return) must have its capture."""
    have = {c.index for c in caps if c.kind == CAPTURE} | set(cut_off)
    later = -1
    for te, kind, idx in reversed(events):  # the highest dig index marked after each marker
        if kind != REFERENCE and idx < later and idx not in have:
            raise RecordingError(f"{path}: {DIG_EVENTS}: dig {idx} was followed by dig {later}'s markers but "
                                 f"its capture is missing{_why(status)}")
        later = max(later, idx)


def machine_of(state: RunState) -> Machine:
    """The machine the recording names (its metadata's machine record), else the project's."""
    raw = state.metadata.record.get("machine") if state.metadata else None
    if isinstance(raw, dict):
        return Machine.from_dict(raw, f"{state.recording}: metadata machine")
    return Machine.load()
