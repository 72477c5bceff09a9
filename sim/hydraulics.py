"""Valve-limited stroke servo and the cylinder chamber pressures behind a simulated force."""
from __future__ import annotations

import numpy as np

from perception.contract import CYLINDERS
from perception.machine import Cylinder


class StrokeServo:
    """Stroke reference that follows a target no faster than the pump flow allows (Q/A_head out, Q/A_rod in)."""

    def __init__(self, cyl: dict[str, Cylinder], swing_speed: float):
        self.v_out = np.array([cyl[c].max_flow / cyl[c].head_area for c in CYLINDERS])
        self.v_in = np.array([cyl[c].max_flow / cyl[c].rod_area for c in CYLINDERS])
        self.smax = np.array([cyl[c].stroke_max for c in CYLINDERS])
        self.swing_speed = float(swing_speed)
        self.ref = np.zeros(3)
        self.swing_ref = 0.0

    def reset(self, strokes: np.ndarray, swing: float) -> None:
        self.ref = np.clip(np.asarray(strokes, float), 0.0, self.smax)
        self.swing_ref = float(swing)

    def update(self, target: np.ndarray, swing_target: float, dt: float) -> tuple[np.ndarray, float]:
        """Advance the references by dt s towards the targets; returns (strokes m, swing rad)."""
        step = np.clip(np.asarray(target, float) - self.ref, -self.v_in * dt, self.v_out * dt)
        self.ref = np.clip(self.ref + step, 0.0, self.smax)
        self.swing_ref += float(np.clip(swing_target - self.swing_ref, -self.swing_speed * dt,
                                        self.swing_speed * dt))
        return self.ref.copy(), self.swing_ref


def chamber_pressures(force: np.ndarray, head_area: np.ndarray, rod_area: np.ndarray,
                      return_pressure: float) -> tuple[np.ndarray, np.ndarray]:
    """Head and rod pressures (Pa) that make F = P_H*A_H - P_R*A_R, the passive side at the return pressure."""
    f = np.asarray(force, float)
    p_head = np.where(f >= 0.0, (f + return_pressure * rod_area) / head_area, return_pressure)
    p_rod = np.where(f >= 0.0, return_pressure, (return_pressure * head_area - f) / rod_area)
    return p_head, p_rod


def net_force(p_head: np.ndarray, p_rod: np.ndarray, head_area: np.ndarray, rod_area: np.ndarray) -> np.ndarray:
    """Paper eq. (14): cylinder net force F = P_H*A_H - P_R*A_R, N."""
    return np.asarray(p_head) * head_area - np.asarray(p_rod) * rod_area
