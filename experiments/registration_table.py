"""The registration comparison (issue 10): every method of perception.registration against the twin's true poses.

Clouds come from the scene directly: the default scenario's initial ground, seen by the stereo camera and by the
LiDAR at their nominal mounts (the target) and again from a truly perturbed pose (the source). The perturbation
D is a rotation of 1-5 deg about a random axis through the dig region's centre c and a shift of 2-10 cm in a
random direction; the sensor truly stands at D(nominal pose), but its points are mapped to world with the nominal
extrinsic, as a pipeline that does not know about the sway would. The source therefore lies at D^-1 of the
ground, sampled from another viewpoint, and a registration should return D. Errors: the rotation angle of
R_est R_D^T, deg, and the translation error where it matters, |T_est(D^-1(c)) - c|, mm.

The target is the reference map of the stereo camera at its true pose, prepared as the pipeline prepares it
(pipeline/registration.py): the ground outside the dig region grown by 0.25 m, averaged into a 5 cm elevation
model. A stereo source is a second stereo frame prepared the same way (voxel 2.5 cm); a LiDAR source is one scan's
raw points on the same stable ground where the map is (voxel 10 cm: the scan's 3 cm range noise), registered
into that map, as the 5D map will register its scans into world. Noise at 1x and 2x the default (stereo
disparity sigma, LiDAR range sigma; the map at 1x for the LiDAR rows). Two grounds: the default scenario's
initial one (flat, 1 cm roughness) and the same with a dump heap and a spoil heap outside the dig region (what
the ground has after the first digs). The correspondence distance is 0.25 m for every method here (the
pipeline's 4 cm is sized for the post's 3 mm / 0.05 deg sway, not for these perturbations). A failure is a
method's reported one (converged False) or an error beyond 1 deg or 5 cm; "target" counts the trials within
0.1 deg and 5 mm. Also printed: the tilt of the estimated "up" and the height error at c, what a height grid
(and so a volume) feels of the error.

    python experiments/registration_table.py [--trials N] [--cpd-trials N] [--methods a,b] [--seed S]
                                             [--ground heaps|flat|both] [--sway]

--sway perturbs by the stereo post's own sway instead (0.05 deg and 3 mm per axis, 1 sigma: what the pipeline
meets in the twin) and registers with the pipeline's 4 cm correspondence distance.

The default (3 trials a cell, CPD on one of them) runs in about 1 min on 2 cores (--sway: 0.5 min).
"""
from __future__ import annotations

import argparse
import copy
import math
import sys
import time

import numpy as np

from perception.heightmap import elevation_points
from perception.kinematics import Linkage
from perception.machine import Machine
from perception.registration import METHODS, register, rotation_error_deg
from pipeline.registration import stable_points
from sim import load_scenario
from sim.run import default_dig_region
from sim.scenario import Pile
from sim.scene import Scene
from sim.sensors.lidar import Lidar
from sim.sensors.stereo import StereoCamera
from sim.soil import load_materials
from sim.terrain import build_soil
from sim.world import seed_streams

MAX_DISTANCE = 0.25     # m: 5 deg at ~1.5 m from the centre plus 10 cm
STABLE_MARGIN = 0.25    # m, as the pipeline's default
STEREO_CELL = 0.05      # m, the pipeline's registration_cell
LIDAR_VOXEL = 0.10      # m: the default's Tukey scales (0.4 and 0.2 voxel) then span the scan's 3 cm range noise
FAIL_DEG, FAIL_M = 1.0, 0.05
SWAY_DEG, SWAY_M = 0.05, 0.003  # the stereo post's default sway (sensors.stereo.jitter_deg, jitter_m)
PIPELINE_MAX_DISTANCE = 0.04    # m, pipeline.state.MonitorConfig.max_distance: sized for that sway
TARGET_DEG, TARGET_M = 0.1, 0.005


def rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation matrix of deg degrees about a unit axis."""
    a = math.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def perturbation(rng: np.random.Generator, c: np.ndarray, sway: bool = False,
                 fixed: tuple[float, float] | None = None) -> np.ndarray:
    """4x4 D: 1-5 deg about a random axis through c (m), then a 2-10 cm shift in a random direction; with sway,
    the stereo post's own sway instead (sensors.stereo jitter: 0.05 deg and 3 mm per axis, 1 sigma); with
    fixed (deg, m), exactly that rotation and shift, in random directions."""
    axis = rng.normal(size=3)
    if fixed is not None:
        R = rotation(axis / np.linalg.norm(axis), fixed[0])
        d = rng.normal(size=3)
        shift = d / np.linalg.norm(d) * fixed[1]
    elif sway:
        w = rng.normal(0.0, SWAY_DEG, 3)
        R = rotation(w / np.linalg.norm(w), float(np.linalg.norm(w)))
        shift = rng.normal(0.0, SWAY_M, 3)
    else:
        R = rotation(axis / np.linalg.norm(axis), rng.uniform(1.0, 5.0))
        d = rng.normal(size=3)
        shift = d / np.linalg.norm(d) * rng.uniform(0.02, 0.10)
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = c - R @ c + shift
    return D


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(N,3) points p (m) under the 4x4 T."""
    return p @ T[:3, :3].T + T[:3, 3]


