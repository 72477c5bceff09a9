"""Scenario files: a typed, validated YAML schema with units and defaults.

Every key is a dataclass field whose metadata gives its unit, range and meaning; `schema_rows()` lists
them (the README's table is checked against it). Errors name the file and the key, on one line.
"""
from __future__ import annotations

import dataclasses
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path

from perception.files import read_yaml
from sim.soil import MATERIAL_KEYS


MAX_CELLS = 4_000_000  # a 2000 x 2000 grid: the soil, hfield and camera mesh stay within a few GB
MIN_CAMERA_AXIS_M = 0.05   # the camera's look_at must lie at least this far from its position
BUCKET_CAM_MOUNTS = ("post", "arm")
STEREO_MODES = ("burst", "continuous")
MAX_LIDAR_RAYS = 2_000_000  # rays of one LiDAR scan (a VLP-16: 28 800): a few hundred MB of ray arrays at most

# a scenario name is also the default output folder runs/<name>: a plain file name, never a path
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
# YAML 1.1 reads 1e6 and 2e-2 (no dot, or no sign in the exponent) as strings: such strings are numbers
NUMERIC_RE = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")
# material keys: (lowest, highest, lowest excluded); color is 3 numbers in [0, 1]
MATERIAL_RANGES = {"density": (0.0, 20000.0, True), "swell": (1.0, 5.0, False), "cohesion": (0.0, 1e7, False),
                   "friction_deg": (0.0, 89.9, False), "wall_friction_deg": (0.0, 89.9, False),
                   "repose_deg": (0.0, 89.9, True), "reflectivity": (0.0, 100.0, False),
                   "texture_contrast": (0.0, 10.0, False)}


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message is one line naming the file and key."""


def _f(default, unit: str, doc: str, lo=None, hi=None, length=None):
    kw = {"default_factory": (lambda d=default: list(d))} if isinstance(default, list) else {"default": default}
    return field(metadata={"unit": unit, "doc": doc, "lo": lo, "hi": hi, "len": length}, **kw)


@dataclass
class Segment:
    material: str = _f("soil", "-", "material name (material table)")
    x: list = _f([1.5, 2.0], "m", "x range [min, max] in world", length=2)
    y: list = _f([-0.5, 0.5], "m", "y range [min, max] in world", length=2)
    thickness: float = _f(0.0, "m", "layer placed on top of the ground (0: the ground itself is this material)", 0.0, 1.0)


@dataclass
class Pile:
    x: float = _f(1.0, "m", "pile centre x in world")
    y: float = _f(-1.5, "m", "pile centre y in world")
    height: float = _f(0.3, "m", "cone height above the ground", 0.0, 1.5)
    radius: float = _f(0.5, "m", "cone base radius", 0.05, 3.0)
    material: str = _f("sand", "-", "material name")


@dataclass
class Dig:
    x: float = _f(2.0, "m", "world x where the bucket tip enters the ground")
    y: float = _f(0.0, "m", "world y where the bucket tip enters the ground")
    depth: float = _f(0.12, "m", "tip depth below the local surface during the drag, its mean (the drag falls "
                      "4 cm: sim/dig.py DRAG_FALL_M)", 0.0, 1.0)
    drag_length: float = _f(0.45, "m", "drag length towards the machine", 0.0, 1.5)


@dataclass
class Dump:
    x: float = _f(0.3, "m", "world x of the dump spot")
    y: float = _f(1.9, "m", "world y of the dump spot")
    release_height: float = _f(0.45, "m", "tip height above the ground while dumping", 0.1, 2.0)


@dataclass
class Terrain:
    x0: float = _f(-1.0, "m", "world x of the first cell centre")
    y0: float = _f(-2.5, "m", "world y of the first cell centre")
    size_x: float = _f(5.0, "m", "extent along x", 0.5, 20.0)
    size_y: float = _f(5.0, "m", "extent along y", 0.5, 20.0)
    cell: float = _f(0.02, "m", "grid cell size", 0.005, 0.2)
    ground_z: float = _f(-0.4, "m", "mean ground height in world (undercarriage sole)", -3.0, 1.0)
    roughness: float = _f(0.01, "m", "RMS height of the random surface roughness", 0.0, 0.2)
    roughness_length: float = _f(0.25, "m", "correlation length of the roughness", 0.02, 5.0)
    material: str = _f("natural_ground_1", "-", "material of the natural ground")
    segments: list = field(default_factory=list, metadata={"item": Segment, "unit": "-",
                           "doc": "rectangular material segments (later entries win)"})


@dataclass
class Camera:
    position: list = _f([3.0, 0.0, 2.4], "m", "camera position in world (on a post in front of the dig area)", length=3)
    look_at: list = _f([1.9, 0.0, -0.4], "m", "world point on the optical axis", length=3)
    roll_deg: float = _f(0.0, "deg", "roll about the optical axis", -180.0, 180.0)
    width: int = _f(640, "px", "image width", 16, 4096)
    height: int = _f(360, "px", "image height", 16, 4096)
    fx: float = _f(350.0, "px", "focal length", 10.0, 10000.0)
    baseline: float = _f(0.12, "m", "stereo baseline", 0.01, 1.0)
    rate_hz: float = _f(15.0, "Hz", "frame rate while capturing", 0.1, 100.0)
    burst_frames: int = _f(3, "-", "frames per capture (before excavation and after each dig)", 1, 100)
    disparity_sigma_px: float = _f(0.1, "px", "disparity noise (1 sigma): sigma_z = z^2 sigma_d / (f b)", 0.0, 5.0)
    texture_threshold: float = _f(6.0, "grey/px", "image gradient below which matching starts to fail", 0.0, 255.0)
    dropout_max: float = _f(0.9, "-", "dropout probability on a textureless pixel", 0.0, 1.0)
    max_range: float = _f(20.0, "m", "depth beyond which no match is reported", 0.5, 100.0)
    jitter_m: float = _f(0.003, "m", "post sway between captures, translation (1 sigma)", 0.0, 0.5)
    jitter_deg: float = _f(0.05, "deg", "post sway between captures, rotation (1 sigma)", 0.0, 10.0)


@dataclass
class GroundCamera(Camera):
    """The ground stereo camera: the camera model plus when it publishes (sensors.stereo)."""
    mode: str = _f("burst", "-", "'burst': frames only in the bursts (before the digs and after each: burst_frames "
                   "at rate_hz; the default scenario's 18 frames ~0.08 GB); 'continuous': also frames at "
                   "continuous_rate_hz through the whole cycle, the machine moving (field-like logs; the default "
                   "scenario's recording is estimated at ~1.3 GB at 1 Hz, ~12.6 GB at 15 Hz, an upper bound: "
                   "measured ~55-85 % of it). The bursts, their markers and the machine's holds stay as in 'burst'")
    continuous_rate_hz: float = _f(1.0, "Hz", "frame rate between the bursts in mode 'continuous' (a ZED publishes "
                                   "up to 15 Hz; ~4.4 MB a 640 x 360 frame, so 1 Hz keeps the default scenario within "
                                   "limits.max_recording_gb)", 0.1, 100.0)


@dataclass
class BucketCamera(Camera):
    """The bucket camera: the stereo camera's model on a post beside the swing path (DESIGN.md), shown the
    loaded bucket after each dig at its `show_holds`. The default holds differ only by the swing, so the two
    views merge through a pose change that the kinematics gets right to about a millimetre."""
    enabled: bool = _f(True, "-", "show the loaded bucket to this camera after each dig (the 'show' phase)")
    position: list = _f([2.08, 1.20, 1.60], "m", "camera position in world (on a post beside the swing path, "
                        "outside the bucket's reach)", length=3)
    look_at: list = _f([1.19, 0.91, 0.25], "m", "world point on the optical axis (the bucket at the show)",
                       length=3)
    fx: float = _f(700.0, "px", "focal length (a 49 deg horizontal field: the bucket fills more pixels and the "
                   "depth noise z^2 sigma_d / (f b) halves against the ground camera's 350 px)", 10.0, 10000.0)
    max_range: float = _f(2.0, "m", "depth beyond which no match is reported (the ground behind the bucket "
                          "is not wanted)", 0.5, 100.0)
    jitter_m: float = _f(0.0, "m", "post sway between shows, translation (1 sigma)", 0.0, 0.5)
    jitter_deg: float = _f(0.0, "deg", "post sway between shows, rotation (1 sigma)", 0.0, 10.0)
    show_holds: list = field(default_factory=lambda: [[25.0, 10.0], [50.0, 10.0]], metadata={
        "unit": "deg", "doc": "[swing, tilt] of each show hold (1 to 4): the bucket held at that swing angle with "
        "its opening tilted from level by tilt about the boom-plane normal (positive: tip down, the opening "
        "turned towards the machine)", "points": 2})
    show_reach: float = _f(1.0, "m", "tip x in the boom plane (from the boom foot) during the show", 0.2, 3.0)
    show_height: float = _f(0.35, "m", "world z of the bucket tip during the show", -1.0, 3.0)
    mount: str = _f("post", "-", "'post': fixed in world at position / look_at; 'arm': on the arm at arm_position "
                    "/ arm_look_at, its mount on /tf_static under the arm link (the world pose then comes "
                    "through the link chain of /tf)")
    arm_position: list = _f([0.0, 0.0, 0.30], "m", "camera position in the arm link's frame (mount 'arm'; origin "
                            "at the boom-arm pin, x towards the bucket pin): on a bracket above the arm's root",
                            length=3)
    arm_look_at: list = _f([0.82, 0.0, -0.24], "m", "arm-frame point on the optical axis (mount 'arm'): the "
                           "cavity of a bucket held at the default show", length=3)


@dataclass
class Lidar:
    """A VLP-16-like spinning LiDAR (sim/sensors/lidar.py: beam pattern, range noise, intensity model)."""
    enabled: bool = _f(True, "-", "record the LiDAR's scans on /lidar/points")
    position: list = _f([3.0, 0.0, 2.6], "m", "LiDAR origin in world (on the stereo camera's post, above the "
                        "camera)", length=3)
    rpy_deg: list = _f([15.0, 70.0, 180.0], "deg", "roll, pitch, yaw of the LiDAR frame in world (x forward, z "
                       "the spin axis; R = Rz(yaw) Ry(pitch) Rx(roll)): facing the machine, pitched down at the dig "
                       "area, rolled so that the rings cross it obliquely", length=3)
    rate_hz: float = _f(10.0, "Hz", "revolutions per second, one scan each (emitted at the control tick it "
                        "falls on)", 1.0, 50.0)
    channels: int = _f(16, "-", "lasers, evenly spaced over fov_deg, fired in the VLP-16's interleaved order",
                       1, 128)
    fov_deg: list = _f([-15.0, 15.0], "deg", "elevation of the lowest and the highest laser", length=2)
    azimuth_step_deg: float = _f(0.2, "deg", "azimuth between firings (a VLP-16: 0.2 at 10 Hz); 360 / step "
                                 "is rounded to whole firings", 0.01, 10.0)
    range_sigma_m: float = _f(0.03, "m", "range noise along the beam (1 sigma)", 0.0, 1.0)
    max_range_m: float = _f(100.0, "m", "returns beyond this range are dropped", 0.5, 300.0)
    intensity_ref_range_m: float = _f(3.0, "m", "range up to which intensity = reflectivity x cos(incidence); "
                                      "beyond, it falls as (ref / range)^2", 0.1, 300.0)
    intensity_sigma: float = _f(1.0, "count", "intensity noise (1 sigma) before quantisation to 0-255", 0.0, 50.0)


@dataclass
class Sensors:
    lvdt_rate_hz: float = _f(100.0, "Hz", "LVDT, pressure and swing encoder rate", 1.0, 1000.0)
    lvdt_noise_m: float = _f(1e-4, "m", "LVDT stroke noise (1 sigma)", 0.0, 0.01)
    swing_noise_rad: float = _f(1e-4, "rad", "swing encoder noise (1 sigma)", 0.0, 0.1)
    pressure_noise_pa: float = _f(2e4, "Pa", "pressure transducer noise (1 sigma)", 0.0, 1e6)
    pressure_max_pa: float = _f(2.5e7, "Pa", "pressure transducer full scale", 1e6, 1e8)
    tf_rate_hz: float = _f(50.0, "Hz", "rate of /tf (from the measured strokes)", 1.0, 1000.0)
    machine_in_view: bool = _f(True, "-", "the ray-cast sensors (stereo, bucket camera, LiDAR) see the whole "
                               "machine at its true pose (false: the ground camera and the LiDAR see the "
                               "terrain only, the bucket camera the terrain and the bucket with its load)")
    stereo: GroundCamera = field(default_factory=GroundCamera, metadata={"unit": "-", "doc": "stereo camera mount "
                                 "and capture timing"})
    bucket_cam: BucketCamera = field(default_factory=BucketCamera,
                                     metadata={"unit": "-", "doc": "bucket camera mount and show poses"})
    lidar: Lidar = field(default_factory=Lidar, metadata={"unit": "-", "doc": "LiDAR mount, beams and noise"})


@dataclass
class Limits:
    max_recording_gb: float = _f(2.0, "GB", "largest recording a run may write, estimated before it starts "
                                 "(extwin run/sim --allow-large goes on anyway)", 0.001, 10000.0)


@dataclass
class Scenario:
    name: str = _f("unnamed", "-", "scenario name (goes into the recording and metrics)")
    seed: int = _f(0, "-", "seed of every random draw", 0, 2 ** 32 - 1)
    terrain: Terrain = field(default_factory=Terrain, metadata={"unit": "-", "doc": "ground grid and materials"})
    piles: list = field(default_factory=list, metadata={"item": Pile, "unit": "-", "doc": "static cone piles of loose material"})
    digs: list = field(default_factory=list, metadata={"item": Dig, "unit": "-", "doc": "dig cycles, in order"})
    dump: Dump = field(default_factory=Dump, metadata={"unit": "-", "doc": "where the bucket is emptied"})
    dig_region: list = field(default_factory=list, metadata={
        "unit": "m", "doc": "polygon [[x, y], ...] in world scored for volume (default: box around the digs)",
        "points": 2})
    materials: dict = field(default_factory=dict, metadata={"unit": "-", "doc": "overrides: {name: {key: value}} of the material table"})
    sensors: Sensors = field(default_factory=Sensors, metadata={"unit": "-", "doc": "sensor rates, noise and mounts"})
    limits: Limits = field(default_factory=Limits, metadata={"unit": "-", "doc": "guards checked before a run starts"})


def _show(v, limit: int = 40) -> str:
    """A value for a one-line message: repr, newlines escaped, long ones cut."""
    r = repr(v)
    return r if len(r) <= limit else r[:limit - 3] + "..."


def _key(k) -> str:
    """A mapping key for a one-line message: plain names as they are, anything else as its repr."""
    return k if isinstance(k, str) and k.isprintable() and k.strip() == k and k else _show(k)


def _build(cls, raw, where: str, src: str):
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ScenarioError(f"{src}: {where or 'top level'}: expected a mapping, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in known:
            raise ScenarioError(f"{src}: {where + '.' if where else ''}{_key(key)}: unknown key "
                                f"(expected one of: {', '.join(known)})")
    kwargs = {}
    for name, f in known.items():
        if name not in raw:
            continue
        path = f"{where}.{name}" if where else name
        kwargs[name] = _value(hints[name], f.metadata, raw[name], path, src)
    return cls(**kwargs)


def _number(v, path: str, src: str, integer: bool = False):
    """A finite number (an integer for integer keys); numeric-looking strings such as '1e6' count."""
    want = "an integer" if integer else "a number"
    if isinstance(v, str) and NUMERIC_RE.fullmatch(v.strip()):
        v = float(v) if any(c in v for c in ".eE") else int(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{src}: {path}: expected {want}, got {_show(v)}")
    try:
        x = float(v)
    except OverflowError:  # an integer beyond any float
        x = math.inf
    if not math.isfinite(x):
        raise ScenarioError(f"{src}: {path}: expected a finite number, got {_show(v)}")
    if not integer:
        return x
    if isinstance(v, float):
        if not v.is_integer():
            raise ScenarioError(f"{src}: {path}: expected an integer, got {_show(v)}")
        v = int(v)
    return v


def _value(tp, meta, v, path: str, src: str):
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, path, src)
    if tp is bool:
        if not isinstance(v, bool):
            raise ScenarioError(f"{src}: {path}: expected true or false, got {_show(v)}")
        return v
    if tp is float:
        v = _number(v, path, src)
    elif tp is int:
        v = _number(v, path, src, integer=True)
    elif tp is str:
        if not isinstance(v, str):
            raise ScenarioError(f"{src}: {path}: expected a string, got {_show(v)}")
        if not v.isprintable():
            raise ScenarioError(f"{src}: {path}: expected one line of printable text, got {_show(v)}")
    elif tp is dict:
        if not isinstance(v, dict):
            raise ScenarioError(f"{src}: {path}: expected a mapping, got {_show(v)}")
        return _materials(v, path, src)
    elif tp is list:
        if not isinstance(v, list):
            raise ScenarioError(f"{src}: {path}: expected a list, got {_show(v)}")
        if "item" in meta:
            return [_build(meta["item"], item, f"{path}[{i}]", src) for i, item in enumerate(v)]
        if "points" in meta:
            return [_numbers(p, f"{path}[{i}]", src, meta["points"]) for i, p in enumerate(v)]
        if meta.get("len") and len(v) != meta["len"]:
            raise ScenarioError(f"{src}: {path}: expected {meta['len']} numbers, got {len(v)}")
        return [_number(x, f"{path}[{i}]", src) for i, x in enumerate(v)]
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ScenarioError(f"{src}: {path}: {v} is out of range [{lo}, {hi}]")
    return v


def _numbers(x, path: str, src: str, n: int) -> list[float]:
    """A flat list of n finite numbers."""
    if not isinstance(x, list) or len(x) != n:
        raise ScenarioError(f"{src}: {path}: expected a list of {n} numbers, got {_show(x)}")
    return [_number(y, f"{path}[{i}]", src) for i, y in enumerate(x)]


def _materials(v: dict, path: str, src: str) -> dict:
    out = {}
    for name, over in v.items():
        where = f"{path}.{_key(name)}"
        if not isinstance(name, str) or not name or not name.isprintable():
            raise ScenarioError(f"{src}: {where}: a material name must be a non-empty string")
        if not isinstance(over, dict):
            raise ScenarioError(f"{src}: {where}: expected a mapping of material keys")
        out[name] = {}
        for k, x in over.items():
            if k not in MATERIAL_KEYS:
                raise ScenarioError(f"{src}: {where}.{_key(k)}: unknown material key "
                                    f"(expected one of: {', '.join(MATERIAL_KEYS)})")
            if k == "color":
                x = _numbers(x, f"{where}.{k}", src, 3)
                if not all(0.0 <= c <= 1.0 for c in x):
                    raise ScenarioError(f"{src}: {where}.{k}: expected 3 numbers in [0, 1]")
            else:
                x = _number(x, f"{where}.{k}", src)
                lo, hi, open_lo = MATERIAL_RANGES[k]
                if x < lo or x > hi or (open_lo and x == lo):
                    raise ScenarioError(f"{src}: {where}.{k}: {x} is out of range "
                                        f"{'(' if open_lo else '['}{lo}, {hi}]")
            out[name][k] = x
    return out


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Read and validate a scenario YAML (default: the bundled default scenario)."""
    if path is None:
        from models import SCENARIOS_DIR
        path = SCENARIOS_DIR / "default.yaml"
    path = Path(path)
    raw = read_yaml(path, ScenarioError, "scenario")
    sc = _build(Scenario, raw, "", str(path))
    _check(sc, str(path))
    return sc


