"""perception.bucket_volume on synthetic bucket-camera scans made without the simulation: the CAD mesh and a
load surface (sim.bucket_load) ray cast from pinhole cameras looking into the opening, with depth noise.

Two families of scans:
- world-frame scans from two views (one over the tip and side, one over the opening), the estimator started
  from a guess off by 2 deg / 3 cm (the original tests);
- the pipeline's scan: the bucket camera on a post beside the swing path sees the bucket at two holds of the
  show pose that differ only by a swing about the world z axis, both merged in the bucket frame that the
  kinematics gives (off the true one by ~1.5 deg / 1.5 cm), with a stereo camera's depth noise; and the
  same seen from behind the bucket, where the twin's default bucket camera stands.

Targets (perception.contract): volume within 5 % or 0.001 m3, pose within 0.2 deg and 2 mm (the largest
displacement of any of the mesh's vertices, not of its origin alone).
"""
import math

import numpy as np
import pytest

from perception.bucket import Bucket
from perception.bucket_volume import BucketVolume, estimate_bucket_volume
from perception.contract import BUCKET_POSE_ROTATION_DEG, BUCKET_POSE_TRANSLATION_M, BUCKET_VOLUME
from sim.bucket_load import load_surface

REPOSE_DEG = 34.0
# the stereo camera of DESIGN.md: sigma_z = z^2 sigma_d / (f b)
STEREO_F_PX, STEREO_B_M, STEREO_SIGMA_D_PX = 350.0, 0.12, 0.1


def rot(axis, deg):
    a = math.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def pose(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


UP = rot([1, 0, 0], 180.0)   # bucket -> world with the opening (bucket -z) facing up
POSES = {"level": pose(UP, [2.0, 0.5, 0.9]), "shown_tilted": pose(rot([0, 1, 0], 18.0) @ UP, [1.6, -0.4, 1.1])}
VOLUMES = [0.0, 0.003, 0.012, 0.0247, 0.029, "heaped"]

VIEWS = ((0.80, 0.32, -0.30), (0.30, 0.06, -0.55))  # bucket frame: over the tip and side (the outer surfaces
# register the pose), and over the opening (the soil); one scan merged from both, as a burst of the show pose
AIM = (0.22, 0.0, 0.05)   # bucket frame: the middle of the cavity, where the cameras look


@pytest.fixture(scope="module")
def bucket():
    return Bucket.load()


def volume_of(bucket, volume):
    return bucket.heaped_m3 if volume == "heaped" else float(volume)


def scene(bucket, volume, R_world):
    """Ray-casting scene of the bucket mesh and its load's surface (both in the bucket frame)."""
    import open3d as o3d
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(np.asarray(bucket.mesh.vertices, np.float32), np.asarray(bucket.mesh.faces, np.uint32))
    if volume > 0:
        s = load_surface(bucket, volume, REPOSE_DEG, R_world)
        sc.add_triangles(np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.uint32))
    return sc


def view(bucket, T_true, volume, rng, noise, cam_b, w=320, h=240, f=300.0, sc=None):
    """(N,3) world points of the bucket and its load seen by a pinhole camera at `cam_b` (bucket frame), aimed
    at AIM. noise: depth sigma in m (along the ray), or "stereo" (sigma_z = z^2 sigma_d / (f b))."""
    import open3d as o3d
    sc = sc or scene(bucket, volume, T_true[:3, :3])
    c = np.asarray(cam_b, float)
    fwd = np.asarray(AIM) - c
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    u, v = np.meshgrid((np.arange(w) - w / 2 + 0.5) / f, (np.arange(h) - h / 2 + 0.5) / f)
    d = fwd + u.reshape(-1, 1) * right + v.reshape(-1, 1) * down
    d /= np.linalg.norm(d, axis=1)[:, None]
    rays = np.hstack([np.tile(c, (len(d), 1)), d]).astype(np.float32)
    t = sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
    ok = np.isfinite(t)
    t, d = t[ok], d[ok]
    if noise == "stereo":
        z = t * (d @ fwd)  # depth along the optical axis
        t = t * (1.0 + rng.normal(0.0, 1.0, len(t)) * z * STEREO_SIGMA_D_PX / (STEREO_F_PX * STEREO_B_M))
    else:
        t = t + rng.normal(0.0, noise, len(t))  # depth noise along the ray
    p = c + t[:, None] * d
    return p @ T_true[:3, :3].T + T_true[:3, 3]


