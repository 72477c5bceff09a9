"""The digital twin: MuJoCo excavator, height-field soil, hydraulics, sensors, recording.

The public entry points below are all that `pipeline/` may use; everything else is internal.
"""
from sim.dig import UnreachableDig
from sim.run import SimResult, simulate
from sim.scenario import Scenario, ScenarioError, load_scenario, schema_rows

__all__ = ["Scenario", "ScenarioError", "SimResult", "UnreachableDig", "load_scenario", "schema_rows", "simulate"]
