"""Soil class per terrain segment from the reference capture's left image (paper §5.4, §6.4.4).

Estimation stage `soil_classes`: the segments are the recording's scenario segments (`scenario_config` →
`terrain.segments`, named `segment_<k>` as truth.json names them; their materials are never read) or, for a
field log, `MonitorConfig.segments` ({"name", "x": [min, max], "y": [min, max]} boxes or {"name", "polygon"}).
Each segment's outline, at the ground height the reference cloud measures inside it, is projected into the
first left image of the reference burst (`/stereo/left/image_raw`, K from `/stereo/left/camera_info`, the
extrinsic from `/tf_static`), less what hides its ground (only the pixels of the reference points inside it and
near that height: the machine's points are filtered out, a pile's stand above it); square windows that lie
wholly inside the segment's image area (a few pixels in from its edge, later segments cut out: they win, as in
the scenario) and span MIN_WINDOW_GROUND_M of its ground at least are classified by the soil CNN and their
probabilities averaged: `cnn_class`, `cnn_confidence`.
A segment the camera does not see gets a note.
Scoring stage `soil_truth`: each segment's material from truth.json's `segments`, only with a truth file.
"""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from perception.contract import STEREO_FRAME, STEREO_IMAGE, STEREO_INFO, TF_STATIC, WORLD
from perception.heightmap import Grid
from perception.occlusion import CameraModel
from perception.volume import polygon_mask
from pipeline.recording import RecordingError, iter_messages
from pipeline.state import RunState, SegmentClass, SoilClasses

WINDOW_PX = 64      # the largest window (the shipped model's input size), unless MIN_WINDOW_GROUND_M needs more
MIN_WINDOW_PX = 20  # a segment whose image area holds no square this large is not classified
EDGE_PX = 3         # windows keep this far inside a segment's projected outline
MAX_WINDOWS = 24
# m: the least ground a window spans (its side times the ground sampling distance at its points' depth). The
# CNN's training crops (experiments/soil_dataset.py) are 64 px at 0.005-0.014 m/px: 0.32 m of ground or more.
# A smaller window, resized to the CNN's 64 px, shows a texture magnified beyond any it saw. Measured on 13
# twin recordings (4 layouts of six segments, 9 occlusion layouts): with windows of whatever size the area held
# (20-64 px, 0.09-0.55 m), 20 of 58 dig footprints were classified wrong, 17 of them a natural ground read as
# the sand+soil mixture, and 1 of 22 map segments; with this floor, where the ground offers it, 4 of 58
# footprints (3 of them unsure, <= 0.69) and none of 21 map segments. Sand and soil read right at any size.
MIN_WINDOW_GROUND_M = 0.32
FOOTPRINT_ABOVE_M = 0.1  # m: a reference point this far above its area's ground (a dig footprint's median, a
# terrain segment's) is not that ground


def _segments(state: RunState) -> tuple[list[tuple[str, np.ndarray]], str | None]:
    """(name, (N, 2) polygon) per segment, from the configuration or the recording's scenario."""
    given = state.cfg.segments
    where = "segments (configuration)"
    if given is None:
        sc = state.metadata.record.get("scenario_config") if state.metadata else None
        given = ((sc or {}).get("terrain") or {}).get("segments") if isinstance(sc, dict) else None
        given = [{"name": f"segment_{k}", **{a: s.get(a) for a in ("x", "y")}} for k, s in enumerate(given or [])
                 if isinstance(s, dict)]
        where = f"{state.recording}: metadata scenario_config.terrain.segments"
        if not given:
            return [], "no terrain segments in the recording's scenario and none configured"
    out = []
    for k, s in enumerate(given):
        try:
            name = str(s.get("name", f"segment_{k}"))
            if s.get("polygon") is not None:
                p = np.asarray(s["polygon"], float)
            else:
                (x0, x1), (y0, y1) = np.asarray(s["x"], float), np.asarray(s["y"], float)
                p = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        except (TypeError, ValueError, KeyError, AttributeError):
            raise RecordingError(f"{where}[{k}]: expected {{name, x: [min, max], y: [min, max]}} or "
                                 "{name, polygon: [[x, y], ...]} in m") from None
        if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3 or not np.isfinite(p).all():
            raise RecordingError(f"{where}[{k}]: expected at least 3 finite [x, y] points")
        out.append((name, p))
    return out, None


