"""The monitoring run: a recording (twin or field) -> per-dig ground volumes -> metrics.json.

Stereo captures (the burst of frames after each '/events/dig' capture marker, or one per cloud when a
field log has no markers) are brought into `world` by the camera extrinsic in /tf_static, registered to
the pre-excavation reference on the ground outside the dig region, rasterised, and differenced.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.heightmap import Grid, HeightGrid, elevation_points, fill_holes, rasterize_heights
from perception.registration import register
from perception.volume import cut_fill_volume, polygon_mask
from pipeline.clouds import pointcloud2_xyz
from pipeline.recording import RecordingError, iter_messages, read_metadata

CAMERA_FRAME = "stereo_left_optical"


@dataclass
class MonitorConfig:
    """Defaults run with no configuration; lengths in m."""
    cell: float = 0.02
    registration: str = "icp_point_to_plane"
    min_fitness: float = 0.6        # inlier fraction below which a registration is rejected
    max_rmse: float = 0.03          # m
    max_distance: float = 0.04      # m, ICP correspondence distance
    registration_cell: float = 0.05  # m, the clouds are averaged into an elevation model this fine first
    stable_margin: float = 0.25     # m kept clear around the dig region when registering
    fill_holes: bool = True
    region: list | None = None      # dig region polygon [[x, y], ...]; default: the recording's metadata


@dataclass
class Capture:
    kind: str
    index: int
    t: float
    points: np.ndarray  # (N,3) world
    frames: int = 0


def _quat_matrix(q) -> np.ndarray:
    w, x, y, z = q.w, q.x, q.y, q.z
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def read_captures(path: str | Path) -> list[Capture]:
    """Stereo captures of a recording, in world coordinates (extrinsic from /tf_static)."""
    extr = None
    events: list[tuple[float, str, int]] = []
    clouds: list[tuple[float, np.ndarray]] = []
    for m in iter_messages(path, {"/tf_static", "/events/dig", "/stereo/points"}):
        if m.topic == "/tf_static":
            for tf in m.msg.transforms:
                if tf.child_frame_id == CAMERA_FRAME:
                    if tf.header.frame_id != "world":
                        raise RecordingError(f"{path}: /tf_static: {CAMERA_FRAME} is not given in world")
                    tr = tf.transform.translation
                    extr = (_quat_matrix(tf.transform.rotation), np.array([tr.x, tr.y, tr.z]))
        elif m.topic == "/events/dig":
            if m.msg.phase in ("reference", "capture"):
                events.append((m.t, m.msg.phase, int(m.msg.index)))
            else:
                events.append((m.t, "other", int(m.msg.index)))
        else:
            if m.msg.header.frame_id != CAMERA_FRAME:
                raise RecordingError(f"{path}: /stereo/points: frame '{m.msg.header.frame_id}', "
                                     f"expected {CAMERA_FRAME}")
            clouds.append((m.t, pointcloud2_xyz(m.msg)))
    if not clouds:
        raise RecordingError(f"{path}: topic /stereo/points is missing or empty")
    if extr is None:
        raise RecordingError(f"{path}: /tf_static has no transform world -> {CAMERA_FRAME}")
    R, t = extr
    caps: list[Capture] = []
    if not any(e[1] == "reference" for e in events):
        # a field log without markers: every cloud is a capture, the first the reference
        for k, (tc, p) in enumerate(clouds):
            caps.append(Capture("reference" if k == 0 else "capture", k - 1 if k else 0, tc, p @ R.T + t, 1))
        return caps
    for k, (te, kind, idx) in enumerate(events):
        if kind == "other":
            continue
        t_next = events[k + 1][0] if k + 1 < len(events) else math.inf
        pts = [p for tc, p in clouds if te <= tc < t_next]
        if pts:
            caps.append(Capture(kind, idx, te, np.concatenate(pts) @ R.T + t, len(pts)))
    return caps


def _stable(points: np.ndarray, region: list, margin: float) -> np.ndarray:
    """Points away from the dig region (grown by margin): the scene that does not change."""
    p = np.asarray(region, float)
    c = p.mean(axis=0)
    grown = c + (p - c) * (1.0 + margin / max(np.linalg.norm(p - c, axis=1).min(), 1e-6))
    return points[~polygon_mask(points[:, 0], points[:, 1], grown)]


def monitor(recording: str | Path, truth: str | Path | None = None, cfg: MonitorConfig | None = None,
            progress: bool = False) -> dict:
    """Run the direct volume estimation over a recording; returns the metrics dict (DESIGN.md keys)."""
    t_start = time.perf_counter()
    cfg = cfg or MonitorConfig()
    meta = read_metadata(recording)
    region = cfg.region or meta.get("dig_region")
    if not region:
        raise RecordingError(f"{recording}: no dig region in the metadata; give one with --region")
    caps = read_captures(recording)
    ref = next((c for c in caps if c.kind == "reference"), None)
    if ref is None:
        raise RecordingError(f"{recording}: no reference capture before the first dig")
    reg = np.asarray(region, float)
    pad = 4 * cfg.cell
    grid = Grid.covering(reg[:, 0].min() - pad, reg[:, 0].max() + pad, reg[:, 1].min() - pad,
                         reg[:, 1].max() + pad, cfg.cell)
    X, Y = grid.centres()
    roi = polygon_mask(X, Y, region)
    ref_grid = _grid(ref.points, grid, roi, cfg)
    ref_stable = elevation_points(_stable(ref.points, region, cfg.stable_margin), cfg.registration_cell)
    truth_digs = {}
    if truth is not None:
        truth_digs = {d["index"]: d for d in json.loads(Path(truth).read_text())["digs"]}
    digs = []
    grids = {"reference": ref_grid}
    caps_after = [c for c in caps if c.kind == "capture"]
    for cap in caps_after:
        src = elevation_points(_stable(cap.points, region, cfg.stable_margin), cfg.registration_cell)
        if len(src) < 10 or len(ref_stable) < 10:
            raise RecordingError(f"{recording}: capture after dig {cap.index} sees too little ground outside "
                                 f"the dig region to register")
        r = register(src, ref_stable, cfg.registration, max_distance=cfg.max_distance,
                     voxel=cfg.registration_cell / 2)
        accepted = r.fitness >= cfg.min_fitness and r.rmse <= cfg.max_rmse
        row = {"index": cap.index, "registration": {"method": r.method, "fitness": r.fitness, "rmse_m": r.rmse,
                                                    "accepted": accepted, "transform": r.transform.tolist()},
               "frames": cap.frames}
        if accepted:
            pts = cap.points @ r.transform[:3, :3].T + r.transform[:3, 3]
            g = _grid(pts, grid, roi, cfg)
            grids[cap.index] = g
            v = cut_fill_volume(ref_grid, g, roi)
            row.update(ground_volume_m3=v.net_m3, ground_volume_sigma_m3=v.sigma_m3, coverage=v.coverage,
                       cut_m3=v.cut_m3, fill_m3=v.fill_m3, filled_cells=v.filled_cells)
        else:
            row.update(ground_volume_m3=None, ground_volume_sigma_m3=None, coverage=None,
                       note=f"registration rejected (fitness {r.fitness:.2f}, rmse {r.rmse * 1000:.1f} mm)")
        td = truth_digs.get(cap.index)
        if td is not None:
            row["ground_volume_truth_m3"] = td["ground_volume_truth_m3"]
            row["bank_volume_truth_m3"] = td["bank_volume_truth_m3"]
            row["bucket_volume_truth_m3"] = td["bucket_volume_truth_m3"]
            row["material"] = td["material"]
            if row["ground_volume_m3"] is not None:
                err = row["ground_volume_m3"] - td["ground_volume_truth_m3"]
                tol = max(0.03 * abs(td["ground_volume_truth_m3"]), 0.002)
                row.update(error_m3=err, within_target=bool(abs(err) <= tol))
        for k in ("bucket_volume_m3", "bucket_volume_accumulated_m3", "force_index_n", "contact_point"):
            row.setdefault(k, None)  # later capabilities (bucket camera, force index) fill these
        digs.append(row)
    metrics = {"scenario": meta.get("scenario", Path(recording).stem), "seed": meta.get("seed"),
               "dig_region": region, "grid": {"x0": grid.x0, "y0": grid.y0, "cell": grid.cell, "nx": grid.nx,
                                              "ny": grid.ny},
               "digs": digs, "calibration": None, "occlusion": None, "map5d": None,
               "timing_s": {"pipeline": time.perf_counter() - t_start}}
    metrics["_grids"] = grids  # for the report; dropped before writing
    metrics["_captures"] = (ref, caps_after[-1] if caps_after else None)
    return metrics


def _grid(points: np.ndarray, grid: Grid, roi: np.ndarray, cfg: MonitorConfig) -> HeightGrid:
    g = rasterize_heights(points, grid)
    return fill_holes(g, roi) if cfg.fill_holes else g


def write_metrics(metrics: dict, out: Path) -> Path:
    """metrics.json without the in-memory extras, written atomically."""
    clean = {k: v for k, v in metrics.items() if not k.startswith("_")}
    path = out / "metrics.json"
    tmp = path.with_name("metrics.json.tmp")
    tmp.write_text(json.dumps(clean, indent=1))
    tmp.replace(path)
    return path
