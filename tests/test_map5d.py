"""The 5D map core on synthetic truth: six patches of Table 3 materials in the paper's Fig. 10 layout (dumped
materials in the upper row as a 0.15 m layer, natural grounds below; also shuffled layouts), one dig per patch,
LiDAR-like returns drawn analytically with the simulator's intensity model (sim/sensors/lidar.py) from a seeded
Generator, and scans of the simulator's own LiDAR."""
import math

import laspy
import numpy as np
import pytest
from scipy import ndimage

from perception import map5d as M
from perception.export5d import LAS_INTENSITY_SCALE, grid_to_points, read_ply, write_las, write_ply

REF_RANGE_M = 3.0      # the simulator's default intensity_ref_range_m
SIGMA_I = 1.0          # its intensity noise, counts
SIGMA_R = 0.03         # its range noise, m
CELL = 0.1
LAYER_M = 0.15         # dumped layer's thickness
RAMP_M = LAYER_M / math.tan(math.radians(35))  # the layer's edge at a repose-like 35 deg
# Table 3: name, reflectivity, force index N, dig depth m (dumped: a 0.1 m scrape of the surface layer)
# patch edges lie 30 mm off the cell centres: cells straddle them, but each centre's truth is clear
XE, YE = (-0.1, 2.03, 4.03, 6.1), (-0.1, 2.03, 4.1)
PATCHES = [  # (x0, x1, y0, y1)
    ("sand", 70, 2050, 0.10, (XE[0], XE[1], YE[1], YE[2])),
    ("sand_soil_mixture", 27, 2000, 0.10, (XE[1], XE[2], YE[1], YE[2])),
    ("soil", 14, 1900, 0.10, (XE[2], XE[3], YE[1], YE[2])),
    ("natural_ground_1", 35, 1900, 0.55, (XE[0], XE[1], YE[0], YE[1])),
    ("natural_ground_2", 27, 2250, 0.65, (XE[1], XE[2], YE[0], YE[1])),
    ("natural_ground_3", 21, 2200, 0.58, (XE[2], XE[3], YE[0], YE[1])),
]
DUMPED = {"sand", "sand_soil_mixture", "soil"}
TABLE = {n: {"reflectivity": float(r), "force_index_n": float(f),
             "depth_m": [-0.3, 0.15] if n in DUMPED else d} for n, r, f, d, _ in PATCHES}
DIG = (1.0, 0.8)       # dig footprint, m
SENSORS = [np.array([1.5, 2.0, 3.5]), np.array([4.5, 2.0, 3.5])]


def dig_centre(box):
    """Centre of a patch's dig, m: the patch's centre, inside the grid."""
    x0, x1, y0, y1 = np.clip(box, 0.0, [6.0, 6.0, 4.0, 4.0])
    return (x0 + x1) / 2, (y0 + y1) / 2


def patch_of(x, y, patches=PATCHES):
    """Index of the patch holding each (x, y); -1 outside."""
    out = np.full(np.shape(x), -1)
    for k, (*_, (x0, x1, y0, y1)) in enumerate(patches):
        out[(x >= x0) & (x < x1) & (y >= y0) & (y < y1)] = k
    return out


def surface(x, y, patches=PATCHES):
    """True ground z, m: a gentle tilt and swell, the dumped layers with their ramps (rising from the nearest
    natural ground), and a cos^2 pit per patch."""
    z = 0.01 * x + 0.005 * y + 0.015 * np.sin(2 * np.pi * x / 3.0) * np.cos(2 * np.pi * y / 2.5)
    natural = [b for n, *_, b in patches if n not in DUMPED]
    dist = np.full(np.shape(x), np.inf)
    for x0, x1, y0, y1 in natural:
        dist = np.minimum(dist, np.hypot(np.maximum(np.maximum(x0 - x, x - x1), 0),
                                         np.maximum(np.maximum(y0 - y, y - y1), 0)))
    dumped = np.isin(patch_of(x, y, patches), [k for k, p in enumerate(patches) if p[0] in DUMPED])
    z = z + np.where(dumped, LAYER_M * np.clip(dist / RAMP_M, 0.0, 1.0), 0.0)
    for *_, depth, box in patches:
        cx, cy = dig_centre(box)
        u, v = (x - cx) / DIG[0], (y - cy) / DIG[1]
        inside = (np.abs(u) < 0.5) & (np.abs(v) < 0.5)
        z = z - np.where(inside, depth * np.cos(np.pi * u) ** 2 * np.cos(np.pi * v) ** 2, 0.0)
    return z


