"""The stereo camera model: disparity noise sigma_z = z^2 sigma_d / (f b), texture dropouts, extrinsic."""

import numpy as np
import pytest

from sim.scenario import Camera
from sim.scene import terrain_scene
from sim.sensors.stereo import StereoCamera


def flat_scene(z=0.0):
    h = np.full((101, 101), z)
    return terrain_scene(h, -5.0, -5.0, 0.1)


def textured(contrast):
    def colour(pts, normals):
        k = np.floor(pts[:, 0] / 0.02).astype(int) * 7919 + np.floor(pts[:, 1] / 0.02).astype(int)
        noise = np.sin(k * 12.9898) * 43758.5453 % 1.0 - 0.5  # fixed per 2 cm cell
        return np.clip(0.5 + contrast * noise[:, None] * np.ones(3), 0, 1)
    return colour


def test_depth_noise_follows_the_disparity_model():
    cfg = Camera(position=[0.0, 0.0, 3.0], look_at=[0.0, 0.0, 0.0], dropout_max=0.0, jitter_m=0.0,
                 jitter_deg=0.0, disparity_sigma_px=0.3)
    cam = StereoCamera(cfg)
    rng = np.random.default_rng(1)
    pts, rgb, img = cam.capture(flat_scene(), textured(0.3), cam.true_pose(rng), rng)
    assert img.shape == (360, 640, 3) and len(pts) == 640 * 360
    z = pts[:, 2]  # looking straight down from 3 m: depth = 3 m everywhere
    sigma = 3.0 ** 2 * 0.3 / (350.0 * 0.12)
    assert np.mean(z) == pytest.approx(3.0, abs=3 * sigma / np.sqrt(len(z)) + 1e-4)
    assert np.std(z) == pytest.approx(sigma, rel=0.02)


def test_poor_texture_drops_out_more():
    cfg = Camera(position=[0.0, 0.0, 3.0], look_at=[0.0, 0.0, 0.0], jitter_m=0.0, jitter_deg=0.0)
    cam = StereoCamera(cfg)
    rng = np.random.default_rng(2)
    n_rich = len(cam.capture(flat_scene(), textured(0.5), cam.true_pose(rng), rng)[0])
    n_poor = len(cam.capture(flat_scene(), textured(0.01), cam.true_pose(rng), rng)[0])
    assert n_poor < 0.5 * n_rich
    assert n_rich > 0.5 * 640 * 360


def test_points_are_in_the_optical_frame_of_the_true_pose():
    cfg = Camera(position=[1.0, -2.0, 2.0], look_at=[1.5, 0.0, -0.4], disparity_sigma_px=0.0, dropout_max=0.0,
                 jitter_m=0.0, jitter_deg=0.0)
    cam = StereoCamera(cfg)
    rng = np.random.default_rng(3)
    R, t = cam.true_pose(rng)
    pts, _, _ = cam.capture(flat_scene(-0.4), textured(0.3), (R, t), rng)
    world = pts @ R.T + t
    assert np.abs(world[:, 2] + 0.4).max() < 1e-4  # every point on the plane z = -0.4
    # optical z looks at the look-at point, x is right, y is down (REP-103)
    assert np.allclose(R[:, 2], np.subtract(cfg.look_at, cfg.position) / np.linalg.norm(
        np.subtract(cfg.look_at, cfg.position)))
    assert R[2, 1] < 0  # image down is world down-ish
