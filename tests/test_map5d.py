"""The 5D map core on synthetic truth: six patches of Table 3 materials in the paper's Fig. 10 layout (dumped
materials in the upper row as a 0.15 m layer, natural grounds below), one dig per patch, LiDAR-like returns
drawn analytically with the simulator's intensity model (sim/sensors/lidar.py) from a seeded Generator."""
import math

import laspy
import numpy as np
import pytest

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


def patch_of(x, y):
    """Index of the patch holding each (x, y); -1 outside."""
    out = np.full(np.shape(x), -1)
    for k, (*_, (x0, x1, y0, y1)) in enumerate(PATCHES):
        out[(x >= x0) & (x < x1) & (y >= y0) & (y < y1)] = k
    return out


def surface(x, y):
    """True ground z, m: a gentle tilt and swell, the dumped layer with its ramp, and a cos^2 pit per patch."""
    z = 0.01 * x + 0.005 * y + 0.015 * np.sin(2 * np.pi * x / 3.0) * np.cos(2 * np.pi * y / 2.5)
    z = z + LAYER_M * np.clip((y - YE[1]) / RAMP_M, 0.0, 1.0)
    for *_, depth, box in PATCHES:
        cx, cy = dig_centre(box)
        u, v = (x - cx) / DIG[0], (y - cy) / DIG[1]
        inside = (np.abs(u) < 0.5) & (np.abs(v) < 0.5)
        z = z - np.where(inside, depth * np.cos(np.pi * u) ** 2 * np.cos(np.pi * v) ** 2, 0.0)
    return z


def true_normals(x, y, h=1e-4):
    n = np.stack([-(surface(x + h, y) - surface(x - h, y)) / (2 * h),
                  -(surface(x, y + h) - surface(x, y - h)) / (2 * h), np.ones_like(x)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def scan(origin, rng, n=60_000):
    """One scan: world points, raw intensity (the simulator's model), from `origin`; a margin lies off the grid."""
    x = rng.uniform(-0.5, 6.5, n)
    y = rng.uniform(-0.3, 4.3, n)
    p = np.column_stack([x, y, surface(x, y)])
    d = p - origin
    r = np.linalg.norm(d, axis=1)
    d /= r[:, None]
    dn = np.einsum("ij,ij->i", d, true_normals(x, y))
    vis = dn < 0  # back-facing pit walls are not seen
    k = patch_of(np.clip(x, XE[0], XE[-1] - 1e-6), np.clip(y, YE[0], YE[-1] - 1e-6))
    rho = np.where(k >= 0, np.array([pt[1] for pt in PATCHES], float)[k], 50.0)
    g = np.minimum(1.0, (REF_RANGE_M / r) ** 2)
    inten = np.clip(np.rint(rho * np.abs(dn) * g + SIGMA_I * rng.standard_normal(n)), 0, 255)
    meas = origin + d * (r + SIGMA_R * rng.standard_normal(n))[:, None]
    return meas[vis], inten[vis]


def build(seed=7):
    """The map of two scans with every patch's dig written in."""
    rng = np.random.default_rng(seed)
    g = M.make_grid((0.0, 6.0), (0.0, 4.0), CELL)
    for o in SENSORS:
        pts, inten = scan(o, rng)
        M.accumulate_scan(g, pts, inten, o, REF_RANGE_M)
    for name, _, force, _, box in PATCHES:
        cx, cy = dig_centre(box)
        poly = [(cx - DIG[0] / 2, cy - DIG[1] / 2), (cx + DIG[0] / 2, cy - DIG[1] / 2),
                (cx + DIG[0] / 2, cy + DIG[1] / 2), (cx - DIG[0] / 2, cy + DIG[1] / 2)]
        M.assign_force_index(g, np.array(poly), force + rng.normal(0, 30))
    return g


@pytest.fixture(scope="module")
def world():
    g = build()
    labels = M.segment_intensity(g, max_slope=0.4)
    feats = M.segment_features(g, labels, reference_z=0.0)
    X, Y = g.grid.centres()
    return g, labels, feats, patch_of(X, Y)
