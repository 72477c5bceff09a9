"""The truth recorder against volumes known in closed form."""
import numpy as np
import pytest

from conftest import write_scenario


def test_ground_volume_truth_of_a_known_pit(tmp_path):
    from sim import load_scenario
    from sim.truth import TruthRecorder
    from sim.world import World
    sc = load_scenario(write_scenario(tmp_path / "flat.yaml", {
        "terrain": {"x0": 0.0, "y0": 0.0, "size_x": 2.0, "size_y": 2.0, "roughness": 0.0, "ground_z": -0.4},
        "digs": [{"x": 1.0, "y": 1.0}]}))
    w = World(sc)
    w.reset()
    # region: the cells centred at x in [0.60, 1.00] and y in [0.60, 1.40] m (21 x 41 cells)
    region = [[0.59, 0.59], [1.01, 0.59], [1.01, 1.41], [0.59, 1.41]]
    truth = TruthRecorder(w, region, 100.0)
    truth.begin_dig(0)
    # a pit 0.15 m deep under the cells centred at x in [0.80, 1.20], y in [0.80, 1.20]: half inside the region
    xs = np.arange(0.795, 1.2051, 0.005)
    X, Y = np.meshgrid(xs, xs)
    w.soil.carve(np.stack([X.ravel(), Y.ravel(), np.full(X.size, -0.55)], 1))
    truth.end_dig()
    inside = 11 * 21  # cells centred at x 0.80..1.00 (11) and y 0.80..1.20 (21)
    assert truth.digs[0].ground_volume_truth_m3 == pytest.approx(inside * 0.02 ** 2 * 0.15, rel=1e-12)
    terrain = truth.terrain_arrays()
    assert terrain["height"].shape[0] == 2
    assert np.isclose(terrain["height"][0] - terrain["height"][1], 0.15).sum() == 21 * 21
