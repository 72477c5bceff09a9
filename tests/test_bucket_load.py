"""sim.bucket_load: the load's free surface encloses the loose volume carried, measured independently by
ray casting the bucket mesh and the surface column by column (parity of crossings), not by its own formula."""
import math

import numpy as np
import pytest

from perception.bucket import Bucket
from sim.bucket_load import load_surface


def rx(deg):
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def ry(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


UP = rx(180.0)  # bucket -> world with the opening (bucket -z) facing up
TILTS = {"level": UP, "curled_20": ry(20.0) @ UP, "rolled_10_pitched_-25": rx(10.0) @ ry(-25.0) @ UP}


@pytest.fixture(scope="module")
def bucket():
    return Bucket.load()


def cast_all(sc, origins, dirs, rounds=12):
    """Every hit along each ray, in order: (n, rounds) distances from the origin and geometry ids (-1: none)."""
    import open3d as o3d
    n = len(origins)
    T, G = np.full((n, rounds), np.inf), np.full((n, rounds), -1)
    t0 = np.zeros(n)
    for r in range(rounds):
        o = origins + (t0 + (1e-6 if r else 0.0))[:, None] * dirs
        ans = sc.cast_rays(o3d.core.Tensor(np.hstack([o, dirs]).astype(np.float32)))
        t = ans["t_hit"].numpy().astype(float)
        ok = np.isfinite(t)
        if not ok.any():
            break
        t0 = np.where(ok, t0 + (1e-6 if r else 0.0) + t, np.inf)
        T[:, r], G[:, r] = t0, np.where(ok, ans["geometry_ids"].numpy().astype(np.int64), -1)
        t0 = np.where(ok, t0, 1e3)
    return T, G


def enclosed_volume(bucket, surface, h=0.001):
    """Volume between the bucket's inner surface and `surface` (m^3): columns along bucket z, ray cast.

    Each column enters the cavity at its floor; whether that point is in soil is the parity of the surface
    crossings on a second ray from it to the opening's centre and beyond (the cavity is convex, so that
    ray leaves through the opening); the column then toggles at each crossing until it leaves the cavity.
    """
    import open3d as o3d
    sc = o3d.t.geometry.RaycastingScene()
    gid_bucket = sc.add_triangles(np.asarray(bucket.mesh.vertices, np.float32), np.asarray(bucket.mesh.faces, np.uint32))
    sc.add_triangles(np.asarray(surface.vertices, np.float32), np.asarray(surface.faces, np.uint32))
    lo, hi = bucket.mesh.bounds
    hw = bucket.width / 2
    nx, ny = int(math.ceil((hi[0] - lo[0]) / h)), int(math.ceil(bucket.width / h))
    dx, dy = (hi[0] - lo[0]) / nx, bucket.width / ny
    xs = lo[0] + (np.arange(nx) + 0.5) * dx + 1.234e-6  # off the mesh's vertex lines
    ys = -hw + (np.arange(ny) + 0.5) * dy + 2.345e-6
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    n = X.size
    org = np.column_stack([X.ravel(), Y.ravel(), np.full(n, 1.0)])
    down = np.tile([0.0, 0.0, -1.0], (n, 1))
    T, G = cast_all(sc, org, down)
    floor = (G[:, 0] == gid_bucket)
    start = org[floor] + (T[floor, 0] + 1e-5)[:, None] * down[floor]
    d = bucket.opening.mean(axis=0) - start
    d /= np.linalg.norm(d, axis=1)[:, None]
    _, G2 = cast_all(sc, start, d)
    assert not (G2 == gid_bucket).any(), "a ray to the opening's centre met a wall"
    in_soil0 = ((G2 >= 0).sum(axis=1) % 2 == 1)
    length = np.zeros(n)
    bad = 0
    for j, i in enumerate(np.flatnonzero(floor)):
        inside, z_prev = in_soil0[j], org[i, 2] - T[i, 0]
        for t, g in zip(T[i, 1:], G[i, 1:]):
            if g < 0:
                break
            z = org[i, 2] - t
            if inside:
                length[i] += z_prev - z
            if g == gid_bucket:
                inside = False
                break
            inside, z_prev = not inside, z
        bad += bool(inside)
    assert bad <= n // 5000, f"{bad} columns end inside the soil"  # rays through a mesh edge: a few flips
    return float(length.sum() * dx * dy)


@pytest.mark.parametrize("tilt", list(TILTS))
@pytest.mark.parametrize("volume", [0.002, 0.008, 0.016, 0.0247, 0.029, 0.031, "heaped"])
def test_enclosed_volume_matches_the_loose_volume(bucket, tilt, volume):
    v = bucket.heaped_m3 if volume == "heaped" else volume
    surf = load_surface(bucket, v, 34.0, TILTS[tilt])
    assert abs(enclosed_volume(bucket, surf) - v) <= 1e-4


def test_surface_below_the_strike_plane_is_level_in_the_world(bucket):
    R = TILTS["rolled_10_pitched_-25"]
    surf = load_surface(bucket, 0.012, 36.0, R)
    z_world = np.asarray(surf.vertices) @ R.T[:, 2]
    inside = np.asarray(surf.vertices)[:, 2] > 1e-9  # below the opening plane: the level part
    assert inside.sum() >= 3 and np.ptp(z_world[inside]) < 1e-9


def test_level_struck_load_fills_the_opening_flat(bucket):
    surf = load_surface(bucket, bucket.struck_m3, 34.0)
    assert np.abs(np.asarray(surf.vertices)[:, 2]).max() < 1e-6
    assert abs(surf.area - (0.36 * bucket.width)) < 1e-3


def test_heap_slopes_are_the_repose_angle_and_never_above_the_capacity_heap(bucket):
    k = math.tan(math.radians(34.0))
    surf = load_surface(bucket, 0.029, 34.0)
    nz = np.abs(surf.face_normals[:, 2])
    sloped = nz < 1 - 1e-9
    assert sloped.any()
    # a face of a hip roof slope k has |n_z| = 1/sqrt(1+k^2)
    assert np.allclose(nz[sloped], 1 / math.sqrt(1 + k * k), atol=1e-6)
    top = load_surface(bucket, bucket.heaped_m3, 34.0)
    x0, x1 = bucket.opening[:, 0].min(), bucket.opening[:, 0].max()
    assert -np.asarray(top.vertices)[:, 2].max() <= 1e-9
    assert -np.asarray(top.vertices)[:, 2].min() <= (x1 - x0) / 2 + 1e-6  # the 1:1 ridge height


def test_empty_load_has_no_faces(bucket):
    assert len(load_surface(bucket, 0.0, 34.0).faces) == 0


@pytest.mark.parametrize("v, msg", [(-0.001, "finite number >= 0"), (float("nan"), "finite number >= 0"),
                                    (0.04, "above the bucket's heaped capacity")])
def test_bad_volumes_are_one_line_errors(bucket, v, msg):
    with pytest.raises(ValueError, match=msg) as e:
        load_surface(bucket, v, 34.0)
    assert "\n" not in str(e.value)
    if v == 0.04:
        assert f"{0.04 - bucket.heaped_m3:.5f}" in str(e.value)


def test_opening_facing_down_is_refused(bucket):
    with pytest.raises(ValueError, match="from up"):
        load_surface(bucket, 0.01, 34.0, np.eye(3))
