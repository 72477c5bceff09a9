"""One simulation: scenario -> world + sensors + dig script -> recording.mcap and truth files."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.contract import LIDAR_INTENSITY_REF, WORLD
from perception.kinematics import Linkage
from perception.machine_model import MachineModel
from sim import dig as plan
from sim.cycle import Loop, reset_at_home, run_digs
from sim.outputs import RunOutputs
from sim.scenario import Scenario, check_recording_size, to_dict
from sim.scene import Scene
from sim.sensors.base import static_tf
from sim.sensors.bucket_cam import BucketCamSensor
from sim.sensors.lidar import LidarSensor
from sim.sensors.proprio import ProprioSensor
from sim.sensors.stereo import StereoSensor
from sim.truth import DigTruth, TruthRecorder
from sim.world import CTRL_DT, World, seed_streams

BUCKET_GEOM = "bucket"  # the MJCF geom of the bucket: the scene holds the bucket with its load itself


@dataclass
class SimResult:
    digs: list[DigTruth]
    sim_time_s: float
    wall_time_s: float
    physics_wall_s: float
    out_dir: Path | None


def default_dig_region(lk: Linkage, digs) -> list[list[float]]:
    """Axis-aligned box around every dig's swept footprint: the bucket's back reaches 0.35 m past the
    entry point, its curl 0.2 m behind the drag's end; 0.3 m aside for the spill."""
    pts = []
    bf = float(lk.boom_foot[0])
    for d in digs:
        psi, r0 = plan.plane_coords(lk, d.x, d.y)
        for r in (r0 + 0.35, r0 - d.drag_length - 0.2):
            for lat in (-0.3, 0.3):
                pts.append(((bf + r) * math.cos(psi) - lat * math.sin(psi),
                            (bf + r) * math.sin(psi) + lat * math.cos(psi)))
    p = np.asarray(pts)
    (x0, y0), (x1, y1) = p.min(0), p.max(0)
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def prepare(sc: Scenario, out_dir: str | Path | None = None, cameras: bool = True,
            soil_acts: bool = True) -> Loop:
    """World reset from the scenario's seed, sensors, truth recorder and (with out_dir) the outputs, ready
    for `run_digs`. Fails with UnreachableDig before any file is opened."""
    world = World(sc, soil_acts=soil_acts)
    lift = reset_at_home(world, sc.seed)
    plan.check_reachable(world.lk, sc.digs, sc.dump, world.soil.height_at)
    streams = seed_streams(sc.seed)
    region = sc.dig_region or default_dig_region(world.lk, sc.digs)
    truth = TruthRecorder(world, region, sc.sensors.lvdt_rate_hz)
    sensors = [ProprioSensor(sc.sensors, world.machine, np.random.default_rng(streams["proprio"]))]
    seen = sc.sensors.machine_in_view
    # the machine's own triangles from its MJCF; the bucket comes with its load from the scene's bucket
    machine = MachineModel(world.model, exclude=(BUCKET_GEOM,)) if seen else None
    scene = Scene(world.soil, world.materials, np.random.default_rng(streams["texture"]), world.bucket,
                  world.ex.bucket_rgb(), machine)
    stereo = StereoSensor(sc.sensors.stereo, scene, np.random.default_rng(streams["stereo"]), CTRL_DT, seen)
    sensors.append(stereo)
    bucket_cam = None
    if cameras and sc.sensors.bucket_cam.enabled:
        bucket_cam = BucketCamSensor(sc.sensors.bucket_cam, scene, np.random.default_rng(streams["bucket_cam"]),
                                     CTRL_DT)
        sensors.append(bucket_cam)
    if cameras and sc.sensors.lidar.enabled:  # an exteroceptive sensor like the cameras: off for physics benches
        sensors.append(LidarSensor(sc.sensors.lidar, scene, np.random.default_rng(streams["lidar"]), CTRL_DT, seen))
    outputs = None
    if out_dir is not None:
        meta = {"scenario": sc.name, "seed": sc.seed, "dig_region": region, "machine": world.machine.raw,
                LIDAR_INTENSITY_REF: sc.sensors.lidar.intensity_ref_range_m,
                "scenario_config": to_dict(sc), "units": "SI", "frame": WORLD}
        outputs = RunOutputs(out_dir, meta)
        outputs.write([static_tf(sensors)])  # the LiDAR's mount comes with the sensor, as the cameras' do
    return Loop(world, sensors, truth, outputs, cameras=[stereo] if cameras else [], bucket_cam=bucket_cam,
                home_lift_m=lift)


def simulate(sc: Scenario, out_dir: str | Path | None = None, progress: bool = True,
             cameras: bool = True, soil_acts: bool = True, allow_large: bool = False) -> SimResult:
    """Run every dig of a scenario; with out_dir, write recording.mcap, truth.json, truth_terrain.npz.

    cameras=False skips the stereo captures, soil_acts=False the soil's carving and resistance (for
    benchmarks of the physics alone). A recording estimated above the scenario's limits.max_recording_gb
    raises ScenarioError before anything starts, unless allow_large.
    """
    if out_dir is not None and not allow_large:
        check_recording_size(sc, f"scenario '{sc.name}'")
    wall0 = time.perf_counter()
    loop = prepare(sc, out_dir, cameras, soil_acts)
    try:
        run_digs(loop, progress)
    except BaseException:
        if loop.outputs is not None:
            loop.outputs.close()  # the partial recording stays readable up to its last message
        raise
    if loop.outputs is not None:
        loop.outputs.finish(loop.truth)
    w = loop.world
    return SimResult(loop.truth.digs, w.t, time.perf_counter() - wall0, w.physics_wall,
                     None if out_dir is None else Path(out_dir))
