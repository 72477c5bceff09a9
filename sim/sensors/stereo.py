"""ZED-like stereo camera, ray-cast on the CPU (no GPU, no display).

Depth comes from casting one ray per left-image pixel against the terrain mesh (Open3D RaycastingScene);
stereo matching is modelled by its error, not performed: the depth of a pixel gets the disparity noise
sigma_z = z^2 sigma_d / (f b), and pixels whose image texture is too poor to match drop out. The image is
the scene's appearance (sim/scene.py): the terrain and, with the machine in view, the machine and the
bucket with its load at their true pose at each frame. Frames come in bursts: `trigger()` starts one,
`due()` says when each frame of it is. The camera holds one pose for a whole burst and the ground and the
machine hold still, so the ray cast, the image and the texture dropout map are rendered once per burst
(`render`, a View) and each frame only draws its dropouts and its depth noise (`measure`), in the same
order from the same generator. In continuous mode the camera also publishes frames at `continuous_rate_hz`
between the bursts, wherever the machine is (rendered anew whenever the soil or the machine changed), from
the pose of its last burst; a burst's window holds only the burst's frames, as in burst mode.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from perception.contract import STEREO_FRAME, STEREO_IMAGE, STEREO_INFO, STEREO_POINTS, WORLD
from sim.frames import optical_frame, quat_from_matrix
from sim.recording import CameraInfoMsg, CameraPoseNote, CloudMsg, ImageMsg
from sim.scene import matmul_rows


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole model of the left camera, pixels; baseline in m."""
    width: int = 640
    height: int = 360
    fx: float = 350.0
    fy: float = 350.0
    cx: float = 319.5
    cy: float = 179.5
    baseline: float = 0.12

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass
class View:
    """What a camera at one pose sees of one scene before stereo matching, per left-image pixel (row-major)."""
    depth: np.ndarray   # (N,) float32 depth z of the ray's hit, inf where none
    valid: np.ndarray   # (N,) bool: a hit within the camera's range
    p_drop: np.ndarray  # (N,) probability that matching fails there (poor texture)
    img: np.ndarray     # (H,W,3) uint8 left image
    on_body: np.ndarray | None = None  # (N,) bool: the ray's nearest hit is the machine, the bucket or its load


