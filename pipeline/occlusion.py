"""Occlusion (issue 9; paper §4, §6.3): the machine's own points out, the unseen ground told apart, and the
ground the bucket dug where no camera saw it rebuilt from the recorded trajectory.

- `self_filter` (called by the captures stage, before anything uses the clouds): each frame's points on the
  machine, posed from the joint states at the frame's stamp (perception.machine_model, the MJCF's shapes), or
  within a margin of it, are dropped.
- Estimation stage `occlusion`: per capture (registered), the ROI's unseen cells classified from the rays
  (perception.occlusion.classify_unseen: out of view, shadow of the terrain or the machine, or a dropout),
  small dropouts interpolated, and the map fused with the bucket's swept envelope of the dig's contact phases
  (perception.occlusion.fuse). The ground stage takes its volumes from these fused maps.
- Scoring stage `occlusion_truth`: the fused maps against truth_terrain.npz (the true heights after each dig).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from models import MATERIALS_YAML
from perception.bucket import Bucket
from perception.contract import REFERENCE, TF
from perception.force_index import CONTACT_PHASES, phase_mask
from perception.heightmap import Grid, HeightGrid, rasterize_heights, ray_attributed_points
from perception.kinematics import Linkage
from perception.machine import Machine
from perception.machine_model import MachineModel, PosedMesh, on_machine
from perception.occlusion import (CARRIED, DROPOUT, FALLBACK_MAX_M, FAR_WALL_BAND_M, FILLED, OUT_OF_VIEW, PLANE,
                                  RIM_READING,
                                  REBUILT, SEEN, SHADOW, UNKNOWN, WALL_READING, CameraModel, add_fallback,
                                  before_far_wall, beside_cut_heights, beyond_spill_layers, centre_pass_top,
                                  classify_unseen, coarse_surface, cut_cells, dropouts_beside_shadows,
                                  fill_dropouts, fuse, isolated_spikes, layer_cap_m, path_stations, plane_fill,
                                  rim_readings, settle_blind_cells, shadow_ceiling, smooth_joints, station_fallback,
                                  terrain_hider, station_spills, swept_envelope, swept_loose_m3, tip_height_sigma, wall_layer_m,
                                  wall_readings, without_cells)
from perception.volume import mean_variance
from pipeline.reading import machine_of
from pipeline.recording import Proprio, RecordingError
from pipeline.scoring import read_truth_terrain, truth_on_grid
from pipeline.state import Capture, Captures, Occlusion, OcclusionDig, RunState, SegmentClass
from pipeline.viewer import ViewLog, log_part_layers

ROUND_RAD = 1e-4     # machine poses within this (rad, per joint) share one posed mesh: the burst's frames


class NoMachineModel(RecordingError):
    """No machine description fits the recording: the machine cannot be posed (a note, not a failure)."""


def pose_joints(state: RunState, caps: Captures) -> tuple[Proprio | None, str | None]:
    """(the joint states that pose the machine, a note): the recorded ones (no note); without them, those the
    link chain on /tf gives, as a rig's robot_state_publisher published them (the note says so); else (None,
    why the chain gave none, or None where there is no chain)."""
    if caps.joints is not None:
        return caps.joints, None
    if caps.links is None:
        return None, None
    if caps.link_joints is None:
        try:
            joints, dropped = caps.links.joints(Linkage.from_machine(machine_of(state)))
            caps.link_joints = (joints, f"the machine posed from the link chain on {TF} (no joint states)"
                                + (f"; {dropped} of its stamps left out (see LinkTfRows.joints)" if dropped else ""))
        except RecordingError as exc:
            caps.link_joints = (None, str(exc))
    return caps.link_joints


def machine_poser(state: RunState, caps: Captures, exclude: tuple[str, ...] = ()):
    """(MachinePoser or None, note): the machine posed from the joint states, else from the link chain on /tf;
    the note says how it was posed (None: from the joint states) or why it was not."""
    joints, how = pose_joints(state, caps)
    if joints is None:
        return None, "; ".join(x for x in (caps.self_filter_note or "no joint states", how) if x)
    poser, why = poser_or_note(state, joints, exclude)
    return (poser, how) if poser is not None else (None, "; ".join(x for x in (why, how) if x))


def poser_or_note(state: RunState, joints: Proprio | None, exclude: tuple[str, ...] = ()):
    """(MachinePoser, None), or (None, why not): no joint states, or no machine description for this machine."""
    if joints is None:
        return None, "no joint states"
    try:
        return MachinePoser(state, joints, exclude), None
    except NoMachineModel as exc:
        return None, str(exc)


class MachinePoser:
    """The machine's triangles at a recorded instant: joint states interpolated at t, through the kinematics."""

    def __init__(self, state: RunState, joints: Proprio, exclude: tuple[str, ...] = ()):
        machine = machine_of(state)
        if state.cfg.machine_model is None and not machine.same_as(Machine.load()):
            # the twin's shapes on another machine would cut the wrong points
            raise NoMachineModel(f"{state.recording}: the recording's machine is not the twin's and no machine "
                                 f"description was given (MonitorConfig.machine_model, an MJCF or URDF)")
        try:
            self.model = MachineModel.load(state.cfg.machine_model, exclude)
        except ValueError as exc:
            raise RecordingError(str(exc)) from None
        self.lk = Linkage.from_machine(machine)
        self.joints = joints
        self.silhouettes = state.cfg.self_filter_silhouettes
        self._cache: dict[tuple, PosedMesh] = {}

    def joint_angles_at(self, t: float) -> tuple[np.ndarray, float]:
        """(3,) joint angles rad and the swing rad at t s (interpolated; held at the ends)."""
        j = self.joints
        s = np.array([np.interp(t, j.t, j.strokes[:, k]) for k in range(3)])
        return self.lk.joint_angles(s[None])[0], float(np.interp(t, j.t, j.swing))

    def mesh_at(self, t: float) -> PosedMesh:
        """The posed machine at t s."""
        q, sw = self.joint_angles_at(t)
        if not (np.isfinite(q).all() and np.isfinite(sw)):  # strokes outside the linkage: no pose to filter with
            return PosedMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, int), self.model.parts,
                             self.model.part_rgb)
        key = tuple(np.round(np.append(q, sw) / ROUND_RAD).astype(int))
        if key not in self._cache:
            if len(self._cache) > 64:
                self._cache.clear()
            self._cache[key] = self.model.mesh(self.lk, q, sw)
        return self._cache[key]


