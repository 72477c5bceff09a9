"""Soil invariants: mass conservation, angle of repose, exact truth volumes, the MuJoCo mirror."""
import math

import mujoco
import numpy as np
import pytest

from sim.excavator import build_model, coarse_count, collision_stride
from sim.soil import Soil, fee_resistance, load_materials

MATS = load_materials()
NAMES = [m.name for m in MATS]


def flat_soil(ny=80, nx=90, cell=0.02, z=-0.4, mat="natural_ground_1", rng=None):
    h = np.full((ny, nx), z)
    if rng is not None:
        h += rng.normal(0, 0.005, h.shape)
    return Soil(0.0, 0.0, cell, h, np.full((ny, nx), NAMES.index(mat)), MATS, datum=z - 2.0)


def slab(x0, x1, y0, y1, z, step=0.005):
    xs, ys = np.arange(x0, x1, step), np.arange(y0, y1, step)
    X, Y = np.meshgrid(xs, ys)
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)


def test_carve_removes_exactly_the_cells_above_the_envelope():
    s = flat_soil()
    before = s.height()
    # a slab whose sample points fall in the cells centred 0.50..0.88 m (x) and 0.40..0.78 m (y):
    # 20 x 20 cells of 2 cm, lowered from -0.40 to -0.50 m: analytically 0.016 m^3
    cut = s.carve(slab(0.495, 0.8851, 0.395, 0.7851, -0.5))
    after = s.height()
    assert np.all(after <= before)
    assert cut.bank_volume == pytest.approx(20 * 20 * 0.02 ** 2 * 0.1, rel=1e-12)
    lowered = before - after > 0
    assert lowered.sum() == 400 and np.all(after[lowered] == -0.5)
    rho = MATS[NAMES.index("natural_ground_1")].density
    assert cut.mass.sum() == pytest.approx(0.016 * rho, rel=1e-12)


def test_mass_is_conserved_through_carve_deposit_relax():
    rng = np.random.default_rng(1)
    s = flat_soil(rng=rng)
    m0 = s.total_mass()
    carried = np.zeros(len(MATS))
    for k in range(5):
        cut = s.carve(slab(0.3 + 0.1 * k, 0.6 + 0.1 * k, 0.3, 0.7, -0.45 - 0.02 * k))
        carried += cut.mass
        assert (s.total_mass() + carried.sum() - m0) / m0 == pytest.approx(0.0, abs=1e-12)
    s.deposit_disk((1.2, 1.0), 0.1, carried.sum() * 0.6, NAMES.index("sand"))
    s.deposit_disk((1.25, 1.0), 0.1, carried.sum() * 0.4, NAMES.index("soil"))
    s.relax()
    assert abs(s.total_mass() - m0) / m0 <= 1e-9
    # and the dumped material is loose, with the loose density
    assert s.loose_mass.sum() * s.cell_area == pytest.approx(carried.sum(), rel=1e-9)


def test_relaxation_leaves_no_slope_above_repose():
    s = flat_soil()
    sand = NAMES.index("sand")
    s.deposit_disk((0.9, 0.8), 0.06, 60.0, sand)
    assert s.slope_excess().max() > 0.05  # a tower before relaxing
    s.relax(tol=1e-5)
    h = s.height()
    loose = s.loose_thickness() > 1e-9
    tan = math.tan(math.radians(MATS[sand].repose_deg))
    for a, b, la, lb in ((h[:-1], h[1:], loose[:-1], loose[1:]), (h[:, :-1], h[:, 1:], loose[:, :-1], loose[:, 1:])):
        higher_is_loose = ((a > b) & la) | ((b > a) & lb)  # only loose material must stand at repose
        slope = np.abs(a - b) / s.cell
        assert np.all(slope[higher_is_loose] <= tan + 1e-5 / s.cell + 1e-9)
    assert s.slope_excess().max() <= 1e-5
    # diagonals too: the pile is round, not a diamond
    d = (h[:-1, :-1] - h[1:, 1:]) / (s.cell * math.sqrt(2))
    hi_loose = ((h[:-1, :-1] > h[1:, 1:]) & loose[:-1, :-1]) | ((h[1:, 1:] > h[:-1, :-1]) & loose[1:, 1:])
    assert np.all(np.abs(d[hi_loose]) <= tan + 1e-5 / s.cell + 1e-9)
    # a pile, not a pancake: its top is well above the ground
    assert h.max() - (-0.4) > 0.1


def test_loose_material_is_carved_before_bank():
    s = flat_soil()
    s.deposit_disk((0.9, 0.8), 0.3, 100.0, NAMES.index("sand"))
    loose_before = s.loose_mass.sum()
    bank_before = s.bank_top.copy()
    j, i, _ = s.cell_index(np.array([[0.9, 0.8]]))
    top = s.height()[j[0], i[0]]
    cut = s.carve(slab(0.85, 0.95, 0.75, 0.85, top - 0.01))
    assert cut.bank_volume == 0.0
    assert s.loose_mass.sum() < loose_before
    assert np.array_equal(s.bank_top, bank_before)


