"""Wall time of the camera frames and of the recording, apart from the physics (printed, not asserted).

Builds the default scenario's world at its start, then times: stereo frames (StereoSensor.read, one burst
pose per 3 frames), writing those frames to an MCAP, and proprioceptive ticks (ProprioSensor.read and
writing its messages).

    python experiments/bench/bench_frames.py [FRAMES] [TICKS]
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from sim import load_scenario
from sim.cycle import home_pose
from sim.outputs import RunOutputs
from sim.scene import Scene
from sim.sensors.proprio import ProprioSensor
from sim.sensors.stereo import StereoSensor
from sim.world import CTRL_DT, World, seed_streams


def main() -> int:
    frames = int(sys.argv[1]) if len(sys.argv) > 1 else 18
    ticks = int(sys.argv[2]) if len(sys.argv) > 2 else 3000
    sc = load_scenario()
    world = World(sc)
    world.reset(sc.seed, home_pose(world.lk))
    st = seed_streams(sc.seed)
    stereo = StereoSensor(sc.sensors.stereo, Scene(world.soil, world.materials, np.random.default_rng(st["texture"])),
                          np.random.default_rng(st["stereo"]), CTRL_DT)
    proprio = ProprioSensor(sc.sensors, world.machine, np.random.default_rng(st["proprio"]))
    stereo.scene.raycaster()  # the scene build is the soil's cost, not the frames'
    with tempfile.TemporaryDirectory() as d:
        out = RunOutputs(Path(d), {"bench": True})
        msgs, t_read = [], 0.0
        for k in range(frames):
            if k % sc.sensors.stereo.burst_frames == 0:
                stereo.trigger("bench", k, 0.0)
            t0 = time.perf_counter()
            msgs.append(stereo.read(world, k * 0.1))
            t_read += time.perf_counter() - t0
        t0 = time.perf_counter()
        for m in msgs:
            out.write(m)
            out.flush()
        t_write = time.perf_counter() - t0
        t_pread = t_pwrite = 0.0
        n_msgs = 0
        for k in range(ticks):
            t = k * CTRL_DT
            t0 = time.perf_counter()
            m = proprio.read(world, t)
            t1 = time.perf_counter()
            out.write(m)
            out.flush()
            t_pwrite += time.perf_counter() - t1
            t_pread += t1 - t0
            n_msgs += len(m)
        out.close()
    print(f"stereo: {frames} frames, read {t_read:.3f} s ({1e3 * t_read / frames:.1f} ms/frame), "
          f"write {t_write:.3f} s ({1e3 * t_write / frames:.1f} ms/frame)")
    print(f"proprio: {ticks} ticks ({n_msgs} msgs), read {t_pread:.3f} s ({1e6 * t_pread / ticks:.0f} us/tick), "
          f"write {t_pwrite:.3f} s ({1e6 * t_pwrite / ticks:.0f} us/tick)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
