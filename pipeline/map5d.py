"""The 5D map stages (issue 10; paper §5, §6.4): x, y, z, LiDAR intensity and the force index on one grid,
segmented and classified, exported as LAS and PLY.

Estimation stage `map5d`:
- `/lidar/points` scans (x, y, z, intensity in the `lidar` frame of `/tf_static`) go to world through the
  extrinsic (the registration table supports the extrinsic alone for the fixed LiDAR: README);
- the scans within `map5d_window_s` after the reference capture make the reference map (the ground before
  the digs), those after the last capture the final map (perception.map5d: elevation, count, variance,
  intensity corrected for range and incidence);
- per dig, the force index (perception.force_index: eq. 14 at the lowest tip point of penetrate/drag/curl,
  from the LVDT strokes and the bucket cylinder's pressures) goes to the cells the bucket's edge swept in
  those phases;
- the final map's intensity layer is clustered into segments; each gets its intensity, force index and dig
  depth (the reference surface minus the lowest dug cell), the soil CNN's class (a classified terrain
  segment's where one holds most of it, else its own ground's in the reference image or, where that shows
  too little of it, in the first capture after a dig that shows it undug), and a material from intensity
  alone and from the fused layers.
Output stage `map5d_files`: map5d.las (LAS 1.4, extra dimensions force_index and soil_class) and map5d.ply.
Scoring stage `map5d_truth`: each segment's true material, the majority of truth_terrain.npz's final top
material over its cells.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from models import MATERIALS_YAML
from perception import force_index as fi
from perception import map5d as m5
from perception.contract import (CHAMBERS, CYLINDERS, DIG_EVENTS, FORCE_INDEX_CYLINDER, LIDAR_FRAME,
                                 LIDAR_INTENSITY_REF, LIDAR_POINTS, TF_STATIC, WORLD)
from perception.export5d import grid_to_points, write_las, write_ply
from perception.kinematics import Linkage
from perception.volume import polygon_mask
from pipeline.clouds import CloudError, pointcloud2_fields
from pipeline.reading import machine_of, static_extrinsic
from pipeline.occlusion import keep_off_machine, machine_poser
from pipeline.recording import RecordingError, iter_messages, load_proprio
from pipeline.scoring import read_truth_terrain
from pipeline.state import DigForce, Map5D, RunState, Segment5D
from pipeline.viewer import ViewLog, capture_times, colormap, map_image, value_range

MATERIALS = MATERIALS_YAML  # the material table: reflectivity, Table 3's force index
DEFAULT_REF_RANGE_M = 3.0  # a VLP-16's intensity holds up to about 3 m before it falls off as 1/r^2
NO_LIDAR = f"no LiDAR in the recording (no {LIDAR_POINTS} scans): no 5D map"


def _ref_range(state: RunState) -> float:
    """The LiDAR's intensity reference range (m): configured, else the recording's metadata, else 3 m."""
    if state.cfg.lidar_ref_range_m is not None:
        return float(state.cfg.lidar_ref_range_m)
    v = state.metadata.record.get(LIDAR_INTENSITY_REF) if state.metadata else None
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) and v > 0 else DEFAULT_REF_RANGE_M


def _scans(state: RunState):
    """(extrinsic, [(t, xyz lidar frame, intensity)]) of the recording's LiDAR; no scans: (None, [])."""
    path = state.recording
    extr, scans = None, []
    marked: dict[float, int] = {}   # a marker's stamp -> the file position of the last marker with it
    written: list[int] = []         # each scan's file position
    for seq, m in enumerate(iter_messages(path, {TF_STATIC, LIDAR_POINTS, DIG_EVENTS}, frozenset({DIG_EVENTS}))):
        if m.topic == DIG_EVENTS:
            marked[m.t] = seq
            continue
        if m.topic == TF_STATIC:
            for tf in m.msg.transforms:
                if tf.child_frame_id == LIDAR_FRAME:
                    extr = static_extrinsic(tf, path)
            continue
        if m.msg.header.frame_id != LIDAR_FRAME:
            raise RecordingError(f"{path}: {LIDAR_POINTS}: frame '{m.msg.header.frame_id}', expected {LIDAR_FRAME}")
        try:
            f = pointcloud2_fields(m.msg, ("intensity",))
        except CloudError as exc:
            raise RecordingError(f"{path}: {LIDAR_POINTS} at {m.t:.3f} s: {exc}") from None
        ok = np.isfinite(f["intensity"])
        scans.append((m.t, f["xyz"][ok], f["intensity"][ok]))
        written.append(seq)
    if scans and extr is None:
        raise RecordingError(f"{path}: {TF_STATIC} has no transform {WORLD} -> {LIDAR_FRAME}")
    # a scan of the tick a marker is stamped with, written before it, shows the world before it (the twin settles
    # the soil at a capture's instant): it is just before the marker, out of the capture's window
    for k, ((ts, p, inten), at) in enumerate(zip(scans, written)):
        if at < marked.get(ts, -1):
            scans[k] = (float(np.nextafter(ts, -math.inf)), p, inten)
    return extr, scans


