"""Issue 7, recordings: damaged files say what is wrong and where their readable part ends; a capture the
markers announce may not go missing silently; foreign encodings and foreign truth files are one-line errors;
and the reader, fuzzed, ends in a result or a RecordingError, never another exception."""
import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from perception.contract import (CAPTURE, JOINT_NAMES, JOINT_STATES, REFERENCE, STEREO_FRAME, STEREO_POINTS,
                                 WORLD)
from pipeline.cli import main
from pipeline.monitor import STAGES, run_pipeline
from pipeline.reading import read_captures
from pipeline.recording import RecordingError, check_recording, iter_messages, load_proprio, read_metadata
from pipeline.scoring import read_truth
from sim.recording import RecordingWriter
from test_pipeline_fieldlog import CAM, R_CAM, REGION, FieldLog

DIGS = 3
PHASES = ("approach", "drag", "dump")


def quat(R):
    """w, x, y, z of a rotation matrix (trace > -1)."""
    w = np.sqrt(1.0 + np.trace(R)) / 2
    return np.array([w, (R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)])


def ground(rng, depth, n):
    """World points over 4 x 4 m, 3 mm noise, a 0.8 x 0.6 m box pit `depth` m deep at the origin."""
    xy = rng.uniform(-2.0, 2.0, (n, 2))
    z = 0.05 * np.sin(1.3 * xy[:, 0]) * np.cos(0.9 * xy[:, 1]) + rng.normal(0, 0.003, n)
    z -= np.where((np.abs(xy[:, 0]) < 0.4) & (np.abs(xy[:, 1]) < 0.3), depth, 0.0)
    return np.column_stack([xy, z])


