"""Cost of the occlusion work in the pipeline: the self-filter (inside the captures stage) and the occlusion
stage (visibility, dropout filling, swept envelope, fusion), per dig, printed against the 0.5 s-a-dig target
and as a ratio of the registration stage in the same process (not asserted).

Each is timed three times on the same state and the median printed, wall and CPU: on a shared machine the
wall time also counts the waits for a core.

    python experiments/bench/bench_occlusion.py RECORDING
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

TARGET_S_PER_DIG = 0.5


def timed(fn, repeat: int = 3):
    """(median wall s, median CPU s, last result) of `repeat` calls."""
    walls, cpus, out = [], [], None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), out


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__.strip().splitlines()[-1].strip())
        return 2
    from pipeline import occlusion, reading, registration
    from pipeline.monitor import STAGES, run_pipeline
    from pipeline.state import MonitorConfig
    rec = Path(sys.argv[1])
    names = [s.adds for s in STAGES]
    st = run_pipeline(rec, None, MonitorConfig(self_filter=False), stages=STAGES[:names.index("registration") + 1])
    n = len(st.captures.digs)
    raw = st.captures
    w_f, c_f, filtered = timed(lambda: occlusion.self_filter(st, reading.read_captures(rec, st.recording_status)), 1)
    w_r, c_r, _ = timed(lambda: reading.read_captures(rec, st.recording_status), 1)
    st.captures = raw
    w_reg, c_reg, _ = timed(lambda: registration.registrations(st), 1)
    w_o, c_o, occ = timed(lambda: occlusion.occlusion(st))
    filt = w_f - w_r
    print(f"{rec}: {n} digs")
    print(f"self-filter      {filt / (n + 1):.3f} s a capture (wall; read + filter {w_f:.2f} s, read alone {w_r:.2f} s)")
    print(f"occlusion stage  {w_o / n:.3f} s a dig wall, {c_o / n:.3f} s CPU   target {TARGET_S_PER_DIG} s: "
          f"ratio {w_o / n / TARGET_S_PER_DIG:.2f}")
    print(f"registration     {w_reg / n:.3f} s a dig wall: occlusion / registration = {w_o / max(w_reg, 1e-9):.2f}")
    removed = [filtered.reference.removed] + [c.removed for c in filtered.digs]
    print(f"points removed   {removed} (reference, then each dig's capture)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