def test_hfield_mirror_and_ray_cast_see_the_dig():
    ny, nx, cell, x0, y0 = 60, 70, 0.02, 1.0, -0.6
    z0, dz = -2.4, 4.5
    model = build_model(nx, ny, x0, y0, cell, z0, dz)
    data = mujoco.MjData(model)
    h = np.full((ny, nx), -0.4)
    s = Soil(x0, y0, cell, h, np.full((ny, nx), 3), MATS, datum=-2.4)
    hid = model.hfield("terrain").id
    s.attach_hfield(model, hid, z0)
    mujoco.mj_forward(model, data)
    geomid = np.zeros(1, np.int32)

    def ray_z(x, y):
        d = mujoco.mj_ray(model, data, np.array([x, y, 2.0]), np.array([0.0, 0.0, -1.0]), None, 1, -1, geomid)
        assert geomid[0] == model.geom("terrain").id
        return 2.0 - d

    assert ray_z(1.5, -0.1) == pytest.approx(-0.4, abs=1e-5)
    s.carve(slab(1.3, 1.7, -0.3, 0.1, -0.55))
    adr = model.hfield_adr[hid]
    hf = model.hfield_data[adr:adr + nx * ny].reshape(ny, nx)
    assert np.allclose(z0 + hf * dz, s.height(), atol=1e-6)  # float32 in the model
    assert ray_z(1.5, -0.1) == pytest.approx(-0.55, abs=1e-5)
    assert ray_z(1.1, 0.4) == pytest.approx(-0.4, abs=1e-5)


