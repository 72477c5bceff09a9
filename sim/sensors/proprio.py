"""Proprioceptive sensors: LVDT strokes, swing encoder, head/rod pressure transducers."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ProprioNoise:
    """Noise and range of the proprioceptive sensors (SI units)."""
    lvdt_sigma: float = 1e-4
    swing_sigma: float = 1e-4
    pressure_sigma: float = 2e4
    pressure_max: float = 2.5e7


def read_lvdt(strokes: np.ndarray, stroke_max: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """LVDT strokes with Gaussian noise, clipped to [0, stroke_max], m."""
    return np.clip(strokes + rng.normal(0.0, sigma, np.shape(strokes)), 0.0, stroke_max)


def read_pressure(p: np.ndarray, sigma: float, p_max: float, rng: np.random.Generator) -> np.ndarray:
    """Pressure transducer reading with noise, clipped to its range [0, p_max], Pa."""
    return np.clip(p + rng.normal(0.0, sigma, np.shape(p)), 0.0, p_max)


def read_swing(angle: float, sigma: float, rng: np.random.Generator) -> float:
    """Swing encoder angle, rad."""
    return float(angle + rng.normal(0.0, sigma))
