"""The ground-vs-bucket calibration (issue 8 item 5; paper §6.2.3, Table 2, Fig. 20).

Estimation stage `calibration`: a least-squares line ground = slope * bucket_accumulated + offset_m3 through this
run's digs that have both a ground estimate (stereo, accumulated since the reference) and an accumulated bucket
estimate (the loose volumes of the bucket scans, summed); and the ground volume predicted per dig from the bucket
volumes alone with the calibration applied: one fitted on another run (`MonitorConfig.calibration`, the paper's
Scenario 3 procedure: fitted on one scenario, applied to another) or else this run's own (in sample).

What slope and offset mean. A dig removes a bank volume V_b from the ground; in the bucket it is loose, V_l =
(1 + swell) V_b. Summed over digs, ground G_n = sum V_b and bucket B_n = sum V_l, so G = B / (1 + swell): the
slope is 1 / (1 + swell), and swell = 1 / slope - 1. A one-time constant loss shifts the line: the offset,
in cumulative m³ like the paper's Table 2 average difference of 0.018 m³ (ground - accumulated bucket), is soil
that the ground lost but no bucket scan counted (spilled beside the cut, or, with the opposite sign, counted
twice). A loss that repeats every dig adds a term in the number of digs n: material left in the bucket after each
dump and scanned again with the next load (carry-back c) makes B_n = (1 + swell) G_n + (n - 1) c, and a spill of
about c' per dig that no bucket held makes G_n = B_n / (1 + swell) + n c'. Where the digs are alike (B_n ≈ n b)
such a term looks like a change of slope, not of offset, and the fitted "swell" then holds it too. The truth fit
(`truth_fit`: the twin's true ground volume against its true accumulated loose volume) gives the exact slope and
offset of the simulated machine, so the estimated fit can be judged against it, apart from the sensors.

Scoring (only with truth, in metrics and report; no truth is read by the stage): each prediction's error against
`ground_volume_truth_m3` and the CALIBRATED_GROUND_VOLUME verdict; the bucket volume of each dig against
`bucket_volume_truth_m3` and BUCKET_VOLUME.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from perception.contract import BUCKET_VOLUME, CALIBRATED_GROUND_VOLUME
from pipeline.state import Calibration, CalibrationFit, DigScore, RunState
from pipeline.viewer import ViewLog, capture_times

THIS_RUN = "this run"        # CalibrationFit.source of a fit made on the run itself
TRUTH = "truth"              # CalibrationFit.source of the fit of the twin's true volumes
MIN_DIGS = 2
_DEGENERATE_REL = 1e-9       # accumulated bucket volumes spread less than this (relative) give no slope


class CalibrationError(ValueError):
    """A calibration that cannot be fitted or read; one line naming the file and the field, or the digs."""


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _swell(slope: float) -> float:
    """1 / slope - 1 (dimensionless); NaN where the slope is not positive (no swell can explain it)."""
    return 1.0 / slope - 1.0 if slope > 0 else float("nan")


def fit_calibration(ground_m3: Sequence[float | None], bucket_accumulated_m3: Sequence[float | None],
                    source: str = THIS_RUN) -> CalibrationFit:
    """Least squares ground = slope * bucket_accumulated + offset_m3 (m³) over the digs where both are numbers.

    slope ≈ 1 / (1 + swell) (loose volume = bank volume × (1 + swell)), so swell = 1 / slope - 1 (NaN for a slope
    ≤ 0); offset_m3 is cumulative, a one-time loss (see the module docstring for losses repeated every dig).
    Raises CalibrationError with fewer than 2 such digs, or when their accumulated bucket volumes are all equal
    (the slope is then undetermined). r² = 1 - SS_res / SS_tot (1 where the ground volumes are all equal and the
    line goes through them); with 2 digs the line goes through both, r² = 1 says nothing."""
    if len(ground_m3) != len(bucket_accumulated_m3):
        raise CalibrationError(f"calibration: {len(ground_m3)} ground volumes but {len(bucket_accumulated_m3)} "
                               "accumulated bucket volumes")
    pairs = [(float(g), float(b)) for g, b in zip(ground_m3, bucket_accumulated_m3) if _number(g) and _number(b)]
    if len(pairs) < MIN_DIGS:
        raise CalibrationError(f"calibration: {len(pairs)} dig(s) with both a ground and an accumulated bucket "
                               f"volume, at least {MIN_DIGS} are needed")
    y, x = np.array(pairs).T
    spread = float(np.ptp(x))
    if spread <= _DEGENERATE_REL * max(float(np.abs(x).max()), 1e-12):
        raise CalibrationError(f"calibration: all {len(x)} digs have the same accumulated bucket volume "
                               f"({x[0]:.4f} m³): the slope is undetermined")
    (slope, offset), *_ = np.linalg.lstsq(np.column_stack([x, np.ones_like(x)]), y, rcond=None)
    res = y - (slope * x + offset)
    ss_res, ss_tot = float(res @ res), float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0 else 1.0
    return CalibrationFit(float(slope), float(offset), float(r2), len(x), _swell(float(slope)), source)


def predict_ground(fit: CalibrationFit, bucket_accumulated_m3) -> np.ndarray:
    """Ground volume (m³, accumulated) predicted from accumulated bucket volumes (m³): slope * b + offset_m3."""
    return fit.slope * np.asarray(bucket_accumulated_m3, float) + fit.offset_m3


def _field(path, obj: dict, where: str, key: str, positive: bool = False) -> float:
    v = obj.get(key)
    if v is None:
        raise CalibrationError(f"{path}: {where}{key}: missing")
    if not _number(v) or (positive and v <= 0):
        raise CalibrationError(f"{path}: {where}{key}: expected a finite{' positive' if positive else ''} number, "
                               f"got {v!r}")
    return float(v)


def load_calibration(path: str | Path) -> CalibrationFit:
    """A calibration fitted on another run: its metrics.json (`calibration.fit`) or a JSON with slope and
    offset_m3 (m³; top level or under `calibration`); a CalibrationError naming the file and the field otherwise."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise CalibrationError(f"{path}: cannot read the calibration file "
                               f"({exc.strerror or exc.__class__.__name__})") from None
    except ValueError as exc:  # bad JSON or bad UTF-8
        raise CalibrationError(f"{path}: not valid JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a JSON object with slope and offset_m3, or a metrics.json, "
                               f"got {type(data).__name__}")
    obj, where = data, ""
    if "slope" not in data and "calibration" in data:
        cal = data["calibration"]
        if not isinstance(cal, dict):
            raise CalibrationError(f"{path}: calibration: " + ("null (that run has no calibration)" if cal is None
                                                               else "expected an object"))
        obj, where = cal, "calibration."
        if "slope" not in cal:
            fit = cal.get("fit")
            if not isinstance(fit, dict):
                raise CalibrationError(f"{path}: calibration.fit: " + (
                    "null (that run fitted no calibration" + (f": {cal['note']})" if cal.get("note") else ")")
                    if fit is None else "expected an object with slope and offset_m3"))
            obj, where = fit, "calibration.fit."
    slope = _field(path, obj, where, "slope", positive=True)
    offset = _field(path, obj, where, "offset_m3")
    r2 = obj.get("r2")
    n = obj.get("n")
    return CalibrationFit(slope, offset, float(r2) if _number(r2) else float("nan"),
                          int(n) if isinstance(n, int) and not isinstance(n, bool) else 0, _swell(slope), str(path))


