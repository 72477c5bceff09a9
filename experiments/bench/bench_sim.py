"""Wall time of the twin on one scenario, three ways, as ratios to the physics-only run (printed, not asserted).

In one process: physics only (the dig plan replayed, the soil neither carved nor resisting), physics + soil,
and the full run with the stereo camera and the MCAP recording. Targets (issue 6): physics + soil <= 1.7x
and the full run <= 2.5x the physics-only wall time.

    python experiments/bench/bench_sim.py [SCENARIO]
"""
from __future__ import annotations

import sys
import tempfile
import time

from sim import load_scenario, simulate


def main() -> int:
    sc = load_scenario(sys.argv[1] if len(sys.argv) > 1 else None)
    # warm-up: imports, the model compiler and the soil's compiled kernels are one-off costs, not per run
    warm = load_scenario(sys.argv[1] if len(sys.argv) > 1 else None)
    warm.digs = warm.digs[:1]
    with tempfile.TemporaryDirectory() as d:
        simulate(warm, d, progress=False)
    results = {}
    runs = {"physics only": dict(cameras=False, soil_acts=False),
            "physics + soil": dict(cameras=False),
            "full: cameras, recording": dict()}
    for name, kw in runs.items():
        with tempfile.TemporaryDirectory() as d:
            t = time.perf_counter()
            r = simulate(sc, d if not kw else None, progress=False, **kw)
            results[name] = (r.sim_time_s, time.perf_counter() - t, r.physics_wall_s)
    ref = results["physics only"][1]
    print(f"scenario {sc.name}: {len(sc.digs)} digs")
    print(f"{'run':<26}{'sim s':>8}{'wall s':>8}{'mj_step s':>10}{'RTF':>8}{'wall / physics-only':>22}")
    for k, (s, w, p) in results.items():
        print(f"{k:<26}{s:>8.1f}{w:>8.2f}{p:>10.2f}{s / w:>8.1f}{w / ref:>22.2f}")
    print("targets: physics + soil <= 1.7x, full <= 2.5x the physics-only wall time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
