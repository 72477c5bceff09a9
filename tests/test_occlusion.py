"""Occlusion (issue 9): the machine model and self-filter, unseen cells told apart from the rays, the bucket's swept
envelope, and hidden dug ground rebuilt from the recorded trajectory against the simulator's true terrain."""
from pathlib import Path

import mujoco
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from perception.contract import GROUND_VOLUME, JOINT_STATES, LINKS, OCCLUDED_VOLUME, TF, WORLD
from perception.heightmap import Grid, rasterize_heights
from perception.machine_model import MachineModel, on_machine
from perception.occlusion import (DROPOUT, OUT_OF_VIEW, REBUILT, SHADOW, UNKNOWN, CameraModel, classify_unseen,
                                  dropouts_beside_shadows, fill_dropouts, settle_blind_cells, swept_envelope)
from pipeline import occlusion as occ_stage
from pipeline.monitor import STAGES, run_pipeline
from sim.frames import optical_frame


def box_mesh(lx, ly, lz):
    """A closed box [0, lx] x [-ly/2, ly/2] x [0, lz] as (V, F)."""
    import trimesh
    b = trimesh.creation.box(extents=(lx, ly, lz))
    return np.asarray(b.vertices) + [lx / 2, 0, lz / 2], np.asarray(b.faces)


def test_the_swept_envelope_is_the_lowest_surface_the_bucket_passed():
    g = Grid.covering(0.0, 2.0, -0.5, 0.5, 0.02)
    v, f = box_mesh(0.2, 0.3, 0.1)
    # dragged along x at z = -0.10, then lifted to -0.05 for its last part
    xs = np.linspace(0.3, 1.2, 90)
    zs = np.where(xs < 1.0, -0.10, -0.05)
    poses = np.tile(np.eye(4), (len(xs), 1, 1))
    poses[:, 0, 3], poses[:, 2, 3] = xs, zs
    env = swept_envelope(g, v, f, poses, np.array([[0.2, -0.15, 0.0], [0.2, 0.15, 0.0]]))
    X, Y = g.centres()
    inside = (X > 0.31) & (X < 1.15) & (np.abs(Y) < 0.14)
    assert np.allclose(env[inside & (X < 0.99)], -0.10, atol=1e-6)
    assert np.allclose(env[inside & (X > 1.21)], -0.05, atol=1e-6)
    assert np.isnan(env[(np.abs(Y) > 0.17) | (X > 1.42) | (X < 0.28)]).all()


def test_the_top_of_the_lowest_pass_tells_whole_cut_cells_from_cells_the_bucket_only_touched():
    """swept_envelope(highest=True): over a cell the bucket covered entirely, the highest of its footprint's
    lowest points (a tilted blade: the cell's high edge); +inf where it covered only part of the cell; and the
    lowest it reached over each cell's centre."""
    g = Grid.covering(0.0, 2.0, -0.5, 0.5, 0.02)
    v, f = box_mesh(0.2, 0.3, 0.1)
    xs = np.linspace(0.3, 1.2, 90)
    poses = np.tile(np.eye(4), (len(xs), 1, 1))
    poses[:, 0, 3], poses[:, 2, 3] = xs, -0.10
    # tilted about x by 2 deg: the bottom rises towards +y
    a = np.radians(2.0)
    poses[:, 1, 1], poses[:, 1, 2], poses[:, 2, 1], poses[:, 2, 2] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
    edge = np.array([[0.2, -0.15, 0.0], [0.2, 0.15, 0.0]])
    low, top, centre = swept_envelope(g, v, f, poses, edge, highest=True)
    assert np.array_equal(np.isnan(low), np.isnan(top))
    X, Y = g.centres()
    inside = (X > 0.35) & (X < 1.3) & (np.abs(Y) < 0.12)
    slope = np.tan(a) * g.cell * 2 / 3                      # the footprint's outer sample rows, 2/3 cell apart
    assert np.allclose(top[inside] - low[inside], slope, atol=2e-4)
    side = np.isfinite(low) & ~np.isfinite(top)            # the bucket's rim passed through these cells
    assert side.any() and np.isinf(top[side]).all() and not (side & inside).any()   # only the footprint's rim
    # over each cell's centre: the tilted bottom's height there (the bucket's -y side is at 0.15 m: it passed
    # over the centres of the cells in the rows at y = -0.14 and 0.14, not of those at -0.16 or 0.16)
    bottom = -0.10 + np.tan(a) * Y                         # the box's bottom, rotated about x
    under = (X > 0.32) & (X < 1.4) & (np.abs(Y) < 0.145)
    assert np.allclose(centre[under], bottom[under], atol=2e-4)
    assert np.isnan(centre[np.abs(Y) > 0.155]).all() and np.isnan(centre[np.isnan(low)]).all()
    part = side & np.isfinite(centre)                       # cut in part, over the centre too
    assert part.any()


def test_a_cell_cut_over_its_centre_and_read_at_mid_wall_is_a_wall_reading():
    """The far wall of a trench seen at a grazing angle leaves its points on the cells at the cut's edge, which
    the bucket cut only in part (held-out low-camera layouts: those cells read 40-150 mm above the floor at
    their centres). wall_readings checked only cells cut whole, so these stayed SEEN; against the pass over the
    cell's centre (centre_pass_top) they are walls, and a cell whose centre the bucket did not pass is not."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import centre_pass_top, wall_readings
    g = Grid.covering(0.0, 0.1, 0.0, 0.04, 0.02)
    X, _ = g.centres()
    highest = np.full(X.shape, -0.30)
    highest[:, 2:4] = np.inf                                # cut in part
    highest[:, 4:] = np.nan                                 # never passed
    centre = np.where(np.isnan(highest), np.nan, -0.30)
    centre[:, 3] = np.nan                                   # the bucket passed over part of it, not its centre
    hg = HeightGrid(g, np.full(X.shape, -0.30 + 0.14), np.full(X.shape, 5), np.zeros(X.shape))  # mid-wall
    assert not wall_readings(hg, highest)[:, 2].any()       # the defect: cut in part, never checked
    wall = wall_readings(hg, centre_pass_top(highest, centre))
    assert wall[:, :3].all() and not wall[:, 3:].any()
    assert np.array_equal(centre_pass_top(highest, centre)[:, [0, 1, 3, 4]], highest[:, [0, 1, 3, 4]],
                          equal_nan=True)


def test_isolated_spikes_are_a_silhouettes_strays_not_a_pile_or_the_grounds_noise():
    """A far-end camera 0.32 m up (a held-out layout) saw the bucket at home against the ground: the strays at its
    silhouette stood 5-35 cm over single reference cells, the dropouts around them were filled from them, and
    every dig read +0.012 m³ high. isolated_spikes finds such clusters; a pile, a slope and the noise are not."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import SPIKE_MAX_CELLS, isolated_spikes
    rng = np.random.default_rng(11)
    g = Grid(0.0, 0.0, 0.02, 80, 60)
    X, Y = g.centres()
    z = 0.1 * X + rng.normal(0.0, 0.004, X.shape)              # a 6 deg slope, 4 mm of noise
    z += np.maximum(0.0, 0.2 - 0.7 * np.hypot(X - 1.2, Y - 0.6))   # a pile at the angle of repose, 35 deg
    stray = np.zeros(X.shape, bool)
    stray[10, 10] = stray[10, 11] = stray[11, 10] = True       # a cluster of three cells
    stray[40, 20] = True                                       # and one alone
    stray[44:49, 5:10] = True                                  # 25 cells: still strays
    z[stray] += rng.uniform(0.09, 0.35, stray.sum())
    z[50, 5] = np.nan                                          # not measured
    hg = HeightGrid(g, z, np.where(np.isfinite(z), 4, 0), np.full(X.shape, 1e-5))
    got = isolated_spikes(hg)
    assert np.array_equal(got, stray) and SPIKE_MAX_CELLS == 25
    # a mound of 30 cells 0.1 m high is ground
    big = np.zeros(X.shape, bool)
    big[5:10, 40:46] = True
    z2 = np.where(big, z + 0.1, z)
    assert not isolated_spikes(HeightGrid(g, z2, hg.count, hg.var))[big].any()
    empty = HeightGrid(g, np.full(X.shape, np.nan), np.zeros(X.shape, int), np.full(X.shape, np.nan))
    assert not isolated_spikes(empty).any()


def test_a_stray_alone_in_the_machines_shadow_is_a_spike():
    """Held-out dD (a side camera, the bucket at rest on the ground in the reference): two stray points of the
    bucket's silhouette stood 0.30 and 0.34 m over single cells inside its shadow, with no other known cell within
    the 11-cell square, so each was the median of its own ground; the dropouts round one were interpolated from it
    (+0.23 m) and the digs beside read +1 L high. A cell that sparse is judged against the nearest known ground."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import isolated_spikes
    rng = np.random.default_rng(12)
    g = Grid(0.0, 0.0, 0.02, 80, 60)
    X, Y = g.centres()
    z = 0.05 * X + rng.normal(0.0, 0.004, X.shape)
    z[15:45, 20:55] = np.nan                                   # the machine's shadow
    stray = np.zeros(X.shape, bool)
    stray[28, 30] = stray[22, 27] = True
    z[stray] = 0.05 * X[stray] + np.array([0.30, 0.34])
    summit = np.zeros(X.shape, bool)                           # a seen patch of 9 cells 0.2 m up: ground
    summit[36:39, 46:49] = True
    z[summit] = 0.05 * X[summit] + 0.2 + rng.normal(0.0, 0.004, 9)
    low = np.zeros(X.shape, bool)                              # 8 cells 0.2 m up, 0.16 m into the shadow: a
    low[28:30, 44:48] = True                                   # pile's crest seen alone, within its flank's rise
    z[low] = 0.05 * X[low] + 0.2
    hg = HeightGrid(g, z, np.where(np.isfinite(z), 1, 0), np.full(X.shape, 1e-5))
    got = isolated_spikes(hg)
    assert got[stray].all() and not got[summit | low].any() and got.sum() == 2
    # a pile and a spoil ridge at 35 deg seen in scattered cells (a grazing far view, 4 % of the cells): ground
    g2 = Grid(0.0, 0.0, 0.02, 120, 120)
    X2, Y2 = g2.centres()
    for relief in (np.maximum(0.4 - 0.7 * np.hypot(X2 - 1.2, Y2 - 1.2), 0.0),
                   np.maximum(0.3 - 0.7 * np.abs(X2 - 1.2), 0.0)):
        z2 = relief + rng.normal(0.0, 0.004, X2.shape)
        z2[rng.random(X2.shape) > 0.04] = np.nan
        assert not isolated_spikes(HeightGrid(g2, z2, np.where(np.isfinite(z2), 1, 0), np.full(X2.shape, 1e-5))).any()


def test_a_cell_beside_the_cut_reads_the_half_of_its_square_away_from_it():
    """The twin's surface runs from cell centre to cell centre, so the near half of the square beside a cut holds
    the trench wall: its points' mean reads the rim a sixth of the depth low (a face-on wall's points twice as
    dense as the ground's). beside_cut_heights reads the far half: the ground at the cell's centre."""
    from perception.occlusion import beside_cut_heights
    rng = np.random.default_rng(5)
    g = Grid(0.0, 0.0, 0.02, 12, 8)
    node = np.where(np.arange(12) < 6, -0.12, 0.0)          # a step between the columns 5 and 6 (x 0.10-0.12)
    x = rng.uniform(-0.01, 0.23, 40_000)
    y = rng.uniform(-0.01, 0.15, 40_000)
    z = np.interp(x, np.arange(12) * 0.02, node)            # through the cell centres, linear between them
    face = (x > 0.10) & (x < 0.12)
    x, y, z = np.r_[x, x[face]], np.r_[y, y[face]], np.r_[z, z[face]]   # the wall, face on: twice as dense
    pts = np.c_[x, y, z + rng.normal(0.0, 0.001, len(z))]
    hg = rasterize_heights(pts, g)
    passed = np.zeros((8, 12), bool)
    passed[:, :6] = True
    assert (hg.mean[:, 6] < -0.015).all()                    # the defect: the rim next to the cut reads low
    out = beside_cut_heights(hg, pts, passed)
    assert np.abs(out.mean[:, 6]).max() < 0.002
    keep = np.ones(12, bool)
    keep[6] = False
    assert np.array_equal(out.mean[:, keep], hg.mean[:, keep])   # the cut, and cells not beside it, as they were
    assert hg.mean[0, 6] < -0.015                            # a copy: the input is untouched
    # its count and variance are those of the far half's points: a third of them (the near half is the wall's,
    # twice as dense), and the ground's noise alone
    assert np.all(out.count[:, 6] < 0.45 * hg.count[:, 6]) and np.all(out.var[:, 6] < 4e-6) and np.all(hg.var[:, 6] > 4e-6)
    both = passed.copy()
    both[:, 7:] = True                                       # column 6 between two cuts: no way away from them
    assert np.array_equal(beside_cut_heights(hg, pts, both).mean[:, 6], hg.mean[:, 6])
    empty = beside_cut_heights(hg, pts[:0], passed)
    assert np.array_equal(empty.mean, hg.mean)


def test_a_whole_cut_cell_measured_far_above_its_lowest_pass_reads_a_wall():
    from perception.heightmap import HeightGrid
    from perception.occlusion import FALLBACK_MAX_M, wall_readings
    g = Grid.covering(0.0, 0.2, 0.0, 0.1, 0.02)
    X, _ = g.centres()
    top = np.full(X.shape, -0.30)                           # cut whole down to -0.30 m
    top[:, :2] = np.inf                                     # cut in part (the wall runs through these cells)
    top[:, -2:] = np.nan                                    # never passed
    mean = np.full(X.shape, -0.30 + FALLBACK_MAX_M + 0.05)  # the far wall's points, mid-height
    mean[0, 3] = -0.30 + 0.04                               # a real fallen-back layer
    mean[1, 4] = np.nan                                     # not measured
    hg = HeightGrid(g, mean, np.where(np.isfinite(mean), 3, 0), np.zeros(X.shape))
    wall = wall_readings(hg, top)
    whole = np.isfinite(top) & np.isfinite(mean)
    assert wall[whole & (mean > -0.25)].all() and not wall[0, 3] and not wall[1, 4]
    assert not wall[~np.isfinite(top)].any()
    assert not wall_readings(hg, top, max_layer_m=0.2).any()


def test_the_floor_before_a_far_wall_is_checked_against_the_spill_the_dig_could_leave():
    """A low camera sees a trench's far wall face on; its points land on the floor in front of it (held-out
    layouts: cells within 0.1 m of the far edge read 30-130 mm high, deeper in the cut within 5 mm). There a
    reading more than the dig's spill could leave above the lowest pass is a wall's; elsewhere the 0.1 m bound
    stays."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import FALLBACK_MAX_M, before_far_wall, wall_layer_m, wall_readings
    g = Grid(0.01, 0.01, 0.02, 100, 50)
    X, Y = g.centres()
    cut = (X > 0.8) & (X < 1.2) & (Y > 0.3) & (Y < 0.7)
    band = before_far_wall(g, cut, np.array([5.0, 0.5]), 0.1)
    assert band[cut & (X < 0.88)].all() and not band[cut & (X > 0.92)].any()
    assert wall_layer_m(0.0, 0.16) == pytest.approx(0.03)
    assert wall_layer_m(0.001, 0.16) == pytest.approx(0.03 + 3 * 0.001 / 0.16)
    assert wall_layer_m(0.01, 0.16) == FALLBACK_MAX_M
    top = np.where(cut, -0.2, np.nan)
    seen = HeightGrid(g, np.where(cut, -0.16, 0.0), np.full(cut.shape, 4), np.full(cut.shape, 1e-6))
    limit = np.where(cut & band, wall_layer_m(0.0, 0.16), FALLBACK_MAX_M)
    wall = wall_readings(seen, top, limit)
    assert (wall == (cut & band)).all()
    assert not wall_readings(seen, top).any()


