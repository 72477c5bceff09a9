"""Field logs from real rigs (pipeline.logs): the twin's recording rewritten to a rig's topic and frame names in a
ROS 2 bag (sqlite3 or MCAP storage) gives the same metrics through a topic map, through run_pipeline and through
`extwin monitor`; absent topics; joint angles instead of strokes."""
import json

import numpy as np
import pytest
import yaml
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.writer import StoragePlugin
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from perception.contract import (CHAMBERS, CYLINDERS, DIG_EVENT_DEF, DIG_EVENT_TYPE, DIG_EVENTS, JOINT_NAMES,
                                 JOINT_STATES, LIDAR_POINTS, STEREO_FRAME, STEREO_POINTS, pressure_topic)
from perception.kinematics import Linkage
from perception.machine import Machine
from pipeline.cli import main
from pipeline.logs import TopicMap, use_map
from pipeline.metrics import metrics_dict
from pipeline.monitor import run_pipeline
from pipeline.recording import (RecordingError, check_recording, iter_messages, load_proprio, read_metadata)
from pipeline.state import MonitorConfig

ZED_FRAME = "zed_left_camera_frame_optical"
RIG = {STEREO_POINTS: "/zed/zed_node/point_cloud/cloud_registered", JOINT_STATES: "/rig/joint_states",
       LIDAR_POINTS: "/velodyne_points", DIG_EVENTS: "/rig/dig",
       **{pressure_topic(c, s): f"/rig/hydraulics/{c}_{s}" for c in CYLINDERS for s in CHAMBERS}}
ANGLE_NAMES = {"swing": "slew_joint", "boom": "boom_joint", "arm": "stick_joint", "bucket": "bucket_joint"}


def _rename_frames(msg, old, new):
    h = getattr(msg, "header", None)
    if h is not None and h.frame_id == old:
        h.frame_id = new
    for tf in getattr(msg, "transforms", ()) or ():
        if tf.child_frame_id == old:
            tf.child_frame_id = new


def rewrite(src, dst, topics, frame=None, joints=None, storage=StoragePlugin.SQLITE3):
    """The MCAP src as a ROS 2 bag at dst (sqlite3 or MCAP storage), topics renamed, a frame renamed, joint states
    rewritten."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(DIG_EVENT_DEF, DIG_EVENT_TYPE))
    first = check_recording(src).first_ns
    conns = {}
    with Writer(dst, version=9, storage_plugin=storage) as w:
        w.set_custom_data("extwin", json.dumps(read_metadata(src)))
        for m in iter_messages(src):
            msg = m.msg
            if frame:
                _rename_frames(msg, *frame)
            if joints and m.topic == JOINT_STATES:
                msg = joints(msg)
            topic = topics.get(m.topic, m.topic)
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=ts)
            w.write(conns[topic], first + int(round(m.t * 1e9)), bytes(ts.serialize_cdr(msg, msg.__msgtype__)))
    return dst


def write_map(path, topics, frames=None, joints=None):
    keys = {STEREO_POINTS: "stereo_points", JOINT_STATES: "joint_states", LIDAR_POINTS: "lidar_points",
            DIG_EVENTS: "dig_events"}
    doc = {"topics": {keys[k]: v for k, v in topics.items() if k in keys}}
    doc["topics"]["pressures"] = {f"{c}/{s}": topics[pressure_topic(c, s)] for c in CYLINDERS for s in CHAMBERS}
    if frames:
        doc["frames"] = frames
    if joints:
        doc["joints"] = joints
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.fixture(scope="module")
def rig_bag(short_run, tmp_path_factory):
    d = tmp_path_factory.mktemp("rig")
    bag = rewrite(short_run["dir"] / "recording.mcap", d / "rig_bag", RIG, (STEREO_FRAME, ZED_FRAME))
    return bag, write_map(d / "map.yaml", RIG, {ZED_FRAME: STEREO_FRAME}), d


@pytest.fixture(scope="module")
def rig_mcap_bag(short_run, rig_bag):
    """The same rewrite into a ROS 2 bag directory with MCAP storage (what `ros2 bag record` writes since Iron)."""
    _, tmap, d = rig_bag
    bag = rewrite(short_run["dir"] / "recording.mcap", d / "rig_mcap_bag", RIG, (STEREO_FRAME, ZED_FRAME),
                  storage=StoragePlugin.MCAP)
    return bag, tmap, d


@pytest.fixture(scope="module")
def ref_metrics(short_run):
    """The metrics of monitoring the twin's own recording, which every rewrite is compared with."""
    return metrics_dict(run_pipeline(short_run["dir"] / "recording.mcap", cfg=MonitorConfig(view=False)))