def true_normals(x, y, patches=PATCHES, h=1e-4):
    n = np.stack([-(surface(x + h, y, patches) - surface(x - h, y, patches)) / (2 * h),
                  -(surface(x, y + h, patches) - surface(x, y - h, patches)) / (2 * h), np.ones_like(x)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def scan(origin, rng, n=60_000, patches=PATCHES):
    """One scan: world points, raw intensity (the simulator's model), from `origin`; a margin lies off the grid."""
    x = rng.uniform(-0.5, 6.5, n)
    y = rng.uniform(-0.3, 4.3, n)
    p = np.column_stack([x, y, surface(x, y, patches)])
    d = p - origin
    r = np.linalg.norm(d, axis=1)
    d /= r[:, None]
    dn = np.einsum("ij,ij->i", d, true_normals(x, y, patches))
    vis = dn < 0  # back-facing pit walls are not seen
    k = patch_of(np.clip(x, XE[0], XE[-1] - 1e-6), np.clip(y, YE[0], YE[-1] - 1e-6), patches)
    rho = np.where(k >= 0, np.array([pt[1] for pt in patches], float)[k], 50.0)
    g = np.minimum(1.0, (REF_RANGE_M / r) ** 2)
    inten = np.clip(np.rint(rho * np.abs(dn) * g + SIGMA_I * rng.standard_normal(n)), 0, 255)
    meas = origin + d * (r + SIGMA_R * rng.standard_normal(n))[:, None]
    return meas[vis], inten[vis]


def build(seed=7, patches=PATCHES):
    """The map of two scans with every patch's dig written in."""
    rng = np.random.default_rng(seed)
    g = M.make_grid((0.0, 6.0), (0.0, 4.0), CELL)
    for o in SENSORS:
        pts, inten = scan(o, rng, patches=patches)
        M.accumulate_scan(g, pts, inten, o, REF_RANGE_M)
    for name, _, force, _, box in patches:
        cx, cy = dig_centre(box)
        poly = [(cx - DIG[0] / 2, cy - DIG[1] / 2), (cx + DIG[0] / 2, cy - DIG[1] / 2),
                (cx + DIG[0] / 2, cy + DIG[1] / 2), (cx - DIG[0] / 2, cy + DIG[1] / 2)]
        M.assign_force_index(g, np.array(poly), force + rng.normal(0, 30))
    return g


@pytest.fixture(scope="module")
def world():
    g = build()
    labels = M.segment_intensity(g)
    feats = M.segment_features(g, labels, reference_z=0.0)
    X, Y = g.grid.centres()
    return g, labels, feats, patch_of(X, Y)


def truth_match(labels, truth):
    """Majority true patch of each segment, and the share of cells whose segment's majority is their patch."""
    maj = np.array([np.bincount(truth[labels == k] + 1).argmax() - 1 for k in range(labels.max() + 1)])
    pred = np.where(labels >= 0, maj[np.maximum(labels, 0)], -2)
    return maj, float((pred == truth).mean())


# ------------------------------------------------------------------------------------------- layers

def test_layers_and_geometry(world):
    g, *_ = world
    L = g.layers
    assert set(M.LAYERS) <= set(L) and all(a.shape == g.shape for a in L.values())
    X, Y = g.grid.centres()
    seen = L["count"] > 0
    assert seen.mean() > 0.99
    # the elevation is the mean of the points: off the cell-centre surface by the range noise and the slope
    # inside the cell; flat cells within 1 cm
    flat = np.abs(true_normals(X, Y)[..., 2]) > 0.995
    err = np.abs(L["elevation"] - surface(X, Y))[seen & flat]
    assert np.median(err) < 0.005 and np.percentile(err, 95) < 0.012
    # variance: the range noise's vertical part, a few cm^2 at most on flat cells
    assert 1e-5 < np.nanmedian(L["variance"][flat]) < 2e-3
    assert L["soil_class"].min() == L["soil_class"].max() == M.UNKNOWN_CLASS


def test_normals_from_the_elevation_layer(world):
    g, *_ = world
    X, Y = g.grid.centres()
    gentle = true_normals(X, Y)[..., 2] > math.cos(math.radians(10))
    # the 3x3 slope average halves the noise (2.4 deg median unsmoothed) at the price of a bias on the pits'
    # steep walls; the count-weighted plane over the same support is as good (1.0, 0.8, 8.4 deg)
    for weight in (None, g.layers["count"]):
        n = M.elevation_normals(g.layers["elevation"], CELL, weight=weight)
        ang = np.degrees(np.arccos(np.clip((n * true_normals(X, Y)).sum(-1), -1, 1)))
        assert np.median(ang) < 1.5 and np.median(ang[gentle]) < 1.5 and np.median(ang[~gentle]) < 12.0
    flat = M.elevation_normals(np.zeros((5, 5)), CELL)
    np.testing.assert_allclose(flat[..., 2], 1.0)


def ring_scan(origin, rng, shadow_x=1.0, rho=21.0):
    """A spinning LiDAR's rings (fixed depressions, 0.2 deg azimuth steps) over level ground z = 0: world points
    with the range noise along each ray, raw intensity; rays whose true hit lies at x < shadow_x are blocked
    (the machine's shadow)."""
    dep, az = np.meshgrid(np.radians(np.arange(30.0, 80.0, 2.0)), np.radians(np.arange(120.0, 240.0, 0.2)),
                          indexing="ij")
    d = np.stack([np.cos(dep) * np.cos(az), np.cos(dep) * np.sin(az), -np.sin(dep)], -1).reshape(-1, 3)
    t = origin[2] / -d[:, 2]
    keep = (origin + d * t[:, None])[:, 0] >= shadow_x
    d, t = d[keep], t[keep]
    g = np.minimum(1.0, (REF_RANGE_M / t) ** 2)
    inten = np.clip(np.rint(rho * -d[:, 2] * g + SIGMA_I * rng.standard_normal(len(t))), 0, 255)
    return origin + d * (t + SIGMA_R * rng.standard_normal(len(t)))[:, None], inten


def test_the_rim_of_a_lidar_shadow_reads_the_grounds_intensity():
    """The cells beyond a shadow's rim catch only the returns whose range noise carried them past it: a few
    points, all long, so low by centimetres. As equal cells in the slopes they tilted the rim's normals by up
    to 17 deg and its corrected intensity by +4 to +8 counts (10 cells off by more than 3, held-out layout
    z1's rim beside the machine read 27 on natural ground 3's 21 and joined natural ground 2's segment).
    Weighted by their counts, every cell reads 21 within 3."""
    rng = np.random.default_rng(3)
    o = np.array([3.0, 0.0, 2.6])
    g = M.make_grid((0.5, 3.0), (-1.5, 1.5), CELL)
    for _ in range(10):
        M.accumulate_scan(g, *ring_scan(o, rng), o, REF_RANGE_M)
    L = g.layers
    seen = np.isfinite(L["intensity_mean"])
    assert seen.sum() > 400 and np.nanmin(L["elevation"]) < -0.03  # the rim's cells are low, as described
    assert np.abs(L["intensity_mean"][seen] - 21.0).max() <= 3.0
    tilt = np.degrees(np.arccos(M.elevation_normals(L["elevation"], CELL, weight=L["count"])[..., 2]))
    assert tilt[seen].max() < 8.0
    assert np.degrees(np.arccos(M.elevation_normals(L["elevation"], CELL)[..., 2]))[seen].max() > 12.0


def test_corrected_intensity_inverts_the_model():
    rho, r, c = np.array([70.0, 14.0, 27.0, 27.0]), np.array([2.0, 6.0, 4.0, 30.0]), np.array([1.0, 0.9, 0.5, 0.9])
    g = np.minimum(1, (REF_RANGE_M / r) ** 2)
    est = M.corrected_intensity(rho * c * g, r, c, REF_RANGE_M)
    np.testing.assert_allclose(est[:3], rho[:3], rtol=1e-12)
    assert np.isnan(est[3])  # gain 0.009: below MIN_GAIN, dropped
    assert M.intensity_weight(r, c, REF_RANGE_M)[3] == 0.0


def test_per_patch_intensity_within_3(world):
    g, labels, feats, truth = world
    maj, _ = truth_match(labels, truth)
    for k, t in enumerate(maj):
        assert abs(feats["intensity_mean"][k] - PATCHES[t][1]) <= 3.0, (PATCHES[t][0], feats["intensity_mean"][k])


def test_incidence_correction_matters():
    """Without the incidence and range terms the raw means of a patch spread far beyond +-3."""
    rng = np.random.default_rng(3)
    pts, inten = scan(SENSORS[0], rng)
    sand = patch_of(pts[:, 0], pts[:, 1]) == 0
    assert abs(inten[sand].mean() - 70) > 10


def test_multiple_scans_accumulate():
    rng = np.random.default_rng(11)
    g = M.make_grid((0.0, 6.0), (0.0, 4.0), CELL)
    pts, inten = scan(SENSORS[0], rng)
    M.accumulate_scan(g, pts, inten, SENSORS[0], REF_RANGE_M)
    n1 = g.layers["count"].sum()
    inside = (pts[:, 0] > -0.05) & (pts[:, 0] < 6.05) & (pts[:, 1] > -0.05) & (pts[:, 1] < 4.05)
    assert n1 == inside.sum()  # outside points ignored
    pts2, inten2 = scan(SENSORS[1], rng)
    M.accumulate_scan(g, pts2, inten2, SENSORS[1], REF_RANGE_M)
    inside2 = (pts2[:, 0] > -0.05) & (pts2[:, 0] < 6.05) & (pts2[:, 1] > -0.05) & (pts2[:, 1] < 4.05)
    assert g.layers["count"].sum() == n1 + inside2.sum()
    # the merged moments equal those of one batch of both scans
    both = M.make_grid((0.0, 6.0), (0.0, 4.0), CELL)
    allp = np.vstack([pts, pts2])
    j, i, ok = M.cell_index(both.grid, allp[:, :2])
    k = (j * both.grid.nx + i)[ok]
    cnt = np.bincount(k, minlength=both.grid.nx * both.grid.ny)
    mean = np.bincount(k, allp[ok, 2], minlength=cnt.size) / np.maximum(cnt, 1)
    np.testing.assert_allclose(g.layers["elevation"].ravel()[cnt > 0], mean[cnt > 0], atol=1e-12)


def test_force_index_assignment(world):
    g, *_ = world
    f = g.layers["force_index"]
    X, Y = g.grid.centres()
    for *_, force, _, box in PATCHES:
        cx, cy = dig_centre(box)
        assert abs(np.nanmedian(f[(np.abs(X - cx) < 0.3) & (np.abs(Y - cy) < 0.2)]) - force) < 120
    assert np.isnan(f[(np.abs(X - 2.0) < 0.1)]).all()  # between the digs: no force index
    g2 = M.make_grid((0, 1), (0, 1), 0.1)
    mask = np.zeros(g2.shape, bool)
    mask[2:4, 3:5] = True
    M.assign_force_index(g2, mask, 2100.0)
    assert np.nansum(g2.layers["force_index"]) == 4 * 2100.0 and np.isfinite(g2.layers["force_index"]).sum() == 4


# ------------------------------------------------------------------------------------------- segments

def test_segmentation_recovers_the_patches(world):
    g, labels, feats, truth = world
    maj, agree = truth_match(labels, truth)
    assert labels.max() + 1 == len(PATCHES)
    assert sorted(maj) == list(range(len(PATCHES)))  # one segment per patch
    assert agree >= 0.95, agree
    for k, t in enumerate(maj):
        assert np.isfinite(feats["force_index_n"][k])
        assert abs(feats["force_index_n"][k] - PATCHES[t][2]) < 120
        if PATCHES[t][0] in DUMPED:
            assert feats["depth_m"][k] < 0.0  # the dug surface lies above the natural ground
        else:
            assert abs(feats["depth_m"][k] - PATCHES[t][3]) < 0.12
        # against the true surface: reference 0 minus the dig's true bottom on the cell centres
        X, Y = g.grid.centres()
        dug = (labels == k) & np.isfinite(g.layers["force_index"])
        assert abs(feats["depth_m"][k] - (-surface(X[dug], Y[dug]).min())) < 0.03


def test_equal_reflectivities_merge_without_the_layer_edge(world):
    """Intensity alone cannot tell the mixture from natural ground 2 (both 27): without the slope break they
    form one region."""
    g, _, _, truth = world
    labels = M.segment_intensity(g, max_slope=None)
    maj, _ = truth_match(labels, truth)
    assert labels.max() + 1 == len(PATCHES) - 1


def test_intensity_alone_fails_on_equal_reflectivity_fused_gets_all(world):
    g, labels, feats, truth = world
    maj, _ = truth_match(labels, truth)
    names = [PATCHES[t][0] for t in maj]
    alone, _ = M.classify_segments(feats, TABLE, M.INTENSITY_ONLY)
    fused, post = M.classify_segments(feats, TABLE, M.FUSED)
    wrong = {n for n, e in zip(names, alone) if n != e}
    assert wrong == {"natural_ground_2"}  # classed as the mixture: same reflectivity, listed first
    assert fused == names
    assert post.shape == (6, 6) and np.allclose(post.sum(1), 1) and post.max(1).min() > 0.5


def test_cnn_class_enters_the_fusion(world):
    """Two materials the other features cannot separate: the CNN's class decides."""
    g, labels, feats, truth = world
    table = {"a": {"reflectivity": 27.0, "cnn_class": "sand_soil_mixture"}, "b": {"reflectivity": 27.0,
                                                                                  "cnn_class": "soil"}}
    f = {k: v[:1] for k, v in feats.items()}
    f["intensity_mean"] = np.array([27.0])
    f["cnn_name"], f["cnn_confidence"] = np.array(["soil"], dtype=object), np.array([0.9])
    assert M.classify_segments(f, table)[0] == ["b"]
    assert M.classify_segments(f, table, M.INTENSITY_ONLY)[0] == ["a"]
    # the soil_class layer feeds cnn_class / cnn_confidence
    g2 = M.make_grid((0, 1), (0, 1), 0.1)
    g2.layers["soil_class"][:] = 2
    g2.layers["soil_class"][0, :3] = 1
    feats2 = M.segment_features(g2, np.zeros(g2.shape, int), class_names=("sand", "sand_soil_mixture", "soil"))
    assert feats2["cnn_name"][0] == "soil" and abs(feats2["cnn_confidence"][0] - (121 - 3) / 121) < 1e-12


def test_same_seed_same_numbers():
    a, b, c = build(5), build(5), build(6)
    for name in M.LAYERS:
        np.testing.assert_array_equal(a.layers[name], b.layers[name])
    assert not np.array_equal(a.layers["intensity_mean"], c.layers["intensity_mean"], equal_nan=True)
    np.testing.assert_array_equal(M.segment_intensity(a), M.segment_intensity(b))


# ------------------------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("pts, inten, origin, field", [
    (np.zeros((0, 3)), np.zeros(0), np.zeros(3), "points_world"),
    (np.array([[0.0, 0.0, np.nan]]), np.zeros(1), np.zeros(3), "points_world"),
    (np.zeros((5, 2)), np.zeros(5), np.zeros(3), "points_world"),
    (np.zeros((5, 3)), np.zeros(4), np.zeros(3), "intensity"),
    (np.zeros((5, 3)), np.full(5, np.nan), np.zeros(3), "intensity"),
    (np.zeros((5, 3)), np.zeros(5), np.zeros(2), "sensor_origin"),
])
def test_bad_scan_input(pts, inten, origin, field):
    g = M.make_grid((0, 1), (0, 1), 0.1)
    with pytest.raises(ValueError, match=field):
        M.accumulate_scan(g, pts, inten, origin, REF_RANGE_M)


