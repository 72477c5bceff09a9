"""Ground-volume stage: registered captures rasterised over the dig region, cut / fill against the reference.

No volume without coverage: a region the reference does not see at all is an error; a dig whose capture
measures less than cfg.min_coverage of the region gets no volume, and a note saying why.
"""
from __future__ import annotations

import numpy as np

from perception.contract import WORLD
from perception.heightmap import HeightGrid, fill_holes, rasterize_heights
from perception.occlusion import SEEN
from perception.volume import cut_fill_volume
from pipeline.recording import RecordingError
from pipeline.state import DigRegion, GroundVolume, GroundVolumes, MonitorConfig, RunState
from pipeline.viewer import ViewLog, capture_times, colormap, grid_mesh, map_image, value_range


def height_grid(points: np.ndarray, region: DigRegion, cfg: MonitorConfig) -> HeightGrid:
    """(N,3) world points (m) on the region's grid; holes inside the region filled if cfg.fill_holes."""
    g = rasterize_heights(points, region.grid)
    return fill_holes(g, region.roi) if cfg.fill_holes else g


def ground_volumes(state: RunState) -> GroundVolumes:
    """The reference grid and, per dig with an accepted registration and enough coverage, its grid and volume:
    from the occlusion stage's fused maps (seen + rebuilt from the bucket's path) where that stage ran."""
    cfg, region, caps = state.cfg, state.region, state.captures
    if state.occlusion is not None:
        return _fused_volumes(state)
    raw = rasterize_heights(state.reference_points(), region.grid)
    seen = float((raw.known & region.roi).sum() / region.roi.sum())
    if seen == 0.0:
        source = "--region" if cfg.region is not None else "the metadata's dig region"
        raise RecordingError(f"{state.recording}: {source}: no reference point falls inside it (outside what "
                             f"the camera saw, or outside the terrain)")
    ref = fill_holes(raw, region.roi) if cfg.fill_holes else raw
    digs, notes = {}, {}
    for cap in caps.digs:
        check = state.registration[cap.index]
        if not check.accepted:
            continue  # a wrong alignment would give a wrong volume: none is better
        T = state.capture_to_world(cap.index)
        g = height_grid(cap.points @ T[:3, :3].T + T[:3, 3], region, cfg)
        v = cut_fill_volume(ref, g, region.roi, cfg.lod_k)
        if v.coverage < cfg.min_coverage:
            notes[cap.index] = (f"coverage {v.coverage:.3f} of the dig region is below {cfg.min_coverage}: "
                                f"no volume")
            continue
        digs[cap.index] = GroundVolume(g, v)
    return GroundVolumes(ref, digs, notes)


def _fused_volumes(state: RunState) -> GroundVolumes:
    """Volumes between the occlusion stage's reference and fused maps; coverage gate on what the map knows."""
    cfg, region, occ = state.cfg, state.region, state.occlusion
    roi = region.roi
    if not (roi & (occ.reference_labels == SEEN)).any():   # the reference capture's own points, not the plane
        source = "--region" if cfg.region is not None else "the metadata's dig region"
        raise RecordingError(f"{state.recording}: {source}: no reference point falls inside it (outside what "
                             f"the camera saw, or outside the terrain)")
    digs, notes = {}, {}
    for i, od in occ.digs.items():
        v = cut_fill_volume(occ.reference, od.fused, roi, cfg.lod_k)
        known = float((roi & occ.reference.known & od.fused.known).sum() / roi.sum())
        if known < cfg.min_coverage:
            notes[i] = (f"coverage {known:.3f} of the dig region (seen, carried or rebuilt) is below "
                        f"{cfg.min_coverage}: no volume")
            continue
        digs[i] = GroundVolume(od.fused, v)
    return GroundVolumes(occ.reference, digs, notes)


def ground_rows(state: RunState) -> list[tuple[float, int, np.ndarray]]:
    """(capture time s, truth state k: 0 the reference, i + 1 after dig i, height grid m) of each estimated map."""
    gv = state.ground
    t_ref, t_of, _ = capture_times(state)
    return [(t_ref, 0, gv.reference.mean)] + [(t_of[i], i + 1, gv.digs[i].grid.mean) for i in sorted(gv.digs)
                                              if i in t_of]


def view_ground(state: RunState, v: ViewLog) -> None:
    """View hook: each estimated map as a mesh in world (coloured by height) and as height and change maps."""
    gv, rr = state.ground, v.rr
    rows = ground_rows(state)
    g, ref = gv.reference.grid, gv.reference.mean
    hmin, hmax = value_range(ref)
    dlim = value_range(np.concatenate([(z - ref).ravel() for _, _, z in rows[1:]]), symmetric=True) \
        if len(rows) > 1 else (-0.1, 0.1)
    for t, k, z in rows:
        verts, tri, keep = grid_mesh(z, g.x0, g.y0, g.cell)
        v.log(f"{WORLD}/estimate/ground", rr.Mesh3D(vertex_positions=verts, triangle_indices=tri,
                                                    vertex_colors=colormap(z.ravel()[keep], hmin, hmax)), t=t)
        v.log("maps/ground/height", rr.Image(map_image(z, hmin, hmax, "terrain")), t=t)
        if k > 0:
            v.log("maps/ground/change", rr.Image(map_image(z - ref, *dlim, "RdBu_r")), t=t)
    v.dig_points("dig/ground_volume/estimate", [(t_k, gv.digs[k - 1].volume.net_m3) for t_k, k, _ in rows[1:]],
                 "ground_volume estimate (m3, accumulated)")
