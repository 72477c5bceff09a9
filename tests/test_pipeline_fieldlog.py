"""Field logs (no simulator): a small ROS 2 MCAP writer, dig-marker grouping, logs without markers, bad logs."""
import json

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from perception.contract import (CAPTURE, CHAMBERS, CYLINDERS, DIG_EVENT_DEF, DIG_EVENT_TYPE, DIG_EVENTS,
                                 JOINT_STATES, LINKS, METADATA, REFERENCE, STEREO_FRAME, STEREO_POINTS, TF_STATIC,
                                 WORLD, cylinder_frame, pressure_topic)
from pipeline.cli import main
from pipeline.reading import read_captures
from pipeline.recording import RecordingError

PIT_M3 = 0.8 * 0.6 * 0.2


class FieldLog:
    """What a field rig's ROS 2 recorder writes, built from rosbags types and the mcap writer only."""

    def __init__(self, path, metadata=None):
        self.ts = get_typestore(Stores.ROS2_HUMBLE)
        self.ts.register(get_types_from_msg(DIG_EVENT_DEF, DIG_EVENT_TYPE))
        self.T = self.ts.types
        self.fh = open(path, "wb")
        self.w = Writer(self.fh, compression=CompressionType.NONE)
        self.w.start(profile="ros2", library="field-test")
        if metadata:
            self.w.add_metadata(METADATA, {k: json.dumps(v) for k, v in metadata.items()})
        self.channels = {}

    def header(self, t, frame):
        ns = int(round((1000.0 + t) * 1e9))
        return self.T["std_msgs/msg/Header"](stamp=self.T["builtin_interfaces/msg/Time"](
            sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    def write(self, topic, typ, t, msg):
        if topic not in self.channels:
            text, _ = self.ts.generate_msgdef(typ, ros_version=2)
            self.channels[topic] = self.w.register_channel(topic, "cdr", self.w.register_schema(typ, "ros2msg",
                                                                                                text.encode()))
        ns = int(round((1000.0 + t) * 1e9))
        self.w.add_message(self.channels[topic], ns, bytes(self.ts.serialize_cdr(msg, typ)), ns)

    def extrinsic(self, t, R, p, parent=WORLD):
        T = self.T
        w = np.sqrt(max(1.0 + np.trace(R), 1e-12)) / 2
        q = [(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w)]
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, parent), child_frame_id=STEREO_FRAME,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=w)))
        self.write(TF_STATIC, "tf2_msgs/msg/TFMessage", t, T["tf2_msgs/msg/TFMessage"](transforms=[tf]))

    def cloud(self, t, xyz, frame=STEREO_FRAME):
        T = self.T
        arr = np.ascontiguousarray(xyz, np.float32)
        fields = [T["sensor_msgs/msg/PointField"](name=k, offset=4 * i, datatype=7, count=1)
                  for i, k in enumerate("xyz")]
        self.write(STEREO_POINTS, "sensor_msgs/msg/PointCloud2", t, T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t, frame), height=1, width=len(arr), fields=fields, is_bigendian=False,
            point_step=12, row_step=12 * len(arr), data=arr.view(np.uint8).ravel(), is_dense=True))

    def marker(self, t, index, phase):
        self.write(DIG_EVENTS, DIG_EVENT_TYPE, t, self.T[DIG_EVENT_TYPE](header=self.header(t, WORLD), index=index,
                                                                         phase=phase))

    def pressure(self, t, pa, cylinder=CYLINDERS[0], chamber=CHAMBERS[0]):
        self.write(pressure_topic(cylinder, chamber), "sensor_msgs/msg/FluidPressure", t,
                   self.T["sensor_msgs/msg/FluidPressure"](header=self.header(t, cylinder_frame(cylinder)),
                                                           fluid_pressure=pa, variance=4e8))

    def joint_state(self, t, names, position):
        self.write(JOINT_STATES, "sensor_msgs/msg/JointState", t, self.T["sensor_msgs/msg/JointState"](
            header=self.header(t, LINKS[0]), name=list(names), position=np.asarray(position, np.float64),
            velocity=np.zeros(0), effort=np.zeros(0)))

    def close(self):
        self.w.finish()
        self.fh.close()