def reference_image(path: Path, t_ref: float):
    """(image (H, W, 3) uint8, K (3, 3), R world<-optical, t) of the first left image at or after t_ref s;
    None where the recording has no images (a field log may carry clouds only)."""
    from pipeline.reading import quat_matrix
    extr = K = None
    for m in iter_messages(path, {TF_STATIC, STEREO_INFO, STEREO_IMAGE}):
        if m.topic == TF_STATIC:
            for tf in m.msg.transforms:
                if tf.child_frame_id == STEREO_FRAME and tf.header.frame_id == WORLD:
                    tr = tf.transform.translation
                    extr = (quat_matrix(tf.transform.rotation), np.array([tr.x, tr.y, tr.z]))
        elif m.t + 1e-9 < t_ref:
            continue
        elif m.topic == STEREO_INFO:
            K = np.asarray(m.msg.k, float).reshape(3, 3)
        elif K is not None and extr is not None:
            msg = m.msg
            if msg.encoding != "rgb8":
                raise RecordingError(f"{path}: {STEREO_IMAGE}: encoding '{msg.encoding}', expected rgb8")
            h, w, step = int(msg.height), int(msg.width), int(msg.step)
            data = np.asarray(msg.data, np.uint8)
            if step < 3 * w or len(data) < step * h:
                raise RecordingError(f"{path}: {STEREO_IMAGE} at {m.t:.3f} s: {len(data)} bytes for {w}x{h} rgb8")
            img = data[:step * h].reshape(h, step)[:, :3 * w].reshape(h, w, 3)
            return img, K, extr[0], extr[1]
    return None


def _project(poly_xy: np.ndarray, z: float, K, R, t) -> np.ndarray | None:
    """(M, 2) pixel outline of a world polygon at height z (edges densified); None if any of it is behind."""
    pts = []
    for a, b in zip(poly_xy, np.roll(poly_xy, -1, 0)):
        for s in np.linspace(0, 1, 16, endpoint=False):
            pts.append(a + s * (b - a))
    p = np.column_stack([np.array(pts), np.full(len(pts), z)])
    u, v, front = CameraModel(t, R, K, None, None).pixels(p, 0.05)   # R is world <- optical
    return np.column_stack([u, v]) if front.all() else None


def _floor_px(depth_m: np.ndarray, fx: float, min_window_m: float = MIN_WINDOW_GROUND_M) -> int:
    """The side in px a window needs to span min_window_m (m) of ground at the median of the depths (m, along
    the optical axis) of the points it shows, fx the focal length in px; MIN_WINDOW_PX without points."""
    d = np.asarray(depth_m, float)
    return int(math.ceil(min_window_m * float(fx) / float(np.median(d)))) if d.size else MIN_WINDOW_PX


