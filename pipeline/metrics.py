"""metrics.json from the run state (DESIGN.md keys); the metrics-writing output stage."""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

from perception.contract import DIG_KEYS, METRICS_KEYS
from pipeline.scoring import TRUTH_FIELDS
from pipeline.state import DigEstimate, RunState


def dig_metrics(state: RunState, est: DigEstimate) -> dict:
    """One dig's metrics row: estimates, then truth and score where they exist, then later keys as null."""
    r, i = est.registration.result, est.index
    row = {"index": i, "registration": {"method": r.method, "fitness": r.fitness, "rmse_m": r.rmse,
                                        "accepted": est.registration.accepted, "transform": r.transform.tolist()},
           "frames": est.capture.frames}
    if est.ground is not None:
        v = est.ground.volume
        row.update(ground_volume_m3=v.net_m3, ground_volume_sigma_m3=v.sigma_m3, coverage=v.coverage,
                   cut_m3=v.cut_m3, fill_m3=v.fill_m3, lod_k=v.lod_k, below_lod_cells=v.below_lod_cells,
                   filled_cells=v.filled_cells)
    else:
        row.update(ground_volume_m3=None, ground_volume_sigma_m3=None, coverage=None, note=est.note)
    truth, score = state.truth_of(i), state.score_of(i)
    if truth is not None:
        row.update(asdict(truth))
    if score is not None:
        row.update(asdict(score))
    for k in DIG_KEYS:
        if k not in row and k not in TRUTH_FIELDS:
            row[k] = None  # a capability not built yet: the key is there, the value null
    return row


def recording_metrics(state: RunState) -> dict | None:
    """Where the readable part of the recording ends, whether it was truncated or corrupt, digs read."""
    st = state.recording_status
    if st is None:
        return None
    return {**st.as_dict(), "digs_planned": state.metadata.digs if state.metadata else None,
            "digs_read": len(state.captures.digs) if state.captures else None,
            "captures_cut_off": list(state.captures.cut_off) if state.captures else []}


def map5d_metrics(state: RunState) -> dict | None:
    """map5d: the soil class of each terrain segment (DESIGN.md keys; the 5D-map issue fills path, intensity
    and force index, null until then); material_truth only where a truth file gave the segments."""
    sc = state.soil_classes
    if sc is None:
        return None
    truth = state.soil_truth
    segs = []
    for s in sc.segments:
        row = {"name": s.name, "polygon": s.polygon, "intensity_mean": None, "force_index_n": None,
               "cnn_class": s.cnn_class, "cnn_confidence": s.cnn_confidence, "cnn_probabilities": s.probabilities,
               "cnn_windows": s.windows, "cnn_window_px": s.window_px, "image_box": s.image_box}
        if s.note:
            row["note"] = s.note
        if truth is not None:
            row["material_truth"] = truth.get(s.name)
            row["cnn_correct"] = None if s.cnn_class is None or s.name not in truth else s.cnn_class == truth[s.name]
        segs.append(row)
    out = {"path": None, "segments": segs, "soil_cnn": {"weights": sc.weights, "classes": sc.classes}}
    if sc.note:
        out["note"] = sc.note
    return out


def metrics_dict(state: RunState) -> dict:
    """The metrics of a run (DESIGN.md keys; JSON-ready)."""
    g = state.region.grid
    m = {"scenario": state.metadata.scenario, "seed": state.metadata.seed, "dig_region": state.region.polygon,
         "grid": {"x0": g.x0, "y0": g.y0, "cell": g.cell, "nx": g.nx, "ny": g.ny},
         "recording": recording_metrics(state),
         "digs": [dig_metrics(state, e) for e in state.estimates()],
         "map5d": map5d_metrics(state)}
    for k in METRICS_KEYS:
        m.setdefault(k, None)
    m["timing_s"] = dict(state.timing_s)
    return m


def write_metrics(state: RunState) -> Path:
    """Output stage: out/metrics.json, written atomically (a reader never sees half a file)."""
    state.out.mkdir(parents=True, exist_ok=True)
    path = state.out / "metrics.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(metrics_dict(state), indent=1))
    tmp.replace(path)
    return path
