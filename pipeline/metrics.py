"""metrics.json from the run state (DESIGN.md keys); the metrics-writing output stage."""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np

from perception.contract import DIG_KEYS, METRICS_KEYS, PAPER_CALIBRATION_OFFSET_M3
from perception.files import atomic_write
from perception.occlusion import CARRIED, FILLED, PLANE, SEEN, UNKNOWN
from perception.registration import rotation_error_deg
from pipeline import calibration as cal
from pipeline import occlusion as occ_stage
from pipeline.scoring import TRUTH_FIELDS
from pipeline.state import CalibrationFit, DigEstimate, RunState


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
    od = state.occlusion.digs.get(i) if state.occlusion else None
    if od is not None:
        row["coverage_split"] = od.split(state.region.roi)  # of the fused map the volume came from
    row.update(bucket_metrics(state, i))
    row.update(force_metrics(state, i))
    for k in DIG_KEYS:
        if k not in row and k not in TRUTH_FIELDS:
            row[k] = None  # a capability not built yet: the key is there, the value null
    return row


def bucket_metrics(state: RunState, index: int) -> dict:
    """One dig's bucket-volume keys (m³): estimate, 1σ, accumulated, registration, coverage, a note when null;
    with truth, the accumulated truth and the error / BUCKET_VOLUME verdict (null where there is no estimate)."""
    b = state.bucket_volumes.digs.get(index) if state.bucket_volumes else None
    v = None if b is None else b.volume
    row = {"bucket_volume_m3": None if v is None else v.volume_m3,
           "bucket_volume_sigma_m3": None if v is None else v.sigma_m3,
           "bucket_volume_accumulated_m3": None if b is None else b.accumulated_m3,
           "bucket_registration": None if v is None else {"fitness": v.fitness, "rmse_m": v.rmse_m,
                                                          "accepted": v.accepted, "transform": v.transform.tolist()},
           "bucket_coverage": None if v is None else v.coverage,
           "bucket_frames": None if b is None else b.frames}
    if row["bucket_volume_m3"] is None:
        if b is not None:
            why = b.note or (None if v is None else v.note)
        else:
            why = None if state.bucket_volumes is None else state.bucket_volumes.note or "no bucket scan of this dig"
        row["bucket_note"] = why or "no bucket camera"
    if state.truth_of(index) is not None:
        score = cal.bucket_score(state, index)
        row["bucket_volume_accumulated_truth_m3"] = cal.accumulated_bucket_truth(state).get(index)
        row["bucket_error_m3"] = None if score is None else score.error_m3
        row["bucket_within_target"] = None if score is None else score.within_target
    return row


def force_metrics(state: RunState, index: int) -> dict:
    """One dig's force index (N: the paper's net force at the contact point, world m), the drag's median (N),
    the map cells it went to; with truth, the simulator's true values and the errors (%)."""
    mp = state.map5d
    f = mp.forces.get(index) if mp is not None else None
    if f is None:
        return {"force_index_n": None, "force_index_drag_median_n": None, "contact_point": None,
                "force_note": "no force index for this dig"}
    row = {"force_index_n": f.force_index_n, "force_index_drag_median_n": f.force_index_drag_median_n,
           "contact_point": f.contact_point, "contact_time_s": f.contact_time_s, "force_cells": f.cells}
    if f.note:
        row["force_note"] = f.note
    t = state.map5d_truth
    if t is not None:
        for key in ("force_index_n", "force_index_drag_median_n"):
            est, tru = row[key], t[key].get(index)
            row[key.replace("_n", "_truth_n")] = tru
            row[key.replace("_n", "_error_pct")] = None if est is None or not tru else 100.0 * (est - tru) / abs(tru)
        cp = t["contact_point"].get(index)
        row["contact_point_error_m"] = None if cp is None or f.contact_point is None else \
            float(math.dist(f.contact_point, cp))
    return row


def _finite(v):
    return v if not isinstance(v, float) or math.isfinite(v) else None


def fit_metrics(fit: CalibrationFit | None) -> dict | None:
    """A calibration fit as JSON: slope, offset_m3 (m³), r2, n, swell, source; non-finite numbers as null."""
    return None if fit is None else {k: _finite(v) for k, v in asdict(fit).items()}


