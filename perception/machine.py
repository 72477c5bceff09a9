"""The machine parameter file (models/machine.yaml or a field machine's copy) as plain numbers."""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

CYLINDERS = ("boom", "arm", "bucket")


@dataclass(frozen=True)
class Cylinder:
    """One hydraulic cylinder: pin-to-pin length l0 + stroke; areas in m^2, flow in m^3/s."""
    name: str
    l0: float
    stroke_max: float
    head_area: float
    rod_area: float
    max_flow: float


def load_machine(path: str | Path | None = None) -> dict:
    """Read a machine parameter YAML (default: the twin's models/machine.yaml)."""
    if path is None:
        from models import MACHINE_YAML
        path = MACHINE_YAML
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: cannot read machine parameters ({exc})") from None
    for key in ("pins", "cylinders", "boom_foot_in_house", "link_lengths"):
        if not isinstance(data, dict) or key not in data:
            raise ValueError(f"{path}: missing key '{key}'")
    data["_path"] = str(path)
    return data


def cylinders(machine: dict) -> dict[str, Cylinder]:
    """Cylinder table with head and annulus (rod-side) areas from bore and rod diameters."""
    out = {}
    for name in CYLINDERS:
        c = machine["cylinders"][name]
        a_head = math.pi * float(c["bore"]) ** 2 / 4.0
        a_rod = a_head - math.pi * float(c["rod"]) ** 2 / 4.0
        out[name] = Cylinder(name, float(c["l0"]), float(c["stroke_max"]), a_head, a_rod,
                             float(c["max_flow"]))
    return out


def pin(machine: dict, body: str, name: str) -> np.ndarray:
    """Pin (x, y) in its body frame, m."""
    return np.asarray(machine["pins"][body][name], dtype=float)
