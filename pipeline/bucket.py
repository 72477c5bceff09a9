"""Bucket stages (issue 8): the bucket-camera frames of each dig's show, merged in the bucket frame that the
kinematics gives, and the loose volume in the bucket from its registration to the CAD mesh.

Each /bucket_cam/points frame goes to world through the camera's /tf_static extrinsic, then into the bucket's
body frame through the pose that the recorded LVDT strokes and swing give at that frame (perception.kinematics,
the same chain a field rig's robot_state_publisher uses), the joint states on a line
fitted over each hold (LVDT noise, amplified by the boom and arm, scattered single-sample poses by 2-6 mm).
A camera mounted on a link (the arm: its /tf_static parent is the link) sees from where that link's pose
puts it, from the same joint states, as robot_state_publisher's /tf chain would. The frames of all holds of
one show then form one scan of the bucket from several sides; the registration to the mesh corrects what the
kinematics got wrong.
"""
from __future__ import annotations

import math

import numpy as np

from perception.bucket import Bucket
from perception.bucket_volume import estimate_bucket_volume
from perception.contract import BUCKET_CAM_FRAME, BUCKET_CAM_POINTS, DIG_EVENTS, LINKS, SHOW, TF_STATIC, WORLD
from perception.kinematics import Linkage
from pipeline.reading import machine_of, static_extrinsic
from pipeline.occlusion import keep_off_machine, poser_or_note
from pipeline.recording import RecordingError
from pipeline.state import BucketEstimate, BucketScan, BucketVolumes, RunState
from pipeline.viewer import ViewLog, capture_times, downsample

MAX_GAP_S = 0.05       # a frame farther than this from its nearest joint state has no bucket pose
DEFAULT_NOISE_M = 0.003  # depth noise assumed when the recording has no bucket camera_info, m
HOLD_MARGIN_S = 0.05    # joint states this far before the first and after the last frame of a hold are averaged
SLOW_STROKE_M = 3e-3    # a hold whose strokes move more than this across its frames is not fitted by a line
SLOW_SWING_RAD = 3e-3
SLOPE_SIGNIFICANCE = 3.0  # a hold's fitted slope below this many standard errors is taken as none (a still bucket)
MOUNT_LINKS = LINKS[1:]  # links whose pose the kinematics gives (house: the swing alone, not a mount here)
NO_BUCKET_CAM = f"no bucket camera in the recording (no {BUCKET_CAM_POINTS} frames): no bucket volumes"