def test_bad_other_input(tmp_path):
    g = M.make_grid((0, 1), (0, 1), 0.1)
    with pytest.raises(ValueError, match="ref_range_m"):
        M.accumulate_scan(g, np.zeros((3, 3)), np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(ValueError, match="ranges_m"):
        M.corrected_intensity(np.ones(3), np.ones(2), np.ones(3), REF_RANGE_M)
    with pytest.raises(ValueError, match="intensity_mean"):
        M.segment_intensity(g)
    with pytest.raises(ValueError, match="force_n"):
        M.assign_force_index(g, np.zeros(g.shape, bool), math.nan)
    with pytest.raises(ValueError, match="cells"):
        M.assign_force_index(g, np.zeros((2, 2), bool), 1.0)
    with pytest.raises(ValueError, match="labels"):
        M.segment_features(g, np.zeros((2, 2), int))
    with pytest.raises(ValueError, match="soil_class"):
        write_las(tmp_path / "a.las", np.zeros((3, 3)), np.zeros(3), np.zeros(3), np.zeros(2))
    with pytest.raises(ValueError, match="xyz"):
        write_ply(tmp_path / "a.ply", np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0))


# ------------------------------------------------------------------------------------------- export

@pytest.fixture(scope="module")
def cloud(world):
    g, labels, *_ = world
    g.layers["soil_class"][:] = np.where(labels >= 0, labels % 3, M.UNKNOWN_CLASS)
    return grid_to_points(g)


def test_grid_to_points(world, cloud):
    g, *_ = world
    assert len(cloud["xyz"]) == int((g.layers["count"] > 0).sum())
    assert np.isfinite(cloud["force_index"]).sum() == np.isfinite(g.layers["force_index"]).sum()


def test_las_round_trip(tmp_path, cloud):
    path = write_las(tmp_path / "map5d.las", **cloud)
    las = laspy.read(path)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 6
    assert {"force_index", "soil_class"} <= set(las.point_format.extra_dimension_names)
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), cloud["xyz"], atol=0.0005 + 1e-9)
    i = np.nan_to_num(cloud["intensity"])
    np.testing.assert_allclose(np.asarray(las.intensity) / LAS_INTENSITY_SCALE, i, atol=0.5 / LAS_INTENSITY_SCALE)
    np.testing.assert_array_equal(np.asarray(las.force_index), cloud["force_index"].astype(np.float32))
    np.testing.assert_array_equal(np.asarray(las.soil_class), cloud["soil_class"])
    assert (np.asarray(las.classification) == 2).all() and las.header.global_encoding.wkt
    assert (np.asarray(las.return_number) == 1).all() and (np.asarray(las.number_of_returns) == 1).all()
    assert las.header.point_count == len(cloud["xyz"])


def test_ply_round_trip(tmp_path, cloud):
    path = write_ply(tmp_path / "map5d.ply", **cloud)
    back = read_ply(path)
    np.testing.assert_array_equal(back["xyz"], cloud["xyz"])
    np.testing.assert_array_equal(back["intensity"], cloud["intensity"].astype(np.float32))
    np.testing.assert_array_equal(back["force_index"], cloud["force_index"].astype(np.float32))
    np.testing.assert_array_equal(back["soil_class"], cloud["soil_class"])
    import open3d as o3d  # an independent reader sees the same vertices
    pc = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_allclose(pc.point.positions.numpy(), cloud["xyz"], atol=1e-9)


