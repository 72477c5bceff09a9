"""The paper's indirect estimate (issue 8, item 3): a scan of the bucket registered to its CAD mesh, the
soil's surface in it, and the loose volume between that surface and the bucket's inner surface.

Frames: the bucket body frame of perception/bucket.py (opening on z = 0, cavity at z > 0, the opening faces
-z, y across the width). `transform` maps the bucket frame into the scan's frame (p_scan = T p_bucket).

Crop: the scan is first cut to the mesh's bounding box in the guessed frame, grown by the guess's
uncertainty `max_offset_m` plus a margin (and by HEAP_MAX_M more on the opening's side, where a heap can
stand), so that ground, walls and the machine around the bucket neither pull the fit nor lower its fitness.
After registration, fitness counts only what lies in the bucket's own box.

Registration uses the bucket, not the soil: ICP against the mesh's own triangles (exact closest points, no
sampling error) on voxel means of the scan, with a correspondence distance shrinking from the guess's
uncertainty to a few noise widths and a Tukey kernel at that distance. The residual is the distance to the
face along its normal, or, past a face's edge by more than the noise explains (RIM_SLACK, EDGE_SLACK), the
distance to that edge: a plate seen alone then fixes its in-plane position by its outline, which for a
full bucket (soil over every inner wall) is what pins the pose along the tip's outer facet. Soil is kept
out by the scan's local normals, which must agree with the face's (past a rim, where soil can lie; past an
edge between two faces lies only the outside of a convex corner), and, while the pose is coarse, by taking
only the side plates inside the cavity (a thin load lies near the floor and parallel to it), then by
leaving out what lies deeper inside the cavity or over the opening than the current distance. The mesh is
a shell without thickness, as the twin's bucket.

Volume: the soil's surface is rasterised on a grid over the opening; a point on the floor's own face says
the column is bare, a point off the mesh is the soil's surface, and a column that shows soil takes the
soil's points. A shell's outside seen from beside or behind the bucket lies on the same floor as its
inside: with the sensor's `viewpoints` only floor seen from the cavity's side counts as bare; without them,
only floor that faces the opening (BARE_FLOOR_COS). Holes are filled by triangulation, as the issue asks:
linear interpolation over the Delaunay triangulation of the seen cells (scipy's qhull; a trimesh of the
seen surface would be the same triangles), of the surface's height and, apart, of whether it is bare
floor, so that a hole in a bare, curved floor is not filled with a chord above it; cells outside the
triangulation take the nearest seen cell's values. Each column of the cavity (its floor and its near wall
from ray casts of the mesh) then holds the soil between the floor and that surface, plus any heap above
the opening, over the part of the cell inside the mesh's footprint.

No number where it would be a guess: a bucket partly out of view (every strip across the opening's length
and across its width must hold registered points; where the bucket hides its own floor, or a heap hides a
rim, the walls and the soil still fill them, and a quarter of the opening at least must be seen), a scan
noisier on the bucket than `noise_m` says (its gates and the soil's segmentation assume it), a poor fit.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from perception.bucket import Bucket

MIN_POINTS = 200            # a scan with fewer finite points is not a bucket scan
MIN_BUCKET_POINTS = 150     # registered points on the mesh needed to trust the fit
MAX_RMSE_M = 0.008          # rejected above: the scan does not match the mesh
MIN_FITNESS = 0.6           # rejected below: much of what should be bucket is not
MAX_NOISE_RATIO = 1.6       # rejected above: the scan is this much noisier on the bucket than noise_m says
MIN_COVERAGE = 0.25         # below: too little of the opening seen to say what it holds
FOOTPRINT_BINS = 8          # strips along the opening's length and across its width, each to be seen
FOOTPRINT_MIN_POINTS = 5
REGISTRATION_SIGMA_M = 5e-4  # the registered pose's error along the opening's normal, 1 sigma, at the least
BARE_FLOOR_COS = 0.7        # without viewpoints, floor steeper than 45 deg from the opening is no evidence
BARE_VIEW_COS = 0.5         # with viewpoints, floor seen at more than 60 deg from its normal is no evidence
FILL_SLOPE = 0.25           # a filled cell's surface is uncertain by this times its distance to a seen cell
MIN_NORMAL_SPREAD = 1e-6    # below: the matched faces are one plane or two (numerically 0), which fix no pose
PRIOR_TRUST_M = 0.002       # ... unless the guess is this good there (the contract's bucket-pose target)
HEAP_MAX_M = 0.25           # points farther above the opening than this are not soil in the bucket
CROP_MARGIN_M = 0.02        # beyond the guess's uncertainty: noise, and the mesh's own round-off
DENSE_POINTS = 100_000      # a cropped scan with more points is averaged in voxels of DENSE_VOXEL_M (per view)
                           # for the volume and the fit's statistics, after the registration
DENSE_VOXEL_M = 0.005       # at the cell: the soil surface is a mean per cell anyway
VIEW_GROUP_M = 0.05         # viewpoints this close are one view (the frames of one hold)
VOXEL_M = 0.003             # registration works on the scan averaged in voxels of this size
# neighbourhoods for the scan's normals (wide, narrow): k voxels within a radius, several voxels and less
# than a facet. On a surface of 3 mm voxels the wide one reaches ~9 mm (32 voxels; 20 mm where they are
# sparse), the narrow one ~7 mm (16; 12 mm). With the narrow one alone, the voxel means' depth noise tilted
# the normals by ~10 deg, and the normal gate kept the voxels whose noise happened to leave theirs right: a
# selection that biased the pitch on partial loads. The narrow one serves only where the wide ones match one
# plane or two (see estimate_bucket_volume)
NORMAL_RADIUS_M = (0.020, 0.012)
NORMAL_NEIGHBOURS = (32, 16)
PLANARITY = 0.25            # a normal only where the neighbours' least spread is well below the next
NORMAL_GATE_DEG = (30.0, 20.0)  # scan and mesh normals must agree: while coarse, and in the last stages
COARSE_POINTS = 3000        # voxels used while the pose is coarse (a seeded random subset),
FINE_POINTS = 6000          # as it gets close (it only brings the pose within the last stage's distance),
LAST_POINTS = 25000         # and in the last stage (40 000 took 1.6 times as long, no better on the scans measured)
STAGE_ITERATIONS = 8
LAST_ITERATIONS = 12
RIM_SLACK = 1.5             # noise widths past a rim that do not pull it
EDGE_SLACK = 1.5            # and past an edge between two faces
STEP_M = 1e-5              # converged: no point of the mesh moves more than this in a step
STAGE_STEP = 0.01          # an earlier stage is done at steps below this fraction of its distance: the next
                           # stage starts within its own distance all the same, and only the last one is the fit


@dataclass(frozen=True)
class BucketVolume:
    """Loose volume in the bucket (m^3, None when rejected) with its 1-sigma, opening coverage (0..1),
    registration fitness (0..1) and RMSE (m), the bucket -> scan transform (4x4), a one-line note and a
    status: "ok", "partial" (registered, the opening partly out of view), "rejected" (a poor fit) or
    "no_bucket" (nothing in the scan constrains a bucket at the guessed pose)."""
    volume_m3: float | None
    sigma_m3: float | None
    coverage: float
    fitness: float
    rmse_m: float
    transform: np.ndarray
    accepted: bool
    note: str
    status: str = "ok"


def estimate_bucket_volume(scan: np.ndarray, bucket: "Bucket", init: np.ndarray | None = None, cell: float = 0.005,
                           noise_m: float = 0.003, max_offset_m: float = 0.05,
                           viewpoints: np.ndarray | None = None, prior_m: float | None = None) -> BucketVolume:
    """Loose soil volume (m^3) in a scanned bucket: (N,3) points (m) in the scan frame, `init` the 4x4 guess of
    bucket -> scan (None: the scan is in the bucket frame), `noise_m` the depth noise (m), `max_offset_m` how
    far (m) any point of the bucket may be from where `init` puts it (rotation included), `viewpoints` the
    sensor's position (m, scan frame) for each point (N,3) or for all (3,), None if unknown; `prior_m` how
    well (m) `init` is known where the scan cannot tell (a camera on the arm sees only the rims' plane of a
    full bucket): within PRIOR_TRUST_M such a fit keeps init along those directions, else it is rejected."""
    a = np.asarray(scan, dtype=float)
    pts, finite = _validate(a)
    vp = _viewpoints(viewpoints, a.shape[0], finite)
    T0 = np.eye(4) if init is None else np.asarray(init, float)
    if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
        raise ValueError("bucket volume: init must be a finite 4x4 transform (bucket -> scan)")
    for name, v in (("cell", cell), ("noise_m", noise_m), ("max_offset_m", max_offset_m)):
        if not (math.isfinite(float(v)) and float(v) > 0):
            raise ValueError(f"bucket volume: {name} must be a finite number > 0 (got {v})")
    pb = _xf(pts - T0[:3, 3], T0[:3, :3].T)  # into the guessed bucket frame
    model = _model(bucket)
    lo, hi = model.bounds
    grow = max_offset_m + max(CROP_MARGIN_M, 3.0 * noise_m)
    box = _in_box(pb, lo, hi, grow, model.z_open - HEAP_MAX_M)
    pb = pb[box]
    if vp is not None:
        vp = _xf(vp[box] - T0[:3, 3], T0[:3, :3].T)
    if len(pb) < MIN_BUCKET_POINTS:
        return _refused(T0, "no_bucket", f"registration rejected: no bucket in view ({len(pb)} of {len(pts)} "
                                         f"points lie within {grow:.3f} m of where the bucket should be)")
    grid = _cavity_grid(bucket, cell)
    T_icp, spread = _register(pb, model, grid, noise_m, max_offset_m)  # voxel means of its own, from all points
    if spread < MIN_NORMAL_SPREAD:
        # only one plane or two matched: a heaped load leaves the rims' narrow strips and a wall or two in
        # view, which the narrow neighbourhoods describe and the wide ones, spanning a rim and the heap beside
        # it, do not. Not by default: on partial loads the narrow normals bias the pitch (to 0.29 deg). Kept
        # only if it fixes the pose within the guess's bound (else it found something else: a plane through
        # the box)
        T2, s2 = _register(pb, model, grid, noise_m, max_offset_m, narrow=True)
        V = np.asarray(bucket.mesh.vertices, float)
        if s2 >= MIN_NORMAL_SPREAD and np.linalg.norm(_xf(V, T2[:3, :3], T2[:3, 3]) - V, axis=1).max() \
                <= max_offset_m:
            T_icp, spread = T2, s2
    T = T0 @ np.linalg.inv(T_icp)
    wt = None  # how many scan points each point of p stands for (None: one each)
    if len(pb) > DENSE_POINTS:
        # a dense scan: its means in voxels below the cell and the noise say as much, in less time; with
        # viewpoints, per view (to VIEW_GROUP_M), so that the two sides of a plate seen from two holds never mix
        pb, vp, wt = _dense_means(pb, vp, DENSE_VOXEL_M)
    p = _xf(pb, T_icp[:3, :3], T_icp[:3, 3])  # in the registered bucket frame
    d_in = max(3.0 * noise_m, 0.006)
    # the pose is known now: what lies beyond the bucket's own box (by the noise) is background, not a miss
    box = _in_box(p, lo, hi, d_in, model.z_open - HEAP_MAX_M)
    p = p[box]
    wt = np.ones(len(p)) if wt is None else wt[box]
    if vp is not None:
        vp = _xf(vp[box], T_icp[:3, :3], T_icp[:3, 3])
    d, face_n = _closest(model, p)
    on_mesh = d < d_in
    inside = grid.in_load_region(p)
    # counts in scan points, not voxel means: the thresholds on them then do not depend on DENSE_VOXEL_M
    n_in = int(round(float(wt[on_mesh].sum())))
    rmse = float(np.sqrt(np.mean(d[on_mesh] ** 2))) if on_mesh.any() else float("inf")
    should_be_bucket = ~inside | on_mesh
    fitness = n_in / max(float(wt[should_be_bucket].sum()), 1.0)
    fit = f"{n_in} points on the bucket, fitness {fitness:.2f}, rmse {rmse * 1000:.1f} mm"
    # a bucket in view puts thousands of points on the mesh; a few hundred on one plane or two are background
    if n_in < MIN_BUCKET_POINTS or (spread < MIN_NORMAL_SPREAD and n_in < 10 * MIN_BUCKET_POINTS):
        return _refused(T, "no_bucket", f"registration rejected: no bucket in view ({fit})", fitness, rmse)
    prior_note = None
    if spread < MIN_NORMAL_SPREAD:
        if prior_m is None or not prior_m <= PRIOR_TRUST_M:
            return _refused(T, "rejected", f"registration rejected: what matches the bucket does not fix its pose "
                                           f"(one plane or two); {fit}", fitness, rmse)
        prior_note = (f"the scan fixes only one plane or two of the bucket; the pose along the rest is the "
                      f"kinematic guess (known to {prior_m * 1000:.1f} mm)")
    if rmse > MAX_RMSE_M or fitness < MIN_FITNESS:
        return _refused(T, "rejected", f"registration rejected: {fit}", fitness, rmse)
    # the gates and the soil's segmentation assume noise_m: a noisier scan would pass them with a wrong number
    near = ~inside & (d < 4.0 * noise_m)
    sigma_seen = float(np.median(d[near]) / 0.6745) if wt[near].sum() >= MIN_BUCKET_POINTS else 0.0
    if sigma_seen > MAX_NOISE_RATIO * noise_m:
        return _refused(T, "rejected", f"registration rejected: the scan's noise on the bucket is about "
                                       f"{sigma_seen * 1000:.1f} mm, above the {noise_m * 1000:.1f} mm assumed "
                                       f"(noise_m); {fit}", fitness, rmse)
    s = grid.volume(p, on_mesh, face_n, d_in, noise_m, rmse, n_in, vp)
    strips = _footprint_seen(bucket, p)
    cov = round(s.coverage, 4)
    fitness, rmse = round(fitness, 6), round(rmse, 6)
    if strips < 1.0 or s.coverage < MIN_COVERAGE:
        return BucketVolume(None, None, cov, fitness, rmse, T, True,
                            f"the bucket is partly out of view ({strips:.0%} of its length or width seen, "
                            f"{s.coverage:.0%} of the opening): no volume", "partial")
    return BucketVolume(s.volume_m3, s.sigma_m3, cov, fitness, rmse, T, True, prior_note or "ok")


def _footprint_seen(bucket, p: np.ndarray) -> float:
    """Least fraction, along the opening's length or its width, of FOOTPRINT_BINS strips across the opening
    that hold registered points (bucket or soil): where the camera's view cuts the bucket, strips go empty;
    where the bucket hides its own floor or the heap hides a rim, none does (the walls and soil fill them)."""
    op = np.asarray(bucket.opening, float)
    fr = []
    for a in (0, 1):
        lo, hi = op[:, a].min(), op[:, a].max()
        k = np.floor((p[:, a] - lo) / (hi - lo) * FOOTPRINT_BINS).astype(int)
        k = k[(k >= 0) & (k < FOOTPRINT_BINS)]
        fr.append(float((np.bincount(k, minlength=FOOTPRINT_BINS) >= FOOTPRINT_MIN_POINTS).mean()))
    return min(fr)


def _refused(T, status: str, note: str, fitness: float = 0.0, rmse: float = float("inf")) -> BucketVolume:
    return BucketVolume(None, None, 0.0, round(fitness, 6), round(rmse, 6) if math.isfinite(rmse) else rmse,
                        T, False, note, status)


def offset_bound(bucket: "Bucket", translation_m: float, rotation_deg: float) -> float:
    """How far (m) a point of the bucket's mesh moves at most when its pose is off by `translation_m` m and
    `rotation_deg` degrees about its origin: the `max_offset_m` of a guess that good."""
    r = float(np.linalg.norm(np.asarray(bucket.mesh.vertices, float), axis=1).max())
    return float(translation_m) + 2.0 * r * math.sin(math.radians(float(rotation_deg)) / 2.0)


def pose_from_xyz_rpy(x: float, y: float, z: float, roll_deg: float, pitch_deg: float,
                      yaw_deg: float) -> np.ndarray:
    """4x4 transform from a translation (m) and roll, pitch, yaw (degrees; extrinsic x-y-z: R = Rz Ry Rx)."""
    r, p, w = (math.radians(float(a)) for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cw, sw = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(w), math.sin(w)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cw, -sw, 0], [sw, cw, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ Rx
    T[:3, 3] = [float(x), float(y), float(z)]
    return T


def xyz_rpy_from_pose(T: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Translation (m) and roll, pitch, yaw (degrees; extrinsic x-y-z, R = Rz Ry Rx) of a 4x4 transform."""
    R = np.asarray(T, float)[:3, :3]
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll, yaw = math.atan2(R[2, 1], R[2, 2]), math.atan2(R[1, 0], R[0, 0])
    else:  # pitch +-90 deg: only roll - yaw (or their sum) is defined; put it all in roll
        roll, yaw = math.atan2(-R[1, 2], R[1, 1]), 0.0
    x, y, z = (float(v) for v in np.asarray(T, float)[:3, 3])
    return x, y, z, math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def bucket_from_mesh(mesh_path: str | Path) -> "Bucket":
    """A perception.bucket.Bucket from a CAD mesh alone (STL, PLY, OBJ; m; an open-topped shell in the bucket
    frame: opening on z = 0 facing -z), for a bucket that the machine file does not describe."""
    from perception.bucket import Bucket, hip_roof_volume, load_mesh, opening_corners, volume_under_opening
    if not Path(mesh_path).is_file():
        raise ValueError(f"{mesh_path}: no such file")
    mesh = load_mesh(mesh_path)
    v = np.asarray(mesh.vertices, float)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{mesh_path}: the mesh has non-finite vertices")
    size = float(np.ptp(v, axis=0).max())
    if not 0.05 <= size <= 10.0:
        raise ValueError(f"{mesh_path}: the mesh is {size:g} across; a bucket in metres is 0.05 to 10 m")
    try:
        opening = opening_corners(mesh)
    except ValueError as exc:
        raise ValueError(f"{mesh_path}: {exc}") from None
    z0, tol = float(opening[:, 2].mean()), 1e-3 * size
    if np.ptp(opening[:, 2]) > tol or abs(z0) > tol or v[:, 2].min() < z0 - tol or v[:, 2].max() <= z0 + tol:
        raise ValueError(f"{mesh_path}: not in the bucket frame: its opening must lie on z = 0 with the cavity "
                         f"at z > 0 (opening corners at z {opening[:, 2].min():.3f}..{opening[:, 2].max():.3f} m, "
                         f"mesh z {v[:, 2].min():.3f}..{v[:, 2].max():.3f} m)")
    struck = volume_under_opening(mesh, opening)
    yc = float(opening[:, 1].mean())
    width = float(np.ptp(opening[:, 1]))
    profile = None
    for dy in (0.0, 1e-4 * size, -1e-4 * size):  # a plane through a vertex row can miss: nudge it
        sec = mesh.section(plane_origin=[0.0, yc + dy, 0.0], plane_normal=[0.0, 1.0, 0.0])
        if sec is not None and len(sec.entities):
            ent = max(sec.entities, key=lambda e: len(e.points))
            profile = np.asarray(sec.vertices, float)[ent.points][:, [0, 2]]
            break
    if profile is None or len(profile) < 3:
        raise ValueError(f"{mesh_path}: no cross-section at mid-width (y = {yc:.3f} m): not a bucket shell")
    if profile[0, 0] > profile[-1, 0]:  # as the machine file: from the back, next to pin D, to the tip
        profile = profile[::-1]
    far = opening[np.argsort(opening[:, 0])[-2:]]
    edge = far[np.argsort(far[:, 1])]
    return Bucket(mesh=mesh, profile=profile, width=width, struck_m3=struck,
                  heaped_m3=struck + hip_roof_volume(opening), opening=opening, cutting_edge=edge)