class StereoCamera:
    """The stereo camera on its post; pose jitter models the post's sway between captures."""

    def __init__(self, cfg, intr: Intrinsics | None = None):
        self.cfg = cfg
        self.K = intr or Intrinsics(width=cfg.width, height=cfg.height, fx=cfg.fx, fy=cfg.fx,
                                    cx=(cfg.width - 1) / 2.0, cy=(cfg.height - 1) / 2.0, baseline=cfg.baseline)
        self.R = optical_frame(cfg.position, cfg.look_at, cfg.roll_deg)  # world <- optical, nominal
        self.t = np.asarray(cfg.position, float)
        u, v = np.meshgrid(np.arange(self.K.width), np.arange(self.K.height))
        self.dirs = np.stack([(u - self.K.cx) / self.K.fx, (v - self.K.cy) / self.K.fy,
                              np.ones_like(u, float)], -1).reshape(-1, 3)  # optical frame, z = 1
        self._dx, self._dy = self.dirs[:, 0].copy(), self.dirs[:, 1].copy()

    def true_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Nominal pose perturbed by the post's sway (cfg.jitter_m, cfg.jitter_deg, 1 sigma)."""
        w = rng.normal(0.0, math.radians(self.cfg.jitter_deg), 3)
        th = float(np.linalg.norm(w))
        Rj = np.eye(3)
        if th > 0:
            k = w / th
            Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            Rj = np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx
        return Rj @ self.R, self.t + rng.normal(0.0, self.cfg.jitter_m, 3)

    def capture(self, scene: o3d.t.geometry.RaycastingScene, colour_of, pose, rng: np.random.Generator):
        """One frame: (N,3) float32 points in the optical frame, (N,3) uint8 colours, (H,W,3) uint8 left image.

        colour_of((P,3) world points, (P,3) world normals) -> (P,3) float RGB in 0..1.
        """
        return self.measure(self.render(scene, colour_of, pose), rng)

    def rays(self, pose) -> np.ndarray:
        """(N,6) float32 rays of the left image's pixels (row-major) from the camera at pose, in world."""
        R, t = pose
        rays = np.empty((len(self.dirs), 6), np.float32)
        rays[:, :3] = t
        rays[:, 3:] = matmul_rows(self.dirs, R.T)
        return rays

    def render(self, scene: o3d.t.geometry.RaycastingScene, colour_of, pose) -> View:
        """What the camera at pose sees of an Open3D scene coloured by colour_of((P,3) world points, (P,3)
        normals) -> (P,3) RGB 0..1, before matching: the same for every frame of a burst."""
        rays = self.rays(pose)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        s = hit["t_hit"].numpy()  # along the ray, whose optical z component is 1: s is the depth z
        ok = np.isfinite(s)
        rgb = np.zeros((len(s), 3))
        rgb[ok] = colour_of(rays[ok, :3] + rays[ok, 3:] * s[ok][:, None], hit["primitive_normals"].numpy()[ok])
        return self.view(s, rgb)

    def render_scene(self, scene, pose, with_bucket: bool = False) -> View:
        """What the camera at pose sees of a sim.scene.Scene (with its bodies, the bucket, its load and the
        machine if the scene holds it, or the terrain only)."""
        from sim.scene import BODIES
        s, rgb, label = scene.cast_labels(self.rays(pose), with_bucket)
        v = self.view(s, rgb)
        v.on_body = np.isin(label, BODIES)
        return v

    def view(self, s: np.ndarray, rgb: np.ndarray) -> View:
        """A View from per-pixel depths s (m, inf where nothing is hit) and RGB 0..1 of the hits."""
        K = self.K
        ok = np.isfinite(s) & (s < self.cfg.max_range)
        img = (np.clip(np.where(ok[:, None], rgb, 0.0), 0, 1) * 255).astype(np.uint8)  # black where no hit
        img = img.reshape(K.height, K.width, 3)
        # stereo matching fails on poor texture: drop pixels whose local intensity gradient is weak
        gray = img.astype(float).mean(axis=2)
        gx = np.zeros_like(gray)
        gy = np.zeros_like(gray)
        gx[:, 1:-1] = gray[:, 2:] - gray[:, :-2]
        gy[1:-1] = gray[2:] - gray[:-2]
        grad = np.hypot(gx, gy).ravel()
        p_drop = np.clip(1.0 - grad / self.cfg.texture_threshold, 0.0, 1.0) * self.cfg.dropout_max
        return View(s, ok, p_drop, img)

    def measure(self, view: View, rng: np.random.Generator):
        """One frame of a view: texture dropouts and disparity noise drawn; as capture()."""
        K = self.K
        ok = np.flatnonzero(view.valid & (rng.random(len(view.depth)) >= view.p_drop))
        z = view.depth[ok]
        sigma = z * z * self.cfg.disparity_sigma_px / (K.fx * K.baseline)
        z_noisy = z + rng.normal(0.0, 1.0, len(z)) * sigma
        # dirs * z_noisy per column (the directions' z is 1), rounded to float32
        pts = np.empty((len(ok), 3), np.float32)
        pts[:, 0] = self._dx[ok] * z_noisy
        pts[:, 1] = self._dy[ok] * z_noisy
        pts[:, 2] = z_noisy
        return pts, view.img.reshape(-1, 3)[ok], view.img


