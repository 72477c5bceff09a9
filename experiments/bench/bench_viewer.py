"""Cost of writing view.rrd (pipeline/viewer.py), printed as a ratio of the monitoring run's wall time in the
same process (target <= 15 %; not asserted).

The recording is monitored once without the view (run_pipeline, every stage and output file: its wall time
W), then the view stage writes view.rrd from that run's state, twice: cold (this process's first rerun import
included, as in `extwin run`) and warm. Without a recording the default scenario is simulated first, and the
ratio to the whole `extwin run` (simulation + monitoring) is printed too. Wall and CPU seconds are both printed:
on a shared machine the wall time also counts the waits for a core.

    python experiments/bench/bench_viewer.py [RECORDING [TRUTH]]
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path


def timed(fn):
    """(wall s, CPU s, result) of one call."""
    t, c = time.perf_counter(), time.process_time()
    out = fn()
    return time.perf_counter() - t, time.process_time() - c, out


def main() -> int:
    from pipeline.monitor import run_pipeline
    from pipeline.state import MonitorConfig
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        sim_wall = None
        if len(sys.argv) > 1:
            rec = Path(sys.argv[1])
            truth = Path(sys.argv[2]) if len(sys.argv) > 2 else rec.with_name("truth.json")
            truth = truth if truth.is_file() else None
        else:
            from sim import load_scenario, simulate
            sim_wall, _, res = timed(lambda: simulate(load_scenario(None), d / "sim", progress=False))
            rec, truth = d / "sim" / "recording.mcap", d / "sim" / "truth.json"
        (d / "mon").mkdir()
        w_mon, c_mon, st = timed(lambda: run_pipeline(rec, truth, MonitorConfig(view=False), out=d / "mon"))
        from pipeline.viewer import write_recording_view
        npz = truth.with_name("truth_terrain.npz") if truth is not None else None
        rows = []
        for k in ("cold", "warm"):
            w, c, s = timed(lambda: write_recording_view(rec, d / f"view_{k}.rrd", st, npz))
            rows.append((k, w, c, s))
        size = (d / "view_warm.rrd").stat().st_size
        rec_mb = rec.stat().st_size / 1e6   # (a recording simulated here goes with the temporary folder)
    digs = len(st.captures.digs) if st.captures else 0
    print(f"{rec} ({rec_mb:.0f} MB, {digs} digs{', scored' if truth else ''}):")
    print(f"  monitoring without the view: {w_mon:.2f} s wall, {c_mon:.2f} s CPU "
          f"(estimation stages {st.timing_s.get('pipeline', float('nan')):.2f} s)")
    for k, w, c, s in rows:
        line = f"  view.rrd {k}: {w:.2f} s wall, {c:.2f} s CPU = {w / w_mon:.1%} of the monitoring's wall time"
        if sim_wall is not None:
            line += f", {w / (sim_wall + w_mon):.1%} of the whole run's ({sim_wall:.1f} s simulated + monitored)"
        print(line + "   (target <= 15 %)")
    s = rows[-1][3]
    print(f"  file {size / 1e6:.1f} MB, {len(s.entities)} entities; clouds: " + "; ".join(
        f"{n} {c.frames_logged}/{c.frames_read} frames, {c.points_logged}/{c.points_read} points, factor <= {c.max_factor}"
        for n, c in s.clouds.items() if c.frames_read))
    return 0


if __name__ == "__main__":
    sys.exit(main())
