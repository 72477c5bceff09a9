"""`extwin` command line."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _sim(args) -> int:
    from sim import ScenarioError, UnreachableDig, load_scenario, simulate
    try:
        sc = load_scenario(args.scenario)
        if args.seed is not None:
            sc.seed = args.seed
        res = simulate(sc, args.out, progress=not args.quiet)
    except (ScenarioError, UnreachableDig) as exc:
        where = "" if isinstance(exc, ScenarioError) else f"{args.scenario or 'default scenario'}: "
        print(f"error: {where}{exc}", file=sys.stderr)
        return 2
    print(f"scenario {sc.name} (seed {sc.seed}): {res.sim_time_s:.1f} s simulated in {res.wall_time_s:.1f} s "
          f"({res.sim_time_s / res.wall_time_s:.1f}x real time)")
    print(dig_table(res.digs))
    print(f"wrote {Path(args.out) / 'recording.mcap'}, truth.json, truth_terrain.npz, truth_trajectory.npz")
    return 0


def dig_table(digs) -> str:
    """Per-dig truth as a plain-text table."""
    head = f"{'dig':>3} {'material':<18} {'bank cut m3':>11} {'loose carried m3':>16} {'contact depth m':>15} " \
           f"{'peak bucket F N':>15}"
    rows = [head, "-" * len(head)]
    for d in digs:
        rows.append(f"{d.index:>3} {d.material:<18} {d.bank_volume_cut_m3:>11.4f} {d.loose_volume_carried_m3:>16.4f} "
                    f"{d.contact_depth_m:>15.3f} {d.peak_bucket_net_force_measured_n:>15.0f}")
    return "\n".join(rows)


def _volume_table(metrics: dict) -> str:
    head = f"{'dig':>3} {'estimate m3':>11} {'truth m3':>9} {'error m3':>9} {'error %':>8} {'coverage':>8} {'ok':>4}"
    rows = [head, "-" * len(head)]
    for d in metrics["digs"]:
        est, tru, err = d["ground_volume_m3"], d.get("ground_volume_truth_m3"), d.get("error_m3")
        f = lambda v, w, nd=4: f"{v:>{w}.{nd}f}" if v is not None else f"{'-':>{w}}"
        pct = 100 * err / tru if err is not None and tru else None
        rows.append(f"{d['index']:>3} {f(est, 11)} {f(tru, 9)} {f(err, 9)} {f(pct, 8, 1)} "
                    f"{f(d.get('coverage'), 8, 3)} {str(d.get('within_target', '-')):>4}")
    return "\n".join(rows)


def _monitor_into(recording: Path, truth: Path | None, out: Path, region=None, sim_s: float | None = None) -> dict:
    from pipeline.monitor import MonitorConfig, monitor, write_metrics
    from pipeline.report import write_report
    out.mkdir(parents=True, exist_ok=True)
    m = monitor(recording, truth, MonitorConfig(region=region))
    if sim_s is not None:
        m["timing_s"] = {"sim": sim_s, **m["timing_s"]}
    write_report(m, out)
    write_metrics(m, out)
    return m


def _run(args) -> int:
    from pipeline.recording import RecordingError
    from sim import ScenarioError, UnreachableDig, load_scenario, simulate
    try:
        sc = load_scenario(args.scenario)
        if args.seed is not None:
            sc.seed = args.seed
        out = Path(args.out or f"runs/{sc.name}")
        res = simulate(sc, out, progress=not args.quiet)
        m = _monitor_into(out / "recording.mcap", out / "truth.json", out, sim_s=res.wall_time_s)
    except (ScenarioError, UnreachableDig, RecordingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"scenario {sc.name} (seed {sc.seed}): simulated {res.sim_time_s:.1f} s in {res.wall_time_s:.1f} s, "
          f"monitored in {m['timing_s']['pipeline']:.1f} s")
    print(_volume_table(m))
    print(f"wrote {out / 'metrics.json'}, {out / 'report.md'}, {out / 'plots'}")
    return 0


def _monitor(args) -> int:
    from pipeline.recording import RecordingError
    try:
        region = _parse_region(args.region) if args.region else None
        truth = Path(args.truth) if args.truth else None
        if truth is not None and not truth.is_file():
            raise RecordingError(f"{truth}: no such truth file")
        m = _monitor_into(Path(args.recording), truth, Path(args.out), region=region)
    except (RecordingError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(_volume_table(m))
    print(f"wrote {Path(args.out) / 'metrics.json'}, {Path(args.out) / 'report.md'}")
    return 0


def _parse_region(text: str) -> list[list[float]]:
    try:
        pts = [[float(v) for v in p.split(",")] for p in text.split(";")]
    except ValueError:
        raise ValueError(f"--region: expected 'x,y;x,y;x,y', got '{text}'") from None
    if len(pts) < 3 or any(len(p) != 2 for p in pts):
        raise ValueError(f"--region: expected at least 3 'x,y' points, got '{text}'")
    return pts


def _volume(args) -> int:
    import json
    import numpy as np
    from perception.heightmap import Grid, fill_holes, rasterize_heights
    from perception.volume import cut_fill_volume
    from pipeline.clouds import CloudError, read_cloud
    try:
        ref, cur = read_cloud(args.ref), read_cloud(args.cur)
        if args.cell <= 0:
            raise CloudError(f"--cell: must be positive, got {args.cell}")
        if args.roi:
            try:
                x0, x1, y0, y1 = (float(v) for v in args.roi.split(","))
            except ValueError:
                raise CloudError(f"--roi: expected xmin,xmax,ymin,ymax, got '{args.roi}'") from None
            if x1 <= x0 or y1 <= y0:
                raise CloudError(f"--roi: min must be below max, got '{args.roi}'")
        else:
            both = np.vstack([ref[:, :2], cur[:, :2]])
            (x0, y0), (x1, y1) = both.min(0), both.max(0)
        grid = Grid.covering(x0, x1, y0, y1, args.cell)
        X, Y = grid.centres()
        box = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        g_ref, g_cur = rasterize_heights(ref, grid), rasterize_heights(cur, grid)
        for name, g in ((args.ref, g_ref), (args.cur, g_cur)):
            if not (g.known & box).any():
                raise CloudError(f"{name}: no point inside the region of interest")
        roi = box if args.roi else box & (g_ref.known | g_cur.known)
        if args.fill:
            g_ref, g_cur = fill_holes(g_ref, roi), fill_holes(g_cur, roi)
        v = cut_fill_volume(g_ref, g_cur, roi)
    except CloudError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # the reference is the lower (earlier) surface: material above it is fill, below it cut
    res = {"cut_m3": v.cut_m3, "fill_m3": v.fill_m3, "net_m3": v.net_m3, "added_m3": -v.net_m3,
           "coverage": v.coverage, "sigma_m3": v.sigma_m3, "cells": v.cells, "filled_cells": v.filled_cells,
           "cell_m": args.cell, "points": [len(ref), len(cur)]}
    if args.json:
        print(json.dumps(res))
    else:
        print(f"cut {v.cut_m3:.4f} m3   fill {v.fill_m3:.4f} m3   net (cut - fill) {v.net_m3:.4f} m3   "
              f"coverage {v.coverage:.3f}   1-sigma {v.sigma_m3:.4f} m3   ({v.cells} cells of {args.cell} m, "
              f"{v.filled_cells} filled)")
    return 0


def _schema(args) -> int:
    from sim import schema_rows
    print("| key | unit | default | meaning |\n|---|---|---|---|")
    for key, unit, default, doc in schema_rows():
        print(f"| `{key}` | {unit} | {('`' + default + '`') if default else ''} | {doc} |")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="extwin", description="Excavation digital twin and monitoring pipeline")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("sim", help="simulate a scenario: recording.mcap + truth files")
    p.add_argument("scenario", nargs="?", default=None, help="scenario YAML (default: the bundled default.yaml)")
    p.add_argument("--out", default="runs/sim", help="output folder (default: runs/sim)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_sim)
    p = sub.add_parser("run", help="simulate a scenario and monitor it: metrics.json, report.md, plots/")
    p.add_argument("scenario", nargs="?", default=None, help="scenario YAML (default: the bundled default.yaml)")
    p.add_argument("--out", default=None, help="output folder (default: runs/<scenario name>)")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
    p = sub.add_parser("monitor", help="monitor a recording (twin or field log)")
    p.add_argument("recording", help="recording.mcap")
    p.add_argument("--truth", default=None, help="truth.json to score against")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--region", default=None, help="dig region 'x,y;x,y;x,y;...' in world m "
                                                   "(default: the recording's metadata)")
    p.set_defaults(func=_monitor)
    p = sub.add_parser("volume", help="cut/fill volume between two point clouds (PLY, PCD, XYZ, LAS)")
    p.add_argument("ref", help="reference (earlier) cloud")
    p.add_argument("cur", help="current (later) cloud")
    p.add_argument("--cell", type=float, default=0.05, help="grid cell in m (default 0.05)")
    p.add_argument("--roi", default=None, help="xmin,xmax,ymin,ymax in m (default: the clouds' footprint)")
    p.add_argument("--fill", action="store_true", help="interpolate empty cells inside the ROI (reported)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_volume)
    p = sub.add_parser("schema", help="print the scenario schema as a Markdown table")
    p.set_defaults(func=_schema)
    args = ap.parse_args(_glue_negative_values(sys.argv[1:] if argv is None else argv))
    return args.func(args)


def _glue_negative_values(argv: list[str]) -> list[str]:
    """Let `--roi -1,1,-1,1` through: argparse would take '-1,1,...' for an option."""
    out, k = [], 0
    while k < len(argv):
        if argv[k] in ("--roi", "--region") and k + 1 < len(argv) and argv[k + 1].startswith("-"):
            out.append(f"{argv[k]}={argv[k + 1]}")
            k += 2
        else:
            out.append(argv[k])
            k += 1
    return out


if __name__ == "__main__":
    sys.exit(main())