def _validate(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The scan's finite points, and which rows they were."""
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"bucket volume: the scan must be an (N, 3) array of points (got shape {a.shape})")
    finite = np.all(np.isfinite(a), axis=1)
    if finite.sum() < MIN_POINTS:
        raise ValueError(f"bucket volume: the scan has {int(finite.sum())} finite points, at least {MIN_POINTS} "
                         f"are needed")
    return a[finite], finite


def _viewpoints(viewpoints, n: int, finite: np.ndarray) -> np.ndarray | None:
    """(M,3) sensor positions of the finite points, from one (3,) or one per point (N,3); None if unknown."""
    if viewpoints is None:
        return None
    v = np.asarray(viewpoints, dtype=float)
    if v.shape == (3,):
        v = np.broadcast_to(v, (n, 3))
    if v.shape != (n, 3) or not np.all(np.isfinite(v[finite])):
        raise ValueError(f"bucket volume: viewpoints must be a finite (3,) or (N, 3) array, N = {n} points (got "
                         f"shape {v.shape})")
    return np.array(v[finite])


def _in_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray, grow: float, z_heap: float) -> np.ndarray:
    """Points within `grow` m of the box lo..hi, the box reaching up (-z) to z_heap over the opening."""
    lo = np.array([lo[0], lo[1], min(lo[2], z_heap)]) - grow
    hi = np.asarray(hi, float) + grow
    return np.all((p >= lo) & (p <= hi), axis=1)


