"""Bucket stages (issue 8): the bucket-camera frames of each dig's show, merged in the bucket frame that the
kinematics gives, and the loose volume in the bucket from its registration to the CAD mesh.

Each /bucket_cam/points frame goes to world through the camera's /tf_static extrinsic, then into the bucket's
body frame through the pose that the recorded LVDT strokes and swing give at that frame (perception.kinematics,
the same chain a field rig's robot_state_publisher uses), the joint states averaged over the frame's
+-FRAME_WINDOW_S since the bucket is held still. The frames of all holds of one show then form one scan of
the bucket from several sides; the registration to the mesh corrects what the kinematics got wrong.
"""
from __future__ import annotations

import math

import numpy as np

from perception.bucket import Bucket
from perception.bucket_volume import estimate_bucket_volume
from perception.contract import BUCKET_CAM_FRAME, BUCKET_CAM_POINTS, DIG_EVENTS, SHOW, TF_STATIC, WORLD
from perception.kinematics import Linkage
from perception.machine import Machine
from pipeline.clouds import CloudError, pointcloud2_xyz
from pipeline.reading import MAX_RANGE_M, quat_matrix
from pipeline.recording import RecordingError, iter_messages, load_proprio
from pipeline.state import BucketEstimate, BucketScan, BucketVolumes, RunState

FRAME_WINDOW_S = 0.1   # joint states within this of a frame give its bucket pose (the bucket is held still)
NO_BUCKET_CAM = f"no bucket camera in the recording (no {BUCKET_CAM_POINTS} frames): no bucket volumes"


def _extrinsic(tf, path) -> tuple[np.ndarray, np.ndarray]:
    if tf.header.frame_id != WORLD:
        raise RecordingError(f"{path}: {TF_STATIC}: {BUCKET_CAM_FRAME} is not given in {WORLD}")
    tr, q = tf.transform.translation, tf.transform.rotation
    v = np.array([tr.x, tr.y, tr.z, q.w, q.x, q.y, q.z])
    if not np.isfinite(v).all() or abs(np.linalg.norm(v[3:]) - 1) > 1e-3:
        raise RecordingError(f"{path}: {TF_STATIC}: {BUCKET_CAM_FRAME}: not a finite rigid transform")
    return quat_matrix(q), v[:3]


def _machine(state: RunState) -> Machine:
    """The machine the recording names (its metadata's machine record), else the project's."""
    raw = state.metadata.record.get("machine") if state.metadata else None
    if isinstance(raw, dict):
        return Machine.from_dict(raw, f"{state.recording}: metadata machine")
    return Machine.load()