def calibration_metrics(state: RunState) -> dict | None:
    """metrics.json `calibration`: this run's fit, the applied one, per-dig predictions (scored with truth), the
    truth fit, the Table 2 average difference (estimated, true) beside the paper's; None before the stage runs."""
    c = state.calibration
    if c is None:
        return None
    rows = cal.table2_rows(state)
    return {"fit": fit_metrics(c.fit), "applied": fit_metrics(c.applied),
            "in_sample": None if c.applied is None else c.applied.source == cal.THIS_RUN,
            "predicted": [asdict(p) for p in cal.predictions(state)],
            "truth_fit": fit_metrics(cal.truth_fit(state)),
            "mean_difference_m3": cal.mean_difference([r["ground_m3"] for r in rows],
                                                      [r["bucket_accumulated_m3"] for r in rows]),
            "mean_difference_truth_m3": cal.mean_difference([r["ground_truth_m3"] for r in rows],
                                                            [r["bucket_accumulated_truth_m3"] for r in rows]),
            "paper_offset_m3": PAPER_CALIBRATION_OFFSET_M3, "note": c.note}


def recording_metrics(state: RunState) -> dict | None:
    """Where the readable part of the recording ends, whether it was truncated or corrupt, digs read."""
    st = state.recording_status
    if st is None:
        return None
    return {**st.as_dict(), "digs_planned": state.metadata.digs if state.metadata else None,
            "digs_read": len(state.captures.digs) if state.captures else None,
            "captures_cut_off": list(state.captures.cut_off) if state.captures else []}


def map5d_metrics(state: RunState) -> dict | None:
    """map5d (DESIGN.md keys): the LAS file, the map's segments (intensity, force index, depth, CNN class,
    material from intensity alone and fused; with truth, the true material and both accuracies), and the CNN
    class of each configured terrain segment."""
    mp, sc = state.map5d, state.soil_classes
    if mp is None and sc is None:
        return None
    out: dict = {"path": None, "segments": [], "terrain_segments": terrain_segment_metrics(state)}
    if sc is not None:
        out["soil_cnn"] = {"weights": sc.weights, "classes": sc.classes}
    if mp is None or mp.grid is None:
        out["note"] = mp.note if mp is not None else None
        return out
    g = mp.grid.grid
    out.update(path=None if mp.las is None else mp.las.name, ply=None if mp.ply is None else mp.ply.name,
               grid={"x0": g.x0, "y0": g.y0, "cell": g.cell, "nx": g.nx, "ny": g.ny}, scans=mp.scans,
               reference_scans=mp.reference_scans, coverage=mp.coverage)
    truth = (state.map5d_truth or {}).get("segments") if state.map5d_truth else None
    hits = {"intensity_only": 0, "fused": 0}
    for s in mp.segments:
        row = {"name": f"map_segment_{s.label}", **asdict(s)}
        row.pop("label")
        if truth is not None:
            row["material_truth"] = truth.get(s.label)
            row["material_truth_share"] = state.map5d_truth.get("segment_share", {}).get(s.label)
            row["correct"] = row["material_truth"] == s.material_estimate
            row["correct_intensity_only"] = row["material_truth"] == s.material_intensity
            hits["fused"] += row["correct"]
            hits["intensity_only"] += row["correct_intensity_only"]
        out["segments"].append(row)
    if truth is not None and mp.segments:
        out["accuracy"] = {k: v / len(mp.segments) for k, v in hits.items()}
        out["materials_unrecovered"] = [{"material": m, "area_m2": a}
                                        for m, a in state.map5d_truth.get("unrecovered", [])]
    if mp.splits:
        out["splits"] = list(mp.splits)
    if mp.note:
        out["note"] = mp.note
    return out


def terrain_segment_metrics(state: RunState) -> list[dict]:
    """The soil CNN's class of each configured (or the scenario's) terrain segment; material_truth only where
    a truth file gave the segments."""
    sc = state.soil_classes
    if sc is None:
        return []
    truth = state.soil_truth
    segs = []
    for s in sc.segments:
        row = {"name": s.name, "polygon": s.polygon, "cnn_class": s.cnn_class, "cnn_confidence": s.cnn_confidence,
               "cnn_probabilities": s.probabilities, "cnn_windows": s.windows, "cnn_window_px": s.window_px,
               "image_box": s.image_box}
        if s.note:
            row["note"] = s.note
        if truth is not None:
            row["material_truth"] = truth.get(s.name)
            row["cnn_correct"] = None if s.cnn_class is None or s.name not in truth else s.cnn_class == truth[s.name]
        segs.append(row)
    return segs


