"""A scripted dig policy driving `ExcavationTwin-v0` by velocity actions, against the built-in dig cycle.

The policy plans each dig as the dig cycle does (`sim/dig.py`: the dig's waypoints from the ground at its
start, each phase's path from where the bucket is, clear of the ground outside the soil phases, timed for
the flow-limited cylinders) and turns the planned stroke and swing samples into the environment's
normalised velocity actions. It is a privileged expert: it plans on the true ground (`env.unwrapped.world.
soil.height_at`), as the built-in cycle does; it reads its own pose from the observation's measured strokes.

The built-in cycle (`sim.run.prepare` + `sim.cycle.run_digs`, no cameras) runs the same digs on the same
ground (the scenario's seed); both are scored with the environment's own measure (`sim.env.bank_volume`
over its target and dump regions), and the bank volume each cut is printed beside it. Target: within 10 %.

    python experiments/scripted_dig_policy.py [SCENARIO] [--digs N]
"""
from __future__ import annotations

import argparse
import math
import sys
import time

import gymnasium as gym
import numpy as np

import sim.env  # noqa: F401  (registers ExcavationTwin-v0)
from sim import dig as plan
from sim.cycle import DIG_PHASES, RUNS_ON, dig_phase_trajectories, home_waypoint, surface_max
from sim.env import bank_volume, scenario_from
from sim.world import CTRL_DT


class ScriptedDigPolicy:
    """The dig cycle's plan as velocity actions: one action per 10 ms step, from the last observation."""

    def __init__(self, env: gym.Env):
        self.env = env.unwrapped
        self.lk = self.env.lk

    def action_to(self, obs: dict, strokes: np.ndarray, swing: float) -> np.ndarray:
        """Normalised action that brings the position command to (strokes m, swing rad) in one step."""
        e = self.env
        v = (np.asarray(strokes) - obs["command"][:3].astype(float)) / CTRL_DT
        a = np.where(v >= 0.0, v / e.v_out, v / e.v_in)
        # the command's swing is unwrapped inside the env; the observation's is wrapped: take the short way
        dsw = (swing - float(obs["command"][3]) + math.pi) % (2 * math.pi) - math.pi
        return np.clip(np.append(a, dsw / CTRL_DT / e.swing_speed), -1.0, 1.0).astype(np.float32)

    def current_waypoint(self, obs: dict) -> plan.Waypoint:
        q = self.lk.joint_angles(obs["strokes"].astype(float)[None])[0]
        r, z = self.lk.tip(q[None])[0]
        return plan.Waypoint(float(obs["swing"][0]), float(r), float(z), float(q.sum()))

    def phase(self, obs: dict, name: str, wps: dict, label: str):
        """The strokes and swing of one phase (with those it runs on into), then its settling hold:
        (strokes (n, 3), swing (n,))."""
        parts = dig_phase_trajectories(self.env.world, name, self.current_waypoint(obs), wps, label)
        strokes, swing = [], []
        for _, sw, q, settle in parts:
            s = self.lk.strokes(q)
            hold = int(settle / CTRL_DT)
            strokes += [s, np.repeat(s[-1:], hold, 0)]
            swing += [sw, np.repeat(sw[-1:], hold)]
        return np.vstack(strokes), np.concatenate(swing)

    def run(self, obs: dict, digs: list) -> tuple[dict, dict, float, int]:
        """Drive every dig and the return home; returns (last obs, last info, summed reward, steps)."""
        e = self.env
        sc, w = e.sc, e.world
        total, steps, info = 0.0, 0, {}

        def follow(name: str, wps: dict, label: str):
            nonlocal obs, total, steps, info
            strokes, swing = self.phase(obs, name, wps, label)
            for s, sw in zip(strokes, swing):
                obs, r, term, trunc, info = e.step(self.action_to(obs, s, sw))
                total += r
                steps += 1
                if term or trunc:
                    raise RuntimeError(f"{label}: the episode ended ({info.get('instability', 'truncated')})")

        for i, d in enumerate(digs):
            dump_ground = surface_max(w, sc.dump.x, sc.dump.y, 0.35)
            wps = plan.dig_waypoints(self.lk, d, w.soil.height_at,
                                     max(0.35, dump_ground - surface_max(w, d.x, d.y) + 0.25))
            wps.update(plan.dump_waypoints(self.lk, sc.dump, dump_ground))
            for name in DIG_PHASES:
                if name not in RUNS_ON.values():  # those run on from the phase before
                    follow(name, wps, f"digs[{i}] {name}")
        follow("return", {"return": home_waypoint()}, "return")
        return obs, info, total, steps


def builtin_cycle(sc, env) -> tuple[float, float, float]:
    """The built-in dig cycle on the scenario's ground: (volume moved m^3 by the env's measure, bank volume
    cut m^3, wall s)."""
    from sim.cycle import run_digs
    from sim.run import prepare
    t0 = time.perf_counter()
    loop = prepare(sc, None, cameras=False)
    v_t0, v_d0 = bank_volume(loop.world.soil, env.target_window), bank_volume(loop.world.soil, env.dump_window)
    run_digs(loop, progress=False)
    s = loop.world.soil
    moved = min(v_t0 - bank_volume(s, env.target_window), bank_volume(s, env.dump_window) - v_d0)
    cut = sum(d.bank_volume_cut_m3 for d in loop.truth.digs)
    return moved, cut, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default="default", help="scenario YAML or bundled name (default: default)")
    ap.add_argument("--digs", type=int, default=2, help="the scenario's first N digs (default 2)")
    args = ap.parse_args(argv)
    sc = scenario_from(args.scenario)
    sc.digs = sc.digs[:args.digs]
    sc.sensors.bucket_cam.enabled = False  # the env has no show phase: the cycle is compared without it
    env = gym.make("ExcavationTwin-v0", scenario=sc, randomize_terrain=False, max_episode_steps=None)
    e = env.unwrapped
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=0)
    obs, info, total, steps = ScriptedDigPolicy(env).run(obs, sc.digs)
    wall = time.perf_counter() - t0
    moved_b, cut_b, wall_b = builtin_cycle(sc, e)
    moved_e, cut_e = info["volume_moved_m3"], info["bank_cut_m3"]
    print(f"scenario {sc.name}, {len(sc.digs)} digs, terrain seed {sc.seed}")
    print(f"{'':<22}{'moved to dump m3':>18}{'bank cut m3':>13}{'sim s':>8}{'wall s':>8}")
    print(f"{'scripted policy (env)':<22}{moved_e:>18.5f}{cut_e:>13.5f}{steps * CTRL_DT:>8.1f}{wall:>8.1f}")
    print(f"{'built-in dig cycle':<22}{moved_b:>18.5f}{cut_b:>13.5f}{'':>8}{wall_b:>8.1f}")
    diff = (moved_e - moved_b) / moved_b if moved_b > 0 else math.nan
    print(f"moved volume: policy vs cycle {diff:+.1%} (target within 10 %); episode reward {total:.2f} "
          f"over {steps} steps")
    return 0 if abs(diff) <= 0.10 else 1


if __name__ == "__main__":
    sys.exit(main())
