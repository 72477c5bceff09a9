"""The rim behind a trench's far wall, seen from the side (MonitorConfig.rim_check; issue 9): the twin's
occlusion_sideview.yaml, a trench dug three times in place and seen by a camera at the side, monitored with and
without the check."""
from dataclasses import replace

import numpy as np
import pytest

from perception.contract import GROUND_VOLUME
from perception.occlusion import CARRIED, RIM_READING, WALL_READING
from pipeline.metrics import metrics_dict
from pipeline.monitor import run_pipeline
from pipeline.occlusion import true_heights
from pipeline.state import MonitorConfig


@pytest.fixture(scope="module")
def sideview(tmp_path_factory):
    from models import SCENARIOS_DIR
    from sim import load_scenario, simulate
    d = tmp_path_factory.mktemp("sideview")
    simulate(load_scenario(SCENARIOS_DIR / "occlusion_sideview.yaml"), d / "run", progress=False)
    rec, truth = d / "run" / "recording.mcap", d / "run" / "truth.json"
    on = run_pipeline(rec, truth)
    off = run_pipeline(rec, truth, replace(MonitorConfig(), rim_check=False))
    return on, off


def _errors(st) -> list[float]:
    return [d["ground_volume_m3"] - d["ground_volume_truth_m3"] for d in metrics_dict(st)["digs"]]


def test_the_rim_behind_the_far_wall_keeps_the_last_map_and_the_digs_read_nearer_the_truth(sideview):
    """Without the check the rim cells behind the far wall read the wall's points, 10-14 cm under the truth at
    the last dig, and the accumulated volume runs high (here +2.6 and +6.8 L at digs 1 and 2, targets 2.0 and
    2.15 L); with it they carry their last measurement (within 3 cm of the truth), and the last dig's error and
    the summed |error| are under 0.7 of the check's absence (+1.4, +3.7 L: what is left is the rebuilt floor and
    the reference, not the rim)."""
    on, off = sideview
    assert metrics_dict(on)["occlusion"]["rim_check"] is True
    assert metrics_dict(off)["occlusion"]["rim_check"] is False
    H = true_heights(on)
    roi = on.region.roi
    swept = np.full(roi.shape, np.nan)
    for i in sorted(on.occlusion.digs):
        od, od_off = on.occlusion.digs[i], off.occlusion.digs[i]
        if od.envelope is not None:
            swept = np.fmin(swept, od.envelope)
        rim = roi & (od.why == RIM_READING)
        assert not (rim & np.isfinite(swept)).any(), i               # no bucket passed over a rim reading
        assert not (roi & (od_off.why == RIM_READING)).any(), i
        assert not (roi & (od_off.why == WALL_READING) & ~np.isfinite(swept)).any(), i   # the cut's own only
        per = metrics_dict(on)["occlusion"]["digs"]
        assert per.get(i, per.get(str(i)))["rim_reading_cells"] == int(rim.sum()), i
        if i == max(on.occlusion.digs):
            assert rim.sum() >= 20, rim.sum()
            assert np.mean((od_off.fused.mean - H[i + 1])[rim]) < -0.06
        if rim.any():
            assert (od.labels[rim] == CARRIED).all(), i
            assert abs(np.mean((od.fused.mean - H[i + 1])[rim])) < 0.03, i
    e_on, e_off = _errors(on), _errors(off)
    truth = [d["ground_volume_truth_m3"] for d in metrics_dict(on)["digs"]]
    assert e_off[-1] > 2 * GROUND_VOLUME.tolerance(truth[-1]), e_off     # the defect
    assert abs(e_on[-1]) < 0.7 * e_off[-1], (e_on, e_off)
    assert sum(map(abs, e_on)) < 0.7 * sum(map(abs, e_off)), (e_on, e_off)
    assert abs(e_on[0]) <= GROUND_VOLUME.tolerance(truth[0]), e_on
