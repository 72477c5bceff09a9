"""Scoring stages, apart from estimation: read truth.json, compare the estimates with it.

They run only when a truth file is given; a field log never reaches them.
"""
from __future__ import annotations

import json
from dataclasses import fields

from perception.contract import GROUND_VOLUME
from pipeline.recording import RecordingError
from pipeline.state import DigScore, RunState, Truth, TruthDig

TRUTH_FIELDS = tuple(f.name for f in fields(TruthDig))  # per-dig truth.json fields, copied into metrics


def read_truth(state: RunState) -> Truth:
    """Per-dig truth from the truth file."""
    path = state.truth_path
    try:
        digs = json.loads(path.read_text())["digs"]
        return Truth({int(d["index"]): TruthDig(**{k: d[k] for k in TRUTH_FIELDS}) for d in digs})
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise RecordingError(f"{path}: not a usable truth file ({exc.__class__.__name__}: {exc})") from None


def scores(state: RunState) -> dict[int, DigScore]:
    """Per dig with an estimate and a truth: ground-volume error (m³) and the GROUND_VOLUME verdict."""
    out = {}
    for index, gv in state.ground.digs.items():
        truth = state.truth_of(index)
        if truth is not None:
            est, tru = gv.volume.net_m3, truth.ground_volume_truth_m3
            out[index] = DigScore(est - tru, GROUND_VOLUME.within(est, tru))
    return out
