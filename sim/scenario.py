"""Scenario files: a typed, validated YAML schema with units and defaults.

Every key is a dataclass field whose metadata gives its unit, range and meaning; `schema_rows()` lists
them (the README's table is checked against it). Errors name the file and the key, on one line.
"""
from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from sim.soil import MATERIAL_KEYS


MAX_CELLS = 4_000_000  # a 2000 x 2000 grid: the soil, hfield and camera mesh stay within a few GB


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
    depth: float = _f(0.12, "m", "tip depth below the local surface during the drag", 0.0, 1.0)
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
class Lidar:
    position: list = _f([0.0, -1.2, 1.6], "m", "LiDAR origin in world", length=3)
    rpy_deg: list = _f([0.0, 15.0, 60.0], "deg", "roll, pitch, yaw of the LiDAR frame in world", length=3)


@dataclass
class Sensors:
    lvdt_rate_hz: float = _f(100.0, "Hz", "LVDT, pressure and swing encoder rate", 1.0, 1000.0)
    lvdt_noise_m: float = _f(1e-4, "m", "LVDT stroke noise (1 sigma)", 0.0, 0.01)
    swing_noise_rad: float = _f(1e-4, "rad", "swing encoder noise (1 sigma)", 0.0, 0.1)
    pressure_noise_pa: float = _f(2e4, "Pa", "pressure transducer noise (1 sigma)", 0.0, 1e6)
    pressure_max_pa: float = _f(2.5e7, "Pa", "pressure transducer full scale", 1e6, 1e8)
    tf_rate_hz: float = _f(50.0, "Hz", "rate of /tf (from the measured strokes)", 1.0, 1000.0)
    stereo: Camera = field(default_factory=Camera, metadata={"unit": "-", "doc": "stereo camera mount"})
    lidar: Lidar = field(default_factory=Lidar, metadata={"unit": "-", "doc": "LiDAR mount"})


@dataclass
class Scenario:
    name: str = _f("unnamed", "-", "scenario name (goes into the recording and metrics)")
    seed: int = _f(0, "-", "seed of every random draw", 0, 2 ** 32 - 1)
    terrain: Terrain = field(default_factory=Terrain, metadata={"unit": "-", "doc": "ground grid and materials"})
    piles: list = field(default_factory=list, metadata={"item": Pile, "unit": "-", "doc": "static cone piles of loose material"})
    digs: list = field(default_factory=list, metadata={"item": Dig, "unit": "-", "doc": "dig cycles, in order"})
    dump: Dump = field(default_factory=Dump, metadata={"unit": "-", "doc": "where the bucket is emptied"})
    dig_region: list = _f([], "m", "polygon [[x, y], ...] in world scored for volume (default: box around the digs)")
    materials: dict = field(default_factory=dict, metadata={"unit": "-", "doc": "overrides: {name: {key: value}} of the material table"})
    sensors: Sensors = field(default_factory=Sensors, metadata={"unit": "-", "doc": "sensor rates, noise and mounts"})


def _type_name(tp) -> str:
    return {float: "a number", int: "an integer", str: "a string", list: "a list", dict: "a mapping"}.get(tp, str(tp))