@pytest.mark.parametrize("ny, nx, stride", [(61, 70, 3), (40, 41, 2), (25, 31, 4)])
def test_coarse_collision_hfield_is_the_highest_soil_round_each_sample(ny, nx, stride):
    """The links' contacts see a sample every `stride` cells: each sample is the highest soil cell within
    stride - 1 cells of it (no cell stands above the surface the contacts see), the grid covers the soil
    (its last sample may lie beyond it), and edits reach it at once."""
    cell, x0, y0, z0, dz = 0.02, 1.0, -0.6, -2.4, 4.5
    model = build_model(nx, ny, x0, y0, cell, z0, dz, stride)
    hid = model.hfield("terrain").id
    nr, nc = coarse_count(ny, stride), coarse_count(nx, stride)
    assert (model.hfield_nrow[hid], model.hfield_ncol[hid]) == (nr, nc)
    assert (nr - 1) * stride >= ny - 1 > (nr - 2) * stride and (nc - 1) * stride >= nx - 1 > (nc - 2) * stride
    rng = np.random.default_rng(3)
    h = -0.4 + 0.05 * rng.standard_normal((ny, nx))
    s = Soil(x0, y0, cell, h, np.full((ny, nx), 3), MATS, datum=-2.4)
    s.attach_hfield(model, hid, z0, stride)
    s.carve(slab(1.2, 1.5, -0.4, -0.1, -0.55))
    s.deposit(np.array([5, 5, 6]), np.array([7, 8, 7]), np.ones(3), 0.4, 3)  # a 0.2 m heap

    def expected():
        surf = s.height()
        out = np.empty((nr, nc))
        for r in range(nr):
            for c in range(nc):
                out[r, c] = surf[max(r * stride - stride + 1, 0): r * stride + stride,
                                 max(c * stride - stride + 1, 0): c * stride + stride].max()
        return out

    adr = model.hfield_adr[hid]
    hf = z0 + model.hfield_data[adr:adr + nr * nc].reshape(nr, nc) * dz
    assert np.allclose(hf, expected(), atol=1e-5)
    assert np.all(hf[: (ny - 1) // stride + 1, : (nx - 1) // stride + 1] >= s.height()[::stride, ::stride] - 1e-5)
    # the geom spans the samples at the soil's cell spacing times the stride, from the first cell centre
    g = model.geom("terrain").id
    assert model.geom_pos[g][0] - model.hfield_size[hid][0] == pytest.approx(x0)
    assert 2 * model.hfield_size[hid][0] == pytest.approx((nc - 1) * stride * cell)


def test_collision_stride_keeps_samples_near_6_cm():
    assert collision_stride(0.02) == 3 and collision_stride(0.05) == 1 and collision_stride(0.1) == 1
    assert collision_stride(0.01) == 6


def test_fee_bank_resists_more_than_loose_and_grows_with_depth():
    m = MATS[NAMES.index("natural_ground_2")]
    rake = math.radians(60)
    f = [fee_resistance(m, d, 0.381, rake, 0.0, loose=False) for d in (0.05, 0.1, 0.2)]
    assert f[0] < f[1] < f[2]
    assert fee_resistance(m, 0.1, 0.381, rake, 0.0, loose=True) < 0.5 * f[1]
    assert fee_resistance(m, 0.0, 0.381, rake, 0.0, loose=False) == 0.0


def test_fee_of_a_smooth_vertical_blade_is_rankine_passive_pressure():
    """With rake 90 deg and no wall friction the FEE minimum is Rankine's passive force (analytic)."""
    import dataclasses
    base = MATS[NAMES.index("natural_ground_2")]
    for c in (0.0, 8000.0):
        m = dataclasses.replace(base, wall_friction_deg=0.0, cohesion=c)
        phi = math.radians(m.friction_deg)
        kp = math.tan(math.pi / 4 + phi / 2) ** 2
        d, w, gamma = 0.15, 0.381, m.density * 9.81
        rankine = w * (0.5 * gamma * d ** 2 * kp + 2.0 * c * d * math.sqrt(kp))
        # the failure-plane angle is scanned in 0.5 deg steps: the minimum is found to 1e-3
        assert fee_resistance(m, d, w, math.radians(90.0), 0.0, loose=False) == pytest.approx(rankine, rel=1e-3)


def test_material_overrides_apply():
    mats = load_materials(overrides={"sand": {"density": 1500.0}})
    assert [m for m in mats if m.name == "sand"][0].density == 1500.0


def test_a_ticks_overflow_ring_is_widened_until_it_rises_at_most_the_bound():
    """A bucket driven under the surface pushes a whole column aside in one tick: in the 2-cell ring it would
    stand metres high (the soil then left the height field and a random gym policy's episode ended)."""
    from perception.bucket import Bucket
    from sim.tool import SPILL_MAX_RISE_M, SPILL_RING, BucketTool
    s = flat_soil()
    tool = BucketTool(Bucket.load(), s, MATS)
    jj, ii = np.mgrid[30:50, 30:45]
    foot = (jj.ravel(), ii.ravel())
    narrow = s.ring(*foot, SPILL_RING)
    small = 0.5 * SPILL_MAX_RISE_M * len(narrow[0]) * s.cell_area        # m^3 that the narrow ring takes
    assert [len(a) for a in tool._spill_cells(foot, small)] == [len(a) for a in narrow]
    big = 0.4 * 20 * 15 * s.cell_area                                     # a 0.4 m column of the footprint
    assert big / (len(narrow[0]) * s.cell_area) > 0.5                     # the narrow ring: over half a metre
    rj, ri = tool._spill_cells(foot, big)
    assert big / (len(rj) * s.cell_area) <= SPILL_MAX_RISE_M
    on_foot = np.zeros(s.shape, bool)
    on_foot[foot] = True
    assert not on_foot[rj, ri].any()                                      # never under the bucket itself
    m0 = s.total_mass()
    s.deposit(rj, ri, np.ones(len(rj)), 1500.0, NAMES.index("soil"))
    assert s.total_mass() - m0 == pytest.approx(1500.0, rel=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 4])
def test_a_drag_cuts_the_volume_the_bucket_sweeps_at_the_cells_centres(yaw):
    """The height field is its cells' centre heights, so a cut lowers a cell to the bucket at its centre.
    Lowering every cell to the lowest bucket point anywhere over its square (the former rule) cut 9-10 % more
    bank than the bucket sweeps on this drag, and the bucket's load and its measured swell read high with it."""
    import open3d as o3d
    from perception.bucket import Bucket
    from sim.tool import BucketTool
    bucket = Bucket.load()
    s = flat_soil(ny=130, nx=130, z=0.0)
    tool = BucketTool(bucket, s, MATS)
    pitch = math.radians(120)
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    R = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    lowest = float((bucket.envelope(0.005) @ R.T)[:, 2].min())
    poses = [np.array([1.0 + t * cy + 0.003, 1.0 + t * sy + 0.007, -0.08 - lowest]) for t in np.linspace(0, 0.4, 60)]
    bank = sum(rep.bank_volume for p in poses if (rep := tool.carve(R, p)) is not None)
    # the same drag, independently: rays up through every cell centre against the posed CAD mesh
    X, Y = np.meshgrid(s.x0 + np.arange(130) * s.cell, s.y0 + np.arange(130) * s.cell)
    floor = np.zeros(X.shape)
    for p in poses:
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor((np.asarray(bucket.mesh.vertices) @ R.T + p).astype(np.float32)),
                            o3d.core.Tensor(np.asarray(bucket.mesh.faces).astype(np.uint32)))
        rays = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, -1.0), np.zeros((X.size, 2)), np.ones(X.size)])
        z = -1.0 + scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        floor = np.minimum(floor, z.reshape(X.shape))
    swept = float(-floor.sum() * s.cell_area)
    assert bank == pytest.approx(-float(s.height().sum()) * s.cell_area, rel=1e-9)   # all of it bank
    assert 0.014 < swept < 0.02
    assert bank == pytest.approx(swept, rel=0.015)
