"""The typed state of one monitoring run: what each stage reads and the part it adds (see monitor.STAGES).

Estimation fills metadata .. ground; truth and scores exist only when a truth file is given; the output
stages record the files they wrote. A new capability adds its part here as one more optional field.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from perception.bucket_volume import PRIOR_TRUST_M, BucketVolume
from perception.heightmap import Grid, HeightGrid
from perception.map5d import Grid5D
from perception.occlusion import CARRIED, FILLED, REBUILT, SEEN, UNKNOWN, CameraModel
from perception.registration import Registration
from perception.volume import LOD_K, VolumeResult
from pipeline.recording import Proprio, RecordingStatus


@dataclass
class MonitorConfig:
    """Defaults run with no configuration; lengths in m."""
    cell: float = 0.02
    registration: str = "gicp"        # the registration table's choice for stereo ground clouds (README)
    min_fitness: float = 0.6        # inlier fraction below which a registration is rejected
    max_rmse: float = 0.03          # m
    max_distance: float = 0.04      # m, ICP correspondence distance
    registration_cell: float = 0.05  # m, the clouds are averaged into an elevation model this fine first
    stable_margin: float = 0.25     # m kept clear around the dig region when registering
    # after a first alignment, the stable cells whose height changed by more than this (or by the clouds' noise)
    # are left out and the capture aligned again (a dump pile, spill); 0: one alignment
    change_mask_m: float = 0.01
    # the maps in world on the mean of the ground camera's poses, not on the reference capture's alone: a post's
    # sway scatters every capture's pose about the calibrated mount (perception.registration.mean_pose_correction);
    # measured in the README (Monitoring)
    mount_mean: bool = True
    fill_holes: bool = True
    lod_k: float = LOD_K            # cut / fill count a cell beyond lod_k standard errors of its height change
    min_coverage: float = 0.5       # a dig whose region is measured less than this has no volume, a note
    region: list[list[float]] | None = None  # dig region polygon [[x, y], ...] m; default: the metadata's
    # terrain segments to classify: [{"name", "x": [min, max], "y": [min, max]} or {"name", "polygon"}];
    # default: the recording scenario's (a field log without them gets no segment classes, with a note)
    segments: list[dict] | None = None
    soil_weights: Path | None = None  # soil-CNN weights; default: the shipped models/soil_cnn.pt
    bucket_noise_m: float | None = None  # bucket-camera depth noise (1 sigma) at the bucket, m; default: from the
    # stereo model sigma_z = z^2 sigma_d / (f b) at the scan's median depth, f from camera_info
    bucket_disparity_sigma_px: float = 0.1  # the bucket camera's disparity noise, px (a ZED's)
    bucket_baseline_m: float = 0.12          # the bucket camera's stereo baseline, m (a ZED's)
    bucket_mesh: Path | None = None   # the bucket's CAD mesh; default: the project's models/meshes/bucket.stl
    # a bucket camera on a link (the arm): how well the kinematics puts the bucket relative to it, m (only the
    # bucket's own linkage lies between them); where a full bucket shows only its rims' plane, the rest of the
    # pose is taken from the kinematics when this is within perception.bucket_volume.PRIOR_TRUST_M
    bucket_link_prior_m: float = PRIOR_TRUST_M
    # a calibration fitted on another run (its metrics.json, or a JSON with slope and offset_m3): ground
    # volume is then predicted from this run's bucket volumes alone and scored (paper §6.2.3)
    calibration: Path | None = None
    # the 5D map (pipeline.map5d): its cell, how far it reaches past the dig region, and which LiDAR scans it
    # takes: those within map5d_window_s after the reference capture (the reference) and the last capture
    map5d_cell: float = 0.1          # m: a VLP-16 scan of the work area hits 97 % of 0.1 m cells, 18 % of 0.02 m
    map5d_margin_m: float = 0.5
    map5d_window_s: float = 1.0      # s: ten scans at 10 Hz
    lidar_ref_range_m: float | None = None  # the LiDAR's intensity reference range; default: the recording's
    materials: Path | None = None    # material table (reflectivity, ...); default: models/materials.yaml
    view: bool = True                # write view.rrd (pipeline.viewer) with the outputs
    view_max_points: int = 50_000    # per cloud frame in view.rrd: larger frames keep every k-th point
    # occlusion (pipeline.occlusion): the self-filter's machine description and margins, the largest unseen
    # patch with a clear line of sight still interpolated (a stereo dropout), the LVDT noise of the rebuild
    machine_model: Path | None = None  # MJCF or URDF; default: the project's models/excavator.xml
    topics: Path | None = None  # a field log's topic and frame map (pipeline.logs.TopicMap); default: contract names
    self_filter: bool = True
    self_filter_margin_m: float = 0.05   # m around the machine's surface (a field rig's self filter grows it so)
    self_filter_sigmas: float = 3.0      # plus this many depth-noise sigmas along each ray
    # also the points whose ray passes within the margin of the machine within that noise of the point (a
    # silhouette's; perception.machine_model.on_machine): off, measured in the README (Occlusion)
    self_filter_silhouettes: bool = False
    lidar_range_sigma_m: float = 0.03    # the LiDAR's range noise, 1 sigma (a VLP-16's)
    bucket_self_filter_margin_m: float = 0.02  # m: the bucket camera's, close to the links on the bucket's back
    stereo_disparity_sigma_px: float = 0.1  # the ground camera's disparity noise, px (a ZED's)
    stereo_baseline_m: float = 0.12          # the ground camera's stereo baseline, m
    # each stereo point counted in the column its ray meets the ground, not where its depth noise put it
    ray_attribution: bool = True
    # passes of it, each on the grid the one before attributed: a second one sharpens the step a raised layer
    # (or a trench's far wall) shows the camera, whose points the first pass still leaves 50-110 mm under its
    # top a few cells behind it, but costs 3-45 % of the occlusion stage (occlusion.yaml: 0.44 -> 0.50 s a dig,
    # the target's limit; README, Occlusion)
    ray_passes: int = 1
    max_hole_cells: int = 25             # cells: 0.01 m2 at 2 cm
    lvdt_noise_m: float = 1e-4           # m, 1 sigma (the LVDTs' datasheet)
    rebuild_from_trajectory: bool = True
    # the soil fallen back over the bucket's lowest pass on the hidden cells it cut: "station", per station of
    # the bucket's path the seen cells' layer, else the rest of the spill (perception.occlusion.station_fallback;
    # the seen ground within fallback_radius_m of the cut counts as spill landed there); "median", the former
    # rule: the seen cells' median within fallback_radius_m (add_fallback); fallback_radius_m 0: none added
    fallback_radius_m: float = 0.1
    fallback_mode: str = "station"
    # the hidden stations share the rest of the spill as the bucket filled: none before it was full, then what
    # each station added (perception.occlusion.station_spills); off (default): evenly. Measured both ways in the
    # README (Occlusion): it helps side views of trenches dug again in place, and misses the soil slumped over
    # a deep trench's first stations under a far-end view
    spill_by_fill: bool = False
    # a cell the bucket cut whole, measured more than FALLBACK_MAX_M (layer_cap_m) above its lowest pass, holds a wall's
    # points, not its ground: unknown (pipeline.occlusion seen_grid)
    wall_check: bool = True
    # with wall_check, a cell of an earlier trench that this dig's spill cannot reach (farther than
    # fallback_radius_m from its cut) may read at most WALL_MARGIN_M over what the last map knew of it; a higher
    # reading is the far wall's top seen over a floor that the near wall hides: unknown, so carried
    # (perception.occlusion.beyond_spill_layers; at least one cell's reach; off: FALLBACK_MAX_M, as in the
    # dig's own cut)
    older_trench_check: bool = True
    # with wall_check, a cell no bucket passed over, behind a trench's far wall as the camera sees it (within
    # FAR_WALL_BAND_M), measured more than RIM_DROP_M under its last measurement but by less than RIM_MAX_SHARE of
    # the wall in front, holds the wall's points thrown past its top by the range noise: unknown, so carried,
    # with no share of the spill (perception.occlusion.rim_readings)
    rim_check: bool = True
    # a cell is the ground at its centre: one the bucket cut in part is checked against the pass over its centre,
    # and one beside the cut reads the half of its square away from it (perception.occlusion.beside_cut_heights);
    # off: the cells cut whole only, and every point of a cell (measured in the README, Occlusion). Both run
    # with wall_check, on the captures of digs with a recorded path
    cut_edge_cells: bool = True
    # the bucket's envelope over a cell is its pass over the cell's centre (the height field is its cells' centre
    # heights, and the twin cuts a cell to the bucket at its centre); False: the lowest of 3 x 3 points over it
    envelope_at_centre: bool = True
    # the reference capture's isolated spikes (small clusters of cells far above the ground around them: a
    # silhouette's stray points) are made unknown before its dropouts are filled from them
    # (perception.occlusion.isolated_spikes)
    reference_despike: bool = True
    # loose / bank - 1 of the ground dug (the material table's 0.12-0.35), for the spill of an overflowing bucket;
    # None: per dig, the material table's swell of the soil CNN's class of the ground it cut (pipeline.occlusion
    # dig_swells), else 0.3
    swell: float | None = None
    # reference cells no view showed before the bucket reached them: the robust plane of the ground around them
    reference_plane: bool = True


@dataclass(frozen=True)
class Metadata:
    """The recording's metadata record; a bare field log has none (scenario: the file's stem)."""
    scenario: str
    seed: int | None
    dig_region: list[list[float]] | None
    record: dict                    # the whole decoded record (machine, ...)
    digs: int | None = None         # digs the scenario plans (the twin's scenario_config); None for a field log


@dataclass(frozen=True)
class DigRegion:
    """The dig region polygon in world (m), the grid covering it and its cells inside it (roi)."""
    polygon: list[list[float]]
    grid: Grid
    roi: np.ndarray                 # (ny, nx) bool


@dataclass
class Capture:
    """One stereo capture in world (m): the burst after a marker, or one cloud of a field log."""
    kind: str                       # contract.REFERENCE or contract.CAPTURE
    index: int                      # dig index; the reference's is 0
    t: float                        # s since the recording's first message
    points: np.ndarray              # (N, 3)
    frames: int = 0
    frame_t: np.ndarray | None = None   # (F,) s: each frame's stamp
    frame_n: np.ndarray | None = None   # (F,) points of each frame, in order
    removed: int = 0                    # points the self-filter took as the machine's


@dataclass
class BucketFrames:
    """The bucket camera's frames as recorded, read in the captures' pass over the file."""
    frames: list[tuple[float, np.ndarray]]  # (t s, (N, 3) points m in the camera's optical frame)
    extrinsic: Any | None                   # its /tf_static transform (parent <- camera), None where absent
    fx: float | None                        # focal length px from its camera_info, None where absent


@dataclass
class Captures:
    """The pre-excavation reference and the capture after each dig, in recording order, and what the other
    stages take from the same pass over the file (joint states and dig events, the bucket camera's frames)."""
    reference: Capture
    digs: list[Capture]
    cut_off: list[int] = field(default_factory=list)  # digs whose capture the file's truncation cut off
    camera: CameraModel | None = None   # the stereo camera as /tf_static and camera_info give it (world)
    joints: Proprio | None = None       # the joint states (and dig events), None where the log has none
    self_filter_note: str | None = None  # why no self-filter ran, or what it went without (skipped messages)
    bucket: BucketFrames | None = None   # the bucket camera's frames (pipeline.bucket), None where the log has none
    links: Any | None = None             # the link chain on /tf (recording.LinkTfRows), read only without joint states
    link_joints: tuple | None = None     # (Proprio or None, note): what the links give (occlusion.pose_joints)


@dataclass(frozen=True)
class RegistrationCheck:
    """A capture registered to the reference, and whether it passed the fitness / RMSE gate."""
    result: Registration
    accepted: bool

    @property
    def note(self) -> str | None:
        """Why the registration was rejected; None when accepted."""
        r = self.result
        return None if self.accepted else \
            f"registration rejected (fitness {r.fitness:.2f}, rmse {r.rmse * 1000:.1f} mm)"


@dataclass(frozen=True)
class Mount:
    """Where the reference capture's frame lies in world: transform 4x4 (world <- the reference's frame), from
    the mean of `captures` poses of the camera (the reference's and its accepted registrations); the identity,
    with a note, where it was not estimated."""
    transform: np.ndarray
    captures: int
    note: str | None = None


@dataclass
class GroundVolume:
    """One dig's registered height grid and its cut / fill against the reference."""
    grid: HeightGrid
    volume: VolumeResult


@dataclass
class GroundVolumes:
    """The reference height grid and, per accepted dig index, its ground volume; why the others have none."""
    reference: HeightGrid
    digs: dict[int, GroundVolume]
    notes: dict[int, str] = field(default_factory=dict)


@dataclass
class BucketScan:
    """One dig's bucket-camera frames, merged in the bucket frame that the kinematics gives (m)."""
    index: int                      # dig index
    t: float                        # s since the recording's first message, of its first frame
    points: np.ndarray              # (N, 3) in the kinematic bucket frame (perception.bucket's convention)
    pose: np.ndarray                # (4, 4) kinematic bucket -> world at the first frame
    frames: int
    holds: int                      # show markers (bucket poses) the frames came from
    viewpoints: np.ndarray | None = None   # (N, 3) the camera's position for each point, same frame, m
    noise_m: float | None = None    # depth noise (1 sigma) at the bucket from the stereo model, m
    prior_m: float | None = None    # how well the kinematics puts the bucket relative to the camera, m (None: unknown)


@dataclass(frozen=True)
class BucketEstimate:
    """One dig's loose volume in the bucket; volume is None without a scan (note says why)."""
    index: int
    volume: BucketVolume | None
    accumulated_m3: float | None    # sum of the bucket volumes of this and the earlier digs (None once one is missing)
    frames: int = 0
    pose: np.ndarray | None = None  # (4, 4) registered bucket -> world at the first frame
    note: str | None = None

    @property
    def volume_m3(self) -> float | None:
        return None if self.volume is None else self.volume.volume_m3


@dataclass(frozen=True)
class BucketVolumes:
    """The bucket-volume part, per dig index that had a show (or was expected to have one)."""
    digs: dict[int, BucketEstimate]
    mesh: str                       # the CAD mesh used
    note: str | None = None         # e.g. the recording has no bucket camera


@dataclass(frozen=True)
class CalibrationFit:
    """Least squares ground = slope * bucket_accumulated + offset_m3 (m³) over n digs, its r²; swell = 1/slope - 1."""
    slope: float
    offset_m3: float
    r2: float
    n: int
    swell: float
    source: str                     # "this run" or the file it was read from


@dataclass(frozen=True)
class Calibration:
    """The ground-vs-bucket calibration: this run's own fit, the one applied (given, or else this run's), and per
    dig the ground volume predicted from bucket volumes alone with it (m³)."""
    fit: CalibrationFit | None
    applied: CalibrationFit | None
    predicted_m3: dict[int, float]
    note: str | None = None


@dataclass(frozen=True)
class TruthDig:
    """Truth of one dig as truth.json gives it: volumes accumulated in m³ (bucket: that dig's load)."""
    ground_volume_truth_m3: float
    bank_volume_truth_m3: float
    bucket_volume_truth_m3: float
    material: str


@dataclass(frozen=True)
class Truth:
    """truth.json, per dig index."""
    digs: dict[int, TruthDig]


@dataclass(frozen=True)
class DigScore:
    """Ground-volume error (estimate - truth, m³) and whether it meets contract.GROUND_VOLUME."""
    error_m3: float
    within_target: bool


@dataclass(frozen=True)
class DigEstimate:
    """One dig's estimates joined from the stages' parts (ground is None where registration failed)."""
    capture: Capture
    registration: RegistrationCheck
    ground: GroundVolume | None
    ground_note: str | None = None

    @property
    def index(self) -> int:
        return self.capture.index

    @property
    def note(self) -> str | None:
        """Why the dig has no volume; None when it has one."""
        return self.registration.note or self.ground_note


@dataclass(frozen=True)
class SegmentClass:
    """One segment's class from the image: averaged over `windows` crops of `window_px` px."""
    name: str
    polygon: list[list[float]]          # world m
    cnn_class: str | None
    cnn_confidence: float | None
    probabilities: dict[str, float] | None
    windows: int = 0
    window_px: int = 0
    image_box: list[int] | None = None  # u0, v0, u1, v1 of its image area, px
    note: str | None = None


@dataclass(frozen=True)
class SoilClasses:
    """The soil-class part: per segment, the weights used and their reported held-out figures."""
    segments: list[SegmentClass]
    weights: str | None
    classes: list[str]
    model_info: dict
    note: str | None = None


@dataclass
class DigForce:
    """One dig's force index (N): the paper's net bucket-cylinder force at the contact point (world, m; the
    lowest tip point of the contact phases; the map's layer), and the robust alternative, its median over the
    drag."""
    index: int
    force_index_n: float | None
    force_index_drag_median_n: float | None
    contact_point: list | None
    contact_time_s: float | None
    cells: int = 0                  # map cells the bucket's edge swept in the contact phases
    note: str | None = None


@dataclass
class Segment5D:
    """One segment of the final map: its fused layers and materials (names from the material table)."""
    label: int
    cells: int
    centroid_xy: list
    intensity_mean: float | None
    intensity_std: float | None
    force_index_n: float | None
    depth_m: float | None
    cnn_class: str | None
    cnn_confidence: float | None
    material_intensity: str
    material_estimate: str
    posterior: dict


@dataclass
class Map5D:
    """The final 5D map (perception.map5d.Grid5D), its segment labels (-1: none) and per-dig forces."""
    grid: Grid5D | None
    labels: np.ndarray | None
    segments: list[Segment5D] = field(default_factory=list)
    forces: dict[int, DigForce] = field(default_factory=dict)
    scans: int = 0
    reference_scans: int = 0
    coverage: float | None = None   # observed fraction of the dig region's map cells
    note: str | None = None
    las: Path | None = None
    ply: Path | None = None
    splits: list[str] = field(default_factory=list)   # segments the digs' force indices split, in words


@dataclass
class OcclusionDig:
    """One dig's fused map: what the capture saw, what the bucket's path rebuilt, what stays unknown."""
    index: int
    fused: HeightGrid
    labels: np.ndarray              # (ny, nx) int8 perception.occlusion SEEN ... UNKNOWN (UNKNOWN outside the ROI)
    why: np.ndarray                 # (ny, nx) int8 why each unseen cell was unseen (DROPOUT, SHADOW, OUT_OF_VIEW, WALL_READING)
    envelope: np.ndarray | None     # (ny, nx) lowest height the bucket reached in this dig, m (NaN: not passed)
    tip_path: np.ndarray | None     # (K, 3) the cutting edge's centre over the dig's contact phases, world m
    sigma_m: float | None = None    # 1 sigma of a rebuilt cell's height from the LVDT noise, m
    note: str | None = None
    swell: float | None = None      # loose / bank - 1 of the ground it dug, for its bucket's spill
    swell_source: str | None = None  # where that swell came from (the soil class, the configuration, the default)

    def split(self, roi: np.ndarray) -> dict[str, float]:
        """Fractions of the ROI's cells: seen (measured or a filled dropout), carried, rebuilt, unknown."""
        n = max(int(roi.sum()), 1)
        lab = self.labels[roi]
        return {"seen": float(np.isin(lab, (SEEN, FILLED)).sum() / n), "carried": float((lab == CARRIED).sum() / n),
                "rebuilt": float((lab == REBUILT).sum() / n), "unknown": float((lab == UNKNOWN).sum() / n)}


@dataclass
class Occlusion:
    """The reference map (dropouts filled, shadows unknown) and each dig's fused map."""
    reference: HeightGrid
    reference_labels: np.ndarray
    reference_why: np.ndarray
    digs: dict[int, OcclusionDig]
    removed_points: dict[str, int] = field(default_factory=dict)   # self-filter: "reference", "dig <i>"
    note: str | None = None
    reference_spike_cells: int = 0   # region cells of the reference made unknown as isolated spikes


@dataclass
class RunState:
    """Inputs, then one field per stage, filled in STAGES order."""
    recording: Path
    truth_path: Path | None = None
    cfg: MonitorConfig = field(default_factory=MonitorConfig)
    out: Path | None = None
    # estimation
    recording_status: RecordingStatus | None = None
    metadata: Metadata | None = None
    region: DigRegion | None = None
    captures: Captures | None = None
    registration: dict[int, RegistrationCheck] | None = None
    mount: Mount | None = None                          # pipeline.registration: the reference's frame in world
    occlusion: Occlusion | None = None                  # pipeline.occlusion: fused maps (seen + rebuilt)
    ground: GroundVolumes | None = None
    bucket_scans: dict[int, BucketScan] | None = None   # pipeline.bucket: the merged bucket-camera scans
    bucket_volumes: BucketVolumes | None = None         # pipeline.bucket: the loose volume in the bucket
    calibration: Calibration | None = None              # pipeline.calibration: ground vs bucket volume
    soil_classes: SoilClasses | None = None     # pipeline.soil_classes: CNN class per terrain segment
    map5d: Map5D | None = None                          # pipeline.map5d: the 5D map, its segments and dig forces
    # scoring, only with a truth file
    truth: Truth | None = None
    scores: dict[int, DigScore] | None = None
    soil_truth: dict[str, str] | None = None      # segment name -> true material (truth.json segments)
    map5d_truth: dict[int, str] | None = None     # 5D-map segment label -> true material (truth_terrain.npz)
    occlusion_truth: dict | None = None           # pipeline.occlusion: the fused maps against the true terrain
    # outputs, only with an output folder
    plots: list[Path] | None = None
    map5d_files: list[Path] | None = None         # map5d.las, map5d.ply
    view: Path | None = None                      # pipeline.viewer: view.rrd (rerun)
    report: Path | None = None
    metrics_file: Path | None = None
    timing_s: dict[str, float] = field(default_factory=dict)
    viewlog: Any = None   # pipeline.viewer.ViewLog: the view.rrd the stages' view hooks log into, while open

    def reference_to_world(self) -> np.ndarray:
        """4x4: the reference capture's points (as recorded) into world (the mount's mean; else the identity)."""
        return np.eye(4) if self.mount is None else self.mount.transform

    def reference_points(self) -> np.ndarray:
        """(N,3) the reference capture's points in world, m (through reference_to_world)."""
        M = self.reference_to_world()
        return self.captures.reference.points @ M[:3, :3].T + M[:3, 3]

    def capture_to_world(self, index: int) -> np.ndarray:
        """4x4: the capture after dig `index` into world, through its registration onto the reference."""
        return self.reference_to_world() @ self.registration[index].result.transform

    def estimates(self) -> list[DigEstimate]:
        """Per-dig estimates in capture order."""
        ground = self.ground.digs if self.ground else {}
        notes = self.ground.notes if self.ground else {}
        return [DigEstimate(c, self.registration[c.index], ground.get(c.index), notes.get(c.index))
                for c in self.captures.digs]

    def truth_of(self, index: int) -> TruthDig | None:
        """Truth of a dig, None without a truth file or entry."""
        return self.truth.digs.get(index) if self.truth else None

    def score_of(self, index: int) -> DigScore | None:
        """Score of a dig, None without truth or estimate."""
        return self.scores.get(index) if self.scores else None