def _check(sc: Scenario, src: str) -> None:
    """Cross-field rules that the per-key ranges cannot express."""
    from sim.soil import load_materials
    if not NAME_RE.fullmatch(sc.name):
        raise ScenarioError(f"{src}: name: {_show(sc.name)} is not a plain name (1-64 letters, digits, '.', "
                            f"'_' or '-', starting with a letter or digit): it names the output folder runs/<name>")
    _check_materials(sc, src)
    names = {m.name for m in load_materials(overrides=sc.materials)}
    t = sc.terrain
    uses = [("terrain.material", t.material)] + [(f"terrain.segments[{i}].material", s.material)
                                                  for i, s in enumerate(t.segments)]
    uses += [(f"piles[{i}].material", p.material) for i, p in enumerate(sc.piles)]
    for key, name in uses:
        if name not in names:
            raise ScenarioError(f"{src}: {key}: unknown material {_show(name)} (known: {', '.join(sorted(names))})")
    for i, s in enumerate(t.segments):
        for ax in ("x", "y"):
            lo, hi = getattr(s, ax)
            if lo >= hi:
                raise ScenarioError(f"{src}: terrain.segments[{i}].{ax}: min must be below max")
    cells = (int(round(t.size_x / t.cell)) + 1) * (int(round(t.size_y / t.cell)) + 1)
    if cells > MAX_CELLS:
        raise ScenarioError(f"{src}: terrain.cell: {cells:,} cells exceed {MAX_CELLS:,}; use a larger cell "
                            f"or a smaller terrain")
    x1, y1 = t.x0 + t.size_x, t.y0 + t.size_y
    for i, d in enumerate(sc.digs):
        if not (t.x0 <= d.x <= x1 and t.y0 <= d.y <= y1):
            raise ScenarioError(f"{src}: digs[{i}]: ({d.x}, {d.y}) lies outside the terrain")
    if not (t.x0 <= sc.dump.x <= x1 and t.y0 <= sc.dump.y <= y1):
        raise ScenarioError(f"{src}: dump: ({sc.dump.x}, {sc.dump.y}) lies outside the terrain")
    if sc.dig_region:
        _check_region(sc.dig_region, t, src)
    _check_camera(sc.sensors.stereo, "sensors.stereo", src)
    if sc.sensors.stereo.mode not in STEREO_MODES:
        raise ScenarioError(f"{src}: sensors.stereo.mode: expected one of {', '.join(STEREO_MODES)}, got "
                            f"{_show(sc.sensors.stereo.mode)}")
    _check_camera_sees_digs(sc.sensors.stereo, "sensors.stereo", sc.digs, sc.terrain.ground_z, src)
    if not sc.digs:
        raise ScenarioError(f"{src}: digs: at least one dig is needed")
    _check_lidar(sc.sensors.lidar, "sensors.lidar", src)
    bc = sc.sensors.bucket_cam
    if bc.enabled:
        _check_camera(bc, "sensors.bucket_cam", src)
        if not 1 <= len(bc.show_holds) <= 4:
            raise ScenarioError(f"{src}: sensors.bucket_cam.show_holds: expected 1 to 4 [swing, tilt] holds, "
                                f"got {len(bc.show_holds)}")
        for i, (_, tilt) in enumerate(bc.show_holds):
            if not -40.0 <= tilt <= 40.0:
                raise ScenarioError(f"{src}: sensors.bucket_cam.show_holds[{i}]: tilt {tilt} deg is out of range "
                                    f"[-40, 40] (the load would pour out)")
        _check_camera_sees_show(bc, src)


