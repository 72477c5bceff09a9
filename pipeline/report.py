"""report.md of a monitoring run (paper-style tables and figures) and the CLI's per-dig text table."""
from __future__ import annotations

from pathlib import Path

from perception.contract import GROUND_VOLUME
from pipeline.state import DigEstimate, RunState

SOIL_PLOT = "soil_confusion.png"


def _fmt(v, nd=4) -> str:
    return "—" if v is None else f"{v:.{nd}f}"


def _numbers(state: RunState, e: DigEstimate) -> tuple:
    """estimate, truth, error (m³), error (%) and the within-target verdict of a dig; None where absent."""
    truth, score = state.truth_of(e.index), state.score_of(e.index)
    est = None if e.ground is None else e.ground.volume.net_m3
    tru = None if truth is None else truth.ground_volume_truth_m3
    err = None if score is None else score.error_m3
    pct = 100.0 * err / tru if err is not None and tru else None
    return est, tru, err, pct, None if score is None else score.within_target


def dig_rows(state: RunState) -> list[str]:
    """The per-dig table as Markdown rows."""
    rows = ["| dig | estimate m³ | truth m³ | error m³ | error % | 1σ m³ | coverage | filled cells | "
            "registration fitness / RMSE mm | within target |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for e in state.estimates():
        est, tru, err, pct, ok = _numbers(state, e)
        v, r = None if e.ground is None else e.ground.volume, e.registration.result
        sigma, cov, filled = (None, None, "—") if v is None else (v.sigma_m3, v.coverage, v.filled_cells)
        rows.append(f"| {e.index} | {_fmt(est)} | {_fmt(tru)} | {_fmt(err)} | {_fmt(pct, 1)} | "
                    f"{_fmt(sigma)} | {_fmt(cov, 3)} | {filled} | {r.fitness:.3f} / {r.rmse * 1000:.1f}"
                    f"{'' if e.registration.accepted else ' (rejected)'} | {'—' if ok is None else ok} |")
    return rows


def volume_table(state: RunState) -> str:
    """Estimate vs truth per dig as a plain-text table (what `extwin run` and `extwin monitor` print)."""
    head = f"{'dig':>3} {'estimate m3':>11} {'truth m3':>9} {'error m3':>9} {'error %':>8} {'coverage':>8} {'ok':>4}"
    rows = [head, "-" * len(head)]
    f = lambda v, w, nd=4: f"{v:>{w}.{nd}f}" if v is not None else f"{'-':>{w}}"
    for e in state.estimates():
        est, tru, err, pct, ok = _numbers(state, e)
        cov = None if e.ground is None else e.ground.volume.coverage
        rows.append(f"{e.index:>3} {f(est, 11)} {f(tru, 9)} {f(err, 9)} {f(pct, 8, 1)} {f(cov, 8, 3)} "
                    f"{str('-' if ok is None else ok):>4}" + (f"  {e.note}" if e.note else ""))
    return "\n".join(rows + notices(state))


def notices(state: RunState) -> list[str]:
    """Lines about the recording when it is not whole: where its readable part ends, what is missing."""
    st = state.recording_status
    out = []
    if st is not None and st.notice():
        out.append(st.notice())
    caps, md = state.captures, state.metadata
    if caps is not None and caps.cut_off:
        out.append(f"capture of dig {', '.join(map(str, caps.cut_off))} cut off by the end of the file")
    if caps is not None and md is not None and md.digs is not None and len(caps.digs) < md.digs:
        out.append(f"{len(caps.digs)} of the scenario's {md.digs} digs are in the recording")
    return out


def soil_rows(state: RunState) -> list[str]:
    """The per-segment soil-class table (like the paper's), or the note why there is none."""
    sc = state.soil_classes
    if sc is None:
        return []
    lines = ["## Soil class per segment (CNN)", ""]
    info = sc.model_info.get("heldout")
    if sc.weights:
        acc = f"; held-out accuracy {info['accuracy'] * 100:.1f} % (n {info['n']})" if info else ""
        lines += [f"Weights {sc.weights}, classes {', '.join(sc.classes)}{acc}. Crops of the reference capture's "
                  "left image inside each segment, probabilities averaged.", ""]
    if sc.note:
        lines += [f"**Note:** {sc.note}", ""]
    if sc.segments:
        truth = state.soil_truth
        lines += ["| segment | CNN class | confidence | crops | true material | correct |", "|---|---|---|---|---|---|"]
        for s in sc.segments:
            t = None if truth is None else truth.get(s.name)
            ok = "—" if t is None or s.cnn_class is None else ("yes" if t == s.cnn_class else "no")
            cls = s.cnn_class or f"— ({s.note})"
            crops = f"{s.windows} × {s.window_px} px" if s.windows else "—"
            lines.append(f"| {s.name} | {cls} | {_fmt(s.cnn_confidence, 3)} | {crops} | {t or '—'} | {ok} |")
        lines.append("")
    return lines


def write_report(state: RunState) -> Path:
    """Output stage: out/report.md, showing the figures the plots stage wrote."""
    md = state.metadata
    head, _, tail = GROUND_VOLUME.text.partition(", ")  # "3 % or 0.002 m³", "whichever is larger"
    lines = [f"# Excavation monitoring report — {md.scenario}", "",
             f"Seed {md.seed}; grid cell {state.region.grid.cell} m; dig region "
             f"{len(state.region.polygon)}-gon. Direct estimation (paper §3.1, §6.2.2): stereo clouds in `world`, "
             "point-to-plane ICP on the ground outside the dig region, height grids, cut − fill against the "
             "pre-excavation reference.", "",
             f"Target (DESIGN.md): accumulated ground volume within {head} of truth{', ' + tail if tail else ''}.",
             "", *dig_rows(state), "", *[f"**Note:** {n}" for n in notices(state)], ""]
    for p in state.plots or []:
        if p.name == SOIL_PLOT:
            continue
        lines += [f"![{p.name}]({p.relative_to(state.out).as_posix()})", ""]
    lines += soil_rows(state)
    for p in state.plots or []:
        if p.name == SOIL_PLOT:
            lines += [f"![{p.name}]({p.relative_to(state.out).as_posix()})", ""]
    lines.append("Timing: " + ", ".join(f"{k} {v:.1f} s" for k, v in state.timing_s.items()))
    state.out.mkdir(parents=True, exist_ok=True)
    path = state.out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
