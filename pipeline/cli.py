"""`extwin` command line."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence


def _sim(args) -> int:
    from sim import InstabilityError, ScenarioError, UnreachableDig, load_scenario, simulate
    try:
        sc = load_scenario(args.scenario)
        if args.seed is not None:
            sc.seed = args.seed
        res = simulate(sc, args.out, progress=not args.quiet)
    except (ScenarioError, UnreachableDig, InstabilityError) as exc:
        where = "" if isinstance(exc, ScenarioError) else f"{args.scenario or 'default scenario'}: "
        print(f"error: {where}{exc}", file=sys.stderr)
        return 2
    print(f"scenario {sc.name} (seed {sc.seed}): {res.sim_time_s:.1f} s simulated in {res.wall_time_s:.1f} s "
          f"({res.sim_time_s / res.wall_time_s:.1f}x real time)")
    print(dig_table(res.digs))
    print(f"wrote {Path(args.out) / 'recording.mcap'}, truth.json, truth_terrain.npz, truth_trajectory.npz")
    return 0


def dig_table(digs: Sequence[Any]) -> str:
    """Per-dig truth of a simulation (sim.SimResult.digs) as a plain-text table: m³, m, N."""
    head = f"{'dig':>3} {'material':<18} {'bank cut m3':>11} {'loose carried m3':>16} {'contact depth m':>15} " \
           f"{'peak bucket F N':>15}"
    rows = [head, "-" * len(head)]
    for d in digs:
        rows.append(f"{d.index:>3} {d.material:<18} {d.bank_volume_cut_m3:>11.4f} {d.loose_volume_carried_m3:>16.4f} "
                    f"{d.contact_depth_m:>15.3f} {d.peak_bucket_net_force_measured_n:>15.0f}")
    return "\n".join(rows)


def _run(args) -> int:
    from pipeline.monitor import run_pipeline
    from pipeline.recording import RecordingError
    from pipeline.report import volume_table
    from sim import InstabilityError, ScenarioError, UnreachableDig, load_scenario, simulate
    try:
        sc = load_scenario(args.scenario)
        if args.seed is not None:
            sc.seed = args.seed
        out = Path(args.out or f"runs/{sc.name}")
        res = simulate(sc, out, progress=not args.quiet)
        st = run_pipeline(out / "recording.mcap", out / "truth.json", out=out, sim_s=res.wall_time_s)
    except (ScenarioError, UnreachableDig, RecordingError, InstabilityError) as exc:
        where = "" if isinstance(exc, (ScenarioError, RecordingError)) else f"{args.scenario or 'default scenario'}: "
        print(f"error: {where}{exc}", file=sys.stderr)
        return 2
    print(f"scenario {sc.name} (seed {sc.seed}): simulated {res.sim_time_s:.1f} s in {res.wall_time_s:.1f} s, "
          f"monitored in {st.timing_s['pipeline']:.1f} s")
    print(volume_table(st))
    print(f"wrote {st.metrics_file}, {st.report}, {out / 'plots'}")
    return 0


def _monitor(args) -> int:
    from pipeline.monitor import MonitorConfig, run_pipeline
    from pipeline.recording import RecordingError
    from pipeline.report import volume_table
    try:
        region = _parse_region(args.region) if args.region else None
        st = run_pipeline(args.recording, args.truth, MonitorConfig(region=region), out=args.out)
    except (RecordingError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(volume_table(st))
    print(f"wrote {st.metrics_file}, {st.report}")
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
    from perception.volume import cloud_cut_fill
    from pipeline.clouds import read_cloud
    try:
        roi = _parse_roi(args.roi) if args.roi else None
        ref, cur = read_cloud(args.ref), read_cloud(args.cur)
        v = cloud_cut_fill(ref, cur, args.cell, roi, args.fill, names=(args.ref, args.cur))
    except ValueError as exc:  # CloudError is one
        print(f"error: {exc}", file=sys.stderr)
        return 2
    res = {**v.as_dict(), "added_m3": -v.net_m3, "cell_m": args.cell, "points": [len(ref), len(cur)]}
    print(json.dumps(res) if args.json else f"{v.summary()}   (cells of {args.cell} m)")
    return 0


def _parse_roi(text: str) -> tuple[float, float, float, float]:
    try:
        x0, x1, y0, y1 = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--roi: expected xmin,xmax,ymin,ymax, got '{text}'") from None
    return x0, x1, y0, y1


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
