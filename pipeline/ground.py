"""Ground-volume stage: registered captures rasterised over the dig region, cut / fill against the reference."""
from __future__ import annotations

import numpy as np

from perception.heightmap import HeightGrid, fill_holes, rasterize_heights
from perception.volume import cut_fill_volume
from pipeline.state import DigRegion, GroundVolume, GroundVolumes, MonitorConfig, RunState


def height_grid(points: np.ndarray, region: DigRegion, cfg: MonitorConfig) -> HeightGrid:
    """(N,3) world points (m) on the region's grid; holes inside the region filled if cfg.fill_holes."""
    g = rasterize_heights(points, region.grid)
    return fill_holes(g, region.roi) if cfg.fill_holes else g


def ground_volumes(state: RunState) -> GroundVolumes:
    """The reference grid and, per dig with an accepted registration, its grid and volume (m³)."""
    cfg, region, caps = state.cfg, state.region, state.captures
    ref = height_grid(caps.reference.points, region, cfg)
    digs = {}
    for cap in caps.digs:
        check = state.registration[cap.index]
        if not check.accepted:
            continue  # a wrong alignment would give a wrong volume: none is better
        T = check.result.transform
        g = height_grid(cap.points @ T[:3, :3].T + T[:3, 3], region, cfg)
        digs[cap.index] = GroundVolume(g, cut_fill_volume(ref, g, region.roi))
    return GroundVolumes(ref, digs)