def occlusion_metrics(state: RunState) -> dict | None:
    """metrics.json `occlusion` (DESIGN.md keys), at the last fused map: occluded, filled (rebuilt from the
    bucket's path) and unresolved cells, and with truth the rebuilt volume's deviation (m³); per dig the same,
    the reference's unseen and completed cells and the self-filter's removed points."""
    occ = state.occlusion
    if occ is None:
        return None
    roi = state.region.roi
    per = {}
    for i, od in sorted(occ.digs.items()):
        per[i] = {**occ_stage.counts(od, roi), "coverage_split": od.split(roi), "rebuilt_sigma_m": od.sigma_m,
                  "swell": od.swell, "swell_source": od.swell_source}
        if od.note:
            per[i]["note"] = od.note
        if state.occlusion_truth and i in state.occlusion_truth:
            per[i].update(state.occlusion_truth[i])
    out = {"occluded_cells": None, "filled_cells": None, "unresolved_cells": None, "volume_deviation_m3": None}
    if per:
        last = per[max(per)]
        out.update({k: last.get(k) for k in ("occluded_cells", "filled_cells", "carried_cells", "unresolved_cells",
                                             "volume_deviation_m3", "occluded_dug_cells_empty")})
    out.update(reference={"unseen_cells": int((roi & ~np.isin(occ.reference_labels, (SEEN, FILLED))).sum()),
                          "completed_cells": int((roi & (occ.reference_labels == CARRIED)).sum()),
                          "plane_cells": int((roi & (occ.reference_labels == PLANE)).sum()),
                          "unknown_cells": int((roi & (occ.reference_labels == UNKNOWN)).sum()),
                          "spike_cells": occ.reference_spike_cells},
               self_filter={"removed_points": occ.removed_points,
                            "note": state.captures.self_filter_note if state.captures else None},
               max_hole_cells=state.cfg.max_hole_cells, ray_attribution=state.cfg.ray_attribution,
               ray_passes=state.cfg.ray_passes if state.cfg.ray_attribution else 0,
               cut_edge_cells=state.cfg.cut_edge_cells, envelope_at_centre=state.cfg.envelope_at_centre,
               older_trench_check=state.cfg.older_trench_check and state.cfg.wall_check,
               rim_check=state.cfg.rim_check and state.cfg.wall_check,
               reference_despike=state.cfg.reference_despike, digs=per,
               note=occ.note)
    return out


def mount_metrics(state: RunState) -> dict | None:
    """Where the maps put the reference capture's frame in world (pipeline.registration.mount)."""
    mt = state.mount
    if mt is None:
        return None
    return {"transform": mt.transform.tolist(), "translation_m": mt.transform[:3, 3].tolist(),
            "rotation_deg": rotation_error_deg(mt.transform[:3, :3], np.eye(3)), "captures": mt.captures,
            "note": mt.note}


def metrics_dict(state: RunState) -> dict:
    """The metrics of a run (DESIGN.md keys; JSON-ready)."""
    g = state.region.grid
    m = {"scenario": state.metadata.scenario, "seed": state.metadata.seed, "dig_region": state.region.polygon,
         "grid": {"x0": g.x0, "y0": g.y0, "cell": g.cell, "nx": g.nx, "ny": g.ny},
         "recording": recording_metrics(state),
         "digs": [dig_metrics(state, e) for e in state.estimates()],
         "map5d": map5d_metrics(state), "calibration": calibration_metrics(state),
         "occlusion": occlusion_metrics(state), "mount": mount_metrics(state)}
    for k in METRICS_KEYS:
        m.setdefault(k, None)
    m["timing_s"] = dict(state.timing_s)
    return m


def write_metrics(state: RunState) -> Path:
    """Output stage: out/metrics.json, written atomically (a reader never sees half a file)."""
    state.out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(metrics_dict(state), indent=1)
    return atomic_write(state.out / "metrics.json", lambda p: p.write_text(text))
