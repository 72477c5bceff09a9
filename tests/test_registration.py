"""register(): recovers a rigid perturbation of a terrain cloud and reports a poor match as such."""
import numpy as np
import pytest

from perception.registration import register, rotation_error_deg


def terrain(rng, n=60_000):
    xy = rng.uniform(-2, 2, (n, 2))
    z = 0.15 * np.sin(1.7 * xy[:, 0]) * np.cos(1.3 * xy[:, 1]) + 0.05 * np.sin(5 * xy[:, 1] + 1)
    return np.column_stack([xy, z])


def rot(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def test_recovers_two_degrees_and_five_centimetres():
    rng = np.random.default_rng(4)
    target = terrain(rng)
    R, t = rot([0.3, 1.0, 0.5], 2.0), np.array([0.03, -0.03, 0.025])
    source = (target - t) @ R  # target = R source + t
    source = source + rng.normal(0, 0.002, source.shape)
    r = register(source, target, max_distance=0.15, voxel=0.03)
    ang = np.degrees(np.arccos(np.clip((np.trace(r.transform[:3, :3].T @ R) - 1) / 2, -1, 1)))
    assert ang <= 0.1
    assert np.linalg.norm(r.transform[:3, 3] - t) <= 0.005
    assert r.fitness > 0.9 and r.rmse < 0.02  # point-to-point residual between 3 cm voxel samples


def test_unrelated_clouds_have_poor_fitness():
    rng = np.random.default_rng(6)
    a = terrain(rng)
    b = a + [0.0, 0.0, 1.0]  # a metre apart: nothing corresponds within the search distance
    r = register(a, b, max_distance=0.05)
    assert r.fitness < 0.1


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown method"):
        register(np.zeros((20, 3)), np.zeros((20, 3)), method="magic")
    with pytest.raises(ValueError, match="source"):
        register(np.zeros((3, 3)), np.zeros((20, 3)))


def sway(rng, sigma_m, sigma_deg):
    """A post's sway: a 4x4 about the mount, translation and rotation drawn with these sigmas."""
    w = rng.normal(0.0, np.radians(sigma_deg), 3)
    T = np.eye(4)
    T[:3, :3] = rot(w, np.degrees(np.linalg.norm(w)))
    T[:3, 3] = rng.normal(0.0, sigma_m, 3)
    return T


def test_the_reference_frame_is_put_at_the_mean_of_the_cameras_poses():
    """Every capture's pose is the mount's plus the sway: from the others' registrations onto the reference the
    reference's own sway comes back, n/(n+1) of it when the others sat exactly at the mount."""
    from perception.registration import mean_pose_correction
    rng = np.random.default_rng(4)
    E_ref = sway(rng, 0.005, 0.1)
    n = 4
    M = mean_pose_correction([np.linalg.inv(E_ref)] * n)
    assert np.allclose(M[:3, 3], n / (n + 1) * E_ref[:3, 3], atol=1e-4)  # first order: sway m x rad
    # many captures: the reference's sway, to the sampling error of the mean (sigma / sqrt(n + 1))
    E = [sway(rng, 0.003, 0.05) for _ in range(400)]
    M = mean_pose_correction([np.linalg.inv(E_ref) @ e for e in E])
    assert np.abs(M[:3, 3] - E_ref[:3, 3]).max() < 4 * 0.003 / np.sqrt(401) + 1e-5
    assert np.degrees(np.arccos(np.clip((np.trace(M[:3, :3].T @ E_ref[:3, :3]) - 1) / 2, -1, 1))) < 0.02
    # the reference alone: nothing to average
    assert np.allclose(mean_pose_correction([]), np.eye(4))
    with pytest.raises(ValueError, match="finite 4x4"):
        mean_pose_correction([np.full((4, 4), np.nan)])


def test_a_dump_pile_outside_the_region_is_left_out_before_the_second_alignment():
    """The ground around the dig region holds the dump pile, which grows between captures: its skirt, a few cm
    thick, lies inside the robust kernel's reach and tilts the fit. Over 47 twin recordings the captures read the
    unchanged region 0.3-0.6 mm low after five dumps (1-2 L over a 4 m2 region). Masking what changed, then
    aligning again from the first fit, takes the pile out."""
    from perception.heightmap import elevation_points
    from perception.registration import changed_cells_mask
    rng = np.random.default_rng(11)
    ref = terrain(rng, 150_000)
    cap = terrain(rng, 150_000)
    pile = 0.30 * np.exp(-((cap[:, 0] - 1.3) ** 2 + (cap[:, 1] + 1.2) ** 2) / (2 * 0.35 ** 2))
    cap[:, 2] += pile
    ref[:, 2] += rng.normal(0, 0.004, len(ref))
    cap[:, 2] += rng.normal(0, 0.004, len(cap))
    R, t = rot([1.0, 0.4, 0.0], 0.05), np.array([0.002, -0.001, 0.003])
    cap = (cap - t) @ R                                      # the post swayed: ref = R cap + t
    region = np.column_stack([rng.uniform(-0.6, 0.6, (2000, 2)), np.zeros(2000)])

    def region_dz(T):   # mean height error (m) the alignment leaves over the region's ground
        p = region.copy()
        p[:, 2] = 0.15 * np.sin(1.7 * p[:, 0]) * np.cos(1.3 * p[:, 1]) + 0.05 * np.sin(5 * p[:, 1] + 1)
        src = (p - t) @ R
        return float(np.mean((src @ T[:3, :3].T + T[:3, 3])[:, 2] - p[:, 2]))
    kw = dict(max_distance=0.04, voxel=0.025)
    first = register(elevation_points(cap, 0.05), elevation_points(ref, 0.05), "gicp", **kw)
    T = first.transform
    keep_c, keep_r = changed_cells_mask(cap @ T[:3, :3].T + T[:3, 3], ref, 0.05, 0.01)
    assert 0.02 < 1 - keep_c.mean() < 0.3 and keep_r.mean() > 0.7   # the pile and its skirt, not the ground
    again = register(elevation_points(cap[keep_c], 0.05), elevation_points(ref[keep_r], 0.05), "gicp", init=T, **kw)
    before, after = region_dz(first.transform), region_dz(again.transform)
    assert abs(before) > 4e-4                             # 0.8 mm: 3.2 L over a 4 m2 region
    assert abs(after) < 0.5 * abs(before), (before, after)


def test_the_pipelines_second_alignment_is_scored_on_the_whole_stable_ground_and_yields_to_a_wide_change():
    """pipeline.registration: the second alignment's fitness / RMSE are those of the whole stable ground (on the
    kept cells alone a fit passes more easily, having dropped what disagreed); where the change covers over half
    of a cloud, the first alignment stands."""
    from types import SimpleNamespace
    from perception.heightmap import elevation_points
    from perception.registration import height_agreement
    from pipeline.registration import _unchanged_again, scored
    from pipeline.state import MonitorConfig
    rng = np.random.default_rng(2)
    ref, cap = terrain(rng, 120_000), terrain(rng, 120_000)
    cap[:, 2] += 0.30 * np.exp(-((cap[:, 0] - 1.3) ** 2 + (cap[:, 1] + 1.2) ** 2) / (2 * 0.35 ** 2))
    ref[:, 2] += rng.normal(0, 0.004, len(ref))
    cap[:, 2] += rng.normal(0, 0.004, len(cap))
    cfg = MonitorConfig()
    state = SimpleNamespace(cfg=cfg, recording="synthetic.mcap")
    c = SimpleNamespace(kind="capture", index=0)
    src, tgt = elevation_points(cap, cfg.registration_cell), elevation_points(ref, cfg.registration_cell)
    kw = dict(max_distance=cfg.max_distance, voxel=cfg.registration_cell / 2)
    first = register(src, tgt, cfg.registration, **kw)
    again = _unchanged_again(state, c, cap, ref, first)
    assert not np.allclose(again.transform, first.transform, atol=1e-7)
    judged = scored(cfg, again, cap, ref)
    whole = height_agreement(cap, ref, again.transform, cfg.registration_cell, 0.015)
    assert (judged.fitness, judged.rmse) == pytest.approx(whole, abs=1e-9)
    assert 0.6 < judged.fitness < 0.97        # the pile's cells disagree, and count
    kept = height_agreement(cap[np.hypot(cap[:, 0] - 1.3, cap[:, 1] + 1.2) > 1.2], ref, again.transform,
                            cfg.registration_cell, 0.015)
    assert kept[0] > judged.fitness + 0.02    # the kept ground's own score would be higher
    wide = cap.copy()
    bumps = np.hypot(np.mod(wide[:, 0], 0.3) - 0.15, np.mod(wide[:, 1], 0.3) - 0.15) < 0.06
    wide[:, 2] += np.where(bumps, 0.03, 0.0)    # clods all over the ground: no rigid motion takes them up
    first_w = register(elevation_points(wide, cfg.registration_cell), tgt, cfg.registration, **kw)
    assert _unchanged_again(state, c, wide, ref, first_w) is first_w
    far = cap + [50_000.0, 0.0, 0.0]   # clouds no grid may span together (8e7 cells): the first stands, no error
    assert _unchanged_again(state, c, far, ref, first) is first
    assert scored(cfg, first, far, ref).fitness == 0.0    # ... and no grid scores it


def test_a_right_alignment_half_a_cell_off_the_references_lattice_is_accepted():
    """The stereo stage's gate: a post that swayed 25 mm (half a 5 cm registration cell) in x and y, aligned
    right, must pass. Scored by nearest elevation points, each cloud's on its own frame's lattice, every pair lay
    25-35 mm apart across the cell however right the heights (held-out layout v, 0.3 deg sway: 2 of 4 captures
    rejected at fitness 0.33 with the height over the region right to 0.01 mm); scored on one grid's cell heights
    it does not depend on where the shift falls within a cell."""
    from types import SimpleNamespace
    from pipeline.registration import registrations
    from pipeline.state import MonitorConfig
    rng = np.random.default_rng(11)
    cfg = MonitorConfig()
    ref = terrain(rng, 150_000)
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = rot([0.2, -0.4, 1.0], 0.2), [0.025, 0.025, 0.004]
    cap = terrain(rng, 150_000)   # the same ground, sampled anew, seen from the swayed post
    cap = (cap - T_true[:3, 3]) @ T_true[:3, :3]      # capture frame: T_true maps it onto the reference's
    for p in (ref, cap):
        p[:, 2] += rng.normal(0, 0.004, len(p))
    region = [[-0.6, -0.6], [0.6, -0.6], [0.6, 0.6], [-0.6, 0.6]]
    caps = SimpleNamespace(reference=SimpleNamespace(kind="reference", index=0, points=ref),
                           digs=[SimpleNamespace(kind="capture", index=0, points=cap)])
    state = SimpleNamespace(cfg=cfg, recording="synthetic.mcap", captures=caps,
                            region=SimpleNamespace(polygon=region))
    check = registrations(state)[0]
    T = check.result.transform
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.005 and rotation_error_deg(T[:3, :3], T_true[:3, :3]) < 0.05
    assert check.accepted and check.result.fitness > 0.9, check.result


def test_height_agreement_refuses_bad_input_by_name():
    from perception.registration import height_agreement
    good = terrain(np.random.default_rng(1), 2000)
    bad = good.copy()
    bad[5, 2] = np.nan
    with pytest.raises(ValueError, match=r"^height_agreement: target has 1 points with NaN"):
        height_agreement(good, bad, np.eye(4), 0.05, 0.015)
    with pytest.raises(ValueError, match=r"^height_agreement: T must be a finite 4x4"):
        height_agreement(good, good, np.full((4, 4), np.nan), 0.05, 0.015)
    assert height_agreement(good, good, np.eye(4), 0.05, 0.015)[0] == 1.0   # a cloud agrees with itself