def keep_off_machine(poser: MachinePoser | None, points: np.ndarray, origin: np.ndarray, t: float,
                     margin_m: float, sigma_m: np.ndarray | float = 0.0, sigmas: float = 3.0) -> np.ndarray:
    """(N,) bool: which of a frame's (N,3) world points (m), seen from origin at t s, are not the machine's
    (posed from the joint states; sigma_m the depth noise along each ray, m). All, without a poser."""
    if poser is None or not len(points):
        return np.ones(len(points), bool)
    return ~on_machine(points, origin, poser.mesh_at(t), margin_m, margin_m + sigmas * np.asarray(sigma_m),
                       poser.silhouettes)


def _range_sigma(state: RunState, cam: CameraModel, points: np.ndarray) -> np.ndarray:
    """1-sigma range noise (m) of the ground camera along the rays to (N,3) world points m: the stereo depth
    noise z^2 sigma_d / (f b) at the depth z, stretched by r / z along the ray; 0 without intrinsics."""
    d = np.asarray(points, float) - cam.origin
    if cam.K is None:
        return np.zeros(len(d))
    cfg = state.cfg
    z = np.abs(d @ cam.R[:, 2])
    return z * np.linalg.norm(d, axis=1) * cfg.stereo_disparity_sigma_px / (cam.K[0, 0] * cfg.stereo_baseline_m)


def seen_points(state: RunState, points: np.ndarray, cam: CameraModel) -> np.ndarray:
    """A capture's (N,3) world points (m), each moved to the column where its ray meets the ground
    (perception.heightmap.ray_attributed_points, cfg.ray_passes times; cfg.ray_attribution), from the camera's
    depth noise."""
    if not state.cfg.ray_attribution or cam.K is None or not len(points):
        return np.asarray(points, float)
    return ray_attributed_points(points, cam.origin, _range_sigma(state, cam, points), state.region.grid,
                                 state.cfg.ray_passes)


def seen_heights(state: RunState, points: np.ndarray, cam: CameraModel) -> HeightGrid:
    """A capture's (N,3) world points (m) on the region's grid, each counted where its ray meets the ground."""
    return rasterize_heights(seen_points(state, points, cam), state.region.grid)


def _filtered(state: RunState, cap: Capture, cam: CameraModel, poser: MachinePoser) -> Capture:
    cfg = state.cfg
    n = cap.frame_n if cap.frame_n is not None else np.array([len(cap.points)])
    ts = cap.frame_t if cap.frame_t is not None else np.array([cap.t])
    keep = np.ones(len(cap.points), bool)
    start = 0
    for t, k in zip(ts, n):
        p = cap.points[start:start + k]
        along = cfg.self_filter_margin_m + cfg.self_filter_sigmas * _range_sigma(state, cam, p)
        keep[start:start + k] = ~on_machine(p, cam.origin, poser.mesh_at(float(t)), cfg.self_filter_margin_m, along,
                                            cfg.self_filter_silhouettes)
        start += k
    return Capture(cap.kind, cap.index, cap.t, cap.points[keep], cap.frames, cap.frame_t, cap.frame_n,
                   int((~keep).sum()))


def self_filter(state: RunState, caps: Captures) -> Captures:
    """The captures without the points on the machine (posed at each frame's stamp from the joint states, else
    from the link chain on /tf); unchanged, with a note, where neither poses it."""
    poser, note = machine_poser(state, caps)
    if poser is None:
        caps.self_filter_note = "no self-filter: " + "; ".join(dict.fromkeys(x for x in (note, caps.self_filter_note)
                                                                             if x))
        return caps
    if note:
        caps.self_filter_note = f"{caps.self_filter_note}; {note}" if caps.self_filter_note else note
    cam = caps.camera
    # per-frame counts are of the unfiltered clouds: after filtering a capture is one block
    ref = _filtered(state, caps.reference, cam, poser)
    digs = [_filtered(state, c, cam, poser) for c in caps.digs]
    for c in [ref, *digs]:
        c.frame_n = None
    return Captures(ref, digs, caps.cut_off, cam, caps.joints, caps.self_filter_note, caps.bucket, caps.links,
                    caps.link_joints)


def _moved(cam: CameraModel, T: np.ndarray) -> CameraModel:
    """The camera as the registration moved its cloud: world <- T <- camera."""
    return CameraModel(T[:3, :3] @ cam.origin + T[:3, 3], T[:3, :3] @ cam.R, cam.K, cam.width, cam.height,
                       cam.max_range)


class Sweep:
    """Each dig's swept envelope of the bucket over the map's grid, from the recorded joint states."""

    def __init__(self, state: RunState, joints: Proprio):
        machine = machine_of(state)
        self.lk = Linkage.from_machine(machine)
        self.bucket = Bucket.load(machine, state.cfg.bucket_mesh)
        self.joints = joints
        self.grid = state.region.grid
        self.sigma_stroke = state.cfg.lvdt_noise_m
        self.edge_cells = state.cfg.cut_edge_cells
        self.at_centre = state.cfg.envelope_at_centre

    def of(self, index: int) -> tuple:
        """(envelope (ny, nx) m or None: the lowest pass over each cell's centre (cfg.envelope_at_centre; else
        over its footprint), tip path (K,3) m, 1-sigma m, the envelope's highest point over each cell (ny, nx) m:
        swept_envelope's `highest`) of dig `index`'s contact phases."""
        j = self.joints
        mask = phase_mask(j.t, j.events, index, CONTACT_PHASES)
        if mask.sum() < 2:
            return None, None, None, None
        s, sw = smooth_joints(j.strokes, j.swing)
        s, sw = s[mask], sw[mask]
        q = self.lk.joint_angles(s)
        poses = self.lk.bucket_pose(q, sw)
        mesh = self.bucket.mesh
        env, hi, centre = swept_envelope(self.grid, np.asarray(mesh.vertices), np.asarray(mesh.faces), poses,
                                         self.bucket.cutting_edge, highest=True)
        if self.edge_cells:
            hi = centre_pass_top(hi, centre)
        if self.at_centre:
            env = centre
        return env, self.lk.tip_world(q, sw), tip_height_sigma(self.lk, s, self.sigma_stroke), hi