def bucket_scans(state: RunState) -> dict[int, BucketScan] | None:
    """Estimation stage: per dig with a show, its bucket-camera frames merged in the kinematic bucket frame
    (m); None when the recording has no bucket camera."""
    path = state.recording
    extr = None
    shows: list[tuple[float, int]] = []       # (t, dig index) of each show marker
    ends: list[float] = []                    # any other marker ends a show
    frames: list[tuple[float, np.ndarray]] = []
    for m in iter_messages(path, {TF_STATIC, DIG_EVENTS, BUCKET_CAM_POINTS}):
        if m.topic == TF_STATIC:
            for tf in m.msg.transforms:
                if tf.child_frame_id == BUCKET_CAM_FRAME:
                    extr = _extrinsic(tf, path)
        elif m.topic == DIG_EVENTS:
            if m.msg.phase == SHOW:
                shows.append((m.t, int(m.msg.index)))
            else:
                ends.append(m.t)
        else:
            if m.msg.header.frame_id != BUCKET_CAM_FRAME:
                raise RecordingError(f"{path}: {BUCKET_CAM_POINTS}: frame '{m.msg.header.frame_id}', "
                                     f"expected {BUCKET_CAM_FRAME}")
            try:
                p = pointcloud2_xyz(m.msg)
            except CloudError as exc:
                raise RecordingError(f"{path}: {BUCKET_CAM_POINTS} at {m.t:.3f} s: {exc}") from None
            if (np.abs(p) > MAX_RANGE_M).any():
                raise RecordingError(f"{path}: {BUCKET_CAM_POINTS} at {m.t:.3f} s: points beyond "
                                     f"{MAX_RANGE_M:g} m of the camera: the message is corrupt")
            frames.append((m.t, p))
    if not frames:
        return None
    if extr is None:
        raise RecordingError(f"{path}: {TF_STATIC} has no transform {WORLD} -> {BUCKET_CAM_FRAME}")
    if not shows:
        raise RecordingError(f"{path}: {DIG_EVENTS}: {BUCKET_CAM_POINTS} frames but no '{SHOW}' marker says "
                             f"which dig they show")
    R, t = extr
    pro = load_proprio(path)
    lk = Linkage.from_machine(_machine(state))
    ends_a = np.sort(np.asarray(ends + [math.inf]))
    groups: dict[int, list] = {}
    for k, (ts, idx) in enumerate(shows):
        t_next = min(shows[k + 1][0] if k + 1 < len(shows) else math.inf, ends_a[np.searchsorted(ends_a, ts)])
        for tf_, p in frames:
            if ts <= tf_ < t_next:
                groups.setdefault(idx, []).append((tf_, p, k))
    out: dict[int, BucketScan] = {}
    for idx, fr in groups.items():
        pts, pose0 = [], None
        for tf_, p, _ in fr:
            sel = np.abs(pro.t - tf_) <= FRAME_WINDOW_S
            if not sel.any():
                raise RecordingError(f"{path}: no joint state within {FRAME_WINDOW_S} s of the {BUCKET_CAM_POINTS} "
                                     f"frame at {tf_:.3f} s: no bucket pose for it")
            q = lk.joint_angles(pro.strokes[sel].mean(axis=0)[None])
            T = lk.bucket_pose(q, float(np.mean(pro.swing[sel])))[0]
            if not np.isfinite(T).all():
                raise RecordingError(f"{path}: the strokes at {tf_:.3f} s are outside the linkage: no bucket pose")
            pose0 = T if pose0 is None else pose0
            pw = p @ R.T + t
            pts.append((pw - T[:3, 3]) @ T[:3, :3])
        out[idx] = BucketScan(idx, fr[0][0], np.concatenate(pts), pose0, len(fr), len({k for *_, k in fr}))
    return out


def bucket_volumes(state: RunState) -> BucketVolumes:
    """Estimation stage: the loose volume in the bucket per dig with a show (m³), accumulated over the digs."""
    mesh = state.cfg.bucket_mesh
    bucket = Bucket.load(_machine(state), mesh_path=mesh)
    name = str(mesh) if mesh is not None else "models/meshes/bucket.stl"
    scans = state.bucket_scans
    if scans is None:
        return BucketVolumes({}, name, NO_BUCKET_CAM)
    digs: dict[int, BucketEstimate] = {}
    acc: float | None = 0.0
    indices = [c.index for c in state.captures.digs] if state.captures else sorted(scans)
    for i in sorted(set(indices) | set(scans)):
        sc = scans.get(i)
        if sc is None:
            acc = None
            digs[i] = BucketEstimate(i, None, None, note="no bucket-camera frames for this dig")
            continue
        try:
            v = estimate_bucket_volume(sc.points, bucket, np.eye(4), noise_m=state.cfg.bucket_noise_m)
        except ValueError as exc:
            acc = None
            digs[i] = BucketEstimate(i, None, None, sc.frames, note=str(exc))
            continue
        if v.volume_m3 is None:
            acc = None
        elif acc is not None:
            acc += v.volume_m3
        digs[i] = BucketEstimate(i, v, acc, sc.frames, sc.pose @ v.transform,
                                 None if v.volume_m3 is not None else v.note)
    return BucketVolumes(digs, name)