@dataclass
class _Model:
    """The mesh as the estimator uses it: triangles in a ray-casting scene, their normals, its box."""
    scene: object
    normals: np.ndarray
    free: np.ndarray        # (F, 3) bool: face edge v0v1, v1v2, v2v0 is a free edge (a rim)
    bounds: np.ndarray
    z_open: float
    size: float


_CACHE: dict = {}


def _key(bucket) -> str:
    """The mesh's content, not its id(): a freed mesh's id can come back for another mesh."""
    m = bucket.mesh
    h = hashlib.sha1(np.ascontiguousarray(m.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(m.faces, np.int64).tobytes())
    return h.hexdigest()


def _model(bucket) -> _Model:
    """The ray-casting scene of the CAD mesh, with its face normals (cached per mesh)."""
    key = ("model", _key(bucket))
    if key not in _CACHE:
        import open3d as o3d
        import trimesh
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(np.asarray(bucket.mesh.vertices, np.float32), np.asarray(bucket.mesh.faces, np.uint32))
        bounds = np.asarray(bucket.mesh.bounds, float)
        mesh = bucket.mesh
        free = np.zeros(3 * len(mesh.faces), bool)  # mesh.edges: face f's edge k is row 3 f + k
        free[trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)] = True
        fn = np.asarray(mesh.face_normals, float)
        _CACHE[key] = _Model(sc, fn, free.reshape(-1, 3), bounds,
                             float(np.mean(np.asarray(bucket.opening)[:, 2])),
                             float(np.linalg.norm(bounds[1] - bounds[0]) / 2.0))
    return _CACHE[key]