def _labels_of(g: HeightGrid, roi: np.ndarray) -> np.ndarray:
    lab = np.full(g.mean.shape, UNKNOWN, np.int8)
    filled = np.zeros_like(g.known) if g.filled is None else g.filled
    lab[g.known & ~filled] = SEEN
    lab[filled] = FILLED
    return np.where(roi, lab, UNKNOWN).astype(np.int8)


def occlusion(state: RunState) -> Occlusion:
    """Estimation stage: the reference map and each registered capture's map fused with the bucket's path."""
    cfg, region, caps = state.cfg, state.region, state.captures
    if cfg.fallback_mode not in FALLBACK_MODES:
        raise ValueError(f"MonitorConfig.fallback_mode: {cfg.fallback_mode!r} is not one of {FALLBACK_MODES}")
    grid, roi = region.grid, region.roi
    cam0 = caps.camera or CameraModel(np.zeros(3), np.eye(3), None, None, None)
    notes = []
    sweep = None
    poser, why = machine_poser(state, caps)
    if caps.joints is None:
        seen_as = f"the machine in the visibility test from the link chain on {TF}" if poser else \
            "no machine in the visibility test"
        notes.append(f"no joint states ({caps.self_filter_note or 'none recorded'}): {seen_as}, and occluded cells "
                     f"stay unknown")
    else:
        if poser is None:
            notes.append(f"{why}: the machine is not in the visibility test")
        if cfg.rebuild_from_trajectory:
            sweep = Sweep(state, caps.joints)

    centre = np.mean(np.asarray(region.polygon, float), axis=0)

    def blockers(points: np.ndarray, t: float) -> list:
        # the terrain the capture saw around the work (the pile in front of the region lies outside its grid)
        out = [coarse_surface(points, BLOCKER_CELL_M, centre, BLOCKER_REACH_M)]
        if poser is not None:
            m = poser.mesh_at(t)
            out.append((m.vertices, m.faces))
        return out

    def seen_grid(raw: HeightGrid, cam: CameraModel, guess: np.ndarray, block: list, cut=None,
                  lowest_pass_top=None, wall_top=None, attributed=None, dig: bool = False, rim_of=None):
        """(the capture's grid (raw: seen_heights), dropouts filled; its raw grid as checked, wall readings
        out; why each unseen cell is unseen). lowest_pass_top: (ny, nx) m, the top of the bucket's lowest pass
        over each cell it cut whole (cfg.cut_edge_cells: or over its centre): a cell measured far above it holds
        a wall's points, not its ground (perception.occlusion.wall_readings); it is unknown, and not
        interpolated. attributed: the capture's points in the columns raw counted them in, for the cells beside
        the cut (beside_cut_heights). rim_of: (each cell's last measurement m; the bucket's lowest pass so far m,
        NaN where none), in perception.occlusion.rim_readings' order, for the rim behind a far wall that reads its
        points (cfg.rim_check): unknown too (RIM_READING), and returned as the fourth value."""
        wall = np.zeros(roi.shape, bool)
        rim = np.zeros(roi.shape, bool)
        if lowest_pass_top is not None and cfg.wall_check:
            if cfg.cut_edge_cells and attributed is not None:
                raw = beside_cut_heights(raw, attributed, np.isfinite(lowest_pass_top))
            wall = roi & wall_readings(raw, lowest_pass_top, wall_top)
            if rim_of is not None and cfg.rim_check:
                rim = roi & rim_readings(raw, *rim_of, cam.origin[:2])
                wall |= rim
            if wall.any():
                raw = without_cells(raw, wall)
                cut = wall if cut is None else cut | wall
        why = classify_unseen(raw, roi, cam, guess, block, BLOCKER_TOL_M)
        why[wall] = WALL_READING
        why[rim] = RIM_READING
        if dig:
            # a dig's capture does not interpolate a dropout hole that touches a shadow (fuse carries the last map's
            # height there where it knows one, or rebuilds it from the bucket's path): from a step's top into its
            # shadow it read 0.10-0.14 m high (held-out layout l). The reference keeps filling them: there a
            # shadow's patch grown by them took another plane (occlusion_opposite -3.8 L)
            beside = dropouts_beside_shadows(why)
            cut = beside if cut is None else cut | beside
        return (fill_dropouts(raw, why, cfg.max_hole_cells, cut) if cfg.fill_holes else raw), raw, why, rim

    ref_points, cam_ref = state.reference_points(), _moved(cam0, state.reference_to_world())
    ref_block = blockers(ref_points, caps.reference.t)  # built once: the ceilings reuse it
    raw_ref = seen_heights(state, ref_points, cam_ref)
    spikes = isolated_spikes(raw_ref) if cfg.reference_despike else np.zeros(roi.shape, bool)
    if spikes.any():
        raw_ref = without_cells(raw_ref, spikes)
    ref, raw_ref, ref_why, _ = seen_grid(raw_ref, cam_ref, np.full(roi.shape, np.nan), ref_block)
    prev, prev_var = ref.mean.copy(), mean_variance(ref)
    ref_labels = _labels_of(ref, roi)

    def ceiling(cells: np.ndarray, z_top: np.ndarray) -> np.ndarray:
        return shadow_ceiling(raw_ref, cells, cam_ref, z_top, ref_block, tol_m=BLOCKER_TOL_M)

    # the terrain alone (blockers' first entry): where the machine hid a patch, the ground before it is ground
    hides = terrain_hider(raw_ref, cam_ref, ref_block[:1], tol_m=BLOCKER_TOL_M)
    dig_caps = sorted(caps.digs, key=lambda c: c.index)
    swept_envs = {c.index: sweep.of(c.index) if sweep is not None else (None,) * 4 for c in dig_caps}

    def in_world(cap: Capture) -> np.ndarray:
        T = state.capture_to_world(cap.index)
        return cap.points @ T[:3, :3].T + T[:3, 3]
    attributed_of = {c.index: seen_points(state, in_world(c), _moved(cam0, state.capture_to_world(c.index)))
                     for c in dig_caps if state.registration[c.index].accepted}
    raw_of = {i: rasterize_heights(p, grid) for i, p in attributed_of.items()}
    # The reference as it stands at the end, built before the maps: the cells its capture did not see from the
    # later views of ground no bucket had reached yet, then (reference_plane) the plane of the ground around them.
    # The maps are fused on the reference capture alone (prev, above) and settled on this one at the end
    # (settle_blind_cells); the overflow that bounds the fallen-back layer counts the swept ground on it at once:
    # on the reference capture's plane alone, which stood 59 mm low under occlusion_opposite's first cut, the
    # bound fell to a quarter of the true layer.
    if sweep is not None:
        swept0 = np.full(roi.shape, np.nan)
        for cap in dig_caps:
            env = swept_envs[cap.index][0]
            if env is not None:
                swept0 = np.fmin(swept0, env)
            if cap.index in raw_of:
                _complete_reference(ref, ref_labels, raw_of[cap.index], swept0, roi)
        if cfg.reference_plane:
            _plane_cells(ref, ref_labels, roi, ceiling, cam_ref, hides)
    ground0 = ref.mean.copy()
    swells = dig_swells(state, {i: e[0] for i, e in swept_envs.items()}, raw_ref.mean, notes, ground0,
                        sweep.bucket.heaped_m3) if sweep is not None and cfg.fallback_radius_m > 0 else {}
    pending = None  # the envelope of digs since the last fused capture (a rejected registration skips one)
    pending_digs: list[tuple] = []  # and each one's (envelope, tip path (K,3) m)
    swept = np.full(roi.shape, np.nan)  # the lowest the bucket has reached so far
    swept_hi = np.full(roi.shape, np.inf)  # below this the cell was cut (swept_envelope's highest; Sweep.of)
    swept_by: dict[int, np.ndarray] = {}
    loose = np.zeros(roi.shape)  # m of loose soil on the map (spill over the bucket's lowest passes)
    blind: dict[int, tuple] = {}  # per dig: (rebuilt while the previous map did not know them, carried, envelope)
    carried_layers: dict[int, np.ndarray] = {}
    digs: dict[int, OcclusionDig] = {}
    ring = max(int(round(cfg.fallback_radius_m / grid.cell)), 1)  # cells: where a dig's spill lands beside its cut
    last_seen = ref.mean.copy()   # m: each cell as a capture last measured it (the reference: as completed)
    for cap in dig_caps:
        env, tip, sigma, env_hi = swept_envs[cap.index]
        if env is not None:
            pending = env if pending is None else np.fmin(pending, env)
            pending_digs.append((env, tip, swells.get(cap.index, (DEFAULT_SWELL, None))[0]))
            swept = np.fmin(swept, env)
            swept_hi = np.fmin(swept_hi, env_hi)
        check = state.registration[cap.index]
        if not check.accepted:
            continue
        T = state.capture_to_world(cap.index)
        pts = cap.points @ T[:3, :3].T + T[:3, 3]
        guess = prev if pending is None else np.fmin(prev, pending)
        with np.errstate(invalid="ignore"):
            cut = None if pending is None else np.isfinite(pending) & ~(pending >= prev - UNTOUCHED_M)
            # no dropout is interpolated in this dig's cut, nor in an earlier trench (the cells around it are
            # its walls and rims): it is rebuilt or carried
            trenched = np.isfinite(swept) & (swept < ground0 - UNTOUCHED_M)
            no_fill = trenched if cut is None else cut | trenched
        # the top of the lowest pass over the cells cut whole (cfg.cut_edge_cells: or over their centres); a cell
        # this dig did not cut may also keep what the last map knew of it (soil that piled up over several digs);
        # without this dig's path, no check (a cell made unknown could be neither rebuilt nor carried)
        top = None
        if pending is not None:
            with np.errstate(invalid="ignore"):
                top = np.where(cut | np.isnan(swept_hi), swept_hi,
                               np.fmax(swept_hi, np.where(np.isfinite(prev), prev, -np.inf)))
        cam = _moved(cam0, T)
        spilling = pending is not None and cfg.fallback_radius_m > 0
        wall_top = None
        if spilling:
            # only a bucket that overflowed leaves soil behind it (the seen floor alone reads the walls in its
            # cells as fallen soil too)
            before = np.where(np.isfinite(prev), prev, ground0)
            spill, stations, spilled_at = spill_and_stations(before, pending_digs, loose, grid,
                                                             sweep.bucket.heaped_m3, cfg.spill_by_fill)
            dug = cut_cells(before, pending)
            # the thickest layer the spill may leave: FALLBACK_MAX_M, more where the spill must fit on the cut
            layer_cap = layer_cap_m(spill, float(dug.sum()) * grid.cell ** 2)
            if top is not None:
                front = cut & before_far_wall(grid, cut, cam.origin[:2], FAR_WALL_BAND_M)
                wall_top = np.where(front, wall_layer_m(spill, float(dug.sum()) * grid.cell ** 2), layer_cap)
        if top is not None and cfg.wall_check and cfg.older_trench_check:
            # the cells beyond the reach of this dig's spill (it falls beside its own cut: at least the ring of
            # cells round it, as the fallen-back layer's) rise by no more than the noise over the last map
            wall_top = beyond_spill_layers(FALLBACK_MAX_M if wall_top is None else wall_top, cut, ring)
        seen, _, why, rim = seen_grid(raw_of[cap.index], cam, guess, blockers(pts, cap.t), no_fill, top,
                                      wall_top, attributed_of[cap.index], dig=True, rim_of=(last_seen, swept))
        fused, labels = fuse(seen, prev, pending, roi, (sigma or 0.0) ** 2, prev_var)
        blind[cap.index] = ((labels == REBUILT) & ~np.isfinite(prev), labels == CARRIED,
                            None if pending is None else pending.copy())
        layer = np.zeros(roi.shape)   # m added over the fused map: the soil that fell back, the carried cells' share
        if spilling:
            if spill > 0 and cfg.fallback_mode == "station":
                # a rim cell behind the far wall that read the wall's points (rim_readings) carries the last map:
                # no share of the spill (its true rise on the held-out layouts of the check: 0-4 mm; with the share
                # of the carried cells beside a cut, 55-60 mm)
                layer = station_fallback(fused, labels, before, pending, stations, spill, ring, max_m=layer_cap,
                                         keep=~np.isfinite(prev) | rim,
                                         spilled_at=spilled_at if cfg.spill_by_fill else None)
            elif spill > 0:
                layer = add_fallback(fused, labels, prev, pending, ring,
                                     max_m=min(spill / (dug.sum() * grid.cell ** 2), FALLBACK_MAX_M))
            # the soil over the bucket's lowest pass is loose, and a later pass takes it without swelling it
            # again: the layer added, and on the seen cells cut 3 cm or more, the measured one (only where the
            # bucket spilled: else it is the bank's noise, or a rim's wall in its cell)
            deep_seen = dug & (labels == SEEN) & cut_cells(before, pending, 0.03) & (spill > 0)
            measured = np.clip(np.nan_to_num(fused.mean - np.fmin(before, pending)), 0.0, layer_cap)
            loose[dug] = np.where(deep_seen, measured, layer)[dug]
        note = None
        if sweep is None and (labels[roi] == UNKNOWN).any():
            note = "no trajectory: the unseen cells stay unknown"
        elif sweep is not None and env is None:
            note = f"no joint states in dig {cap.index}'s contact phases: nothing rebuilt from it"
        swell, swell_from = swells.get(cap.index, (None, None))
        # the carried cells' layer over the last map (their share of the spill): settling keeps it
        carried_layers[cap.index] = np.where(labels == CARRIED, layer, 0.0)
        digs[cap.index] = OcclusionDig(cap.index, fused, labels, why, env, tip, sigma, note, swell, swell_from)
        swept_by[cap.index] = swept.copy()
        prev, prev_var = fused.mean.copy(), mean_variance(fused)
        # what the cameras last measured of each cell (the rim check compares with it, not with a layer the map
        # gave a hidden cell, nor with its own carried value)
        fresh = np.isin(labels, (SEEN, FILLED))
        last_seen[fresh] = fused.mean[fresh]
        pending, pending_digs = None, []
    if cfg.reference_plane and sweep is not None:
        _carry_reference(ref, roi, digs, swept_by)
    if digs:
        order = sorted(digs)
        settle_blind_cells(ref.mean, [digs[i].fused.mean for i in order], *zip(*(blind[i] for i in order)),
                           [carried_layers[i] for i in order])
    removed = {REFERENCE: caps.reference.removed, **{f"dig {c.index}": c.removed for c in caps.digs}}
    return Occlusion(ref, ref_labels, ref_why, digs, removed, "; ".join(notes) or None, int((roi & spikes).sum()))