def test_a_rim_behind_the_far_wall_reading_under_its_last_measurement_is_a_wall_reading():
    """A trench 0.3 m deep seen from the side at x=5 m: its far wall (x=0.8) faces the camera and throws its
    points past its top, onto the rim behind it (x<0.8), which then reads low. A cell there that no bucket passed
    over and that reads more than RIM_DROP_M under its last measurement, by less than RIM_MAX_SHARE of the wall
    in front, is a wall reading; the same drop on the near rim (the camera's side, x>1.2, where the wall faces
    away), a smaller one (noise), one nearly as deep as the wall (the cut itself, past the bucket's path as the
    kinematics place it), a cell farther behind than the band, or a passed cell is not."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import FAR_WALL_BAND_M, RIM_DROP_M, RIM_MAX_SHARE, far_wall_floor, rim_readings
    g = Grid(0.01, 0.01, 0.02, 100, 50)
    X, Y = g.centres()
    passed = (X > 0.8) & (X < 1.2) & (Y > 0.3) & (Y < 0.7)
    floor = np.where(passed, -0.3 + 0.1 * (X - 0.8), np.nan)   # the lowest pass, rising towards the camera
    cam = np.array([5.0, 0.5])
    front = far_wall_floor(g, floor, cam, FAR_WALL_BAND_M)
    rows = (Y > 0.32) & (Y < 0.68)
    behind = rows & (X > 0.8 - FAR_WALL_BAND_M + 0.01) & (X < 0.8)
    assert np.isfinite(front[behind]).all()
    assert np.allclose(front[behind], -0.3 + 0.1 * 0.01)      # the foot of the wall: the nearest passed cell
    assert not np.isfinite(front[(X < 0.8 - FAR_WALL_BAND_M - 0.01) | (X > 0.8)]).any()
    last = np.zeros(X.shape)
    drop = np.where(passed, -0.3, 0.0)
    far_rim = rows & (X > 0.76) & (X < 0.8)
    near_rim = rows & (X > 1.2) & (X < 1.24)
    drop[far_rim | near_rim] = -(RIM_DROP_M + 0.03)
    drop[rows & (X > 0.72) & (X < 0.76)] = -(RIM_DROP_M - 0.02)                # within the band, but noise
    drop[rows & (X > 0.7) & (X < 0.72)] = -(RIM_MAX_SHARE * 0.3 + 0.02)        # the cut itself
    drop[rows & (X > 0.6) & (X < 0.66)] = -(RIM_DROP_M + 0.03)                 # beyond the band
    seen = HeightGrid(g, last + drop, np.full(X.shape, 4), np.full(X.shape, 1e-6))
    rim = rim_readings(seen, last, floor, cam)
    assert (rim == far_rim).all()
    # a cell unknown now, or never measured, is no reading
    seen.mean[far_rim & (Y < 0.4)] = np.nan
    seen.count[far_rim & (Y < 0.4)] = 0
    last2 = np.where(far_rim & (Y > 0.6), np.nan, last)
    assert (rim_readings(seen, last2, floor, cam) == (far_rim & (Y >= 0.4) & (Y <= 0.6))).all()
    # nothing passed: no rim
    assert not rim_readings(seen, last, np.full(X.shape, np.nan), cam).any()


def test_beyond_the_reach_of_a_digs_spill_an_older_trench_rises_by_the_noise_only():
    """The second trench's spill falls beside it: the first trench, 0.3 m off, may read at most WALL_MARGIN_M over
    what the last map had (its far wall's top, 8 cm over the floor, is a wall's reading); the second's own cut and
    the cells within the reach keep the dig's bound."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import FALLBACK_MAX_M, WALL_MARGIN_M, beyond_spill_layers, wall_readings
    g = Grid(0.01, 0.01, 0.02, 50, 100)
    X, Y = g.centres()
    cut = (Y > 1.3) & (Y < 1.7) & (X > 0.2) & (X < 0.8)      # this dig's
    older = (Y > 0.6) & (Y < 1.0) & (X > 0.2) & (X < 0.8)    # an earlier trench, 0.3 m away
    limit = beyond_spill_layers(FALLBACK_MAX_M, cut, 5)
    assert (limit[cut] == FALLBACK_MAX_M).all() and (limit[older] == WALL_MARGIN_M).all()
    assert (limit[(Y > 1.2) & (Y < 1.28) & (X > 0.3) & (X < 0.7)] == FALLBACK_MAX_M).all()   # within 0.1 m
    front = np.where(cut & (Y < 1.4), 0.05, FALLBACK_MAX_M)   # a per-cell bound (before a far wall) is kept
    assert (beyond_spill_layers(front, cut, 5)[cut] == front[cut]).all()
    assert (beyond_spill_layers(FALLBACK_MAX_M, cut, 0) == np.where(cut, FALLBACK_MAX_M, WALL_MARGIN_M)).all()
    top = np.where(cut | older, -0.2, np.nan)
    mean = np.where(cut | older, -0.2 + 0.08, 0.0)           # 8 cm over the top, everywhere
    seen = HeightGrid(g, mean, np.full(X.shape, 4), np.zeros(X.shape))
    wall = wall_readings(seen, top, limit)
    assert (wall == older).all()
    assert not wall_readings(seen, top).any()                 # the one bound everywhere let the older trench in


def test_reference_dropouts_away_from_every_cut_take_a_later_views_measurement():
    """_complete_reference: an interpolated dropout of the reference capture that a later capture measured,
    0.1 m or more from every cell a bucket has passed, takes that measurement (a measurement beats an
    interpolation), and is no longer counted as interpolated; one nearer a cut keeps its interpolation (a
    later view reads a wall's smear there)."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import CARRIED, FILLED, SEEN
    g = Grid.covering(0.0, 1.0, 0.0, 0.4, 0.02)
    X, Y = g.centres()
    roi = np.ones(X.shape, bool)
    labels = np.full(X.shape, SEEN, np.int8)
    drop = (np.abs(Y - 0.2) < 0.03) & ((np.abs(X - 0.2) < 0.03) | (np.abs(X - 0.75) < 0.03))
    labels[drop] = FILLED
    ref = HeightGrid(g, np.where(drop, 0.012, 0.0), np.where(drop, 1, 4), np.where(drop, 1e-6, 4e-6),
                     filled=drop.copy())
    later = HeightGrid(g, np.full(X.shape, 0.001), np.full(X.shape, 3), np.full(X.shape, 3e-6))
    swept = np.where((X > 0.82) & (X < 0.95), -0.1, np.nan)   # a cut 0.07 m beyond the second dropout
    occ_stage._complete_reference(ref, labels, later, swept, roi)
    far, near = drop & (X < 0.5), drop & (X > 0.5)
    assert np.allclose(ref.mean[far], 0.001) and (labels[far] == CARRIED).all() and not ref.filled[far].any()
    assert np.allclose(ref.count[far], 3)
    assert np.allclose(ref.mean[near], 0.012) and (labels[near] == FILLED).all() and ref.filled[near].all()
    assert (labels[~drop] == SEEN).all() and np.allclose(ref.mean[~drop], 0.0)



def _blind_reference(seed: int, x_max: float):
    """(grid, X, Y, ground (4 mm rough), roi, hidden, labels, reference): a reference on a 1 x 0.6 m grid blind over
    x 0.3-x_max, y 0.15-0.45 m (the parked machine's shadow), known elsewhere."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import SEEN
    g = Grid.covering(0.0, 1.0, 0.0, 0.6, 0.02)
    X, Y = g.centres()
    ground = 0.004 * np.random.default_rng(seed).standard_normal(X.shape)
    hidden = (X > 0.3) & (X < x_max) & (Y > 0.15) & (Y < 0.45)
    labels = np.where(hidden, UNKNOWN, SEEN).astype(np.int8)
    ref = HeightGrid(g, np.where(hidden, np.nan, ground), np.where(hidden, 0, 4), np.full(X.shape, 4e-6))
    return g, X, Y, ground, np.ones(X.shape, bool), hidden, labels, ref

def test_a_hidden_reference_cell_the_bucket_dug_is_not_completed_from_a_later_views_wall_smear():
    """_complete_reference: a reference cell the parked machine hid, which the bucket dug before a later view saw
    it, is not the ground as it was, even where that view reads it below the bucket's pass (the smear down a
    trench wall reads 20-50 mm under the cut: held-out layouts p1, p5, o3, 28-100 cells at -0.5 ... -1.4 L a
    dig). A cell the bucket dug is one whose pass lies below the ground around it; where the bucket passed over
    the ground, the later view still completes it."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import CARRIED
    g, X, Y, ground, roi, hidden, labels, ref = _blind_reference(5, 0.7)
    cut = (X > 0.35) & (X < 0.6) & (Y > 0.23) & (Y < 0.37)
    walls = cut & ((Y < 0.25) | (Y > 0.35))                # the cut's side rows: the camera reads the wall's smear
    lifted = (X > 0.6) & (X < 0.66) & (Y > 0.23) & (Y < 0.37)   # the curl's lift: the bucket passed over the ground
    swept = np.where(cut, -0.1, np.where(lifted, ground + 0.03, np.nan))
    later = HeightGrid(g, np.where(walls, -0.13, np.where(cut, -0.1, ground)), np.full(X.shape, 3),
                       np.full(X.shape, 3e-6))
    assert walls.sum() == 24 and lifted.sum() == 14
    occ_stage._complete_reference(ref, labels, later, swept, roi)
    assert not ref.known[cut].any() and (labels[cut] == UNKNOWN).all()     # neither the floor nor the walls
    untouched = hidden & ~cut
    assert (labels[untouched] == CARRIED).all() and np.allclose(ref.mean[untouched], ground[untouched])
    assert (labels[lifted] == CARRIED).all()


def test_a_hidden_reference_cell_a_cuts_spill_raised_is_not_completed_from_the_later_view():
    """_complete_reference: the parked bucket hid the reference's cells beside the first cut; the later view
    read them after the dig's spill had landed there (held-out dD: 20-47 mm over the ground as it was), and the
    reference took the spill: the dig's volume read the spill's depth high there. A later reading above all the
    ground around (its 90th percentile and UNTOUCHED_M) near a cut is no ground as it was; one within the
    ground's spread is, and so is a hidden cell of a raised layer the reference knows the top of (within 0.3 m of
    such a layer the percentile is its top, and spill under it is taken: a known limit)."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import CARRIED, SEEN
    g = Grid.covering(0.0, 1.0, 0.0, 0.6, 0.02)
    X, Y = g.centres()
    rng = np.random.default_rng(6)
    ground = 0.004 * rng.standard_normal(X.shape)
    layer = (X > 0.9) & (Y > 0.1) & (Y < 0.5)                  # a raised layer 0.1 m thick, its top known
    ground[layer] += 0.1
    roi = np.ones(X.shape, bool)
    hidden = (X > 0.3) & (X < 0.95) & (Y > 0.15) & (Y < 0.45)
    labels = np.where(hidden, UNKNOWN, SEEN).astype(np.int8)
    ref = HeightGrid(g, np.where(hidden, np.nan, ground), np.where(hidden, 0, 4), np.full(X.shape, 4e-6))
    cut = (X > 0.35) & (X < 0.55) & (Y > 0.23) & (Y < 0.31)
    spilled = (X > 0.35) & (X < 0.55) & (Y > 0.31) & (Y < 0.37)   # beside the cut: 40 mm of spill
    swept = np.where(cut, -0.1, np.nan)
    later = HeightGrid(g, np.where(cut, -0.1, np.where(spilled, ground + 0.04, ground)), np.full(X.shape, 3),
                       np.full(X.shape, 3e-6))
    ref0, labels0 = HeightGrid(g, ref.mean.copy(), ref.count.copy(), ref.var.copy()), labels.copy()
    occ_stage._complete_reference(ref, labels, later, swept, roi)
    assert spilled.sum() == 30 and (labels[spilled] == UNKNOWN).all() and not ref.known[spilled].any()
    rest = hidden & ~cut & ~spilled
    assert (labels[rest] == CARRIED).all() and np.allclose(ref.mean[rest], ground[rest])
    assert (labels[hidden & layer] == CARRIED).all()
    # with nothing swept yet (a dig without an envelope) no cell is near a cut, the grid's corner neither
    corner = (X < 0.2) & (Y < 0.2)
    ref1, labels1 = HeightGrid(g, np.where(corner, np.nan, ground), np.where(corner, 0, 4), ref.var.copy()), \
        np.where(corner, UNKNOWN, SEEN).astype(np.int8)
    occ_stage._complete_reference(ref1, labels1, HeightGrid(g, ground + 0.04, later.count, later.var),
                                  np.full(X.shape, np.nan), roi)
    assert (labels1[corner] == CARRIED).all()
    # an interpolated dropout of the reference 0.1-0.3 m from the cut takes no spill either
    from perception.occlusion import FILLED
    drop = (X > 0.15) & (X < 0.21) & (Y > 0.29) & (Y < 0.35)   # 0.16-0.2 m from the cut, outside the hidden patch
    labels0[drop] = FILLED
    later2 = HeightGrid(g, np.where(drop, ground + 0.04, later.mean), later.count, later.var)
    occ_stage._complete_reference(ref0, labels0, later2, swept, roi)
    assert drop.sum() == 9 and (labels0[drop] == FILLED).all()