def strip(m):
    """Every metric but the timings and the container's own bookkeeping."""
    return json.dumps({k: v for k, v in m.items() if k not in ("timing_s", "recording")}, sort_keys=True,
                      default=str)


def assert_same_metrics(got, ref):
    assert len(ref["digs"]) == 2 and len(got["digs"]) == 2
    for a, b in zip(ref["digs"], got["digs"]):
        assert a["ground_volume_m3"] is not None and a["bucket_volume_m3"] is not None
        assert b["ground_volume_m3"] == pytest.approx(a["ground_volume_m3"], rel=1e-9, abs=1e-12)
        assert b["bucket_volume_m3"] == a["bucket_volume_m3"]
    assert got["occlusion"] == ref["occlusion"]
    assert got["scenario"] == ref["scenario"]
    assert strip(got) == strip(ref)


def test_sqlite_bag_through_a_map_gives_the_same_metrics(rig_bag, ref_metrics):
    bag, tmap, _ = rig_bag
    assert (bag / "metadata.yaml").is_file() and list(bag.glob("*.db3"))
    got = metrics_dict(run_pipeline(bag, cfg=MonitorConfig(view=False, topics=tmap)))
    assert_same_metrics(got, ref_metrics)


def test_mcap_storage_bag_through_a_map_gives_the_same_metrics(rig_mcap_bag, ref_metrics):
    bag, tmap, _ = rig_mcap_bag
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["storage_identifier"] == "mcap" and list(bag.glob("*.mcap")) and not list(bag.glob("*.db3"))
    assert RIG[STEREO_POINTS] in {t["topic_metadata"]["name"] for t in meta["topics_with_message_count"]}
    got = metrics_dict(run_pipeline(bag, cfg=MonitorConfig(view=False, topics=tmap)))
    assert_same_metrics(got, ref_metrics)
    # the twin's metadata record travels in metadata.yaml's custom_data, as in the sqlite3 bag
    assert read_metadata(bag) == read_metadata(bag.parent / "rig_bag")
    assert read_metadata(bag).get("dig_region")


def test_extwin_monitor_of_a_bag_through_a_map(rig_mcap_bag, ref_metrics, tmp_path, capsys):
    """End to end through the CLI entry point: exit 0, metrics.json with the original recording's digs."""
    bag, tmap, _ = rig_mcap_bag
    out = tmp_path / "out"
    assert main(["monitor", str(bag), "--topics", str(tmap), "--out", str(out), "--no-view"]) == 0
    io = capsys.readouterr()
    assert str(out / "metrics.json") in io.out and io.err.strip() == ""
    got = json.loads((out / "metrics.json").read_text())
    assert [d["index"] for d in got["digs"]] == [d["index"] for d in ref_metrics["digs"]] and len(got["digs"]) == 2
    for a, b in zip(ref_metrics["digs"], got["digs"]):
        assert b["ground_volume_m3"] == pytest.approx(a["ground_volume_m3"], rel=1e-9, abs=1e-12)
        assert b["bucket_volume_m3"] == pytest.approx(a["bucket_volume_m3"], rel=1e-9, abs=1e-12)
    assert (out / "report.md").is_file() and not (out / "view.rrd").exists()


def test_frames_and_topics_renamed_to_the_contract(rig_bag):
    bag, tmap, _ = rig_bag
    with use_map(bag, tmap):
        seen = {m.topic: m.msg for m in iter_messages(bag, {STEREO_POINTS, "/tf_static"})}
    assert set(seen) == {STEREO_POINTS, "/tf_static"}
    assert seen[STEREO_POINTS].header.frame_id == STEREO_FRAME
    assert STEREO_FRAME in {tf.child_frame_id for tf in seen["/tf_static"].transforms}
    assert ZED_FRAME not in {tf.child_frame_id for tf in seen["/tf_static"].transforms}