FALLBACK_MODES = ("station", "median")
STATION_M = 0.04          # m along the bucket's path: one station of the fallen-back layer
_STATIONS_PER_DIG = 1_000_000


def spill_and_stations(before: np.ndarray, digs: list[tuple[np.ndarray, np.ndarray, float]], loose: np.ndarray,
                       grid, capacity_m3: float, by_fill: bool = True) -> tuple[float, np.ndarray, dict[int, float]]:
    """(loose m³ the buckets of the digs since the last map spilled, each dig filling its own bucket from the
    ground the one before left; (ny, nx) each cell's station of the path of the dig that cut it lowest, -1
    where none; station -> loose m³ spilled there, perception.occlusion.station_spills, only `by_fill` (else
    {})). digs: (envelope (ny, nx) m, tip path (K,3) m, swell of its ground: loose / bank - 1) in order;
    before, loose (ny, nx) m."""
    spill, ground, low = 0.0, before, np.full(before.shape, np.inf)
    stations = np.full(before.shape, -1, np.int64)
    spilled_at: dict[int, float] = {}
    loose = np.nan_to_num(loose)
    for k, (env, tip, swell) in enumerate(digs):
        swept = swept_loose_m3(ground, env, grid.cell ** 2, swell, loose=loose)
        spill += max(float(swept.sum()) - capacity_m3, 0.0)   # overflow_m3's spill
        if by_fill:
            own = path_stations(grid, swept > 0, tip[:, :2], STATION_M)
            at = station_spills(swept, own, capacity_m3)
            spilled_at.update({b + k * _STATIONS_PER_DIG: v for b, v in at.items()})
        with np.errstate(invalid="ignore"):
            mine = np.isfinite(env) & (env < low)
        st = path_stations(grid, mine, tip[:, :2], STATION_M)
        stations[mine] = np.where(st[mine] >= 0, st[mine] + k * _STATIONS_PER_DIG, -1)
        loose = np.where(cut_cells(ground, env), 0.0, loose)   # what the bucket took is gone
        low, ground = np.fmin(low, env), np.fmin(ground, env)
    return spill, stations, spilled_at


