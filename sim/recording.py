"""MCAP writer with ROS 2 (CDR) message encodings, written unchunked and flushed as it goes.

Unchunked records go to disk one by one, so a killed run leaves a file that a streaming reader reads up
to its last complete message; the summary and footer are added on close.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from perception import contract as C
from perception.contract import DIG_EVENT_DEF, DIG_EVENT_TYPE

T0_NS = 1_700_000_000 * 1_000_000_000  # recordings start at a fixed epoch so runs are byte-identical


def typestore():
    """ROS 2 Humble types plus the twin's DigEvent."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(DIG_EVENT_DEF, DIG_EVENT_TYPE))
    return ts


class RecordingWriter:
    """Append ROS 2 messages to an MCAP file; one channel per topic."""

    def __init__(self, path: str | Path, metadata: dict[str, object]):
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._w = Writer(self._fh, use_chunking=False, compression=CompressionType.NONE)
        self._w.start(profile="ros2", library="excavation-twin")
        self.ts = typestore()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq = 0
        self._w.add_metadata(C.METADATA, {k: json.dumps(v) for k, v in metadata.items()})
        self.T = self.ts.types
        self._fh.flush()

    def stamp(self, t: float):
        ns = T0_NS + int(round(t * 1e9))
        return self.T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(self, t: float, frame: str):
        return self.T["std_msgs/msg/Header"](stamp=self.stamp(t), frame_id=frame)

    def write(self, topic: str, msgtype: str, t: float, msg) -> None:
        """Serialise msg (a rosbags message of msgtype) on topic at sim time t s."""
        if topic not in self._channels:
            if msgtype not in self._schemas:
                text, _ = self.ts.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self._w.register_schema(msgtype, "ros2msg", text.encode())
            cid = self._w.register_channel(topic, "cdr", self._schemas[msgtype])
            self._channels[topic] = (cid, msgtype)
        cid, _ = self._channels[topic]
        ns = T0_NS + int(round(t * 1e9))
        self._w.add_message(cid, ns, bytes(self.ts.serialize_cdr(msg, msgtype)), ns, self._seq)
        self._seq += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._w.finish()
            self._fh.close()

    # --- message helpers --------------------------------------------------------------------------
    def joint_state(self, t: float, names: list[str], position: np.ndarray) -> None:
        m = self.T["sensor_msgs/msg/JointState"](header=self.header(t, "house"), name=list(names),
                                                  position=np.asarray(position, np.float64),
                                                  velocity=np.zeros(0), effort=np.zeros(0))
        self.write(C.JOINT_STATES, "sensor_msgs/msg/JointState", t, m)

    def pressure(self, t: float, topic: str, frame: str, pa: float, variance: float) -> None:
        m = self.T["sensor_msgs/msg/FluidPressure"](header=self.header(t, frame), fluid_pressure=float(pa),
                                                     variance=float(variance))
        self.write(topic, "sensor_msgs/msg/FluidPressure", t, m)

    def tf(self, t: float, transforms: list[tuple[str, str, np.ndarray, np.ndarray]], static: bool = False) -> None:
        """transforms: (parent, child, translation xyz m, quaternion wxyz)."""
        T = self.T
        msgs = [T["geometry_msgs/msg/TransformStamped"](
            header=self.header(t, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]),
                                                           w=float(q[0]))))
                for parent, child, p, q in transforms]
        self.write(C.TF_STATIC if static else C.TF, "tf2_msgs/msg/TFMessage", t,
                   T["tf2_msgs/msg/TFMessage"](transforms=msgs))

    def pointcloud(self, t: float, topic: str, frame: str, xyz: np.ndarray, rgb: np.ndarray | None) -> None:
        """Unorganised PointCloud2: float32 x, y, z (+ rgb packed into a float32, the ROS convention)."""
        T = self.T
        n = len(xyz)
        fields = [T["sensor_msgs/msg/PointField"](name=k, offset=4 * i, datatype=7, count=1)
                  for i, k in enumerate(("x", "y", "z"))]
        cols = [np.asarray(xyz, np.float32)]
        if rgb is not None:
            fields.append(T["sensor_msgs/msg/PointField"](name="rgb", offset=12, datatype=7, count=1))
            c = np.asarray(rgb, np.uint32)
            packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)
            cols.append(packed[:, None])
        arr = np.ascontiguousarray(np.hstack(cols), dtype=np.float32)
        step = 4 * arr.shape[1]
        m = T["sensor_msgs/msg/PointCloud2"](header=self.header(t, frame), height=1, width=n, fields=fields,
                                             is_bigendian=False, point_step=step, row_step=step * n,
                                             data=arr.view(np.uint8).ravel(), is_dense=True)
        self.write(topic, "sensor_msgs/msg/PointCloud2", t, m)

    def image(self, t: float, topic: str, frame: str, img: np.ndarray) -> None:
        T = self.T
        h, w = img.shape[:2]
        m = T["sensor_msgs/msg/Image"](header=self.header(t, frame), height=h, width=w, encoding="rgb8",
                                       is_bigendian=0, step=3 * w, data=np.ascontiguousarray(img, np.uint8).ravel())
        self.write(topic, "sensor_msgs/msg/Image", t, m)

    def camera_info(self, t: float, topic: str, frame: str, K: np.ndarray, w: int, h: int) -> None:
        T = self.T
        P = np.zeros((3, 4))
        P[:, :3] = K
        m = T["sensor_msgs/msg/CameraInfo"](
            header=self.header(t, frame), height=h, width=w, distortion_model="plumb_bob", d=np.zeros(5),
            k=K.ravel().astype(float), r=np.eye(3).ravel(), p=P.ravel(), binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        self.write(topic, "sensor_msgs/msg/CameraInfo", t, m)

    def dig_event(self, t: float, index: int, phase: str) -> None:
        m = self.T[DIG_EVENT_TYPE](header=self.header(t, C.WORLD), index=int(index), phase=phase)
        self.write(C.DIG_EVENTS, DIG_EVENT_TYPE, t, m)

    def write_message(self, m) -> None:
        """Write one of the message records below."""
        if isinstance(m, JointStateMsg):
            self.joint_state(m.t, list(C.JOINT_NAMES), m.position)
        elif isinstance(m, PressureMsg):
            self.pressure(m.t, C.pressure_topic(m.cylinder, m.chamber), C.cylinder_frame(m.cylinder), m.pa,
                          m.variance)
        elif isinstance(m, TfMsg):
            self.tf(m.t, m.transforms, m.static)
        elif isinstance(m, CloudMsg):
            self.pointcloud(m.t, m.topic, m.frame, m.xyz, m.rgb)
        elif isinstance(m, ImageMsg):
            self.image(m.t, m.topic, m.frame, m.img)
        elif isinstance(m, CameraInfoMsg):
            self.camera_info(m.t, m.topic, m.frame, m.K, m.width, m.height)
        elif isinstance(m, DigEventMsg):
            self.dig_event(m.t, m.index, m.phase)
        else:
            raise TypeError(f"not a recording message: {type(m).__name__}")


# --- what sensors and the dig script hand to the recorder (times in s, SI units) -----------------------
@dataclass
class JointStateMsg:
    t: float
    position: np.ndarray   # in contract.JOINT_NAMES order: swing rad, strokes m


@dataclass
class PressureMsg:
    t: float
    cylinder: str
    chamber: str
    pa: float
    variance: float


@dataclass
class TfMsg:
    t: float
    transforms: list       # (parent, child, translation xyz m, quaternion wxyz)
    static: bool = False


@dataclass
class CloudMsg:
    t: float
    topic: str
    frame: str
    xyz: np.ndarray
    rgb: np.ndarray | None


@dataclass
class ImageMsg:
    t: float
    topic: str
    frame: str
    img: np.ndarray


@dataclass
class CameraInfoMsg:
    t: float
    topic: str
    frame: str
    K: np.ndarray
    width: int
    height: int


@dataclass
class DigEventMsg:
    t: float
    index: int
    phase: str


@dataclass
class CameraPoseNote:
    """Truth only, never recorded: a camera's true pose at a capture."""
    kind: str
    index: int
    t: float
    rotation: list
    position: list
