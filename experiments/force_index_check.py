"""Force index of scenario5d (paper §6.4.2, Table 3) against the twin's truth, and the machine's breakout force.

    .venv/bin/python experiments/force_index_check.py [--recording DIR] [--out DIR] [--scenario YAML]

Without --recording it simulates the scenario into --out (default /tmp/force_index_check) first. Per dig:
material, depth, the force index at the contact point (LVDT tip, recorded pressures), the median over the drag,
the true net force at the true contact point, the errors and whether the index lies in the paper's
1.9-2.3 kN. Exits 1 if the force index at the contact point (the paper's) of any dig misses its truth by more
than 3 % or lies outside the paper's range; the robust alternative (the median over the drag) is printed beside
it (FORCE_CALIBRATION.md).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from perception.force_index import dig_force_index
from perception.kinematics import Linkage
from perception.machine import Machine
from pipeline.recording import load_proprio

PAPER_RANGE_N = (1900.0, 2300.0)
TOLERANCE = 0.03
ROOT = Path(__file__).resolve().parents[1]


def breakout_force(m: Machine, lk: Linkage, n: int = 200) -> tuple[float, float]:
    """(max, min over the stroke) bucket breakout force at the tip, N: relief pressure on the head side through
    the linkage's virtual work (d stroke / d bucket angle x F_cyl / tip radius)."""
    c = m.cylinders["bucket"]
    f_cyl = m.hydraulics.relief_pressure * c.head_area - m.hydraulics.return_pressure * c.rod_area
    q0 = np.array([0.3, -1.2, 0.0])
    th = np.linspace(np.radians(m.joint_limits_deg["bucket"][0]), np.radians(m.joint_limits_deg["bucket"][1]), n)
    q = np.tile(q0, (n, 1))
    q[:, 2] = th
    s = lk.strokes(q)[:, 2]
    ok = np.isfinite(s) & (s >= 0) & (s <= c.stroke_max)
    ds = np.abs(np.gradient(s, th))  # m of stroke per rad of bucket angle: the cylinder's lever arm
    r_tip = float(np.linalg.norm(lk.bucket_t))
    f_tip = f_cyl * ds / r_tip
    return float(f_tip[ok].max()), float(f_tip[ok].min())


def evaluate(run: Path) -> list[dict]:
    """Per-dig force index against truth for a run folder holding recording.mcap and truth.json."""
    truth = json.loads((run / "truth.json").read_text())
    p = load_proprio(run / "recording.mcap")
    m = Machine.load()
    lk = Linkage.from_machine(m)
    c = m.cylinders["bucket"]
    rows = []
    for d in truth["digs"]:
        k = d["index"]
        r = dig_force_index(lk, p.t, p.strokes, p.swing, p.pressure_t["bucket/head"], p.pressure["bucket/head"],
                            p.pressure["bucket/rod"], c.head_area, c.rod_area, p.events, k)
        ft = d["force_index_truth_n"] if d["force_index_truth_n"] is not None else math.nan
        err = (r["force_index_n"] - ft) / abs(ft) if ft else math.nan
        fm = d["force_drag_median_truth_n"] if d["force_drag_median_truth_n"] is not None else math.nan
        err_med = (r["force_drag_median_n"] - fm) / abs(fm) if fm else math.nan
        cp_err = float(np.linalg.norm(np.subtract(r["contact_point"], d["contact_point"])))
        rows.append({"index": k, "material": d["material"], "depth_m": d["contact_depth_m"], **r,
                     "force_index_truth_n": ft, "force_drag_median_truth_n": fm,
                     "error": err, "error_median": err_med, "contact_point_error_m": cp_err,
                     "contact_time_truth_s": d["contact_time_s"],
                     "in_paper_range": PAPER_RANGE_N[0] <= r["force_index_n"] <= PAPER_RANGE_N[1],
                     "median_in_paper_range": PAPER_RANGE_N[0] <= r["force_drag_median_n"] <= PAPER_RANGE_N[1]})
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", type=Path, help="run folder with recording.mcap and truth.json")
    ap.add_argument("--out", type=Path, default=Path("/tmp/force_index_check"))
    ap.add_argument("--scenario", type=Path, default=ROOT / "experiments/scenarios/scenario5d.yaml")
    a = ap.parse_args(argv)
    run = a.recording
    if run is None:
        from sim import load_scenario, simulate
        res = simulate(load_scenario(a.scenario), a.out, progress=False)
        print(f"simulated {a.scenario.name}: {res.sim_time_s:.0f} s in {res.wall_time_s:.0f} s wall")
        run = a.out
    rows = evaluate(run)
    print(f"{'dig':>3} {'material':18} {'depth m':>7} | {'contact N':>9} {'truth N':>8} {'err %':>6} {'in range':>8} "
          f"| {'drag med':>8} {'truth N':>8} {'err %':>6} {'in range':>8} | {'cp err mm':>9} {'t_c s':>7} {'true':>7}")
    yn = {True: "yes", False: "NO"}
    for r in rows:
        print(f"{r['index']:>3} {r['material']:18} {r['depth_m']:7.3f} | {r['force_index_n']:9.0f} "
              f"{r['force_index_truth_n']:8.0f} {100 * r['error']:6.1f} {yn[r['in_paper_range']]:>8} | "
              f"{r['force_drag_median_n']:8.0f} {r['force_drag_median_truth_n']:8.0f} {100 * r['error_median']:6.2f} "
              f"{yn[r['median_in_paper_range']]:>8} | {1e3 * r['contact_point_error_m']:9.1f} "
              f"{r['contact_time_s']:7.2f} {r['contact_time_truth_s']:7.2f}")
    m = Machine.load()
    hi, lo = breakout_force(m, Linkage.from_machine(m))
    c = m.cylinders["bucket"]
    f_cyl = m.hydraulics.relief_pressure * c.head_area
    print(f"bucket cylinder at relief ({m.hydraulics.relief_pressure / 1e6:.1f} MPa): {f_cyl / 1e3:.1f} kN; "
          f"breakout force at the tip {lo / 1e3:.1f}-{hi / 1e3:.1f} kN over the bucket's range")
    bad = [r for r in rows if not (abs(r["error"]) <= TOLERANCE and r["in_paper_range"])]
    print("contact-point index: all digs within 3 % of truth and in 1.9-2.3 kN" if not bad else
          f"contact-point index: {len(bad)} of {len(rows)} digs miss 3 % or the paper's range")
    n_med = sum(abs(r["error_median"]) <= TOLERANCE for r in rows)
    print(f"drag-median index (the robust alternative): {n_med} of {len(rows)} digs within 3 % of truth")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