DEFAULT_SWELL = 0.3        # loose / bank - 1 of the natural grounds in models/materials.yaml
# the swell over the soil CNN's class probabilities is taken where its spread is at most this: a 0.03 m³ bank
# (a bucket's) then spills within 0.001 m³ of what it did, half the ground volume's tolerance
MAX_SWELL_SPREAD = 0.03


LIKELY_CLASS = 0.1   # a class this probable bounds the swell that a dig's measured load can give it
BUCKET_FULL = 0.98   # of the heaped capacity: a load measured this full may have spilled, and tells no swell
MIN_BANK_M3 = 0.005  # m³: a smaller swept bank tells no swell (the two volumes' errors over a small ratio)


def bucket_swells(state: RunState, envelopes: dict[int, np.ndarray | None], ground: np.ndarray,
                  capacity_m3: float) -> dict[int, tuple[float, np.ndarray]]:
    """Per dig whose load the bucket camera measured under BUCKET_FULL of the heaped capacity (nothing spilled):
    (its loose volume over the bank its path swept out of `ground` ((ny, nx) m, the ground before the first dig)
    as the digs before it left it, - 1; the (x, y) m centroid of that cut). The paper's indirect volume against
    the direct one, dig by dig: the swell of what the bucket took."""
    bv = state.bucket_volumes
    out: dict[int, tuple[float, np.ndarray]] = {}
    if bv is None or not bv.digs:
        return out
    grid = state.region.grid
    X, Y = grid.centres()
    ground = ground.copy()
    for i in sorted(envelopes):
        env = envelopes[i]
        if env is None:
            continue
        bank = swept_loose_m3(ground, env, grid.cell ** 2, 0.0, min_cut_m=0.0)
        est = bv.digs.get(i)
        v, b = (est.volume_m3 if est is not None else None), float(bank.sum())
        if v is not None and b >= MIN_BANK_M3 and v < BUCKET_FULL * capacity_m3 and 0.0 <= v / b - 1.0 <= 1.0:
            w = bank / b
            out[i] = (v / b - 1.0, np.array([float((w * X).sum()), float((w * Y).sum())]))
        ground = np.fmin(ground, env)
    return out


