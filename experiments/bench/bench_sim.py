"""Real-time factor of the twin on the default scenario (printed, not asserted).

Runs the same scenario three ways in one process: physics only (the dig plan replayed without soil),
physics + soil (the issue's target: >= 20x real time on the 2-core CI machine), and the full run with
the stereo camera and the MCAP recording. Ratios are against the physics-only run of this same process.

    python experiments/bench/bench_sim.py [SCENARIO]
"""
from __future__ import annotations

import sys
import tempfile
import time

import sim.run as run
from sim import load_scenario


def main() -> int:
    sc = load_scenario(sys.argv[1] if len(sys.argv) > 1 else None)
    results = {}
    orig_carve = run.Twin._carve
    # physics only: the same plan and servos, the soil neither carved nor resisting
    run.Twin._carve = lambda self, truth: None
    saved_fee = run.fee_resistance
    run.fee_resistance = lambda *a, **k: 0.0
    t = time.perf_counter()
    r = run.simulate(sc, None, progress=False, cameras=False)
    results["physics only"] = (r.sim_time_s, time.perf_counter() - t)
    run.Twin._carve, run.fee_resistance = orig_carve, saved_fee
    t = time.perf_counter()
    r = run.simulate(sc, None, progress=False, cameras=False)
    results["physics + soil"] = (r.sim_time_s, time.perf_counter() - t)
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        r = run.simulate(sc, d, progress=False)
        results["full: cameras, recording"] = (r.sim_time_s, time.perf_counter() - t)
    ref = results["physics only"][1]
    print(f"scenario {sc.name}: {len(sc.digs)} digs")
    print(f"{'run':<24}{'sim s':>8}{'wall s':>8}{'RTF':>8}{'wall / physics-only':>22}")
    for k, (s, w) in results.items():
        print(f"{k:<24}{s:>8.1f}{w:>8.2f}{s / w:>8.1f}{w / ref:>22.2f}")
    print("target: physics + soil RTF >= 20")
    return 0


if __name__ == "__main__":
    sys.exit(main())
