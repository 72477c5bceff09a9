"""The monitoring run as stages over a typed RunState: order, typed parts, scoring apart from estimation."""
import ast
import dataclasses
import json
from pathlib import Path

import pytest

import perception.contract as C
from perception.contract import DIG_KEYS, GROUND_VOLUME, METRICS_KEYS
from perception.heightmap import HeightGrid
from perception.volume import VolumeResult
from pipeline.metrics import metrics_dict
from pipeline.monitor import OUTPUT, SCORE, STAGES, MonitorConfig, RunState, monitor, run_pipeline
from pipeline.recording import RecordingError, RecordingStatus
from pipeline.scoring import TRUTH_FIELDS
from pipeline.state import (BucketVolumes, Calibration, Map5D, Occlusion, Captures, SoilClasses, DigRegion, DigScore, GroundVolumes, Metadata, RegistrationCheck, Truth,
                            TruthDig, Mount)
from test_pipeline_fieldlog import PIT_M3, REGION, write_field_log

ROOT = Path(__file__).resolve().parents[1]
SCORED = {"error_m3", "within_target"}


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    """A field-style log with dig markers and metadata, and a truth file a little off the estimate."""
    d = tmp_path_factory.mktemp("stages")
    rec = write_field_log(d / "rec.mcap", pits=(False, True), markers=True,
                          metadata={"scenario": "pit", "seed": 5, "dig_region": REGION})
    truth = d / "truth.json"
    truth.write_text(json.dumps({"digs": [{"index": 0, "ground_volume_truth_m3": PIT_M3 * 1.01,
                                           "bank_volume_truth_m3": PIT_M3, "bucket_volume_truth_m3": 0.12,
                                           "material": "soil", "contact_depth_m": 0.2}]}))
    return rec, truth


def boom(state):
    raise AssertionError("the scoring stage ran")


def without_scoring():
    return [dataclasses.replace(s, fn=boom) if s.kind == SCORE else s for s in STAGES]


def test_stage_list_is_ordered_estimate_score_output_and_names_state_fields():
    kinds = [s.kind for s in STAGES]
    order = {"estimate": 0, SCORE: 1, OUTPUT: 2}
    assert kinds == sorted(kinds, key=order.__getitem__)
    names = {f.name for f in dataclasses.fields(RunState)}
    assert all(s.adds in names for s in STAGES)
    assert len({s.adds for s in STAGES}) == len(STAGES)


def test_stages_run_in_order_and_each_adds_its_typed_part(log, tmp_path):
    rec, truth = log
    expected = {"recording_status": RecordingStatus, "metadata": Metadata, "region": DigRegion, "captures": Captures, "registration": dict,
                "mount": Mount,
                "ground": GroundVolumes, "truth": Truth, "scores": dict, "plots": list, "report": Path,
                "metrics_file": Path, "soil_classes": SoilClasses, "soil_truth": dict,
                "bucket_scans": (dict, type(None)), "bucket_volumes": BucketVolumes, "calibration": Calibration,
                "map5d": Map5D, "map5d_truth": (dict, type(None)), "map5d_files": (list, type(None)),
                "occlusion": Occlusion, "occlusion_truth": (dict, type(None)), "view": (Path, type(None))}
    seen = []

    def traced(stage):
        def fn(state):
            assert getattr(state, stage.adds) is None, f"{stage.adds} filled before its stage"
            part = stage.fn(state)
            assert isinstance(part, expected[stage.adds]), stage.adds
            seen.append(stage.adds)
            return part
        return dataclasses.replace(stage, fn=fn)

    st = run_pipeline(rec, truth, out=tmp_path / "o", stages=[traced(s) for s in STAGES])
    assert seen == [s.adds for s in STAGES]
    assert all(isinstance(v, RegistrationCheck) for v in st.registration.values())
    gv = st.ground.digs[0]
    assert isinstance(gv.grid, HeightGrid) and isinstance(gv.volume, VolumeResult)
    assert isinstance(st.truth.digs[0], TruthDig) and isinstance(st.scores[0], DigScore)
    assert [e.index for e in st.estimates()] == [0]
    assert st.metrics_file.is_file() and st.report.is_file() and all(p.is_file() for p in st.plots)
    assert not list((tmp_path / "o").glob("*.tmp"))


