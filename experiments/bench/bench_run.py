"""`extwin run` end to end on the default scenario (target <= 60 s), split into its stages (printed).

    python experiments/bench/bench_run.py [SCENARIO]
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.cli import main as extwin


def camera_frame_time(n: int = 5) -> float:
    """Seconds per stereo frame of the ray-cast camera on the default terrain."""
    from sim import load_scenario
    from sim.run import Twin
    from sim.sensors.stereo import terrain_scene
    tw = Twin(load_scenario(), None)
    tw.reset()
    tw.capture("reference", 0)  # warm-up (scene build, first rays)
    cam = tw.camera
    t = time.perf_counter()
    for _ in range(n):
        scene = terrain_scene(tw.soil.height(), tw.soil.x0, tw.soil.y0, tw.soil.cell)
        cam.capture(scene, tw._colour_of, cam.true_pose(np.random.default_rng(0)), np.random.default_rng(1))
    return (time.perf_counter() - t) / n


def main() -> int:
    args = sys.argv[1:]
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        code = extwin(["run", *args, "--out", str(Path(d) / "run"), "--quiet"])
        wall = time.perf_counter() - t
    frame = camera_frame_time()
    print(f"extwin run end to end: {wall:.1f} s (target <= 60 s; ratio {wall / 60:.2f} of the budget)")
    print(f"stereo frame (scene build + 640x360 rays + noise): {frame * 1000:.0f} ms")
    return code


if __name__ == "__main__":
    sys.exit(main())