def test_failed_write_keeps_the_old_file(tmp_path, cloud, monkeypatch):
    path = write_las(tmp_path / "map5d.las", **cloud)
    before = path.read_bytes()

    def boom(self, *a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(laspy.LasData, "write", boom)
    with pytest.raises(OSError):
        write_las(path, cloud["xyz"][:10], cloud["intensity"][:10], cloud["force_index"][:10],
                  cloud["soil_class"][:10])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map5d.las"]  # no temporary left behind


# ------------------------------------------------------------------------------------------- the simulator's LiDAR

class _TwoMaterialSoil:
    """What sim.sensors.lidar.Lidar.trace asks of the soil: cell lookup and the top material (0: x < 1.5 m)."""
    x0, y0, cell, shape = -5.0, -5.0, 0.1, (101, 141)

    def cell_index(self, xy):
        i = np.floor((xy[:, 0] - self.x0) / self.cell + 0.5).astype(np.int64)
        j = np.floor((xy[:, 1] - self.y0) / self.cell + 0.5).astype(np.int64)
        return j, i, None

    def top_material(self):
        X = self.x0 + np.arange(self.shape[1]) * self.cell
        return np.broadcast_to(np.where(X < 1.5, 0, 1), self.shape)


def test_inverts_the_simulators_lidar():
    """Scans of the simulator's own VLP-16 model (default mount, ray-cast on a flat ground of sand | soil),
    registered with its true pose: each material's corrected intensity within +-3, raw far off."""
    import open3d as o3d
    from sim.scenario import Lidar as LidarCfg
    from sim.sensors.lidar import Lidar

    cfg = LidarCfg()
    box = o3d.geometry.TriangleMesh.create_box(14, 10, 0.1).translate((-5, -5, -0.1))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    lidar = Lidar(cfg)
    trace = lidar.trace(scene, _TwoMaterialSoil(), np.array([70.0, 14.0]))
    rng = np.random.default_rng(2)
    g = M.make_grid((-2, 6), (-4, 4), 0.1)
    raw = []
    for _ in range(10):
        xyz, inten, _, _ = lidar.measure(trace, rng)
        pw = xyz.astype(float) @ lidar.R.T + lidar.t
        M.accumulate_scan(g, pw, inten, lidar.t, cfg.intensity_ref_range_m)
        raw.append(inten[pw[:, 0] < 1.4])
    X, _ = g.grid.centres()
    im = g.layers["intensity_mean"]
    sand, soil = np.nanmean(im[X < 1.4]), np.nanmean(im[X > 1.6])
    assert abs(sand - 70) <= 3 and abs(soil - 14) <= 3, (sand, soil)
    assert abs(np.concatenate(raw).mean() - 70) > 20
    # with the true (flat) normals the estimate is unbiased: what remains above is the normals' noise
    g.layers["elevation"][np.isfinite(g.layers["elevation"])] = 0.0
    im = M.refresh_intensity(g).layers["intensity_mean"]
    assert abs(np.nanmean(im[X < 1.4]) - 70) < 0.6 and abs(np.nanmean(im[X > 1.6]) - 14) < 0.3


def test_material_table_loader():
    from pathlib import Path
    table = M.load_material_table(Path(__file__).resolve().parents[1] / "models" / "materials.yaml")
    assert table["sand"]["reflectivity"] == 70.0 and table["natural_ground_2"]["reflectivity"] == 27.0
    f = {"intensity_mean": np.array([69.0, 15.0]), "force_index_n": np.full(2, np.nan), "depth_m": np.full(2, np.nan)}
    assert M.classify_segments(f, table, M.INTENSITY_ONLY)[0] == ["sand", "soil"]
    assert M.classify_segments(f, table)[0] == ["sand", "soil"]  # no force index, no depth: intensity decides


def test_a_force_far_from_every_table_value_does_not_outvote_a_clear_intensity():
    """A deeper dig's index (3.2 kN) lies far from all of Table 3's (1.9-2.3 kN): it must not move a segment
    whose intensity reads natural ground 1 (35) to natural ground 2 (27); near the table it still decides
    between the two materials that reflect 27 alike."""
    f = {"intensity_mean": np.array([35.0, 27.0, 27.0]), "force_index_n": np.array([3200.0, 2240.0, 2010.0]),
         "depth_m": np.full(3, np.nan)}
    names, post = M.classify_segments(f, TABLE, ("intensity", "force"))
    assert names == ["natural_ground_1", "natural_ground_2", "sand_soil_mixture"], (names, post)
    # a Gaussian of the same sigma would have put the first with natural ground 2 (the heavy tail is the point)
    x = np.array([3200.0])
    g = M.SIGMA_FORCE_N
    force_for_ng1 = (M._gauss_ll(x, 1900.0, 1900.0, g) - M._gauss_ll(x, 2250.0, 2250.0, g))[0]
    intensity_for_ng1 = -M._gauss_ll(np.array([35.0]), 27.0, 27.0, M.SIGMA_INTENSITY)[0]
    assert force_for_ng1 + intensity_for_ng1 < 0


def test_las_bytes_by_the_spec(tmp_path, cloud):
    """An independent reading of the header and the extra-bytes VLR straight from the LAS 1.4 spec's layout."""
    import struct
    b = write_las(tmp_path / "map5d.las", **cloud).read_bytes()
    assert b[:4] == b"LASF" and (b[24], b[25]) == (1, 4)
    header_size, = struct.unpack_from("<H", b, 94)
    n_vlr, fmt, rec_len = struct.unpack_from("<IBH", b, 100)
    assert fmt == 6 and rec_len == 30 + 4 + 1  # format 6 plus float32 force_index and int8 soil_class
    assert struct.unpack_from("<Q", b, 247)[0] == len(cloud["xyz"])  # LAS 1.4 64-bit point count
    off, dims = header_size, {}
    for _ in range(n_vlr):
        user, rid, length = struct.unpack_from("<2x16sHH", b, off)
        if user.rstrip(b"\0") == b"LASF_Spec" and rid == 4:
            for k in range(length // 192):
                dtype, name = struct.unpack_from("<2xB1x32s", b, off + 54 + 192 * k)
                dims[name.rstrip(b"\0").decode()] = dtype
        off += 54 + length
    assert dims == {"force_index": 9, "soil_class": 2}  # spec types: 9 float, 2 char (int8)


def test_las_reads_in_laszip(tmp_path, cloud):
    """LASzip (the reference C++ reader of LAStools, and PDAL's LAZ path) opens the file and reads every point:
    1.4, format 6, the 64-bit count, the coordinates, the intensity and both extra dimensions in the record's
    last five bytes (float32 force_index, int8 soil_class, in the extra-bytes VLR's order)."""
    laszip = pytest.importorskip("laszip")
    path = write_las(tmp_path / "map5d.las", **cloud)
    r = laszip.LasZipDll()
    r.open_reader(str(path))
    try:
        h = r.header()
        assert (h.version_major, h.version_minor, h.point_data_format) == (1, 4, 6)
        assert h.point_data_record_length == 35 and h.extended_number_of_point_records == len(cloud["xyz"])
        assert h.number_of_point_records == 0  # the legacy count stays 0 for formats 6-10
        scale = np.array([h.x_scale_factor, h.y_scale_factor, h.z_scale_factor])
        offset = np.array([h.x_offset, h.y_offset, h.z_offset])
        p = r.point()
        n = len(cloud["xyz"])
        xyz, inten, extra = np.empty((n, 3)), np.empty(n), np.empty((n, 5), np.uint8)
        for k in range(n):
            r.read_point()
            xyz[k] = np.array([p.X, p.Y, p.Z]) * scale + offset
            inten[k] = p.intensity
            extra[k] = p.extra_bytes
    finally:
        r.close_reader()
    np.testing.assert_allclose(xyz, cloud["xyz"], atol=0.0005 + 1e-9)
    np.testing.assert_allclose(inten / LAS_INTENSITY_SCALE, np.nan_to_num(cloud["intensity"]),
                               atol=0.5 / LAS_INTENSITY_SCALE)
    force = extra[:, :4].copy().view("<f4")[:, 0]
    np.testing.assert_array_equal(force, cloud["force_index"].astype(np.float32))
    np.testing.assert_array_equal(extra[:, 4].view(np.int8), cloud["soil_class"])
    assert (np.isnan(force) == np.isnan(cloud["force_index"])).all() and np.isfinite(force).any()


@pytest.mark.parametrize("count, var, segments", [(30, 1e-4, 2), (1, np.nan, 1), (3, 0.05, 1)])
def test_layer_edge_splits_only_when_measured(count, var, segments):
    """Equal intensity both sides of a 0.2 m step: split where the cells' means are sure, not on one noisy return."""
    g = M.make_grid((0, 2), (0, 2), 0.1)
    X, _ = g.grid.centres()
    g.acc["w"][:] = 1.0
    g.layers["intensity_mean"][:] = 27.0
    g.layers["elevation"] = np.where(X < 1.0, 0.0, 0.2)
    g.layers["count"][:] = count
    g.layers["variance"][:] = var
    assert M.segment_intensity(g).max() + 1 == segments
    g.layers["force_index"][:] = 2000.0  # a dig's own relief never splits
    assert M.segment_intensity(g).max() + 1 == 1


@pytest.mark.parametrize("order", [(1, 4, 0, 2, 3, 5), (5, 3, 0, 1, 4, 2)])
def test_other_layouts(order):
    """The materials shuffled over the six places (the mixture beside natural ground 2 in the first): still one
    segment per patch, each intensity within +-3, the fused classes all right."""
    patches = [PATCHES[p][:4] + (PATCHES[k][4],) for k, p in enumerate(order)]
    g = build(3, patches)
    labels = M.segment_intensity(g)
    X, Y = g.grid.centres()
    maj, agree = truth_match(labels, patch_of(X, Y, patches))
    assert labels.max() + 1 == 6 and sorted(maj) == list(range(6)) and agree >= 0.95, agree
    feats = M.segment_features(g, labels, reference_z=0.0)
    for k, t in enumerate(maj):
        assert abs(feats["intensity_mean"][k] - patches[t][1]) <= 3.0
    assert M.classify_segments(feats, TABLE)[0] == [patches[t][0] for t in maj]


# ------------------------------------------------------------------------------------------- small patches

# The paper-like scenario at the twin's scale, as a map (its layers written directly): 0.55 x 0.6 m patches (36
# cells at 0.1 m) on natural ground 1, the dumped three a 0.2 m layer with a near-vertical edge (a 0.08 m ramp
# of the ground's material beside it). Each cell holds
# the mean reflectivity of its area (a boundary cell is mixed) and the mean z; the cells within one cell of a
# layer edge read biased as the twin's do (its normals are slopes smoothed over 3x3 cells): x 1.4 on the side
# facing the sensor, x 0.5 on the far one. Patch edges lie 30 mm off the cell edges.
SMALL_LAYER_M, SMALL_RAMP_M = 0.2, 0.08
SMALL = [  # name, reflectivity, box (x0, x1, y0, y1), raised
    ("sand", 70, (1.98, 2.53, 0.23, 0.83), True),
    ("sand_soil_mixture", 27, (1.98, 2.53, 0.93, 1.53), True),
    ("soil", 14, (1.98, 2.53, 1.63, 2.23), True),
    ("natural_ground_1", 35, (2.93, 3.48, 0.93, 1.53), False),
    ("natural_ground_2", 27, (1.13, 1.68, 0.93, 1.53), False),
    ("natural_ground_3", 21, (1.13, 1.68, 1.63, 2.23), False),
]


def small_patch_of(x, y, layout=SMALL):
    """Index into the layout (default SMALL) of each (x, y); -1 on the surrounding ground."""
    out = np.full(np.shape(x), -1)
    for k, (*_, (x0, x1, y0, y1), _) in enumerate(layout):
        out[(x >= x0) & (x < x1) & (y >= y0) & (y < y1)] = k
    return out


def small_surface(x, y, layout=SMALL):
    """True z, m: a gentle tilt, and each raised patch SMALL_LAYER_M up, its edge falling over SMALL_RAMP_M
    outside its box."""
    z = 0.01 * x + 0.005 * y
    top = np.zeros(np.shape(x))
    for *_, (x0, x1, y0, y1), raised in layout:
        if raised:
            d = np.hypot(np.maximum(np.maximum(x0 - x, x - x1), 0), np.maximum(np.maximum(y0 - y, y - y1), 0))
            top = np.maximum(top, np.clip(1.0 - d / SMALL_RAMP_M, 0.0, 1.0))
    return z + SMALL_LAYER_M * top


def build_small(seed=4, cell=CELL, sub=5, layout=SMALL, base=35.0):
    """The small-patch map at `cell` m (patches `layout` on ground of reflectivity `base`): per cell the mean
    reflectivity and z of sub x sub points of its area, the layer-edge cells biased, 1 count of noise (seeded),
    30 returns of 1 cm z spread per cell."""
    rng = np.random.default_rng(seed)
    g = M.make_grid((0.5, 3.9), (-0.2, 2.7), cell)
    X, Y = g.grid.centres()
    off = (np.arange(sub) + 0.5) / sub - 0.5
    px = (X[..., None, None] + cell * off[None, None, :, None] + 0 * off[None, None, None, :])
    py = (Y[..., None, None] + 0 * off[None, None, :, None] + cell * off[None, None, None, :])
    k = small_patch_of(px, py, layout)
    rho = np.where(k >= 0, np.array([s[1] for s in layout], float)[np.maximum(k, 0)], base).mean(axis=(-2, -1))
    z = small_surface(px, py, layout).mean(axis=(-2, -1))
    # within one cell of a step: biased by the side the slope faces (the sensor looks along +x)
    zmax, zmin = ndimage.maximum_filter(z, 3), ndimage.minimum_filter(z, 3)
    near = zmax - zmin > SMALL_LAYER_M / 2
    cx = np.zeros_like(z)
    for *_, (x0, x1, _, _), raised in layout:
        if raised:
            cx = np.where((X > x0 - 2 * cell) & (X < x1 + 2 * cell), (x0 + x1) / 2, cx)
    rho = np.where(near, rho * np.where(X < cx, 1.4, 0.5), rho)
    inten = rho + rng.standard_normal(z.shape)
    g.layers["elevation"] = z
    g.layers["count"][:] = 30.0
    g.layers["variance"][:] = 1e-4
    g.layers["intensity_mean"] = inten
    g.layers["intensity_std"][:] = 1.0
    g.acc["w"] = np.full(z.shape, 30.0)
    g.acc["ai"] = inten * 30.0
    g.acc["ii"] = (inten ** 2 + 1.0) * 30.0
    return g


def check_six(g, labels, truth, names, tol=3.0, layout=SMALL):
    """Each material of `names` has exactly one segment (the surroundings' material is also a patch's), each
    segment's intensity within tol of its majority material's reflectivity; returns the cell agreement."""
    refl = {n: r for n, r, *_ in layout}
    feats = M.segment_features(g, labels)
    maj = [int(np.bincount(truth[labels == k], minlength=len(names)).argmax()) for k in range(labels.max() + 1)]
    assert sorted(names[m] for m in maj) == sorted(names), [names[m] for m in maj]
    for k, m in enumerate(maj):
        assert abs(feats["intensity_mean"][k] - refl[names[m]]) <= tol, (names[m], feats["intensity_mean"][k])
    ok = labels >= 0
    return float((np.array(maj)[labels[ok]] == truth[ok]).mean())


def small_truth(g, layout=SMALL, base="natural_ground_1"):
    X, Y = g.grid.centres()
    k = small_patch_of(X, Y, layout)
    names = [s[0] for s in layout]
    return np.where(k >= 0, k, names.index(base)), names


def test_small_raised_patches_with_biased_edges():
    """Six 0.55 x 0.6 m patches at 0.1 m cells, the dumped ones raised with edge cells that read biased (as on
    the twin's scenario5d): one segment per material, each within +-3. The level-histogram segmentation this
    replaced found 1 segment here at its defaults, 4-5 at min_cells 10-12 (levels over all cells, a minimum
    one-cell-eroded core)."""
    g = build_small()
    truth, names = small_truth(g)
    labels = M.segment_intensity(g)
    assert labels.max() + 1 == 6
    assert check_six(g, labels, truth, names) >= 0.9


# A held-out-like layout on natural ground 2: the rows swapped and the materials permuted, so that a raised layer
# stands alone between two level grounds (soil between natural grounds 3 and 1) and each raised patch's edges
# run all round it. Natural ground 2's patch is the surroundings' own material.
SWAPPED = [
    ("natural_ground_3", 21, (1.98, 2.53, 0.23, 0.83), False),
    ("soil", 14, (1.98, 2.53, 0.93, 1.53), True),
    ("natural_ground_1", 35, (1.98, 2.53, 1.63, 2.23), False),
    ("sand_soil_mixture", 27, (1.13, 1.68, 0.23, 0.83), True),
    ("natural_ground_2", 27, (1.13, 1.68, 0.93, 1.53), False),
    ("sand", 70, (1.13, 1.68, 1.63, 2.23), True),
]


def test_a_raised_patch_alone_keeps_its_segment():
    """A lone raised 0.55 x 0.6 m patch at 0.1 m cells: its layer edges all round and the cells their normals
    bias leave it an interior core under min_area_m2, but the layer edge encloses it: it is a segment of its
    own, not folded into a neighbour (the soil into natural ground 3, the mixture into natural ground 2 of equal
    reflectivity). Six segments, each within +-3."""
    g = build_small(layout=SWAPPED, base=27.0)
    truth, names = small_truth(g, SWAPPED, "natural_ground_2")
    labels = M.segment_intensity(g)
    assert labels.max() + 1 == 6
    assert check_six(g, labels, truth, names, layout=SWAPPED) >= 0.9


def test_the_digs_cells_do_not_unbreak_the_reference_maps_layer_edges():
    """The pipeline segments the ground before the digs (the reference map) and takes each segment's force index
    from the final map's dug cells. It had copied that force layer into the reference before segmenting it, and
    a dug cell never breaks (meant for a pit's own walls, which the reference does not hold): where a dig
    reached a raised patch's rim, its layer edge stopped splitting, and the mixture merged into the natural
    ground 2 around it (equal reflectivity; 6 -> 5 segments on the held-out layout's map)."""
    import copy
    import types

    from pipeline.map5d import _segments
    ref = build_small(layout=SWAPPED, base=27.0)
    g = copy.deepcopy(ref)
    X, Y = g.grid.centres()
    force = {}
    for k, (name, _, (x0, x1, y0, y1), _) in enumerate(SWAPPED):   # each dig's sweep, out to its patch's rim
        cut = (np.abs(X - (x1 - 0.2)) <= 0.2) & (np.abs(Y - (y0 + y1) / 2) <= 0.3)
        force[name] = 1900.0 + 50.0 * k
        M.assign_force_index(g, cut, force[name])
        g.layers["elevation"][cut] -= 0.07
    state = types.SimpleNamespace(soil_classes=None, cfg=types.SimpleNamespace(materials=None))
    labels, segs, _ = _segments(state, g, ref)
    truth, names = small_truth(ref, SWAPPED, "natural_ground_2")
    assert len(segs) == 6
    assert check_six(ref, labels, truth, names, layout=SWAPPED) >= 0.9
    for s in segs:   # each its own dig's index (natural ground 2's patch is its surroundings')
        maj = names[int(np.bincount(truth[labels == s.label]).argmax())]
        assert s.force_index_n == force[maj], (maj, s.force_index_n)


def test_a_segments_intensity_is_robust_to_a_strip_of_other_ground_it_took():
    """A segment that took a strip of other ground at its side (scenario5d's natural ground 2 took 22 cells of
    the level gap before the raised far row, reading 35-56 off that layer's face) keeps its intensity: the
    weighted median of its cells' intensities, not their pooled mean (which read 30.4 for 27)."""
    rng = np.random.default_rng(2)
    g = M.make_grid((0.0, 1.0), (0.0, 0.8), 0.1)
    X, _ = g.grid.centres()
    inten = np.where(X < 0.65, 27.0, 45.0) + rng.normal(0.0, 1.0, g.shape)
    w = rng.uniform(10.0, 60.0, g.shape)                   # cells of unequal weight (returns, incidence)
    g.layers["elevation"][:] = 0.0
    g.layers["intensity_mean"] = inten
    g.acc["w"] = w
    g.acc["ai"] = inten * w
    g.acc["ii"] = (inten ** 2 + 1.0) * w
    labels = np.zeros(g.shape, int)
    f = M.segment_features(g, labels)
    pooled = float(g.acc["ai"].sum() / g.acc["w"].sum())
    assert pooled > 30.0                                   # the mean the strip pulls off
    assert abs(f["intensity_mean"][0] - 27.0) <= 1.0
    # the median is weighted: the cells' weights decide where half of it lies (ai: a cell's intensity x weight)
    v, wt = np.array([10.0, 20.0, 30.0]), np.array([1.0, 1.0, 5.0])
    assert M._weighted_median(v * wt, wt) == 30.0
    assert M._weighted_median(np.array([10.0, 20.0, 30.0, 40.0]), np.ones(4)) == 25.0
    assert M._weighted_median(np.array([np.nan, 20.0]), np.ones(2)) == 20.0
    assert np.isnan(M._weighted_median(np.array([5.0]), np.array([0.0])))


def test_min_area_is_an_area():
    """The size limit is in m^2: the scene at 0.05 m cells gives the same six segments; a limit above a patch's
    core merges patches away."""
    g = build_small(cell=0.05)
    truth, names = small_truth(g)
    labels = M.segment_intensity(g)
    assert labels.max() + 1 == 6 and check_six(g, labels, truth, names) >= 0.9
    assert M.segment_intensity(build_small(), min_area_m2=0.5).max() + 1 < 6


@pytest.mark.parametrize("fixture,segments", [("map5d_scenario5d.npz", 6), ("map5d_swapped.npz", 6),
                                              ("map5d_layout_d.npz", None)])
def test_twin_scenario5d_reference_map(fixture, segments):
    """The twin's own reference maps (11 LiDAR scans, 0.1 m cells; fixtures of their layers and the true top
    material per cell): the six materials found, each segment within +-3. scenario5d's, and held-out layouts':
    - its rows swapped and the materials permuted on natural ground 2 (a raised soil layer alone between natural
      grounds 3 and 1, whose layer edges leave it a 3 x 3 cell interior; the raised mixture inside natural
      ground 2 of equal reflectivity);
    - layout d, on soil: natural ground 2 level with it, 0.25 m from the raised mixture in the same column (both
      27). The mixture's foot and the gap's cells, attached to the two, touched through one cell pair of gentle
      ground, and the two merged into one segment: natural ground 2 was not found. (The base, split by the
      raised row, is more than one segment there.)"""
    from pathlib import Path
    from perception.heightmap import Grid

    f = np.load(Path(__file__).parent / "fixtures" / fixture)
    x0, y0, cell, nx, ny = f["grid"]
    g = M.Grid5D(Grid(float(x0), float(y0), float(cell), int(nx), int(ny)))
    for name in M.LAYERS:
        g.layers[name] = f[name].astype(float) if name in f else np.full(g.shape, float(M.UNKNOWN_CLASS))
    for name in ("w", "ai", "ii"):
        g.acc[name] = f[name].astype(float)
    names = [str(s) for s in f["material_names"]]
    truth = f["truth"].astype(int)
    labels = M.segment_intensity(g)
    feats = M.segment_features(g, labels)
    refl = {"sand": 70, "sand_soil_mixture": 27, "soil": 14, "natural_ground_1": 35, "natural_ground_2": 27,
            "natural_ground_3": 21}
    maj = [names[int(np.bincount(truth[labels == k]).argmax())] for k in range(labels.max() + 1)]
    assert sorted(set(maj)) == sorted(refl) and (segments is None or len(maj) == segments), maj
    for k, m in enumerate(maj):
        assert abs(feats["intensity_mean"][k] - refl[m]) <= 3.0, (m, feats["intensity_mean"][k])
    ok = labels >= 0
    agree = float((np.array([names.index(m) for m in maj])[labels[ok]] == truth[ok]).mean())
    assert agree >= 0.9, agree


def test_a_digs_edge_cells_in_a_neighbouring_segment_give_it_no_force_index_or_depth():
    """A dig cut at a segment's edge sweeps a few cells of the ground beside it: that undug neighbour took the
    dig's index (1521 N on a held-out layout's base, whose ground no bucket dug) and its depth."""
    g = M.make_grid((0.0, 2.0), (0.0, 2.0), 0.1)
    g.layers["elevation"][:] = 0.0
    labels = np.zeros(g.shape, int)
    labels[:, 10:] = 1                                  # segment 1 on the right, segment 0 on the left
    cut = np.zeros(g.shape, bool)
    cut[5:12, 10:16] = True                             # the dig, in segment 1 ...
    cut[5:12, 9] = True                                 # ... and one column of segment 0 at its edge
    g.layers["elevation"][cut] = -0.3
    M.assign_force_index(g, cut, 2100.0)
    other = np.zeros(g.shape, bool)
    other[14:18, 2:6] = True                            # a dig of segment 0's own
    g.layers["elevation"][other] = -0.2
    M.assign_force_index(g, other, 1800.0)
    f = M.segment_features(g, labels, reference_z=0.0)
    assert f["force_index_n"][1] == 2100.0 and f["depth_m"][1] == pytest.approx(0.3)
    assert f["force_index_n"][0] == 1800.0 and f["depth_m"][0] == pytest.approx(0.2)
    # without its own dig, segment 0 has none
    g.layers["force_index"][other] = np.nan
    g.layers["elevation"][other] = 0.0
    f = M.segment_features(g, labels, reference_z=0.0)
    assert np.isnan(f["force_index_n"][0]) and f["depth_m"][0] == pytest.approx(0.0)


# Held-out 5D layout f: a level natural ground 2 patch inside a sand+soil mixture base, both reflecting 27, one dig
# in each (the twin: 2216 N and 1395 N). The intensity made one segment of them, and its force index was the
# median over both digs' cells.
LEVEL_NG2 = [("natural_ground_2", 27, (1.13, 1.68, 0.93, 1.53), False)]
NG2_DIG, BASE_DIG = (1.2, 1.6, 1.0, 1.45), (2.9, 3.4, 0.3, 0.7)


def level_ng2_map(force_ng2=2216.0, force_base=1395.0, seed=4):
    g = build_small(seed=seed, layout=LEVEL_NG2, base=27.0)
    X, Y = g.grid.centres()
    boxes = []
    for (x0, x1, y0, y1), f in ((NG2_DIG, force_ng2), (BASE_DIG, force_base)):
        cut = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        M.assign_force_index(g, cut, f)
        boxes.append(cut)
    return g, boxes


CNN_TABLE = {k: {"cnn_class": k, **v} for k, v in TABLE.items()}   # a material is its own CNN class
DIG_CNN = {2216.0: ("natural_ground_2", 0.9), 1395.0: ("sand_soil_mixture", 0.9)}   # each dig's ground, read


def test_digs_of_two_materials_split_a_segment_of_one_intensity():
    """split_by_force makes each dig's cells a segment and the undug rest another, where each dig's material is
    sure (the index and the CNN on its ground) and the two differ; the rest rejoins the group its own CNN reading
    favours (join_remainders), and with no reading each of its cells joins the group of the dug cell nearest it."""
    g, (ng2, base) = level_ng2_map()
    labels0 = M.segment_intensity(g)
    assert labels0.max() + 1 == 1                      # the defect: one segment of two materials
    f0 = M.segment_features(g, labels0)
    assert f0["force_index_n"][0] == pytest.approx(1805.5)   # 25 cells each: a median of neither dig
    # the index alone is never sure between the mixture and natural ground 2 (Student t, 300 N): no split
    assert M.split_by_force(g, labels0, CNN_TABLE)[1] == []
    labels, split = M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=DIG_CNN)
    assert labels.max() + 1 == 3 and len(split) == 1
    rest, parts, materials = split[0]
    assert {int(np.unique(labels[ng2])[0]), int(np.unique(labels[base])[0])} == set(parts)
    assert len(np.unique(labels[ng2])) == 1 and len(np.unique(labels[base])) == 1
    assert not np.isin(labels[~(ng2 | base) & (labels0 >= 0)], parts).any() and rest not in parts
    f = M.segment_features(g, labels)
    f["cnn_name"] = np.array(["natural_ground_2" if k == labels[ng2][0] else "sand_soil_mixture"
                              if k == labels[base][0] else "" for k in range(3)], dtype=object)
    f["cnn_confidence"] = np.array([0.9, 0.9, 0.9])
    by_f, _ = M.classify_segments(f, CNN_TABLE)
    assert by_f[labels[ng2][0]] == "natural_ground_2" and by_f[labels[base][0]] == "sand_soil_mixture"
    assert dict(zip(parts, materials)) == {labels[ng2][0]: "natural_ground_2", labels[base][0]: "sand_soil_mixture"}
    # the rest's own ground, read by the CNN as the mixture: it joins the mixture's dig
    f["cnn_name"][rest] = "sand_soil_mixture"
    joined, keep = M.join_remainders(labels, split, f, CNN_TABLE)
    assert joined.max() + 1 == 2
    assert (joined[base] == joined[~ng2 & (labels0 >= 0)][0]).all() and (joined[ng2] != joined[base][0]).all()
    assert keep[int(joined[base][0])] == rest
    fj = M.segment_features(g, joined)
    assert fj["force_index_n"][joined[base][0]] == 1395.0 and fj["force_index_n"][joined[ng2][0]] == 2216.0
    # no reading of the rest: its cells go to the nearest dig's group (natural ground 2's patch to its own dig)
    f["cnn_name"][rest] = ""
    near, keep = M.join_remainders(labels, split, f, CNN_TABLE)
    assert near.max() + 1 == 2 and set(keep.values()) == set(parts)
    X, Y = g.grid.centres()
    patch = (X > 1.13) & (X < 1.68) & (Y > 0.93) & (Y < 1.53)
    assert (near[patch] == near[ng2][0]).all() and (near[(X > 2.8) & (Y < 0.9)] == near[base][0]).all()


@pytest.mark.parametrize("forces, cnn", [((2110.0, 2140.0), ("sand_soil_mixture", "natural_ground_2")),
                                         ((1900.0, 1950.0), ("sand_soil_mixture", "sand_soil_mixture")),
                                         ((1395.0, 3867.0), (None, None)),
                                         ((2450.0, 1800.0), ("sand_soil_mixture", "natural_ground_2"))])
def test_digs_of_one_material_never_split_its_segment(forces, cnn):
    """Indices 30 N apart (under half the mixture/natural ground 2 table gap), even where the CNN reads the two
    grounds differently; both digs read one material; a deep dig's 3867 N with no CNN (nearer natural ground 2's
    table value than the mixture's, which the held-out mixture dug 0.1 m deep read); the CNN's readings against
    the indices' order (the mixture's dig 650 N harder than natural ground 2's): one segment."""
    g, _ = level_ng2_map(*forces)
    labels0 = M.segment_intensity(g)
    dig_cnn = {f: (c, 0.9) for f, c in zip(forces, cnn) if c is not None}
    labels, split = M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig_cnn)
    assert split == [] and np.array_equal(labels, labels0)