def scan(bucket, T_true, volume, rng, noise=0.003, views=VIEWS):
    """(N,3) world points of the bucket and its load seen by pinhole cameras at `views` (bucket frame), merged."""
    sc = scene(bucket, volume, T_true[:3, :3])
    return np.vstack([view(bucket, T_true, volume, rng, noise, c, sc=sc) for c in views])


# --- the pipeline's two holds -----------------------------------------------------------------------------
# World frame of DESIGN.md (z up, swing axis at the origin). The bucket is held for the camera with its pin D
# 2.0 m out and 0.9 m up, the opening facing up, curled 18 deg; the camera sits on a post 3.0 m out at swing
# +10 deg, 1.15 m up (about 0.3 m above the opening, 0.6 m beyond the tip's radius). A swing moves the post
# camera around the bucket along the bucket's y axis (to first order: the swing axis is 2 m away) and keeps
# its height above the opening, so the two holds (swing +24 and +12 deg) see the bucket from the side-front,
# at 32 deg elevation and 1.1 m, and then from the front, higher (42 deg) over the opening at 0.9 m: both
# from the bucket's +y side (bucket frame (0.79, 0.73, -0.52) and (0.87, 0.10, -0.55)), neither sees the -y
# side plate's outside. (A second view straight over the opening, as (0.35, 0.35, -0.75), is no swing of
# the first.) Both must see the tip's outside: for a full bucket the soil hides every inner wall, and the
# tip's outer facets and the +y plate are all the bucket there is to register.
SHOW_R = rot([0, 1, 0], 18.0) @ UP
SHOW_T = np.array([2.0, 0.0, 0.9])
POST = np.array([3.0 * math.cos(math.radians(10.0)), 3.0 * math.sin(math.radians(10.0)), 1.15])
HOLDS_DEG = (24.0, 12.0)
KINEMATIC_ERROR = pose(rot([0.3, -1.0, 0.5], 1.5), [0.011, -0.008, 0.006])  # bucket frame, both holds


def hold_pose(swing_deg):
    """bucket -> world at one hold of the show pose (4x4)."""
    Rz = rot([0, 0, 1], swing_deg)
    return pose(Rz @ SHOW_R, Rz @ SHOW_T)


def hold_cameras():
    """The post camera's position in the bucket frame at each hold (m)."""
    return [np.linalg.inv(hold_pose(s)) @ np.append(POST, 1.0) for s in HOLDS_DEG]


def two_hold_scan(bucket, volume, rng, noise="stereo", error=KINEMATIC_ERROR, w=640, h=360, f=350.0):
    """(N,3) scan of both holds merged in the kinematic bucket frame, and the true bucket -> scan (4x4).

    The kinematics puts the bucket at T_hold @ error, so a point p_b of the bucket lands at inv(error) p_b."""
    sc = scene(bucket, volume, SHOW_R)  # a swing about world z leaves the load's surface as it is
    pts = np.vstack([view(bucket, np.eye(4), volume, rng, noise, c[:3], w, h, f, sc=sc) for c in hold_cameras()])
    T_true = np.linalg.inv(error)
    return pts @ T_true[:3, :3].T + T_true[:3, 3], T_true


def perturbed(T, rng, deg=2.0, m=0.03):
    ax = rng.normal(size=3)
    dt = rng.normal(size=3)
    return pose(rot(ax, deg) @ T[:3, :3], T[:3, 3] + m * dt / np.linalg.norm(dt))