def _check_materials(sc: Scenario, src: str) -> None:
    """A material that the table does not have needs every key."""
    from sim.soil import load_materials
    table = {m.name for m in load_materials()}
    for name, over in sc.materials.items():
        missing = [k for k in MATERIAL_KEYS if k not in over]
        if name not in table and missing:
            raise ScenarioError(f"{src}: materials.{_key(name)}: a new material needs every key; missing: "
                                f"{', '.join(missing)}")


def _check_region(region: list, t: Terrain, src: str) -> None:
    """A polygon of at least 3 points, inside the terrain, enclosing some area."""
    if len(region) < 3:
        raise ScenarioError(f"{src}: dig_region: expected a polygon of at least 3 [x, y] points")
    x1, y1 = t.x0 + t.size_x, t.y0 + t.size_y
    for i, (x, y) in enumerate(region):
        if not (t.x0 <= x <= x1 and t.y0 <= y <= y1):
            raise ScenarioError(f"{src}: dig_region[{i}]: ({x}, {y}) lies outside the terrain "
                                f"[{t.x0}, {x1}] x [{t.y0}, {y1}]")
    xs, ys = [p[0] for p in region], [p[1] for p in region]
    area = 0.5 * abs(sum(xs[k - 1] * ys[k] - xs[k] * ys[k - 1] for k in range(len(region))))
    if area < t.cell ** 2:
        raise ScenarioError(f"{src}: dig_region: the polygon encloses {area:.3g} m2, less than one terrain cell")


