"""The monitoring run: STAGES over a typed RunState, from a recording (twin or field) to metrics and report.

A stage is a plain function of the state that returns one part, stored in the state field it names.
Estimation stages always run; scoring stages only with a truth file; output stages only with an output
folder. A new capability is a new module with its stage function, one RunState field and one line below.
A stage may carry a view hook, `view(state, log)` in its own module: with an output folder (and cfg.view) it
logs that stage's layers into view.rrd right after the stage ran (pipeline.viewer.ViewLog).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from pipeline import (bucket, calibration, ground, map5d, metrics, occlusion, plots, reading, registration, report,
                      scoring, soil_classes)
from pipeline import viewer
from pipeline.logs import use_map
from pipeline.recording import RecordingError
from pipeline.state import MonitorConfig, RunState

ESTIMATE, SCORE, OUTPUT = "estimate", "score", "output"


@dataclass(frozen=True)
class Stage:
    """fn(state) returns the part stored in state.<adds>; kind says when it runs (and if it is timed); view,
    if any, logs the part into the run's view.rrd."""
    adds: str
    fn: Callable[[RunState], Any]
    kind: str = ESTIMATE
    view: Callable[[RunState, viewer.ViewLog], None] | None = None


STAGES: tuple[Stage, ...] = (
    Stage("recording_status", reading.recording_status),
    Stage("metadata", reading.metadata),
    Stage("region", reading.dig_region),
    Stage("captures", reading.captures),
    Stage("registration", registration.registrations),
    Stage("mount", registration.mount),
    # the bucket's loads before the occlusion stage: where the soil class of a cut is unknown, the load of a dig
    # whose bucket did not fill tells the swell of its spill (occlusion.bucket_swells)
    Stage("bucket_scans", bucket.bucket_scans, view=bucket.view_bucket_scans),
    Stage("bucket_volumes", bucket.bucket_volumes, view=bucket.view_bucket_volumes),
    Stage("occlusion", occlusion.occlusion, view=occlusion.view_occlusion),
    Stage("ground", ground.ground_volumes, view=ground.view_ground),
    Stage("soil_classes", soil_classes.soil_classes),
    Stage("calibration", calibration.calibration, view=calibration.view_calibration),
    Stage("map5d", map5d.map5d, view=map5d.view_map5d),
    # new estimation stages (occlusion fill, ...) go here
    Stage("truth", scoring.read_truth, SCORE),
    Stage("scores", scoring.scores, SCORE, view=scoring.view_scores),
    Stage("soil_truth", soil_classes.soil_truth, SCORE),
    Stage("map5d_truth", map5d.map5d_truth, SCORE, view=map5d.view_map5d_truth),
    Stage("occlusion_truth", occlusion.occlusion_truth, SCORE),
    Stage("map5d_files", map5d.write_map5d, OUTPUT),
    Stage("plots", plots.write_plots, OUTPUT),
    Stage("view", viewer.write_view, OUTPUT),
    Stage("report", report.write_report, OUTPUT),
    Stage("metrics_file", metrics.write_metrics, OUTPUT),
)


def _runs(stage: Stage, state: RunState) -> bool:
    if stage.kind == SCORE:
        return state.truth_path is not None
    if stage.kind == OUTPUT:
        return state.out is not None
    return True


def run_pipeline(recording: str | Path, truth: str | Path | None = None, cfg: MonitorConfig | None = None,
                 out: str | Path | None = None, sim_s: float | None = None,
                 stages: Sequence[Stage] = STAGES) -> RunState:
    """Run the stages over a recording; scored if truth is given, written to out if given; times in s."""
    state = RunState(Path(recording), None if truth is None else Path(truth), cfg or MonitorConfig(),
                     None if out is None else Path(out))
    if state.truth_path is not None and not state.truth_path.is_file():
        raise RecordingError(f"{truth}: no such truth file")
    if sim_s is not None:
        state.timing_s["sim"] = sim_s
    # the readers (recording.iter_messages, ...) find this recording's topic map in pipeline.logs' registry
    with use_map(state.recording, state.cfg.topics):
        _run_stages(state, stages)
    return state


def _run_stages(state: RunState, stages: Sequence[Stage]) -> None:
    """The stages in order, each result stored in its RunState field; pipeline time in s."""
    busy = 0.0
    viewing = state.out is not None and getattr(state.cfg, "view", True)
    try:
        for stage in stages:
            if not hasattr(state, stage.adds):
                raise AttributeError(f"stage {stage.fn.__name__}: RunState has no field '{stage.adds}'")
            if not _runs(stage, state):
                continue
            t0 = time.perf_counter()
            setattr(state, stage.adds, stage.fn(state))
            if stage.kind != OUTPUT:  # writing the report is not monitoring latency
                busy += time.perf_counter() - t0
                state.timing_s["pipeline"] = busy
            if viewing and stage.view is not None and getattr(state, stage.adds) is not None:
                t0 = time.perf_counter()
                stage.view(state, viewer.view_of(state))
                state.timing_s["view"] = state.timing_s.get("view", 0.0) + time.perf_counter() - t0
    finally:
        if state.viewlog is not None:   # a stage failed before the view stage closed it
            state.viewlog.close()
            state.viewlog = None


def monitor(recording: str | Path, truth: str | Path | None = None, cfg: MonitorConfig | None = None) -> dict:
    """The metrics dict (DESIGN.md keys) of a recording, nothing written."""
    return metrics.metrics_dict(run_pipeline(recording, truth, cfg))