class StereoSensor:
    """The stereo camera as a sensor: a burst of `burst_frames` frames at `rate_hz` after each trigger and,
    in continuous mode (cfg.mode), frames at `continuous_rate_hz` between the bursts.

    sees_bodies: the camera sees the machine and the bucket with its load (the scenario's
    sensors.machine_in_view); False: the terrain only.
    """
    frame, points_topic, image_topic, info_topic = STEREO_FRAME, STEREO_POINTS, STEREO_IMAGE, STEREO_INFO

    def __init__(self, cfg, scene, rng: np.random.Generator, tick: float, sees_bodies: bool = False):
        self.cam = StereoCamera(cfg)
        self.scene = scene
        self.rng = rng
        self.sees_bodies = sees_bodies
        # frames fall on control ticks: the period is a whole number of them
        self.period = max(int(round(1.0 / (cfg.rate_hz * tick))), 1) * tick
        self.tick = tick
        self.continuous = getattr(cfg, "mode", "burst") == "continuous"
        rate = getattr(cfg, "continuous_rate_hz", cfg.rate_hz)
        self.continuous_period = max(int(round(1.0 / (rate * tick))), 1) * tick
        self.next_continuous = 0.0
        self.left = 0
        self.next = 0.0
        self.pose = None
        self._view = None   # (scene key, View) of the current pose: frames of one key differ only by noise

    @property
    def burst_s(self) -> float:
        """Duration of one burst, s."""
        return self.cam.cfg.burst_frames * self.period

    def static_transforms(self) -> list:
        c = self.cam.cfg
        return [(WORLD, self.frame, np.asarray(c.position), quat_from_matrix(self.cam.R))]

    def trigger(self, kind: str, index: int, t: float, world=None) -> list:
        """Start a burst at t s (the post has swayed since the last one); returns the truth note of its pose.
        With the world, the burst's view is rendered now and the note says how many of its pixels see the
        machine or the bucket (`machine_pixels`: rays whose nearest hit within max_range is a body)."""
        self.pose = self.cam.true_pose(self.rng)
        self._view = None
        self.left = self.cam.cfg.burst_frames
        self.next = t
        # no continuous frame inside the burst's window (up to the next marker): it holds the burst alone
        self.next_continuous = t + self.burst_s + self.continuous_period
        pixels = None
        if world is not None:
            view = self.current_view(world)
            pixels = int((view.on_body & view.valid).sum()) if view.on_body is not None else 0
        return [CameraPoseNote(kind, index, t, self.pose[0].tolist(), self.pose[1].tolist(), pixels)]

    def due(self, t: float) -> bool:
        """Whether a frame is due at sim time t s: the burst's next one or, in continuous mode, the next
        continuous one (none before the first burst, which sets the camera's pose)."""
        if self.left > 0:
            if t + 1e-9 >= self.next:
                self.left -= 1
                self.next += self.period
                return True
            return False
        if self.continuous and self.pose is not None and t + 1e-9 >= self.next_continuous:
            while self.next_continuous <= t + 1e-9:  # whole periods, no drift
                self.next_continuous += self.continuous_period
            return True
        return False

    def current_view(self, world) -> View:
        """The view of the current pose and scene, rendered anew only when the ground or the bodies changed."""
        key = self.scene_key(world)
        if self._view is None or self._view[0] != key:  # a new pose, or the ground (or a body) changed
            self._view = (key, self.cam.render_scene(self.scene, self.pose, self.sees_bodies))
        return self._view[1]

    def read(self, world, t: float) -> list:
        """One frame at t s: camera_info, the left image and the point cloud in the optical frame."""
        cam = self.cam
        pts, rgb, img = cam.measure(self.current_view(world), self.rng)
        return [CameraInfoMsg(t, self.info_topic, self.frame, cam.K.matrix(), cam.K.width, cam.K.height),
                ImageMsg(t, self.image_topic, self.frame, img),
                CloudMsg(t, self.points_topic, self.frame, pts, rgb)]

    def scene_key(self, world) -> tuple:
        """What the view depends on besides the camera's pose: the scene's ground (and bodies') versions."""
        self.scene.raycaster()
        key = (self.scene.terrain_version,)
        if self.sees_bodies and world is not None:
            key += self.scene.place_bodies(world)
        return key