def class_swell(sc: SegmentClass, table: dict,
                path: str | Path) -> tuple[float | None, str, tuple[float, float] | None]:
    """(the swell (loose / bank - 1) of one dig's ground from its soil classes, None where they do not tell it;
    where it came from, or why not; the swells its likely classes (p >= LIKELY_CLASS) span where they were
    unsure, else None). sc: the dig's footprint class (pipeline.soil_classes.footprint_classes) with a CNN
    class; table: the material table read from `path`."""
    # no probabilities (another classifier): its class alone
    probs = {c: p for c, p in (sc.probabilities or {}).items() if p >= 0.01} or {sc.cnn_class: 1.0}
    loose = {c: (table.get(c) or {}).get("swell") for c in probs}
    absent = [c for c in probs if c not in table]
    bad = [c for c, v in loose.items() if not isinstance(v, (int, float)) or not 1.0 <= v <= 5.0]
    if absent:
        return None, f"{path}: its soil class {absent[0]} is not in the material table", None
    if bad:
        return None, f"{path}: {bad[0]}: no swell (loose / bank, 1-5)", None
    p = np.array(list(probs.values())) / sum(probs.values())
    sw = np.array(list(loose.values()), float) - 1.0
    mean = float(p @ sw)
    spread = float(np.sqrt(p @ (sw - mean) ** 2))
    if spread <= MAX_SWELL_SPREAD:
        where = sc.name.partition(" (")[2].rstrip(")")
        return mean, f"soil class {sc.cnn_class} ({sc.cnn_confidence:.2f}" + (f", {where})" if where else ")"), None
    likely = sw[p >= LIKELY_CLASS]
    why = (f"the soil CNN is unsure: its class {sc.cnn_class} ({sc.cnn_confidence:.2f}) leaves the swell "
           f"{mean:.2f} ± {spread:.2f}")
    return None, why, (float(likely.min()), float(likely.max())) if len(likely) else None


def nearest_load_swells(grid: Grid, missed: dict[int, str], feet: dict[int, np.ndarray],
                        allowed: dict[int, tuple[float, float] | None], measured: dict[int, tuple[float, np.ndarray]],
                        table_range: tuple[float, float]) -> dict[int, tuple[float, str]]:
    """Per dig without a swell from its classes (missed: dig -> why), the swell measured from the load of the
    nearest dig whose bucket did not fill (measured: bucket_swells; nearest by cut centroid, feet: each dig's
    cut cells), held within the swells its likely classes allow where they were unsure (allowed), else within
    the material table's (table_range). A cut too small in the image (a camera low over the ground sees it as
    a sliver a few pixels high) or one the classes leave unsure; the bounds, because a bank a few mm off over
    a shallow cut moves the ratio by 0.2."""
    js = sorted(measured)
    at = np.array([measured[j][1] for j in js])
    X, Y = grid.centres()
    out = {}
    for i, why in missed.items():
        foot = feet.get(i)
        c = np.array([X[foot].mean(), Y[foot].mean()]) if foot is not None and foot.any() else at.mean(0)
        j = js[int(np.argmin(np.hypot(*(at - c).T)))]
        lo, hi = allowed.get(i) or table_range
        out[i] = (min(max(measured[j][0], lo), hi), f"bucket load of dig {j} (no swell from a soil class: {why})")
    return out


def dig_swells(state: RunState, envelopes: dict[int, np.ndarray | None], reference: np.ndarray,
               notes: list[str], ground: np.ndarray | None = None,
               capacity_m3: float | None = None) -> dict[int, tuple[float, str]]:
    """Per dig, (the swell of the ground it dug: loose / bank - 1, where it came from): MonitorConfig.swell
    where given; else from the soil CNN's class probabilities of the ground the bucket cut, as the reference
    image shows it (class_swell); else, with the ground before the digs and the bucket's heaped capacity, from
    the load of the nearest dig whose bucket did not fill (nearest_load_swells); else DEFAULT_SWELL. Appends a
    note where some digs fell back to the default."""
    import yaml

    from perception.map5d import load_material_table
    from pipeline.soil_classes import footprint_classes
    cfg = state.cfg
    given = [i for i, e in envelopes.items() if e is not None]
    if cfg.swell is not None:
        return {i: (float(cfg.swell), "MonitorConfig.swell") for i in given}
    with np.errstate(invalid="ignore"):
        feet = {i: state.region.roi & np.isfinite(envelopes[i]) & ~(envelopes[i] >= reference - UNTOUCHED_M)
                for i in given}
    classes, why = footprint_classes(state, {i: f for i, f in feet.items() if f.any()})
    path = cfg.materials or MATERIALS_YAML
    try:   # the 5D map's reader: a mapping of names to fields
        table = load_material_table(path)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise RecordingError(f"{path}: cannot read the material table ({' '.join(str(exc).split())})") from None
    out: dict[int, tuple[float, str]] = {}
    missed: dict[int, str] = {}   # dig -> why its classes gave no swell
    allowed: dict[int, tuple[float, float] | None] = {}
    for i in given:
        sc = classes.get(i)
        if sc is None or sc.cnn_class is None:
            missed[i] = why or (sc.note if sc is not None else "it cut no ground")
            continue
        swell, source, allowed[i] = class_swell(sc, table, path)
        if swell is None:
            missed[i] = source
        else:
            out[i] = (swell, source)
    measured = bucket_swells(state, envelopes, ground, capacity_m3) if missed and ground is not None else {}
    known = [v["swell"] - 1.0 for v in table.values() if isinstance(v, dict)
             and isinstance(v.get("swell"), (int, float)) and 1.0 <= v["swell"] <= 5.0]
    if measured and known:
        out.update(nearest_load_swells(state.region.grid, missed, feet, allowed, measured, (min(known), max(known))))
        missed = {}
    out.update({i: (DEFAULT_SWELL, f"default ({reason})") for i, reason in missed.items()})
    if missed:
        notes.append(f"the swell of the spilled soil is the default {DEFAULT_SWELL} for "
                     f"{', '.join(f'dig {i}' for i in missed)} (occlusion.digs[].swell_source says why)")
    return dict(sorted(out.items()))