# the dump heap after a few digs and a spoil heap: relief outside the dig region (what a flat field lacks)
HEAPS = [Pile(x=0.3, y=1.9, height=0.3, radius=0.6, material="natural_ground_1"),
         Pile(x=0.6, y=-1.2, height=0.25, radius=0.4, material="soil")]


class Bench:
    """The default scenario's ground (with heaps, or flat as it starts) as a scene, its dig region, and both
    sensors' nominal mounts."""

    def __init__(self, seed: int, heaps: bool):
        sc = load_scenario()
        if heaps:
            sc.piles = copy.deepcopy(HEAPS)
        self.sc = sc
        mats = load_materials(overrides=sc.materials)
        streams = seed_streams(sc.seed)
        soil = build_soil(sc.terrain, sc.piles, mats, np.random.default_rng(streams["terrain"]))
        self.scene = Scene(soil, mats, np.random.default_rng(streams["texture"]))
        self.region = default_dig_region(Linkage.from_machine(Machine.load()), sc.digs)
        xy = np.mean(self.region, axis=0)
        self.centre = np.array([xy[0], xy[1], sc.terrain.ground_z])
        self.rng = np.random.default_rng(seed)

    def stereo(self, pose, noise: float) -> np.ndarray:
        """World points (nominal extrinsic) of one stereo frame taken from the true pose (R, t)."""
        cfg = copy.deepcopy(self.sc.sensors.stereo)
        cfg.disparity_sigma_px *= noise
        cam = StereoCamera(cfg)
        pts, _, _ = cam.measure(cam.render_scene(self.scene, pose), self.rng)
        world = apply(_pose4(cam.R, cam.t), pts.astype(float))
        return elevation_points(stable_points(world, self.region, STABLE_MARGIN), STEREO_CELL)

    def stereo_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The stereo camera's nominal pose: (world <- optical rotation, origin m)."""
        cam = StereoCamera(self.sc.sensors.stereo)
        return cam.R, cam.t

    def lidar(self, pose, noise: float) -> np.ndarray:
        """World points (nominal extrinsic) of one LiDAR scan taken from the true pose (R, t)."""
        cfg = copy.deepcopy(self.sc.sensors.lidar)
        cfg.range_sigma_m *= noise
        nominal = Lidar(cfg)
        li = Lidar(cfg, pose=pose)
        refl = np.array([m.reflectivity for m in self.scene.materials])
        xyz, *_ = li.measure(li.trace(self.scene.raycaster(), self.scene.soil, refl), self.rng)
        world = apply(_pose4(nominal.R, nominal.t), xyz.astype(float))
        return stable_points(world, self.region, STABLE_MARGIN)

    def lidar_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The LiDAR's nominal pose: (world <- lidar rotation, origin m)."""
        li = Lidar(self.sc.sensors.lidar)
        return li.R, li.t