def test_two_digs_at_one_depth_and_reach_whose_indices_differ_split_a_segment_of_two_grounds():
    """Held-out q3: a level natural ground 2 beside a level mixture (both 27: one segment), one dig 0.09 m deep in
    each at the same reach, 1857 N and 1379 N, no CNN reading (the patch too small in the image). Each index
    alone is nearer the mixture's table value, so neither dig was sure and natural ground 2 had no segment. At
    equal depth and reach on fresh ground one material repeats its index within 6 %: indices 1.2x apart are two
    materials, the harder one natural ground 2 (_paired). Not where the depths, the reaches or the ratio differ,
    nor where a dig re-cut an earlier one's ground."""
    g, (ng2, base) = level_ng2_map(1857.0, 1379.0)
    labels0 = M.segment_intensity(g)
    geom = {1857.0: (0.092, 1.56, True), 1379.0: (0.090, 1.55, True)}
    assert M.split_by_force(g, labels0, CNN_TABLE)[1] == []                  # the defect: no split
    labels, split = M.split_by_force(g, labels0, CNN_TABLE, dig_geometry=geom)
    assert len(split) == 1
    rest, parts, materials = split[0]
    assert dict(zip(parts, materials)) == {labels[ng2][0]: "natural_ground_2", labels[base][0]: "sand_soil_mixture"}
    f = M.segment_features(g, labels)
    by_f, _ = M.classify_segments(f, CNN_TABLE)
    assert by_f[labels[ng2][0]] == "sand_soil_mixture"                      # each index alone: the mixture
    f["split_material"] = np.array([dict(zip(parts, materials)).get(k, "") for k in range(len(f["cells"]))],
                                   dtype=object)
    by_f, _ = M.classify_segments(f, CNN_TABLE)
    assert by_f[labels[ng2][0]] == "natural_ground_2" and by_f[labels[base][0]] == "sand_soil_mixture"
    for other in ({1857.0: (0.101, 1.56, True), 1379.0: (0.090, 1.55, True)},   # 12 % deeper
                  {1857.0: (0.092, 1.76, True), 1379.0: (0.090, 1.55, True)},   # 0.21 m further out
                  {1857.0: (0.092, 1.56, False), 1379.0: (0.090, 1.55, True)}): # an earlier dig's ground
        assert M.split_by_force(g, labels0, CNN_TABLE, dig_geometry=other)[1] == []
    g2, _ = level_ng2_map(1540.0, 1379.0)                                     # 1.12x: one material's scatter
    geom2 = {1540.0: (0.092, 1.56, True), 1379.0: (0.090, 1.55, True)}
    assert M.split_by_force(g2, M.segment_intensity(g2), CNN_TABLE, dig_geometry=geom2)[1] == []
    g3 = build_small(seed=4, layout=[("natural_ground_1", 35, (1.13, 1.68, 0.93, 1.53), False)], base=35.0)
    X, _ = g3.grid.centres()
    M.assign_force_index(g3, X < 1.2, 1900.0)
    M.assign_force_index(g3, X > 3.2, 3200.0)
    geom3 = {1900.0: (0.09, 1.5, True), 3200.0: (0.09, 1.5, True)}           # one material fits 35
    assert M.split_by_force(g3, M.segment_intensity(g3), CNN_TABLE, dig_geometry=geom3)[1] == []


