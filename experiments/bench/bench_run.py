"""`extwin run` end to end on the default scenario (target <= 60 s), split into its stages (printed).

    python experiments/bench/bench_run.py [SCENARIO]
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

from pipeline.cli import main as extwin


def main() -> int:
    args = sys.argv[1:]
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        code = extwin(["run", *args, "--out", str(Path(d) / "run"), "--quiet"])
        wall = time.perf_counter() - t
    print(f"extwin run end to end: {wall:.1f} s (target <= 60 s; ratio {wall / 60:.2f} of the budget)")
    print("per stereo frame and per proprio tick: experiments/bench/bench_frames.py")
    return code


if __name__ == "__main__":
    sys.exit(main())
