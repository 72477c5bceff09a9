"""Height grids and cut/fill volumes on analytic shapes, from noisy clouds with holes."""
import numpy as np
import pytest

from perception.heightmap import Grid, elevation_points, fill_holes, rasterize_heights
from perception.volume import cut_fill_volume, polygon_mask

CELL = 0.02


def ground_cloud(height_fn, rng, n=600_000, half=2.0, noise=0.005, holes=()):
    """Uniform random points over a square, z = height_fn(x, y) + noise, minus circular holes."""
    xy = rng.uniform(-half, half, (n, 2))
    keep = np.ones(n, bool)
    for cx, cy, r in holes:
        keep &= np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) > r
    xy = xy[keep]
    z = height_fn(xy[:, 0], xy[:, 1]) + rng.normal(0, noise, len(xy))
    return np.column_stack([xy, z])


def flat(x, y):
    return np.zeros_like(x)


def box_pit(x, y):
    return np.where((np.abs(x) <= 0.5) & (np.abs(y) <= 0.5), -0.4, 0.0)   # 1 x 1 x 0.4 = 0.4 m3


def cone(x, y):
    return np.clip(0.6 * (1 - np.hypot(x, y) / 1.0), 0, None)           # pi r^2 h / 3 = 0.6283 m3


def paraboloid(x, y):
    r2 = x * x + y * y
    return np.where(r2 <= 1.0, -0.5 * (1 - r2), 0.0)                     # pi r^2 h / 2 = 0.7854 m3


HOLES = ((0.2, 0.1, 0.08), (-0.6, 0.6, 0.1), (0.9, -0.3, 0.06), (-0.1, -0.7, 0.07))


@pytest.mark.parametrize("shape, volume", [(box_pit, 0.4), (cone, -np.pi * 0.6 / 3), (paraboloid, np.pi / 4)])
def test_analytic_volumes_within_one_percent(shape, volume):
    rng = np.random.default_rng(11)
    grid = Grid.covering(-1.5, 1.5, -1.5, 1.5, CELL)
    ref = rasterize_heights(ground_cloud(flat, rng, holes=HOLES[:2]), grid)
    cur = rasterize_heights(ground_cloud(shape, rng, holes=HOLES[2:]), grid)
    roi = np.ones(ref.mean.shape, bool)
    assert (~ref.known).sum() > 50 and (~cur.known).sum() > 30  # the holes are real
    ref_f, cur_f = fill_holes(ref, roi), fill_holes(cur, roi)
    v = cut_fill_volume(ref_f, cur_f, roi)
    raw = cut_fill_volume(ref, cur, roi)
    assert v.cells == roi.sum() and v.filled_cells > 0
    assert v.coverage == raw.coverage < 1.0  # filled cells are not counted as seen
    assert v.net_m3 == pytest.approx(volume, rel=0.01)
    assert 0 < v.sigma_m3 < 0.01 * abs(volume)
    # without the hole fill the holes are left out
    assert raw.filled_cells == 0 and raw.cells < v.cells


def test_cut_and_fill_separate():
    rng = np.random.default_rng(2)
    grid = Grid.covering(-1.5, 1.5, -1.5, 1.5, CELL)
    ref = rasterize_heights(ground_cloud(flat, rng, noise=0.0), grid)
    both = lambda x, y: box_pit(x - 0.7, y) + cone(x + 0.7, y) * 0.5
    cur = rasterize_heights(ground_cloud(both, rng, noise=0.0), grid)
    v = cut_fill_volume(ref, cur)
    assert v.cut_m3 == pytest.approx(0.4, rel=0.01)
    assert v.fill_m3 == pytest.approx(np.pi * 0.3 / 3, rel=0.02)
    every = cut_fill_volume(ref, cur, lod_k=0.0)  # no level of detection: every cell is cut or fill
    assert every.net_m3 == pytest.approx(every.cut_m3 - every.fill_m3) and every.below_lod_cells == 0
    assert v.net_m3 == every.net_m3  # the net is never thresholded


