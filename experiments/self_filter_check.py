"""How well the pipeline's self-filter separates the machine from the ground (issue 9 item 3), against the
simulator's own labels of each stereo ray (terrain, bucket, load, machine).

The machine is posed kinematically at poses along a dig (home, reaching out over the pit, the bucket down in
it, swung to the dump); the ground camera's frame is rendered with its noise; the self-filter
(perception.machine_model.on_machine, with the pipeline's margins) is given the machine posed from noisy LVDT
strokes and swing, as the pipeline poses it from the joint states. Printed per pose: the machine's points it
took, the machine's points it missed, and the ground points it lost (a ground point lost is one the camera saw
but the filter removed).

    python experiments/self_filter_check.py [SCENARIO]
"""
from __future__ import annotations

import sys

import mujoco
import numpy as np


def main() -> int:
    from perception.machine_model import MachineModel, on_machine
    from pipeline.state import MonitorConfig
    from sim import dig as plan
    from sim.cycle import home_pose
    from sim.run import BUCKET_GEOM
    from sim.scenario import load_scenario
    from sim.scene import NOTHING, TERRAIN, Scene
    from sim.sensors.stereo import StereoSensor
    from sim.world import CTRL_DT, World
    sc = load_scenario(sys.argv[1] if len(sys.argv) > 1 else None)
    w = World(sc)
    w.reset(0, home_pose(w.lk))
    rng = np.random.default_rng(1)
    cfg = MonitorConfig()
    scene = Scene(w.soil, w.materials, np.random.default_rng(0), w.bucket, w.ex.bucket_rgb(),
                  MachineModel(w.model, exclude=(BUCKET_GEOM,)))
    sensor = StereoSensor(sc.sensors.stereo, scene, np.random.default_rng(2), CTRL_DT, sees_bodies=True)
    cam = sensor.cam
    model = MachineModel.load()
    d = sc.digs[0]
    poses = {"home": None,
             "reaching over the pit": (np.arctan2(d.y, d.x), 1.9, 0.1, plan.DRAG_PHI),
             "bucket in the pit": (np.arctan2(d.y, d.x), float(np.hypot(d.x, d.y)) - 0.3, -0.5, plan.DRAG_PHI),
             "swung to the dump": (np.arctan2(sc.dump.y, sc.dump.x), 1.5, 0.2, plan.CURL_PHI)}
    print("| pose | machine points | taken | missed | ground points | lost | lost % |")
    print("|---|---|---|---|---|---|---|")
    for name, p in poses.items():
        if p is None:
            sw, q = home_pose(w.lk)
        else:
            sw, r, z, phi = p
            q = w.lk.angles_from_tip(np.array([[r, z]]), plan.clip_bucket_angle(w.lk, r, z, phi))[0]
        w.ex.set_pose(sw, q)
        mujoco.mj_forward(w.model, w.ex.data)
        scene.place_bodies(w)
        pose = (cam.R, cam.t)
        rays = cam.rays(pose)
        t, rgb, label = scene.cast_labels(rays, True)
        view = cam.view(t, rgb)
        keep = np.flatnonzero(view.valid & (rng.random(len(t)) >= view.p_drop))
        z_true = view.depth[keep]
        sigma = z_true ** 2 * sc.sensors.stereo.disparity_sigma_px / (cam.K.fx * cam.K.baseline)
        zn = z_true + rng.normal(0, 1, len(keep)) * sigma
        pts = np.stack([cam.dirs[keep, 0] * zn, cam.dirs[keep, 1] * zn, zn], 1) @ cam.R.T + cam.t
        lab = label[keep]
        # the pipeline's pose: from LVDT strokes and swing with their noise
        strokes = w.lk.strokes(q[None])[0] + rng.normal(0, sc.sensors.lvdt_noise_m, 3)
        q_meas = w.lk.joint_angles(strokes[None])[0]
        sw_meas = sw + rng.normal(0, sc.sensors.swing_noise_rad)
        mesh = model.mesh(w.lk, q_meas, sw_meas)
        r = np.linalg.norm(pts - cam.t, axis=1)
        along = cfg.self_filter_margin_m + cfg.self_filter_sigmas * r * r * cfg.stereo_disparity_sigma_px / (
            cam.K.fx * cfg.stereo_baseline_m)
        on = on_machine(pts, cam.t, mesh, cfg.self_filter_margin_m, along)
        body = (lab != TERRAIN) & (lab != NOTHING)
        ground = lab == TERRAIN
        print(f"| {name} | {int(body.sum())} | {int((on & body).sum())} | {int((~on & body).sum())} | "
              f"{int(ground.sum())} | {int((on & ground).sum())} | {100 * (on & ground).sum() / max(ground.sum(), 1):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
