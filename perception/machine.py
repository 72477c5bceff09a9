"""The machine parameter file (models/machine.yaml or a field machine's copy) as typed objects.

A field machine ships this file without the MJCF; both the twin and the pipeline read it through here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from perception.contract import CYLINDERS
from perception.files import read_yaml


@dataclass(frozen=True)
class Cylinder:
    """One hydraulic cylinder: pin-to-pin length l0 + stroke (m); areas in m^2, flow in m^3/s."""
    name: str
    l0: float
    stroke_max: float
    head_area: float
    rod_area: float
    max_flow: float
    servo_kp: float = 0.0   # N/m, the valve's stroke servo (used by the twin)
    servo_kv: float = 0.0   # N s/m


@dataclass(frozen=True)
class Hydraulics:
    """Pressures in Pa, swing speed in rad/s, swing torque in N m."""
    relief_pressure: float
    return_pressure: float
    sensor_max_pressure: float
    swing_speed_max: float
    swing_torque_max: float


@dataclass(frozen=True)
class Machine:
    """Pins (x, y in their body frame, m), cylinders, hydraulics, bucket cross-section and masses."""
    path: Path
    pins: dict[str, dict[str, np.ndarray]]
    cylinders: dict[str, Cylinder]
    boom_foot: np.ndarray              # boom foot pin F in the house frame, m
    joint_limits_deg: dict[str, tuple[float, float]]
    link_lengths: dict[str, float]
    hydraulics: Hydraulics
    bucket_profile: np.ndarray         # (K, 2) cavity cross-section in the bucket frame (x, z), m
    bucket_width: float                # m
    cutting_edge_half_width: float     # m, either side of the tip pin T
    masses_kg: dict[str, float] = field(default_factory=dict)
    raw: dict = field(default_factory=dict, repr=False)  # the file as read (for recording metadata)

    @classmethod
    def load(cls, path: str | Path | None = None) -> "Machine":
        """Read a machine parameter YAML (default: the twin's models/machine.yaml)."""
        if path is None:
            from models import MACHINE_YAML
            path = MACHINE_YAML
        path = Path(path)
        data = read_yaml(path, ValueError, "machine table")
        for key in ("pins", "cylinders", "boom_foot_in_house", "link_lengths", "joint_limits_deg"):
            if not isinstance(data, dict) or key not in data:
                raise ValueError(f"{path}: missing key '{key}'")
        try:
            return cls._from_dict(path, data)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{path}: malformed machine parameters ({exc.__class__.__name__}: {exc})") from None

    @classmethod
    def from_dict(cls, d: dict, source: str = "machine record") -> "Machine":
        """Machine parameters from their decoded YAML mapping (e.g. a recording's metadata record)."""
        try:
            return cls._from_dict(Path(source), d)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"{source}: malformed machine parameters ({exc.__class__.__name__}: {exc})") from None

    @classmethod
    def _from_dict(cls, path: Path, d: dict) -> "Machine":
        pins = {body: {name: np.asarray(xy, float) for name, xy in table.items()} for body, table in d["pins"].items()}
        cyl = {}
        for name in CYLINDERS:
            c = d["cylinders"][name]
            a_head = math.pi * float(c["bore"]) ** 2 / 4.0
            a_rod = a_head - math.pi * float(c["rod"]) ** 2 / 4.0
            cyl[name] = Cylinder(name, float(c["l0"]), float(c["stroke_max"]), a_head, a_rod, float(c["max_flow"]),
                                 float(c.get("servo_kp", 0.0)), float(c.get("servo_kv", 0.0)))
        h = d.get("hydraulics", {})
        hyd = Hydraulics(float(h.get("relief_pressure", 2.06e7)), float(h.get("return_pressure", 3e5)),
                         float(h.get("sensor_max_pressure", 2.5e7)), float(h.get("swing_speed_max", 0.6)),
                         float(h.get("swing_torque_max", 6e3)))
        ll = {k: float(v) for k, v in d["link_lengths"].items()}
        edge = d.get("tip_edge", {})
        return cls(path=path, pins=pins, cylinders=cyl, boom_foot=np.asarray(d["boom_foot_in_house"], float),
                   joint_limits_deg={k: tuple(map(float, v)) for k, v in d["joint_limits_deg"].items()},
                   link_lengths=ll, hydraulics=hyd,
                   bucket_profile=np.asarray(d.get("bucket_profile", []), float).reshape(-1, 2),
                   bucket_width=ll["bucket_width"],
                   cutting_edge_half_width=float(edge.get("lateral_half_width", ll["bucket_width"] / 2)),
                   masses_kg={k: float(v) for k, v in d.get("masses_kg", {}).items()}, raw=d)

    def same_as(self, other: "Machine") -> bool:
        """Whether two machines hold the same parameters (their files as read)."""
        import json
        return json.dumps(self.raw, sort_keys=True, default=str) == json.dumps(other.raw, sort_keys=True, default=str)

    def pin(self, body: str, name: str) -> np.ndarray:
        """Pin (x, y) in its body frame, m."""
        return self.pins[body][name]

    def cylinder_array(self, attr: str) -> np.ndarray:
        """One cylinder attribute in CYLINDERS order, e.g. cylinder_array('head_area') in m^2."""
        return np.array([getattr(self.cylinders[c], attr) for c in CYLINDERS])