def _check_lidar(li: Lidar, key: str, src: str) -> None:
    """Elevations within +-90 deg, lowest below highest (one laser: equal), and a scan of bounded size."""
    lo, hi = li.fov_deg
    if not (-90.0 <= lo <= hi <= 90.0) or (li.channels > 1 and lo == hi):
        raise ScenarioError(f"{src}: {key}.fov_deg: expected [lowest, highest] elevations in [-90, 90] deg, the "
                            f"lowest below the highest, got {li.fov_deg}")
    rays = li.channels * max(int(round(360.0 / li.azimuth_step_deg)), 1)
    if rays > MAX_LIDAR_RAYS:
        raise ScenarioError(f"{src}: {key}.azimuth_step_deg: {rays:,} rays a scan exceed {MAX_LIDAR_RAYS:,}; use "
                            f"a coarser step or fewer channels")


def _check_camera(cam: Camera, key: str, src: str) -> None:
    """The optical axis must be defined: look_at apart from the position (a vertical axis is fine:
    sim.frames.optical_frame picks the image x axis then)."""
    d = math.dist(cam.position, cam.look_at)
    if d < MIN_CAMERA_AXIS_M:
        raise ScenarioError(f"{src}: {key}.look_at: {d:.3g} m from {key}.position; the optical axis needs "
                            f"at least {MIN_CAMERA_AXIS_M} m")


