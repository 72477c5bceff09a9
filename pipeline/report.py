"""report.md of a monitoring run (paper-style tables and figures) and the CLI's per-dig text table."""
from __future__ import annotations

from pathlib import Path

from perception.contract import (BUCKET_VOLUME, CALIBRATED_GROUND_VOLUME, GROUND_VOLUME,
                                  PAPER_CALIBRATION_OFFSET_M3)
from perception.force_index import CONTACT_GUARD_S, CONTACT_WINDOW_S
from pipeline import calibration as cal
from pipeline.plots import OCCLUSION_PLOT
from pipeline.state import CalibrationFit, DigEstimate, RunState

SOIL_PLOT = "soil_confusion.png"
MAP5D_PLOT = "map5d.png"
BUCKET_PLOTS = ("bucket_vs_ground.png", "calibration_fit.png", "bucket_registration.png")  # plots.py writes them



def _before(guard_s: float) -> str:
    """'before' or 'ending G s before': the force index window's end, in words."""
    return "before" if guard_s <= 0 else f"ending {guard_s:g} s before"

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


def map5d_rows(state: RunState) -> list[str]:
    """The 5D map: a Table 3 analogue per map segment beside its true material, the force index per dig."""
    mp = state.map5d
    if mp is None:
        return []
    lines = ["## 5D map (paper §5, §6.4, Table 3)", ""]
    if mp.grid is None:
        return lines + [f"**Note:** {mp.note}", ""]
    g = mp.grid.grid
    lines += [f"LiDAR scans in `world` by the extrinsic: {mp.reference_scans} before the digs, {mp.scans} after "
              f"the last; cells of {g.cell} m; {_fmt(100 * mp.coverage, 1) if mp.coverage is not None else '—'} % "
              "of the dig region's cells observed. Intensity corrected for range and incidence; force index: the "
              "bucket cylinder's net force (eq. 14) at each dig's contact point (its Hann-weighted mean over the "
              f"{CONTACT_WINDOW_S:g} s {_before(CONTACT_GUARD_S)} the lowest tip point), on the cells its "
              "edge swept. "
              "Files: `map5d.las` (LAS 1.4, extra dimensions force_index, soil_class), `map5d.ply`.", ""]
    truth = (state.map5d_truth or {}).get("segments") if state.map5d_truth else None
    lines += ["| segment | cells | intensity | force index (N) | dig depth (m) | CNN class | material (intensity) "
              "| material (fused) | true material |", "|---|---|---|---|---|---|---|---|---|"]
    hits = [0, 0]
    for s in mp.segments:
        t = None if truth is None else truth.get(s.label)
        hits[0] += t == s.material_intensity
        hits[1] += t == s.material_estimate
        lines.append(f"| map_segment_{s.label} | {s.cells} | {_fmt(s.intensity_mean, 1)} | "
                     f"{_fmt(s.force_index_n, 0)} | {_fmt(s.depth_m, 3)} | {s.cnn_class or '—'} | "
                     f"{s.material_intensity} | {s.material_estimate} | {t or '—'} |")
    if truth is not None and mp.segments:
        n = len(mp.segments)
        lines += ["", f"Material per segment: {hits[0]}/{n} from the corrected intensity alone, {hits[1]}/{n} from "
                  "the fused layers (intensity, force index, depth, CNN)."]
        missed = state.map5d_truth.get("unrecovered", [])
        if missed:
            lines += ["", "True materials without a segment of their own (merged into another's, where its majority "
                      "is counted): " + ", ".join(f"{m} ({_fmt(a, 2)} m²)" for m, a in missed) + "."]
    lines += [""] + [f"Split by the force index: {n}." for n in mp.splits] if mp.splits else []
    ft = (state.map5d_truth or {}).get("force_index_n", {}) if state.map5d_truth else {}
    fd = (state.map5d_truth or {}).get("force_index_drag_median_n", {}) if state.map5d_truth else {}
    lines += ["", "Force index: the paper's net force at the contact point (the lowest tip point; the map's layer), "
              f"the Hann-weighted mean over the {CONTACT_WINDOW_S:g} s {_before(CONTACT_GUARD_S)} the bucket reaches it; "
              "beside it the robust alternative, "
              "the median over the drag.", "",
              "| dig | force index (N) | true (N) | drag median (N) | true (N) | contact point (m) | map cells |",
              "|---|---|---|---|---|---|---|"]
    for i, f in sorted(mp.forces.items()):
        cp = "—" if f.contact_point is None else ", ".join(f"{v:.3f}" for v in f.contact_point)
        lines.append(f"| {i} | {_fmt(f.force_index_n, 0)} | {_fmt(ft.get(i), 0)} | "
                     f"{_fmt(f.force_index_drag_median_n, 0)} | "
                     f"{_fmt(fd.get(i), 0)} | {cp} | {f.cells} |" + (f" {f.note}" if f.note else ""))
    return lines + [""]