def _closest(model: _Model, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (m) of each point to the mesh, and the normal of the face it is closest to."""
    import open3d as o3d
    r = model.scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
    d = np.linalg.norm(p - r["points"].numpy().astype(float), axis=1)
    return d, model.normals[r["primitive_ids"].numpy().astype(np.int64)]


def _downsample(pb: np.ndarray, voxel: float, cap: int, narrow: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """At most `cap` means of the scan in voxels of `voxel` m (a seeded random order: any prefix is a fair
    sample) and their normals (unit, unoriented; nan where the neighbourhood is no plane) over the wide
    neighbourhood, or with `narrow` the narrow one.

    Plain numpy and scipy, single-threaded: Open3D's OpenMP loops stall when other processes hold the cores."""
    allv = _cell_means(pb, voxel)
    v = allv[np.random.default_rng(0).permutation(len(allv))[:cap]]
    r, k = NORMAL_RADIUS_M[int(narrow)], NORMAL_NEIGHBOURS[int(narrow)]
    return v, _normals(*_neighbours(v, allv, max(r, 3.0 * voxel), k))


def _neighbours(v: np.ndarray, allv: np.ndarray, radius: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, k, 3) neighbours in allv of each point of v within `radius` m, and which of them are real."""
    from scipy.spatial import cKDTree
    # one thread: on a shared machine (CI beside it) a second worker waits for a core and costs more than it saves
    # an unbalanced tree builds in half the time and finds the same exact neighbours
    tree = cKDTree(allv, balanced_tree=False, compact_nodes=False)
    dist, idx = tree.query(v, k=k, distance_upper_bound=radius)
    return allv[np.minimum(idx, len(allv) - 1)], np.isfinite(dist)


def _normals(nb: np.ndarray, have: np.ndarray) -> np.ndarray:
    """Unit normals (unoriented) of each point's neighbours (N, k, 3; `have` marks the real ones); nan where
    they make no plane: a strip (a patch cut by a rim) or a blob, whose correspondences are left out."""
    hv = have.astype(float)
    cnt = hv.sum(axis=1)
    mean = np.einsum("nki,nk->ni", nb, hv) / np.maximum(cnt, 1)[:, None]  # a sum over the middle axis is slow
    d = (nb - mean[:, None, :]) * hv[..., None]
    lam, vec = np.linalg.eigh(d.transpose(0, 2, 1) @ d)  # batched matmul: several times faster than einsum
    nrm = vec[:, :, 0]  # the least-spread direction of the neighbours
    nrm[(cnt < 6) | (lam[:, 0] > PLANARITY * lam[:, 1])] = np.nan
    return nrm


def _cells(p: np.ndarray, size: float) -> tuple[np.ndarray, int]:
    """Index of each point's cube of `size` m, and how many cubes hold points."""
    k = np.floor((p - p.min(axis=0)) / size).astype(np.int64)
    n = k.max(axis=0) + 1
    _, inv = np.unique((k[:, 0] * n[1] + k[:, 1]) * n[2] + k[:, 2], return_inverse=True)
    inv = inv.ravel()
    return inv, int(inv.max()) + 1


def _cell_means(p: np.ndarray, size: float) -> np.ndarray:
    """Mean of the points in each cube of `size` m that holds any."""
    inv, m = _cells(p, size)
    cnt = np.bincount(inv, minlength=m)
    return np.stack([np.bincount(inv, p[:, a], m) for a in range(3)], 1) / cnt[:, None]


def _dense_means(p: np.ndarray, vp: np.ndarray | None,
                 size: float) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Means of the points (and their viewpoints) in each cube of `size` m, per viewpoint group, and how many
    points each mean is of."""
    if vp is None:
        inv, m = _cells(p, size)
        cnt = np.bincount(inv, minlength=m).astype(float)
        return np.stack([np.bincount(inv, p[:, a], m) for a in range(3)], 1) / cnt[:, None], None, cnt
    # the view groups numbered in the lexicographic order of their cells, as np.unique(axis=0) would, but on one
    # int64 key per point: unique over rows sorts a structured view, several times slower
    gc = np.floor(vp / VIEW_GROUP_M).astype(np.int64)
    gc -= gc.min(axis=0)
    gn = gc.max(axis=0) + 1
    _, g = np.unique((gc[:, 0] * gn[1] + gc[:, 1]) * gn[2] + gc[:, 2], return_inverse=True)
    k = np.floor((p - p.min(axis=0)) / size).astype(np.int64)
    n = k.max(axis=0) + 1
    _, inv = np.unique(((g.ravel() * n[0] + k[:, 0]) * n[1] + k[:, 1]) * n[2] + k[:, 2], return_inverse=True)
    inv = inv.ravel()
    m = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=m)[:, None]
    mean = lambda a: np.stack([np.bincount(inv, a[:, j], m) for j in range(3)], 1) / cnt  # noqa: E731
    return mean(p), mean(vp), cnt[:, 0].astype(float)


def _xf(p: np.ndarray, R: np.ndarray, t: np.ndarray | None = None, rows: int = 8192) -> np.ndarray:
    """p @ R.T + t for (N, 3) points (m), in blocks of `rows`: the same numbers, but OpenBLAS threads a long
    (N, 3) x (3, 3) product, and on a shared machine its threads' waits cost more than the product itself."""
    out = np.empty((len(p), 3))
    Rt = np.ascontiguousarray(np.asarray(R, float).T)
    for i in range(0, len(p), rows):
        np.matmul(p[i:i + rows], Rt, out=out[i:i + rows])
    if t is not None:
        out += t
    return out


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _register(pb: np.ndarray, model: _Model, grid, noise_m: float, max_offset_m: float,
              narrow: bool = False) -> tuple[np.ndarray, float]:
    """4x4 taking the scan (in the guessed bucket frame) onto the mesh, and how the directions of its residuals
    spread (the least eigenvalue of their mean outer product: 0 for one plane or two, 1/3 at most).
    narrow: the scan's normals over the narrow neighbourhood instead of the wide one (see
    estimate_bucket_volume)."""
    import open3d as o3d
    # in a seeded random order, so that any prefix is a fair sample: a few thousand while the pose is coarse,
    # many at the end, where the directions that only a plate's outline or a narrow facet fixes need many points
    # there (25 000 of the twin's ~58 000 voxels per dig fit the pose as well as 40 000 did, in 0.6 the time)
    src_all, nrm_all = _downsample(pb, VOXEL_M, LAST_POINTS, narrow)
    T = np.eye(4)
    floor = max(2.5 * noise_m, 0.005)
    dists = [max_offset_m, 0.6 * max_offset_m, 0.35 * max_offset_m, 0.2 * max_offset_m, floor * 1.6, floor]
    stages = sorted(set(max(x, floor) for x in dists), reverse=True)
    for k, dist in enumerate(stages):
        last = k == len(stages) - 1
        coarse = dist > 2.0 * floor
        cap = LAST_POINTS if last else COARSE_POINTS if coarse else FINE_POINTS
        src, nrm = src_all[:cap], nrm_all[:cap]
        cos_gate = math.cos(math.radians(NORMAL_GATE_DEG[0] if coarse else NORMAL_GATE_DEG[1]))
        for _ in range(LAST_ITERATIONS if last else STAGE_ITERATIONS):
            p = _xf(src, T[:3, :3], T[:3, 3])
            r = model.scene.compute_closest_points(o3d.core.Tensor(p.astype(np.float32)))
            q = r["points"].numpy().astype(float)
            fid = r["primitive_ids"].numpy().astype(np.int64)
            n = model.normals[fid]
            dv = p - q
            res = np.einsum("ij,ij->i", dv, n)
            tang = np.sqrt(np.maximum(np.einsum("ij,ij->i", dv, dv) - res ** 2, 0.0))
            # NaN (no plane) compares False: where the neighbourhood makes none, faces or soil meet and the
            # voxel means are biased
            agree = np.abs(np.einsum("ij,ij->i", _xf(nrm, T[:3, :3]), n)) > cos_gate
            # past a face's edge the residual is the distance to the edge, along the line to it: the outline
            # of a plate seen alone then fixes the plate's in-plane position. Past a rim (a free edge) lies
            # soil, so the normals must agree; past an edge between two faces lies only the outside of a
            # convex corner, where the scan's normal belongs to either face
            edge = tang > 1e-6
            full = np.sqrt(res ** 2 + tang ** 2)
            m = np.where(edge[:, None], dv / np.maximum(full, 1e-12)[:, None], n)
            uv = r["primitive_uvs"].numpy().astype(float)
            on = np.stack([uv[:, 1] < 1e-6, uv.sum(axis=1) > 1 - 1e-6, uv[:, 0] < 1e-6], axis=1)
            rim = (on & model.free[fid]).any(axis=1)
            ok = (full < dist) & (agree | (edge & ~rim))
            # past a rim only what noise cannot explain pulls: otherwise the points that noise throws past it,
            # with none thrown back, would pull the rim out by about the noise
            slack = np.where(edge & rim, RIM_SLACK * noise_m, np.where(edge, EDGE_SLACK * noise_m, 0.0))
            ok &= ~edge | (full > slack)
            res = np.where(edge, full - slack, res)
            if coarse:
                # inside the cavity only the side plates: a thin load lies within `dist` of the floor and may
                # be parallel to it, never (in a bucket that holds soil) to the side plates
                ok &= ~grid.in_load_region(p) | (np.abs(n[:, 1]) > 0.9)
            elif not last:
                # soil candidates out: deeper than the pose's uncertainty inside the cavity or over the opening
                ok &= ~grid.in_load_region(p, erode=dist)
            if ok.sum() < 12:
                return T, 0.0
            c = p[ok].mean(axis=0)
            J = np.hstack([np.cross(p[ok] - c, m[ok]), m[ok]])
            w = (1.0 - (res[ok] / dist) ** 2) ** 2  # Tukey's biweight at the correspondence distance
            H = J.T @ (J * w[:, None])
            g = J.T @ (w * res[ok])
            # a direction that the points leave free (a plate seen alone) gets no step, not an arbitrary one
            x = -np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(6), g)
            # a trust region: a linearised step is only good for small motions, and the gates change under it
            x *= min(1.0, math.radians(2.0) / max(np.linalg.norm(x[:3]), 1e-300),
                     0.5 * dist / max(np.linalg.norm(x[3:]), 1e-300))
            dT = np.eye(4)
            dT[:3, :3] = _rodrigues(x[:3])
            dT[:3, 3] = c + x[3:] - dT[:3, :3] @ c  # the rotation is about the points' centroid
            T = dT @ T
            tol = STEP_M if last else max(STEP_M, STAGE_STEP * dist)
            if np.linalg.norm(x[:3]) * model.size < tol and np.linalg.norm(x[3:]) < tol:
                break
    mm = m[ok]  # the directions the residuals pull along: the faces' normals, and towards the edges
    spread = float(np.linalg.eigvalsh(mm.T @ mm / len(mm))[0])
    return np.round(T, 12), spread  # reruns stay bit-identical whatever the summation order