def test_without_truth_the_scoring_stages_never_run(log, tmp_path):
    rec, _ = log
    st = run_pipeline(rec, out=tmp_path / "o", stages=without_scoring())
    assert st.truth is None and st.scores is None
    m = json.loads(st.metrics_file.read_text())
    for d in m["digs"]:
        assert not [k for k in d if k.endswith("_truth_m3") or k in SCORED or k in TRUTH_FIELDS], d
        assert set(DIG_KEYS) - set(TRUTH_FIELDS) <= set(d)
    assert m["digs"][0]["ground_volume_m3"] == pytest.approx(PIT_M3, rel=0.02)
    report = st.report.read_text()
    assert "| 0 |" in report and "True" not in report
    # not vacuous: the same stubs do run when a truth file is given
    with pytest.raises(AssertionError, match="scoring stage ran"):
        run_pipeline(rec, log[1], stages=without_scoring())


def test_with_truth_every_contract_key_is_there_and_scored_by_the_target(log):
    rec, truth = log
    m = monitor(rec, truth)
    assert set(METRICS_KEYS) <= set(m) and m["scenario"] == "pit" and m["seed"] == 5
    d = m["digs"][0]
    assert set(DIG_KEYS) <= set(d) and d["material"] == "soil"
    assert d["error_m3"] == d["ground_volume_m3"] - d["ground_volume_truth_m3"]
    assert d["within_target"] is GROUND_VOLUME.within(d["ground_volume_m3"], d["ground_volume_truth_m3"])
    assert d["within_target"] is True


def test_estimates_do_not_depend_on_truth(log):
    rec, truth = log
    a, b = monitor(rec), monitor(rec, truth)
    for da, db in zip(a["digs"], b["digs"]):
        assert {k: v for k, v in db.items() if k in da} == da


def test_rejected_registration_is_not_scored(log):
    rec, truth = log
    st = run_pipeline(rec, truth, MonitorConfig(min_fitness=1.01))
    assert st.ground.digs == {} and st.scores == {}
    d = metrics_dict(st)["digs"][0]
    assert d["ground_volume_m3"] is None and "rejected" in d["note"]
    assert d["ground_volume_truth_m3"] == pytest.approx(PIT_M3 * 1.01) and not SCORED & set(d)


def test_missing_or_bad_truth_file(log, tmp_path):
    rec, _ = log
    with pytest.raises(RecordingError, match="no such truth file"):
        run_pipeline(rec, tmp_path / "absent.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"digs": [{"index": 0}]}))
    with pytest.raises(RecordingError, match="bad.json"):
        run_pipeline(rec, bad)


def test_report_states_the_contract_target(log, tmp_path):
    rec, truth = log
    report = run_pipeline(rec, truth, out=tmp_path).report.read_text()
    head = GROUND_VOLUME.text.partition(", ")[0]
    assert f"within {head} of truth" in report


def contract_strings():
    """Names the contract owns: topics, frames, phases, joints, cylinders, record and message names."""
    vals = set()
    for k, v in vars(C).items():
        if k.isupper() and isinstance(v, str) and k not in ("DIG_EVENT_DEF",):
            vals.add(v)
        elif k.isupper() and isinstance(v, tuple) and v is not DIG_KEYS and v is not METRICS_KEYS:
            vals |= set(v)
        elif isinstance(v, dict):
            vals |= set(v)
    vals |= {t.text for t in vars(C).values() if isinstance(t, C.Target)}
    return vals


def code_strings(path):
    """String constants of a module that are not docstrings (nor argparse's program name or a subcommand's
    name, the CLI's own words: `extwin bucket` names a command, not the bucket link)."""
    tree = ast.parse(path.read_text())
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    docs |= {id(n.value) for n in ast.walk(tree) if isinstance(n, ast.keyword) and n.arg == "prog"}
    docs |= {id(n.args[0]) for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
             and n.func.attr == "add_parser" and n.args and isinstance(n.args[0], ast.Constant)}
    return [(n.lineno, n.value) for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs]


def test_pipeline_repeats_no_contract_name_or_target():
    names = contract_strings()
    assert C.STEREO_POINTS in names and C.REFERENCE in names and C.JOINT_NAMES[0] in names
    topics = {v for v in names if isinstance(v, str) and v.startswith("/")} | {"/hydraulics/"}
    bad = []
    for path in sorted((ROOT / "pipeline").glob("*.py")):
        for line, s in code_strings(path):
            if s in names or any(t in s for t in topics) or "0.002" in s or "3 %" in s:
                bad.append(f"{path.name}:{line}: {s!r}")
        for n in ast.walk(ast.parse(path.read_text())):
            if isinstance(n, ast.Constant) and n.value == GROUND_VOLUME.abs:
                bad.append(f"{path.name}:{n.lineno}: {n.value}")
    assert not bad, bad