def bucket_scans(state: RunState) -> dict[int, BucketScan] | None:
    """Estimation stage: per dig with a show, its bucket-camera frames (read by the captures stage) merged in
    the kinematic bucket frame (m); None when the recording has no bucket camera, {} when it has no usable joint
    states."""
    path = state.recording
    b = state.captures.bucket if state.captures is not None else None
    if b is None:
        return None
    if b.extrinsic is None:
        raise RecordingError(f"{path}: {TF_STATIC} has no transform {WORLD} -> {BUCKET_CAM_FRAME}")
    R, t = static_extrinsic(b.extrinsic, path, (WORLD, *MOUNT_LINKS))
    parent, frames, fx = b.extrinsic.header.frame_id, b.frames, b.fx
    pro = state.captures.joints
    if pro is None:  # no pose for the bucket without the joint states: bucket_volumes says so
        return {}
    shows = [(te, idx) for te, idx, phase in pro.events if phase == SHOW]  # (t, dig index) of each show marker
    ends = [te for te, _, phase in pro.events if phase != SHOW]             # any other marker ends a show
    if not shows:
        raise RecordingError(f"{path}: {DIG_EVENTS}: {BUCKET_CAM_POINTS} frames but no '{SHOW}' marker says "
                             f"which dig they show")
    lk = Linkage.from_machine(machine_of(state))
    # the arm, its cylinder and the links stand between an arm-mounted (or post) camera and the bucket: their
    # points would enter the registration as bucket
    poser = poser_or_note(state, pro, exclude=(LINKS[-1],))[0] if state.cfg.self_filter else None
    sd = state.cfg.bucket_disparity_sigma_px / ((fx or np.inf) * state.cfg.bucket_baseline_m)
    ends_a = np.sort(np.asarray(ends + [math.inf]))
    groups: dict[int, list] = {}
    for k, (ts, idx) in enumerate(shows):
        t_next = min(shows[k + 1][0] if k + 1 < len(shows) else math.inf, ends_a[np.searchsorted(ends_a, ts)])
        for tf_, p in frames:
            if ts <= tf_ < t_next:
                groups.setdefault(idx, []).append((tf_, p, k))
    out: dict[int, BucketScan] = {}
    # the bucket's box in its frame: which points are the bucket's (for the noise estimate), not the ground's
    lo, hi = (np.asarray(b) for b in Bucket.load(machine_of(state), mesh_path=state.cfg.bucket_mesh).mesh.bounds)
    for idx, fr in groups.items():
        pts, views, depth, pose0 = [], [], [], None
        for k in sorted({k for *_, k in fr}):
            times = np.array([tf_ for tf_, _, kk in fr if kk == k])
            qs = _hold_joints(pro, times, path)
            poses = _poses(lk, LINKS[-1], qs, times, path)  # the bucket link
            # a camera on a link sees from where the link's pose (the /tf chain, from the same joints) puts it
            cams = _poses(lk, parent, qs, times, path) if parent != WORLD else None
            for j, ((tf_, p, _), T) in enumerate(zip([f for f in fr if f[2] == k], poses)):
                Rc, tc = (R, t) if cams is None else (cams[j][:3, :3] @ R, cams[j][:3, :3] @ t + cams[j][:3, 3])
                pose0 = T if pose0 is None else pose0
                pw = p @ Rc.T + tc
                keep = keep_off_machine(poser, pw, tc, tf_, state.cfg.bucket_self_filter_margin_m,
                                        p[:, 2] ** 2 * sd)
                pw, p = pw[keep], p[keep]
                pts.append((pw - T[:3, 3]) @ T[:3, :3])
                views.append(np.broadcast_to((tc - T[:3, 3]) @ T[:3, :3], (len(p), 3)))
                depth.append(p[:, 2])
        noise, P = None, np.concatenate(pts)
        if fx is not None and fx > 0:
            near = np.all((P > lo - 0.1) & (P < hi + 0.1), axis=1)  # the bucket's points, not the ground behind
            if near.any():
                z = float(np.median(np.concatenate(depth)[near]))
                noise = z * z * state.cfg.bucket_disparity_sigma_px / (fx * state.cfg.bucket_baseline_m)
        out[idx] = BucketScan(idx, fr[0][0], P, pose0, len(fr), len({k for *_, k in fr}),
                              np.concatenate(views), noise,
                              None if parent == WORLD else state.cfg.bucket_link_prior_m)
    return out


def _hold_joints(pro, times: np.ndarray, path) -> np.ndarray:
    """(F, 4) strokes and swing (m, rad) at each frame time of one hold (s): a straight line through the joint
    states around the hold while the bucket holds about still (flat where the noise explains its slope), else
    interpolated at each frame.

    Why: LVDT noise of 0.1 mm on the boom and arm reaches the bucket amplified by their levers, so poses
    from single samples scattered the frames of one hold by 2-6 mm; averaging HOLD_MARGIN_S's samples
    brings that down by their square root. A bucket moving faster is followed sample by sample instead. A sag
    whose slope stays within SLOPE_SIGNIFICANCE standard errors (about 0.8 mm/s with 0.1 mm LVDTs over a 0.24 s
    window) is taken as none: the hold's end frames are then off by up to ~0.06 mm of stroke, about what the
    mean's own noise leaves.
    """
    for tf_ in times:
        k = int(np.searchsorted(pro.t, tf_))
        gap = min(abs(pro.t[min(k, len(pro.t) - 1)] - tf_), abs(pro.t[max(k - 1, 0)] - tf_))
        if gap > MAX_GAP_S:
            raise RecordingError(f"{path}: no joint state within {MAX_GAP_S} s of the {BUCKET_CAM_POINTS} "
                                 f"frame at {tf_:.3f} s: no bucket pose for it")
    t0, t1 = times.min() - HOLD_MARGIN_S, times.max() + HOLD_MARGIN_S
    w = (pro.t >= t0) & (pro.t <= t1)
    q = np.column_stack([pro.strokes[w], pro.swing[w]])
    if w.sum() >= 4:
        tm = float(pro.t[w].mean())
        tt = pro.t[w] - tm
        slope = (tt @ (q - q.mean(0))) / max(float(tt @ tt), 1e-12)
        moved = np.abs(slope) * (t1 - t0)
        if np.all(moved[:-1] < SLOW_STROKE_M) and moved[-1] < SLOW_SWING_RAD:
            # a slope within SLOPE_SIGNIFICANCE standard errors is the noise's: fitted, it tilted the frames at
            # the hold's ends against each other by ~0.1 deg on a bucket held still
            res = q - q.mean(0) - tt[:, None] * slope
            se = np.sqrt((res ** 2).sum(0) / max(len(tt) - 2, 1) / max(float(tt @ tt), 1e-12))
            slope = np.where(np.abs(slope) > SLOPE_SIGNIFICANCE * se, slope, 0.0)
            return q.mean(0) + (times - tm)[:, None] * slope
    return np.column_stack([np.interp(times, pro.t, pro.strokes[:, j]) for j in range(pro.strokes.shape[1])]
                           + [np.interp(times, pro.t, pro.swing)])