@dataclass(frozen=True)
class _Soil:
    volume_m3: float
    sigma_m3: float
    coverage: float         # seen fraction of the opening's inner cells


@dataclass
class _Grid:
    """Columns of the cavity along bucket z on a cell grid: floor `hi`, near wall or opening `lo`, m."""
    xs: np.ndarray
    ys: np.ndarray
    hi: np.ndarray          # (nx, ny) the floor's z; nan: no cavity in the column
    lo: np.ndarray          # (nx, ny) the near side's z: the opening's where the column opens through it
    opening: np.ndarray     # (nx, ny) bool
    cell: float
    margin: float
    z_open: float
    area: np.ndarray        # (nx, ny) m^2 of each cell over the mesh's footprint
    floor_n: np.ndarray     # (nx, ny, 3) the floor's unit normal, pointing into the cavity

    def index(self, p: np.ndarray):
        i = np.floor((p[:, 0] - self.xs[0]) / self.cell + 0.5).astype(int)
        j = np.floor((p[:, 1] - self.ys[0]) / self.cell + 0.5).astype(int)
        ok = (i >= 0) & (i < len(self.xs)) & (j >= 0) & (j < len(self.ys))
        return np.clip(i, 0, len(self.xs) - 1), np.clip(j, 0, len(self.ys) - 1), ok

    def in_load_region(self, p: np.ndarray, erode: float = 0.0) -> np.ndarray:
        """Points in the cavity or over the opening (farther than `erode` m inside from the walls and rims)."""
        i, j, ok = self.index(p)
        hi, lo, op = self.hi[i, j], self.lo[i, j], self.opening[i, j]
        with np.errstate(invalid="ignore"):
            r = ok & np.isfinite(hi) & (p[:, 2] <= hi - erode) & (
                (p[:, 2] >= lo + erode) | (op & (p[:, 2] >= self.z_open - HEAP_MAX_M)))
        if erode > 0:
            erode = min(erode, 0.01)  # across the rims only a little: the heap next to them is soil too
            xo = self.xs[self.opening.any(axis=1)]
            r &= ((p[:, 0] > xo[0] + erode) & (p[:, 0] < xo[-1] - erode)
                  & (p[:, 1] > self.ys[0] + erode) & (p[:, 1] < self.ys[-1] - erode))
        return r

    def volume(self, p, on_mesh, face_n, d_in, noise_m, rmse, n_in, vp=None) -> _Soil:
        """Volume (m^3), its 1-sigma and how well the opening was seen, from registered points."""
        from scipy.spatial import cKDTree
        i, j, ok = self.index(p)
        x0, x1 = self.xs[self.opening.any(axis=1)][[0, -1]]
        y0, y1 = self.ys[0], self.ys[-1]
        m = self.margin
        # the side plates, rims and near walls are seen edge-on here: their points say nothing of the soil
        use = (ok & self.opening[i, j] & (p[:, 0] > x0 + m) & (p[:, 0] < x1 - m) & (p[:, 1] > y0 + m)
               & (p[:, 1] < y1 - m) & self.in_load_region(p))
        i, j = i[use], j[use]
        # a soil point is the surface, also next to a wall; a bare-floor point puts it on the floor, unless the
        # column shows soil too. The mesh is a shell: its outside, seen from beside or behind the bucket, lies
        # on the same floor, and only a point seen from the cavity's side says the floor is bare there. Where
        # the viewpoints are unknown, only floor that faces the opening counts: the outside seen from above
        # the opening is that of the steep walls (the back, the tip)
        hi = self.hi[i, j]
        fn = self.floor_n[i, j]
        if vp is not None:
            # seen from the cavity's side, and not at grazing incidence: a ray grazing the outside of a steep
            # wall lands, with a few mm of noise, in the next column over, where it looks like bare floor
            ray = vp[use] - p[use]
            inward = np.einsum("ij,ij->i", ray, fn) > BARE_VIEW_COS * np.linalg.norm(ray, axis=1)
        else:
            inward = -fn[:, 2] > BARE_FLOOR_COS
        # on the floor's own face, not on a side plate where it meets the floor
        on_floor = np.abs(np.einsum("ij,ij->i", face_n[use], fn)) > 0.9
        bare = on_mesh[use] & on_floor & (p[use, 2] > hi - d_in) & inward
        soil = ~on_mesh[use]  # on a wall, above the floor: bare wall, or soil against it; either way no evidence
        shape = self.hi.shape
        flat = i * shape[1] + j
        n_soil = np.bincount(flat[soil], minlength=self.hi.size).reshape(shape).astype(float)
        s_soil = np.bincount(flat[soil], p[use, 2][soil], minlength=self.hi.size).reshape(shape)
        n_bare = np.bincount(flat[bare], minlength=self.hi.size).reshape(shape).astype(float)
        n = np.where(n_soil > 0, n_soil, n_bare)
        with np.errstate(invalid="ignore", divide="ignore"):
            z_cell = np.where(n_soil > 0, np.minimum(s_soil / n_soil, self.hi), self.hi)
        X, Y = np.meshgrid(self.xs, self.ys, indexing="ij")
        target = self.opening & (X > x0 + m) & (X < x1 - m) & (Y > y0 + m) & (Y < y1 - m)
        n_target = max(int(target.sum()), 1)
        seen = n > 0
        coverage = float((seen & target).sum() / n_target)
        if not seen.any():
            return _Soil(0.0, 0.0, coverage)
        src = np.argwhere(seen)
        # the surface's height, and whether the cell is bare floor, filled apart: a floor is no plane, and a
        # height interpolated across a bare, curved floor would stand above it
        zs, bare = _linear_fill(src, np.column_stack([z_cell[seen], n_soil[seen] == 0]), shape)
        need = np.isfinite(self.hi) & ~seen
        outside = need & ~np.isfinite(zs)
        gap = np.zeros(shape)
        if need.any():
            dk, k = cKDTree(src).query(np.argwhere(need))
            gap[need] = dk * self.cell
            o = outside[need]  # beyond the triangulation: the nearest seen cell's value
            kk = src[k[o]]
            zs[outside], bare[outside] = zs[kk[:, 0], kk[:, 1]], bare[kk[:, 0], kk[:, 1]]
        col = np.isfinite(self.hi)
        base = np.where(self.opening, -np.inf, self.lo)  # an opening column also holds the heap above it
        # a filled cell is bare only when every seen cell around it is: between bare floor and soil the
        # interpolated surface height already runs down to the floor
        bare_cell = np.where(need, bare > 1.0 - 1e-6, bare >= 0.5)
        thick = np.where(col & ~bare_cell, np.clip(self.hi - np.maximum(base, zs), 0.0, None), 0.0)
        a = self.area
        vol = float((thick * a).sum())
        loaded = thick > 0
        # 1 sigma: depth noise per observed cell (independent); a shared offset of the registered surface over
        # the loaded area (the pose's error along the opening's normal, which the fit's own statistics
        # understate: not below what the tests measure); the filled cells' surface, uncertain by a few noise
        # widths plus a slope times the distance to the nearest seen cell (all correlated: a hole is a guess)
        var_cells = float(((noise_m ** 2 / np.maximum(n, 1)) * (seen & loaded) * a * a).sum())
        var_reg = (float(a[loaded].sum()) * max(rmse / np.sqrt(max(n_in, 1)), REGISTRATION_SIGMA_M)) ** 2
        var_fill = float((a * (2.0 * noise_m + FILL_SLOPE * gap))[need & loaded].sum()) ** 2
        return _Soil(vol, float(np.sqrt(var_cells + var_reg + var_fill)), coverage)