def _check_camera_sees_digs(cam: Camera, key: str, digs: list, ground_z: float, src: str) -> None:
    """Every dig's entry point, on the mean ground, must fall in the image and within max_range: a camera
    aimed elsewhere would simulate the whole run for nothing to measure."""
    import numpy as np
    from sim.frames import optical_frame
    R = optical_frame(cam.position, cam.look_at, cam.roll_deg)
    for i, dg in enumerate(digs):
        v = R.T @ (np.array([dg.x, dg.y, ground_z]) - np.asarray(cam.position))
        u, w = (cam.fx * v[0] / v[2] + (cam.width - 1) / 2.0, cam.fx * v[1] / v[2] + (cam.height - 1) / 2.0) \
            if v[2] > 0 else (math.inf, math.inf)
        if not (v[2] > 0 and 0 <= u < cam.width and 0 <= w < cam.height):
            raise ScenarioError(f"{src}: {key}: digs[{i}] ({dg.x}, {dg.y}) is outside the camera's view; aim "
                                f"{key}.look_at at the dig area")
        if v[2] >= cam.max_range:
            raise ScenarioError(f"{src}: {key}: digs[{i}] ({dg.x}, {dg.y}) lies {v[2]:.1f} m deep in the view, "
                                f"beyond {key}.max_range ({cam.max_range} m)")