def _within(text: str) -> str:
    """A target's text as a phrase: "within 5 % or 0.001 m³ of truth, whichever is larger"."""
    head, _, tail = text.partition(", ")
    return f"within {head} of truth{', ' + tail if tail else ''}"


def _has_bucket(state: RunState) -> bool:
    return state.bucket_volumes is not None and bool(state.bucket_volumes.digs)


def _yes(ok) -> str:
    return "—" if ok is None else ("yes" if ok else "no")


def _fit_row(name: str, f: CalibrationFit | None) -> str:
    if f is None:
        return f"| {name} | — | — | — | — | — |"
    g = lambda v, nd: _fmt(v if v == v else None, nd)  # NaN (not given, or no swell explains the slope): —
    return f"| {name} | {f.slope:.4f} | {f.offset_m3:.4f} | {g(f.r2, 4)} | {f.n or '—'} | {g(f.swell, 3)} |"


def bucket_rows(state: RunState) -> list[str]:
    """The bucket-volume section (paper §6.2.1, §6.2.3): per-dig bucket volume, the Table 2 analogue, the
    calibration fits beside the paper's offset, the ground predicted from bucket volumes; one line without it."""
    if not _has_bucket(state):
        why = state.bucket_volumes.note if state.bucket_volumes is not None and state.bucket_volumes.note else \
            "no bucket camera in this recording"
        return [f"**Bucket volume:** {why}: no bucket volume and no ground-vs-bucket calibration.", ""]
    bv = state.bucket_volumes
    lines = ["## Bucket volume (paper §6.2.1)", "",
             f"Bucket-camera scans after each dig, registered to the CAD mesh {bv.mesh}; loose volume between the "
             f"soil surface and the bucket's inner surface. Target: {_within(BUCKET_VOLUME.text)}.", "",
             "| dig | bucket m³ | truth m³ | error m³ | error % | 1σ m³ | coverage | registration fitness / RMSE mm | "
             "frames | within target |", "|---|---|---|---|---|---|---|---|---|---|"]
    for i in sorted(bv.digs):
        b, truth, score = bv.digs[i], state.truth_of(i), cal.bucket_score(state, i)
        v = b.volume
        tru = None if truth is None else truth.bucket_volume_truth_m3
        err = None if score is None else score.error_m3
        pct = 100.0 * err / tru if err is not None and tru else None
        reg = "—" if v is None else f"{v.fitness:.3f} / {v.rmse_m * 1000:.1f}{'' if v.accepted else ' (rejected)'}"
        est = _fmt(b.volume_m3) if b.volume_m3 is not None else f"— ({b.note or (v.note if v else 'no scan')})"
        lines.append(f"| {i} | {est} | {_fmt(tru)} | {_fmt(err)} | {_fmt(pct, 1)} | "
                     f"{_fmt(None if v is None else v.sigma_m3)} | {_fmt(None if v is None else v.coverage, 3)} | "
                     f"{reg} | {b.frames} | {_yes(None if score is None else score.within_target)} |")
    rows = cal.table2_rows(state)
    lines += ["", "## Ground vs accumulated bucket volume (paper Table 2, §6.2.3)", "",
              "Accumulated since the reference, m³; difference = ground − accumulated bucket. Truth: the twin's true "
              "ground volume and the sum of the true loose volumes in the bucket.", "",
              "| dig | ground estimate | ground truth | accumulated bucket estimate | accumulated bucket truth | "
              "difference estimate | difference truth |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['index']} | {_fmt(r['ground_m3'])} | {_fmt(r['ground_truth_m3'])} | "
                     f"{_fmt(r['bucket_accumulated_m3'])} | {_fmt(r['bucket_accumulated_truth_m3'])} | "
                     f"{_fmt(r['difference_m3'])} | {_fmt(r['difference_truth_m3'])} |")
    mean = cal.mean_difference([r["ground_m3"] for r in rows], [r["bucket_accumulated_m3"] for r in rows])
    mean_t = cal.mean_difference([r["ground_truth_m3"] for r in rows],
                                 [r["bucket_accumulated_truth_m3"] for r in rows])
    lines += [f"| average | | | | | {_fmt(mean)} | {_fmt(mean_t)} |", "",
              f"Average difference: the paper's Table 2 gives {PAPER_CALIBRATION_OFFSET_M3:.3f} m³ (ground above the "
              "accumulated bucket volume).", ""]
    c = state.calibration
    if c is None:
        return lines
    lines += ["### Calibration: ground = slope × accumulated bucket + offset", "",
              "slope = 1 / (1 + swell) when the ground loses only what the bucket carries (loose volume = bank "
              "volume × (1 + swell)); the offset (cumulative m³) is a one-time loss; a loss repeated every dig "
              "(carry-back, spill per dig) shows as slope.", "",
              "| fit | slope | offset m³ | r² | digs | swell |", "|---|---|---|---|---|---|",
              _fit_row("this run (estimates)", c.fit), _fit_row("truth (the twin, exact)", cal.truth_fit(state))]
    if c.applied is not None and c.applied is not c.fit:
        lines.append(_fit_row(f"applied: {c.applied.source}", c.applied))
    lines += [f"| paper, Table 2 (average difference; slope not given) | — | {PAPER_CALIBRATION_OFFSET_M3:.3f} | — | "
              "15 | — |", ""]
    if c.note:
        lines += [f"**Note:** {c.note}", ""]
    preds = cal.predictions(state)
    if preds:
        sample = "in sample: fitted on this run" if c.applied is c.fit else f"out of sample: fitted on " \
                                                                            f"{c.applied.source}"
        lines += [f"### Ground volume predicted from bucket volumes alone ({sample})", "",
                  f"Target: {_within(CALIBRATED_GROUND_VOLUME.text)} (the true ground volume).", "",
                  "| dig | accumulated bucket m³ | predicted ground m³ | ground estimate (stereo) m³ | truth m³ | "
                  "error m³ | error % | within target |", "|---|---|---|---|---|---|---|---|"]
        for p in preds:
            lines.append(f"| {p.index} | {_fmt(p.bucket_accumulated_m3)} | {_fmt(p.ground_predicted_m3)} | "
                         f"{_fmt(p.ground_estimate_m3)} | {_fmt(p.ground_volume_truth_m3)} | {_fmt(p.error_m3)} | "
                         f"{_fmt(p.error_pct, 1)} | {_yes(p.within_target)} |")
        lines.append("")
    return lines