def _linear_fill(ij: np.ndarray, val: np.ndarray, shape: tuple[int, int]) -> list[np.ndarray]:
    """Grids (shape) of each column of `val` (K, m) given at the cells `ij` (K, 2 indices), interpolated
    linearly over their Delaunay triangulation in between; nan outside it."""
    from scipy.spatial import Delaunay
    out = np.full(shape + (val.shape[1],), np.nan)
    out[ij[:, 0], ij[:, 1]] = val
    try:
        tri = Delaunay(ij.astype(float))
    except Exception:  # fewer than 3 cells, or all on a line: no triangulation, every fill extrapolates
        return [out[..., k] for k in range(val.shape[1])]
    P = ij[tri.simplices]  # (S, 3, 2) integer corners
    e1, e2 = P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]
    area2 = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    # Pick's theorem: a triangle on cell centres covers a cell other than its corners only if its area > 1/2;
    # rasterising just those is what scipy's find_simplex would do, without its slow search outside the hull
    # all those triangles at once (their cells in the loop's order, the later triangle's value where two share
    # an edge): a Python loop over them took a tenth of the estimate
    S = np.flatnonzero(area2 > 1)
    if len(S):
        Ps = P[S]
        lo, hi = Ps.min(axis=1), Ps.max(axis=1)
        ny = hi[:, 1] - lo[:, 1] + 1
        cnt = (hi[:, 0] - lo[:, 0] + 1) * ny
        t = np.repeat(np.arange(len(S)), cnt)
        q = np.arange(len(t)) - np.repeat(np.cumsum(cnt) - cnt, cnt)  # the cell's place in its triangle's box
        I, J = lo[t, 0] + q // ny[t], lo[t, 1] + q % ny[t]
        a = Ps[:, 0].astype(float)
        M00, M01 = (Ps[:, 1, 0] - Ps[:, 0, 0]).astype(float), (Ps[:, 2, 0] - Ps[:, 0, 0]).astype(float)
        M10, M11 = (Ps[:, 1, 1] - Ps[:, 0, 1]).astype(float), (Ps[:, 2, 1] - Ps[:, 0, 1]).astype(float)
        det = M00 * M11 - M01 * M10
        dx, dy = I - a[t, 0], J - a[t, 1]
        l1 = (M11[t] * dx - M01[t] * dy) / det[t]
        l2 = (M00[t] * dy - M10[t] * dx) / det[t]
        lam = np.stack([1.0 - l1 - l2, l1, l2], axis=1)
        k = np.all(lam >= -1e-9, axis=1)
        vv = val[tri.simplices[S]]  # (S, 3 corners, m)
        out[I[k], J[k]] = np.einsum("nc,ncm->nm", lam[k], vv[t[k]])
    return [out[..., k] for k in range(val.shape[1])]