def test_a_lone_dig_of_another_ground_than_its_segments_undug_cells_splits_it_off():
    """Session 20's held-out c: a natural ground 2 layer level in a mixture base (both 27: one segment), one dig
    in the layer and none in the base. With one dig no two groups can form, and natural ground 2 had no segment.
    Where the dig is sure of its material (the intensity, its index and the CNN on its ground) and the segment's
    undug cells sure of another (the intensity and the CNN on them), the dig's cells and the rest are two
    segments (_lone). Not without a reading of the rest, nor where both read one material or either is unsure."""
    g, (ng2, base) = level_ng2_map()
    g.layers["force_index"][base] = np.nan                                  # the base has no dig
    labels0 = M.segment_intensity(g)
    assert labels0.max() + 1 == 1
    dig = {2216.0: ("natural_ground_2", 0.9)}
    assert M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig)[1] == []    # the defect: nothing splits
    labels, split = M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig, rest_cnn={0: ("sand_soil_mixture", 0.9)})
    assert len(split) == 1 and split[0][0] is None and split[0][2] == ["natural_ground_2", "sand_soil_mixture"]
    a, b = split[0][1]
    assert (labels[ng2] == a).all() and (labels[(labels0 == 0) & ~ng2] == b).all()
    for d, r in ((dig, {0: ("natural_ground_2", 0.9)}),                     # both one material
                 (dig, {0: ("sand_soil_mixture", 0.55)}),                   # the rest unsure
                 ({2216.0: ("natural_ground_2", 0.55)}, {0: ("sand_soil_mixture", 0.9)}),   # the dig unsure
                 ({}, {0: ("sand_soil_mixture", 0.9)}),                     # the dig unread
                 ({2216.0: ("gravel", 0.9)}, {0: ("sand_soil_mixture", 0.9)})):   # a class no material has
        assert M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=d, rest_cnn=r)[1] == [], (d, r)
    assert split[0].kind == "undug"
    # a CNN reading against the index splits nothing: 1395 N read as natural ground 2 (the CNN at 0.9 alone would
    # make it 3x sure at any index between the two materials' table values)
    g2, (_, base2) = level_ng2_map(force_ng2=1395.0)
    g2.layers["force_index"][base2] = np.nan
    l2 = M.segment_intensity(g2)
    assert M.split_by_force(g2, l2, CNN_TABLE, dig_cnn={1395.0: ("natural_ground_2", 0.9)},
                            rest_cnn={0: ("sand_soil_mixture", 0.9)})[1] == []