def occlusion_rows(state: RunState) -> list[str]:
    """The occlusion section: per dig the fused map's cells (seen, rebuilt from the bucket's path, unknown) and,
    with truth, the rebuilt volume against the true surface."""
    from perception.occlusion import FALLBACK_MAX_M
    from pipeline.occlusion import counts
    occ = state.occlusion
    if occ is None or not occ.digs:
        return []
    roi = state.region.roi
    lines = ["## Occlusion: the ground rebuilt from the bucket's trajectory (paper §4, §6.3)", "",
             "Points on the machine (posed from the joint states) are removed first"
             + (", and each stereo point is counted where its ray meets the ground, not where its depth noise put "
                "it (ray attribution)" if state.cfg.ray_attribution else "") + ". Unseen cells are told apart "
             "from the rays: out of view, in a shadow (terrain or machine), or a stereo dropout; only dropouts of "
             f"at most {state.cfg.max_hole_cells} cells are interpolated. A cell the bucket cut whole that reads "
             f"over {FALLBACK_MAX_M} m above its lowest pass (more where a deep dig's spill must fit on its cut) "
             "holds a trench wall's points (wall readings): it is unknown, as is a rim behind the far wall read well "
             "under its last measurement (rim readings; no bucket went down there). Cells the bucket passed are rebuilt from "
             "its swept envelope (LVDT strokes + swing → kinematics → CAD mesh).", "",
             "| dig | seen | carried | rebuilt | unknown | occluded cells | rebuilt cells | unresolved | "
             "wall readings | rim readings | spill's swell | rebuilt − true (m³) | occluded dug cells left empty |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    truth = state.occlusion_truth or {}
    for i, od in sorted(occ.digs.items()):
        sp, c, t = od.split(roi), counts(od, roi), truth.get(i, {})
        dev = t.get("volume_deviation_m3")
        lines.append(f"| {i} | {sp['seen']:.3f} | {sp['carried']:.3f} | {sp['rebuilt']:.3f} | {sp['unknown']:.3f} | "
                     f"{c['occluded_cells']} | {c['filled_cells']} | {c['unresolved_cells']} | "
                     f"{c['wall_reading_cells']} | {c['rim_reading_cells']} | {_swell_cell(od)} | {'—' if dev is None else f'{-dev:+.4f}'} | "
                     f"{t.get('occluded_dug_cells_empty', '—')} |")
    removed = ", ".join(f"{k} {v}" for k, v in occ.removed_points.items())
    lines += ["", f"Self-filter: points removed as the machine's: {removed}." if removed else "", ""]
    if occ.note:
        lines += [f"**Note:** {occ.note}", ""]
    return lines


def _swell_cell(od) -> str:
    """A dig's spill swell and where it came from, short: "0.12 (sand)", "0.16 (load of dig 0)", "0.30 (default)",
    "0.20 (configured)"."""
    if od.swell is None:
        return "—"
    src = od.swell_source or ""
    how = (src.split()[2] if src.startswith("soil class") else "configured" if src.startswith("MonitorConfig")
           else " ".join(["load", *src.split()[2:5]]) if src.startswith("bucket load of dig") else "default")
    return f"{od.swell:.2f} ({how})"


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
        if p.name in (SOIL_PLOT, MAP5D_PLOT, OCCLUSION_PLOT) or p.name in BUCKET_PLOTS:
            continue
        lines += [f"![{p.name}]({p.relative_to(state.out).as_posix()})", ""]
    lines += occlusion_rows(state)
    for p in state.plots or []:
        if p.name == OCCLUSION_PLOT:
            lines += [f"![{p.name}]({p.relative_to(state.out).as_posix()})", ""]
    lines += bucket_rows(state)
    for p in state.plots or []:
        if p.name in BUCKET_PLOTS:
            lines += [f"![{p.name}]({p.relative_to(state.out).as_posix()})", ""]
    lines += soil_rows(state)
    for p in state.plots or []:
        if p.name == SOIL_PLOT:
            lines += [f"![{p.name}]({p.relative_to(state.out).as_posix()})", ""]
    lines += map5d_rows(state)
    for p in state.plots or []:
        if p.name == MAP5D_PLOT:
            lines += [f"![{p.name}]({p.relative_to(state.out).as_posix()})", ""]
    lines.append("Timing: " + ", ".join(f"{k} {v:.1f} s" for k, v in state.timing_s.items()))
    state.out.mkdir(parents=True, exist_ok=True)
    path = state.out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