def _cavity_grid(bucket, cell: float) -> _Grid:
    key = ("grid", _key(bucket), cell)
    if key in _CACHE:
        return _CACHE[key]
    import open3d as o3d
    model = _model(bucket)
    lo_b, hi_b = model.bounds
    axes, weights = [], []
    mids = []
    for a in (0, 1):
        # cells centred on the mesh's extent; an edge cell counts for the part of it over the mesh, its column
        # cast through the middle of that part, so that the grid's cavity is the mesh's, not a cell short
        k = max(int(math.ceil((hi_b[a] - lo_b[a]) / cell - 1e-4)), 1)  # float32 vertices: 74.0000002 is 74
        c = 0.5 * (lo_b[a] + hi_b[a]) + (np.arange(k) - (k - 1) / 2.0) * cell
        c0, c1 = np.maximum(c - cell / 2, lo_b[a]), np.minimum(c + cell / 2, hi_b[a])
        axes.append(c)
        weights.append(np.clip((c1 - c0) / cell, 0.0, 1.0))
        mids.append(0.5 * (c0 + c1))
    xs, ys = axes
    X, Y = np.meshgrid(mids[0], mids[1], indexing="ij")
    n = X.size
    top, bot = hi_b[2] + 1.0, lo_b[2] - 1.0
    rays_dn = np.column_stack([X.ravel(), Y.ravel(), np.full(n, top), np.zeros(n), np.zeros(n), -np.ones(n)])
    rays_up = np.column_stack([X.ravel(), Y.ravel(), np.full(n, bot), np.zeros(n), np.zeros(n), np.ones(n)])
    t_dn = model.scene.cast_rays(o3d.core.Tensor(rays_dn.astype(np.float32)))["t_hit"].numpy().astype(float)
    t_up = model.scene.cast_rays(o3d.core.Tensor(rays_up.astype(np.float32)))["t_hit"].numpy().astype(float)
    hi = np.where(np.isfinite(t_dn), top - t_dn, np.nan).reshape(X.shape)
    fid = model.scene.cast_rays(o3d.core.Tensor(rays_dn.astype(np.float32)))["primitive_ids"].numpy()
    fn = model.normals[np.minimum(fid, len(model.normals) - 1).astype(np.int64)]
    floor_n = (fn * np.where(fn[:, 2] > 0, -1.0, 1.0)[:, None]).reshape(X.shape + (3,))  # towards the cavity
    first = (bot + t_up).reshape(X.shape)
    # the mesh is a shell: a ray from outside the opening reaches the floor first, one behind a wall meets the wall
    opening = np.isfinite(hi) & (np.abs(first - hi) < 1e-5)
    lo = np.where(opening, model.z_open, first)
    g = _Grid(xs, ys, hi, lo, opening, cell, margin=max(1.6 * cell, 0.008), z_open=model.z_open,
              area=np.outer(weights[0], weights[1]) * cell ** 2, floor_n=floor_n)
    _CACHE[key] = g
    return g