def _pairs(state: RunState) -> list[tuple[int, float | None, float | None]]:
    """(index, ground estimate m³, accumulated bucket estimate m³) per dig of the run, in capture order."""
    digs = state.bucket_volumes.digs if state.bucket_volumes else {}
    out = []
    for e in state.estimates() if state.captures else []:
        b = digs.get(e.index)
        out.append((e.index, None if e.ground is None else e.ground.volume.net_m3,
                    None if b is None else b.accumulated_m3))
    return out


def calibration(state: RunState) -> Calibration:
    """Estimation stage: this run's ground-vs-accumulated-bucket fit, the one applied (the configured file's, else
    this run's: in sample) and per dig the ground volume (m³) predicted from the bucket volumes with it."""
    given = None if state.cfg.calibration is None else load_calibration(state.cfg.calibration)
    bucket = state.bucket_volumes
    if bucket is None or not any(b.volume_m3 is not None for b in bucket.digs.values()):
        why = "no bucket camera" if bucket is None else (bucket.note or "no dig has a bucket volume")
        return Calibration(None, given, {}, f"{why}: no ground-vs-bucket calibration")
    pairs = _pairs(state)
    notes = []
    try:
        fit = fit_calibration([g for _, g, _ in pairs], [b for _, _, b in pairs])
    except CalibrationError as exc:
        fit = None
        notes.append(f"no fit on this run ({str(exc).removeprefix('calibration: ')})")
    applied = given or fit
    if given is not None:
        notes.append(f"applied: the calibration fitted on {given.source} (out of sample)")
    elif fit is not None:
        notes.append(f"applied: this run's own fit over {fit.n} digs (in sample: not a test of the prediction; "
                     "give a calibration fitted on another run)")
    acc = {b.index: b.accumulated_m3 for b in sorted(bucket.digs.values(), key=lambda b: b.index)
           if b.accumulated_m3 is not None}
    predicted = {} if applied is None else \
        {i: float(v) for i, v in zip(acc, predict_ground(applied, list(acc.values())))}
    return Calibration(fit, applied, predicted, "; ".join(notes) or None)