def test_digs_all_of_another_ground_than_their_segments_undug_cells_split_it_off():
    """The lone-dig case with two digs: both in the natural ground 2 layer (2216 and 2290 N, each read by the CNN
    as natural ground 2), none in the mixture base around it. The digs make one sure group, so no two groups
    form, and the segment held more than one dig, so the lone rule did not look: nothing split. Now the digs, all
    sure of one material, and the undug rest, sure of another, are two segments (kind 'undug'). Not where one
    dig is unsure, nor where the rest reads the digs' material, nor where the group's index reads against it."""
    g, (ng2, base) = level_ng2_map()
    g.layers["force_index"][base] = np.nan
    X, _ = g.grid.centres()
    second = ng2 & (X > 1.4)
    M.assign_force_index(g, second, 2290.0)
    labels0 = M.segment_intensity(g)
    assert labels0.max() + 1 == 1
    digs = {2216.0: ("natural_ground_2", 0.9), 2290.0: ("natural_ground_2", 0.9)}
    rest = {0: ("sand_soil_mixture", 0.9)}
    labels, split = M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=digs, rest_cnn=rest)
    assert len(split) == 1 and split[0][0] is None and split[0].kind == "undug"
    assert split[0][2] == ["natural_ground_2", "sand_soil_mixture"]
    a, b = split[0][1]
    assert (labels[ng2] == a).all() and (labels[(labels0 == 0) & ~ng2] == b).all()
    for d, r in (({**digs, 2290.0: ("natural_ground_2", 0.55)}, rest),        # one dig unsure
                 ({2216.0: digs[2216.0]}, rest),                              # one dig unread
                 (digs, {0: ("natural_ground_2", 0.9)}),                      # the rest of the digs' material
                 (digs, {0: ("sand_soil_mixture", 0.55)}),                    # the rest unsure
                 ({**digs, 2290.0: ("gravel", 0.9)}, rest)):                  # a class no material has
        assert M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=d, rest_cnn=r)[1] == [], (d, r)
    g2, (n2, base2) = level_ng2_map(force_ng2=1395.0)                         # the index reads against the CNN
    g2.layers["force_index"][base2] = np.nan
    M.assign_force_index(g2, n2 & (X > 1.4), 1420.0)
    l2 = M.segment_intensity(g2)
    assert M.split_by_force(g2, l2, CNN_TABLE, dig_cnn={1395.0: ("natural_ground_2", 0.9),
                                                        1420.0: ("natural_ground_2", 0.9)}, rest_cnn=rest)[1] == []


def test_a_reflectivity_of_its_own_decides_over_the_force_index():
    """Natural ground 1 (35, unique in the table) dug shallow and deep, 1900 N and 3200 N: the intensity tells the
    material, both digs read natural ground 1, no split."""
    g = build_small(seed=4, layout=[("natural_ground_1", 35, (1.13, 1.68, 0.93, 1.53), False)], base=35.0)
    X, _ = g.grid.centres()
    M.assign_force_index(g, X < 1.2, 1900.0)
    M.assign_force_index(g, X > 3.2, 3200.0)
    labels0 = M.segment_intensity(g)
    assert M.split_by_force(g, labels0, CNN_TABLE)[1] == []


