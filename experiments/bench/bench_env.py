"""Steps per second of `ExcavationTwin-v0` at the 10 ms control step, in one process (printed, not asserted).

Three configurations over the same actions: no height map work beyond the truth map's unchanged-soil cache
while the bucket stays in the air (`idle`), the scripted dig policy with the height map from the truth
(the soil changes while digging, so the map is recomputed on those steps), and the same with the height map
from the stereo camera (a ray-cast frame every `heightmap_period_s`). Target (issue 12): >= 500 steps/s
without cameras on one core.

    python experiments/bench/bench_env.py [SCENARIO] [--steps N]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/: the scripted policy
import sim.env  # noqa: E402,F401  (registers ExcavationTwin-v0)
from scripted_dig_policy import ScriptedDigPolicy  # noqa: E402
from sim.env import scenario_from  # noqa: E402


def random_steps(env: gym.Env, n: int, seed: int = 0) -> tuple[float, int]:
    """(steps/s, episodes ended by the world) of n steps of smooth random actions (an Ornstein-Uhlenbeck-like
    walk, clipped); an ended episode is reset, and the reset counts in the time."""
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    a = np.zeros(4)
    ended = 0
    t0 = time.perf_counter()
    for _ in range(n):
        a = np.clip(0.98 * a + 0.1 * rng.standard_normal(4), -1, 1)
        _, _, term, trunc, _ = env.step(a.astype(np.float32))
        if term or trunc:
            ended += term
            env.reset()
    return n / (time.perf_counter() - t0), ended


def dig_steps(env: gym.Env, sc) -> tuple[float, int]:
    """(steps/s, steps) of the scripted dig policy's episode."""
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    _, _, _, steps = ScriptedDigPolicy(env).run(obs, sc.digs)
    return steps / (time.perf_counter() - t0), steps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="default")
    ap.add_argument("--steps", type=int, default=3000, help="random-action steps (default 3000)")
    args = ap.parse_args(argv)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core, as the target says
    sc = scenario_from(args.scenario)
    sc.digs = sc.digs[:1]
    rows = []
    truth = gym.make("ExcavationTwin-v0", scenario=sc, randomize_terrain=False, max_episode_steps=None)
    random_steps(truth, 200)  # warm-up: the soil kernels compile on first use
    rate, ended = random_steps(truth, args.steps)
    rows.append(("random actions, height map from truth", rate, args.steps))
    rows.append(("scripted dig, height map from truth", *dig_steps(truth, sc)))
    cam = gym.make("ExcavationTwin-v0", scenario=sc, randomize_terrain=False, heightmap="camera",
                   max_episode_steps=None)
    rows.append(("scripted dig, height map from camera (1 Hz)", *dig_steps(cam, sc)))
    print(f"scenario {sc.name}, 1 dig, one core; control step 10 ms (100 steps = 1 s simulated)")
    print(f"{'configuration':<46}{'steps':>7}{'steps/s':>9}{'x real time':>13}")
    for name, rate, n in rows:
        print(f"{name:<46}{n:>7}{rate:>9.0f}{rate / 100:>13.1f}")
    print(f"random actions: {ended} episodes ended by the world (soil out of the height field's range) and reset")
    print("target: >= 500 steps/s without cameras")
    return 0


if __name__ == "__main__":
    sys.exit(main())
