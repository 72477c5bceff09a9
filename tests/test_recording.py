"""The recording: standard ROS 2 MCAP, read back by an independent reader, robust to truncation."""
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages

from conftest import SHORT, write_scenario
from perception.contract import (BUCKET_CAM_IMAGE, BUCKET_CAM_INFO, BUCKET_CAM_POINTS, LIDAR_POINTS, CHAMBERS, CYLINDERS, DIG_EVENTS, JOINT_NAMES, JOINT_STATES, PRESSURE_TOPICS,
                                 STEREO_IMAGE, STEREO_INFO, STEREO_POINTS, TF, TF_STATIC)
from pipeline.recording import RecordingError, iter_messages, load_proprio, read_metadata
from test_pipeline_fieldlog import FieldLog

ROOT = Path(__file__).resolve().parents[1]
TOPICS = ({JOINT_STATES, TF_STATIC, TF, DIG_EVENTS, STEREO_POINTS, STEREO_IMAGE, STEREO_INFO, BUCKET_CAM_POINTS,
           BUCKET_CAM_IMAGE, BUCKET_CAM_INFO, LIDAR_POINTS} | set(PRESSURE_TOPICS))


def test_independent_reader_sees_every_topic(short_run):
    rec = short_run["dir"] / "recording.mcap"
    counts = {}
    for m in read_ros2_messages(str(rec)):
        counts[m.channel.topic] = counts.get(m.channel.topic, 0) + 1
        if m.channel.topic == JOINT_STATES and counts[m.channel.topic] == 1:
            assert tuple(m.ros_msg.name) == JOINT_NAMES
        if m.channel.topic in PRESSURE_TOPICS and counts[m.channel.topic] == 1:
            assert 0.0 <= m.ros_msg.fluid_pressure <= 2.5e7
    assert set(counts) == TOPICS
    mine = {}
    for m in iter_messages(rec):
        mine[m.topic] = mine.get(m.topic, 0) + 1
    assert mine == counts
    dur = short_run["truth"]["duration_s"]
    assert counts[JOINT_STATES] == pytest.approx(dur * 100, abs=2)


def test_metadata_carries_scenario_and_dig_region(short_run):
    meta = read_metadata(short_run["dir"] / "recording.mcap")
    assert meta["scenario"] == "short" and meta["seed"] == 7
    assert len(meta["dig_region"]) >= 3
    assert meta["dig_region"] == short_run["truth"]["dig_region"]


def test_truncated_recording_reads_up_to_the_last_complete_message(short_run, tmp_path):
    rec = short_run["dir"] / "recording.mcap"
    full = rec.read_bytes()
    whole = [(m.topic, m.t) for m in iter_messages(rec)]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full[: len(full) * 6 // 10 + 13])  # mid-record
    part = [(m.topic, m.t) for m in iter_messages(cut)]
    assert 0 < len(part) < len(whole)
    assert part == whole[: len(part)]  # a clean prefix: nothing garbled, nothing skipped
    p = load_proprio(cut)
    assert len(p.t) > 0 and np.all(np.diff(p.t) > 0)


def test_killed_simulation_leaves_a_readable_recording(tmp_path):
    sc = write_scenario(tmp_path / "s.yaml", SHORT)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "sim", str(sc), "--out", str(out), "--quiet"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    # the run writes into its staging folder beside out until it has finished
    partial = tmp_path / f".out.staging-{proc.pid}" / "recording.mcap.partial"
    deadline = time.time() + 90
    n = 0
    while time.time() < deadline and n < 300:
        time.sleep(0.5)
        if partial.exists():
            try:
                n = len(load_proprio(partial).t)
            except RecordingError:
                n = 0
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert partial.exists()
    p = load_proprio(partial)
    assert len(p.t) >= 300
    assert not out.exists()  # nothing half-done where the results go


def _block_term():
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})


# "blocked": started with SIGTERM blocked, as a child forked while multiprocessing spawns its resource tracker
@pytest.mark.parametrize("sig, code, pre", [(signal.SIGTERM, 143, None), (signal.SIGINT, 130, None),
                                            (signal.SIGTERM, 143, _block_term)], ids=["SIGTERM", "SIGINT", "blocked"])
