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
    p = sub.add_parser("schema", help="print the scenario schema as a Markdown table")
    p.set_defaults(func=_schema)
    args = ap.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