def _optical_depth(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,) depth along the optical axis, m, of (N,3) world points (R world <- optical, t the camera, m)."""
    return (points - t) @ R[:, 2]


def _windows(mask: np.ndarray, max_windows: int = MAX_WINDOWS, min_px: int = MIN_WINDOW_PX,
             max_px: int | None = None) -> tuple[int, list[tuple[int, int]]]:
    """(side, top-left corners) of up to max_windows square windows wholly inside mask, none under min_px, none
    over max_px (default the larger of WINDOW_PX and min_px; the CNN resizes them to its input)."""
    from scipy.ndimage import distance_transform_cdt
    d = distance_transform_cdt(np.pad(mask, 1), metric="chessboard")[1:-1, 1:-1]  # square half-sides
    side = int(min(max(WINDOW_PX, min_px) if max_px is None else max_px, 2 * d.max() - 1))
    if side < max(min_px, MIN_WINDOW_PX):
        return side, []
    r = side // 2
    ok = d >= (side + 1) // 2 + (0 if side % 2 else 1)   # a side x side square centred here fits
    vv, uu = np.nonzero(ok)
    step = max(side // 2, 1)
    keep = {}
    for v, u in zip(vv, uu):
        keep.setdefault((v // step, u // step), (v - r, u - r))
    corners = [c for c in sorted(keep.values()) if c[0] >= 0 and c[1] >= 0
               and mask[c[0]:c[0] + side, c[1]:c[1] + side].all()]
    if len(corners) > max_windows:
        corners = [corners[int(k)] for k in np.linspace(0, len(corners) - 1, max_windows).round()]
    return side, corners


def soil_classes(state: RunState) -> SoilClasses:
    """Estimation stage: the CNN class of every segment in the reference capture's left image."""
    from scipy.ndimage import binary_dilation, binary_erosion
    from perception.soil_cnn import SoilClassifier, SoilCnnError
    segs, note = _segments(state)
    weights = state.cfg.soil_weights
    try:
        clf = SoilClassifier.load(weights)
    except SoilCnnError as exc:
        if weights is not None:   # a file the user named: an error of the run
            raise RecordingError(str(exc)) from None
        return SoilClasses([], None, [], {}, f"no soil classification: {exc}")
    info = {k: clf.info[k] for k in ("heldout", "colour_baseline", "input_size") if k in clf.info}
    wname = str(weights) if weights is not None else "models/soil_cnn.pt (shipped)"
    if not segs:
        return SoilClasses([], wname, clf.classes, info, note)
    ref_points, got = _reference_in_world(state)
    if got is None:
        return SoilClasses([SegmentClass(n, p.tolist(), None, None, None, note="no left image in the recording")
                            for n, p in segs], wname, clf.classes, info, f"no {STEREO_IMAGE} in the recording")
    img, K, R, t = got
    h, w = img.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    ground = np.median(ref_points[:, 2]) if len(ref_points) else 0.0
    pixel_of = _point_pixels(ref_points, K, R, t, w, h)
    depth = _optical_depth(ref_points, R, t)
    masks, need = [], []
    for name, p in segs:
        inside = polygon_mask(ref_points[:, 0], ref_points[:, 1], p) if len(ref_points) else np.zeros(0, bool)
        # windows spanning MIN_WINDOW_GROUND_M of the segment's ground at least (its points' median depth)
        need.append(_floor_px(depth[inside] if inside.sum() >= 10 else depth, K[0][0]))
        z = float(np.median(ref_points[inside, 2])) if inside.sum() >= 10 else float(ground)
        outline = _project(p, z, K, R, t)
        m = np.zeros((h, w), bool) if outline is None else polygon_mask(uu + 0.0, vv + 0.0, outline)
        if inside.sum() >= 10:
            # what the camera saw of that ground: the outline projected classified whatever hid it (the parked
            # arm and bucket over a near segment read as the sand+soil mixture)
            m &= _ground_area(pixel_of, inside & (ref_points[:, 2] <= z + FOOTPRINT_ABOVE_M), h, w, erode=False)
        masks.append(m)
    out = []
    hit = img.any(axis=2)   # black: no ground hit
    for k, (name, p) in enumerate(segs):
        m = masks[k] & hit
        for later in masks[k + 1:]:   # later segments win where they overlap
            m &= ~binary_dilation(later, iterations=EDGE_PX)
        out.append(_classified(clf, img, name, p.tolist(), binary_erosion(m, iterations=EDGE_PX), min_px=need[k]))
    return SoilClasses(out, wname, clf.classes, info, note)