@pytest.mark.parametrize("container", ["sqlite3 bag", "mcap bag", "mcap file"])
def test_map_naming_an_absent_topic_is_one_line_exit_2(container, short_run, request, tmp_path, capsys):
    """Through the CLI: exit 2, one line naming the map, the absent topic and the topics the log does have."""
    if container == "mcap file":  # the twin's own recording, read through a map of its contract names
        log, topics = short_run["dir"] / "recording.mcap", {k: k for k in RIG}
    else:
        log, _, _ = request.getfixturevalue("rig_bag" if container == "sqlite3 bag" else "rig_mcap_bag")
        topics = RIG
    bad = write_map(tmp_path / "bad.yaml", {**topics, LIDAR_POINTS: "/ouster/points"})
    out = tmp_path / "out_bad"
    assert main(["monitor", str(log), "--topics", str(bad), "--out", str(out), "--no-view"]) == 2
    io = capsys.readouterr()
    lines = io.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), io.err
    err = lines[0]
    assert "Traceback" not in io.err + io.out
    assert str(bad) in err and "topics.lidar_points = /ouster/points" in err and str(log) in err
    # the topics the log does have, its LiDAR among them
    assert "the log has: " in err and topics[LIDAR_POINTS] in err and topics[STEREO_POINTS] in err
    assert not out.exists()


def test_bag_without_a_map_lists_the_log_topics(rig_bag):
    bag, _, _ = rig_bag
    with pytest.raises(RecordingError) as e:
        check_recording(bag)
    text = str(e.value)
    assert "\n" not in text and STEREO_POINTS in text and JOINT_STATES in text and RIG[JOINT_STATES] in text


def test_bad_map_field_is_one_line(tmp_path):
    bad = tmp_path / "bad_pressures.yaml"
    bad.write_text(yaml.safe_dump({"topics": {"stereo_points": "/a", "joint_states": "/b", "pressures": {}}}))
    with pytest.raises(RecordingError, match=r"bad_pressures.yaml: topics.pressures: expected the six keys"):
        TopicMap.load(bad)


def test_joint_angles_map_reproduces_the_strokes(short_run, rig_bag):
    src = short_run["dir"] / "recording.mcap"
    _, _, d = rig_bag
    raw = read_metadata(src).get("machine")
    link = Linkage.from_machine(Machine.from_dict(raw) if isinstance(raw, dict) else Machine.load())

    def to_angles(msg):
        q = np.asarray(msg.position, float)[[list(msg.name).index(n) for n in JOINT_NAMES]]
        ang = link.joint_angles(q[None, 1:])[0]
        # the log's own order and names, not the contract's
        msg.name = [ANGLE_NAMES["bucket"], ANGLE_NAMES["swing"], ANGLE_NAMES["arm"], ANGLE_NAMES["boom"]]
        msg.position = np.array([ang[2], q[0], ang[1], ang[0]])
        return msg

    bag = rewrite(src, d / "angles_bag", RIG, joints=to_angles)
    tmap = write_map(d / "angles.yaml", RIG, joints={"kind": "angles", **ANGLE_NAMES})
    ref = load_proprio(src)
    with use_map(bag, tmap):
        got = load_proprio(bag)
        msgs = [m for m in iter_messages(bag, {JOINT_STATES})]
    assert list(msgs[0].msg.name) == list(JOINT_NAMES)
    np.testing.assert_allclose(got.t, ref.t, atol=1e-12)
    np.testing.assert_allclose(got.swing, ref.swing, atol=1e-12)
    np.testing.assert_allclose(got.strokes, ref.strokes, atol=1e-9)
    assert np.ptp(ref.strokes, axis=0).min() > 1e-3  # the strokes move: the comparison is not of constants