def _build(cls, raw, where: str, src: str):
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ScenarioError(f"{src}: {where or 'top level'}: expected a mapping, got {type(raw).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls)}
    for key in raw:
        if key not in known:
            raise ScenarioError(f"{src}: {where + '.' if where else ''}{key}: unknown key "
                                f"(expected one of: {', '.join(known)})")
    kwargs = {}
    for name, f in known.items():
        if name not in raw:
            continue
        path = f"{where}.{name}" if where else name
        kwargs[name] = _value(hints[name], f.metadata, raw[name], path, src)
    return cls(**kwargs)


def _value(tp, meta, v, path: str, src: str):
    if dataclasses.is_dataclass(tp):
        return _build(tp, v, path, src)
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(f"{src}: {path}: expected a number, got {v!r}")
        v = float(v)
    elif tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ScenarioError(f"{src}: {path}: expected an integer, got {v!r}")
    elif tp is str:
        if not isinstance(v, str):
            raise ScenarioError(f"{src}: {path}: expected a string, got {v!r}")
    elif tp is dict:
        if not isinstance(v, dict):
            raise ScenarioError(f"{src}: {path}: expected a mapping, got {v!r}")
        return _materials(v, path, src)
    elif tp is list:
        if not isinstance(v, list):
            raise ScenarioError(f"{src}: {path}: expected a list, got {v!r}")
        if "item" in meta:
            return [_build(meta["item"], item, f"{path}[{i}]", src) for i, item in enumerate(v)]
        if meta.get("len") and len(v) != meta["len"]:
            raise ScenarioError(f"{src}: {path}: expected {meta['len']} numbers, got {len(v)}")
        return [_numbers(x, f"{path}[{i}]", src) for i, x in enumerate(v)]
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ScenarioError(f"{src}: {path}: {v} is out of range [{lo}, {hi}]")
    return v


def _numbers(x, path, src):
    if isinstance(x, list):
        return [_numbers(y, f"{path}[{i}]", src) for i, y in enumerate(x)]
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise ScenarioError(f"{src}: {path}: expected a number, got {x!r}")
    return float(x)


def _materials(v: dict, path: str, src: str) -> dict:
    out = {}
    for name, over in v.items():
        if not isinstance(over, dict):
            raise ScenarioError(f"{src}: {path}.{name}: expected a mapping of material keys")
        for k, x in over.items():
            if k not in MATERIAL_KEYS:
                raise ScenarioError(f"{src}: {path}.{name}.{k}: unknown material key "
                                    f"(expected one of: {', '.join(MATERIAL_KEYS)})")
            if k == "color":
                x = _numbers(x, f"{path}.{name}.{k}", src)
                if not isinstance(x, list) or len(x) != 3 or not all(0.0 <= c <= 1.0 for c in x):
                    raise ScenarioError(f"{src}: {path}.{name}.{k}: expected 3 numbers in [0, 1]")
            else:
                x = _numbers(x, f"{path}.{name}.{k}", src)
                if x < 0 or (k == "swell" and x < 1.0) or (k.endswith("_deg") and x >= 90.0):
                    raise ScenarioError(f"{src}: {path}.{name}.{k}: {x} is out of range")
            out.setdefault(name, {})[k] = x
    return out


def load_scenario(path: str | Path | None = None) -> Scenario:
    """Read and validate a scenario YAML (default: the bundled default scenario)."""
    if path is None:
        from models import SCENARIOS_DIR
        path = SCENARIOS_DIR / "default.yaml"
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such scenario file") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark else ""
        raise ScenarioError(f"{path}: not valid YAML{at}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    sc = _build(Scenario, raw, "", str(path))
    _check(sc, str(path))
    return sc


def _check(sc: Scenario, src: str) -> None:
    """Cross-field rules that the per-key ranges cannot express."""
    from sim.soil import load_materials
    names = {m.name for m in load_materials(overrides=sc.materials)}
    t = sc.terrain
    uses = [("terrain.material", t.material)] + [(f"terrain.segments[{i}].material", s.material)
                                                  for i, s in enumerate(t.segments)]
    uses += [(f"piles[{i}].material", p.material) for i, p in enumerate(sc.piles)]
    for key, name in uses:
        if name not in names:
            raise ScenarioError(f"{src}: {key}: unknown material '{name}' (known: {', '.join(sorted(names))})")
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
    if sc.dig_region and (len(sc.dig_region) < 3 or any(len(p) != 2 for p in sc.dig_region)):
        raise ScenarioError(f"{src}: dig_region: expected a polygon of at least 3 [x, y] points")
    if not sc.digs:
        raise ScenarioError(f"{src}: digs: at least one dig is needed")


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
