"""`extwin volume` against CloudCompare's 2.5D volume on the same two 1 M-point clouds (printed).

Installs Debian's `cloudcompare` if it is missing (root, apt-get). Prints both volumes, their agreement
(target: within 0.5 %), the analytic volume, and the time ratio (target: extwin faster).

    python experiments/bench/bench_cloudcompare.py [--points N] [--cell M]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def ensure_cloudcompare() -> str:
    exe = shutil.which("CloudCompare") or shutil.which("cloudcompare")
    if exe:
        return exe
    print("installing Debian's cloudcompare (one time) ...", flush=True)
    subprocess.run(["apt-get", "update", "-qq"], check=True)
    subprocess.run(["apt-get", "install", "-y", "-qq", "cloudcompare"], check=True,
                   env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
    exe = shutil.which("CloudCompare") or shutil.which("cloudcompare")
    if not exe:
        raise SystemExit("cloudcompare installed but no CloudCompare executable on PATH")
    return exe


def clouds(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """A flat lower surface and an upper one with a cone pile (r 1 m, h 0.5 m) on a 4 x 4 m patch."""
    lo = np.column_stack([rng.uniform(-2, 2, (n, 2)), rng.normal(0, 0.002, n)])
    xy = rng.uniform(-2, 2, (n, 2))
    z = np.clip(0.5 * (1 - np.hypot(xy[:, 0], xy[:, 1])), 0, None) + rng.normal(0, 0.002, n)
    return lo, np.column_stack([xy, z]), np.pi * 1.0 ** 2 * 0.5 / 3


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--cell", type=float, default=0.02)
    a = ap.parse_args()
    exe = ensure_cloudcompare()
    lower, upper, exact = clouds(a.points, np.random.default_rng(0))
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        np.savetxt(d / "upper.xyz", upper, fmt="%.5f")
        np.savetxt(d / "lower.xyz", lower, fmt="%.5f")
        t = time.perf_counter()
        subprocess.run([exe, "-SILENT", "-AUTO_SAVE", "OFF", "-O", str(d / "upper.xyz"), "-O", str(d / "lower.xyz"),
                        "-VOLUME", "-GRID_STEP", str(a.cell)], check=True, capture_output=True,
                       env={**os.environ, "QT_QPA_PLATFORM": "offscreen"})
        t_cc = time.perf_counter() - t
        reports = sorted(d.glob("VolumeCalculationReport*.txt"))
        if not reports:
            raise SystemExit(f"CloudCompare wrote no report in {d}: {sorted(p.name for p in d.iterdir())}")
        text = reports[-1].read_text()
        m = re.search(r"Volume:\s*([-0-9.eE+]+)", text)
        v_cc = float(m.group(1))
        t = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "pipeline.cli", "volume", str(d / "lower.xyz"),
                            str(d / "upper.xyz"), "--cell", str(a.cell), "--json"], check=True,
                           capture_output=True, text=True)
        t_ex = time.perf_counter() - t
        v_ex = json.loads(p.stdout)["added_m3"]
    print(f"{a.points / 1e6:.1f} M points per cloud, grid {a.cell} m; analytic cone volume {exact:.4f} m3")
    print(f"CloudCompare 2.5D volume: {v_cc:.4f} m3 in {t_cc:.2f} s")
    print(f"extwin volume:            {v_ex:.4f} m3 in {t_ex:.2f} s (whole command, file reading included)")
    print(f"agreement {100 * (v_ex - v_cc) / v_cc:+.2f} % (target within 0.5 %); "
          f"time ratio extwin / CloudCompare {t_ex / t_cc:.2f} (target < 1)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