def test_a_hidden_reference_cell_the_cut_reached_beside_the_bucket_path_is_not_completed_from_the_later_view():
    """_complete_reference: on occlusion_opposite (as this machine simulates it) the parked bucket hid the
    reference's cells along dig 0's far rim, where the cut reached a cell or two past the bucket's path as the
    kinematics place it (no pass over them: 'a cell no bucket passed over cannot have been dug'); the later
    view read the cut there, 36-90 mm under the ground as it was, the reference took it, and the plane of the
    hidden patch beside them, fitted on that ring, stood 40-155 mm low: digs 1-3 read -2.6 ... -3.3 L (target
    2 L). Within CUT_BEYOND_PATH_M of a cut a later reading UNTOUCHED_M under the low ground around (its 10th
    percentile) is the cut's, passed or not; one within the ground's spread is the ground as it was, and so is
    a low reading farther from every cut (a hollow, the base in a raised layer's shadow)."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import CARRIED, SEEN
    g, X, Y, ground, roi, hidden, labels, ref = _blind_reference(7, 0.8)
    path = (X > 0.35) & (X < 0.55) & (Y > 0.23) & (Y < 0.31)    # where the bucket's path lies
    reached = (X > 0.35) & (X < 0.55) & (Y > 0.31) & (Y < 0.35)  # ... and the cut beyond it: 50 mm down
    far = (X > 0.65) & (X < 0.71) & (Y > 0.23) & (Y < 0.31)     # a low reading 0.1-0.16 m from the cut ...
    swept = np.where(path, -0.1, np.nan)
    later = HeightGrid(g, np.where(path, -0.1, np.where(reached, ground - 0.05, ground)), np.full(X.shape, 3),
                       np.full(X.shape, 3e-6))
    ref0, labels0 = HeightGrid(g, ref.mean.copy(), ref.count.copy(), ref.var.copy()), labels.copy()
    occ_stage._complete_reference(ref, labels, later, swept, roi)
    assert reached.sum() == 20 and (labels[reached] == UNKNOWN).all() and not ref.known[reached].any()
    rest = hidden & ~path & ~reached
    assert (labels[rest] == CARRIED).all() and np.allclose(ref.mean[rest], ground[rest])
    # 10 mm under the ground is within its spread; a low reading farther than CUT_BEYOND_PATH_M from a cut is taken
    later.mean[reached] = ground[reached] - 0.01
    occ_stage._complete_reference(ref0, labels0, later, swept, roi)
    assert (labels0[reached] == CARRIED).all()
    ref1, labels1 = HeightGrid(g, np.where(hidden, np.nan, ground), np.where(hidden, 0, 4), ref.var.copy()), \
        np.where(hidden, UNKNOWN, SEEN).astype(np.int8)
    later3 = HeightGrid(g, np.where(path, -0.1, np.where(far, ground - 0.05, ground)), later.count, later.var)
    occ_stage._complete_reference(ref1, labels1, later3, swept, roi)
    assert (labels1[far] == CARRIED).all() and np.allclose(ref1.mean[far], ground[far] - 0.05)


def flat_with_wall(g):
    """Ground at z = 0 with a 0.4 m wall across x in [1.0, 1.1]; a trench 0.2 m deep behind it (x in [0.5, 0.95])."""
    X, Y = g.centres()
    z = np.zeros(X.shape)
    z[(X >= 1.0) & (X <= 1.1)] = 0.4
    z[(X >= 0.5) & (X < 0.95)] = -0.2
    return X, Y, z


def test_unseen_cells_are_told_apart_from_the_rays_and_only_small_dropouts_are_filled():
    g = Grid.covering(0.0, 2.0, -0.6, 0.6, 0.02)
    X, Y, z = flat_with_wall(g)
    # a camera at x = 2.5 looking back down: it sees the wall's face, not the trench floor behind it
    origin = np.array([2.5, 0.0, 1.2])
    R = optical_frame(origin, np.array([1.0, 0.0, 0.0]), 0.0)
    K = np.array([[300.0, 0, 319.5], [0, 300.0, 179.5], [0, 0, 1]])
    cam = CameraModel(origin, R, K, 640, 360)
    seen = np.ones(z.shape, bool)
    trench = (X >= 0.5) & (X < 0.95)
    seen[trench] = False                                          # hidden by the wall
    hole = (np.abs(X - 1.6) < 0.03) & (np.abs(Y) < 0.03)          # a 9-cell dropout in the open
    big = (np.abs(X - 1.5) < 0.2) & (np.abs(Y - 0.4) < 0.1)       # a 200-cell dropout in the open
    seen[hole | big] = False
    pts = np.stack([X[seen], Y[seen], z[seen]], 1)
    hg = rasterize_heights(pts, g)
    roi = np.ones(z.shape, bool)
    why = classify_unseen(hg, roi, cam, np.where(trench, -0.2, 0.0))
    assert (why[trench & (X < 0.9)] == SHADOW).all()
    assert (why[hole] == DROPOUT).all() and (why[big] == DROPOUT).all()
    # a camera that looks elsewhere: everything it did not see is out of its view
    away = CameraModel(origin, optical_frame(origin, np.array([2.5, 3.0, 0.0]), 0.0), K, 640, 360)
    assert (classify_unseen(hg, roi, away, np.zeros(z.shape))[~seen] == OUT_OF_VIEW).all()
    filled = fill_dropouts(hg, why, max_hole_cells=25)
    assert filled.known[hole].all() and np.allclose(filled.mean[hole], 0.0, atol=1e-9)
    assert not filled.known[big].any() and not filled.known[trench].any()


def test_a_cell_the_reference_learnt_late_is_not_left_at_the_buckets_height_in_the_air():
    """scenario5d: cells behind a raised block that the reference only got from the ground plane after the
    digs were 'rebuilt' at dig 1 from the envelope alone, -0.017 m, where a bucket lowered through the air
    over them had passed: 0.37 m above the ground, carried into every later map. Once the reference is
    complete they take min(reference, envelope), and the maps that carried them follow."""
    nan = np.nan
    ref = np.array([[-0.40, -0.40, -0.40, nan]])           # completed after the loop (plane, later views)
    env1 = np.array([[-0.02, -0.55, nan, -0.02]])          # dig 1: over cell 0 in the air, cell 1 dug
    m0 = np.array([[nan, nan, -0.40, nan]])                # dig 0's map as fused: cells 0, 1 unknown then
    m1 = np.array([[-0.02, -0.55, -0.40, -0.02]])          # dig 1 fused with prev = m0: the envelope alone
    m2 = m1.copy()                                         # dig 2 carried dig 1 everywhere
    blind = [np.zeros((1, 4), bool), np.array([[True, True, False, True]]), np.zeros((1, 4), bool)]
    carried = [np.array([[True, True, True, False]]), np.zeros((1, 4), bool), np.ones((1, 4), bool)]
    maps = [m0, m1, m2]
    # dig 0's unknown cells were carried from the reference after the loop (as _carry_reference does)
    m0[0, :2] = ref[0, :2]
    n = settle_blind_cells(ref, maps, blind, carried, [None, env1, None])
    assert np.allclose(m1[0, :3], [-0.40, -0.55, -0.40])  # in the air: the reference; dug: the envelope
    assert np.allclose(m2[0, :3], m1[0, :3]) and n == 2    # the carrying map follows
    assert m1[0, 3] == -0.02 and m2[0, 3] == -0.02         # no reference there: the envelope still bounds it


def test_a_carried_cell_keeps_the_spill_it_took_when_the_maps_settle():
    """station_fallback gives the carried cells beside a cut their share of its spill (an older trench the soil
    fell into). Settling the maps in dig order set every carried cell back to the previous map's height, and
    the share was lost: occlusion_farend.yaml's first trench read 0.0014 and 0.0010 m³ low over its carried
    cells at the last two digs, and the last dig missed by +0.0032 m³ (target 0.0029). A carried cell now keeps
    its layer over the previous map, and follows that map where settling changed it."""
    nan = np.nan
    ref = np.array([[-0.40, -0.40, -0.40]])                  # completed: cell 2 learnt late (a later view)
    m0 = np.array([[-0.40, -0.40, nan]])                    # dig 0 as fused: cell 2 unknown then
    m1 = np.array([[-0.39, -0.40, -0.50]])                  # dig 1: cell 0 carried with a 1 cm share of spill,
    blind = [np.zeros((1, 3), bool), np.array([[False, False, True]])]   # cell 1 carried, cell 2 rebuilt blind
    carried = [np.zeros((1, 3), bool), np.array([[True, True, False]])]
    layers = [np.zeros((1, 3)), np.array([[0.01, 0.0, 0.0]])]
    m0[0, 2] = ref[0, 2]                                    # carried from the completed reference
    settle_blind_cells(ref, [m0, m1], blind, carried, [None, np.array([[nan, nan, -0.50]])], layers)
    assert m1[0, 0] == pytest.approx(-0.39) and m1[0, 1] == pytest.approx(-0.40)
    assert m1[0, 2] == pytest.approx(-0.50)
    # the previous map settled lower under a carried cell: it follows, keeping its share
    m0 = np.array([[-0.40, -0.40, -0.40]])
    m1 = np.array([[-0.39, -0.40, -0.40]])
    m2 = np.array([[-0.38, -0.40, -0.40]])                  # dig 2 carried cell 0 with another 1 cm
    blind = [np.zeros((1, 3), bool), np.array([[True, False, False]]), np.zeros((1, 3), bool)]
    carried = [np.zeros((1, 3), bool), np.zeros((1, 3), bool), np.array([[True, True, True]])]
    layers = [np.zeros((1, 3)), np.zeros((1, 3)), np.array([[0.01, 0.0, 0.0]])]
    env = np.array([[-0.45, nan, nan]])                     # dig 1 passed cell 0 unseen at -0.45
    settle_blind_cells(ref, [m0, m1, m2], blind, carried, [None, env, None], layers)
    assert m1[0, 0] == pytest.approx(-0.45) and m2[0, 0] == pytest.approx(-0.44)


@pytest.fixture(scope="module")
def world():
    from sim.cycle import home_pose
    from sim.scenario import load_scenario
    from sim.world import Command, World
    w = World(load_scenario())
    w.reset(0, home_pose(w.lk))
    for _ in range(150):  # let the physics close the four-bar under a moving command
        w.step(Command(w.strokes() + np.array([0.0005, -0.0004, 0.0007]), w.ex.swing() + 0.002))
    return w


def test_the_machine_posed_from_joint_states_is_where_the_simulator_has_it(world):
    w = world
    sim_mesh = MachineModel(w.model).mesh_at(w.ex.data)
    posed = MachineModel.load().mesh(w.lk, w.ex.joint_angles(), w.ex.swing())
    assert posed.parts == sim_mesh.parts
    assert {"undercarriage", "house", "boom_a", "arm", "bucket", "side_link", "bucket_link", "bucket_cyl"} <= set(posed.parts)
    # the four-bar closed analytically agrees with the simulated closure (its equality's gap is < 0.3 mm)
    assert np.abs(posed.vertices - sim_mesh.vertices).max() < 1e-3


def test_the_self_filter_takes_the_machines_points_and_leaves_the_ground(world):
    w = world
    mesh = MachineModel.load().mesh(w.lk, w.ex.joint_angles(), w.ex.swing())
    rng = np.random.default_rng(0)
    origin = np.array([3.0, 0.0, 2.4])
    # points on the machine's surface as a camera sees them: first hits of rays aimed at its vertices
    sc = mesh.scene()
    d = mesh.vertices[rng.choice(len(mesh.vertices), 300)] - origin
    d /= np.linalg.norm(d, axis=1)[:, None]
    t = sc.cast_rays(__import__("open3d").core.Tensor(np.hstack([np.tile(origin, (300, 1)), d]).astype(np.float32)))["t_hit"].numpy()
    ok = np.isfinite(t)
    on = origin + d[ok] * (t[ok] + rng.normal(0, 0.02, ok.sum()))[:, None]   # with depth noise along the ray
    ground = np.stack([rng.uniform(0.5, 2.5, 2000), rng.uniform(-1, 1, 2000), np.full(2000, -0.4)], 1)
    # only the ground the camera can see: its line of sight clears the machine by more than the margins
    g = ground - origin
    r = np.linalg.norm(g, axis=1)
    tg = sc.cast_rays(__import__("open3d").core.Tensor(np.hstack([np.tile(origin, (len(g), 1)), g / r[:, None]]).astype(np.float32)))["t_hit"].numpy()
    dist = sc.compute_distance(__import__("open3d").core.Tensor(ground.astype(np.float32))).numpy()
    ground = ground[(tg > r + 0.2) & (dist > 0.06)]
    assert len(ground) > 1000
    mask = on_machine(np.vstack([on, ground]), origin, mesh, 0.05, 0.08)
    assert mask[:len(on)].all()
    assert not mask[len(on):].any()


def test_a_machine_point_past_its_silhouette_by_the_depth_noise_is_the_machines():
    """At a silhouette the camera's ray grazes the machine: noise along it carries the point beyond the margin
    while the ray, posed a few millimetres off, misses the machine. Such points stood 5-7 cm off the bucket in
    occlusion_opposite's reference and made 22 cells there 5-35 cm high (+2.0 L of false cut at dig 0)."""
    from perception.machine_model import PosedMesh
    v, f = box_mesh(1.0, 1.0, 1.0)                       # [0, 1] x [-0.5, 0.5] x [0, 1]
    mesh = PosedMesh(v, f, np.zeros(len(f), int), ["box"], np.zeros((1, 3)))
    origin = np.array([-3.0, 0.0, 1.01])                 # level with the top face, 1 cm above it
    u = np.array([1.0, 0.0, 0.0])                        # grazes the top face 1 cm up, never meets the box
    past = origin + u * 4.08                             # 8 cm past the far edge: 8 cm off the box
    short = origin + u * 2.92                            # 8 cm before the near edge
    far = origin + u * 4.3                               # 30 cm past: farther than the noise reaches
    p = np.vstack([past, short, far])
    assert not on_machine(p, origin, mesh, 0.05, 0.1).any()             # the ray and the margin miss them
    assert not on_machine(p, origin, mesh, 0.05, 0.01, silhouettes=True).any()  # 1 cm of noise cannot reach
    np.testing.assert_array_equal(on_machine(p, origin, mesh, 0.05, 0.1, silhouettes=True), [True, True, False])
    # per point: the noise along each ray
    np.testing.assert_array_equal(on_machine(p, origin, mesh, 0.05, np.array([0.1, 0.01, 0.1]), silhouettes=True),
                                  [True, False, False])


@pytest.mark.parametrize("margin", [0.02, 0.05])
def test_near_machine_test_is_exact(margin):
    """The self-filter's distance test, pruned per cube, marks exactly the points that the distance to every
    one of them marks: points scattered in the machine's box and in shells about its surface at the margin."""
    import open3d as o3d
    from perception.kinematics import Linkage
    from perception.machine import Machine
    from perception.machine_model import _within
    rng = np.random.default_rng(11)
    mesh = MachineModel.load().mesh(Linkage.from_machine(Machine.load()), np.radians([20.0, -60.0, -30.0]), 0.3)
    sc = mesh.scene()
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    box = rng.uniform(lo - 0.1, hi + 0.1, (60_000, 3))
    v = mesh.vertices[rng.choice(len(mesh.vertices), 20_000)]
    shell = v + rng.normal(size=v.shape) / np.sqrt(3) * margin * rng.uniform(0.8, 1.2, (len(v), 1))
    p = np.vstack([box, shell])
    exact = sc.compute_distance(o3d.core.Tensor(p.astype(np.float32))).numpy() <= margin
    assert 1000 < exact.sum() < len(p) - 1000
    np.testing.assert_array_equal(_within(sc, p, margin), exact)


def until(name):
    return tuple(STAGES[:[s.adds for s in STAGES].index(name)])


def hide_dug_cells(state, index, truth_h0, truth_h):
    """Remove the capture's points over the cells the dig lowered (as a pile in front of the camera would)."""
    g = state.region.grid
    dug = (truth_h0 - truth_h) > 0.01
    cap = next(c for c in state.captures.digs if c.index == index)
    T = state.registration[index].result.transform
    p = cap.points @ T[:3, :3].T + T[:3, 3]
    i = np.floor((p[:, 0] - g.x0) / g.cell + 0.5).astype(int)
    j = np.floor((p[:, 1] - g.y0) / g.cell + 0.5).astype(int)
    inside = (i >= 0) & (i < g.nx) & (j >= 0) & (j < g.ny)
    hide = np.zeros(len(p), bool)
    hide[inside] = dug[j[inside], i[inside]]
    cap.points = cap.points[~hide]
    return dug


def test_hidden_dug_ground_is_rebuilt_from_the_bucket_trajectory(short_run):
    d = short_run["dir"]
    st = run_pipeline(d / "recording.mcap", d / "truth.json", stages=until("occlusion"))
    H = occ_stage.true_heights(st)
    last = max(c.index for c in st.captures.digs)
    dug = hide_dug_cells(st, last, H[0], H[last + 1])
    roi = st.region.roi
    assert (dug & roi).sum() > 100
    rest = tuple(s for s in STAGES if s.kind != "output")[len(until("occlusion")):]
    for stage in rest:
        setattr(st, stage.adds, stage.fn(st))
    od = st.occlusion.digs[last]
    hidden = dug & roi
    # the cells this dig lowered were rebuilt from its path; those earlier digs lowered keep the earlier map
    this_dig = hidden & ((H[last] - H[last + 1]) > 0.01)
    assert this_dig.sum() > 100
    assert (od.labels[this_dig] == REBUILT).mean() > 0.9
    assert (od.labels[hidden] != UNKNOWN).all()
    t = st.occlusion_truth[last]
    assert t["occluded_dug_cells_empty"] == 0
    assert OCCLUDED_VOLUME.within(t["volume_deviation_m3"], 0.0), t
    # and the dig's accumulated ground volume stays within the unoccluded target
    est = st.ground.digs[last].volume.net_m3
    truth = st.truth_of(last).ground_volume_truth_m3
    assert abs(est - truth) <= GROUND_VOLUME.tolerance(truth), (est, truth)


def without_topic(src: Path, dst: Path, topic: str | set[str]) -> Path:
    """A copy of an MCAP recording without one topic, or a set of them (its metadata kept)."""
    drop = {topic} if isinstance(topic, str) else set(topic)
    with open(src, "rb") as f, open(dst, "wb") as g:
        r = make_reader(f)
        w = Writer(g)
        w.start(profile="ros2", library="test")
        schemas, channels = {}, {}
        summary = r.get_summary()
        for m in r.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for sch, ch, msg in r.iter_messages():
            if ch.topic in drop:
                continue
            if sch.id not in schemas:
                schemas[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
            if ch.id not in channels:
                channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding, schemas[sch.id], ch.metadata)
            w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
        assert summary is not None
    return dst


def test_without_joint_states_hidden_cells_stay_unknown_with_a_note(short_run, tmp_path):
    d = short_run["dir"]
    # no proprioception at all: neither the joint states nor the link chain they publish on /tf
    rec = without_topic(d / "recording.mcap", tmp_path / "no_joints.mcap", {JOINT_STATES, TF})
    st = run_pipeline(rec, None, stages=until("occlusion"))
    assert st.captures.joints is None
    H = np.asarray(np.load(d / "truth_terrain.npz")["height"])
    st.truth_path = d / "truth.json"
    Ht = occ_stage.true_heights(st)
    st.truth_path = None
    last = max(c.index for c in st.captures.digs)
    dug = hide_dug_cells(st, last, Ht[0], Ht[last + 1])
    st.occlusion = occ_stage.occlusion(st)
    assert "no joint states" in st.occlusion.note
    assert "no self-filter" in st.captures.self_filter_note
    od = st.occlusion.digs[last]
    assert (od.labels[dug & st.region.roi] != REBUILT).all()
    assert (od.labels[dug & st.region.roi] == UNKNOWN).mean() > 0.9
    assert H.shape[0] == len(st.captures.digs) + 1
    # the whole run goes on without them: the bucket and the force index say why they have no number
    from pipeline.metrics import metrics_dict
    m = metrics_dict(run_pipeline(rec, None, out=tmp_path / "out"))
    assert "no joint states" in m["occlusion"]["note"] and (tmp_path / "out" / "report.md").is_file()
    assert all(d["bucket_volume_m3"] is None and "joint states" in d["bucket_note"] for d in m["digs"])
    assert all(d["force_index_n"] is None and JOINT_STATES in d["force_note"] for d in m["digs"])


def test_a_patch_no_view_showed_takes_the_plane_of_the_ground_around_it_not_the_pile_beside_it():
    from perception.heightmap import HeightGrid
    from perception.occlusion import plane_fill
    g = Grid.covering(0.0, 1.0, 0.0, 1.0, 0.02)
    X, Y = g.centres()
    rng = np.random.default_rng(3)
    true = -0.4 + 0.05 * X - 0.02 * Y + rng.normal(0, 0.002, X.shape)
    z = true.copy()
    pile = np.hypot(X - 0.25, Y - 0.5) < 0.15
    z[pile] += 0.3 - 2.0 * np.hypot(X - 0.25, Y - 0.5)[pile]      # the pile's visible face
    hidden = (X > 0.42) & (X < 0.7) & (np.abs(Y - 0.5) < 0.2)     # its shadow
    mean = np.where(hidden, np.nan, z)
    hg = HeightGrid(g, mean, np.where(hidden, 0, 5), np.where(hidden, np.nan, 1e-6))
    done = plane_fill(hg, hidden, ~hidden)
    assert done[hidden].all()
    assert np.abs(hg.mean[hidden] - true[hidden]).max() < 0.01
    assert hg.filled[hidden].all() and not hg.filled[~hidden].any()


def test_a_patch_inside_a_raised_layer_takes_the_layers_level_not_the_base_around_it():
    """The parked bucket hid most of a raised 0.12 m soil layer (held-out z5, on natural ground 1; the first dig
    cut it before any other view saw it). Its reference grid round the patch is a fixture (2 cm cells, the
    truth beside it). The ring round the patch is mostly base beyond the layer's narrow rim: the robust plane
    dropped the rim as outliers and called the rest one surface, so the patch took the base's level, 0.11 m
    under the truth (every dig -17 L). A fit that drops over a quarter of its ring is no one surface: the patch
    takes the layer's level (within 5 mm on average)."""
    from pathlib import Path
    from perception.heightmap import HeightGrid
    from perception.occlusion import plane_fill
    f = np.load(Path(__file__).parent / "fixtures" / "occlusion_raised_patch.npz")
    z, patch, true = f["z"].astype(float), f["patch"], f["true"].astype(float)
    g = Grid(float(f["x0"]), float(f["y0"]), float(f["cell"]), z.shape[1], z.shape[0])
    known = np.isfinite(z)
    hg = HeightGrid(g, z.copy(), np.where(known, 5, 0), np.where(known, 1e-6, np.nan))
    assert plane_fill(hg, patch, known)[patch].all()
    assert np.nanmedian(true[~patch]) < true[patch].mean() - 0.1          # the layer stands over the base
    assert abs(float(np.mean(hg.mean[patch] - true[patch]))) < 0.005


