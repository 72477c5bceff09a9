"""Defects of issue 6, each shown by a test that failed before its fix."""
import subprocess
import sys

import numpy as np
import pytest

from sim.scenario import Pile, Terrain
from sim.soil import load_materials
from sim.terrain import build_soil

MATS = load_materials()
NAMES = [m.name for m in MATS]


def pile_soil(cell=0.02):
    t = Terrain(x0=0.0, y0=0.0, size_x=2.0, size_y=2.0, roughness=0.0, ground_z=-0.4, cell=cell)
    return build_soil(t, [Pile(x=1.0, y=1.0, height=0.4, radius=0.6, material="sand")], MATS,
                      np.random.default_rng(0))


def test_static_pile_raises_the_surface_bound_and_is_carved():
    soil = pile_soil()
    assert soil.top == pytest.approx(soil.height().max())  # the bound covers the pile, not the flat ground
    assert soil.top > -0.4 + 0.3
    from perception.bucket import Bucket
    from sim.tool import BucketTool
    tool = BucketTool(Bucket.load(), soil, MATS)
    m0 = soil.total_mass()
    # the bucket level, 0.15 m above the flat ground: only the pile reaches it
    cut = tool.carve(np.eye(3), np.array([0.8, 1.0, -0.25]))
    assert cut is not None
    assert cut.bank_volume == 0.0  # loose pile material, no bank
    taken = m0 - soil.total_mass()
    assert taken > 1.0
    assert cut.cut_mass.sum() == pytest.approx(taken, rel=1e-12)
    assert cut.cut_mass[NAMES.index("sand")] == pytest.approx(taken, rel=1e-12)