def _pose4(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def trial(bench: Bench, sensor: str, noise: float, methods: list[str], sway: bool = False,
          fixed: tuple[float, float] | None = None) -> dict[str, dict]:
    """One perturbation of one sensor at one noise level, registered by every method."""
    capture = bench.stereo if sensor == "stereo" else bench.lidar
    R0, t0 = bench.stereo_pose() if sensor == "stereo" else bench.lidar_pose()
    D = perturbation(bench.rng, bench.centre, sway, fixed)
    # a LiDAR scan goes into the map the stereo camera made (as the 5D map registers its scans into world)
    target = bench.stereo(bench.stereo_pose(), noise if sensor == "stereo" else 1.0)
    source = capture((D[:3, :3] @ R0, apply(D, t0[None])[0]), noise)
    if sensor == "lidar":  # only where the map is: a scan point beyond its edge would pair with the edge
        from scipy.spatial import cKDTree
        source = source[cKDTree(target[:, :2]).query(source[:, :2])[0] < 2 * STEREO_CELL]
    voxel = STEREO_CELL / 2 if sensor == "stereo" else LIDAR_VOXEL
    c_src = apply(np.linalg.inv(D), bench.centre[None])[0]
    out = {}
    for m in methods:
        t = time.perf_counter()
        r = register(source, target, m, max_distance=PIPELINE_MAX_DISTANCE if sway else MAX_DISTANCE, voxel=voxel)
        dt = time.perf_counter() - t
        rot = rotation_error_deg(r.transform[:3, :3], D[:3, :3])
        # what a height grid feels: the tilt of the estimated "up" and the height error at the centre
        up = r.transform[:3, :3] @ D[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        tilt = math.degrees(math.acos(min(1.0, abs(float(up[2])))))
        err = apply(r.transform, c_src[None])[0] - bench.centre
        tr = float(np.linalg.norm(err))
        failed = (not r.converged) or rot > FAIL_DEG or tr > FAIL_M
        out[m] = {"rot": rot, "tilt": tilt, "trans": tr, "dz": abs(float(err[2])), "time": dt, "failed": failed,
                  "note": r.note, "points": (len(source), len(target))}
    return out


def has_probreg() -> bool:
    """Whether the optional CPD backend imports."""
    try:
        import probreg  # noqa: F401  (only whether it imports)
        return True
    except ImportError:
        return False


def main(argv: list[str] | None = None) -> int:
    """Print the registration table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="perturbations per sensor and noise level (default 3)")
    ap.add_argument("--cpd-trials", type=int, default=1, help="of which CPD runs on the first N (default 1: it "
                    "is the slowest)")
    ap.add_argument("--methods", default=",".join(METHODS), help="comma-separated subset of " + ", ".join(METHODS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sway", action="store_true", help="perturb by the stereo post's own sway (0.05 deg, 3 mm "
                    "per axis) and register with the pipeline's 4 cm correspondence distance instead")
    ap.add_argument("--fixed", default=None, metavar="DEG,M", help="perturb by exactly DEG degrees and M metres "
                    "in random directions (issue 10's check: 2,0.05)")
    ap.add_argument("--ground", choices=("heaps", "flat", "both"), default="both",
                    help="the default ground with a dump and a spoil heap, as it starts (flat), or both")
    a = ap.parse_args(argv)
    fixed = None
    if a.fixed is not None:
        try:
            fixed = tuple(float(v) for v in a.fixed.split(","))
            assert len(fixed) == 2 and all(math.isfinite(v) and v >= 0 for v in fixed)
        except (ValueError, AssertionError):
            print(f"registration_table: --fixed: expected DEG,M (two finite numbers >= 0), got {a.fixed!r}",
                  file=sys.stderr)
            return 2
    methods = [m for m in a.methods.split(",") if m]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        print(f"registration_table: unknown method(s) {', '.join(unknown)}", file=sys.stderr)
        return 2
    notes = []
    if "cpd" in methods and not has_probreg():
        methods.remove("cpd")
        notes.append("cpd skipped: probreg is not installed (the optional extra, README: Monitoring)")
    grounds = {"heaps": True, "flat": False} if a.ground == "both" else {a.ground: a.ground == "heaps"}
    rows = {}
    wall = time.perf_counter()
    sizes = {}
    for ground, heaps in grounds.items():
        bench = Bench(a.seed, heaps)
        for sensor in ("stereo", "lidar"):
            for noise in (1.0, 2.0):
                for k in range(a.trials):
                    ms = [m for m in methods if m != "cpd" or k < a.cpd_trials]
                    res = trial(bench, sensor, noise, ms, a.sway, fixed)
                    for m, r in res.items():
                        rows.setdefault((ground, sensor, noise, m), []).append(r)
                        sizes[(ground, sensor)] = r["points"]
    what = (f"{fixed[0]:g} deg, {fixed[1] * 100:g} cm" if fixed else
            "the post's sway (0.05 deg, 3 mm per axis)" if a.sway else "1-5 deg, 2-10 cm")
    print(f"Registration against the true pose: {a.trials} perturbations ({what}) per ground, sensor and "
          f"noise level, seed {a.seed}; the default scenario's ground with heaps / flat; source/target points "
          f"(before down-sampling): " + ", ".join(f"{g} {s} {n[0]}/{n[1]}" for (g, s), n in sizes.items()))
    print("| ground | sensor | noise | method | trials | rot err median / max (deg) | of it tilt, median (deg) | "
          "trans err median / max (mm) | of it height, median (mm) | within 0.1 deg & 5 mm | failures | "
          "time median (s) |")
    print("|" + "---|" * 12)
    for (ground, sensor, noise, m), rs in rows.items():
        rot = np.array([r["rot"] for r in rs])
        tr = np.array([r["trans"] for r in rs]) * 1000
        ok = sum((r["rot"] <= TARGET_DEG and r["trans"] <= TARGET_M) for r in rs)
        fails = sum(r["failed"] for r in rs)
        print(f"| {ground} | {sensor} | {noise:g}x | {m} | {len(rs)} | {np.median(rot):.3f} / {rot.max():.3f} | "
              f"{np.median([r['tilt'] for r in rs]):.3f} | {np.median(tr):.1f} / {tr.max():.1f} | "
              f"{np.median([r['dz'] for r in rs]) * 1000:.1f} | {ok}/{len(rs)} | {fails}/{len(rs)} | "
              f"{np.median([r['time'] for r in rs]):.2f} |")
        for r in rs:
            if r["note"]:
                notes.append(f"{ground} {sensor} {noise:g}x {m}: {r['note']}")
    for n in notes:
        print(f"note: {n}")
    print(f"(failure: reported by the method, or beyond {FAIL_DEG} deg or {FAIL_M * 100:g} cm; "
          f"{time.perf_counter() - wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