def test_ros1_bag_reads_as_ros2_types(tmp_path):
    from rosbags.rosbag1 import Writer as Writer1
    ts1 = get_typestore(Stores.ROS1_NOETIC)
    T = ts1.types
    path = tmp_path / "rig.bag"
    with Writer1(path) as w:
        c = w.add_connection("/rig/joint_states", "sensor_msgs/msg/JointState", typestore=ts1)
        for k in range(3):
            msg = T["sensor_msgs/msg/JointState"](
                header=T["std_msgs/msg/Header"](seq=k, stamp=T["builtin_interfaces/msg/Time"](sec=100 + k, nanosec=0),
                                               frame_id="rig_base"),
                name=["bucket_stroke", "swing", "arm_stroke", "boom_stroke"],
                position=np.array([0.1 * k, 0.2, 0.3, 0.4]), velocity=np.zeros(0), effort=np.zeros(0))
            w.write(c, (100 + k) * 10**9, bytes(ts1.serialize_ros1(msg, "sensor_msgs/msg/JointState")))
    tmap = tmp_path / "map.yaml"
    tmap.write_text(yaml.safe_dump({"topics": {
        "stereo_points": "/rig/joint_states_unused", "joint_states": "/rig/joint_states", "lidar_points": "/l",
        "pressures": {f"{c}/{s}": f"/p/{c}/{s}" for c in CYLINDERS for s in CHAMBERS}},
        "frames": {"rig_base": "base"}}))
    with pytest.raises(RecordingError, match="the log has: /rig/joint_states$"):
        check_recording(path)  # no map: the contract's topics are not there
    with use_map(path, tmap), pytest.raises(RecordingError, match="topics.stereo_points = /rig/joint_states_unused"):
        check_recording(path)
    strokes_map = TopicMap(str(tmap), {JOINT_STATES: "/rig/joint_states"}, {JOINT_STATES: "joint_states"},
                           {"rig_base": "base"})
    with use_map(path, strokes_map):
        st = check_recording(path)
        msgs = list(iter_messages(path, {JOINT_STATES}))
    assert st.messages == 3 and st.readable_until_s == pytest.approx(2.0)
    assert [m.t for m in msgs] == pytest.approx([0.0, 1.0, 2.0])
    assert msgs[2].msg.__msgtype__ == "sensor_msgs/msg/JointState" and not hasattr(msgs[2].msg.header, "seq")
    assert msgs[2].msg.header.frame_id == "base"
    # contract joint names already: left in the log's order (JointStateRows orders them by name)
    assert list(msgs[2].msg.name) == ["bucket_stroke", "swing", "arm_stroke", "boom_stroke"]
    np.testing.assert_allclose(msgs[2].msg.position, [0.2, 0.2, 0.3, 0.4])


def test_example_map_loads():
    from pathlib import Path
    m = TopicMap.load(Path(__file__).parents[1] / "experiments" / "topic_maps" / "zed_rig.yaml")
    assert m.joint_kind == "angles" and m.frames[ZED_FRAME] == STEREO_FRAME
    assert m.log_topic(STEREO_POINTS) == "/zed/zed_node/point_cloud/cloud_registered"
    assert sum(t.startswith("/hydraulics/") for t in m.topics) == 6


@pytest.mark.parametrize("container", ["sqlite3 bag", "mcap file"])
def test_map_naming_a_topic_of_another_type_is_one_line_exit_2(container, short_run, request, tmp_path, capsys):
    """The LiDAR mapped onto the camera_info topic, the pressures onto the dig events: was an AttributeError
    traceback deep in a stage; now one line naming the map field, the topic, its type and the one expected."""
    if container == "mcap file":
        log, topics = short_run["dir"] / "recording.mcap", {k: k for k in RIG}
    else:
        log, _, _ = request.getfixturevalue("rig_bag")
        topics = RIG
    from perception.contract import STEREO_INFO
    info = STEREO_INFO   # (the rig's renaming leaves it under its contract name)
    bad = write_map(tmp_path / "bad.yaml", {**topics, LIDAR_POINTS: info})
    out = tmp_path / "out_bad"
    assert main(["monitor", str(log), "--topics", str(bad), "--out", str(out), "--no-view"]) == 2
    io = capsys.readouterr()
    lines = io.err.splitlines()
    assert len(lines) == 1 and "Traceback" not in io.err + io.out, io.err
    assert f"topics.lidar_points = {info}" in lines[0] and "CameraInfo" in lines[0] and "PointCloud2" in lines[0]
    assert not out.exists()


def test_a_map_without_lidar_and_pressures_is_accepted(tmp_path):
    from pipeline.logs import TopicMap
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump({"topics": {"stereo_points": "/zed/points", "joint_states": "/rig/joints"}}))
    m = TopicMap.load(p)
    assert m.topics == {STEREO_POINTS: "/zed/points", JOINT_STATES: "/rig/joints"}
    p.write_text(yaml.safe_dump({"topics": {"stereo_points": "/zed/points"}}))
    with pytest.raises(RecordingError, match="topics.joint_states: missing"):
        TopicMap.load(p)