def look_at(cam, target):
    """Optical frame (z forward, x right, y down) of a camera at cam looking at target: columns in world."""
    z = np.subtract(target, cam) / np.linalg.norm(np.subtract(target, cam))
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


CAM = np.array([0.0, -3.0, 3.0])
R_CAM = look_at(CAM, [0.0, 0.0, 0.0])
REGION = [[-0.8, -0.7], [0.8, -0.7], [0.8, 0.7], [-0.8, 0.7]]


def ground(rng, pit, n=300_000):
    """World points of a gently waved ground; pit: a 0.8 x 0.6 x 0.2 m box dug at the origin."""
    xy = rng.uniform(-2.5, 2.5, (n, 2))
    z = 0.05 * np.sin(1.3 * xy[:, 0]) * np.cos(0.9 * xy[:, 1]) + rng.normal(0, 0.003, len(xy))
    if pit:
        z -= np.where((np.abs(xy[:, 0]) < 0.4) & (np.abs(xy[:, 1]) < 0.3), 0.2, 0.0)
    return np.column_stack([xy, z])


def write_field_log(path, pits=(False, True), markers=False, metadata=None, seed=9):
    """One cloud per entry of pits (camera frame, extrinsic in /tf_static), optionally with dig markers."""
    rng = np.random.default_rng(seed)
    log = FieldLog(path, metadata)
    log.extrinsic(0.0, R_CAM, CAM)
    for k, pit in enumerate(pits):
        if markers:
            log.marker(1.0 + k - 0.1, max(k - 1, 0), REFERENCE if k == 0 else CAPTURE)
        log.cloud(1.0 + k, (ground(rng, pit) - CAM) @ R_CAM)
    log.close()
    return path


