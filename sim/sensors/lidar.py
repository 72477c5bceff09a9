"""VLP-16-like spinning LiDAR, ray-cast on the CPU against the shared scene (sim/scene.py).

Beams. `channels` lasers (default 16) evenly spaced in elevation over `fov_deg` (default -15..+15 deg, 2 deg
apart), fired in the VLP-16's interleaved order (laser id 0, 1, 2, ... at -15, +1, -13, +3, ... deg), one
firing of all lasers every `azimuth_step_deg` (0.2 deg: 1800 firings a revolution). The LiDAR frame is x forward,
y left, z up along the spin axis; azimuth is measured from x towards y. `ring` numbers the lasers by elevation
(0 = lowest), as ROS Velodyne drivers do; `time` is the firing time from the scan's start, s: firing k of n at
k / n of the revolution period, plus 2.304 us per laser id within a firing (the VLP-16's laser spacing).

One scan per revolution, emitted at the control tick it falls on (the period is rounded to whole ticks). The
world is sampled at that tick for the whole revolution: the mount is static and the ground changes by at most
one bucket stroke's carving within a revolution, so there is no motion to de-skew; the `time` field is there
for tools that expect it. Rays are cast against the terrain and, with the machine in view
(sensors.machine_in_view), the machine and the bucket with its load at their true pose at the scan's tick.

Range. A return is the true range r to the first terrain hit plus Gaussian noise (`range_sigma_m`), kept when
r <= `max_range_m`; no hit, no point (an unorganised cloud without NaNs). Points are x, y, z in the `lidar`
frame: the beam's unit direction times the noisy range.

Intensity (what the 5D map inverts). On the VLP-16's calibrated-reflectivity scale (0-100 for diffuse
surfaces, the paper's Table 3 values):

    I = clip(round(rho * cos(theta) * g(r) + n), 0, 255),   n ~ N(0, intensity_sigma),
    g(r) = min(1, (r_ref / r)^2),                           r_ref = intensity_ref_range_m

rho is the reflectivity of the hit cell's top material (models/materials.yaml), or on the machine the part's
(PAINT_REFLECTIVITY, STEEL_REFLECTIVITY, RUBBER_REFLECTIVITY), theta the angle between the beam
and the hit triangle's normal (cos theta = |d . n|: a Lambertian surface's radiance falls with the cosine of the
incidence). g is the LiDAR equation for an extended target (the beam's footprint lies wholly on the ground:
received power ~ rho cos(theta) / r^2, not the 1/r^4 of a point target), normalised to 1 at the reference range.
Below r_ref it is clamped at 1: there the receiver's gain control saturates and the transmitter/receiver
overlap is incomplete (both keep a near return from growing as 1/r^2; the VLP-16's calibration is made to read
rho there). The noise is added before rounding, so it dithers the quantisation and a mean over many points
stays unbiased while rho cos(theta) g(r) is a few sigma above 0. Intensity is published as float32 holding
these integers (the Velodyne driver's convention).

To invert, per point p (lidar frame): r = |p|, beam direction d = R p / r in world (R, the rotation of the
`lidar` frame on /tf_static), n the ground's normal at the point (from the map), and
rho_hat = I / (|d . n| * min(1, (r_ref / r)^2)). r_ref is in the recording's metadata (scenario_config,
sensors.lidar.intensity_ref_range_m).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from perception.contract import LIDAR_FRAME, LIDAR_POINTS, WORLD
from sim.frames import quat_from_matrix, rpy_matrix
from sim.recording import LidarCloudMsg
from sim.sensors.base import Schedule

if TYPE_CHECKING:
    import open3d as o3d

LASER_SPACING_S = 2.304e-6   # VLP-16: time between two lasers of one firing, s
MAX_INTENSITY = 255          # the field's full scale, counts
# diffuse reflectivity of the machine's surfaces on the VLP-16's 0-100 scale (a white Lambertian target ~100):
PAINT_REFLECTIVITY = 50.0    # yellow or grey machine enamel, weathered: ~0.5 of white at 905 nm
STEEL_REFLECTIVITY = 30.0    # worn bucket steel and the cylinders' barrels and chromed rods: mostly specular, ~0.3
RUBBER_REFLECTIVITY = 10.0   # the black rubber tracks of the undercarriage: ~0.1
STEEL_PARTS = ("bucket", "boom_cyl", "arm_cyl", "bucket_cyl")   # MJCF geom / tendon names
RUBBER_PARTS = ("undercarriage",)


def part_reflectivity(parts: list[str]) -> np.ndarray:
    """Reflectivity 0-100 of each machine part by its MJCF name: steel, rubber, or else paint."""
    return np.array([STEEL_REFLECTIVITY if n in STEEL_PARTS else RUBBER_REFLECTIVITY if n in RUBBER_PARTS
                     else PAINT_REFLECTIVITY for n in parts], float)


def firing_order(channels: int) -> np.ndarray:
    """Ring (elevation rank, 0 = lowest) of each laser id: the VLP-16's interleaving (0, 8, 1, 9, ... of 16)."""
    half = (channels + 1) // 2
    ids = np.arange(channels)
    return np.where(ids % 2 == 0, ids // 2, ids // 2 + half).astype(np.uint16)


def beam_directions(channels: int, fov_deg, azimuth_step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(N,3) unit directions in the lidar frame, firing-major with laser ids within (N = firings x channels),
    and the ring of each laser id. Plain numpy: the recording-size estimate uses it without Open3D."""
    n_az = max(int(round(360.0 / azimuth_step_deg)), 1)
    lo, hi = fov_deg
    ring = firing_order(channels)
    step = (hi - lo) / (channels - 1) if channels > 1 else 0.0
    el = np.radians(lo + step * ring.astype(float))
    az = np.radians(np.arange(n_az) * 360.0 / n_az)
    A, E = np.meshgrid(az, el, indexing="ij")
    return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3), ring


@dataclass
class Trace:
    """What one revolution's rays hit of one scene, before noise: one entry per ray with a return."""
    index: np.ndarray     # (P,) ray index in firing order (firing k, laser id l: k * channels + l)
    range: np.ndarray     # (P,) true range, m
    cos_inc: np.ndarray   # (P,) |cos| of the angle between the beam and the surface normal
    reflectivity: np.ndarray  # (P,) reflectivity of the hit cell's top material, 0-100
    expected: np.ndarray  # (P,) intensity before noise and quantisation, counts


class Lidar:
    """The LiDAR's beam pattern and measurement model at a fixed mount (cfg: sim.scenario.Lidar)."""

    def __init__(self, cfg, period_s: float | None = None, pose: tuple[np.ndarray, np.ndarray] | None = None):
        """cfg: the scenario's sensors.lidar; period_s: the revolution (default 1 / rate_hz); pose: (world <- lidar
        rotation, origin m) where the LiDAR truly is, if not at its mount (a swayed or miscalibrated mount)."""
        self.cfg = cfg
        self.R = rpy_matrix(cfg.rpy_deg) if pose is None else np.asarray(pose[0], float)  # world <- lidar
        self.t = np.asarray(cfg.position if pose is None else pose[1], float)
        self.period = 1.0 / cfg.rate_hz if period_s is None else period_s
        import open3d as o3d  # here: the recording-size estimate uses this module's beams without Open3D
        c = cfg.channels
        self.n_az = max(int(round(360.0 / cfg.azimuth_step_deg)), 1)
        self.dirs, self.ring_of_laser = beam_directions(c, cfg.fov_deg, cfg.azimuth_step_deg)
        lo, hi = cfg.fov_deg
        self.elevation_deg = lo + ((hi - lo) / (c - 1) if c > 1 else 0.0) * self.ring_of_laser  # per laser id
        self.ring = np.tile(self.ring_of_laser, self.n_az)
        k, lid = np.divmod(np.arange(self.n_az * c), c)
        self.time = (k * (self.period / self.n_az) + lid * LASER_SPACING_S).astype(np.float32)
        rays = np.empty((len(self.dirs), 6), np.float32)
        rays[:, :3] = self.t
        rays[:, 3:] = self.dirs @ self.R.T
        self.rays = rays
        self._rays_t = o3d.core.Tensor(rays)

    @property
    def n_rays(self) -> int:
        """Rays of one revolution."""
        return len(self.dirs)

    def range_gain(self, r: np.ndarray) -> np.ndarray:
        """g(r) = min(1, (r_ref / r)^2) of the intensity model (r in m)."""
        r_ref = self.cfg.intensity_ref_range_m
        return np.minimum(1.0, (r_ref / np.maximum(r, 1e-9)) ** 2)

    def expected_intensity(self, reflectivity: np.ndarray, cos_inc: np.ndarray, r: np.ndarray) -> np.ndarray:
        """rho cos(theta) g(r) in counts, before noise (reflectivity 0-100, r in m)."""
        return reflectivity * cos_inc * self.range_gain(r)

    def trace(self, raycaster: o3d.t.geometry.RaycastingScene, soil, reflectivity: np.ndarray) -> Trace:
        """Cast one revolution against a terrain RaycastingScene; materials from soil's top layer (reflectivity
        0-100 per material label)."""
        hit = raycaster.cast_rays(self._rays_t)
        s = hit["t_hit"].numpy()
        return self._trace(s, hit["primitive_normals"].numpy(), soil, reflectivity)

    def trace_scene(self, scene, with_bodies: bool, reflectivity: np.ndarray) -> Trace:
        """Cast one revolution against a sim.scene.Scene: the terrain (reflectivity 0-100 per material label of
        the hit cell's top layer) and, with_bodies, the machine (part_reflectivity), the bucket (steel) and its
        load (its material's) as last placed."""
        from sim.scene import BUCKET, LOAD, MACHINE
        h = scene.hit(self.rays, with_bodies)
        body = np.full(len(h.t), np.nan)
        body[h.label == BUCKET] = STEEL_REFLECTIVITY
        if (h.label == LOAD).any():
            body[h.label == LOAD] = np.asarray(reflectivity, float)[scene.bucket_load_material]
        if (h.label == MACHINE).any():
            body[h.label == MACHINE] = part_reflectivity(scene.machine_parts)[h.part[h.label == MACHINE]]
        return self._trace(h.t, h.normals, scene.soil, reflectivity, body)

    def _trace(self, s: np.ndarray, normals: np.ndarray, soil, reflectivity: np.ndarray,
               body: np.ndarray | None = None) -> Trace:
        """The trace of per-ray hit distances s (m, inf where none) and normals; body: per ray the reflectivity
        of a body hit (NaN where the ray hit the terrain)."""
        idx = np.flatnonzero(np.isfinite(s) & (s <= self.cfg.max_range_m))
        r = s[idx].astype(float)
        n = normals[idx]
        d = self.rays[idx, 3:]
        cos_inc = np.abs(np.einsum("ij,ij->i", d, n))
        pts = self.rays[idx, :3] + d * s[idx, None]
        j, i, _ = soil.cell_index(pts[:, :2])
        j, i = np.clip(j, 0, soil.shape[0] - 1), np.clip(i, 0, soil.shape[1] - 1)
        rho = np.asarray(reflectivity, float)[soil.top_material()[j, i]]
        if body is not None:
            b = body[idx]
            rho = np.where(np.isnan(b), rho, b)
        return Trace(idx, r, cos_inc, rho, self.expected_intensity(rho, cos_inc, r))

    def measure(self, tr: Trace, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One scan of a trace: (P,3) float32 xyz in the lidar frame, (P,) float32 intensity 0-255 (integers),
        (P,) uint16 ring, (P,) float32 time from the scan start, s. Draws range noise, then intensity noise."""
        cfg = self.cfg
        noise = rng.standard_normal((2, len(tr.index)))
        r = np.maximum(tr.range + cfg.range_sigma_m * noise[0], 0.0)
        xyz = (self.dirs[tr.index] * r[:, None]).astype(np.float32)
        inten = np.clip(np.rint(tr.expected + cfg.intensity_sigma * noise[1]), 0, MAX_INTENSITY).astype(np.float32)
        return xyz, inten, self.ring[tr.index], self.time[tr.index]


class LidarSensor:
    """The LiDAR as a sensor: one full revolution every period on the shared scene, following the soil and,
    with sees_bodies (the scenario's sensors.machine_in_view), the machine and the bucket."""
    frame, topic = LIDAR_FRAME, LIDAR_POINTS

    def __init__(self, cfg, scene, rng: np.random.Generator, tick: float, sees_bodies: bool = False):
        # scans fall on control ticks: the period is a whole number of them
        period = max(int(round(1.0 / (cfg.rate_hz * tick))), 1) * tick
        self.lidar = Lidar(cfg, period)
        self.scene = scene
        self.rng = rng
        self.sees_bodies = sees_bodies
        self.clock = Schedule(1.0 / period)
        self.reflectivity = np.array([m.reflectivity for m in scene.materials], float)
        self._trace = None  # (scene key, Trace): a still ground and machine give the same trace, only new noise
        self.trace_count = 0  # how many scans had to be ray-cast anew (the rest reused a trace)

    def static_transforms(self) -> list:
        """The mount: (world, lidar, origin m, quaternion wxyz), for /tf_static."""
        li = self.lidar
        return [(WORLD, self.frame, li.t.copy(), quat_from_matrix(li.R))]

    def due(self, t: float) -> bool:
        """Whether a scan is due at sim time t, s (one per period, on the control ticks)."""
        return self.clock.due(t)

    def current_trace(self, world=None) -> Trace:
        """The trace of the scene as it is now, with the world's machine where it sees the bodies (ray-cast
        again only when the soil or the machine changed)."""
        rc = self.scene.raycaster()  # rebuilds the terrain if the soil changed since the last build
        key = (self.scene.terrain_version,)
        bodies = self.sees_bodies and world is not None
        if bodies:
            key += self.scene.place_bodies(world)
        if self._trace is None or self._trace[0] != key:
            tr = (self.lidar.trace_scene(self.scene, True, self.reflectivity) if bodies
                  else self.lidar.trace(rc, self.scene.soil, self.reflectivity))
            self._trace = (key, tr)
            self.trace_count += 1
        return self._trace[1]

    def read(self, world, t: float) -> list:
        """One revolution of the scene as it is at t s: a LidarCloudMsg stamped t (the scan's start)."""
        xyz, inten, ring, tm = self.lidar.measure(self.current_trace(world), self.rng)
        return [LidarCloudMsg(t, self.topic, self.frame, xyz, inten, ring, tm)]
