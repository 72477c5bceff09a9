import json
from pathlib import Path

import numpy as np
import pytest
import yaml

SHORT = {
    "name": "short",
    "seed": 7,
    "terrain": {"x0": -0.5, "y0": -1.0, "size_x": 3.5, "size_y": 3.5, "material": "natural_ground_2",
                "segments": [{"material": "sand", "x": [1.7, 2.3], "y": [0.1, 0.7], "thickness": 0.0}]},
    "piles": [{"x": 1.0, "y": -0.7, "height": 0.25, "radius": 0.4, "material": "soil"}],
    "digs": [{"x": 2.05, "y": -0.3, "depth": 0.09, "drag_length": 0.35},
             {"x": 2.05, "y": 0.4, "depth": 0.07, "drag_length": 0.35}],
    "dump": {"x": 0.3, "y": 1.9},
}


def write_scenario(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="session")
def short_run(tmp_path_factory):
    """One simulation of a two-dig scenario through the CLI, shared by the end-to-end tests."""
    from pipeline.cli import main
    d = tmp_path_factory.mktemp("short")
    sc = write_scenario(d / "short.yaml", SHORT)
    out = d / "out"
    assert main(["sim", str(sc), "--out", str(out), "--quiet"]) == 0
    truth = json.loads((out / "truth.json").read_text())
    terrain = dict(np.load(out / "truth_terrain.npz"))
    traj = dict(np.load(out / "truth_trajectory.npz"))
    return {"dir": out, "scenario": sc, "truth": truth, "terrain": terrain, "traj": traj}