BLOCKER_CELL_M = 0.05   # m: the capture's terrain as a line-of-sight blocker, this coarse
BLOCKER_REACH_M = 10.0  # m around the dig region
BLOCKER_TOL_M = 0.08    # m along the ray: a hit this close before the guessed ground is that ground (noise)


def _carry_reference(ref: HeightGrid, roi: np.ndarray, digs: dict[int, OcclusionDig],
                     swept_by: dict[int, np.ndarray]) -> None:
    """Each map's unknown cells that no bucket had passed by its dig take the completed reference (CARRIED:
    still the undisturbed ground), where the reference has them (a view, or the plane)."""
    for i, od in digs.items():
        sw = swept_by.get(i)
        c = roi & (od.labels == UNKNOWN) & ref.known & (np.ones(roi.shape, bool) if sw is None else ~np.isfinite(sw))
        if c.any():
            f = od.fused
            f.mean[c], f.var[c], f.count[c] = ref.mean[c], ref.var[c], 1
            if f.filled is not None:
                f.filled[c] = True
            od.labels[c] = CARRIED


def _plane_cells(ref: HeightGrid, ref_labels: np.ndarray, roi: np.ndarray, ceiling, cam: CameraModel,
                 hides=None) -> None:
    """Reference cells no view ever showed before the bucket touched them: the undisturbed ground's robust surface
    through the ground around them (the far side's plane where the terrain hid them, hides(cells, z) -> bool; a
    quadric or the near side's plane where it did not: perception.occlusion.plane_fill), but never above the
    sight line over what hid them (ceiling(cells, z) -> the highest hidden ground: behind a step the plane of
    both levels would stand too high) where the camera would have sampled them at the plane's height (PLANE)."""
    known = ref.known & ~np.isin(ref_labels, (UNKNOWN,)) | (ref.known & ~roi)
    patch = roi & (ref_labels == UNKNOWN)
    done = plane_fill(ref, patch, known, far_from=cam.origin[:2], hides=hides)
    if ceiling is not None and done.any():
        # A cell smaller in the image than a pixel can fall between the pixels' rays: its being unseen is no
        # evidence that anything hid it, and the sight line over its nearer neighbours would only lower it (a
        # camera 0.2 m above the ground 3 m away: such cells took the ceiling 43 mm under their plane, whose
        # error was -1.6 mm over the cut cells)
        X, Y = ref.grid.centres()
        sampled = np.zeros_like(done)
        sampled[done] = cam.footprint_px(np.stack([X[done], Y[done], ref.mean[done]], 1),
                                         ref.grid.cell) >= SAMPLED_PX
        if sampled.any():
            ref.mean[sampled] = np.fmin(ref.mean[sampled], ceiling(sampled, ref.mean[sampled]))
    ref_labels[done] = PLANE


SAMPLED_PX = 1.0  # px²: a visible cell covering at least this much of the image shows up in a capture
DROPOUT_CUT_CLEARANCE_M = 0.1  # m: a reference dropout this far from every cut takes a later view's reading
UNTOUCHED_M = 0.02  # m: a bucket that passed this far above a cell's later surface did not dig it
GROUND_AROUND_M = 0.3  # m: the reference's known cells within this of a hidden cell give the ground around it ...
GROUND_AROUND_PCT = 10.0  # ... as their 10th percentile (a raised layer's foot, not its top)
SPILL_REACH_M = 0.3    # m: within this of a swept cell a later view may read a cut's spill ...
SPILL_ABOVE_PCT = 90.0  # ... where it reads UNTOUCHED_M over this percentile of the ground around (its top)
CUT_BEYOND_PATH_M = 0.06  # m: and within this, the cut itself where it reads UNTOUCHED_M under the ground around's
# low level (GROUND_AROUND_PCT): the cut reaches a cell or two past the bucket's path as the kinematics place it