def _point_pixels(points: np.ndarray, K, R, t, w: int, h: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, v, on_image) integer pixels of (N,3) world points in the camera (R world <- optical, t)."""
    pu, pv, front = CameraModel(t, R, K, w, h).pixels(points, 0.05)
    u = np.where(front, np.floor(np.nan_to_num(pu) + 0.5), -1).astype(np.int64)   # pixel centres at integers
    v = np.where(front, np.floor(np.nan_to_num(pv) + 0.5), -1).astype(np.int64)
    return u, v, front & (u >= 0) & (u < w) & (v >= 0) & (v < h)


def _ground_area(pixel_of, sel: np.ndarray, h: int, w: int, erode: bool = True) -> np.ndarray:
    """(h, w) bool: the pixels of the selected points, their gaps closed (the points sample the pixels sparsely
    where the ground is far), kept EDGE_PX inside their edge where `erode`."""
    from scipy.ndimage import binary_closing, binary_erosion
    u, v, on_image = pixel_of
    sel = sel & on_image
    m = np.zeros((h, w), bool)
    m[v[sel], u[sel]] = True
    if not sel.any():
        return m
    m = binary_closing(m, iterations=2)
    return binary_erosion(m, iterations=EDGE_PX) if erode else m


def _classified(clf, img: np.ndarray, name: str, polygon: list, m: np.ndarray,
                max_windows: int = MAX_WINDOWS, min_px: int = MIN_WINDOW_PX) -> SegmentClass:
    """The CNN's class of the image area m ((H, W) bool): up to max_windows square windows wholly inside it,
    none under min_px, probabilities averaged."""
    sc, crops = _unclassified(img, name, polygon, m, max_windows, min_px)
    return _with_probabilities(sc, clf, clf.probabilities(crops)) if crops else sc


def _unclassified(img: np.ndarray, name: str, polygon: list, m: np.ndarray, max_windows: int,
                  min_px: int = MIN_WINDOW_PX, max_px: int | None = None) -> tuple[SegmentClass, list[np.ndarray]]:
    """(the segment without a class yet, with its image box, window count and size, or the note why it has
    none; its window crops)."""
    if not m.any():
        return SegmentClass(name, polygon, None, None, None, note="not in the camera's view"), []
    box = [int(np.nonzero(m.any(0))[0][0]), int(np.nonzero(m.any(1))[0][0]),
           int(np.nonzero(m.any(0))[0][-1]) + 1, int(np.nonzero(m.any(1))[0][-1]) + 1]
    side, corners = _windows(m, max_windows, min_px, max_px)
    if not corners:
        need = f", {min_px} px needed" if min_px > MIN_WINDOW_PX else ""
        return SegmentClass(name, polygon, None, None, None, image_box=box,
                            note=f"too small in the image (largest square {max(side, 0)} px{need})"), []
    return (SegmentClass(name, polygon, None, None, None, len(corners), side, box),
            [img[v:v + side, u:u + side] for v, u in corners])


def _with_probabilities(sc: SegmentClass, clf, probs: np.ndarray) -> SegmentClass:
    """The segment with the class of its windows' (K, classes) probabilities, averaged."""
    mean = probs.mean(0)
    c = int(mean.argmax())
    return replace(sc, cnn_class=clf.classes[c], cnn_confidence=float(mean[c]),
                   probabilities={n: float(v) for n, v in zip(clf.classes, mean)})


FOOTPRINT_GROW_M = (0.0, 0.1, 0.2, 0.4)  # m: the cut, else the ground this far around it
FOOTPRINT_WINDOWS = 8    # windows a dig's ground is classified from (a swell, not a segment's report)


def _reference_in_world(state: RunState):
    """(the reference capture's (N,3) points in world (the mount's mean, RunState.reference_to_world), the
    reference image as reference_image gives it with its camera moved likewise, or None)."""
    M = state.reference_to_world()
    points = state.reference_points()
    got = reference_image(state.recording, state.captures.reference.t)
    if got is not None:
        img, K, R, t = got
        got = img, K, M[:3, :3] @ R, M[:3, :3] @ t + M[:3, 3]
    return points, got


View = tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None]


def capture_in_world(state: RunState, index: int) -> View | None:
    """(the capture after dig `index`'s (N,3) points in world, m, through its registration onto the reference;
    its first left image as reference_image gives it (image, K, R world<-optical, t m) with its camera moved
    likewise), or None where that capture, an accepted registration of it, or its image is missing (a rejected
    alignment would place the wrong ground under the image: none is better)."""
    c = next((c for c in state.captures.digs if c.index == index), None)
    try:
        check = state.registration[index]
        M = state.capture_to_world(index) if check.accepted else None
    except (KeyError, IndexError, TypeError, AttributeError):
        return None
    if c is None or M is None or not len(c.points):
        return None
    got = reference_image(state.recording, c.t)
    if got is None:
        return None
    img, K, R, t = got
    return c.points @ M[:3, :3].T + M[:3, 3], (img, K, M[:3, :3] @ R, M[:3, :3] @ t + M[:3, 3])


def footprint_classes(state: RunState, footprints: dict[int, np.ndarray]) -> tuple[dict[int, SegmentClass], str | None]:
    """Per dig, the soil CNN's class of the ground its bucket cut (footprints: (ny, nx) bool cells of the
    region's grid), in the reference capture's first left image; ({}, why) without weights or images. Where a
    pile or the trench's own wall hides the cut, the ground around it (a layer is wider than a cut)."""
    return ground_classes(state, footprints, state.region.grid, "dig", FOOTPRINT_WINDOWS, FOOTPRINT_GROW_M,
                          strict=False)