def test_rasterisation_statistics_are_exact():
    rng = np.random.default_rng(5)
    grid = Grid(0.0, 0.0, 0.1, 5, 4)
    pts = np.column_stack([rng.uniform(-0.05, 0.45, 2000), rng.uniform(-0.05, 0.35, 2000), rng.normal(3, 1, 2000)])
    g = rasterize_heights(pts, grid, extrema=True)
    i = np.floor(pts[:, 0] / 0.1 + 0.5).astype(int)
    j = np.floor(pts[:, 1] / 0.1 + 0.5).astype(int)
    for jj in range(4):
        for ii in range(5):
            z = pts[(i == ii) & (j == jj), 2]
            assert g.count[jj, ii] == len(z)
            assert g.mean[jj, ii] == pytest.approx(z.mean(), abs=1e-12)
            assert g.var[jj, ii] == pytest.approx(z.var(), abs=1e-9)
            assert g.min[jj, ii] == z.min() and g.max[jj, ii] == z.max()
    assert g.count.sum() == len(pts)


def test_unknown_cells_stay_nan_and_outside_points_are_ignored():
    grid = Grid(0.0, 0.0, 0.1, 3, 3)
    pts = np.array([[0.0, 0.0, 1.0], [0.2, 0.2, 2.0], [5.0, 5.0, 9.0], [np.nan, 0.0, 1.0]])
    g = rasterize_heights(pts, grid)
    assert g.count.sum() == 2
    assert np.isnan(g.mean[1, 1]) and g.mean[0, 0] == 1.0 and g.mean[2, 2] == 2.0
    assert g.known.sum() == 2


def test_rasterisation_is_order_invariant_and_additive():
    rng = np.random.default_rng(8)
    pts = rng.uniform(0, 1, (5000, 3))
    grid = Grid.covering(0, 1, 0, 1, 0.05)
    a = rasterize_heights(pts, grid)
    b = rasterize_heights(pts[rng.permutation(len(pts))], grid)
    assert np.array_equal(a.count, b.count)
    assert np.allclose(a.mean, b.mean, equal_nan=True, atol=1e-12)
    # a constant shift of z shifts the means and leaves the variances
    c = rasterize_heights(pts + [0, 0, 10.0], grid)
    assert np.allclose(c.mean, a.mean + 10.0, equal_nan=True)
    assert np.allclose(c.var, a.var, equal_nan=True, atol=1e-9)


def test_elevation_points_average_the_noise():
    rng = np.random.default_rng(3)
    pts = ground_cloud(flat, rng, n=200_000, noise=0.02)
    e = elevation_points(pts, 0.05)
    assert np.std(e[:, 2]) < 0.02 / 4


def test_polygon_mask():
    x, y = np.meshgrid(np.linspace(0, 1, 11), np.linspace(0, 1, 11))
    m = polygon_mask(x, y, [[0.25, 0.25], [0.75, 0.25], [0.75, 0.75], [0.25, 0.75]])
    assert m.sum() == 25


def test_different_grids_are_refused():
    a = rasterize_heights(np.zeros((3, 3)), Grid(0, 0, 0.1, 3, 3))
    b = rasterize_heights(np.zeros((3, 3)), Grid(0, 0, 0.2, 3, 3))
    with pytest.raises(ValueError, match="different grids"):
        cut_fill_volume(a, b)