def _complete_reference(ref: HeightGrid, labels: np.ndarray, seen: HeightGrid, swept: np.ndarray,
                        roi: np.ndarray) -> None:
    """Reference cells the first capture could not see (the bucket at rest in front of the camera, a pile), or
    whose dropout it interpolated, take their height from a later capture that measured them, where the bucket
    never reached down to that ground: it is the ground as it was before the digs, and a measurement beats an
    interpolation (at a grazing view the interpolated dropouts beside relief read high). A bucket whose pass lies
    UNTOUCHED_M under the ground around the cell (_ground_around) dug it, whatever the later view reads; a later
    reading within SPILL_REACH_M of a cut UNTOUCHED_M over the top of the ground around (SPILL_ABOVE_PCT) is the
    cut's spill, and one within CUT_BEYOND_PATH_M of it UNTOUCHED_M under the ground's low level
    (GROUND_AROUND_PCT) the cut's own ground, passed or not (the cut reaches past the bucket's path as the
    kinematics place it). Marked CARRIED in the reference labels; the cells left stay unknown (with reference_plane, the
    plane takes them: _plane_cells)."""
    from scipy.ndimage import distance_transform_edt
    filled = np.zeros_like(seen.known) if seen.filled is None else seen.filled
    with np.errstate(invalid="ignore"):
        untouched = ~np.isfinite(swept) | (swept > seen.mean + UNTOUCHED_M)
    c = roi & ~ref.known & seen.known & ~filled & untouched
    # the later view reads a trench wall's smear 20-50 mm under the cut beside it, under the bucket's pass: a
    # pass below the ground around the cell dug it, whatever the later view reads there
    passed = c & np.isfinite(swept)   # a cell no bucket passed over cannot have been dug
    c[passed] = ~(swept[passed] < _ground_around(ref, passed) - UNTOUCHED_M)
    # m from the nearest swept cell (the transform of a grid with none measures to a point off its corner)
    to_cut = distance_transform_edt(~np.isfinite(swept)) * ref.grid.cell if np.isfinite(swept).any() else \
        np.full(swept.shape, np.inf)
    # an interpolated dropout only away from every cut: beside a trench's wall a later view reads the wall's smear
    c |= roi & (labels == FILLED) & seen.known & ~filled & (to_cut >= DROPOUT_CUT_CLEARANCE_M)
    # the spill of a cut beside the cell raised it above all the ground around, or the cut itself reached it
    # past the bucket's path as the kinematics place it (occlusion_opposite: a cell or two along the first cut's
    # far rim, read 36-90 mm low, and the plane of the hidden patch beside them, fitted on that ring, stood up to
    # 155 mm low): not the ground as it was (where no known reference cell lies within GROUND_AROUND_M, nothing
    # says so, and the later reading is taken)
    near = c & (to_cut <= SPILL_REACH_M)
    low, top = _ground_around(ref, near, (GROUND_AROUND_PCT, SPILL_ABOVE_PCT))
    beside = (to_cut <= CUT_BEYOND_PATH_M)[near]
    c[near] = ~((seen.mean[near] > top + UNTOUCHED_M) | beside & (seen.mean[near] < low - UNTOUCHED_M))
    if c.any():
        ref.mean[c], ref.var[c], ref.count[c] = seen.mean[c], seen.var[c], seen.count[c]
        if ref.filled is not None:
            ref.filled[c] = False
        labels[c] = CARRIED


def _ground_around(ref: HeightGrid, cells: np.ndarray, pct=GROUND_AROUND_PCT) -> np.ndarray:
    """(m, one per cell of `cells`; (len(pct), n) for several percentiles) the pct percentile of the reference's
    known cells in the square of half-side GROUND_AROUND_M about each (NaN where none is known): the ground as it
    was around a hidden cell; by default its low level (GROUND_AROUND_PCT), never above a raised layer's foot or a
    slope's lower side within reach; SPILL_ABOVE_PCT, its top."""
    r = max(int(round(GROUND_AROUND_M / ref.grid.cell)), 1)
    q = np.atleast_1d(np.asarray(pct, float))
    out = np.full((len(q), int(cells.sum())), np.nan)
    for n, (j, i) in enumerate(zip(*np.nonzero(cells))):
        z = ref.mean[max(j - r, 0):j + r + 1, max(i - r, 0):i + r + 1]
        z = z[np.isfinite(z)]
        if z.size:
            out[:, n] = np.percentile(z, q)
    return out if np.ndim(pct) else out[0]


def counts(od: OcclusionDig, roi: np.ndarray) -> dict[str, int]:
    """Cells of the ROI: occluded (unseen and not an interpolated dropout), of those rebuilt from the bucket's
    path, carried from the previous map, and unresolved (still unknown); and why the unseen ones were unseen
    (a wall reading: measured, but its points were a trench wall's; a rim reading: a rim behind the far wall
    measured with the wall's points)."""
    occluded = roi & np.isin(od.labels, (REBUILT, CARRIED, UNKNOWN))
    return {"occluded_cells": int(occluded.sum()), "filled_cells": int((occluded & (od.labels == REBUILT)).sum()),
            "carried_cells": int((occluded & (od.labels == CARRIED)).sum()),
            "unresolved_cells": int((occluded & (od.labels == UNKNOWN)).sum()),
            "shadow_cells": int((roi & (od.why == SHADOW)).sum()),
            "out_of_view_cells": int((roi & (od.why == OUT_OF_VIEW)).sum()),
            "dropout_cells": int((roi & (od.why == DROPOUT)).sum()),
            "wall_reading_cells": int((roi & (od.why == WALL_READING)).sum()),
            "rim_reading_cells": int((roi & (od.why == RIM_READING)).sum())}


def true_heights(state: RunState):
    """(heights (D+1, ny, nx) on the region's grid, m) from truth_terrain.npz beside the truth file, or None."""
    npz = state.truth_path.with_name("truth_terrain.npz")
    if not npz.is_file():
        return None
    return truth_on_grid(read_truth_terrain(npz), state.region.grid)


DUG_M = 0.01  # m: a cell whose true ground fell by more than this since the reference was dug


def occlusion_truth(state: RunState) -> dict | None:
    """Scoring stage: per dig, the rebuilt cells' volume against the true surface (m³: sum of (true - rebuilt)
    x cell area over the occluded cells rebuilt), the mean absolute height error there (m), and the occluded
    dug cells left unknown."""
    occ = state.occlusion
    if occ is None or not occ.digs:
        return None
    H = true_heights(state)
    if H is None:
        return None
    roi, A = state.region.roi, state.region.grid.cell ** 2
    out = {}
    for i, od in occ.digs.items():
        if i + 1 >= len(H):
            continue
        true = H[i + 1]
        occluded = roi & np.isin(od.labels, (REBUILT, CARRIED, UNKNOWN))
        rebuilt = occluded & (od.labels == REBUILT)
        known = occluded & (od.labels != UNKNOWN)
        dug = roi & (H[0] - true > DUG_M)
        d = true - od.fused.mean
        out[i] = {"volume_deviation_m3": float(d[rebuilt].sum() * A),
                  "volume_deviation_all_m3": float(d[known].sum() * A),
                  "rebuilt_abs_error_m": float(np.abs(d[rebuilt]).mean()) if rebuilt.any() else None,
                  "occluded_dug_cells": int((occluded & dug).sum()),
                  "occluded_dug_cells_empty": int((occluded & dug & (od.labels == UNKNOWN)).sum()),
                  "occluded_volume_truth_m3": float(((H[0] - true)[known]).sum() * A)}
    return out


def view_occlusion(state: RunState, v: ViewLog) -> None:
    """View hook: the occlusion part's layers (labels, why unseen, fused and rebuilt maps, tip paths), read
    generically, so a layer added to the part shows up without an edit here."""
    log_part_layers(v, state, state.occlusion, "occlusion")