def pose_error(bucket, T, T_true):
    """Rotation error (deg) and the largest displacement of the mesh's vertices (m) between two poses."""
    D = np.linalg.inv(T_true) @ T
    ang = math.degrees(math.acos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    v = np.asarray(bucket.mesh.vertices, float)
    return ang, float(np.linalg.norm(v @ D[:3, :3].T + D[:3, 3] - v, axis=1).max())


def assert_on_target(bucket, r, T_true, v, min_coverage=0.8):
    """Volume and pose within the contract's targets, and min_coverage of the opening seen where it holds
    soil (0.012 m3 or more): an empty or nearly empty bucket hides much of its own floor behind its walls,
    and only floor facing the opening counts as seen bare."""
    assert isinstance(r, BucketVolume) and r.accepted and r.status == "ok", r.note
    ang, dt = pose_error(bucket, r.transform, T_true)
    assert ang <= BUCKET_POSE_ROTATION_DEG and dt <= BUCKET_POSE_TRANSLATION_M, (ang, dt)
    assert BUCKET_VOLUME.within(r.volume_m3, v), (r.volume_m3, v)
    assert r.sigma_m3 is not None and r.sigma_m3 >= 0 and r.rmse_m < 0.006
    assert r.coverage > (min_coverage if v >= 0.012 else 0.25), r.coverage


@pytest.mark.parametrize("name", list(POSES))
@pytest.mark.parametrize("volume", VOLUMES)
def test_volume_and_pose_recovered(bucket, name, volume):
    v = volume_of(bucket, volume)
    rng = np.random.default_rng(int(1000 * v) + len(name))
    T_true = POSES[name]
    pts = scan(bucket, T_true, v, rng)
    r = estimate_bucket_volume(pts, bucket, perturbed(T_true, rng))
    assert_on_target(bucket, r, T_true, v)


@pytest.mark.parametrize("volume", VOLUMES)
def test_two_holds_merged_in_the_kinematic_frame(bucket, volume):
    """The pipeline's scan: both holds seen from one side, stereo noise growing with range, init = identity."""
    v = volume_of(bucket, volume)
    rng = np.random.default_rng(int(1e5 * v) + 7)
    pts, T_true = two_hold_scan(bucket, v, rng)
    r = estimate_bucket_volume(pts, bucket)
    assert_on_target(bucket, r, T_true, v, min_coverage=0.45)


def test_the_two_holds_are_what_the_docstring_says():
    """Both cameras on the bucket's +y side and in front of its tip, the second at a higher elevation, at
    stereo ranges of ~1 m."""
    c1, c2 = (c[:3] for c in hold_cameras())
    aim = np.asarray(AIM)
    for c in (c1, c2):
        assert c[1] > 0.05 and c[0] > 0.6 and c[2] < 0 and 0.7 < np.linalg.norm(c - aim) < 1.4, c
    elev = [math.degrees(math.atan2(-(c - aim)[2], np.hypot(*(c - aim)[:2]))) for c in (c1, c2)]
    assert elev[1] > elev[0] + 5, elev


@pytest.mark.parametrize("volume", [0.012, "heaped"])
def test_constant_noise_of_the_far_end_of_the_range(bucket, volume):
    """sigma 5 mm everywhere (a stereo camera at ~1.45 m), the estimator told so: the volume stays on target;
    the pose along the tip's outer facet, which for a full bucket only the +y plate's outline fixes, is
    allowed 3 mm here (the 2 mm target holds at the show pose's ranges, test above)."""
    v = volume_of(bucket, volume)
    rng = np.random.default_rng(11)
    pts, T_true = two_hold_scan(bucket, v, rng, noise=0.005)
    r = estimate_bucket_volume(pts, bucket, noise_m=0.005)
    assert r.status == "ok" and BUCKET_VOLUME.within(r.volume_m3, v), (r.volume_m3, v, r.note)
    ang, dt = pose_error(bucket, r.transform, T_true)
    assert ang <= BUCKET_POSE_ROTATION_DEG and dt <= 0.003, (ang, dt)


# The twin's default bucket camera (scenario sensors.bucket_cam: a post at (2.08, 1.20, 1.60) m, holds at swing
# 25 and 50 deg, opening tilted 10 deg) sees the bucket from behind its back wall and above, at 1.6-1.7 m:
# bucket-frame positions read from a default run's truth.json. At that range a stereo camera's noise is
# 6-7 mm, at which the pose target is out of reach (the report of issue 8 says so); these tests hold the
# geometry at 3 mm, what a camera at ~1.1 m gives.
BEHIND = (np.array([-0.876, 0.209, -1.08]), np.array([-0.745, -0.821, -1.10]))
R_BEHIND = rot([0, 1, 0], 10.0) @ UP


@pytest.mark.parametrize("volume, with_viewpoints", [(0.003, True), (0.0247, False), ("heaped", False)])
def test_cameras_behind_the_bucket(bucket, volume, with_viewpoints):
    """Seen from behind, the outside of the back wall's lower facet lies on the cavity's floor (a shell); with
    the viewpoints it does not count as bare floor, which matters where little soil lies next to it."""
    v = volume_of(bucket, volume)
    rng = np.random.default_rng(600)
    error = pose(rot(rng.normal(size=3), 1.0), 0.01 * rng.normal(size=3) / np.sqrt(3))
    sc = scene(bucket, v, R_BEHIND)
    views = [view(bucket, np.eye(4), v, rng, 0.003, c, 640, 360, 350.0, sc=sc) for c in BEHIND]
    T_true = np.linalg.inv(error)
    pts = np.vstack(views) @ T_true[:3, :3].T + T_true[:3, 3]
    vps = np.vstack([np.broadcast_to(c, (len(p), 3)) for c, p in zip(BEHIND, views)]) @ T_true[:3, :3].T + T_true[:3, 3]
    r = estimate_bucket_volume(pts, bucket, viewpoints=vps if with_viewpoints else None)
    assert_on_target(bucket, r, T_true, v, min_coverage=0.6)


def test_viewpoints_must_match_the_points(bucket):
    pts = np.random.default_rng(0).normal(size=(1000, 3))
    with pytest.raises(ValueError, match="viewpoints") as e:
        estimate_bucket_volume(pts, bucket, viewpoints=np.zeros((10, 3)))
    assert "\n" not in str(e.value)


def background(rng, T_true, n=60_000):
    """Ground 0.12 m below the bucket's floor, a wall 0.1 m behind its back, and the arm's end at pin D: points
    in the bucket frame (m) mapped to the scan frame by T_true, as a camera with a wide view would add them."""
    g = np.column_stack([rng.uniform(-1.0, 1.5, n), rng.uniform(-1.2, 1.2, n), np.full(n, 0.36)])
    wall = np.column_stack([np.full(n // 2, -0.07), rng.uniform(-1.2, 1.2, n // 2), rng.uniform(-1.0, 0.36, n // 2)])
    arm = np.column_stack([rng.uniform(-0.8, 0.02, n // 4), rng.uniform(-0.06, 0.06, n // 4),
                           np.full(n // 4, -0.03)])
    p = np.vstack([g, wall, arm]) + rng.normal(0.0, 0.002, (n + n // 2 + n // 4, 3))
    return p @ T_true[:3, :3].T + T_true[:3, 3]


def test_rims_alone_fixed_by_the_narrow_normals(bucket):
    """A load heaped over the rims (0.029 m3) from the post: the wide neighbourhoods' normals match one plane
    or two (no pose), and the second fit, on the narrow ones that describe the rims' strips, is on target."""
    import perception.bucket_volume as bv
    v = volume_of(bucket, 0.029)
    pts, T_true = two_hold_scan(bucket, v, np.random.default_rng(int(1e5 * v) + 7))
    box = bv._in_box(pts, *bv._model(bucket).bounds, 0.07, bv._model(bucket).z_open - bv.HEAP_MAX_M)
    grid = bv._cavity_grid(bucket, 0.005)
    _, spread = bv._register(pts[box], bv._model(bucket), grid, 0.003, 0.05)
    assert spread < bv.MIN_NORMAL_SPREAD
    _, spread = bv._register(pts[box], bv._model(bucket), grid, 0.003, 0.05, narrow=True)
    assert spread >= bv.MIN_NORMAL_SPREAD
    assert_on_target(bucket, estimate_bucket_volume(pts, bucket), T_true, v, min_coverage=0.45)


def test_dense_scan_with_the_arm_in_view_on_the_pose_target(bucket):
    """A 200k-point scan (both holds at 1280x720, the ground, a wall and the arm's end 3 cm above the rims):
    within the contract's pose. With the normals of 16-voxel neighbourhoods alone the normal gate kept the
    voxels whose noise left their normals right, and this scan came out 2.09 mm off."""
    rng = np.random.default_rng(0)
    two_hold_scan(bucket, 0.02, rng)  # the draws of experiments/bench/bench_bucket.py, which measures this scan
    hd, T_true = two_hold_scan(bucket, 0.02, rng, w=1280, h=720, f=700.0)
    pts = np.vstack([hd, background(rng, T_true, n=max(int((200_000 - len(hd)) / 1.75), 0))])[:200_000]
    assert_on_target(bucket, estimate_bucket_volume(pts, bucket), T_true, 0.02, min_coverage=0.45)


@pytest.mark.parametrize("volume", [0.0, 0.012, "heaped"])
def test_background_is_cropped(bucket, volume):
    v = volume_of(bucket, volume)
    rng = np.random.default_rng(5)
    pts, T_true = two_hold_scan(bucket, v, rng)
    bg = background(rng, T_true)
    r = estimate_bucket_volume(np.vstack([pts, bg]), bucket)
    assert_on_target(bucket, r, T_true, v, min_coverage=0.45)
    assert r.fitness > 0.95  # what is left of the background near the bucket does not count as missed bucket


def test_empty_bucket_gives_about_zero(bucket):
    rng = np.random.default_rng(8)
    pts, T_true = two_hold_scan(bucket, 0.0, rng)
    r = estimate_bucket_volume(pts, bucket)
    assert r.status == "ok" and abs(r.volume_m3) <= 0.001, r


def drop_disks(pts_b, rng, k, radius, region):
    """pts_b (bucket frame) without k disks (radius m, in x-y) centred at random in region (x0, x1, y0, y1)."""
    x0, x1, y0, y1 = region
    keep = np.ones(len(pts_b), bool)
    for cx, cy in zip(rng.uniform(x0, x1, k), rng.uniform(y0, y1, k)):
        keep &= np.hypot(pts_b[:, 0] - cx, pts_b[:, 1] - cy) > radius
    return keep


@pytest.mark.parametrize("volume", [0.012, 0.0247, "heaped"])
def test_holes_in_the_soil_surface_are_filled(bucket, volume):
    """Ten disks of 3 cm radius dropped from the soil's surface (dropouts, or a shadow) over the opening."""
    v = volume_of(bucket, volume)
    rng = np.random.default_rng(21)
    pts, T_true = two_hold_scan(bucket, v, rng)
    pb = (pts - T_true[:3, 3]) @ T_true[:3, :3]
    region = (0.08, 0.36, -0.15, 0.15)
    inner = (pb[:, 0] > region[0]) & (pb[:, 0] < region[1]) & (np.abs(pb[:, 1]) < region[3])
    keep = drop_disks(pb, rng, 10, 0.03, region)
    assert (~keep).sum() > 0.15 * inner.sum()  # a sixth or more of the surface over the middle of the opening
    r = estimate_bucket_volume(pts[keep], bucket)
    assert_on_target(bucket, r, T_true, v, min_coverage=0.45)


@pytest.mark.parametrize("cut", ["x", "y"])
@pytest.mark.parametrize("volume", [0.012, "heaped"])
def test_bucket_partly_out_of_view_gives_no_number(bucket, volume, cut):
    """Half the scan cropped away (as the image's edge would): None with a note, never a wrong number."""
    v = volume_of(bucket, volume)
    rng = np.random.default_rng(31)
    pts, T_true = two_hold_scan(bucket, v, rng)
    pb = (pts - T_true[:3, 3]) @ T_true[:3, :3]
    keep = pb[:, 0] > 0.22 if cut == "x" else pb[:, 1] > 0.0
    r = estimate_bucket_volume(pts[keep], bucket)
    assert r.volume_m3 is None and r.sigma_m3 is None and r.status in ("partial", "rejected"), r
    assert "out of view" in r.note or "rejected" in r.note
    assert "\n" not in r.note


def test_scan_not_of_the_bucket_is_rejected_with_a_note(bucket):
    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-1, 1, 5000), rng.uniform(-1, 1, 5000), rng.normal(0, 0.01, 5000)])
    r = estimate_bucket_volume(ground, bucket, POSES["level"])
    assert r.volume_m3 is None and not r.accepted and "rejected" in r.note


@pytest.mark.parametrize("case", ["plane_through", "ground_and_wall", "far_away"])
def test_no_bucket_in_view(bucket, case):
    """Background alone where the bucket should be: status no_bucket, a note, no number."""
    rng = np.random.default_rng(4)
    if case == "plane_through":  # a plane through the bucket's box, at its mid-depth
        pts = np.column_stack([rng.uniform(-0.3, 0.7, 20000), rng.uniform(-0.5, 0.5, 20000),
                               rng.normal(0.1, 0.002, 20000)])
    elif case == "ground_and_wall":
        pts = background(rng, np.eye(4))
    else:
        pts = scan(bucket, POSES["level"], 0.012, rng)  # a bucket, 2 m from the guess
    r = estimate_bucket_volume(pts, bucket)
    assert r.volume_m3 is None and not r.accepted and r.status == "no_bucket", r
    assert "no bucket in view" in r.note and "\n" not in r.note


def test_crop_keeps_a_guess_that_is_off_by_its_bound(bucket):
    """A guess 5 cm / 5 deg off (the CLI's default assumption) with max_offset_m from perception's bound."""
    from perception.bucket_volume import offset_bound
    rng = np.random.default_rng(13)
    v = 0.02
    pts, T_true = two_hold_scan(bucket, v, rng)
    init = perturbed(T_true, rng, deg=5.0, m=0.05)
    r = estimate_bucket_volume(pts, bucket, init, max_offset_m=offset_bound(bucket, 0.05, 5.0))
    assert_on_target(bucket, r, T_true, v)


def test_reruns_are_identical(bucket):
    rng = np.random.default_rng(2)
    pts, _ = two_hold_scan(bucket, 0.02, rng)
    a, b = estimate_bucket_volume(pts, bucket), estimate_bucket_volume(pts, bucket)
    assert a.volume_m3 == b.volume_m3 and np.array_equal(a.transform, b.transform)


@pytest.mark.parametrize("bad, msg", [(np.zeros((0, 3)), "0 finite points"), (np.full((500, 3), np.nan), "0 finite"),
                                      (np.zeros((50, 3)), "50 finite points"), (np.zeros((10, 2)), "shape")])
def test_bad_input_is_a_one_line_error(bucket, bad, msg):
    with pytest.raises(ValueError, match=msg) as e:
        estimate_bucket_volume(bad, bucket)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kw, msg", [({"init": np.eye(3)}, "4x4"), ({"init": np.full((4, 4), np.nan)}, "finite"),
                                     ({"noise_m": 0.0}, "noise_m"), ({"max_offset_m": float("nan")}, "max_offset_m"),
                                     ({"cell": -1.0}, "cell")])
def test_bad_parameters_are_one_line_errors(bucket, kw, msg):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(1000, 3))
    with pytest.raises(ValueError, match=msg) as e:
        estimate_bucket_volume(pts, bucket, **kw)
    assert "\n" not in str(e.value)


def test_bucket_from_its_mesh_alone_matches_the_machine_file(bucket):
    from models import BUCKET_STL
    from perception.bucket_volume import bucket_from_mesh
    b = bucket_from_mesh(BUCKET_STL)
    assert b.struck_m3 == pytest.approx(bucket.struck_m3, rel=1e-9)
    assert b.heaped_m3 == pytest.approx(bucket.heaped_m3, rel=1e-9)
    assert b.width == pytest.approx(bucket.width, rel=1e-6)
    np.testing.assert_allclose(b.opening, bucket.opening, atol=1e-6)
    np.testing.assert_allclose(b.cutting_edge[:, [0, 2]], bucket.cutting_edge[:, [0, 2]], atol=1e-6)
    area = lambda p: abs(0.5 * (np.dot(p[:, 0], np.roll(p[:, 1], -1)) - np.dot(p[:, 1], np.roll(p[:, 0], -1))))
    assert area(b.profile) == pytest.approx(area(bucket.profile), rel=1e-4)


def test_bucket_from_a_mesh_in_the_wrong_frame_is_refused(tmp_path, bucket):
    from perception.bucket_volume import bucket_from_mesh
    m = bucket.mesh.copy()
    m.apply_translation([0.0, 0.0, 0.5])
    m.export(tmp_path / "shifted.stl")
    with pytest.raises(ValueError, match="bucket frame") as e:
        bucket_from_mesh(tmp_path / "shifted.stl")
    assert "\n" not in str(e.value)
    m = bucket.mesh.copy()
    m.apply_scale(1000.0)  # millimetres
    m.export(tmp_path / "mm.stl")
    with pytest.raises(ValueError, match="metres"):
        bucket_from_mesh(tmp_path / "mm.stl")
    (tmp_path / "junk.stl").write_bytes(b"\x00" * 10)
    with pytest.raises(ValueError, match="junk.stl: (cannot read|not a triangle mesh)"):
        bucket_from_mesh(tmp_path / "junk.stl")
    with pytest.raises(ValueError, match="no such file"):
        bucket_from_mesh(tmp_path / "missing.stl")


@pytest.mark.parametrize("xyzrpy", [(0.1, -0.2, 0.3, 10.0, -20.0, 30.0), (0, 0, 0, 0, 0, 0),
                                    (1.0, 2.0, 3.0, -170.0, 80.0, 179.0)])
def test_xyz_rpy_round_trip(xyzrpy):
    from perception.bucket_volume import pose_from_xyz_rpy, xyz_rpy_from_pose
    T = pose_from_xyz_rpy(*xyzrpy)
    np.testing.assert_allclose(xyz_rpy_from_pose(T), xyzrpy, atol=1e-9)
    # extrinsic x-y-z: roll about x first, then pitch about the fixed y, then yaw about the fixed z
    R = rot([0, 0, 1], xyzrpy[5]) @ rot([0, 1, 0], xyzrpy[4]) @ rot([1, 0, 0], xyzrpy[3])
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)


# --- a defect: grazing views of the back wall's outside read as bare floor ---------------------------------
# The default show (scenario1, dig 1): a partial load settled while the opening faced 9 deg off up, seen from
# the two holds' camera positions (bucket frame), both low behind the back wall. A ray grazing the outside of
# the steep back wall, moved a few mm along itself by the depth noise, landed in the next column over, in
# front of that column's floor and seen from its cavity side: one such point made the column "bare floor",
# and the fill carried that to the 700 unseen cells behind the soil: 0.0015 m3 (8 %) low.
GRAZING_VIEWS = ((-0.885, 0.209, -1.06), (-0.751, -0.822, -1.082))
SETTLED_TILTED = rot([0, 1, 0], 9.2) @ UP


@pytest.mark.parametrize("seed", [1, 2])
def test_a_partial_load_seen_past_the_back_wall_is_not_read_as_bare(bucket, seed):
    rng = np.random.default_rng(seed)
    v = 0.0188
    sc = scene(bucket, v, SETTLED_TILTED)
    views = [np.asarray(c) for c in GRAZING_VIEWS for _ in range(3)]  # a burst of three frames per hold
    parts = [view(bucket, np.eye(4), v, rng, 0.003, c, w=1280, h=720, f=700.0, sc=sc) for c in views]
    vp = np.vstack([np.broadcast_to(c, (len(p), 3)) for c, p in zip(views, parts)])
    r = estimate_bucket_volume(np.vstack(parts), bucket, np.eye(4), noise_m=0.003, viewpoints=vp)
    assert r.status == "ok", r.note
    assert BUCKET_VOLUME.within(r.volume_m3, v), (r.volume_m3, v)


def test_dense_means_group_views_and_count_points():
    """Per-view voxel means (the fast one-key grouping) are those of np.unique over the views' cells, and each
    mean says how many points it is of: the fit's counts then do not depend on the voxel size."""
    from perception.bucket_volume import VIEW_GROUP_M, _dense_means
    rng = np.random.default_rng(3)
    p = rng.uniform(-0.2, 0.2, (5000, 3))
    vp = np.repeat(rng.uniform(-2.0, 2.0, (4, 3)), 1250, axis=0)
    m, mv, cnt = _dense_means(p, vp, 0.02)
    assert cnt.sum() == len(p) and len(m) == len(mv) == len(cnt)
    _, g = np.unique(np.floor(vp / VIEW_GROUP_M).astype(np.int64), axis=0, return_inverse=True)
    k = np.floor((p - p.min(axis=0)) / 0.02).astype(np.int64)
    keys, inv = np.unique(np.column_stack([g.ravel(), k]), axis=0, return_inverse=True)
    ref = np.stack([np.bincount(inv.ravel(), p[:, a]) for a in range(3)], 1) / np.bincount(inv.ravel())[:, None]
    assert len(keys) == len(m)
    np.testing.assert_allclose(m, ref, atol=1e-12)
    np.testing.assert_allclose(mv, vp[np.unique(inv.ravel(), return_index=True)[1]], atol=1e-12)


def test_blocked_transform_is_the_plain_product():
    from perception.bucket_volume import _xf
    rng = np.random.default_rng(4)
    p, R, t = rng.normal(size=(20_000, 3)), rot([1, 2, 3], 17.0), rng.normal(size=3)
    np.testing.assert_allclose(_xf(p, R, t), p @ R.T + t, rtol=0, atol=1e-14)