def test_a_hole_in_a_walls_shadow_takes_the_floor_not_a_blend_with_the_rim():
    """Issue 7, item 14: the hole-fill bias that read excavated volumes low."""
    from perception.heightmap import Grid, fill_holes, rasterize_heights
    rng = np.random.default_rng(4)
    grid = Grid.covering(0.0, 1.0, 0.0, 1.0, 0.02)
    X, Y = grid.centres()
    depth = 0.10
    trench = (X > 0.3) & (X < 0.7)
    z = np.where(trench, -depth, 0.0)
    pts = np.stack([np.repeat(X.ravel(), 8), np.repeat(Y.ravel(), 8), np.repeat(z.ravel(), 8)], 1)
    pts[:, 2] += rng.normal(0, 0.003, len(pts))
    # the camera cannot see the two cell columns of floor at the foot of the trench's far wall
    shadow = trench & (X > 0.64)
    j, i = np.floor(pts[:, 1] / 0.02 + 0.5).astype(int), np.floor(pts[:, 0] / 0.02 + 0.5).astype(int)
    pts = pts[~shadow[j, i]]
    # and texture dropouts on flat ground outside the trench
    flat_holes = (X > 0.1) & (X < 0.16) & (Y > 0.4) & (Y < 0.46)
    j, i = np.floor(pts[:, 1] / 0.02 + 0.5).astype(int), np.floor(pts[:, 0] / 0.02 + 0.5).astype(int)
    pts = pts[~flat_holes[j, i]]
    g = rasterize_heights(pts, grid)
    roi = np.ones_like(shadow)
    blend = fill_holes(g, roi, edge_low=False)
    edge = fill_holes(g, roi)
    assert np.mean(blend.mean[shadow]) > -depth + 0.02  # the old fill: well above the floor
    assert np.abs(edge.mean[shadow] + depth).max() < 0.01  # the floor, within the noise
    assert np.allclose(edge.mean[flat_holes], blend.mean[flat_holes])  # flat ground: interpolation as before
    assert np.abs(edge.mean[flat_holes]).max() < 0.01


# --- ray attribution: a point is counted where its ray meets the ground, not where its range noise put it ---

from perception.heightmap import ray_attributed_heights  # noqa: E402

CAM = np.array([4.0, 0.0, 1.2])                  # a camera 1.2 m up, 2-2.6 m from the trench: grazing rays
WALL_FAR, WALL_NEAR, FLOOR = 1.6, 2.0, -0.1      # a trench 0.4 m long across x, 0.1 m deep; the camera at +x


def _trench_cloud(rng: np.random.Generator, sigma: float, n: int = 120_000) -> np.ndarray:
    """Rays from CAM to a trench with vertical walls (analytic first hits), each range off by N(0, sigma)."""
    target = np.column_stack([rng.uniform(1.2, 2.4, n), rng.uniform(-0.2, 0.2, n), np.zeros(n)])
    u = target - CAM
    u /= np.linalg.norm(u, axis=1)[:, None]
    t0 = -CAM[2] / u[:, 2]                        # meets z = 0
    x0 = CAM[0] + t0 * u[:, 0]
    t = t0.copy()
    inside = (x0 > WALL_FAR) & (x0 < WALL_NEAR)  # passed over the near wall into the trench
    tf = (FLOOR - CAM[2]) / u[:, 2]
    xf = CAM[0] + tf * u[:, 0]
    t = np.where(inside & (xf >= WALL_FAR), tf, t)
    tw = (WALL_FAR - CAM[0]) / u[:, 0]            # the far wall's face, which faces the camera
    t = np.where(inside & (xf < WALL_FAR), tw, t)
    t = t + rng.normal(0.0, sigma, n)
    return CAM + t[:, None] * u


def _trench_grid() -> tuple[Grid, np.ndarray]:
    g = Grid(1.21, -0.19, 0.02, 60, 20)          # cell edges on the walls: every cell's true height is one value
    x, _ = g.centres()
    return g, np.where((x > WALL_FAR) & (x < WALL_NEAR), FLOOR, 0.0)