def bucket_cam_pose(cam: BucketCamera, lk, q, swing: float):
    """(R world <- optical, position m) of the bucket camera with the machine at joint angles q (1, 3), swing
    rad: the post's fixed pose, or the arm link's pose composed with the mount."""
    import numpy as np
    from sim.frames import optical_frame
    if cam.mount != "arm":
        return optical_frame(cam.position, cam.look_at, cam.roll_deg), np.asarray(cam.position, float)
    Ta = lk.link_pose("arm", q, swing)[0]
    Rm = optical_frame(cam.arm_position, cam.arm_look_at, cam.roll_deg)
    return Ta[:3, :3] @ Rm, Ta[:3, :3] @ np.asarray(cam.arm_position, float) + Ta[:3, 3]


def _check_camera_sees_show(cam: BucketCamera, src: str) -> None:
    """Each show hold must be reachable and the whole bucket (its profile's corners) in the bucket camera's
    image and depth range: a camera that misses the bucket would simulate every show for nothing."""
    import numpy as np
    from perception.kinematics import Linkage
    from perception.machine import Machine
    m = Machine.load()
    lk = Linkage.from_machine(m)
    prof, hw = np.asarray(m.bucket_profile, float), m.bucket_width / 2.0
    corners = np.vstack([np.column_stack([prof[:, 0], np.full(len(prof), y), prof[:, 1]]) for y in (-hw, hw)])
    if cam.mount not in BUCKET_CAM_MOUNTS:
        raise ScenarioError(f"{src}: sensors.bucket_cam.mount: expected one of {', '.join(BUCKET_CAM_MOUNTS)}, "
                            f"got {cam.mount!r}")
    if cam.mount == "arm" and math.dist(cam.arm_position, cam.arm_look_at) < MIN_CAMERA_AXIS_M:
        raise ScenarioError(f"{src}: sensors.bucket_cam.arm_look_at: {math.dist(cam.arm_position, cam.arm_look_at):.3g} "
                            f"m from arm_position; the optical axis needs at least {MIN_CAMERA_AXIS_M} m")
    key = "sensors.bucket_cam.show_holds"
    for i, (sw, tilt) in enumerate(cam.show_holds):
        q = lk.angles_from_tip(np.array([[cam.show_reach, cam.show_height]]), -math.pi + math.radians(tilt))
        if not (np.isfinite(q).all() and lk.within_limits(q)[0]):
            raise ScenarioError(f"{src}: {key}[{i}]: the bucket cannot reach this hold (tip {cam.show_reach} m out, "
                                f"{cam.show_height} m high, tilt {tilt} deg) within its joint and stroke limits")
        T = lk.bucket_pose(q, math.radians(sw))[0]
        Rc, pc = bucket_cam_pose(cam, lk, q, math.radians(sw))
        v = (corners @ T[:3, :3].T + T[:3, 3] - pc) @ Rc
        with np.errstate(divide="ignore", invalid="ignore"):
            u = cam.fx * v[:, 0] / v[:, 2] + (cam.width - 1) / 2.0
            w = cam.fx * v[:, 1] / v[:, 2] + (cam.height - 1) / 2.0
        inside = (v[:, 2] > 0) & (u >= 0) & (u < cam.width) & (w >= 0) & (w < cam.height)
        if not inside.all():
            aim = "arm_look_at" if cam.mount == "arm" else "look_at"
            raise ScenarioError(f"{src}: sensors.bucket_cam: the bucket at {key}[{i}] is (partly) outside the "
                                f"camera's view; aim sensors.bucket_cam.{aim} at it")
        if v[:, 2].max() >= cam.max_range:
            raise ScenarioError(f"{src}: sensors.bucket_cam: the bucket at {key}[{i}] lies {v[:, 2].max():.2f} m "
                                f"deep in the view, beyond sensors.bucket_cam.max_range ({cam.max_range} m)")


