"""Rotations and quaternions (wxyz) for frames published on /tf and /tf_static."""
from __future__ import annotations

import math

import numpy as np

from perception.contract import HINGE_AXIS


def quat_z(a: float) -> np.ndarray:
    return np.array([math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)])


def quat_hinge(a: float) -> np.ndarray:
    """Rotation by a about the contract's hinge axis (-y, the MJCF's: CCW positive in the boom plane), wxyz."""
    return np.array([math.cos(a / 2), *(math.sin(a / 2) * np.asarray(HINGE_AXIS))])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    import mujoco  # here, not at the top: scenario validation uses this module without the physics
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, float).reshape(9))
    return q


def optical_frame(position, look_at, roll_deg: float) -> np.ndarray:
    """Rotation (columns x right, y down, z forward: REP-103 optical) of a camera looking at a point.

    A vertical optical axis is defined (image x along -y world); a camera at its look_at point is not.
    """
    z = np.asarray(look_at, float) - np.asarray(position, float)
    n = np.linalg.norm(z)
    if not (np.isfinite(n) and n > 1e-9 and np.isfinite(roll_deg)):
        raise ValueError(f"optical frame: undefined for position {list(position)}, look_at {list(look_at)}, "
                         f"roll {roll_deg}")
    z /= n
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-9:
        x = np.array([0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = math.radians(roll_deg)
    xr, yr = math.cos(r) * x + math.sin(r) * y, -math.sin(r) * x + math.cos(r) * y
    return np.stack([xr, yr, z], axis=1)


def rpy_matrix(rpy_deg) -> np.ndarray:
    r, p, y = np.radians(rpy_deg)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])