def test_an_interrupted_simulation_finishes_its_recording_and_says_so(tmp_path, sig, code, pre):
    from mcap.reader import make_reader
    sc = write_scenario(tmp_path / "s.yaml", SHORT)
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("earlier results")
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "sim", str(sc), "--out", str(out), "--quiet"],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=pre)
    partial = tmp_path / f".out.staging-{proc.pid}" / "recording.mcap.partial"
    t0 = time.time()
    while time.time() < t0 + 90 and proc.poll() is None and not (partial.exists() and partial.stat().st_size > 12_000_000):
        time.sleep(0.2)
    size = partial.stat().st_size if partial.exists() else None
    assert proc.poll() is None, f"the run ended before the signal ({time.time() - t0:.1f} s, partial {size} B)"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, f"signalled after {time.time() - t0:.1f} s at {size} B; stderr: {err[-500:]}"
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0] and "Traceback" not in err
    kept = tmp_path / "out.interrupted" / "recording.mcap.partial"
    with open(kept, "rb") as fh:  # the ordinary reader needs the summary and footer
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics.message_count > 100
    assert (out / "metrics.json").read_text() == "earlier results" and not (out / "recording.mcap").exists()


def test_missing_topic_and_garbage_are_one_line_errors(tmp_path, short_run):
    bogus = tmp_path / "x.mcap"
    bogus.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="x.mcap"):
        load_proprio(bogus)
    with pytest.raises(RecordingError, match="no such recording"):
        load_proprio(tmp_path / "absent.mcap")
    # a recording without the joint-state topic
    w = FieldLog(tmp_path / "nojs.mcap", {"scenario": "x"})
    for k in range(5):
        w.pressure(0.01 * k, 1e6)
    w.close()
    with pytest.raises(RecordingError, match=f"{JOINT_STATES} is missing"):
        load_proprio(tmp_path / "nojs.mcap")
    # cut inside the metadata, before any message
    small = tmp_path / "small.mcap"
    small.write_bytes((short_run["dir"] / "recording.mcap").read_bytes()[:300])
    with pytest.raises(RecordingError, match="truncated"):
        load_proprio(small)


def test_proprio_of_a_field_log_in_contract_order_and_a_missing_pressure_named(tmp_path):
    """A rig that publishes the joints in another order; one transducer silent."""
    names = JOINT_NAMES[::-1]
    for silent in (None, (CYLINDERS[-1], CHAMBERS[-1])):
        w = FieldLog(tmp_path / "p.mcap")
        for k in range(4):
            w.joint_state(0.01 * k, names, [10 * k + j for j in range(len(names))])
            for c in CYLINDERS:
                for s in CHAMBERS:
                    if (c, s) != silent:
                        w.pressure(0.01 * k, 1e6 * (k + 1), c, s)
        w.close()
        if silent is None:
            p = load_proprio(tmp_path / "p.mcap")
            last = len(names) - 1
            assert np.array_equal(p.swing, [10 * k + last for k in range(4)])      # swing was published last
            assert np.array_equal(p.strokes[:, 0], [10 * k + last - 1 for k in range(4)])
            head, rod = p.pressures_at(CYLINDERS[0], np.array([0.015]))
            assert head[0] == pytest.approx(2.5e6) and rod[0] == pytest.approx(2.5e6)
        else:
            topic = next(t for t, cs in PRESSURE_TOPICS.items() if cs == silent)
            with pytest.raises(RecordingError, match=f"{topic} is missing"):
                load_proprio(tmp_path / "p.mcap")


class _InterruptedWrite:
    """A file whose first large write is cut in two by a SIGINT, as a signal landing during the write(2) of a
    camera frame does: without deferral the handler's KeyboardInterrupt leaves half a record behind."""

    def __init__(self, fh):
        self.fh, self.fired = fh, False

    def write(self, b) -> int:
        if self.fired or len(b) < 64:
            return self.fh.write(b)
        self.fired = True
        mv = memoryview(b)
        n = self.fh.write(mv[: len(b) // 2])
        signal.raise_signal(signal.SIGINT)
        return n + self.fh.write(mv[len(b) // 2:])

    def __getattr__(self, name):
        return getattr(self.fh, name)


def test_a_signal_during_a_write_still_leaves_a_readable_recording(tmp_path):
    from mcap.reader import make_reader
    from sim.outputs import RunOutputs
    from sim.recording import PressureMsg
    out = RunOutputs(tmp_path, {"scenario": "x"})
    out.writer._fh = out.writer._m.fh = _InterruptedWrite(out.writer._fh)
    msgs = [PressureMsg(0.01 * k, "boom", "head", 1e6 + k, 1.0) for k in range(50)]
    with pytest.raises(KeyboardInterrupt):
        out.write(msgs)
        out._flushed = -1e9  # due: the write goes to the file now
        out.flush()
    assert out.writer._fh.fired
    out.close()
    with open(out.partial, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary.statistics.message_count == 50
    got = [m.fluid_pressure for m in
           (r.ros_msg for r in read_ros2_messages(str(out.partial)))]
    assert got == [1e6 + k for k in range(50)]
