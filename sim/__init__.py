"""The digital twin: MuJoCo excavator, height-field soil, hydraulics, sensors, recording.

The public entry points below are all that `pipeline/` may use; everything else is internal. The run
loop (MuJoCo, Open3D) loads only when `simulate` is first used, so scenario validation and
`extwin schema` stay light.
"""
from sim.dig import UnreachableDig
from sim.errors import InstabilityError
from sim.scenario import (RecordingEstimate, Scenario, ScenarioError, check_recording_size,
                          estimate_recording_size, load_scenario, schema_rows)

__all__ = ["InstabilityError", "RecordingEstimate", "Scenario", "ScenarioError", "SimResult", "UnreachableDig",
           "check_recording_size", "estimate_recording_size", "load_scenario", "schema_rows", "simulate"]


def __getattr__(name: str):
    if name in ("simulate", "SimResult"):
        from sim import run
        return getattr(run, name)
    raise AttributeError(f"module 'sim' has no attribute {name!r}")