def test_field_log_without_dig_markers(tmp_path):
    """Only the camera extrinsic and clouds; the first cloud is the reference."""
    log = write_field_log(tmp_path / "field.mcap")
    out = tmp_path / "out"
    assert main(["monitor", str(log), "--out", str(out), "--region=-0.8,-0.7;0.8,-0.7;0.8,0.7;-0.8,0.7"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["digs"]) == 1
    assert m["digs"][0]["ground_volume_m3"] == pytest.approx(PIT_M3, rel=0.02)
    # and without a region it says what is missing
    assert main(["monitor", str(log), "--out", str(tmp_path / "o2")]) == 2


def test_dig_markers_group_bursts_and_other_phases_end_them(tmp_path):
    rng = np.random.default_rng(1)
    log = FieldLog(tmp_path / "m.mcap")
    log.extrinsic(0.0, np.eye(3), np.zeros(3))
    pts = lambda n: rng.uniform(-1, 1, (n, 3))
    log.cloud(0.5, pts(5))               # before any marker: ignored
    log.marker(1.0, 0, REFERENCE)
    log.cloud(1.1, pts(10))
    log.cloud(1.2, pts(11))
    log.marker(2.0, 0, "drag")           # another phase: ends the burst, starts none
    log.cloud(2.1, pts(7))
    log.marker(3.0, 0, CAPTURE)
    log.cloud(3.1, pts(12))
    log.marker(4.0, 1, CAPTURE)
    for k in range(3):
        log.cloud(4.1 + 0.1 * k, pts(4))
    log.close()
    caps = read_captures(tmp_path / "m.mcap")
    assert (caps.reference.kind, caps.reference.frames, len(caps.reference.points)) == (REFERENCE, 2, 21)
    assert [(c.kind, c.index, c.frames, len(c.points)) for c in caps.digs] == [(CAPTURE, 0, 1, 12),
                                                                                (CAPTURE, 1, 3, 12)]



def test_a_cloud_stamped_with_its_marker_but_written_before_it_is_not_the_bursts(tmp_path):
    """A camera streaming between bursts (scenario stereo mode 'continuous') can publish a frame on the very
    tick a capture's marker is stamped with, written before the marker: the world before the capture (the
    twin's h904-like side view, 4 digs in place: its loose heap before it slumped, 0.2-0.3 m over the near
    rim in 1515 points, and that dig's seen cells 16 mm over the truth on average). Stamps tie, so the file's
    order says which side of the marker a cloud is on; the burst's own first frame, written after it, stays."""
    rng = np.random.default_rng(2)
    log = FieldLog(tmp_path / "t.mcap")
    log.extrinsic(0.0, np.eye(3), np.zeros(3))
    pts = lambda n: rng.uniform(-1, 1, (n, 3))
    log.marker(1.0, 0, REFERENCE)
    log.cloud(1.0, pts(10))
    log.cloud(1.1, pts(10))
    log.marker(2.0, 0, "drag")           # ends the reference's burst
    log.cloud(3.0, pts(5))               # the stream's frame of the tick the capture is marked on: before it
    log.marker(3.0, 0, CAPTURE)
    log.cloud(3.0, pts(6))               # the burst's first frame
    log.cloud(3.1, pts(7))
    log.cloud(4.0, pts(8))               # stamped with the next marker, written before it: still this burst's
    log.marker(4.0, 1, "approach")
    log.cloud(4.0, pts(9))               # after it: no burst's
    log.close()
    caps = read_captures(tmp_path / "t.mcap")
    assert (caps.reference.frames, len(caps.reference.points)) == (2, 20)
    assert [(c.index, c.frames, len(c.points)) for c in caps.digs] == [(0, 3, 21)]
    assert list(caps.digs[0].frame_n) == [6, 7, 8]

def test_extrinsic_is_applied(tmp_path):
    log = write_field_log(tmp_path / "e.mcap", pits=(False,), seed=3)
    caps = read_captures(log)
    world = ground(np.random.default_rng(3), False)
    assert np.abs(caps.reference.points - world).max() < 1e-5  # float32 in the message


def test_repeated_capture_index_is_an_error(tmp_path):
    log = FieldLog(tmp_path / "r.mcap")
    log.extrinsic(0.0, np.eye(3), np.zeros(3))
    for k, (idx, phase) in enumerate(((0, REFERENCE), (0, CAPTURE), (0, CAPTURE))):
        log.marker(k, idx, phase)
        log.cloud(k + 0.5, np.ones((3, 3)))
    log.close()
    with pytest.raises(RecordingError, match="two captures for dig 0"):
        read_captures(tmp_path / "r.mcap")


@pytest.mark.parametrize("case", ["no_camera", "no_extrinsic", "extrinsic_not_in_world", "cloud_frame"])
def test_bad_field_logs_name_what_is_wrong(tmp_path, capsys, case):
    log = FieldLog(tmp_path / "b.mcap", {"dig_region": REGION})
    if case == "no_camera":
        for k in range(3):
            log.pressure(0.01 * k, 1e6)
    if case == "extrinsic_not_in_world":
        log.extrinsic(0.0, np.eye(3), np.zeros(3), parent="base_link")
    elif case != "no_extrinsic":
        log.extrinsic(0.0, np.eye(3), np.zeros(3))
    if case != "no_camera":
        log.cloud(1.0, np.ones((5, 3)), frame="lidar_wrong" if case == "cloud_frame" else STEREO_FRAME)
    log.close()
    assert main(["monitor", str(tmp_path / "b.mcap"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "b.mcap" in err
    assert {"no_camera": STEREO_POINTS, "no_extrinsic": TF_STATIC, "extrinsic_not_in_world": TF_STATIC,
            "cloud_frame": STEREO_FRAME}[case] in err
    assert not (tmp_path / "o").exists()  # nothing written on bad input
