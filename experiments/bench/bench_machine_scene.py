"""What the machine in the ray-cast scene costs a stereo frame (printed, not asserted).

In one process, on the scenario's world at its start: a stereo frame rendered anew (the ray cast of every
pixel, the appearance, the texture dropouts, then one frame's noise: what a burst's first frame costs, and
every frame of the continuous mode while the machine moves) of the terrain only (sensors.machine_in_view
false) and with the machine and the bucket in view, the machine posed kinematically at a new pose along a
dig before each frame, so that the bodies' scene is rebuilt every time. The two are interleaved and their
medians compared: target (issue 9) <= 1.5x. Then the bodies' rebuild alone: the machine posed from the MjData
(perception.machine_model) and the bucket placed, and the scene's first cast (Open3D builds its BVH there),
against a cast of the same rays once it is built. A frame of a still burst only draws noise and costs the same
with or without the machine.

    python experiments/bench/bench_machine_scene.py [SCENARIO] [--frames N]
"""
from __future__ import annotations

import argparse
import sys
import time

import mujoco
import numpy as np

from perception.machine_model import MachineModel
from sim import dig as plan
from sim import load_scenario
from sim.cycle import home_pose
from sim.run import BUCKET_GEOM
from sim.scene import Scene
from sim.sensors.stereo import StereoSensor
from sim.world import CTRL_DT, World, seed_streams


def poses(world: World, n: int) -> list[tuple[float, np.ndarray]]:
    """n (swing rad, joint angles rad) along a dig in front of the machine: approach, drag and lift."""
    lk = world.lk
    out = []
    for k in range(n):
        f = k / max(n - 1, 1)
        r, z = 2.1 - 0.6 * f, -0.2 - 0.15 * np.sin(np.pi * f)
        phi = plan.clip_bucket_angle(lk, r, z, plan.DRAG_PHI)
        out.append((0.3 * (f - 0.5), lk.angles_from_tip(np.array([[r, z]]), phi)[0]))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=None)
    ap.add_argument("--frames", type=int, default=12)
    a = ap.parse_args()
    sc = load_scenario(a.scenario)
    world = World(sc)
    world.reset(sc.seed, home_pose(world.lk))
    st = seed_streams(sc.seed)
    mm = MachineModel(world.model, exclude=(BUCKET_GEOM,))
    scene = Scene(world.soil, world.materials, np.random.default_rng(st["texture"]), world.bucket,
                  world.ex.bucket_rgb(), mm)
    cfg = sc.sensors.stereo
    cam = StereoSensor(cfg, scene, np.random.default_rng(st["stereo"]), CTRL_DT).cam
    rng = np.random.default_rng(st["stereo"])
    pose = cam.true_pose(rng)
    scene.raycaster()  # the terrain's build is the soil's cost, not the frames'

    def frame(bodies: bool):
        """One frame rendered anew: the bodies placed (with them), the ray cast, the view, one frame's noise."""
        if bodies:
            scene.place_bodies(world)
        v = cam.render_scene(scene, pose, bodies)
        cam.measure(v, rng)
        return v

    frame(False), frame(True)  # warm-up
    t_plain, t_seen, pixels = [], [], []
    for swing, q in poses(world, a.frames):
        world.ex.set_pose(swing, q)
        for bodies, acc in ((False, t_plain), (True, t_seen)):
            t0 = time.perf_counter()
            v = frame(bodies)
            acc.append(time.perf_counter() - t0)
        pixels.append(int((v.on_body & v.valid).sum()))
    mp, ms = np.median(t_plain), np.median(t_seen)
    print(f"stereo frame rendered anew ({cfg.width} x {cfg.height} px, {a.frames} machine poses): terrain only "
          f"{1e3 * mp:.1f} ms, with the machine and bucket {1e3 * ms:.1f} ms (medians): ratio {ms / mp:.2f}x "
          f"(target <= 1.5x); machine/bucket pixels {min(pixels)}-{max(pixels)}")
    # the bodies' rebuild alone, at new poses
    rays = cam.rays(pose)
    t_pose, t_first, t_again = [], [], []
    for swing, q in poses(world, a.frames):
        world.ex.set_pose(swing + 0.01, q)
        mujoco.mj_kinematics(world.model, world.ex.data)
        t0 = time.perf_counter()
        scene.place_bodies(world)
        t1 = time.perf_counter()
        scene.hit(rays, True)
        t2 = time.perf_counter()
        scene.hit(rays, True)
        t3 = time.perf_counter()
        t_pose.append(t1 - t0)
        t_first.append(t2 - t1)
        t_again.append(t3 - t2)
    print(f"bodies' rebuild ({mm.triangles} machine triangles + bucket {len(world.bucket.mesh.faces)}): posing and "
          f"placing {1e3 * np.median(t_pose):.2f} ms; first cast of the {len(rays)} rays (BVH build) "
          f"{1e3 * np.median(t_first):.1f} ms vs {1e3 * np.median(t_again):.1f} ms once built (terrain + bodies); "
          f"{scene.body_builds} builds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