@pytest.mark.parametrize("iterations, keep, keep_abs", [(1, 0.75, 0.95), (2, 0.6, 0.75)])
def test_ray_attribution_cuts_the_range_noise_bias_at_a_wall_facing_the_camera(iterations, keep, keep_abs):
    g, true = _trench_grid()
    pts = _trench_cloud(np.random.default_rng(4), sigma=0.02)
    plain = rasterize_heights(pts, g)
    ray = ray_attributed_heights(pts, CAM, np.full(len(pts), 0.02), g, iterations)
    both = plain.known & ray.known
    x, _ = g.centres()
    # the plain mean spreads the far wall's points over the floor in front of it (too high) and under the rim
    # behind it (too low), three cells either way; the first pass finds the crossings on that biased estimate,
    # a second on the first's, so each pass takes off more
    floor = both & (x > WALL_FAR) & (x < WALL_FAR + 0.06)
    rim = both & (x < WALL_FAR) & (x > WALL_FAR - 0.06)
    (fp, fr), (rp, rr) = [((plain.mean - true)[m].mean(), (ray.mean - true)[m].mean()) for m in (floor, rim)]
    assert fp > 0.02 and rp < -0.02
    assert 0 < fr < keep * fp and 0 > rr > keep * rp
    # within 0.1 m of either wall the absolute height error falls too (one pass 0.90 of the plain's, two 0.68)
    walls = both & ((np.abs(x - WALL_FAR) < 0.1) | (np.abs(x - WALL_NEAR) < 0.1))
    assert np.abs(ray.mean - true)[walls].sum() < keep_abs * np.abs(plain.mean - true)[walls].sum()


def test_ray_attribution_of_noise_free_points_is_no_worse_and_without_sigma_is_the_plain_grid():
    g, true = _trench_grid()
    pts = _trench_cloud(np.random.default_rng(5), sigma=0.0)
    plain = rasterize_heights(pts, g)
    ray = ray_attributed_heights(pts, CAM, np.full(len(pts), 0.02), g)
    assert np.array_equal(plain.known, ray.known)
    x, _ = g.centres()
    away = plain.known & (np.abs(x - WALL_FAR) > 0.03)   # off the wall, a point is where its ray meets the estimate
    assert np.abs(ray.mean - plain.mean)[away].max() < 1e-9
    # at the wall the face's points (no area) go to the columns either side instead of all to the floor's: the
    # volume error (the signed sum) does not grow
    assert abs((ray.mean - true)[plain.known].sum()) <= abs((plain.mean - true)[plain.known].sum())
    zero = ray_attributed_heights(pts, CAM, 0.0, g)
    assert np.array_equal(zero.mean, plain.mean, equal_nan=True) and np.array_equal(zero.count, plain.count)


def test_ray_attribution_keeps_rays_that_meet_no_known_surface():
    g = Grid(0.01, 0.01, 0.02, 10, 10)
    pts = np.array([[0.05, 0.05, 0.0], [0.15, 0.15, 0.0], [5.0, 5.0, 0.0]])  # lone points, one off the grid
    ray = ray_attributed_heights(pts, np.array([1.0, 0.0, 1.0]), 0.02, g)
    plain = rasterize_heights(pts, g)
    # no cell around either point is known on all four corners: nothing to meet, nothing moves
    assert np.array_equal(ray.count, plain.count)


def test_ray_attribution_moves_no_point_past_its_window_and_takes_any_grid_and_sigma():
    g, _ = _trench_grid()
    pts = _trench_cloud(np.random.default_rng(6), sigma=0.02, n=40_000)
    plain = rasterize_heights(pts, g)
    # a point moves along its ray by at most its window, RAY_WINDOW_SIGMAS sigma: with a tiny sigma, not at all
    tiny = ray_attributed_heights(pts, CAM, 1e-6, g)
    assert np.array_equal(tiny.count, plain.count)
    # a sigma that is not finite or not positive leaves its points where they are, and does not hang
    bad = np.full(len(pts), np.inf)
    bad[::3], bad[1::3] = np.nan, -1.0
    same = ray_attributed_heights(pts, CAM, bad, g)
    assert np.array_equal(same.count, plain.count)
    # a grid one cell wide or high has no surface to meet between cell centres: the plain grid
    for thin in (Grid(1.21, 0.01, 0.02, 60, 1), Grid(1.61, -0.19, 0.02, 1, 20), Grid(1.61, 0.01, 0.02, 1, 1)):
        got, want = ray_attributed_heights(pts, CAM, 0.02, thin), rasterize_heights(pts, thin)
        assert np.array_equal(got.count, want.count) and np.array_equal(got.mean, want.mean, equal_nan=True)