# Recording size model, calibrated on the default scenario (5 digs, 640 x 360, 3 frames a burst, 100 Hz):
# 149 s simulated, 82.3 MB written; the estimate below gives 93 MB (every pixel counted as a point).
CONTROL_HZ = 100.0       # sim.world.CTRL_DT: sensors read at most once per control tick
DIG_S = 32.0             # s of one dig cycle (measured: 29.8 s on the default, scenario1 and scenario2)
RETURN_S = 5.0           # s of the final return home
SHOW_MOVE_S = 2.7        # s of the move to one show hold and its settling (measured on the default: 2.4 s + 0.3 s)
RECORD_BYTES = 31        # MCAP message record overhead (opcode, length, channel, sequence, two times)
PIXEL_BYTES = 3 + 16     # one rgb8 image pixel + one xyz/rgb float32 point (a hit on every pixel: an upper bound)
FRAME_BYTES = 64 + 373 + 96 + 3 * RECORD_BYTES  # image and cloud headers, camera_info
PROPRIO_BYTES = 140 + 6 * 52 + 7 * RECORD_BYTES  # joint state and six pressures per sample
TF_BYTES = 364 + RECORD_BYTES
LIDAR_POINT_BYTES = 22   # x, y, z, intensity float32, ring uint16, time float32 (sim.recording.LIDAR_DTYPE)
LIDAR_SCAN_BYTES = 189 + RECORD_BYTES  # PointCloud2 header with its six fields (measured: 220 bytes empty)


@dataclass(frozen=True)
class RecordingEstimate:
    """What a run of a scenario will write to recording.mcap, estimated before it starts (GB = 1e9 bytes)."""
    duration_s: float     # simulated time
    frames: int           # stereo frames: burst_frames x (one capture before the digs + one after each), in
                          # continuous mode plus continuous_rate_hz x the time outside the bursts, and
                          # bucket-camera frames: burst_frames x show holds x digs
    camera_bytes: int
    proprio_bytes: int
    lidar_bytes: int = 0
    scans: int = 0        # LiDAR scans: the rate x the run's duration

    @property
    def bytes(self) -> int:
        return self.camera_bytes + self.proprio_bytes + self.lidar_bytes

    @property
    def gb(self) -> float:
        return self.bytes / 1e9


