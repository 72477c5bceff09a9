"""Proprioceptive sensors: LVDT strokes, swing encoder, head/rod pressure transducers, and /tf from them."""
from __future__ import annotations

import numpy as np

from perception.contract import CHAMBERS, CYLINDERS, LINKS, WORLD
from perception.kinematics import Linkage
from perception.machine import Machine
from sim.frames import quat_hinge, quat_z
from sim.hydraulics import chamber_pressures
from sim.recording import JointStateMsg, PressureMsg, TfMsg
from sim.sensors.base import Schedule


def read_lvdt(strokes: np.ndarray, stroke_max: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """LVDT strokes with Gaussian noise, clipped to [0, stroke_max], m."""
    return np.clip(strokes + rng.normal(0.0, sigma, np.shape(strokes)), 0.0, stroke_max)


def read_pressure(p: np.ndarray, sigma: float, p_max: float, rng: np.random.Generator) -> np.ndarray:
    """Pressure transducer reading with noise, clipped to its range [0, p_max], Pa."""
    return np.clip(p + rng.normal(0.0, sigma, np.shape(p)), 0.0, p_max)


def read_swing(angle: float, sigma: float, rng: np.random.Generator) -> float:
    """Swing encoder angle, rad."""
    return float(angle + rng.normal(0.0, sigma))


class ProprioSensor:
    """LVDTs, swing encoder and the six pressure transducers at one rate; /tf at its own."""

    def __init__(self, cfg, machine: Machine, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        self.lk = Linkage.from_machine(machine)
        self.head_area = machine.cylinder_array("head_area")
        self.rod_area = machine.cylinder_array("rod_area")
        self.p_return = machine.hydraulics.return_pressure
        self.clock = Schedule(cfg.lvdt_rate_hz)
        self.tf_clock = Schedule(cfg.tf_rate_hz)

    def static_transforms(self) -> list:
        return []

    def due(self, t: float) -> bool:
        return self.clock.due(t)

    def read(self, world, t: float) -> list:
        cfg, rng = self.cfg, self.rng
        lvdt = read_lvdt(world.strokes(), self.lk.stroke_max, cfg.lvdt_noise_m, rng)
        swing = read_swing(world.ex.swing(), cfg.swing_noise_rad, rng)
        ph, pr = chamber_pressures(world.ex.cylinder_forces(), self.head_area, self.rod_area, self.p_return)
        ph = read_pressure(ph, cfg.pressure_noise_pa, cfg.pressure_max_pa, rng)
        pr = read_pressure(pr, cfg.pressure_noise_pa, cfg.pressure_max_pa, rng)
        var = cfg.pressure_noise_pa ** 2
        out = [JointStateMsg(t, np.array([swing, *lvdt]))]
        for c, h, r in zip(CYLINDERS, ph.tolist(), pr.tolist()):
            for side, p in zip(CHAMBERS, (h, r)):
                out.append(PressureMsg(t, c, side, p, var))
        if self.tf_clock.due(t):
            out.append(self.link_transforms(t, swing, lvdt))
        return out

    def link_transforms(self, t: float, swing: float, lvdt: np.ndarray) -> TfMsg:
        """Link poses from the measured strokes, as a robot_state_publisher on the field rig would."""
        q = self.lk.joint_angles(lvdt[None])[0]
        bc, ad = self.lk.boom_c, self.lk.arm_d
        offsets = [np.zeros(3), self.lk.boom_foot, np.array([bc[0], 0.0, bc[1]]), np.array([ad[0], 0.0, ad[1]])]
        turns = [quat_z(swing), quat_hinge(q[0]), quat_hinge(q[1]), quat_hinge(q[2])]
        parents = (WORLD,) + LINKS[:-1]
        return TfMsg(t, list(zip(parents, LINKS, offsets, turns)))
