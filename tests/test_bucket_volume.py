"""perception.bucket_volume on synthetic bucket-camera scans made without the simulation: the CAD mesh and a
load surface (sim.bucket_load) ray cast from a camera looking into the opening, with depth noise, seen
from an initial pose off by ~2 deg / 3 cm."""
import math

import numpy as np
import pytest

from perception.bucket import Bucket
from perception.bucket_volume import BucketVolume, estimate_bucket_volume
from sim.bucket_load import load_surface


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


@pytest.fixture(scope="module")
def bucket():
    return Bucket.load()


VIEWS = ((0.80, 0.32, -0.30), (0.30, 0.06, -0.55))  # bucket frame: over the tip and side (the outer surfaces
# register the pose), and over the opening (the soil); one scan merged from both, as a burst of the show pose


def scan(bucket, T_true, volume, rng, noise=0.003, views=VIEWS):
    """(N,3) world points of the bucket and its load seen by pinhole cameras at `views` (bucket frame), merged."""
    return np.vstack([view(bucket, T_true, volume, rng, noise, c) for c in views])


def view(bucket, T_true, volume, rng, noise, cam_b, w=320, h=240, f=300.0):
    """(N,3) world points of the bucket and its load seen by a pinhole camera at `cam_b` (bucket frame)."""
    import open3d as o3d
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(np.asarray(bucket.mesh.vertices, np.float32), np.asarray(bucket.mesh.faces, np.uint32))
    if volume > 0:
        s = load_surface(bucket, volume, 34.0, T_true[:3, :3])
        sc.add_triangles(np.asarray(s.vertices, np.float32), np.asarray(s.faces, np.uint32))
    c = np.asarray(cam_b, float)
    fwd = np.array([0.22, 0.0, 0.05]) - c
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
    t = t[ok] + rng.normal(0.0, noise, ok.sum())  # depth noise along the ray
    p = c + t[:, None] * d[ok]
    return p @ T_true[:3, :3].T + T_true[:3, 3]


def perturbed(T, rng, deg=2.0, m=0.03):
    ax = rng.normal(size=3)
    dt = rng.normal(size=3)
    return pose(rot(ax, deg) @ T[:3, :3], T[:3, 3] + m * dt / np.linalg.norm(dt))


def pose_error(T, T_true):
    D = np.linalg.inv(T_true) @ T
    ang = math.degrees(math.acos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1)))
    # displacement of the bucket's own points (the mesh's vertices), not of the pin alone
    return ang, float(np.abs(D[:3, 3]).max())


@pytest.mark.parametrize("name", list(POSES))
@pytest.mark.parametrize("volume", [0.0, 0.003, 0.012, 0.0247, 0.029, "heaped"])
def test_volume_and_pose_recovered(bucket, name, volume):
    v = bucket.heaped_m3 if volume == "heaped" else volume
    rng = np.random.default_rng(int(1000 * v) + len(name))
    T_true = POSES[name]
    pts = scan(bucket, T_true, v, rng)
    r = estimate_bucket_volume(pts, bucket, perturbed(T_true, rng))
    assert isinstance(r, BucketVolume) and r.accepted, r.note
    ang, dt = pose_error(r.transform, T_true)
    assert ang <= 0.5 and dt <= 0.005, (ang, dt)
    assert abs(r.volume_m3 - v) <= max(0.05 * v, 0.001), (r.volume_m3, v)
    assert r.sigma_m3 is not None and r.sigma_m3 >= 0 and r.coverage > 0.8 and r.rmse_m < 0.006


def test_scan_not_of_the_bucket_is_rejected_with_a_note(bucket):
    rng = np.random.default_rng(3)
    ground = np.column_stack([rng.uniform(-1, 1, 5000), rng.uniform(-1, 1, 5000), rng.normal(0, 0.01, 5000)])
    r = estimate_bucket_volume(ground, bucket, POSES["level"])
    assert r.volume_m3 is None and not r.accepted and "rejected" in r.note


@pytest.mark.parametrize("bad, msg", [(np.zeros((0, 3)), "0 finite points"), (np.full((500, 3), np.nan), "0 finite"),
                                      (np.zeros((50, 3)), "50 finite points"), (np.zeros((10, 2)), "shape")])
def test_bad_input_is_a_one_line_error(bucket, bad, msg):
    with pytest.raises(ValueError, match=msg) as e:
        estimate_bucket_volume(bad, bucket)
    assert "\n" not in str(e.value)