def _poses(lk: Linkage, link: str, qs: np.ndarray, times: np.ndarray, path) -> np.ndarray:
    """(F, 4, 4) link -> world of strokes and swing qs (F, 4); strokes outside the linkage are an error."""
    T = lk.link_pose(link, lk.joint_angles(qs[:, :-1]), qs[:, -1])
    bad = ~np.isfinite(T).all(axis=(1, 2))
    if bad.any():
        raise RecordingError(f"{path}: the strokes at {times[bad][0]:.3f} s are outside the linkage: "
                             "no bucket pose")
    return T


def bucket_volumes(state: RunState) -> BucketVolumes:
    """Estimation stage: the loose volume in the bucket per dig with a show (m³), accumulated over the digs."""
    mesh = state.cfg.bucket_mesh
    bucket = Bucket.load(machine_of(state), mesh_path=mesh)
    name = str(mesh) if mesh is not None else "models/meshes/bucket.stl"
    scans = state.bucket_scans
    if scans is None:
        return BucketVolumes({}, name, NO_BUCKET_CAM)
    if not scans and state.captures is not None and state.captures.joints is None:
        why = (state.captures.self_filter_note or "").removeprefix("no self-filter: ") or "none recorded"
        return BucketVolumes({}, name, f"no usable joint states ({why}): the bucket cannot be posed for its scans, "
                                       f"no bucket volume")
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
            noise = state.cfg.bucket_noise_m or sc.noise_m or DEFAULT_NOISE_M
            v = estimate_bucket_volume(sc.points, bucket, np.eye(4), noise_m=noise, viewpoints=sc.viewpoints,
                                       prior_m=sc.prior_m)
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


def view_bucket_scans(state: RunState, v: ViewLog) -> None:
    """View hook: each dig's merged bucket-camera scan in world, at its first frame's pose."""
    for i, s in sorted(state.bucket_scans.items()):
        p, _ = downsample(s.points, v.max_points)
        v.log(f"{WORLD}/estimate/bucket_scan", v.rr.Points3D(p @ s.pose[:3, :3].T + s.pose[:3, 3],
                                                             colors=[40, 200, 240], radii=0.003), t=s.t)


def view_bucket_volumes(state: RunState, v: ViewLog) -> None:
    """View hook: the CAD bucket at each registered pose, and each dig's bucket volume."""
    rr, bv, scans = v.rr, state.bucket_volumes, state.bucket_scans or {}
    if state.captures is not None:
        _, t_of, _ = capture_times(state)
        v.dig_points("dig/bucket_volume/estimate",
                     [(scans[i].t if i in scans else t_of.get(i), e.volume_m3) for i, e in bv.digs.items()],
                     "bucket_volume estimate (m3, that dig's load)")
    posed = [(scans[i].t, np.asarray(e.pose, float)) for i, e in sorted(bv.digs.items())
             if e.pose is not None and i in scans]
    if not posed:
        return
    try:
        from perception.bucket import load_mesh
        mesh = load_mesh(bv.mesh)
    except (ValueError, OSError) as exc:
        v.notes.append(f"bucket mesh not drawn ({exc})")
        return
    v.log(f"{WORLD}/estimate/bucket/mesh", rr.Mesh3D(vertex_positions=np.asarray(mesh.vertices),
                                                     triangle_indices=np.asarray(mesh.faces),
                                                     albedo_factor=[120, 200, 255, 160]), static=True)
    for t, T in posed:
        v.log(f"{WORLD}/estimate/bucket", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]), t=t)