# --- scoring against truth (metrics and report; the stage reads no truth) -----------------------------------

def accumulated_bucket_truth(state: RunState) -> dict[int, float]:
    """Per truth dig, the sum of the true loose bucket volumes (m³) of it and the earlier digs."""
    if state.truth is None:
        return {}
    out, total = {}, 0.0
    for i in sorted(state.truth.digs):
        total += state.truth.digs[i].bucket_volume_truth_m3
        out[i] = total
    return out


def bucket_score(state: RunState, index: int) -> DigScore | None:
    """One dig's bucket-volume error (estimate - truth, m³) and the BUCKET_VOLUME verdict; None without either."""
    truth = state.truth_of(index)
    b = state.bucket_volumes.digs.get(index) if state.bucket_volumes else None
    if truth is None or b is None or b.volume_m3 is None:
        return None
    return DigScore(b.volume_m3 - truth.bucket_volume_truth_m3,
                    bool(BUCKET_VOLUME.within(b.volume_m3, truth.bucket_volume_truth_m3)))


def truth_fit(state: RunState) -> CalibrationFit | None:
    """The fit of the twin's true accumulated ground volume against its true accumulated loose bucket volume (m³):
    the simulated machine's exact slope (swell) and offset; None without truth or with fewer than 2 truth digs."""
    acc = accumulated_bucket_truth(state)
    try:
        return fit_calibration([state.truth.digs[i].ground_volume_truth_m3 for i in acc], list(acc.values()), TRUTH)
    except CalibrationError:
        return None


def mean_difference(ground_m3: Sequence[float | None], bucket_accumulated_m3: Sequence[float | None]) -> float | None:
    """Mean of ground - accumulated bucket (m³) over the digs with both: the paper's Table 2 "average" offset."""
    d = [g - b for g, b in zip(ground_m3, bucket_accumulated_m3) if _number(g) and _number(b)]
    return float(np.mean(d)) if d else None


@dataclass(frozen=True)
class Prediction:
    """One dig's ground volume predicted from bucket volumes (m³), beside the direct estimate and, with truth,
    its error (m³, %) and the CALIBRATED_GROUND_VOLUME verdict."""
    index: int
    bucket_accumulated_m3: float
    ground_predicted_m3: float
    ground_estimate_m3: float | None
    ground_volume_truth_m3: float | None
    error_m3: float | None
    error_pct: float | None
    within_target: bool | None


def predictions(state: RunState) -> list[Prediction]:
    """Per dig with a prediction (the calibration stage's), in dig order, scored where truth exists."""
    cal = state.calibration
    if cal is None:
        return []
    acc = {b.index: b.accumulated_m3 for b in state.bucket_volumes.digs.values()} if state.bucket_volumes else {}
    ground = {i: g for i, g, _ in _pairs(state)}
    out = []
    for i in sorted(cal.predicted_m3):
        p, truth = cal.predicted_m3[i], state.truth_of(i)
        t = None if truth is None else truth.ground_volume_truth_m3
        err = None if t is None else p - t
        out.append(Prediction(i, acc.get(i), p, ground.get(i), t, err,
                              100.0 * err / t if err is not None and t else None,
                              None if t is None else bool(CALIBRATED_GROUND_VOLUME.within(p, t))))
    return out


def table2_rows(state: RunState) -> list[dict]:
    """Per dig, the paper's Table 2 columns with truth beside each (m³; None where absent): ground, accumulated
    bucket, their difference (ground - bucket)."""
    acc_truth = accumulated_bucket_truth(state)
    rows = []
    for i, g, b in _pairs(state):
        truth = state.truth_of(i)
        gt, bt = (None, None) if truth is None else (truth.ground_volume_truth_m3, acc_truth.get(i))
        rows.append({"index": i, "ground_m3": g, "ground_truth_m3": gt, "bucket_accumulated_m3": b,
                     "bucket_accumulated_truth_m3": bt,
                     "difference_m3": None if g is None or b is None else g - b,
                     "difference_truth_m3": None if gt is None or bt is None else gt - bt})
    return rows


def view_calibration(state: RunState, v: ViewLog) -> None:
    """View hook: the ground volume predicted from the bucket volumes alone, per dig."""
    if state.captures is None:
        return
    _, t_of, _ = capture_times(state)
    v.dig_points("dig/calibration/predicted", [(t_of.get(i), p) for i, p in state.calibration.predicted_m3.items()],
                 "calibration predicted (m3, ground from bucket volumes)")