def test_a_dig_no_group_took_goes_whole_to_one_group_and_never_to_a_neighbour():
    """The undug rest's cells go to the nearest group within the segment; a dig in it that no group took (its
    material unsure) goes whole to the group most of its cells went to. Cut cell by cell, a neighbouring
    segment holding 10 of its 25 cells came to own it (dig_owned) and took its index and depth (a review's case:
    NaN -> 2100 N)."""
    g, (ng2, base) = level_ng2_map()
    X, Y = g.grid.centres()
    labels0 = M.segment_intensity(g)
    labels0[X > 3.45] = 1                                # a neighbouring segment at the right edge
    unsure = (X > 3.2) & (X < 3.7) & (Y > 1.2) & (Y < 1.7)   # a dig straddling both, 2100 N: no CNN reading
    M.assign_force_index(g, unsure, 2100.0)
    fl = g.layers["force_index"]
    labels, split = M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=DIG_CNN)
    assert len(split) == 1 and len(split[0][1]) == 2
    rest, parts, _ = split[0]
    assert (labels[unsure & (labels0 == 0)] == rest).all()
    f = M.segment_features(g, labels)
    f["cnn_name"] = np.array([""] * len(f["cells"]), dtype=object)
    f["cnn_confidence"] = np.full(len(f["cells"]), np.nan)
    joined, _ = M.join_remainders(labels, split, f, CNN_TABLE, force=fl)
    inside = unsure & (labels0 == 0)
    assert len(np.unique(joined[inside])) == 1
    neighbour = int(np.unique(joined[X > 3.45])[0])
    assert np.isnan(M.segment_features(g, joined)["force_index_n"][neighbour])


def test_the_rest_goes_to_the_nearest_group_through_its_own_segment():
    """_grow_within: a U-shaped segment's cells go to the group nearest along the segment, not across the other
    ground the U holds: the top of the right arm is 6 cells from the left arm's group in a straight line, 10
    steps from the group at the bottom of its own arm and 22 from the other."""
    from scipy import ndimage
    lab = np.full((9, 9), -1)
    seg = np.zeros((9, 9), bool)
    seg[:, :3] = seg[:, 6:] = seg[6:, :] = True          # a U open at the top
    lab[0, 0], lab[8, 8] = 0, 1                           # a group at the top of the left arm, one at the corner
    out = M._grow_within(lab, seg)
    assert out[0, 6] == 1 and out[0, 2] == 0
    assert (out[~seg] == -1).all() and (out[seg] >= 0).all()
    _, (jj, ii) = ndimage.distance_transform_edt(lab < 0, return_indices=True)
    assert lab[jj[0, 6], ii[0, 6]] == 0                   # what the straight line would have given


def test_a_ground_merged_into_anothers_segment_is_reported_unrecovered():
    """segment_truth: each segment's true material is its cells' majority, with that majority's share; a true
    material covering MIN_SEGMENT_AREA_M2 or more of the segmented cells that is no segment's majority was merged
    into another's segment (held-out q3: a level natural ground 2 beside a level mixture, both reflecting 27, one
    segment: scored 'correct' by its majority, and the ground 2 not counted at all)."""
    from pipeline.map5d import segment_truth
    labels = np.full((10, 20), -1)
    labels[:, :8] = 0
    labels[:, 8:] = 1
    truth = np.full((10, 20), "natural_ground_1", dtype=object)
    truth[:, 8:15] = "sand_soil_mixture"
    truth[:, 15:] = "natural_ground_2"                       # 50 cells of 0.1 m: 0.5 m²
    truth[0, 0] = "sand"                                     # one stray cell: too small to count
    major, share, missed = segment_truth(labels, truth, 0.1)
    assert major == {0: "natural_ground_1", 1: "sand_soil_mixture"}
    assert share[0] == pytest.approx(79 / 80) and share[1] == pytest.approx(70 / 120)
    assert missed == [("natural_ground_2", pytest.approx(0.5))]
    assert segment_truth(labels, truth, 0.1, min_area_m2=0.6)[2] == []
    split = truth.copy()
    split[5, 15:] = "natural_ground_1"                       # two patches of 0.2 and 0.25 m²
    assert segment_truth(labels, split, 0.1, min_area_m2=0.22)[2] == [("natural_ground_2", pytest.approx(0.25))]
    after = truth.copy()
    after[:, 15:] = "sand_soil_mixture"
    after[2:5, 2:6] = "soil"                                 # a trench floor bared soil: 0.12 m², not a ground
    assert segment_truth(labels, after, 0.1, before=truth)[2] == [("natural_ground_2", pytest.approx(0.5))]
    assert segment_truth(labels, after, 0.1)[2] == [("soil", pytest.approx(0.12))]
    labels[:, 15:] = 2                                       # its own segment: recovered
    major, share, missed = segment_truth(labels, truth, 0.1)
    assert major[2] == "natural_ground_2" and share[1] == 1.0 and missed == []
    with pytest.raises(ValueError, match="shape"):
        segment_truth(labels, truth[:, :5], 0.1)


def test_two_sure_digs_of_unlike_depth_or_reach_split_though_their_indices_run_against_the_table():
    """Held-out a3: natural ground 2 level beside the mixture (both 27: one segment), one dig in each, the CNN
    sure of each dig's ground (natural ground 2 at 0.95, the mixture at 0.87), but natural ground 2's dig, 0.096 m
    deep at 1.43 m reach, read 1993 N and the mixture's, 0.102 m at 2.0 m, 2166 N: against the table's order
    (2250 over 2000 N), so the index order check kept one segment and natural ground 2 was no segment's. One
    material's index moves by hundreds of N with the depth and the reach: between digs of unlike geometry (the
    pair rule's tolerances) the order tells little, and the digs' own sure readings split. Not at like geometry,
    nor without the geometry (or with a depth or reach unknown), nor where a dig's CNN class is not its group's
    material or its reading is borrowed from its segment's undug ground, nor where the indices run against the
    table by more than its gap."""
    g, (ng2, base) = level_ng2_map(1993.0, 2166.0)
    labels0 = M.segment_intensity(g)
    dig_cnn = {1993.0: ("natural_ground_2", 0.95), 2166.0: ("sand_soil_mixture", 0.87)}
    unlike = {1993.0: (0.096, 1.43, True), 2166.0: (0.102, 2.00, True)}
    assert M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig_cnn)[1] == []           # no geometry: no split
    labels, split = M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig_cnn, dig_geometry=unlike)
    assert len(split) == 1
    _, parts, materials = split[0]
    assert dict(zip(parts, materials)) == {labels[ng2][0]: "natural_ground_2", labels[base][0]: "sand_soil_mixture"}
    for geom in ({1993.0: (0.100, 1.95, True), 2166.0: (0.102, 2.00, True)},          # like depth and reach
                 {1993.0: (0.096, 1.43, True)}):                                        # one dig's unknown
        assert M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig_cnn, dig_geometry=geom)[1] == []
    for depth, reach in ((0.096, 1.98), (0.12, 1.98), (0.100, 1.43)):   # unlike by depth alone, by reach alone
        geom = {1993.0: (depth, reach, True), 2166.0: (0.102, 2.00, True)}
        assert len(M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig_cnn, dig_geometry=geom)[1]) == 1
    for geom in ({1993.0: (np.nan, 1.43, True), 2166.0: (0.102, 2.00, True)},          # a depth unknown
                 {1993.0: (0.096, np.nan, True), 2166.0: (0.102, 2.00, True)}):        # a reach unknown
        assert M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig_cnn, dig_geometry=geom)[1] == []
    # a dig's reading borrowed from its segment's undug ground is no reading of its own
    assert M.split_by_force(g, labels0, CNN_TABLE, dig_cnn=dig_cnn, dig_geometry=unlike,
                            borrowed_cnn={2166.0})[1] == []
    # both digs sure (2400 N of natural ground 2 by its index, the CNN unsure; 2600 N of the mixture by the CNN),
    # their indices against the table: the first dig's CNN class is not natural ground 2's, no split; read as
    # natural ground 2 it splits; and indices against the table by more than its gap (2800 against 2100 N) do not
    g2, _ = level_ng2_map(2400.0, 2600.0)
    l2 = M.segment_intensity(g2)
    far = {2400.0: (0.096, 1.43, True), 2600.0: (0.102, 2.00, True)}
    weak = {2400.0: ("sand_soil_mixture", 0.3), 2600.0: ("sand_soil_mixture", 0.95)}
    names, sure = M._dig_materials(27.0, np.array([2400.0, 2600.0]), list(weak.values()), CNN_TABLE)
    assert list(names) == ["natural_ground_2", "sand_soil_mixture"] and sure.all()
    assert M.split_by_force(g2, l2, CNN_TABLE, dig_cnn=weak, dig_geometry=far)[1] == []
    read = {2400.0: ("natural_ground_2", 0.95), 2600.0: ("sand_soil_mixture", 0.95)}
    assert len(M.split_by_force(g2, l2, CNN_TABLE, dig_cnn=read, dig_geometry=far)[1]) == 1
    g3, _ = level_ng2_map(2100.0, 2800.0)
    l3 = M.segment_intensity(g3)
    wide = {2100.0: ("natural_ground_2", 0.95), 2800.0: ("sand_soil_mixture", 0.95)}
    geom3 = {2100.0: (0.096, 1.43, True), 2800.0: (0.102, 2.00, True)}
    assert M.split_by_force(g3, l3, CNN_TABLE, dig_cnn=wide, dig_geometry=geom3)[1] == []
