"""Wall time of the twin with and without the LiDAR, and what one scan costs (printed, not asserted).

In one process, after a one-dig warm-up: the scenario's full run (stereo camera, bucket camera, recording) with
sensors.lidar.enabled false, then true. Per scan: the terrain rebuild (Scene.raycaster() after a soil edit),
the ray cast with its material lookup (a new trace, needed whenever the soil changed), the noise and packing
(every scan), and the recorder's CDR write. Target (issue 10): the run with the LiDAR at its nominal rate stays
>= 2x real time.

    python experiments/bench/bench_lidar.py [SCENARIO] [--digs N]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time

from sim import load_scenario
from sim.cycle import run_digs
from sim.run import prepare
from sim.sensors.lidar import LidarSensor


class Timed:
    """Wraps a callable, adding its wall time (s) and call count."""

    def __init__(self, fn):
        self.fn, self.s, self.n = fn, 0.0, 0

    def __call__(self, *a, **kw):
        t = time.perf_counter()
        try:
            return self.fn(*a, **kw)
        finally:
            self.s += time.perf_counter() - t
            self.n += 1


def run(sc, out: str, lidar: bool) -> dict:
    """One simulation into out; with the LiDAR, its per-part timings. Returns sim s, wall s and the parts."""
    sc.sensors.lidar.enabled = lidar
    wall = time.perf_counter()
    loop = prepare(sc, out)
    parts = {}
    li = next((s for s in loop.sensors if isinstance(s, LidarSensor)), None)
    if li is not None:
        scene = li.scene
        parts["rebuild"] = scene.raycaster = Timed(scene.raycaster)
        parts["trace"] = li.lidar.trace = Timed(li.lidar.trace)
        parts["measure"] = li.lidar.measure = Timed(li.lidar.measure)
        parts["write"] = loop.outputs.writer.lidar_cloud = Timed(loop.outputs.writer.lidar_cloud)
    run_digs(loop, progress=False)
    loop.outputs.finish(loop.truth)
    wall = time.perf_counter() - wall
    return {"sim": loop.world.t, "wall": wall, "parts": parts, "sensor": li}


def main(argv: list[str] | None = None) -> int:
    """Print the with/without-LiDAR wall-time ratio and the per-scan cost."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=None)
    ap.add_argument("--digs", type=int, default=None, help="only the first N digs of the scenario")
    a = ap.parse_args(argv)
    sc = load_scenario(a.scenario)
    if a.digs:
        sc.digs = sc.digs[:a.digs]
    warm = load_scenario(a.scenario)
    warm.digs = warm.digs[:1]
    with tempfile.TemporaryDirectory() as d:
        run(warm, d, True)  # imports, the model compiler, numba kernels: one-off costs
    res = {}
    for lidar in (False, True):
        with tempfile.TemporaryDirectory() as d:
            res[lidar] = run(sc, d, lidar)
    off, on = res[False], res[True]
    print(f"scenario {sc.name}: {len(sc.digs)} digs")
    print(f"{'run':<28}{'sim s':>8}{'wall s':>8}{'x real time':>13}")
    for k, r in (("without LiDAR", off), ("with LiDAR", on)):
        print(f"{k:<28}{r['sim']:>8.1f}{r['wall']:>8.2f}{r['sim'] / r['wall']:>13.1f}")
    print(f"wall with / without LiDAR: {on['wall'] / off['wall']:.2f}   (target: with LiDAR >= 2x real time)")
    p, li = on["parts"], on["sensor"]
    scans = p["measure"].n
    print(f"scans {scans}, of which ray-cast anew (soil changed) {li.trace_count}; "
          f"{li.lidar.n_rays} rays a scan")
    # raycaster() is also called by the cameras; its time is the rebuilds (a call without a soil edit is ~1 us)
    for k, label in (("rebuild", "terrain rebuilds (all sensors)"), ("trace", "ray cast + materials"),
                     ("measure", "noise + points"), ("write", "CDR write")):
        t = p[k]
        per = t.s / max(t.n, 1) * 1e3
        print(f"  {label:<32}{t.s:>7.2f} s in {t.n:>5} calls, {per:>6.2f} ms a call")
    extra = on["wall"] - off["wall"]
    print(f"  LiDAR's share of the wall time: {extra:.2f} s, {extra / max(scans, 1) * 1e3:.1f} ms a scan")
    return 0


if __name__ == "__main__":
    sys.exit(main())