def _build(grid_box, cell: float, scans, extr, t0: float, window: float, ref_range: float, keep=None):
    """A Grid5D of the scans within [t0, t0 + window] s, and how many there were; keep(world points, origin,
    t) -> bool mask drops the machine's returns first."""
    (x0, x1), (y0, y1) = grid_box
    g = m5.make_grid((x0, x1), (y0, y1), cell)
    R, t = extr
    n = 0
    for ts, p, inten in scans:
        if t0 <= ts <= t0 + window and len(p):
            pw = p @ R.T + t
            k = np.ones(len(pw), bool) if keep is None else keep(pw, t, ts)
            m5.accumulate_scan(g, pw[k], inten[k], t, ref_range)
            n += 1
    return g, n


def swept_cells(g, tip_xy: np.ndarray, half_width: float) -> np.ndarray:
    """(ny, nx) bool: map cells whose centre lies within half_width (m) of the tip's path (K,2) m."""
    X, Y = g.grid.centres()
    c = np.column_stack([X.ravel(), Y.ravel()])
    out = np.zeros(len(c), bool)
    if len(tip_xy) == 1:
        return (np.hypot(*(c - tip_xy[0]).T) <= half_width).reshape(X.shape)
    for a, b in zip(tip_xy[:-1], tip_xy[1:]):
        ab = b - a
        u = np.clip(((c - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
        out |= np.hypot(*(c - a - u[:, None] * ab).T) <= half_width
    return out.reshape(X.shape)


def _forces(state: RunState, g) -> dict[int, DigForce]:
    """Per dig: the force index and the cells its bucket swept, into the map's force_index layer (g None: no
    map, the forces alone)."""
    try:
        pro = state.captures.joints if state.captures and state.captures.joints is not None else None
        if pro is None or len(pro.pressure) < 2 * len(CYLINDERS):  # read with the captures, in the same pass
            pro = load_proprio(state.recording)
    except RecordingError as exc:
        return {c.index: DigForce(c.index, None, None, None, None, note=str(exc)) for c in state.captures.digs}
    machine = machine_of(state)
    lk = Linkage.from_machine(machine)
    k = CYLINDERS.index(FORCE_INDEX_CYLINDER)
    a_head, a_rod = float(machine.cylinder_array("head_area")[k]), float(machine.cylinder_array("rod_area")[k])
    events = pro.events
    half = 0.5 * float(machine.bucket_width)
    out = {}
    key_h, key_r = (f"{FORCE_INDEX_CYLINDER}/{side}" for side in CHAMBERS)
    if key_h not in pro.pressure or key_r not in pro.pressure:
        return {c.index: DigForce(c.index, None, None, None, None, note="no bucket-cylinder pressures in the "
                                  "recording: no force index") for c in state.captures.digs}
    for c in state.captures.digs:
        try:
            d = fi.dig_force_index(lk, pro.t, pro.strokes, pro.swing, pro.pressure_t[key_h], pro.pressure[key_h],
                                   np.interp(pro.pressure_t[key_h], pro.pressure_t[key_r], pro.pressure[key_r]),
                                   a_head, a_rod, events, c.index)
        except ValueError as exc:
            out[c.index] = DigForce(c.index, None, None, None, None, note=str(exc))
            continue
        mask = fi.phase_mask(pro.t, events, c.index)
        tip = fi.tip_positions(lk, pro.strokes[mask], pro.swing[mask])
        cells = swept_cells(g, tip[:, :2], half) if g is not None else np.zeros((0, 0), bool)
        f = d["force_index_n"]  # the paper's: at the contact point
        if cells.any() and f is not None and math.isfinite(f):
            m5.assign_force_index(g, cells, f)
        v = d["contact_speed_m_s"]
        note = (f"the bucket stood still at its lowest point (tip {v:.3f} m/s): the index there is a hold's "
                f"transient, not a cut's force; force_index_drag_median_n is the robust value"
                if math.isfinite(v) and v < fi.HOLD_SPEED_M_S else None)
        out[c.index] = DigForce(c.index, f, d["force_drag_median_n"], d["contact_point"], d["contact_time_s"],
                                int(cells.sum()), note=note)
    return out


def _segment_cnn(state: RunState, g, labels: np.ndarray, K: int,
                 write: bool = True) -> list[tuple[str | None, float | None]]:
    """(CNN class, confidence) per map segment k (labels == k): that of the terrain segment holding over half of
    its cells where it is classified (later terrain segments win where they overlap, as in the scenario), else
    the soil CNN's on the ground the reference image shows of the segment's own cells, in windows spanning
    MIN_WINDOW_GROUND_M of ground or more. A terrain segment's outline is whole where a map segment's is trimmed
    at its layer edges, so its image area is the larger; the segment's own ground classifies what no terrain
    segment outlines: the base ground around the patches, a segment the intensity merged over several
    outlines, a field log's with no configured segments. Where the reference image shows too little of the
    segment, the first capture after a dig that does, on its cells no bucket had swept by then
    (_swept_by_dig; through an accepted registration only). The cells classified by their own ground take
    its class code in g's soil_class layer where no terrain segment gave them one (write=False: not, for a
    reading that is no segment's, e.g. a dig's ground)."""
    from pipeline.soil_classes import capture_in_world, ground_classes
    sc = state.soil_classes
    if sc is None:   # no soil-class stage ran: no CNN
        return [(None, None)] * K
    terrain = sc.segments
    X, Y = g.grid.centres()
    which = np.full(g.shape, -1)
    for n, s in enumerate(terrain):
        which[polygon_mask(X, Y, s.polygon)] = n
    out: list[tuple[str | None, float | None]] = [(None, None)] * K
    areas = {}
    for k in range(K):
        m = labels == k
        n = np.bincount(which[m] + 1, minlength=len(terrain) + 1)[1:]
        s = terrain[int(n.argmax())] if n.size and n.max() > 0.5 * m.sum() else None
        if s is not None and s.cnn_class is not None:
            out[k] = (s.cnn_class, s.cnn_confidence)
            continue
        areas[k] = m
    own, _ = ground_classes(state, areas, g.grid, "map_segment")
    # ... and where the reference image shows too little of it (the machine parks its arm over the near ground
    # before the first dig), each capture's image after a dig in turn, on the segment's ground no bucket had
    # dug by then: the machine has swung away, and what that ground is made of has not changed
    todo = {k: a for k, a in areas.items() if own.get(k) is None or own[k].cnn_class is None}
    swept = _swept_by_dig(state, g) if todo else None
    for c in sorted(state.captures.digs, key=lambda c: c.index) if swept else []:
        if c.index not in swept:
            break
        view = capture_in_world(state, c.index)
        if view is None:
            continue
        later, why = ground_classes(state, {k: a & ~swept[c.index] for k, a in todo.items()}, g.grid,
                                    f"map_segment (capture after dig {c.index})", view=view)
        if why is not None:   # no classifier: no capture will do better
            break
        for k, v in later.items():
            if v.cnn_class is not None:
                own[k] = v
                del todo[k]
        if not todo:
            break
    layer = g.layers["soil_class"]
    for k, c in own.items():
        if c.cnn_class is None:
            continue
        out[k] = (c.cnn_class, c.cnn_confidence)
        if write and c.cnn_class in sc.classes:   # the code as _cnn_layer writes it
            layer[(labels == k) & (layer < 0)] = sc.classes.index(c.cnn_class)
    return out


def _cnn_layer(state: RunState, g, X: np.ndarray, Y: np.ndarray) -> None:
    """The soil_class layer: the CNN's class code (an index into its classes) over each classified terrain
    segment (later segments win, as in the scenario), -1 elsewhere."""
    sc = state.soil_classes
    if sc is None:
        return
    for s in sc.segments:
        if s.cnn_class is not None and s.cnn_class in sc.classes:
            g.layers["soil_class"][polygon_mask(X, Y, s.polygon)] = sc.classes.index(s.cnn_class)


def _table(state: RunState) -> dict:
    table = m5.load_material_table(state.cfg.materials or MATERIALS)
    # the shipped soil CNN's classes are the material names: a material is its own CNN class
    return {k: {"cnn_class": k, **v} for k, v in table.items()}


def _swept_by_dig(state: RunState, g) -> dict[int, np.ndarray] | None:
    """Per dig capture's index, in capture order, the (ny, nx) map cells any bucket had swept by then (its
    contact phases' tip path from the LVDT strokes, the bucket's half width and a cell either side), up to the
    first dig without contact phases in the events (what it swept is unknown); None without joint states."""
    caps, joints = state.captures, state.captures.joints
    if joints is None:
        return None
    machine = machine_of(state)
    lk, half = Linkage.from_machine(machine), 0.5 * float(machine.bucket_width) + g.grid.cell
    dug = np.zeros(g.shape, bool)
    out = {}
    for c in sorted(caps.digs, key=lambda c: c.index):
        mask = fi.phase_mask(joints.t, joints.events, c.index)
        if not mask.any():
            break
        tip = fi.tip_positions(lk, joints.strokes[mask], joints.swing[mask])
        dug = dug | swept_cells(g, tip[:, :2], half)
        out[c.index] = dug
    return out


def _dig_cnn(state: RunState, g, labels: np.ndarray, force: np.ndarray
             ) -> tuple[dict[float, tuple[str, float]], dict[int, tuple[str, float]], set[float]]:
    """(a dig's force index (N) -> the soil CNN's (class, confidence) on the ground it dug, read as a map
    segment's (_segment_cnn: a terrain segment holding most of it, else its own ground before any bucket reached
    it, in windows of MIN_WINDOW_GROUND_M strictly), for the digs of segments that hold one or more
    (perception.map5d.segment_digs); where a dig's cells are too small a ground for that, its footprint's (the
    largest windows it holds, or the ground just around it), else, in a segment of two digs or more, the reading
    of its segment's undug cells (a cut lies in a ground wider than itself, and a dig of another ground than the
    segment's shows by its own reading); a segment's label -> that reading of its undug cells; the indices of the
    digs whose reading is that borrowed one), ({}, {}, set()) without a CNN."""
    from pipeline.soil_classes import FOOTPRINT_GROW_M, FOOTPRINT_WINDOWS, ground_classes
    if state.soil_classes is None:
        return {}, {}, set()
    own = m5.dig_owned(labels, force)
    many = m5.segment_digs(labels, force, own, least=1)
    if not many:
        return {}, {}, set()
    values = [float(v) for vs in many.values() for v in vs]
    areas = np.full(labels.shape, -1)
    for n, v in enumerate(values):
        areas[own & (force == v)] = n
    segs = list(many)
    for n, k in enumerate(segs):   # ... and the whole segment's, for a dig whose own ground gives none
        areas[(labels == k) & ~own] = len(values) + n
    got = _segment_cnn(state, g, areas, len(values) + len(segs), write=False)
    whole = {k: got[len(values) + n] for n, k in enumerate(segs)}
    # ... a dig too small for those windows: the footprint's reading (the largest windows its cut holds, or the
    # ground just around it: pipeline.soil_classes.footprint_classes), else its segment's
    small = {v: areas == n for n, v in enumerate(values) if got[n][0] is None}
    foot, _ = ground_classes(state, small, g.grid, "map dig", FOOTPRINT_WINDOWS, FOOTPRINT_GROW_M,
                             strict=False) if small else ({}, None)
    out, borrowed = {}, set()
    for k, vs in many.items():
        for v in vs:
            c, p = got[values.index(float(v))]
            if c is None and foot.get(float(v)) is not None and foot[float(v)].cnn_class is not None:
                c, p = foot[float(v)].cnn_class, foot[float(v)].cnn_confidence
            if c is None and len(vs) >= 2 and whole[k][0] is not None:   # a lone dig's is not its segment's
                c, p = whole[k]
                borrowed.add(float(v))
            if c is not None:
                out[float(v)] = (c, float(p))
    return out, {k: (c, float(p)) for k, (c, p) in whole.items() if c is not None}, borrowed


def _fill_unseen(state: RunState, ref, build) -> int:
    """Reference cells no scan hit (the machine at rest stood in the beam, a pile) take the layers of the first
    capture window whose scans hit them before any bucket dug there: the machine has moved away by then, and
    what that ground is made of has not changed. build(t) -> (Grid5D, scans) of the window at t. Returns the
    cells filled."""
    caps = state.captures
    hole = ref.layers["count"] == 0
    swept = _swept_by_dig(state, ref) if hole.any() else None
    if swept is None:
        return 0
    filled = 0
    for c in sorted(caps.digs, key=lambda c: c.index):
        if c.index not in swept:   # what this dig swept is unknown
            break
        dug = swept[c.index]
        gk, n = build(c.t)
        take = hole & ~dug & (gk.layers["count"] > 0)
        if n and take.any():
            for name, v in gk.layers.items():
                if name in ref.layers and name != "force_index":
                    ref.layers[name][take] = v[take]
            for name, v in gk.acc.items():
                if name in ref.acc:
                    ref.acc[name][take] = v[take]
            hole &= ~take
            filled += int(take.sum())
        if not (hole & ~dug).any():
            break
    return filled


def _features(ref, g, labels: np.ndarray, cnn: list) -> dict:
    """Per segment of `labels`: the features (perception.map5d.segment_features) on the reference's intensity,
    the force index and dig depth from `g`, and the CNN readings `cnn` (class, confidence) by label."""
    # the force index, the median over the dug cells, comes with the features: from g's force layer
    feats = m5.segment_features(ref, labels, force=g.layers["force_index"])
    K = len(feats["cells"])
    # depth: the reference surface over the segment minus its lowest dug cell in the final map (Table 3's
    # digging depth)
    dug = np.isfinite(g.layers["force_index"])
    depth = np.full(K, np.nan)
    for k in range(K):
        m = labels == k
        r, e = ref.layers["elevation"][m], g.layers["elevation"][m & dug]
        if np.isfinite(r).any() and np.isfinite(e).any():
            depth[k] = float(np.nanmedian(r) - np.nanmin(e))
    feats["depth_m"] = depth
    feats["cnn_name"] = np.array([c[0] or "" for c in cnn], dtype=object)
    feats["cnn_confidence"] = np.array([np.nan if c[1] is None else c[1] for c in cnn])
    return feats


def _dig_geometry(ref, forces: dict[int, DigForce]) -> dict[float, tuple[float, float, bool]]:
    """A dig's force index (N) -> its depth (m: the map before the digs around its contact point, the median of
    the 3 x 3 cells, above the contact point), its reach (m: the contact point from the swing axis, world's z
    axis) and whether its ground was fresh (no earlier dig's contact point within PAIR_FRESH_M)."""
    out: dict[float, tuple[float, float, bool]] = {}
    z, gr = ref.layers["elevation"], ref.grid
    done: list[np.ndarray] = []
    for i in sorted(forces):
        f = forces[i]
        if f.force_index_n is None or f.contact_point is None:
            continue
        cp = np.asarray(f.contact_point, float)
        fresh = all(np.hypot(*(cp[:2] - q[:2])) > m5.PAIR_FRESH_M for q in done)
        done.append(cp)
        col, row = int(round((cp[0] - gr.x0) / gr.cell)), int(round((cp[1] - gr.y0) / gr.cell))
        if not (0 <= row < gr.ny and 0 <= col < gr.nx):
            continue
        around = z[max(row - 1, 0):row + 2, max(col - 1, 0):col + 2]
        if not np.isfinite(around).any():
            continue
        out[float(f.force_index_n)] = (float(np.nanmedian(around) - cp[2]), float(np.hypot(cp[0], cp[1])), fresh)
    return out


def _segments(state: RunState, g, ref, forces: dict[int, DigForce] | None = None
              ) -> tuple[np.ndarray, list[Segment5D], list[str]]:
    """Segments of the ground before the digs (`ref`: its surfaces are whole; the pits of the final map `g`
    are all slope at a map's cell), their intensity from it, their force index and dig depth from `g`; a
    segment whose digs' force indices read different materials split by them (perception.map5d.split_by_force),
    its undug rest rejoining the group its own intensity and CNN favour (join_remainders)."""
    # segmented on its own force layer: none before the digs (a dug cell never breaks a layer edge, which is meant
    # for a pit's walls; the final map's cells made a dig at a patch's rim unbreak the edge in the reference);
    # with no reference, `ref` is `g`, whose pits hold their force index
    table = _table(state)
    labels = m5.segment_intensity(ref)
    fl = g.layers["force_index"]
    dig_cnn, rest_cnn, borrowed = _dig_cnn(state, g, labels, fl)
    labels, split = m5.split_by_force(ref, labels, table, force=fl, dig_cnn=dig_cnn,
                                      dig_geometry=_dig_geometry(ref, forces or {}), rest_cnn=rest_cnn,
                                      borrowed_cnn=borrowed)
    cnn = _segment_cnn(state, g, labels, int(labels.max()) + 1 if (labels >= 0).any() else 0)
    for q in (q for _, parts, _ in split for q in parts):
        # a dig group's cells are a bucket's cut: too small for the segment's strict windows, often; its digs'
        # reading (the one of most cells) is what split it
        v, n = np.unique(fl[(labels == q) & np.isfinite(fl)], return_counts=True)
        if cnn[q][0] is None and len(v) and float(v[np.argmax(n)]) in dig_cnn:
            cnn[q] = dig_cnn[float(v[np.argmax(n)])]
    feats = _features(ref, g, labels, cnn)
    notes = []
    if split:
        pieces = labels
        labels, keep = m5.join_remainders(labels, split, feats, table, force=fl)
        cnn = [cnn[keep[k]] for k in range(len(keep))]
        feats = _features(ref, g, labels, cnn)
        to = {int(o): int(labels[pieces == o][0]) for o in np.unique(pieces[pieces >= 0])}
        feats["split_material"] = np.full(len(feats["cells"]), "", dtype=object)
        for x in split:   # a pair's evidence is its own; a sure group's or an undug split's is its features'
            if x.kind == "pair":
                for q, mat in zip(x[1], x[2]):
                    feats["split_material"][to[q]] = mat
        notes = split_notes(split, pieces, labels, feats["force_index_n"])
    by_f, post = m5.classify_segments(feats, table, m5.FUSED)
    by_i, _ = m5.classify_segments(feats, table, m5.INTENSITY_ONLY)
    K = len(feats["cells"])
    names = list(table)

    def num(v):
        return None if v is None or not math.isfinite(float(v)) else float(v)
    segs = [Segment5D(k, int(feats["cells"][k]), [round(float(v), 4) for v in feats["centroid_xy"][k]],
                      num(feats["intensity_mean"][k]), num(feats["intensity_std"][k]),
                      num(feats["force_index_n"][k]), num(feats["depth_m"][k]), cnn[k][0], num(cnn[k][1]),
                      by_i[k], by_f[k], {n: round(float(p), 4) for n, p in zip(names, post[k])})
            for k in range(K)]
    return labels, segs, notes


def split_notes(split: list, pieces: np.ndarray, labels: np.ndarray, force_n: np.ndarray) -> list[str]:
    """One report line per split (perception.map5d.Split): the digs' materials, their final segments and force
    indices (N), and where the split segment's undug rest went; `pieces` the labels split_by_force gave, `labels`
    the final ones (after join_remainders), force_n the final segments' force indices."""
    to = {int(o): int(labels[pieces == o][0]) for o in np.unique(pieces[pieces >= 0])}
    notes = []
    for x in split:
        rest, parts, materials = x
        if x.kind == "undug":
            notes.append(f"one segment of one intensity held a dig or digs of another material than its undug "
                         f"ground (the digs' index and the CNN on each): {materials[0]} "
                         f"(map_segment_{to[parts[0]]}, {force_n[to[parts[0]]]:.0f} N), its undug "
                         f"ground {materials[1]} (map_segment_{to[parts[1]]})")
            continue
        digs = ", ".join(f"{m} (map_segment_{to[q]}, {force_n[to[q]]:.0f} N)"
                         for q, m in zip(parts, materials))
        if rest is None:
            end = "no undug rest"
        elif len(np.unique(labels[pieces == rest])) == 1:
            end = f"its undug rest joined map_segment_{to[rest]}, 3x likelier by its intensity and CNN reading"
        else:
            end = ("its undug cells each joined the group nearest them (their intensity and CNN reading leave "
                   "no group 3x likelier)")
        notes.append(f"one segment of one intensity held digs of different materials (their force indices and "
                     f"the CNN on their ground): {digs}; {end}")
    return notes


def map5d(state: RunState) -> Map5D:
    """Estimation stage: the 5D map of the recording's LiDAR scans and dig forces, segmented and classified."""
    try:
        extr, scans = _scans(state)
    except RecordingError as exc:  # an unreadable LiDAR costs the map, not the run
        return Map5D(None, None, forces=_forces(state, None), note=f"{exc}: no 5D map")
    if not scans:  # the force index needs no LiDAR: it goes to the metrics, on no map
        return Map5D(None, None, forces=_forces(state, None), note=NO_LIDAR)
    cfg = state.cfg
    poly = np.asarray(state.region.polygon, float)
    mgn = cfg.map5d_margin_m
    box = ((poly[:, 0].min() - mgn, poly[:, 0].max() + mgn), (poly[:, 1].min() - mgn, poly[:, 1].max() + mgn))
    ref_range = _ref_range(state)
    caps = state.captures
    keep = None
    poser = machine_poser(state, caps)[0] if cfg.self_filter else None
    if poser is not None:  # the machine's returns are not ground (nor a material)
        keep = lambda pw, origin, ts: keep_off_machine(poser, pw, origin, ts, cfg.self_filter_margin_m,  # noqa: E731
                                                       cfg.lidar_range_sigma_m, cfg.self_filter_sigmas)
    ref, n_ref = _build(box, cfg.map5d_cell, scans, extr, caps.reference.t, cfg.map5d_window_s, ref_range, keep)
    last = caps.digs[-1].t if caps.digs else caps.reference.t
    g, n = _build(box, cfg.map5d_cell, scans, extr, last, cfg.map5d_window_s, ref_range, keep)
    if n == 0:
        return Map5D(None, None, forces=_forces(state, None), scans=len(scans),
                     note=f"no {LIDAR_POINTS} scan within {cfg.map5d_window_s} s after the last capture: no 5D map")
    forces = _forces(state, g)
    X, Y = g.grid.centres()
    _cnn_layer(state, g, X, Y)
    roi = polygon_mask(X, Y, state.region.polygon)
    cov = float((g.layers["count"][roi] > 0).mean()) if roi.any() else None
    if n_ref:
        _fill_unseen(state, ref, lambda t0: _build(box, cfg.map5d_cell, scans, extr, t0, cfg.map5d_window_s,
                                                   ref_range, keep))
    labels, segs, splits = _segments(state, g, ref if n_ref else g, forces)
    return Map5D(g, labels, segs, forces, n, n_ref, cov, splits=splits)


def write_map5d(state: RunState) -> list[Path] | None:
    """Output stage: map5d.las and map5d.ply in the run folder (one point per observed cell)."""
    mp = state.map5d
    if mp is None or mp.grid is None:
        return None
    pts = grid_to_points(mp.grid)
    mp.las = write_las(state.out / "map5d.las", pts["xyz"], pts["intensity"], pts["force_index"], pts["soil_class"])
    mp.ply = write_ply(state.out / "map5d.ply", pts["xyz"], pts["intensity"], pts["force_index"], pts["soil_class"])
    return [mp.las, mp.ply]


def map5d_truth(state: RunState) -> dict | None:
    """Scoring stage: {"segments": label -> the majority of the final true top material over the segment's
    cells (truth_terrain.npz beside the truth file), "segment_share": label -> that majority's share of them,
    "unrecovered": [(material, m²)] merged into another's segment (segment_truth); dig -> the simulator's true
    net force (N): at the true contact point ("force_index_n", the same window before it as the pipeline's), its
    median over the drag ("force_index_drag_median_n"), and that point (m)}."""
    import json
    mp = state.map5d
    if mp is None:
        return None
    out: dict = {"segments": {}, "force_index_n": {}, "force_index_drag_median_n": {}, "contact_point": {}}
    try:
        digs = json.loads(state.truth_path.read_text()).get("digs", [])
    except (OSError, ValueError, AttributeError):
        digs = []
    for d in digs if isinstance(digs, list) else []:
        if isinstance(d, dict) and isinstance(d.get("index"), int):
            if isinstance(d.get("force_drag_median_truth_n"), (int, float)):
                out["force_index_drag_median_n"][d["index"]] = float(d["force_drag_median_truth_n"])
            if isinstance(d.get("force_index_truth_n"), (int, float)):
                out["force_index_n"][d["index"]] = float(d["force_index_truth_n"])
            if isinstance(d.get("contact_point"), list) and len(d["contact_point"]) == 3:
                out["contact_point"][d["index"]] = [float(v) for v in d["contact_point"]]
    npz = state.truth_path.with_name("truth_terrain.npz")
    if mp.grid is not None and npz.is_file():
        tt = read_truth_terrain(npz)
        mat, names = tt["material"][-1], tt["names"]
        x0, y0, cell = tt["x0"], tt["y0"], tt["cell"]
        X, Y = mp.grid.grid.centres()
        rows = np.clip(np.rint((Y - y0) / cell).astype(int), 0, mat.shape[0] - 1)
        cols = np.clip(np.rint((X - x0) / cell).astype(int), 0, mat.shape[1] - 1)
        named = np.array([str(n) for n in names], dtype=object)
        major, share, missed = segment_truth(mp.labels, named[mat[rows, cols].astype(int)], mp.grid.grid.cell,
                                             before=named[tt["material"][0][rows, cols].astype(int)])
        found = {s.label for s in mp.segments}
        out["segments"].update({k: v for k, v in major.items() if k in found})
        out["segment_share"], out["unrecovered"] = share, missed
    return out


def segment_truth(labels: np.ndarray, truth: np.ndarray, cell_m: float,
                  min_area_m2: float = m5.MIN_SEGMENT_AREA_M2,
                  before: np.ndarray | None = None) -> tuple[dict, dict, list]:
    """Per segment label (labels >= 0) its true material (the majority of `truth`, per-cell names) and that
    majority's share of its cells; and the true grounds before the digs (`before`, default `truth`: a trench
    floor that bared another material is no ground of its own) whose connected patch over the segmented cells
    covers min_area_m2 or more but whose material is no segment's majority, with the patch's area (m²): a ground
    the segmentation merged into another's."""
    from scipy import ndimage
    lab = np.asarray(labels)
    tr = np.asarray(truth, dtype=object).astype(str)
    pre = tr if before is None else np.asarray(before, dtype=object).astype(str)
    if lab.shape != tr.shape or lab.shape != pre.shape:
        raise ValueError(f"segment_truth: labels {lab.shape}, truth {tr.shape} and before {pre.shape} differ in "
                         f"shape")
    major, share = {}, {}
    held = set()
    for k in np.unique(lab[lab >= 0]):
        for which in (pre, tr):
            names, n = np.unique(which[lab == k], return_counts=True)
            held.add(str(names[n.argmax()]))
        names, n = np.unique(tr[lab == k], return_counts=True)
        major[int(k)], share[int(k)] = str(names[n.argmax()]), float(n.max() / n.sum())
    missed = []
    for m in np.unique(pre[lab >= 0]):
        if m in held:
            continue
        patches, count = ndimage.label((lab >= 0) & (pre == m))
        areas = np.bincount(patches.ravel())[1:] * cell_m ** 2
        missed += [(str(m), float(a)) for a in areas if a >= min_area_m2]
    return major, share, missed


def view_map5d(state: RunState, v: ViewLog) -> None:
    """View hook: the 5D map's layers and segments as maps, its cells in world (by intensity), the force index."""
    rr, mp = v.rr, state.map5d
    if state.captures is None:
        return
    _, t_of, t = capture_times(state)
    v.dig_points("dig/force_index/estimate", [(t_of.get(i), f.force_index_n) for i, f in mp.forces.items()],
                 "force_index estimate (N, at the contact point)")
    if mp.grid is None:
        return
    g = mp.grid
    for name, layer in g.layers.items():
        a = np.asarray(layer, float)
        if name == "soil_class":
            a = np.where(a >= 0, a, np.nan)
        v.log(f"maps/map5d/{name}", rr.Image(map_image(a, *value_range(a))), t=t)
    if mp.labels is not None:
        lab = np.flipud(np.asarray(mp.labels, np.int64) + 1).astype(np.uint16)   # 0: no segment
        v.log("maps/map5d/segments", rr.AnnotationContext(
            [(0, "none", (0, 0, 0, 0))] + [(s.label + 1, f"{s.label}: {s.material_estimate}") for s in mp.segments]),
            static=True)
        v.log("maps/map5d/segments", rr.SegmentationImage(lab), t=t)
    z = g.layers.get("elevation")
    if z is not None:
        X, Y = g.grid.centres()
        ok = np.isfinite(z)
        inten = g.layers.get("intensity_mean")
        col = colormap(inten[ok], 0.0, 100.0, "turbo") if inten is not None else None
        v.log(f"{WORLD}/map5d/cells", rr.Points3D(np.column_stack([X[ok], Y[ok], z[ok] + 0.01]), colors=col,
                                                  radii=0.25 * g.grid.cell), t=t)


def view_map5d_truth(state: RunState, v: ViewLog) -> None:
    """View hook: each dig's true force index beside the estimate."""
    if state.captures is None:
        return
    _, t_of, _ = capture_times(state)
    true = state.map5d_truth.get("force_index_n", {})
    v.dig_points("dig/force_index/truth", [(t_of.get(i), f) for i, f in true.items()],
                 "force_index truth (N, at the contact point)")
