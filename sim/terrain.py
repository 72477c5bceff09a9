"""Initial ground from a scenario: rough natural surface, material segments, static loose piles."""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from sim.scenario import Terrain
from sim.soil import Material, Soil

DATUM_DEPTH = 2.5   # m below the mean ground: the bottom of the modelled soil column
HFIELD_BELOW = 2.0  # m of height-field range below the mean ground
HFIELD_RANGE = 4.5  # m total height-field range


def grid_shape(t: Terrain) -> tuple[int, int]:
    """(ny, nx) cells of a terrain."""
    return int(round(t.size_y / t.cell)) + 1, int(round(t.size_x / t.cell)) + 1


def cell_centres(t: Terrain) -> tuple[np.ndarray, np.ndarray]:
    """World x and y of every cell centre, each (ny, nx), m."""
    ny, nx = grid_shape(t)
    return np.meshgrid(t.x0 + np.arange(nx) * t.cell, t.y0 + np.arange(ny) * t.cell)


def build_soil(t: Terrain, piles: list, materials: list[Material], rng: np.random.Generator) -> Soil:
    """The scenario's initial soil; roughness drawn from rng."""
    ny, nx = grid_shape(t)
    names = [m.name for m in materials]
    z = np.full((ny, nx), t.ground_z)
    if t.roughness > 0.0:
        noise = gaussian_filter(rng.standard_normal((ny, nx)), t.roughness_length / t.cell, mode="wrap")
        z += t.roughness * noise / max(noise.std(), 1e-12)
    mat = np.full((ny, nx), names.index(t.material), dtype=np.int16)
    X, Y = cell_centres(t)
    for s in t.segments:
        inside = (X >= s.x[0]) & (X <= s.x[1]) & (Y >= s.y[0]) & (Y <= s.y[1])
        mat[inside] = names.index(s.material)
        z[inside] += s.thickness
    soil = Soil(t.x0, t.y0, t.cell, z, mat, materials, datum=t.ground_z - DATUM_DEPTH)
    for p in piles:
        d = np.hypot(X - p.x, Y - p.y)
        thick = np.clip(p.height * (1.0 - d / p.radius), 0.0, None)
        k = names.index(p.material)
        jj, ii = np.nonzero(thick > 0.0)
        if len(jj) == 0:
            continue
        w = thick[jj, ii]
        # through Soil's own methods, so its surface bound and the hfield see the pile
        soil.deposit(jj, ii, w, float(w.sum() * materials[k].loose_density * soil.cell_area), k)
        soil.relax(*soil.window(jj, ii, int(p.radius / t.cell) + 5))
    return soil