def twin_log(path, digs=DIGS, points=100_000, frames=2, seed=4, scenario="tiny"):
    """A twin-like recording through the project's writer: metadata, /tf_static, markers, bursts, joint states.

    Dig k deepens the pit by 5 cm; each cycle has 100 joint-state messages (small records) between its markers.
    Returns the times (s) of the capture markers.
    """
    rng = np.random.default_rng(seed)
    w = RecordingWriter(path, {"scenario": scenario, "seed": seed, "dig_region": REGION,
                               "scenario_config": {"name": scenario, "seed": seed, "digs": [{}] * digs}})
    w.tf(0.0, [(WORLD, STEREO_FRAME, CAM, quat(R_CAM))], static=True)
    t, marks = 0.0, []
    for k in range(digs + 1):
        if k:
            for j, phase in enumerate(PHASES):
                w.dig_event(t, k - 1, phase)
                for _ in range(100 // len(PHASES)):
                    t += 0.01
                    w.joint_state(t, list(JOINT_NAMES), [0.1 * k, 0.2, 0.3, 0.4])
            t += 0.01
        w.dig_event(t, max(k - 1, 0), REFERENCE if k == 0 else CAPTURE)
        marks.append(t)
        for _ in range(frames):
            t += 1 / 15
            w.pointcloud(t, STEREO_POINTS, STEREO_FRAME, (ground(rng, 0.05 * k, points) - CAM) @ R_CAM, None)
        w.flush()
        t += 0.01
    w.dig_event(t, digs, "return")
    w.close()
    return marks


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    d = tmp_path_factory.mktemp("twinlog")
    path = d / "recording.mcap"
    marks = twin_log(path)
    truth = {"scenario": "tiny", "seed": 4, "digs": [
        {"index": k, "ground_volume_truth_m3": 0.8 * 0.6 * 0.05 * (k + 1), "bank_volume_truth_m3": 0.0,
         "bucket_volume_truth_m3": 0.0, "material": "soil"} for k in range(DIGS)]}
    (d / "truth.json").write_text(json.dumps(truth))
    return path, marks, truth


def offsets(path):
    """(offset, opcode, length) of every top-level record of an unchunked MCAP file."""
    b = path.read_bytes()
    pos, out = 8, []
    while pos < len(b) - 8:
        op, n = struct.unpack_from("<BQ", b, pos)
        out.append((pos, op, n))
        pos += 9 + n
    return out


def small_stretch(path, after_s):
    """Offset of a run of small message records (joint states) after the recording's time after_s."""
    recs = offsets(path)
    t0 = None
    for pos, op, n in recs:
        if op == 5:
            ns = struct.unpack_from("<Q", path.read_bytes(), pos + 9 + 6)[0]
            t0 = ns if t0 is None else t0
            if (ns - t0) * 1e-9 > after_s and n < 400:
                return pos + 5
    raise AssertionError("no small records")


def damaged(src, dst, case, marks):
    b = bytearray(src.read_bytes())
    rng = np.random.default_rng(0)
    if case == "random_bytes":
        b = bytearray(rng.integers(0, 256, 50_000, dtype=np.uint8).tobytes())
    elif case == "cut_in_metadata":
        b = b[:300]
    elif case == "cut_at_10_percent":
        b = b[:len(b) // 10]
    elif case == "cut_in_last_capture":
        last = [p for p, op, n in offsets(src) if op == 5 and n > 100_000][-1]
        b = b[:last + 5000]
    elif case.startswith("overwrite_4k"):
        recs = offsets(src)
        first_frames = [k for k, (p, op, n) in enumerate(recs) if n > 100_000 and recs[k - 1][2] < 1000]
        if case == "overwrite_4k_small_records":
            at = small_stretch(src, marks[1] + 0.2)
        elif case == "overwrite_4k_over_a_capture":  # dig 0's capture marker and the head of its first cloud
            at = recs[first_frames[1] - 1][0] - 50
        else:  # inside the points of dig 0's first cloud: no framing broken, garbage coordinates
            at = recs[first_frames[1]][0] + 500_000
        b[at:at + 4096] = rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
    dst.write_bytes(bytes(b))
    return dst


# case: (exit code, what the one error line or the output says, metrics' recording entry or None)
RECORDING_CASES = {
    "random_bytes": (2, "not an MCAP file", None),
    "cut_in_metadata": (2, "truncated or corrupt before its first message", None),
    "cut_at_10_percent": (2, "truncated", None),
    "cut_in_last_capture": (0, "recording truncated: readable until", {"truncated": True, "corrupt": False}),
    "overwrite_4k_small_records": (0, "recording corrupt: readable until", {"truncated": False, "corrupt": True}),
    "overwrite_4k_over_a_capture": (2, "missing", None),
    "overwrite_4k_in_a_cloud": (2, "the message is corrupt", None),
}


@pytest.mark.parametrize("case", RECORDING_CASES)
def test_damaged_recordings_say_what_is_wrong_and_where_the_readable_part_ends(rec, tmp_path, capsys, case):
    src, marks, _ = rec
    bad = damaged(src, tmp_path / "recording.mcap", case, marks)
    code, says, status = RECORDING_CASES[case]
    out = tmp_path / "out"
    assert main(["monitor", str(bad), "--out", str(out)]) == code
    cap = capsys.readouterr()
    if code == 2:
        err = cap.err.strip()
        assert len(err.splitlines()) == 1 and "recording.mcap" in err and says in err, err
        assert "no dig region" not in err
        assert not out.exists()
        return
    assert says in cap.out
    m = json.loads((out / "metrics.json").read_text())
    r = m["recording"]
    assert {k: r[k] for k in status} == status
    assert 0 < r["readable_until_s"] <= marks[-1] + 1 and r["problems"]
    if case == "cut_in_last_capture":
        # the last burst's first frame is cut: that dig still has one frame, or none and is said cut off
        assert r["digs_planned"] == DIGS and r["digs_read"] + len(r["captures_cut_off"]) == DIGS
    else:
        assert r["digs_read"] == DIGS and r["messages"] < r["messages_expected"]


def test_a_whole_recording_is_said_whole(rec):
    src, marks, _ = rec
    st = check_recording(src)
    assert not st.truncated and not st.corrupt and st.notice() is None
    assert st.messages == st.messages_expected and st.readable_bytes == st.size_bytes
    assert st.readable_until_s == pytest.approx(marks[-1] + 2 / 15 + 0.01, abs=1e-6)


def test_a_truncated_file_is_a_clean_prefix_and_a_corrupt_one_reads_on(rec, tmp_path):
    """Truncation keeps every message before the cut; corruption loses only what was overwritten."""
    src, marks, _ = rec
    whole = [(m.topic, m.t) for m in iter_messages(src)]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size * 6 // 10 + 13])
    part = [(m.topic, m.t) for m in iter_messages(cut)]
    assert 0 < len(part) < len(whole) and part == whole[: len(part)]
    st = check_recording(cut)
    assert st.truncated and not st.corrupt and st.readable_until_s == part[-1][1]
    over = damaged(src, tmp_path / "over.mcap", "overwrite_4k_small_records", marks)
    got = [(m.topic, m.t) for m in iter_messages(over)]
    lost = set(whole) - set(got)
    assert got[-1] == whole[-1] and 0 < len(lost) < 60 and set(got) <= set(whole)
    assert {t for t, _ in lost} == {JOINT_STATES}


def test_a_capture_announced_by_the_markers_may_not_be_missing(tmp_path):
    """A capture marker with no cloud after it, or a dig followed by the next dig's markers without its capture."""
    for case in ("marker_without_cloud", "no_capture_marker"):
        log = FieldLog(tmp_path / f"{case}.mcap", {"dig_region": REGION})
        log.extrinsic(0.0, np.eye(3), np.zeros(3))
        log.marker(0.0, 0, REFERENCE)
        log.cloud(0.1, np.ones((3, 3)))
        log.marker(1.0, 0, "dump")
        if case == "marker_without_cloud":
            log.marker(2.0, 0, CAPTURE)
        log.marker(3.0, 1, "approach")
        log.marker(4.0, 1, CAPTURE)
        log.cloud(4.1, np.ones((3, 3)))
        log.close()
        with pytest.raises(RecordingError, match="dig 0") as e:
            read_captures(tmp_path / f"{case}.mcap")
        assert "missing" in str(e.value) or "has no" in str(e.value)


def cloud_log(path, case):
    """A field log whose /stereo/points is in another encoding or layout."""
    log = FieldLog(path, {"dig_region": REGION})
    log.extrinsic(0.0, np.eye(3), np.zeros(3))
    T = log.T
    arr = np.ones((10, 3), np.float32)
    dt, step = 7, 12
    if case == "json_channel":
        ch = log.w.register_channel(STEREO_POINTS, "json", log.w.register_schema("pc", "jsonschema", b"{}"))
        log.w.add_message(ch, 10**12, b'{"x": 1}', 10**12)
        log.close()
        return path
    if case == "uint8_fields":
        dt = 2
    fields = [T["sensor_msgs/msg/PointField"](name=k, offset=4 * i, datatype=dt, count=1) for i, k in enumerate("xyz")]
    if case == "short_data":
        step = 16
    log.write(STEREO_POINTS, "sensor_msgs/msg/PointCloud2", 1.0, T["sensor_msgs/msg/PointCloud2"](
        header=log.header(1.0, STEREO_FRAME), height=1, width=len(arr), fields=fields, is_bigendian=False,
        point_step=step, row_step=step * len(arr), data=arr.view(np.uint8).ravel(), is_dense=True))
    log.close()
    return path


@pytest.mark.parametrize("case, says", [("json_channel", "message encoding 'json'"),
                                        ("uint8_fields", "UINT8, expected FLOAT32 or FLOAT64"),
                                        ("short_data", "needs more than")])
def test_stereo_points_in_another_encoding_is_one_line(tmp_path, capsys, case, says):
    log = cloud_log(tmp_path / "c.mcap", case)
    assert main(["monitor", str(log), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "c.mcap" in err and STEREO_POINTS in err and says in err, err


TRUTH_CASES = {
    "invalid_json": ("{not json", "not valid JSON"),
    "no_digs": ('{"foo": 1}', "digs: missing"),
    "a_list": ("[]", "expected a JSON object"),
    "digs_not_a_list": ('{"digs": 3}', "digs: expected a list"),
    "missing_field": ('{"digs": [{"index": 0}]}', "digs[0].ground_volume_truth_m3: missing"),
    "nan_value": ('{"digs": [{"index": 0, "ground_volume_truth_m3": NaN, "bank_volume_truth_m3": 0, '
                  '"bucket_volume_truth_m3": 0, "material": "soil"}]}', "digs[0].ground_volume_truth_m3"),
    "other_scenario": ({"scenario": "other"}, "scenario 'other' does not match"),
    "other_seed": ({"seed": 99}, "seed 99 does not match"),
    "other_dig_count": ({"digs": "drop_last"}, f"dig count {DIGS - 1} does not match"),
}


@pytest.mark.parametrize("case", TRUTH_CASES)
def test_truth_files_that_do_not_fit_are_one_line_errors(rec, tmp_path, case):
    src, _, truth = rec
    text, says = TRUTH_CASES[case]
    if isinstance(text, dict):
        t = dict(truth, **text)
        if text.get("digs") == "drop_last":
            t["digs"] = truth["digs"][:-1]
        text = json.dumps(t)
    path = tmp_path / "truth.json"
    path.write_text(text)
    st = run_pipeline(src, path, stages=STAGES[:2])  # the recording's check and metadata only
    with pytest.raises(RecordingError) as e:
        read_truth(st)
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and str(path) in msg and says in msg, msg


def test_the_right_truth_is_accepted_and_a_wrong_one_fails_the_cli(rec, tmp_path, capsys):
    src, _, truth = rec
    good = src.parent / "truth.json"
    assert read_truth(run_pipeline(src, good, stages=STAGES[:2])).digs.keys() == {0, 1, 2}
    bad = tmp_path / "t.json"
    bad.write_text(json.dumps(dict(truth, seed=5)))
    assert main(["monitor", str(src), "--truth", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "t.json" in err and not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A tiny recording (200-point clouds) for fuzzing."""
    path = tmp_path_factory.mktemp("fuzz") / "small.mcap"
    twin_log(path, digs=2, points=200, frames=1)
    return path.read_bytes()


def read_everything(path):
    """Every reader a run uses; a result or RecordingError."""
    try:
        st = check_recording(path)
        read_metadata(path)
        read_captures(path, st)
        load_proprio(path)
    except RecordingError as exc:
        assert len(str(exc).splitlines()) == 1 and str(path) in str(exc)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0))
def test_fuzz_truncations(small, tmp_path, cut):
    p = tmp_path / "t.mcap"
    p.write_bytes(small[: int(len(small) * cut)])
    read_everything(p)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(at=st.floats(0.0, 1.0), junk=st.binary(min_size=1, max_size=64), truncate=st.booleans())
def test_fuzz_overwrites(small, tmp_path, at, junk, truncate):
    b = bytearray(small)
    k = int(at * (len(b) - 1))
    b[k:k + len(junk)] = junk
    if truncate:
        b = b[: max(k - 7, 0) + len(b) // 2]
    p = tmp_path / "o.mcap"
    p.write_bytes(bytes(b))
    read_everything(p)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=2000), magic=st.booleans())
def test_fuzz_random_files(tmp_path, data, magic):
    p = tmp_path / "r.mcap"
    p.write_bytes((b"\x89MCAP0\r\n" if magic else b"") + data)
    read_everything(p)


def test_truth_of_another_scenario_with_the_same_name_seed_and_digs_is_refused(tmp_path, short_run):
    from pipeline.monitor import run_pipeline
    from pipeline.recording import RecordingError
    truth = json.loads((short_run["dir"] / "truth.json").read_text())
    truth["dig_region"] = [[x + 0.5, y] for x, y in truth["dig_region"]]
    (tmp_path / "truth.json").write_text(json.dumps(truth))
    with pytest.raises(RecordingError, match="dig_region does not match"):
        run_pipeline(short_run["dir"] / "recording.mcap", tmp_path / "truth.json")