def ground_classes(state: RunState, areas: dict[int, np.ndarray], grid: Grid, label: str,
                   max_windows: int = MAX_WINDOWS, grow_m: tuple[float, ...] = (0.0,),
                   min_window_m: float = MIN_WINDOW_GROUND_M, strict: bool = True, view: View | None = None
                   ) -> tuple[dict[int, SegmentClass], str | None]:
    """Per key, the soil CNN's class of the ground of its cells (areas: (ny, nx) bool cells of `grid`,
    perception.heightmap.Grid) in the reference capture's first left image, named f"{label} {key}"; ({}, why)
    without weights or images. The image area is the pixels of the reference points that fell in those cells
    and near their ground: what the camera saw of that ground, not a pile or the machine in front of it (the
    cells' outline projected would classify whatever hides it). Its windows span min_window_m of ground or more
    (the side in px times the ground sampling distance at its points' median depth, m/px): the least the
    CNN's training crops span (MIN_WINDOW_GROUND_M). Where the cells hold none, the cells grown by each of
    grow_m (m) in turn; where none of those does either, not strict: the largest windows any of them holds
    (MIN_WINDOW_PX or more), which tell sand and soil well but not the natural grounds from the mixture.
    view: (points in world, (image, K, R, t)) of another capture (capture_in_world), default the reference's."""
    from scipy.ndimage import binary_dilation
    from perception.heightmap import cell_index
    from perception.soil_cnn import SoilClassifier, SoilCnnError
    if not areas:
        return {}, None
    try:
        clf = SoilClassifier.load(state.cfg.soil_weights)
    except SoilCnnError as exc:
        if state.cfg.soil_weights is not None:
            raise RecordingError(str(exc)) from None
        return {}, f"no soil classifier ({exc})"
    if view is None and not len(state.captures.reference.points):   # before the image is read
        return {}, "no points in the reference capture"
    ref_points, got = _reference_in_world(state) if view is None else view
    if got is None:
        return {}, f"no {STEREO_IMAGE} at the reference capture"
    img, K, R, t = got
    h, w = img.shape[:2]
    pixel_of = _point_pixels(ref_points, K, R, t, w, h)
    j, i, inside = cell_index(grid, ref_points[:, :2])
    depth = _optical_depth(ref_points, R, t)

    def area(cells: np.ndarray) -> tuple[np.ndarray, float, int]:
        """(the image area of the cells' ground, its ground sampling distance m/px, the floor in px)."""
        sel = pixel_of[2] & inside & cells[j, i]
        if sel.sum() >= 10:
            sel &= ref_points[:, 2] <= np.median(ref_points[sel, 2]) + FOOTPRINT_ABOVE_M
        gsd = float(np.median(depth[sel])) / float(K[0][0]) if sel.any() else math.inf
        return _ground_area(pixel_of, sel, h, w), gsd, _floor_px(depth[sel], K[0][0], min_window_m)

    out, crops = {}, {}
    for k, cells in areas.items():
        best = None   # (ground span m, the class, its crops) of the largest windows below the floor
        for grow in grow_m:
            near = cells if grow == 0 else binary_dilation(cells, iterations=max(int(round(grow / grid.cell)), 1))
            m, gsd, need = area(near)
            name = f"{label} {k}" + (f" (within {grow} m)" if grow else "")
            out[k], crops[k] = _unclassified(img, name, [], m, max_windows, need)
            if crops[k]:
                break
            if not strict:   # the largest windows it holds, up to the floor
                sc, cr = _unclassified(img, name, [], m, max_windows, MIN_WINDOW_PX, max(WINDOW_PX, need))
                if cr and (best is None or sc.window_px * gsd > best[0]):
                    best = (sc.window_px * gsd, sc, cr)
        if not crops[k] and best is not None:
            out[k], crops[k] = best[1], best[2]
    todo = [k for k in out if crops[k]]
    if todo:   # one batch for every area's windows
        probs = clf.probabilities([c for k in todo for c in crops[k]])
        at = np.cumsum([0] + [len(crops[k]) for k in todo])
        for n, k in enumerate(todo):
            out[k] = _with_probabilities(out[k], clf, probs[at[n]:at[n + 1]])
    return out, None


def soil_truth(state: RunState) -> dict[str, str]:
    """Scoring stage: the material of each segment by name, from truth.json's `segments` ({} if it has none)."""
    try:
        data = json.loads(state.truth_path.read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{state.truth_path}: cannot read the truth file ({exc.__class__.__name__})") from None
    segs = data.get("segments") if isinstance(data, dict) else None
    out = {}
    for k, s in enumerate(segs or []):
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or not isinstance(s.get("material"), str):
            raise RecordingError(f"{state.truth_path}: segments[{k}]: expected {{name, material, ...}}")
        out[s["name"]] = s["material"]
    return out
