"""The twin's physics details: ground contacts of the links, servo limits, hydraulic pressures."""
import numpy as np
import pytest

from sim import load_scenario
from sim.hydraulics import StrokeServo, chamber_pressures, net_force
from sim.cycle import home_pose
from sim.world import Command, World
from perception.machine import Machine


@pytest.fixture(scope="module")
def world():
    w = World(load_scenario())
    w.reset(home=home_pose(w.lk))
    return w


def hold(world, swing, q):
    """Pose the machine and step once with the servos holding that pose."""
    world.ex.set_pose(swing, q)
    world.servo.reset(world.strokes(), swing)
    world.step(Command(world.strokes(), swing))


def test_arm_collides_with_the_ground_and_bucket_does_not(world):
    lk, ex = world.lk, world.ex
    # wrist D 5 cm below the ground, bucket hanging: the arm capsule reaches into the soil
    q = lk.angles_from_tip(np.array([[1.6, -0.85]]), np.radians(-90.0))[0]
    hold(world, 0.0, q)
    names = {world.model.geom(c.geom1).name for c in ex.data.contact[: ex.data.ncon]} | \
            {world.model.geom(c.geom2).name for c in ex.data.contact[: ex.data.ncon]}
    assert "arm" in names and "terrain" in names
    assert "bucket" not in names
    # high in the air, the culled links have no contacts and the state is unchanged by culling
    q = lk.angles_from_tip(np.array([[1.3, 0.8]]), np.radians(-150.0))[0]
    hold(world, 0.0, q)
    assert ex.data.ncon == 0


def test_pressures_reproduce_the_force_with_the_passive_side_at_return():
    cyl = Machine.load().cylinders
    ah = np.array([c.head_area for c in cyl.values()])
    ar = np.array([c.rod_area for c in cyl.values()])
    f = np.array([25e3, -12e3, 0.0])
    ph, pr = chamber_pressures(f, ah, ar, 3e5)
    assert np.allclose(net_force(ph, pr, ah, ar), f)
    assert pr[0] == 3e5 and ph[1] == 3e5
    assert ph[0] > 3e5 and pr[1] > 3e5  # the loaded side carries the force
    assert ph[2] * ah[2] == pytest.approx(pr[2] * ar[2])  # no force: the chambers balance


def test_servo_reference_respects_the_pump_flow():
    cyl = Machine.load().cylinders
    servo = StrokeServo(cyl, 0.6)
    servo.reset(np.full(3, 0.1), 0.0)
    ref, sw = servo.update(np.full(3, 0.3), 2.0, 0.1)
    v = (ref - 0.1) / 0.1
    assert np.allclose(v, [c.max_flow / c.head_area for c in cyl.values()])
    assert sw == pytest.approx(0.06)
    ref, _ = servo.update(np.zeros(3), 0.0, 0.01)
    assert np.all(ref >= 0.0)
    assert np.allclose((v * 0.1 + 0.1 - ref) / 0.01, [c.max_flow / c.rod_area for c in cyl.values()])


def test_the_home_pose_clears_a_raised_layer_that_the_parked_bucket_would_dig():
    """A 0.2 m dumped layer beside the machine (a held-out 5D layout) stood above the parked bucket's
    bottom: it dug ~0.005 m³ there while the reference was captured, hidden under itself, and the first
    digs' ground volumes missed by up to 0.0037 m³. The home waypoint now rises over it; the default's does
    not move."""
    import copy
    from sim.cycle import HOME_CLEARANCE_M, home_lift
    from sim.scenario import Segment

    def parked_cut(sc, lift):
        w = World(sc)
        w.reset(home=home_pose(w.lk, lift))
        hold = Command(w.strokes(), w.ex.swing())  # the loop holds its last command, as a capture does
        cut = 0.0
        for _ in range(150):  # 1.5 s: the reference capture's hold
            rep = w.step(hold)
            cut += rep.cut.bank_volume if rep.cut is not None else 0.0
        return cut

    base = load_scenario()
    w = World(base)
    w.build_ground(base.seed)
    assert home_lift(w) == 0.0
    raised = copy.deepcopy(base)
    raised.terrain.segments = [Segment(material="sand", x=[1.1, 1.7], y=[-0.3, 0.3], thickness=0.2)]
    w = World(raised)
    w.build_ground(raised.seed)
    lift = home_lift(w)
    assert 0.1 < lift < 0.4
    assert parked_cut(raised, 0.0) > 1e-3          # parked as before: it digs the layer
    assert parked_cut(raised, lift) == 0.0         # raised: it holds clear of it
    w.reset(home=home_pose(w.lk, lift))
    R, p = w.ex.bucket_frame()
    box = w.tool.box @ R.T + p
    assert box[:, 2].min() > w.soil.height().max() + 0.5 * HOME_CLEARANCE_M