def estimate_recording_size(sc: Scenario) -> RecordingEstimate:
    """Recording size of a scenario's run: camera frames x resolution, proprio rate x the run's duration."""
    cam, se = sc.sensors.stereo, sc.sensors
    tick = 1.0 / CONTROL_HZ
    period = max(round(1.0 / (cam.rate_hz * tick)), 1) * tick  # frames fall on control ticks
    captures = len(sc.digs) + 1
    frames = captures * cam.burst_frames
    duration = len(sc.digs) * DIG_S + RETURN_S + captures * cam.burst_frames * period
    bursts_s = captures * cam.burst_frames * period
    bc = sc.sensors.bucket_cam
    b_frames = 0
    if bc.enabled:
        holds = len(sc.digs) * len(bc.show_holds)
        b_period = max(round(1.0 / (bc.rate_hz * tick)), 1) * tick
        b_frames = holds * bc.burst_frames
        duration += holds * (SHOW_MOVE_S + bc.burst_frames * b_period)
    if cam.mode == "continuous":  # between the bursts, over the whole cycle (the show holds included)
        c_period = max(round(1.0 / (cam.continuous_rate_hz * tick)), 1) * tick
        frames += int(max(duration - bursts_s, 0.0) / c_period)
    camera = frames * (cam.width * cam.height * PIXEL_BYTES + FRAME_BYTES)
    if bc.enabled:
        frames += b_frames
        camera += b_frames * (bc.width * bc.height * PIXEL_BYTES + FRAME_BYTES)
    rate = min(se.lvdt_rate_hz, CONTROL_HZ)
    proprio = duration * (rate * PROPRIO_BYTES + min(se.tf_rate_hz, rate) * TF_BYTES)
    scans, lidar = 0, 0
    li = se.lidar
    if li.enabled:
        l_period = max(round(1.0 / (li.rate_hz * tick)), 1) * tick  # scans fall on control ticks
        scans = int(duration / l_period) + 1
        lidar = scans * (lidar_returns(li, sc.terrain) * LIDAR_POINT_BYTES + LIDAR_SCAN_BYTES)
    return RecordingEstimate(duration, frames, int(camera), int(proprio), int(lidar), scans)


def lidar_returns(li: Lidar, t: Terrain) -> int:
    """Returns of one LiDAR scan on the flat mean ground of the terrain (its rays that meet the plane
    z = ground_z within the terrain and max_range_m): within a few per cent of a scan of the real ground."""
    import numpy as np
    from sim.frames import rpy_matrix
    from sim.sensors.lidar import beam_directions
    d = beam_directions(li.channels, li.fov_deg, li.azimuth_step_deg)[0] @ rpy_matrix(li.rpy_deg).T
    p = np.asarray(li.position, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (t.ground_z - p[2]) / d[:, 2]
    ok = np.isfinite(s) & (s > 0) & (s <= li.max_range_m)
    x, y = p[0] + s[ok] * d[ok, 0], p[1] + s[ok] * d[ok, 1]
    inside = (x >= t.x0) & (x <= t.x0 + t.size_x) & (y >= t.y0) & (y <= t.y0 + t.size_y)
    return int(inside.sum())


def check_recording_size(sc: Scenario, src: str) -> RecordingEstimate:
    """The estimate, or a ScenarioError (one line, saying how to go on) above limits.max_recording_gb."""
    est = estimate_recording_size(sc)
    limit = sc.limits.max_recording_gb
    if est.gb > limit:
        cam = sc.sensors.stereo
        raise ScenarioError(
            f"{src}: limits.max_recording_gb: the recording would be about {est.gb:.3g} GB ({est.frames} frames "
            f"of {cam.width} x {cam.height} px, {est.duration_s:.0f} s), above the limit of {limit:g} GB; use "
            f"fewer pixels, burst_frames{', a lower sensors.stereo.continuous_rate_hz' if cam.mode == 'continuous' else ''} "
            f"or digs, raise limits.max_recording_gb, or pass --allow-large")
    return est


def schema_rows(cls=Scenario, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key, unit, default, meaning) for every scenario key, depth first."""
    rows = []
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        tp = typing.get_type_hints(cls)[f.name]
        if dataclasses.is_dataclass(tp):
            rows.append((key, "-", "", f.metadata["doc"]))
            rows += schema_rows(tp, key + ".")
        elif "item" in f.metadata:
            rows.append((key, "-", "[]", f.metadata["doc"]))
            rows += schema_rows(f.metadata["item"], key + "[].")
        else:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            rows.append((key, f.metadata["unit"], repr(default), f.metadata["doc"]))
    return rows


def to_dict(sc: Scenario) -> dict:
    """The scenario with every default filled in, as plain data."""
    return dataclasses.asdict(sc)