def test_a_patch_the_machine_hid_takes_the_surface_through_all_the_ground_around_it():
    """A camera over the parked arm (boomview, held out): the terrain hides nothing there, so the ground on the
    near side is ground like the far side's. Before, the far side's plane alone, extrapolated over a patch on
    ground rising towards the camera, read 9.6 mm low over 408 cells the bucket then dug (-1.6 L)."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import plane_fill, terrain_hides
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
    g = Grid.covering(0.6, 2.4, -0.8, 0.8, 0.02)
    X, Y = g.centres()
    true = -0.4 - 0.12 * (X - 1.3) ** 2 - 0.06 * Y ** 2 + 0.02 * Y
    origin = np.array([0.4, 0.9, 1.0])
    cam = CameraModel(origin, optical_frame(origin, np.array([1.5, 0.0, -0.4]), 0.0), K, 640, 360)
    patch = (np.abs(X - 1.45) < 0.12) & (np.abs(Y - 0.05) < 0.13)
    raw = HeightGrid(g, np.where(patch, np.nan, true), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    assert not terrain_hides(raw, patch, cam, true[patch], tol_m=0.08).any()

    def fill(hides):
        ref = HeightGrid(g, raw.mean.copy(), raw.count.copy(), raw.var.copy())
        labels = np.where(patch, UNKNOWN, 0)
        occ_stage._plane_cells(ref, labels, np.ones(patch.shape, bool), None, cam, hides)
        return ref.mean[patch] - true[patch]
    err = fill(lambda cells, z: terrain_hides(raw, cells, cam, z, tol_m=0.08))
    assert np.abs(err).max() < 0.001
    assert np.abs(fill(None)).max() > 0.005          # the far side's plane alone, as before
    whole = HeightGrid(g, raw.mean.copy(), raw.count.copy(), raw.var.copy())
    plane_fill(whole, patch, ~patch)
    assert np.abs(whole.mean[patch] - true[patch]).mean() > 0.005   # a plane through a ring around a crest


def test_the_ground_behind_a_raised_layers_step_takes_the_plane_of_the_ground_beyond_it():
    """A camera diagonal to a raised 0.2 m layer (pile3, held out): the step's top is farther from the camera
    than much of the shadow behind it, so the ring beyond the shadow by distance held the top, and the plane
    of the base ground behind the step rose to it: +80 mm over 332 cells, and the bucket's pass over 80 of
    them 'cut' +2.0 L that was never there. The far side is what lies behind the shadow along the sight lines."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import behind_patch, terrain_hides
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
    g = Grid.covering(1.0, 2.6, -0.4, 1.2, 0.02)
    X, Y = g.centres()
    z = -0.4 + 0.01 * np.sin(3 * X) * np.cos(2 * Y)
    z = np.where((X > 1.75) & (X < 2.45) & (Y > 0.05) & (Y < 0.8), z + 0.2, z)
    origin = np.array([3.55, -1.95, 0.55])
    cam = CameraModel(origin, optical_frame(origin, np.array([2.05, 0.0, -0.45]), 0.0), K, 640, 360)
    everywhere = np.ones(z.shape, bool)
    surface = HeightGrid(g, z.copy(), np.full(z.shape, 4), np.full(z.shape, 1e-6))
    shadow = terrain_hides(surface, everywhere, cam, z.ravel(), tol_m=0.08).reshape(z.shape)
    roi = (X > 1.3) & (X < 2.5) & (Y > -0.3) & (Y < 0.78)
    patch = shadow & roi
    assert patch.sum() > 200 and (X[patch] < 1.76).mean() > 0.9      # behind the step at x = 1.75
    raw = HeightGrid(g, np.where(shadow, np.nan, z), np.where(shadow, 0, 4), np.where(shadow, np.nan, 1e-6))
    ref = HeightGrid(g, raw.mean.copy(), raw.count.copy(), raw.var.copy())
    labels = np.where(shadow, UNKNOWN, 0)
    occ_stage._plane_cells(ref, labels, roi, None, cam,
                           lambda cells, zz: terrain_hides(raw, cells, cam, zz, tol_m=0.08))
    assert np.abs(ref.mean[patch] - z[patch]).max() < 0.01
    # the ground behind the shadow along the sight lines is the base, none of the layer's top
    beyond = behind_patch(g, ~shadow & ~patch, patch, origin[:2], 0.3)
    assert beyond.sum() > 50 and (z[beyond] < -0.35).all()


