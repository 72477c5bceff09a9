"""Height-grid rasterisation throughput (target >= 20 M points/s), against a plain np.add.at reference.

    python experiments/bench/bench_rasterize.py
"""
from __future__ import annotations

import time

import numpy as np

from perception.heightmap import Grid, rasterize_heights


def reference(points: np.ndarray, grid: Grid) -> np.ndarray:
    """The obvious implementation: per-point scatter with np.add.at (mean only)."""
    i = np.floor((points[:, 0] - grid.x0) / grid.cell + 0.5).astype(np.int64)
    j = np.floor((points[:, 1] - grid.y0) / grid.cell + 0.5).astype(np.int64)
    ok = (i >= 0) & (i < grid.nx) & (j >= 0) & (j < grid.ny)
    s = np.zeros(grid.nx * grid.ny)
    c = np.zeros(grid.nx * grid.ny)
    np.add.at(s, j[ok] * grid.nx + i[ok], points[ok, 2])
    np.add.at(c, j[ok] * grid.nx + i[ok], 1.0)
    with np.errstate(invalid="ignore"):
        return s / c


def best(fn, reps=5) -> float:
    out = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return min(out)


def main() -> int:
    rng = np.random.default_rng(0)
    n = 2_000_000
    pts = np.column_stack([rng.uniform(0, 5, n), rng.uniform(0, 5, n), rng.normal(0, 0.1, n)])
    grid = Grid.covering(0, 5, 0, 5, 0.02)
    t_ref = best(lambda: reference(pts, grid), 3)
    t_fast = best(lambda: rasterize_heights(pts, grid))
    t_ext = best(lambda: rasterize_heights(pts, grid, extrema=True), 3)
    print(f"{n / 1e6:.0f} M points on a {grid.nx}x{grid.ny} grid of {grid.cell} m")
    print(f"rasterize_heights (mean, count, var): {n / t_fast / 1e6:6.1f} M points/s  "
          f"({t_ref / t_fast:.1f}x the np.add.at reference)")
    print(f"  with min and max:                    {n / t_ext / 1e6:6.1f} M points/s")
    print(f"np.add.at reference (mean only):       {n / t_ref / 1e6:6.1f} M points/s")
    print("target: >= 20 M points/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