def test_import_sim_and_validate_a_scenario_without_mujoco_or_open3d():
    code = ("import sys, sim; sim.load_scenario(); sim.schema_rows(); "
            "print(sorted(m for m in ('mujoco', 'open3d') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    # and the heavy entry point still loads on first use
    code = "import sys, sim; sim.simulate; print('mujoco' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "True"


TRENCH = {"name": "trench", "seed": 3, "terrain": {"material": "natural_ground_2"},
          # two spots in line, dug alternately four times each: 0.09 m deeper every pass
          "digs": [{"x": x, "y": 0.0, "depth": 0.09, "drag_length": 0.4} for _ in range(4) for x in (2.15, 1.75)],
          "dump": {"x": 0.3, "y": 1.9}}


@pytest.fixture(scope="module")
def trench(tmp_path_factory):
    from conftest import write_scenario
    from sim import load_scenario
    from sim.cycle import run_digs
    from sim.run import prepare
    sc = load_scenario(write_scenario(tmp_path_factory.mktemp("trench") / "trench.yaml", TRENCH))
    loop = prepare(sc, cameras=False)
    soil = loop.world.soil
    bank0 = soil.bank_top.copy()
    run_digs(loop, progress=False)
    removed = float((bank0 - soil.bank_top).sum() * soil.cell_area)
    return loop, removed


def test_the_way_in_lifts_over_the_trench_wall(trench):
    loop, _ = trench
    outside = {}
    for d in loop.truth.digs:
        for phase, v in d.cut_by_phase_m3.items():
            if phase not in ("penetrate", "drag", "curl", "lift"):
                outside[phase] = outside.get(phase, 0.0) + v
    # the straight way in from the dump cut 0.004 m^3 of trench wall with no resistance
    assert sum(outside.values()) <= 1e-5, outside
    assert loop.truth.digs[-1].contact_depth_m > 0.05  # the last pass still dug


def test_every_cut_is_in_the_truth(trench):
    loop, removed = trench
    counted = sum(d.bank_volume_cut_m3 for d in loop.truth.digs) + loop.truth.cut_before_digs_m3
    assert removed > 0.15  # eight digs, about 0.02 m^3 each
    assert counted == pytest.approx(removed, rel=1e-9)


def test_spill_is_the_overflow_never_negative(trench):
    loop, _ = trench
    rho = loop.world.soil.rho_bank
    spilled_any = False
    for d in loop.truth.digs:
        assert d.spilled_bank_m3 >= 0.0
        spill = d.spilled_mass_kg if d.spilled_mass_kg is not None else np.zeros_like(rho)
        assert d.spilled_bank_m3 == pytest.approx(float((spill / rho).sum()), abs=1e-15)
        # mass: what was cut is what was carried plus what overflowed (nothing else leaves before the lift)
        assert d.carried_mass_kg + spill.sum() == pytest.approx(d.cut_mass_kg.sum(), rel=1e-9)
        spilled_any |= d.spilled_bank_m3 > 1e-4
    assert spilled_any  # the deep passes overflow the bucket: the case that went negative


def test_resistance_acts_wherever_the_blade_meets_soil():
    from perception.bucket import Bucket
    from sim.tool import BucketTool
    t = Terrain(x0=0.0, y0=0.0, size_x=2.0, size_y=2.0, roughness=0.0, ground_z=-0.4)
    soil = build_soil(t, [], MATS, np.random.default_rng(0))
    tool = BucketTool(Bucket.load(), soil, MATS)
    R, p, com = np.eye(3), np.array([1.0, 1.0, 0.0]), np.array([1.0, 1.0, 0.0])
    tip = np.array([1.0, 1.0, -0.5])        # 0.1 m inside the ground
    side = tool.wrench(R, p, com, tip, np.array([0.0, 0.2, 0.0]))[0]
    assert side[1] < -100.0 and abs(side[0]) < 1e-9  # against a sideways motion, whatever the phase
    air = tool.wrench(R, p, com, np.array([1.0, 1.0, -0.3]), np.array([0.0, 0.2, 0.0]))[0]
    assert np.allclose(air, 0.0)
    # a trench cut to the tip: lifting straight up through it meets nothing
    soil.carve(np.array([[x, y, -0.5] for x in np.arange(0.8, 1.2, 0.005) for y in np.arange(0.8, 1.2, 0.005)]))
    tool.mark_ground()
    up = tool.wrench(R, p, com, tip, np.array([0.0, 0.0, 0.2]))[0]
    assert np.allclose(up, 0.0)


@pytest.mark.parametrize("cell", [0.02, 0.1])
def test_the_substep_gate_is_the_soil_under_the_blade_and_covers_every_resisting_pose(cell):
    """BucketTool.near_soil gates the wrench's per-substep path: wherever the blade resists (any motion, from any
    pose a tick's 2 cm of travel reaches), it is near, at fine and coarse cells (the wrench reads the soil a cell
    ahead, down to a cell below the tip); above flat ground, a pile 0.4 m high elsewhere does not make it near
    (the site's highest soil did: the substep path ran over most of a cycle)."""
    from perception.bucket import Bucket
    from sim.tool import BucketTool
    soil = pile_soil(cell)
    tool = BucketTool(Bucket.load(), soil, MATS)
    margin = 0.05
    from sim.tool import BLADE_TICK_TRAVEL_M
    above = -0.4 + max(margin, cell + BLADE_TICK_TRAVEL_M) + 0.01      # just beyond the gate over the flat ground
    assert not tool.near_soil(np.array([0.25, 0.25, above]), margin) and above < soil.top   # under the pile top
    assert tool.near_soil(np.array([0.25, 0.25, above - 0.02]), margin)
    assert not tool.near_soil(np.array([9.0, 9.0, -1.0]), margin)     # off the grid
    rng = np.random.default_rng(11)
    R, com = np.eye(3), np.zeros(3)
    resisting = 0
    for _ in range(5000):
        tip = np.array([rng.uniform(0.0, 2.0), rng.uniform(0.0, 2.0), rng.uniform(-0.45, 0.05)])
        v = rng.normal(size=3)
        v *= rng.uniform(0.05, 2.0) / np.linalg.norm(v)                 # up to 2 m/s: 2 cm in a 10 ms tick
        f = tool.wrench(R, tip, com, tip, v)[0]
        if np.linalg.norm(f) > 0:
            resisting += 1
            start = tip - v * 0.01                                      # where the tick began
            assert tool.near_soil(start, margin), (tip, v)
    assert resisting > 300


def test_a_dig_into_a_static_pile_carves_it(tmp_path, monkeypatch):
    from conftest import write_scenario
    from sim import load_scenario
    from sim.cycle import run_digs
    from sim.run import prepare
    from sim.truth import TruthRecorder
    sc = {"name": "pile", "seed": 1, "terrain": {"material": "natural_ground_1"},
          "piles": [{"x": 2.0, "y": 0.0, "height": 0.35, "radius": 0.7, "material": "sand"}],
          "digs": [{"x": 2.0, "y": 0.0, "depth": 0.1, "drag_length": 0.3}], "dump": {"x": 0.3, "y": 1.9}}
    loop = prepare(load_scenario(write_scenario(tmp_path / "pile.yaml", sc)), cameras=False)
    soil = loop.world.soil
    masses = {"start": soil.total_mass()}
    after_lift = TruthRecorder.after_lift

    def weigh_after_lift(self):
        masses["lift"] = soil.total_mass()  # the ground's own books, apart from the truth's tally
        after_lift(self)

    monkeypatch.setattr(TruthRecorder, "after_lift", weigh_after_lift)
    run_digs(loop, progress=False)
    d = loop.truth.digs[0]
    assert d.material == "sand"
    # what left the ground by the lift is what the bucket holds: nothing pours before it tips
    assert masses["start"] - masses["lift"] == pytest.approx(d.carried_mass_kg, rel=1e-9)
    assert d.carried_mass_kg > 10.0
    sand = NAMES.index("sand")
    assert d.cut_mass_kg[sand] > 0.9 * d.cut_mass_kg.sum()  # the pile, not the ground under it

def test_a_fresh_model_is_assembled_and_steps_stably(tmp_path, monkeypatch):
    import mujoco
    from sim.excavator import Excavator, build_model
    monkeypatch.chdir(tmp_path)
    ex = Excavator(build_model(20, 20, -1.0, -1.0, 0.1, -2.4, 4.5))
    gap = ex.data.site_xpos[ex.model.site("bucket_link_Q").id] - ex.data.site_xpos[ex.model.site("bucket_Q").id]
    assert np.linalg.norm(gap) < 1e-9  # the four-bar is closed before the first step
    ex.data.ctrl[1:] = ex.cylinder_lengths()
    mujoco.mj_step(ex.model, ex.data, nstep=500)
    assert ex.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_an_instability_is_an_error_of_the_run(tmp_path, monkeypatch):
    from sim import InstabilityError, load_scenario
    from sim.cycle import home_pose
    from sim.world import Command, World
    monkeypatch.chdir(tmp_path)
    w = World(load_scenario())
    w.reset(home=home_pose(w.lk))
    w.ex.data.qvel[:] = 1e12
    with pytest.raises(InstabilityError, match="diverged"):
        w.step(Command(w.strokes(), 0.0))
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_snapshot_restore_replays_the_same_steps():
    from sim import load_scenario
    from sim.cycle import home_pose
    from sim.world import Command, World
    w = World(load_scenario())
    w.reset(home=home_pose(w.lk))
    lk = w.lk
    target = lk.strokes(lk.angles_from_tip(np.array([[1.7, -0.55]]), np.radians(-80.0)))[0]
    snap = w.snapshot()

    def run():
        for _ in range(150):  # down into the ground: carving and resistance on the way
            w.step(Command(target, 0.0))
        return w.ex.tip(), w.soil.height(), w.tool.load.copy()

    a = run()
    assert a[2].sum() > 0  # it did dig
    w.restore(snap)
    b = run()
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and np.array_equal(a[2], b[2])


def test_in_the_trench_the_wall_resists_and_the_open_cut_does_not(trench):
    loop, _ = trench
    w = loop.world
    soil, tool = w.soil, w.tool
    i = int(round((2.0 - soil.x0) / soil.cell))
    ys = soil.y0 + np.arange(soil.shape[0]) * soil.cell
    h = soil.height()[:, i]
    floor = h.min()
    j_floor = int(np.argmin(h))
    j_wall = j_floor + int(np.argmax(h[j_floor:] > floor + 0.15))  # the first cell of the side wall
    assert j_wall > j_floor
    tip = np.array([2.0, ys[j_wall] - 0.5 * soil.cell, floor + 0.05])
    R, p = w.ex.bucket_frame()
    com = p.copy()
    into_wall = tool.wrench(R, p, com, tip, np.array([0.0, 0.2, 0.0]))[0]
    assert into_wall[1] < -100.0  # sideways into the wall, in no soil phase at all
    up = tool.wrench(R, p, com, np.array([2.0, ys[j_floor], floor + 0.01]), np.array([0.0, 0.0, 0.2]))[0]
    assert abs(up[2] + tool.load.sum() * 9.81) < 1e-9  # lifting out of the open cut: only the load's weight