def test_a_patch_with_a_pile_rising_behind_it_does_not_take_the_piles_flank_extrapolated():
    """occlusion_opposite (as this machine simulates it): the parked bucket hid a strip of the reference along
    dig 0's far rim; behind it along the sight lines the ring held the spoil pile's flank rising away, and its
    plane, extrapolated over the strip, stood 82 mm under the ground (and the terrain hid the strip at that
    height, so it was taken as the terrain's shadow): -1.25 L in the reference, digs 1-3 read -2.6 ... -3.3 L
    with the cut's cells below. A far side whose plane dives, over the patch, ONE_SURFACE_M under the whole
    ring's low level is not the ground going on: the ring round the patch gives it."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import plane_fill, terrain_hides
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
    g = Grid.covering(1.4, 2.5, -1.3, 0.1, 0.02)
    X, Y = g.centres()
    rng = np.random.default_rng(3)
    z = -0.4 + 0.003 * rng.standard_normal(X.shape)
    r = np.hypot(X - 1.95, Y + 1.55)
    z = np.maximum(z, -0.4 + 0.5 * (1 - r / 0.68))                    # the pile behind, its foot at y = -0.87
    origin = np.array([1.9, 3.0, 0.9])
    cam = CameraModel(origin, optical_frame(origin, np.array([1.9, -0.5, -0.4]), 0.0), K, 640, 360)
    patch = (X > 1.93) & (X < 2.05) & (Y > -0.81) & (Y < -0.59)
    raw = HeightGrid(g, np.where(patch, np.nan, z), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    for hides in (None, lambda cells, zz: terrain_hides(raw, cells, cam, zz, tol_m=0.08)):
        hg = HeightGrid(g, raw.mean.copy(), raw.count.copy(), raw.var.copy())
        assert plane_fill(hg, patch, ~patch, far_from=origin[:2], hides=hides)[patch].all()
        err = hg.mean[patch] - z[patch]      # the ring's plane: the pile's foot in it tilts it by a few mm
        assert abs(err.mean()) < 0.006 and np.abs(err).max() < 0.015, (err.mean(), np.abs(err).max())
    # a step's shadow with only a row or two of the base known behind it (under a tenth of the ring, whose low
    # level is then the step's top): the far side is as low as its own cells, and is kept
    g2 = Grid.covering(0.0, 1.2, 0.0, 1.2, 0.02)
    X2, Y2 = g2.centres()
    z2 = np.where(Y2 > 0.7, 0.10, 0.0) + 0.002 * rng.standard_normal(X2.shape)   # the step at y = 0.7
    shade = (Y2 > 0.6) & (Y2 < 0.7)
    for rows in (1, 2, 15):
        known = ~shade & (Y2 > 0.6 - 0.02 * rows)
        hg = HeightGrid(g2, np.where(known, z2, np.nan), np.where(known, 4, 0), np.full(X2.shape, 1e-6))
        plane_fill(hg, shade, known, far_from=np.array([0.6, 5.0]),
                   hides=lambda cells, zz: np.ones(int(cells.sum()), bool))
        assert abs(np.mean(hg.mean[shade] - z2[shade])) < 0.005, (rows, np.mean(hg.mean[shade] - z2[shade]))


def test_a_strip_between_two_raised_layers_takes_the_level_of_the_ground_nearest_it():
    """Held-out 5D layout e: a 3-cell strip of base ground between two raised layers 0.25 m apart, in the
    shadow of the camera-side layer's step. The 0.3 m ring behind it held the other layer's top too, and its
    plane through both levels read 61 mm low; with every ring taken as one surface (no step test) it reads ~90 mm
    low here."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import terrain_hides
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
    g = Grid.covering(0.8, 2.8, -0.6, 0.6, 0.02)
    X, Y = g.centres()
    z = -0.4 + 0.005 * np.sin(4 * X + 1.0) * np.cos(3 * Y)
    z = np.where(((X > 1.1) & (X < 1.7) | (X > 1.95) & (X < 2.5)) & (np.abs(Y) < 0.3), z + 0.2, z)
    origin = np.array([3.0, 0.0, 0.8])
    cam = CameraModel(origin, optical_frame(origin, np.array([1.8, 0.0, -0.4]), 0.0), K, 640, 360)
    patch = (X > 1.89) & (X < 1.95) & (np.abs(Y) < 0.25)
    raw = HeightGrid(g, np.where(patch, np.nan, z), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    assert terrain_hides(raw, patch, cam, z[patch], tol_m=0.08).all()
    ref = HeightGrid(g, raw.mean.copy(), raw.count.copy(), raw.var.copy())
    occ_stage._plane_cells(ref, np.where(patch, UNKNOWN, 0), np.ones(patch.shape, bool), None, cam,
                           lambda cells, zz: terrain_hides(raw, cells, cam, zz, tol_m=0.08))
    assert np.abs(ref.mean[patch] - z[patch]).max() < 0.005


def test_a_noisy_capture_is_no_step_and_keeps_the_whole_ring():
    """One stereo frame at 0.2 px of disparity noise reads ~20 mm rms per cell (a sweep's tiny run): no ring is
    within ONE_SURFACE_M of a plane, yet there is no step. Judged by that alone, the fit narrowed to a ring
    of 12 cells, whose plane extrapolated -68 mm over the patch (the dig's error -1.5 -> -2.9 L). The ring's own
    cell-to-cell noise (cell_noise) tells noise from a step."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import cell_noise, terrain_hides
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
    g = Grid.covering(0.6, 2.4, -0.8, 0.8, 0.02)
    X, Y = g.centres()
    true = -0.4 + 0.03 * X - 0.02 * Y
    z = true + np.random.default_rng(11).normal(0.0, 0.02, X.shape)
    origin = np.array([3.2, 0.4, 0.6])
    cam = CameraModel(origin, optical_frame(origin, np.array([1.5, 0.0, -0.4]), 0.0), K, 640, 360)
    patch = (np.abs(X - 1.45) < 0.1) & (np.abs(Y - 0.05) < 0.1)
    raw = HeightGrid(g, np.where(patch, np.nan, z), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    assert cell_noise(raw.mean, ~patch) == pytest.approx(0.02, rel=0.1)
    ref = HeightGrid(g, raw.mean.copy(), raw.count.copy(), raw.var.copy())
    occ_stage._plane_cells(ref, np.where(patch, UNKNOWN, 0), np.ones(patch.shape, bool), None, cam,
                           lambda cells, zz: terrain_hides(raw, cells, cam, zz, tol_m=0.08))
    assert np.abs(ref.mean[patch] - true[patch]).max() < 0.006     # the 0.3 m ring's mean of ~1000 cells


def test_a_dropout_strip_at_the_foot_of_a_raised_face_takes_the_level_in_front_of_it():
    """A strip the camera did not see at the foot of a raised layer's face, on its side: the terrain does not
    hide it, and its ring holds both levels (a step). The ground in front of it goes on under it; the layer's
    top behind it would put it 0.2 m high."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import terrain_hides
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
    g = Grid.covering(0.8, 2.8, -0.6, 0.6, 0.02)
    X, Y = g.centres()
    z = -0.4 + 0.004 * np.sin(5 * X) * np.cos(4 * Y)
    z = np.where((X > 1.95) & (np.abs(Y) < 0.4), z + 0.2, z)
    origin = np.array([0.5, 0.0, 0.9])
    cam = CameraModel(origin, optical_frame(origin, np.array([2.0, 0.0, -0.4]), 0.0), K, 640, 360)
    patch = (X > 1.87) & (X < 1.95) & (np.abs(Y) < 0.2)
    raw = HeightGrid(g, np.where(patch, np.nan, z), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    assert not terrain_hides(raw, patch, cam, z[patch], tol_m=0.08).any()
    ref = HeightGrid(g, raw.mean.copy(), raw.count.copy(), raw.var.copy())
    occ_stage._plane_cells(ref, np.where(patch, UNKNOWN, 0), np.ones(patch.shape, bool), None, cam,
                           lambda cells, zz: terrain_hides(raw, cells, cam, zz, tol_m=0.08))
    assert np.abs(ref.mean[patch] - z[patch]).max() < 0.005


def test_a_patch_fit_never_extrapolates_from_a_ring_on_one_side_or_on_one_line():
    """A quadric through a ring on one side of a patch (the region's edge beyond it) extrapolates without bound
    (234 mm over flat ground): it is taken only where the ring encloses the patch. A ring on one line tells no
    slope across it: its plane is its median (a minimum-norm fit in absolute coordinates invented 160 mm)."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import plane_fill
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 179.5], [0, 0, 1]])
    g = Grid.covering(0.0, 1.0, 0.0, 1.0, 0.02)
    X, Y = g.centres()
    z = -0.4 + np.random.default_rng(0).normal(0, 0.003, X.shape)
    patch = Y < 0.9
    origin = np.array([0.5, -3.0, 1.0])
    cam = CameraModel(origin, optical_frame(origin, np.array([0.5, 0.5, -0.4]), 0.0), K, 640, 360)
    hg = HeightGrid(g, np.where(patch, np.nan, z), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    assert plane_fill(hg, patch, ~patch, far_from=cam.origin[:2], hides=lambda c, zz: np.zeros(int(c.sum()), bool))[
        patch].all()
    assert np.abs(hg.mean[patch] + 0.4).max() < 0.005
    g = Grid.covering(0.0, 1.0, 1.0, 2.0, 0.02)
    _, Y = g.centres()
    patch = Y < 1.99
    hg = HeightGrid(g, np.where(patch, np.nan, -0.4), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    plane_fill(hg, patch, ~patch)
    assert np.abs(hg.mean[patch] + 0.4).max() < 1e-9


def test_cell_noise_is_the_noise_not_the_slope_nor_a_step():
    from perception.occlusion import cell_noise
    g = Grid.covering(0.0, 1.0, 0.0, 1.0, 0.02)
    X, Y = g.centres()
    everywhere = np.ones(X.shape, bool)
    assert cell_noise(1.0 * X - 0.5 * Y, everywhere) < 1e-9        # a steady slope differs steadily
    noisy = 0.3 * X + np.random.default_rng(5).normal(0.0, 0.004, X.shape)
    assert cell_noise(noisy, everywhere) == pytest.approx(0.004, rel=0.1)
    assert cell_noise(noisy + np.where(X > 0.5, 0.2, 0.0), everywhere) == pytest.approx(0.004, rel=0.15)
    assert cell_noise(noisy, np.zeros(X.shape, bool)) == 0.0


def test_a_cells_footprint_in_the_image_is_its_projected_area():
    h, f, cell = 2.0, 300.0, 0.02
    origin = np.array([0.0, 0.0, h])
    K = np.array([[f, 0, 319.5], [0, f, 179.5], [0, 0, 1]])
    down = CameraModel(origin, optical_frame(origin, np.array([0.0, 0.0, 0.0]), 0.0), K, 640, 360)
    below = np.array([[0.0, 0.0, 0.0]])
    assert down.footprint_px(below, cell)[0] == pytest.approx((f * cell / h) ** 2, rel=1e-6)
    # seen at a grazing angle a cell covers less of the image: its projected solid angle, sin(e) A / r^2
    low = np.array([0.0, 0.0, 0.2])
    ahead = CameraModel(low, optical_frame(low, np.array([3.0, 0.0, 0.0]), 0.0), K, 640, 360)
    r = np.hypot(3.0, 0.2)
    assert ahead.footprint_px(np.array([[3.0, 0.0, 0.0]]), cell)[0] == pytest.approx(
        cell ** 2 * (0.2 / r) / r ** 2 * f * f, rel=0.02)
    assert ahead.footprint_px(np.array([[-3.0, 0.0, 0.0]]), cell)[0] == 0.0          # behind the camera
    assert np.isinf(CameraModel(low, ahead.R, None, None, None).footprint_px(below, cell)).all()


@pytest.mark.parametrize("focal_px, lowered", [(300.0, False), (3000.0, True)])
def test_the_sight_line_lowers_an_unseen_patch_only_where_the_camera_would_have_sampled_it(focal_px, lowered):
    """A camera 0.2 m above flat ground, 3 m away: its cells cover 0.27 px² at 300 px of focal length. A patch
    that no pixel sampled there was hidden by nothing, yet the sight line over its nearer rim took its far end
    14 mm under the ground (side_low_layer, held out: cells of the reference plane 28 mm low where the bucket
    later cut, -0.0084 m³). At 3000 px the same cells cover 27 px²: unseen, they must lie below that line."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import PLANE, shadow_ceiling
    g = Grid.covering(2.4, 3.6, -0.4, 0.4, 0.02)
    X, Y = g.centres()
    patch = (np.abs(X - 3.0) < 0.1) & (np.abs(Y) < 0.1)
    origin = np.array([0.0, 0.0, 0.2])
    K = np.array([[focal_px, 0, 319.5], [0, focal_px, 179.5], [0, 0, 1]])
    cam = CameraModel(origin, optical_frame(origin, np.array([3.0, 0.0, 0.0]), 0.0), K, 640, 360)
    mean = np.where(patch, np.nan, 0.0)
    raw = HeightGrid(g, mean.copy(), np.where(patch, 0, 4), np.where(patch, np.nan, 1e-6))
    ref = HeightGrid(g, mean.copy(), raw.count.copy(), raw.var.copy())
    labels = np.where(patch, UNKNOWN, 0)
    roi = np.ones(patch.shape, bool)
    near = [(np.array([[0.1, -2, 0], [2.41, -2, 0], [2.41, 2, 0], [0.1, 2, 0]], float),
             np.array([[0, 1, 2], [0, 2, 3]]))]            # the ground between the camera and the grid
    occ_stage._plane_cells(ref, labels, roi, lambda cells, z: shadow_ceiling(raw, cells, cam, z, near, tol_m=0.08),
                           cam)
    assert (labels[patch] == PLANE).all()
    # without the ground in front nothing hides these cells at any depth: no sight line bounds them
    assert np.allclose(shadow_ceiling(raw, patch, cam, np.zeros(patch.sum()), tol_m=0.08), 0.0)
    far = patch & (X > 3.06)
    if lowered:   # under the line over the patch's near rim, 0.2 m over 3 m: 4 mm at 0.06 m behind it
        assert ref.mean[far].max() < -0.003 and ref.mean[patch].min() > -0.02
    else:
        assert np.abs(ref.mean[patch]).max() < 1e-6


def test_soil_fallen_behind_the_bucket_is_added_to_the_rebuilt_floor_as_the_seen_floor_shows_it():
    from perception.heightmap import HeightGrid
    from perception.occlusion import SEEN, add_fallback
    g = Grid.covering(0.0, 1.0, 0.0, 0.4, 0.02)
    X, _ = g.centres()
    prev = np.zeros(X.shape)
    env = np.full(X.shape, -0.12)               # the bucket's lowest pass
    floor = env + 0.015                          # 15 mm fell back
    labels = np.where(X < 0.5, SEEN, REBUILT).astype(np.int8)
    far = X > 0.8                                # a second hidden patch, beyond seen cells the bucket never cut
    labels[(X > 0.7) & ~far] = SEEN
    env[(X > 0.7) & ~far] = np.nan
    mean = np.where(labels == SEEN, np.where(np.isfinite(env), floor, 0.0), env)
    mean[far] = -0.12
    env[far] = -0.12
    fused = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    layer = add_fallback(fused, labels, prev, env, radius_cells=5)
    near = (labels == REBUILT) & (X < 0.7)
    assert np.allclose(fused.mean[near], floor[near], atol=1e-9) and np.allclose(layer[near], 0.015)
    # no seen cut cell within the radius of the far patch: it stays on the envelope
    assert np.allclose(fused.mean[far], -0.12) and not layer[far].any()


def _trench_along_x(layer_of_x):
    """A trench dug along -x (the bucket's path from x = 0.9 to 0.1 m) over a 2 cm grid, its fallen-back layer
    a function of x: (grid, X, Y, prev, env, true floor, tip path (K,2))."""
    g = Grid.covering(0.0, 1.0, -0.3, 0.3, 0.02)
    X, Y = g.centres()
    prev = np.zeros(X.shape)
    env = np.where((np.abs(Y) < 0.2) & (X > 0.1) & (X < 0.9), -0.15, np.nan)
    floor = np.where(np.isfinite(env), env + layer_of_x(X), 0.0)
    tip = np.stack([np.linspace(0.9, 0.1, 200), np.zeros(200)], 1)
    return g, X, Y, prev, env, floor, tip


def test_the_fallen_back_layer_is_taken_from_seen_cells_cut_at_the_same_station_of_the_path():
    """A bucket spills once it is full, so the layer changes along its path and not across it: seen from the
    side (one half of the trench's width seen over its whole length) each hidden cell takes the layer of the seen
    cells cut at its station. The median within a radius (add_fallback) mixes stations: with seen cells only at
    the path's end (a camera looking along the trench), it gives the whole hidden floor the end's layer."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import SEEN, add_fallback, path_stations, station_fallback
    g, X, Y, prev, env, floor, tip = _trench_along_x(lambda x: 0.06 * x)   # 6 mm at the end .. 54 mm at the start
    cut = np.isfinite(env)
    st = path_stations(g, cut, tip, 0.04)
    labels = np.where(cut & (Y < 0.0), REBUILT, SEEN).astype(np.int8)
    fused = HeightGrid(g, np.where(labels == SEEN, floor, env), np.ones(X.shape), np.zeros(X.shape))
    # as much again of the spill landed beyond the trench (a seen station's layer is capped at the spill spread
    # over the cut)
    spill = 2 * float((floor - env)[cut].sum() * g.cell ** 2)
    station_fallback(fused, labels, prev, env, st, spill_m3=spill, ring_cells=5)
    hidden = labels == REBUILT
    inner = hidden & (X > 0.15) & (X < 0.85)    # (the end stations' seen cells are all on the cut's edge)
    assert np.abs(fused.mean[inner] - floor[inner]).max() < 0.06 * 0.04 + 1e-9   # within one station's change
    # a camera at the path's end: the seen cut cells are the last 0.2 m, where the layer is thickest; the rest
    # of the floor is hidden
    g, X, Y, prev, env, floor, tip = _trench_along_x(lambda x: 0.006 + 0.06 * (1.0 - x))
    labels = np.where(cut & (X > 0.3), REBUILT, SEEN).astype(np.int8)
    mean = np.where(labels == SEEN, floor, env)
    by_radius = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    add_fallback(by_radius, labels, prev, env, radius_cells=5)
    hidden = labels == REBUILT
    spill = float((floor - env)[cut].sum() * g.cell ** 2)    # here all of it fell back into the trench
    by_station = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    station_fallback(by_station, labels, prev, env, st, spill_m3=spill, ring_cells=5)
    err_radius = float((by_radius.mean - floor)[hidden].mean())
    err_station = float((by_station.mean - floor)[hidden].mean())
    assert err_radius > 0.015                      # the end's 48-60 mm given to a floor that holds 12-48 mm
    assert abs(err_station) < 0.002                # the hidden stations share the rest of the spill


def test_stations_no_camera_saw_take_the_rest_of_the_spill():
    from perception.heightmap import HeightGrid
    from perception.occlusion import CARRIED, SEEN, path_stations, station_fallback
    from scipy.ndimage import binary_dilation
    g, X, Y, prev, env, floor, tip = _trench_along_x(lambda x: np.full(x.shape, 0.02))
    cut = np.isfinite(env)
    A = g.cell ** 2
    st = path_stations(g, cut, tip, 0.04)
    labels = np.where(cut & (X > 0.5), REBUILT, SEEN).astype(np.int8)
    hidden = labels == REBUILT
    spill = float((floor - env)[cut].sum() * A)               # all of it fell back into the trench
    mean = np.where(labels == SEEN, floor, env)
    fused = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    layer = station_fallback(fused, labels, prev, env, st, spill, ring_cells=3)
    assert np.allclose(layer[hidden], 0.02) and np.allclose(fused.mean[hidden], floor[hidden])
    # unseen uncut ground beside the hidden half (carried): the spill landed there too, by as much per cell
    beside = ~cut & (np.abs(Y) < 0.26) & (X > 0.5)
    labels[beside] = CARRIED
    n_beside = int((beside & binary_dilation(cut, iterations=3)).sum())
    truth_beside = n_beside * 0.02 * A
    fused = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    layer = station_fallback(fused, labels, prev, env, st, spill + truth_beside, ring_cells=3)
    assert np.allclose(layer[hidden], 0.02)                   # the beside cells took their share of the spill
    near = beside & binary_dilation(cut, iterations=3)        # and hold it over the previous map (carried)
    assert np.allclose(fused.mean[near], prev[near] + 0.02) and np.allclose(layer[near], 0.02)
    assert np.allclose(fused.mean[beside & ~near], prev[beside & ~near])
    # cells the previous map did not know yet (keep) are not raised; the rest goes to the others
    keep = hidden & (X > 0.8)
    fused = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    layer = station_fallback(fused, labels, prev, env, st, spill + truth_beside, ring_cells=3, keep=keep)
    assert not layer[keep].any() and np.allclose(fused.mean[keep], env[keep])
    assert (layer[hidden & ~keep] > 0.02).all()
    # a bucket that did not overflow leaves nothing
    fused0 = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    assert not station_fallback(fused0, labels, prev, env, st, 0.0, 3).any()
    assert np.array_equal(fused0.mean, mean, equal_nan=True)
    # no station at all (no path): every hidden cell is unresolved, none is one big station
    fused1 = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    layer = station_fallback(fused1, labels, prev, env, np.full(X.shape, -1), spill + truth_beside, 3)
    assert np.allclose(layer[hidden], 0.02)


def test_station_spills_fill_the_bucket_first():
    """Each station's swept loose volume fills the bucket in path order; what a station adds beyond the heaped
    capacity spills there: none before the bucket is full, the overflow's sum is the dig's spill."""
    from perception.occlusion import overflow_m3, path_stations, station_spills, swept_loose_m3
    g, X, Y, prev, env, _, tip = _trench_along_x(lambda x: np.zeros(x.shape))
    A = g.cell ** 2
    swept = swept_loose_m3(prev, env, A, 0.25)
    assert np.isclose(swept.sum(), np.isfinite(env).sum() * 0.15 * 1.25 * A) and not swept[~np.isfinite(env)].any()
    st = path_stations(g, swept > 0, tip, 0.04)
    cap = 0.6 * swept.sum()
    got = station_spills(swept, st, cap)
    order = sorted(got)
    vol = np.array([swept[st == b].sum() for b in order])
    full = np.cumsum(vol) > cap
    spilled = np.array([got[b] for b in order])
    assert not spilled[~full][:-1].any() and np.isclose(spilled.sum(), overflow_m3(prev, env, A, cap, 0.25)[0])
    assert np.allclose(spilled[full][1:], vol[full][1:])       # once full, every later station spills its all
    assert np.mean(X[st == order[0]]) > np.mean(X[st == order[-1]])   # the path runs from x = 0.9 to 0.1
    assert not any(station_spills(swept, st, 2 * swept.sum()).values())
    assert station_spills(swept, np.full(st.shape, -1), 0.0) == {}


def test_the_rest_goes_to_the_hidden_stations_by_what_each_spilled():
    """spilled_at: the hidden stations share the rest of the spill in proportion to what the bucket spilled at
    each (none at the path's first stations, before it was full); without it, or with nothing spilled at any
    hidden station, evenly."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import SEEN, path_stations, station_fallback, station_spills, swept_loose_m3
    g, X, Y, prev, env, floor, tip = _trench_along_x(lambda x: np.zeros(x.shape))
    A = g.cell ** 2
    cut = np.isfinite(env)
    st = path_stations(g, cut, tip, 0.04)
    labels = np.where(cut, REBUILT, SEEN).astype(np.int8)          # all of the cut hidden
    swept = swept_loose_m3(prev, env, A, 0.3)
    at = station_spills(swept, st, 0.5 * swept.sum())
    spill = sum(at.values()) / 3                                   # the rest landed beyond the trench
    ground = np.where(cut, env, prev)
    fused = HeightGrid(g, ground.copy(), np.ones(X.shape), np.zeros(X.shape))
    layer = station_fallback(fused, labels, prev, env, st, spill, ring_cells=3, spilled_at=at)
    first = cut & (X > 0.55)                                       # the first half of the path: filling
    assert not layer[first].any() and np.isclose(layer[cut].sum() * A, spill)
    assert np.allclose(layer[cut & (X < 0.45)], 0.15 * 1.3 / 3)  # then each station spills what it swept
    even = station_fallback(HeightGrid(g, ground.copy(), np.ones(X.shape), np.zeros(X.shape)), labels, prev, env, st,
                            spill, ring_cells=3)
    assert np.allclose(even[cut], even[cut][0]) and np.isclose(even[cut].sum() * A, spill)
    none = {b: 0.0 for b in at}
    flat = station_fallback(HeightGrid(g, ground.copy(), np.ones(X.shape), np.zeros(X.shape)), labels, prev, env, st,
                            spill, ring_cells=3, spilled_at=none)
    assert np.allclose(flat[cut], even[cut])


def test_seen_stations_never_hold_more_than_the_spill_left():
    """A low side view of a trench dug again in place: its few seen cells read the walls, 80 mm over the
    lowest pass, where the bucket spilled 20 mm over the cut. Each seen station's layer is capped at the spill
    spread over the cut, and all of them together at the spill less what the camera measured."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import SEEN, path_stations, station_fallback
    g, X, Y, prev, env, floor, tip = _trench_along_x(lambda x: np.zeros(x.shape))
    A = g.cell ** 2
    cut = np.isfinite(env)
    st = path_stations(g, cut, tip, 0.04)
    seen = cut & (np.abs(Y - 0.1) < 0.021)                           # three rows of cells along the trench
    labels = np.where(cut & ~seen, REBUILT, SEEN).astype(np.int8)
    mean = np.where(seen, env + 0.08, np.where(cut, env, prev))
    spill = 0.02 * float(cut.sum()) * A
    fused = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    layer = station_fallback(fused, labels, prev, env, st, spill, ring_cells=3)
    hidden = labels == REBUILT
    measured = float((mean - env)[seen & (X > 0.13) & (X < 0.87)].sum() * A)   # (the ends' cells: their wall)
    inner = hidden & (X > 0.15) & (X < 0.85)
    assert layer[hidden].sum() * A + measured <= spill + 1e-12      # uncapped 20 mm each: 2.2x the spill left
    assert np.allclose(layer[inner], layer[inner][0]) and 0.005 < layer[inner][0] < 0.02


def test_loose_soil_a_later_pass_digs_does_not_swell_again():
    from perception.occlusion import overflow_m3
    g = Grid.covering(0.0, 0.2, 0.0, 0.2, 0.02)
    prev = np.zeros(g.centres()[0].shape)
    env = np.full(prev.shape, -0.10)
    A, n = g.cell ** 2, prev.size
    spill, area = overflow_m3(prev, env, A, capacity_m3=0.0, swell=0.3)
    assert np.isclose(spill, 0.10 * 1.3 * A * n) and np.isclose(area, A * n)
    loose = np.full(prev.shape, 0.04)                             # the top 4 cm fell back there on an earlier pass
    spill, _ = overflow_m3(prev, env, A, 0.0, 0.3, loose=loose)
    assert np.isclose(spill, (0.06 * 1.3 + 0.04) * A * n)
    spill, _ = overflow_m3(prev, env, A, 0.0, 0.3, loose=np.full(prev.shape, 0.5))  # never more than was dug
    assert np.isclose(spill, 0.10 * A * n)


def test_path_stations_follow_the_path_even_where_it_doubles_back():
    from perception.occlusion import path_stations
    g = Grid.covering(0.0, 1.0, 0.0, 0.2, 0.02)
    X, _ = g.centres()
    tip = np.stack([np.linspace(1.0, 0.0, 101), np.full(101, 0.1)], 1)   # the drag runs towards -x
    st = path_stations(g, np.ones(X.shape, bool), tip, 0.1)
    assert st[X > 0.95].max() == 0 and st[X < 0.05].min() == 9
    assert (np.diff(st[0]) <= 0).all()                        # stations grow along the path, not along +x
    # the curl brings the tip back over the drag's last 0.3 m: the stations stay the drag's
    back = np.stack([np.linspace(0.0, 0.3, 31), np.full(31, 0.1)], 1)
    assert np.array_equal(path_stations(g, np.ones(X.shape, bool), np.vstack([tip, back]), 0.1), st)
    bad = np.vstack([tip, [[np.nan, np.nan]]])               # an unreadable sample is left out
    assert np.array_equal(path_stations(g, np.ones(X.shape, bool), bad, 0.1), st)
    assert (path_stations(g, np.zeros(X.shape, bool), tip, 0.1) == -1).all()
    assert (path_stations(g, np.ones(X.shape, bool), tip[:1], 0.1) == -1).all()
    with pytest.raises(ValueError, match="bin_m"):
        path_stations(g, np.ones(X.shape, bool), tip, 0.0)


def test_digs_fused_together_each_fill_their_own_bucket_and_keep_their_own_stations():
    """After a rejected registration two digs reach one map: each bucket spills what it swept beyond its own
    capacity (not the two cuts against one capacity), and each cell takes the station of the dig that cut it
    lowest."""
    g, X, Y, prev, _, _, tip = _trench_along_x(lambda x: np.zeros(x.shape))
    A = g.cell ** 2
    env1 = np.where((np.abs(Y) < 0.2) & (X > 0.1) & (X < 0.9) & (Y < 0), -0.10, np.nan)
    env2 = np.where((np.abs(Y) < 0.2) & (X > 0.1) & (X < 0.9) & (Y >= 0), -0.10, np.nan)
    bank = float(np.isfinite(env1).sum() * 0.10 * A)
    capacity = bank * 1.3 * 1.05                               # each bucket holds its own cut
    spill, st, at = occ_stage.spill_and_stations(prev, [(env1, tip, 0.3), (env2, tip + [0.0, 0.1], 0.3)],
                                                 np.zeros(X.shape), g, capacity)
    assert spill == 0.0
    one, _, _ = occ_stage.spill_and_stations(prev, [(np.fmin(env1, env2), tip, 0.3)], np.zeros(X.shape), g,
                                             capacity)
    assert one > 0.9 * bank                                   # against one capacity both would have spilled
    a, b = st[np.isfinite(env1)], st[np.isfinite(env2)]
    assert (a >= 0).all() and (b >= 0).all() and not set(a) & set(b)
    assert set(a) | set(b) <= set(at) and not any(at.values())   # each dig's own stations, neither spilled
    # without the fill order (MonitorConfig.spill_by_fill off) the same spill and stations, and no station's
    # spill of its own
    spill_e, st_e, at_e = occ_stage.spill_and_stations(prev, [(env1, tip, 0.3), (env2, tip + [0.0, 0.1], 0.3)],
                                                       np.zeros(X.shape), g, capacity, by_fill=False)
    assert spill_e == spill and np.array_equal(st_e, st) and at_e == {}
    # the second bucket, over ground the first one already dug, takes its loose spill without swelling it
    env3 = np.where(np.isfinite(env1), -0.2, np.nan)
    loose = np.where(np.isfinite(env1), 0.05, 0.0)
    s_loose, _, _ = occ_stage.spill_and_stations(prev, [(env3, tip, 0.3)], loose, g, 0.0)
    assert np.isclose(s_loose, np.isfinite(env1).sum() * (0.15 * 1.3 + 0.05) * A)
    # each dig swells by its own ground's swell: sand (0.12) beside natural ground (0.30)
    both, _, _ = occ_stage.spill_and_stations(prev, [(env1, tip, 0.12), (env2, tip + [0.0, 0.1], 0.30)],
                                              np.zeros(X.shape), g, 0.0)
    assert np.isclose(both, bank * 1.12 + float(np.isfinite(env2).sum() * 0.10 * A) * 1.30)


def test_an_unknown_fallback_mode_is_a_clear_error():
    from types import SimpleNamespace
    from pipeline.state import MonitorConfig
    st = SimpleNamespace(cfg=MonitorConfig(fallback_mode="mean"), region=None, captures=None)
    with pytest.raises(ValueError, match="fallback_mode.*'mean'"):
        occ_stage.occlusion(st)


@pytest.fixture(scope="module")
def occlusion_run(tmp_path_factory):
    """The occlusion scenario (a pile between a low side camera and a four-dig pit), simulated and monitored."""
    from models import SCENARIOS_DIR
    from pipeline.metrics import metrics_dict
    from sim import load_scenario, simulate
    d = tmp_path_factory.mktemp("occ")
    simulate(load_scenario(SCENARIOS_DIR / "occlusion.yaml"), d / "run", progress=False)
    st = run_pipeline(d / "run" / "recording.mcap", d / "run" / "truth.json")
    return st, metrics_dict(st), d


def test_extwin_monitor_without_truth_fuses_the_same_maps(occlusion_run, capsys):
    import json
    from pipeline.cli import main
    st, m, d = occlusion_run
    assert main(["monitor", str(d / "run" / "recording.mcap"), "--out", str(d / "mon"), "--no-view"]) == 0
    field = json.loads((d / "mon" / "metrics.json").read_text())["occlusion"]
    assert field["volume_deviation_m3"] is None and "occluded_dug_cells_empty" not in field["digs"]["0"]
    for k in ("occluded_cells", "filled_cells", "unresolved_cells"):
        assert field[k] == m["occlusion"][k]
    text = (d / "mon" / "report.md").read_text()
    assert "## Occlusion" in text
    # its table: per dig the wall readings and the spill's swell, as metrics.json has them
    head = next(line for line in text.splitlines() if line.startswith("| dig | seen |"))
    cols = [c.strip() for c in head.strip("|").split("|")]
    rows = {r[0]: r for r in ([c.strip() for c in line.strip("|").split("|")] for line in text.splitlines()
                              if line.startswith("| ") and len(line.split("|")) == len(cols) + 2)}
    for i, dm in field["digs"].items():
        r = rows[str(i)]
        assert int(r[cols.index("wall readings")]) == dm["wall_reading_cells"]
        assert int(r[cols.index("rim readings")]) == dm["rim_reading_cells"]
        assert r[cols.index("spill's swell")].startswith(f"{dm['swell']:.2f} ("), (r, dm["swell_source"])


def test_behind_a_pile_every_dug_cell_is_rebuilt_within_the_target(occlusion_run):
    st, m, _ = occlusion_run
    occ = m["occlusion"]
    assert occ["occluded_cells"] > 500          # the pile and the pit's near wall hide a good part of the pit
    for i, d in occ["digs"].items():
        assert d["occluded_dug_cells"] > 300
        assert d["occluded_dug_cells_empty"] == 0, (i, d)   # issue 9: no occluded dug cell left empty
        assert d["unresolved_cells"] == 0
        assert OCCLUDED_VOLUME.within(d["volume_deviation_m3"], 0.0), (i, d)
        split = d["coverage_split"]
        assert abs(sum(split.values()) - 1.0) < 1e-9 and split["rebuilt"] + split["carried"] > 0.05
    assert occ["reference"]["unknown_cells"] == 0 and occ["reference"]["plane_cells"] > 100
    assert 0 < occ["reference"]["spike_cells"] < 50   # the bucket at home: strays at its silhouette
    assert all(v > 10_000 for v in occ["self_filter"]["removed_points"].values())  # the machine was in view


def test_the_maps_sit_in_world_at_the_mean_of_the_cameras_poses(occlusion_run):
    """The post's sway moved the reference capture 2.5 mm or more high over the region (the truth's camera pose),
    and every map registered onto it with it, while the bucket's path is in world. MonitorConfig.mount_mean (the
    default) puts the maps on the mean of the reference's and the four captures' poses: the correction it finds
    from the registrations moves the region's ground within 1 mm of where the same mean of the true poses moves
    it (what is left is the mean of five sways, which depends on the draws). Off, the maps stay on the reference
    capture's pose."""
    import json
    from dataclasses import replace

    from perception.occlusion import SEEN
    from perception.registration import mean_pose_correction
    from pipeline.registration import mount
    on, m, _ = occlusion_run
    assert m["mount"]["captures"] == 5 and on.mount.note is None   # the default
    off = replace(on, cfg=replace(on.cfg, mount_mean=False), occlusion=None)
    off = replace(off, mount=mount(off))
    assert off.mount.captures == 1 and "mount_mean off" in off.mount.note
    off = replace(off, occlusion=occ_stage.occlusion(off))
    st = off
    H0 = occ_stage.true_heights(st)[0]
    seen = st.region.roi & (st.occlusion.reference_labels == SEEN)
    assert abs(float(np.mean(st.occlusion.reference.mean[seen] - H0[seen]))) > 2.5e-3
    # the truth's: each capture's pose relative to the reference's, as a perfect registration would give it
    cam = st.captures.camera
    N = np.eye(4)
    N[:3, :3], N[:3, 3] = cam.R, cam.origin
    poses = {}
    for p in json.loads(st.truth_path.read_text())["camera_poses"]:
        if p["kind"] in ("reference", "capture"):
            P = np.eye(4)
            P[:3, :3], P[:3, 3] = p["rotation"], p["position"]
            poses[(p["kind"], p["index"])] = P @ np.linalg.inv(N)
    ref = poses.pop(("reference", 0))
    truth = mean_pose_correction([np.linalg.inv(ref) @ C for C in poses.values()])
    X, Y = st.region.grid.centres()
    g = np.column_stack([X[seen], Y[seen], H0[seen], np.ones(seen.sum())])
    dz = (g @ on.mount.transform.T)[:, 2] - (g @ truth.T)[:, 2]
    assert np.abs(dz).max() < 1e-3, np.abs(dz).max()
    assert np.abs((g @ truth.T)[:, 2] - g[:, 2]).max() > 1e-3     # the correction is no identity
    # and the maps take it: the reference map's seen cells move as the correction moves the ground there
    moved = on.occlusion
    shift = float(np.mean(moved.reference.mean[seen] - st.occlusion.reference.mean[seen]))
    assert shift == pytest.approx(float(np.mean((g @ on.mount.transform.T)[:, 2] - g[:, 2])), abs=5e-4)


def test_where_the_bucket_passed_unseen_the_ground_only_went_down(occlusion_run):
    """A rebuilt cell is min(previous map, envelope): never above the previous map where that is known, also
    where the previous map learnt the cell only after it was fused (the reference's late views and plane)."""
    from perception.occlusion import REBUILT
    st, _, _ = occlusion_run
    occ = st.occlusion
    prev = occ.reference.mean
    counts = []
    for i in sorted(occ.digs):
        od = occ.digs[i]
        m = (od.labels == REBUILT) & np.isfinite(prev)
        counts.append(int(m.sum()))
        assert np.all(od.fused.mean[m] <= prev[m] + 1e-9), (i, float((od.fused.mean[m] - prev[m]).max()))
        prev = od.fused.mean
    assert min(counts) > 0 and sum(counts) > 60, counts  # every dig rebuilt cells its previous map knew


def test_behind_a_pile_the_accumulated_volume_meets_the_unoccluded_target(occlusion_run):
    st, m, _ = occlusion_run
    for d in m["digs"]:
        assert d["within_target"] and GROUND_VOLUME.within(d["ground_volume_m3"], d["ground_volume_truth_m3"]), d


def test_a_continuous_recording_is_monitored_like_bursts(tmp_path):
    from conftest import SHORT, write_scenario
    from pipeline.cli import main
    sc = dict(SHORT, name="continuous", digs=SHORT["digs"][:1])
    sc["sensors"] = {"stereo": {"mode": "continuous", "continuous_rate_hz": 1.0}, "lidar": {"enabled": False},
                     "bucket_cam": {"enabled": False}}
    path = write_scenario(tmp_path / "continuous.yaml", sc)
    assert main(["sim", str(path), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    st = run_pipeline(tmp_path / "run" / "recording.mcap", tmp_path / "run" / "truth.json")
    cap = st.captures.digs[0]
    truth = st.truth_of(0).ground_volume_truth_m3
    est = st.ground.digs[0].volume.net_m3
    assert GROUND_VOLUME.within(est, truth), (est, truth)
    # the capture's window holds its burst only, not the frames the camera took while the machine dug
    assert cap.frames == 3


def test_another_machine_is_not_filtered_with_the_twins_shapes(tmp_path):
    import copy
    from perception.machine import Machine
    from pipeline.occlusion import poser_or_note
    from pipeline.recording import Proprio
    from pipeline.state import Metadata, MonitorConfig, RunState
    raw = copy.deepcopy(Machine.load().raw)
    raw["cylinders"]["boom"]["l0"] = float(raw["cylinders"]["boom"]["l0"]) + 0.05
    joints = Proprio(np.array([0.0, 0.01]), np.zeros(2), np.zeros((2, 3)))
    st = RunState(tmp_path / "field.mcap", metadata=Metadata("field", None, None, {"machine": raw}))
    poser, why = poser_or_note(st, joints)
    assert poser is None and "not the twin's" in why and "machine_model" in why
    twin = RunState(tmp_path / "twin.mcap", metadata=Metadata("twin", 0, None, {"machine": Machine.load().raw}))
    assert poser_or_note(twin, joints)[0] is not None
    # a description given for the other machine is used (here the twin's file, as a stand-in)
    from models import EXCAVATOR_XML
    given = RunState(tmp_path / "field.mcap", cfg=MonitorConfig(machine_model=EXCAVATOR_XML),
                     metadata=Metadata("field", None, None, {"machine": raw}))
    assert poser_or_note(given, joints)[0] is not None


def test_without_joint_states_the_link_chain_on_tf_poses_the_self_filter(occlusion_run, tmp_path):
    """Issue 9: the self-filter's machine posed from /tf where the joint states are missing; the hidden cells
    still stay unknown (the trajectory is the joint states')."""
    st, m, d = occlusion_run
    rec = without_topic(d / "run" / "recording.mcap", tmp_path / "tf_only.mcap", JOINT_STATES)
    st2 = run_pipeline(rec, None, stages=until("occlusion"))
    assert st2.captures.joints is None and "link chain on /tf" in st2.captures.self_filter_note
    with_js = m["occlusion"]["self_filter"]["removed_points"]
    without = {"reference" if c.kind == "reference" else f"dig {c.index}": c.removed
               for c in [st2.captures.reference, *st2.captures.digs]}
    assert set(without) == set(with_js)
    for k, n in with_js.items():  # /tf at 50 Hz from the same LVDTs: the same machine, the same points
        assert n > 10_000 and abs(without[k] - n) <= 0.02 * n, (k, without[k], n)
    st2.occlusion = occ_stage.occlusion(st2)
    assert "occluded cells stay unknown" in st2.occlusion.note and f"link chain on {TF}" in st2.occlusion.note
    assert not any((od.labels == REBUILT).any() for od in st2.occlusion.digs.values())


def _tf_msg(t, transforms):
    from types import SimpleNamespace as NS
    return NS(topic=TF, t=t, msg=NS(transforms=[
        NS(header=NS(frame_id=parent), child_frame_id=child,
           transform=NS(rotation=NS(w=q[0], x=q[1], y=q[2], z=q[3]))) for parent, child, q in transforms]))


def test_link_chain_on_tf_gives_back_the_joint_states():
    from perception.kinematics import Linkage
    from perception.machine import Machine
    from pipeline.recording import LinkTfRows, RecordingError
    from sim.frames import quat_hinge, quat_z
    lk = Linkage.from_machine(Machine.load())
    rng = np.random.default_rng(4)
    n = 30
    s = rng.uniform(0.3, 0.7, (n, 3)) * lk.stroke_max
    swing = np.linspace(-2.0, 3.5, n)          # through +-pi: the swing comes back unwrapped
    q = lk.joint_angles(s)
    assert lk.within_limits(q).all()
    parents = (WORLD,) + LINKS[:-1]

    def chain(rows, k, turns, links=LINKS):
        rows.add(_tf_msg(0.02 * k, [(p, c, r) for p, c, r in zip(parents, LINKS, turns) if c in links]))

    rows = LinkTfRows("x.mcap")
    for k in range(n):  # -q is the same turn: every link's first sample, and every other one, negated
        sign = -1 if k % 2 == 0 else 1
        chain(rows, k, [sign * quat_z(swing[k])] + [sign * quat_hinge(a) for a in q[k]])
    j, dropped = rows.joints(lk)
    assert dropped == 0
    np.testing.assert_allclose(j.strokes, s, atol=1e-9)
    np.testing.assert_allclose(j.swing, swing, atol=1e-9)
    np.testing.assert_allclose(j.t, 0.02 * np.arange(n), atol=1e-12)

    # a boom that starts late, a repeated stamp, a non-finite quaternion and a pose past the arm's range
    rows = LinkTfRows("x.mcap")
    for k in range(n):
        turns = [quat_z(swing[k])] + [quat_hinge(a) for a in q[k]]
        if k == 10:
            turns[2] = quat_hinge(q[k, 1] + 2.0)         # an arm 2 rad past its pose: outside its range
        if k == 20:
            turns[3] = np.array([np.nan, 0.0, 0.0, 1.0])  # the bucket's sample lost: interpolated across
        chain(rows, k, turns, LINKS if k >= 3 else (LINKS[0], LINKS[2], LINKS[3]))
        if k == 15:
            chain(rows, k, [quat_z(swing[k] + 0.1)] + [quat_hinge(a) for a in q[k]])  # the same stamp again
    j, dropped = rows.joints(lk)
    assert not np.isin(np.round(j.t / 0.02).astype(int), [0, 1, 2, 10]).any() and dropped == 4
    np.testing.assert_allclose(j.swing[np.isclose(j.t, 0.3)], swing[15] + 0.1, atol=1e-9)  # the last of a stamp
    keep = ~np.isin(np.arange(n), [0, 1, 2, 10, 20])
    np.testing.assert_allclose(j.strokes[~np.isclose(j.t, 0.4)], s[keep], atol=1e-9)

    bad = LinkTfRows("x.mcap")
    with pytest.raises(RecordingError, match="x.mcap: /tf: arm is given in 'world', expected 'boom'"):
        bad.add(_tf_msg(0.0, [(WORLD, "arm", quat_hinge(0.1))]))
    tilted = LinkTfRows("x.mcap")
    for k in range(3):
        tilted.add(_tf_msg(0.1 * k, [(p, c, quat_z(0.2) if c != LINKS[0] else quat_z(0.1))
                                     for p, c in zip(parents, LINKS)]))
    with pytest.raises(RecordingError, match="the link 'boom' does not turn about its axis"):
        tilted.joints(lk)
    with pytest.raises(RecordingError, match="no transform of the link 'house'"):
        LinkTfRows("x.mcap").joints(lk)
    far = LinkTfRows("x.mcap")
    for k in range(3):
        chain(far, k, [quat_z(0.0)] + [quat_hinge(a + 3.0) for a in q[k]])
    with pytest.raises(RecordingError, match="no link pose lies within the machine's joint and cylinder ranges"):
        far.joints(lk)


def _simulated_and_monitored(tmp_path_factory, scenario: str, material: str | None = None):
    """(run state, metrics dict) of a bundled scenario (its ground of `material` where given), simulated and
    monitored with truth."""
    import yaml

    from models import SCENARIOS_DIR
    from pipeline.metrics import metrics_dict
    from sim import load_scenario, simulate
    d = tmp_path_factory.mktemp(Path(scenario).stem + (f"_{material}" if material else ""))
    path = SCENARIOS_DIR / scenario
    if material:
        data = yaml.safe_load(path.read_text())
        data["terrain"]["material"] = material
        data["name"] = f"{data['name']}_{material}"
        path = d / f"{data['name']}.yaml"
        path.write_text(yaml.safe_dump(data))
    simulate(load_scenario(path), d / "run", progress=False)
    st = run_pipeline(d / "run" / "recording.mcap", d / "run" / "truth.json")
    return st, metrics_dict(st)


@pytest.fixture(scope="module")
def opposite_run(tmp_path_factory):
    """occlusion.yaml's digs seen by the camera on the other side (occlusion_opposite.yaml)."""
    return _simulated_and_monitored(tmp_path_factory, "occlusion_opposite.yaml")


def _digs_within_target(m: dict) -> None:
    for d in m["digs"]:
        est, truth = d["ground_volume_m3"], d["ground_volume_truth_m3"]
        assert abs(est - truth) <= GROUND_VOLUME.tolerance(truth), (d["index"], est, truth)


def test_seen_from_the_other_side_the_digs_meet_the_ground_volume_target(opposite_run):
    """The overflow that bounds the soil fallen back over the rebuilt cells counts the ground the reference did
    not see from the completed reference (later views, then the plane): from the reference capture alone its
    plane stood 59 mm low over dig 0's cut, the bound fell to 5 mm against a true 20 mm layer, and dig 0 missed
    by +0.0031 m³. Every dig within max(3 %, 0.002 m³): digs 2 and 3 read -0.0024 and -0.0033 m³ (targets 0.0022
    and 0.0029) until the first trench's cells beyond the later digs' spill were held to the last map's
    (MonitorConfig.older_trench_check): -0.0012 and -0.0019."""
    st, m = opposite_run
    _digs_within_target(m)
    for i, d in m["occlusion"]["digs"].items():
        assert d["occluded_dug_cells_empty"] == 0 and OCCLUDED_VOLUME.within(d["volume_deviation_m3"], 0.0), (i, d)


def test_the_cells_at_the_cuts_edge_read_nearer_their_centres_than_their_points_mean(occlusion_run):
    """MonitorConfig.cut_edge_cells (said in metrics.json): on the occlusion scenario the seen cells just outside
    each true cut read the wall's ramp, 17-19 mm low, with every point of their squares counted; the far half of
    the square reads them nearer the truth at every dig (5.5, 1.8, 1.6, 0.8 mm at digs 0-3 since the twin cuts
    each cell at its centre; 2-4 mm before, when its trenches were half a cell wider), and no dig's volume moves
    by more than 0.0005 m³."""
    from dataclasses import replace

    from scipy.ndimage import distance_transform_edt

    from perception.occlusion import SEEN
    st0, m, d = occlusion_run
    assert m["occlusion"]["cut_edge_cells"] is True
    # without the rim check on both sides: it takes the rim cells that read a far wall's points out of the seen
    # ones, either way
    rec, truth, stages = d / "run" / "recording.mcap", d / "run" / "truth.json", [s for s in STAGES if s.kind != "output"]
    st = run_pipeline(rec, truth, replace(st0.cfg, rim_check=False), stages=stages)
    off = run_pipeline(rec, truth, replace(st0.cfg, cut_edge_cells=False, rim_check=False), stages=stages)
    H = occ_stage.true_heights(st)
    gains = []
    for i in st.occlusion.digs:
        dug = (H[0] - H[i + 1]) > 0.01
        rim = st.region.roi & ~dug & (distance_transform_edt(~dug) <= 1)
        err = {}
        for name, run in (("on", st), ("off", off)):
            od = run.occlusion.digs[i]
            cells = rim & (od.labels == SEEN)
            err[name] = float(np.mean(od.fused.mean[cells] - H[i + 1][cells]))
        assert err["off"] < -0.012 and err["on"] > err["off"] + 0.0005, (i, err)
        assert abs(st.scores[i].error_m3 - off.scores[i].error_m3) < 5e-4
        gains.append(err["on"] - err["off"])
    assert np.mean(gains) > 0.0015, gains


def test_the_envelope_is_the_buckets_pass_over_each_cells_centre_unless_told_not_to(occlusion_run):
    """MonitorConfig.envelope_at_centre (said in metrics.json): the twin cuts a cell to the bucket at its
    centre, and the envelope the stage rebuilds from is the pass over each cell's centre; off, the lowest of 3 x 3
    points over the cell, which also reaches cells whose centre the bucket did not pass, and reads lower."""
    from dataclasses import replace
    st, m, _ = occlusion_run
    assert m["occlusion"]["envelope_at_centre"] is True
    on = occ_stage.Sweep(st, st.captures.joints)
    off = occ_stage.Sweep(replace(st, cfg=replace(st.cfg, envelope_at_centre=False)), st.captures.joints)
    H = occ_stage.true_heights(st)
    for i in sorted(st.occlusion.digs):
        c, f = on.of(i)[0], off.of(i)[0]
        both = np.isfinite(c) & np.isfinite(f)
        assert (np.isfinite(c) <= np.isfinite(f)).all() and (np.isfinite(f) & ~np.isfinite(c)).sum() > 20
        assert (f[both] <= c[both] + 1e-9).all()
        assert np.array_equal(np.isfinite(st.occlusion.digs[i].envelope), np.isfinite(c))
    # the cells the first dig's 3 x 3 envelope takes beyond the centre's: the twin did not lower them (on the
    # bundled recording 47 cells, none lowered), where that envelope stands a median 25 mm under them
    c, f = on.of(0)[0], off.of(0)[0]
    extra = np.isfinite(f) & ~np.isfinite(c) & st.region.roi
    assert extra.sum() > 20
    assert np.mean(H[0][extra] - H[1][extra] < 0.005) > 0.9 and np.median(H[0][extra] - f[extra]) > 0.01


TWO_TRENCHES = {"name": "two_trenches_low_side", "seed": 31, "terrain": {"material": "sand_soil_mixture"},
                "digs": [{"x": 2.0, "y": 0.30, "depth": 0.13, "drag_length": 0.40},
                         {"x": 2.0, "y": -0.30, "depth": 0.12, "drag_length": 0.40}],
                "dump": {"x": 0.3, "y": 1.9},
                "sensors": {"stereo": {"position": [2.4, 3.4, 0.15], "look_at": [2.0, 0.0, -0.45]},
                            "lidar": {"enabled": False}, "bucket_cam": {"enabled": False}}}


def test_a_second_trench_leaves_the_first_as_the_last_map_had_it(tmp_path):
    """Two trenches 0.6 m apart under a camera 0.55 m above the ground at the side: the second dig's spill cannot
    reach the first trench, whose floor the near wall hides, and whose far wall's top the camera reads in the
    cells in front of it. Those readings are walls' (MonitorConfig.older_trench_check, said in metrics.json):
    the first trench's cells stay as the last map had them. Off, they read that wall: the first trench's
    summed |error| grew by 27 % at the second dig, and the second dig's volume error by 1 L."""
    from dataclasses import replace

    import yaml

    from pipeline.metrics import metrics_dict
    from pipeline.state import MonitorConfig
    from sim import load_scenario, simulate
    path = tmp_path / "two_trenches.yaml"
    path.write_text(yaml.safe_dump(TWO_TRENCHES))
    simulate(load_scenario(path), tmp_path / "run", progress=False)
    rec, truth = tmp_path / "run" / "recording.mcap", tmp_path / "run" / "truth.json"
    stages = tuple(s for s in STAGES if s.adds in {"recording_status", "metadata", "region", "captures",
                                                   "registration", "mount", "bucket_scans", "bucket_volumes",
                                                   "occlusion", "ground", "truth", "scores"})
    on = run_pipeline(rec, truth, stages=stages)
    off = run_pipeline(rec, truth, replace(MonitorConfig(), older_trench_check=False), stages=stages)
    assert metrics_dict(on)["occlusion"]["older_trench_check"] is True
    H = occ_stage.true_heights(on)
    first = on.region.roi & (H[0] - H[1] > 0.01)
    area = on.region.grid.cell ** 2

    def l1(st, i):   # m^3: the first trench's summed |error| on dig i's map
        return float(np.nansum(np.abs(st.occlusion.digs[i].fused.mean - H[i + 1])[first])) * area
    assert l1(on, 0) == l1(off, 0)                 # the first dig has no older trench
    assert l1(on, 1) <= 1.1 * l1(on, 0), (l1(on, 0), l1(on, 1))
    assert l1(off, 1) > 1.15 * l1(off, 0)          # the layout shows the defect
    e = [abs(on.scores[i].error_m3) for i in (0, 1)]
    assert e[1] <= e[0] + 5e-4 and abs(off.scores[1].error_m3) > e[1] + 5e-4, (e, off.scores[1].error_m3)


def test_the_stage_rasterizes_captures_by_ray_attribution_unless_told_not_to(occlusion_run):
    """seen_heights: ray attribution from the camera's depth noise by default (and said in metrics.json); with
    MonitorConfig.ray_attribution off, or without intrinsics, the plain per-cell mean."""
    from dataclasses import replace
    from types import SimpleNamespace

    from perception.heightmap import ray_attributed_heights
    st, m, _ = occlusion_run
    assert m["occlusion"]["ray_attribution"] is True and m["occlusion"]["ray_passes"] == st.cfg.ray_passes == 1
    cam, pts = st.captures.camera, st.captures.reference.points
    grid = st.region.grid
    d = pts - cam.origin
    r = np.linalg.norm(d, axis=1)
    z = d @ cam.R[:, 2]                                   # depth along the optical axis
    sigma_z = z ** 2 * st.cfg.stereo_disparity_sigma_px / (cam.K[0, 0] * st.cfg.stereo_baseline_m)
    sigma_r = occ_stage._range_sigma(st, cam, pts)
    assert np.allclose(sigma_r, sigma_z * r / z)          # the depth noise, along the ray
    want = ray_attributed_heights(pts, cam.origin, sigma_r, grid, st.cfg.ray_passes)
    got = occ_stage.seen_heights(st, pts, cam)
    assert np.array_equal(got.count, want.count)
    two = SimpleNamespace(cfg=replace(st.cfg, ray_passes=2), region=st.region)
    assert np.array_equal(occ_stage.seen_heights(two, pts, cam).count,
                          ray_attributed_heights(pts, cam.origin, sigma_r, grid, 2).count)
    assert not np.array_equal(occ_stage.seen_heights(two, pts, cam).count, got.count)   # the second pass moves some
    plain = rasterize_heights(pts, grid)
    assert not np.array_equal(got.count, plain.count)    # it moved points on this recording's walls
    off = SimpleNamespace(cfg=replace(st.cfg, ray_attribution=False), region=st.region)
    assert np.array_equal(occ_stage.seen_heights(off, pts, cam).count, plain.count)
    no_k = CameraModel(cam.origin, cam.R, None, None, None)
    assert np.array_equal(occ_stage.seen_heights(st, pts, no_k).count, plain.count)


@pytest.fixture(scope="module")
def farend_run(tmp_path_factory):
    """occlusion_farend.yaml: a low camera at the pit's far end, two trenches each dug twice."""
    return _simulated_and_monitored(tmp_path_factory, "occlusion_farend.yaml")


def test_behind_a_deep_trench_wall_the_digs_meet_the_ground_volume_target(farend_run):
    """A third to a half of each cut is hidden and its bucket overflowed: the layer that fell back over the
    hidden floor comes from the seen cells of the same station of the path, or from the rest of the spill.
    With the seen cells' median within 0.1 m the digs missed by -0.0043, -0.0052, +0.0048 m³ at digs 1-3. The
    first trench's hidden cells beside the second take their share of its spill: kept at the last map, they read
    13 mm low at the last dig, which missed by +0.0032 m³ (target 0.0029; now +0.0029)."""
    st, m = farend_run
    _digs_within_target(m)
    for i, d in m["occlusion"]["digs"].items():
        assert d["occluded_dug_cells"] > 300 and d["occluded_dug_cells_empty"] == 0, (i, d)
        assert OCCLUDED_VOLUME.within(d["volume_deviation_m3"], 0.0), (i, d)
    # no dropout inside a trench is interpolated (its neighbours are the trench's walls and rims)
    from perception.occlusion import FILLED
    swept = np.full(st.region.roi.shape, np.nan)
    ground0 = st.occlusion.reference.mean
    for i in sorted(st.occlusion.digs):
        od = st.occlusion.digs[i]
        if od.envelope is not None:
            swept = np.fmin(swept, od.envelope)
        with np.errstate(invalid="ignore"):
            dug = st.region.roi & np.isfinite(swept) & (swept < ground0 - 0.02)
        assert dug.sum() > 300 and not (dug & (od.labels == FILLED)).any(), i
    # the cells whose points were a wall's are counted per capture, and none of them is kept as measured
    from perception.occlusion import SEEN, WALL_READING
    walls = {i: d["wall_reading_cells"] for i, d in m["occlusion"]["digs"].items()}
    assert sum(walls.values()) > 0, walls
    for i, od in st.occlusion.digs.items():
        w = st.region.roi & (od.why == WALL_READING)
        assert int(w.sum()) == walls.get(str(i), walls.get(i)), i
        assert not np.isin(od.labels[w], (SEEN, FILLED)).any(), i


@pytest.fixture(scope="module")
def farend_sand_run(tmp_path_factory):
    """occlusion_farend.yaml dug in sand (swell 0.12, not the natural grounds' 0.30)."""
    return _simulated_and_monitored(tmp_path_factory, "occlusion_farend.yaml", "sand")


def test_the_spill_swells_by_the_soil_class_of_the_ground_dug(farend_sand_run):
    """The spill over a hidden floor is the swept bank swelled, less the bucket's capacity. With the natural
    grounds' 0.30 for every soil, a sand dig (0.12) computed a phantom spill that raised its hidden floors: all
    four digs missed by -13 ... -16 %. The soil CNN's class of the ground each bucket cut (the reference image)
    picks the material table's swell."""
    from dataclasses import replace

    from pipeline.metrics import metrics_dict
    st, m = farend_sand_run
    for i, d in m["occlusion"]["digs"].items():
        assert abs(d["swell"] - 0.12) < 0.01 and d["swell_source"].startswith("soil class sand"), (i, d)
    for d in m["digs"]:
        est, truth = d["ground_volume_m3"], d["ground_volume_truth_m3"]
        assert abs(est - truth) <= GROUND_VOLUME.tolerance(truth), (d["index"], est, truth)
    fixed = run_pipeline(st.recording, st.truth_path, replace(st.cfg, swell=0.3))
    fm = metrics_dict(fixed)
    assert all(d["swell_source"] == "MonitorConfig.swell" for d in fm["occlusion"]["digs"].values())
    missed = [d for d in fm["digs"]
              if abs(d["ground_volume_m3"] - d["ground_volume_truth_m3"]) > GROUND_VOLUME.tolerance(d["ground_volume_truth_m3"])]
    assert len(missed) >= 3, fm["digs"]


def _swells_with(monkeypatch, probabilities, table: dict | None = None, swell=None, tmp_path=None):
    """dig_swells for one dig whose footprint the CNN gives `probabilities` (None: no image)."""
    import yaml
    from types import SimpleNamespace

    from pipeline import soil_classes
    from pipeline.state import MonitorConfig, SegmentClass
    g = Grid(0.0, 0.0, 0.02, 10, 10)
    env = np.full((10, 10), -0.1)

    def fake(state, feet):
        if probabilities is None:
            return {}, "no /stereo/left/image_raw at the reference capture"
        if not probabilities:
            return {i: SegmentClass(f"dig {i}", [], "soil", 1.0, {}) for i in feet}, None
        c = max(probabilities, key=probabilities.get)
        return {i: SegmentClass(f"dig {i}", [], c, probabilities[c], probabilities) for i in feet}, None
    monkeypatch.setattr(soil_classes, "footprint_classes", fake)
    materials = None
    if table is not None:
        materials = tmp_path / "materials.yaml"
        materials.write_text(yaml.safe_dump(table))
    state = SimpleNamespace(cfg=MonitorConfig(swell=swell, materials=materials),
                            region=SimpleNamespace(grid=g, roi=np.ones((10, 10), bool)))
    notes = []
    return occ_stage.dig_swells(state, {0: env, 1: None}, np.zeros((10, 10)), notes), notes


def test_dig_swells_from_the_class_probabilities(monkeypatch, tmp_path):
    """A sure class gives its table swell (averaged over the probabilities); classes that disagree on the swell
    (the mixture 0.20 against natural ground 0.30), no image, or a table without a swell give the default with
    a note; a configured swell wins; a dig without a path gets none."""
    got, notes = _swells_with(monkeypatch, {"sand": 0.96, "soil": 0.04})
    assert set(got) == {0} and np.isclose(got[0][0], 0.96 * 0.12 + 0.04 * 0.25) and not notes
    assert got[0][1] == "soil class sand (0.96)"
    got, notes = _swells_with(monkeypatch, {"natural_ground_1": 0.5, "natural_ground_2": 0.3, "natural_ground_3": 0.2})
    assert np.isclose(got[0][0], 0.31) and not notes              # the natural grounds agree within 0.05
    got, notes = _swells_with(monkeypatch, {"sand_soil_mixture": 0.51, "natural_ground_1": 0.49})
    assert got[0][0] == occ_stage.DEFAULT_SWELL and "leaves the swell 0.25 ± 0.05" in got[0][1]
    assert len(notes) == 1 and "for dig 0 (" in notes[0]
    got, notes = _swells_with(monkeypatch, None)
    assert got[0] == (occ_stage.DEFAULT_SWELL, "default (no /stereo/left/image_raw at the reference capture)")
    got, notes = _swells_with(monkeypatch, {"sand": 1.0}, table={"sand": {"reflectivity": 70.0}}, tmp_path=tmp_path)
    assert got[0][0] == occ_stage.DEFAULT_SWELL and "materials.yaml: sand: no swell" in got[0][1]
    got, notes = _swells_with(monkeypatch, {"sand": 1.0}, swell=0.2)
    assert got == {0: (0.2, "MonitorConfig.swell")} and not notes
    got, notes = _swells_with(monkeypatch, {"gravel": 0.9, "sand": 0.1})        # another classifier's classes
    assert got[0][0] == occ_stage.DEFAULT_SWELL and "gravel is not in the material table" in got[0][1]
    got, notes = _swells_with(monkeypatch, {})                                  # a class without probabilities
    assert got[0] == (0.25, "soil class soil (1.00)") or np.isclose(got[0][0], 0.25)
    from pipeline.recording import RecordingError
    for bad in (["sand"], {"sand": 1.12}):
        with pytest.raises(RecordingError, match="cannot read the material table"):
            _swells_with(monkeypatch, {"sand": 1.0}, table=bad, tmp_path=tmp_path)


def _loads_state(loads: dict[int, float | None]):
    """A 1 m x 1 m region of 2 cm cells on flat ground at z = 0, and the bucket camera's loose volume per dig."""
    from types import SimpleNamespace

    from pipeline.state import BucketEstimate, BucketVolumes, MonitorConfig
    g = Grid(0.01, 0.01, 0.02, 50, 50)
    digs = {i: BucketEstimate(i, None if v is None else SimpleNamespace(volume_m3=v), None) for i, v in loads.items()}
    return SimpleNamespace(cfg=MonitorConfig(), region=SimpleNamespace(grid=g, roi=np.ones((50, 50), bool)),
                           bucket_volumes=BucketVolumes(digs, "bucket.stl")), g


def _cut(g, x0, x1, y0, y1, z):
    X, Y = g.centres()
    return np.where((X > x0) & (X < x1) & (Y > y0) & (Y < y1), z, np.nan)


def test_a_load_that_did_not_fill_the_bucket_tells_the_swell_of_what_it_dug():
    """Bank swept from the ground the digs before left, against the bucket camera's loose volume. A full bucket
    (it may have spilled), a load the camera did not measure and a tiny bank tell none."""
    capacity = 0.0332
    state, g = _loads_state({0: 0.028, 1: 0.0330, 2: 0.0275, 3: None, 4: 0.001})
    envs = {0: _cut(g, 0.0, 0.5, 0.0, 0.5, -0.1),      # 0.025 m³ bank
            1: _cut(g, 0.5, 1.0, 0.0, 0.5, -0.12),     # 0.030 m³ bank, a full bucket
            2: _cut(g, 0.0, 0.5, 0.0, 0.5, -0.2),      # the same trench again: 0.025 m³ more, not 0.05
            3: _cut(g, 0.0, 0.5, 0.5, 1.0, -0.1), 4: _cut(g, 0.5, 0.6, 0.5, 0.6, -0.1), 5: None}
    got = occ_stage.bucket_swells(state, envs, np.zeros((50, 50)), capacity)
    assert set(got) == {0, 2}
    assert got[0][0] == pytest.approx(0.028 / 0.025 - 1) and got[2][0] == pytest.approx(0.0275 / 0.025 - 1)
    assert np.allclose(got[0][1], [0.25, 0.25], atol=0.011)


def test_a_cut_without_a_soil_class_takes_the_swell_of_the_nearest_measured_load(monkeypatch):
    """A camera low over the ground sees a cut as a sliver a few pixels high: no class. The swell of its spill
    then comes from the nearest dig whose bucket did not fill, and no default note is left."""
    from pipeline import soil_classes
    monkeypatch.setattr(soil_classes, "footprint_classes",
                        lambda state, feet: ({}, "too small in the image (largest square 3 px)"))
    state, g = _loads_state({0: 0.028, 1: 0.0333, 2: 0.0325})
    envs = {0: _cut(g, 0.0, 0.5, 0.0, 0.5, -0.1), 1: _cut(g, 0.0, 0.5, 0.0, 0.5, -0.2),
            2: _cut(g, 0.5, 1.0, 0.5, 1.0, -0.1)}
    notes = []
    got = occ_stage.dig_swells(state, envs, np.zeros((50, 50)), notes, np.zeros((50, 50)), 0.0332)
    assert got[1][0] == pytest.approx(0.12)
    assert got[1][1].startswith("bucket load of dig 0 (no swell from a soil class: too small")
    assert got[0][0] == pytest.approx(0.12) and got[2][0] == pytest.approx(0.30)
    assert not notes
    # without the ground before the digs (or any measured load) the default stays, with its note
    got = occ_stage.dig_swells(state, envs, np.zeros((50, 50)), notes)
    assert got[1][0] == occ_stage.DEFAULT_SWELL and len(notes) == 1
    # a ratio beyond every swell of the material table (a bank read a few mm shallow) is held to its range
    state, g = _loads_state({0: 0.0375, 1: 0.0251})
    got = occ_stage.dig_swells(state, {0: envs[0], 1: envs[2]}, np.zeros((50, 50)), [], np.zeros((50, 50)), 0.05)
    from models import MATERIALS_YAML
    from perception.map5d import load_material_table
    swells = [m["swell"] - 1.0 for m in load_material_table(MATERIALS_YAML).values()]
    assert got[0][0] == pytest.approx(max(swells)) and got[1][0] == pytest.approx(min(swells))
    # classes that disagree (the mixture 0.20 against natural ground 2 0.30) bound it to the swells they allow
    from pipeline.state import SegmentClass
    p = {"sand_soil_mixture": 0.52, "natural_ground_2": 0.45, "sand": 0.03}
    monkeypatch.setattr(soil_classes, "footprint_classes", lambda state, feet: (
        {i: SegmentClass(f"dig {i}", [], "sand_soil_mixture", 0.52, p) for i in feet}, None))
    state, g = _loads_state({0: 0.0345})
    got = occ_stage.dig_swells(state, {0: envs[0]}, np.zeros((50, 50)), [], np.zeros((50, 50)), 0.05)
    assert got[0][0] == pytest.approx(0.30) and "leaves the swell" in got[0][1]


def test_a_pile_in_front_of_the_cut_does_not_choose_its_swell(occlusion_run):
    """occlusion.yaml: a soil pile stands between the camera and the natural ground dug, and the cuts are too
    small in the image to classify alone (the ground around them is taken); the image area is the pixels of the
    reference points on that ground, so no dig takes the pile's class."""
    from pipeline.soil_classes import footprint_classes
    st, m, _ = occlusion_run
    feet = {i: st.region.roi & np.isfinite(od.envelope) for i, od in st.occlusion.digs.items()}
    classes, why = footprint_classes(st, feet)
    assert why is None and set(classes) == set(feet)
    for i, sc in classes.items():
        assert sc.cnn_class is not None and sc.cnn_class != "soil", (i, sc)


def test_the_reports_swell_column_names_where_each_swell_came_from():
    """A swell from a bucket load was shown as "(default)" beside metrics.json's "bucket load of dig 0"."""
    from types import SimpleNamespace

    from pipeline.report import _swell_cell
    cell = lambda sw, src: _swell_cell(SimpleNamespace(swell=sw, swell_source=src))  # noqa: E731
    assert cell(0.12, "soil class sand (0.98)") == "0.12 (sand)"
    assert cell(0.16, "bucket load of dig 0 (no swell from a soil class: too small in the image)") == \
        "0.16 (load of dig 0)"
    assert cell(0.3, "default (it cut no ground)") == "0.30 (default)"
    assert cell(0.2, "MonitorConfig.swell") == "0.20 (configured)"
    assert cell(None, None) == "—"


def test_the_dropouts_behind_a_steps_smeared_edge_are_not_filled_at_its_top():
    """Held-out layout l: a 0.18 m sand layer seen from a side camera. The column just beyond its far edge reads
    the top (its points' depth noise carries them past the edge); the shadow cells beside that column had no
    belief (the reference alone) and were tested at the lowest measured neighbour in 5 x 5, the top: the ray to
    the top is clear, so they were 'dropouts', filled at +0.10 ... +0.14 m in each dig's capture and carried into
    the later maps (dig 4's filled cells -1.8 L; its volume -2.7 L against a 2.1 L target). A dig's capture
    leaves the dropout holes that touch a shadow unfilled (dropouts_beside_shadows)."""
    import open3d as o3d
    from perception.occlusion import surface_triangles
    g = Grid.covering(0.0, 2.0, -0.6, 0.6, 0.02)
    X, Y = g.centres()
    top = (X >= 1.0) & (X <= 1.5) & (np.abs(Y) <= 0.1)   # 0.2 m wide: its edge's holes are small
    z = np.where(top, 0.18, 0.0)
    origin = np.array([3.0, 0.0, 2.0])
    cam = CameraModel(origin, optical_frame(origin, np.array([1.0, 0.0, 0.0]), 0.0),
                      np.array([[300.0, 0, 319.5], [0, 300.0, 179.5], [0, 0, 1]]), 640, 360)
    sc = o3d.t.geometry.RaycastingScene()
    v, f = surface_triangles(g, z)
    sc.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    p = np.stack([X.ravel(), Y.ravel(), z.ravel() + 1e-4], 1)
    d = p - origin
    r = np.linalg.norm(d, axis=1)
    t = sc.cast_rays(o3d.core.Tensor(np.concatenate([np.broadcast_to(origin, d.shape), d / r[:, None]], 1)
                                     .astype(np.float32)))["t_hit"].numpy()
    seen = (t > r - 0.01).reshape(z.shape)
    shadow = ~seen & (np.abs(Y) < 0.08)
    assert shadow.sum() > 40 and (X[shadow] < 1.0).all()
    smear = (np.abs(X - 0.99) < 0.005) & (np.abs(Y) < 0.08)      # the column beyond the edge reads the top
    zs = np.where(smear, 0.18, z)
    seen = seen | smear
    hole = (np.abs(X - 1.8) < 0.03) & (np.abs(Y) < 0.03)          # a 9-cell dropout in the open
    seen &= ~hole
    hg = rasterize_heights(np.stack([X[seen], Y[seen], zs[seen]], 1), g)
    roi = np.ones(z.shape, bool)
    behind = shadow & ~smear
    why = classify_unseen(hg, roi, cam, np.full(z.shape, np.nan), tol_m=0.08)
    assert (why[behind] == DROPOUT).sum() >= 10 and (why[hole] == DROPOUT).all()
    plain = fill_dropouts(hg, why, max_hole_cells=25)
    wrong = behind & plain.known
    assert wrong.sum() >= 10 and np.median(plain.mean[wrong]) > 0.05   # from the top: 0.06-0.12 m over the ground
    beside = dropouts_beside_shadows(why)
    assert beside[behind & (why == DROPOUT)].all() and not beside[hole].any()
    filled = fill_dropouts(hg, why, max_hole_cells=25, keep=beside)
    assert not filled.known[behind].any()
    assert filled.known[hole].all() and np.allclose(filled.mean[hole], 0.0, atol=1e-9)



def _deep_trench():
    """A 0.28 m deep trench dug along -x (x 0.9 -> 0.1 m, |y| < 0.2 m) on a 2 cm grid: (grid, X, Y, prev, env,
    cut, the path's stations)."""
    from perception.occlusion import path_stations
    g = Grid.covering(0.0, 1.0, -0.3, 0.3, 0.02)
    X, Y = g.centres()
    env = np.where((np.abs(Y) < 0.2) & (X > 0.1) & (X < 0.9), -0.28, np.nan)
    cut = np.isfinite(env)
    st = path_stations(g, cut, np.stack([np.linspace(0.9, 0.1, 200), np.zeros(200)], 1), 0.04)
    return g, X, Y, np.zeros(X.shape), env, cut, st

def test_a_deep_digs_spill_thicker_than_the_fallback_cap_fits_on_its_cut():
    """A bucket that overflowed by more than FALLBACK_MAX_M of soil spread over its cut (a 0.24 m deep dig in soil:
    25 L over 0.26 m², 97 mm on average) leaves that much in its trench. Held to FALLBACK_MAX_M, the hidden stations
    took 0.1 m of a 0.14 m layer and the seen cells over 0.1 m were judged walls (a simulated side-camera dig read
    +8 L, target 2 L); the cap is layer_cap_m: SPILL_HEAP times the spill's mean layer where that is more."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import FALLBACK_MAX_M, SEEN, layer_cap_m, station_fallback, wall_layer_m, wall_readings
    g, X, Y, prev, env, cut, st = _deep_trench()
    A = g.cell ** 2
    floor = np.where(cut, env + 0.14, 0.0)                       # half the trench refilled
    labels = np.where(cut & (X > 0.5), REBUILT, SEEN).astype(np.int8)
    hidden = labels == REBUILT
    spill = float((floor - env)[cut].sum() * A)                  # all of it fell back into the trench
    area = float(cut.sum()) * A
    cap = layer_cap_m(spill, area)
    assert cap == pytest.approx(1.5 * 0.14) and layer_cap_m(0.2 * spill, area) == FALLBACK_MAX_M
    mean = np.where(labels == SEEN, floor, env)
    held = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    station_fallback(held, labels, prev, env, st, spill, ring_cells=3, max_m=FALLBACK_MAX_M)
    assert float((held.mean - floor)[hidden].mean()) < -0.03     # the old cap: 40 mm of the layer lost
    fits = HeightGrid(g, mean.copy(), np.ones(X.shape), np.zeros(X.shape))
    station_fallback(fits, labels, prev, env, st, spill, ring_cells=3, max_m=cap)
    assert np.abs(fits.mean - floor)[hidden].max() < 0.002
    # the seen floor, 0.14 m over the lowest pass, is ground, not a wall's points, at the spill's wall layer
    seen = HeightGrid(g, np.where(cut & ~hidden, floor, np.nan), np.ones(X.shape), np.zeros(X.shape))
    top = np.where(cut, env, np.nan)
    assert wall_readings(seen, top, FALLBACK_MAX_M)[cut & ~hidden].all()
    assert not wall_readings(seen, top, wall_layer_m(spill, area)).any()


def test_a_trench_refilled_by_a_thick_spill_holds_the_rest_of_it_on_the_hidden_cells_of_seen_stations():
    """A spill too thick for FALLBACK_MAX_M heaps against the trench's side walls, which hide those cells from a
    camera, while the seen middle holds less: each station's hidden cells hold their share of what the seen
    medians leave of the spill (a simulated 0.24 m deep dig from the side: 66 mm seen, 125 mm hidden, +4.0 L ->
    -0.4 L). A thin spill's rest is left off (it lands beyond the ring, or is the swept bank's error)."""
    from perception.heightmap import HeightGrid
    from perception.occlusion import SEEN, layer_cap_m, station_fallback
    g, X, Y, prev, env, cut, st = _deep_trench()
    A = g.cell ** 2
    hidden = cut & (np.abs(Y) > 0.09)
    labels = np.where(hidden, REBUILT, SEEN).astype(np.int8)
    inner = hidden & (np.abs(Y) < 0.17) & (X > 0.15) & (X < 0.85)   # off the cut's edge cells
    for side, middle, thick in ((0.20, 0.08, True), (0.05, 0.02, False)):
        floor = np.where(cut, env + np.where(hidden, side, middle), 0.0)
        spill = float((floor - env)[cut].sum() * A)              # all of it fell back into the trench
        cap = layer_cap_m(spill, float(cut.sum()) * A)
        assert (cap > 0.1) == thick
        fused = HeightGrid(g, np.where(hidden, env, floor), np.ones(X.shape), np.zeros(X.shape))
        station_fallback(fused, labels, prev, env, st, spill, ring_cells=3, max_m=cap)
        err = float((fused.mean - floor)[inner].mean())
        if thick:   # the stations' seen medians alone gave them 0.08 m of a 0.2 m layer
            assert abs(err) < 0.01, err
        else:       # ... and a thin spill keeps them: 0.02 m of 0.05
            assert err == pytest.approx(-0.03, abs=0.002)
