"""Scoring stages, apart from estimation: read truth.json, compare the estimates with it.

They run only when a truth file is given; a field log never reaches them. The truth file must belong to the
recording: its scenario name, seed and dig count are checked against the recording's metadata.
"""
from __future__ import annotations

import json
import math
import zipfile
from dataclasses import fields
from pathlib import Path

import numpy as np

from perception.contract import GROUND_VOLUME, WORLD
from pipeline.recording import RecordingError
from pipeline.state import DigScore, RunState, Truth, TruthDig
from pipeline.viewer import ViewLog, capture_times, colormap, map_image, value_range

TRUTH_FIELDS = tuple(f.name for f in fields(TruthDig))  # per-dig truth.json fields, copied into metrics


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def parse_truth(path, data) -> Truth:
    """Per-dig truth from a decoded truth.json; a RecordingError naming the file and the field otherwise."""
    if not isinstance(data, dict):
        raise RecordingError(f"{path}: expected a JSON object with 'digs', got {type(data).__name__}")
    digs = data.get("digs")
    if not isinstance(digs, list):
        raise RecordingError(f"{path}: digs: " + ("missing" if digs is None else "expected a list"))
    out = {}
    for k, d in enumerate(digs):
        if not isinstance(d, dict):
            raise RecordingError(f"{path}: digs[{k}]: expected an object")
        for key in ("index", *TRUTH_FIELDS):
            if key not in d:
                raise RecordingError(f"{path}: digs[{k}].{key}: missing")
            v = d[key]
            ok = isinstance(v, str) if key == "material" else \
                (isinstance(v, int) and not isinstance(v, bool) and v >= 0) if key == "index" else _number(v)
            if not ok:
                raise RecordingError(f"{path}: digs[{k}].{key}: not a valid value ({v!r})")
        if d["index"] in out:
            raise RecordingError(f"{path}: digs[{k}].index: dig {d['index']} appears twice")
        out[d["index"]] = TruthDig(**{key: d[key] for key in TRUTH_FIELDS})
    return Truth(out)


def read_truth_terrain(npz: Path) -> dict:
    """truth_terrain.npz: height (K, ny, nx) m per state (the reference, then after each dig), material (K, ny,
    nx) indices into names, x0, y0, cell (m); a RecordingError naming the file otherwise."""
    try:
        with np.load(npz) as z:
            return {"height": np.asarray(z["height"], float), "material": np.asarray(z["material"]),
                    "x0": float(z["x0"]), "y0": float(z["y0"]), "cell": float(z["cell"]),
                    "names": [str(n) for n in z["material_names"]]}
    except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        why = f"no field {exc}" if isinstance(exc, KeyError) else f"{exc.__class__.__name__}: {exc}"
        raise RecordingError(f"{npz}: unreadable truth terrain ({why})") from None


def truth_on_grid(tt: dict, grid) -> np.ndarray:
    """The true heights of every state (read_truth_terrain) bilinearly at a perception Grid's cell centres,
    (K, ny, nx) m; clamped to the terrain's edge cells outside it."""
    x0, y0, cell, H = tt["x0"], tt["y0"], tt["cell"], tt["height"]
    X, Y = grid.centres()
    fi, fj = (X - x0) / cell, (Y - y0) / cell
    i0, j0 = np.clip(np.floor(fi).astype(int), 0, H.shape[2] - 2), np.clip(np.floor(fj).astype(int), 0, H.shape[1] - 2)
    a, b = np.clip(fi - i0, 0, 1), np.clip(fj - j0, 0, 1)
    return ((1 - a) * (1 - b) * H[:, j0, i0] + a * (1 - b) * H[:, j0, i0 + 1] + (1 - a) * b * H[:, j0 + 1, i0]
            + a * b * H[:, j0 + 1, i0 + 1])


def read_truth(state: RunState) -> Truth:
    """Per-dig truth from the truth file, refused when it belongs to another scenario, seed or dig count."""
    path = state.truth_path
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read the truth file ({exc.strerror or exc.__class__.__name__})") \
            from None
    except ValueError as exc:  # bad JSON or bad UTF-8
        raise RecordingError(f"{path}: not valid JSON ({str(exc).splitlines()[0]})") from None
    truth = parse_truth(path, data)
    md = state.metadata
    checks = (("scenario", data.get("scenario"), md.scenario if "scenario" in md.record else None),
              ("seed", data.get("seed"), md.seed),
              ("dig count", len(truth.digs), md.digs))
    for name, theirs, ours in checks:
        if theirs is not None and ours is not None and theirs != ours:
            raise RecordingError(f"{path}: {name} {theirs!r} does not match the recording {state.recording} "
                                 f"({ours!r}): truth of another run")
    # same name, seed and dig count can still be another scenario: the twin writes its dig region to both
    theirs, ours = data.get("dig_region"), md.record.get("dig_region")
    if theirs is not None and ours is not None and not _same_polygon(theirs, ours):
        raise RecordingError(f"{path}: dig_region does not match the recording {state.recording}'s: truth of "
                             f"another run")
    return truth


def _same_polygon(a, b) -> bool:
    try:
        pa, pb = np.asarray(a, float), np.asarray(b, float)
    except (TypeError, ValueError):
        return False
    return pa.shape == pb.shape and bool(np.allclose(pa, pb, atol=1e-9))


def scores(state: RunState) -> dict[int, DigScore]:
    """Per dig with an estimate and a truth: ground-volume error (m³) and the GROUND_VOLUME verdict."""
    out = {}
    for index, gv in state.ground.digs.items():
        truth = state.truth_of(index)
        if truth is not None:
            est, tru = gv.volume.net_m3, truth.ground_volume_truth_m3
            out[index] = DigScore(est - tru, GROUND_VOLUME.within(est, tru))
    return out


def view_scores(state: RunState, v: ViewLog) -> None:
    """View hook: the estimated ground recoloured by its error against the true terrain (and the error maps),
    and each dig's true ground and bucket volumes beside the estimates."""
    from pipeline.ground import ground_rows
    rr = v.rr
    _, t_of, _ = capture_times(state)
    if state.ground is not None:
        g = state.ground.reference.grid
        errs = [(t, z, z - tz) for t, k, z in ground_rows(state) if (tz := v.truth_on(k, g)) is not None]
        if errs:
            elim = value_range(np.concatenate([e.ravel() for _, _, e in errs]), symmetric=True)
            for t, z, e in errs:   # same time as the ground stage's mesh: only its colours are replaced
                keep = np.flatnonzero(np.isfinite(z).ravel())   # the mesh's vertices (grid_mesh's order)
                v.log(f"{WORLD}/estimate/ground", rr.Mesh3D.from_fields(
                    vertex_colors=colormap(e.ravel()[keep], *elim, "RdBu_r")), t=t)
                v.log("maps/ground/error", rr.Image(map_image(e, *elim, "RdBu_r")), t=t)
            v.notes.append(f"world/estimate/ground and maps/ground/error: estimate - truth, blue "
                           f"-{elim[1] * 1000:.0f} mm to red +{elim[1] * 1000:.0f} mm")
    scans = state.bucket_scans or {}
    v.dig_points("dig/ground_volume/truth", [(t, state.truth_of(i) and state.truth_of(i).ground_volume_truth_m3)
                                             for i, t in t_of.items()], "ground_volume truth (m3, accumulated)")
    v.dig_points("dig/bucket_volume/truth", [(scans[i].t if i in scans else t,
                                              state.truth_of(i) and state.truth_of(i).bucket_volume_truth_m3)
                                             for i, t in t_of.items()], "bucket_volume truth (m3, that dig's load)")
