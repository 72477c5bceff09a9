"""MCAP writer with ROS 2 (CDR) message encodings, written unchunked and flushed as it goes.

Unchunked records go to disk one by one, so a killed run leaves a file that a streaming reader reads up
to its last complete message; the summary and footer are added on close.

The bytes are those of mcap's Writer (use_chunking=False, no compression: the same records and summary)
with each message the CDR of rosbags' serialize_cdr. But the file's records are packed here, and so are
the messages that are many (joint states, pressures, /tf: one struct per topic, its layout fixed on first
use) or large (point clouds, images: the arrays' bytes as they are), instead of going through message
objects; the records of a poll wait in memory and reach the file whole at flush().
"""
from __future__ import annotations

import json
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import Channel, DataEnd, Footer, Header, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset
from mcap.writer import MCAP0_MAGIC
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from perception import contract as C
from perception.contract import DIG_EVENT_DEF, DIG_EVENT_TYPE

T0_NS = 1_700_000_000 * 1_000_000_000  # recordings start at a fixed epoch so runs are byte-identical
_ENC = b"\x00\x01\x00\x00"              # CDR encapsulation header: plain CDR, little-endian
_RECORD = "<BQHIQQ"                      # MCAP message record: opcode, length, channel, sequence, log/publish ns
_RECORD_HEAD = struct.Struct(_RECORD)
_RECORD_FIELDS = 22                      # record length before the message data
_NS = 1_000_000_000
# the Velodyne driver's XYZIRT point (packed, 22 bytes) and its PointField datatypes (FLOAT32 7, UINT16 4)
LIDAR_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "time"],
                        "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                        "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22})
LIDAR_FIELDS = (("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("ring", 4), ("time", 7))


def typestore():
    """ROS 2 Humble types plus the twin's DigEvent."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(DIG_EVENT_DEF, DIG_EVENT_TYPE))
    return ts


def stamp_ns(t: float) -> int:
    """Recording time of sim time t s, ns since the epoch."""
    return T0_NS + int(round(t * 1e9))


class Cdr:
    """Little-endian CDR as rosbags serialises it: primitives aligned to their size from the start of the
    payload (after the 4-byte encapsulation header), strings NUL-terminated after a uint32 length,
    sequences a uint32 count and then the elements (aligned only if there are any), no trailing padding.

    Either bytes (put, string, ...) or a struct format (fmt: the layout of values given later) grow."""

    __slots__ = ("parts", "n")

    def __init__(self, n: int = 0):
        self.parts: list = []
        self.n = n  # payload bytes so far

    def pad(self, a: int) -> None:
        p = -self.n % a
        if p:
            self.parts.append(bytes(p))
            self.n += p

    def put(self, fmt: str, *values, align: int) -> None:
        self.pad(align)
        b = struct.pack("<" + fmt, *values)
        self.parts.append(b)
        self.n += len(b)

    def raw(self, b) -> None:
        """A buffer as it is: the elements of a uint8 sequence."""
        self.parts.append(b)
        self.n += memoryview(b).nbytes

    def u32(self, v: int) -> None:
        self.put("I", v, align=4)

    def string(self, s: str) -> None:
        b = s.encode()
        self.u32(len(b) + 1)
        self.raw(b + b"\0")

    def header(self, ns: int, frame: str) -> None:
        self.put("iI", ns // _NS, ns % _NS, align=4)
        self.string(frame)

    def uint8s(self, b) -> None:
        self.u32(memoryview(b).nbytes)
        self.raw(b)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


class _Layout:
    """A struct format of CDR fields whose values are given at pack time, with constant bytes between."""

    def __init__(self):
        self.fmt = ""
        self.n = 0

    def pad(self, a: int) -> None:
        p = -self.n % a
        if p:
            self.fmt += f"{p}x"
            self.n += p

    def values(self, code: str, count: int, size: int) -> None:
        self.pad(size)
        self.fmt += f"{count}{code}" if count != 1 else code
        self.n += count * size

    def const(self, cdr_bytes: bytes) -> None:
        """A blob of constant bytes (built by Cdr at this offset) to be passed as one 's' value."""
        self.fmt += f"{len(cdr_bytes)}s"
        self.n += len(cdr_bytes)

    def cdr(self) -> Cdr:
        """A Cdr builder at the current offset (for the next constant blob)."""
        return Cdr(self.n)


class _Mcap:
    """The records of an unchunked, uncompressed MCAP file, laid out as mcap.writer.Writer lays them out
    (all indexes, schemas and channels repeated in the summary, statistics, summary offsets, summary CRC,
    no data CRC). Records wait in `pending` until drain() hands them to the file, whole."""

    def __init__(self, fh, profile: str, library: str):
        self.fh = fh
        self.pending: list = []
        self.pos = 0            # bytes in the file and pending
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.metadata_index: list[MetadataIndex] = []
        self.counts: dict[int, int] = {}
        self.n_messages = 0
        self.t_start = self.t_end = 0
        self.data_crc = 0
        self._raw(MCAP0_MAGIC)
        self._record(Header(profile, library))

    def _raw(self, b) -> None:
        self.pending.append(b)
        self.pos += len(b)

    def _record(self, rec) -> int:
        rb = RecordBuilder()
        rec.write(rb)
        b = rb.end()
        self._raw(b)
        return len(b)

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        s = Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data)
        self.schemas.append(s)
        self._record(s)
        return s.id

    def channel(self, topic: str, encoding: str, schema_id: int) -> int:
        c = Channel(id=len(self.channels) + 1, topic=topic, message_encoding=encoding, schema_id=schema_id,
                    metadata={})
        self.channels.append(c)
        self._record(c)
        return c.id

    def metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self.pos
        n = self._record(Metadata(name=name, metadata=data))
        self.metadata_index.append(MetadataIndex(offset=offset, length=n, name=name))

    def message(self, record: list, size: int, cid: int, ns: int) -> None:
        """Append one message record (its parts, size bytes in all) of channel cid at log time ns."""
        self.pending.extend(record)
        self.pos += size
        if self.n_messages == 0 or ns < self.t_start:
            self.t_start = ns
        if ns > self.t_end:
            self.t_end = ns
        self.counts[cid] = self.counts.get(cid, 0) + 1
        self.n_messages += 1

    def drain(self) -> None:
        if self.pending:
            data = b"".join(self.pending)
            self.data_crc = zlib.crc32(data, self.data_crc)
            self.fh.write(data)
            self.pending = []

    def finish(self) -> None:
        self.drain()  # the data section's CRC covers every byte before DataEnd: readers can check it
        self._record(DataEnd(self.data_crc))
        self.drain()
        start = self.pos
        sb = RecordBuilder()
        offsets = []

        def group(opcode, records):
            g0 = sb.count
            for r in records:
                r.write(sb)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start + g0, group_length=sb.count - g0))

        group(Opcode.SCHEMA, self.schemas)
        group(Opcode.CHANNEL, self.channels)
        group(Opcode.STATISTICS, [Statistics(
            attachment_count=0, channel_count=len(self.channels), channel_message_counts=self.counts,
            chunk_count=0, message_count=self.n_messages, metadata_count=len(self.metadata_index),
            message_start_time=self.t_start, message_end_time=self.t_end, schema_count=len(self.schemas))])
        group(Opcode.CHUNK_INDEX, [])
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self.metadata_index)
        offset_start = start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        summary_start = start if summary else 0
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start),
                         zlib.crc32(summary))
        self._raw(summary)
        self._record(Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc))
        self._raw(MCAP0_MAGIC)
        self.drain()


class RecordingWriter:
    """Append ROS 2 messages to an MCAP file; one channel per topic."""

    def __init__(self, path: str | Path, metadata: dict[str, object]):
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._m = _Mcap(self._fh, "ros2", "excavation-twin")
        self.ts = typestore()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._seq = 0
        self._layouts: dict = {}  # (channel, struct, record length, constant blobs) of fixed-layout messages
        self._last_t, self._last_stamp = None, None
        self._m.metadata(C.METADATA, {k: json.dumps(v) for k, v in metadata.items()})
        self.T = self.ts.types
        self.flush()

    def stamp(self, t: float):
        ns = stamp_ns(t)
        return self.T["builtin_interfaces/msg/Time"](sec=ns // _NS, nanosec=ns % _NS)

    def header(self, t: float, frame: str):
        return self.T["std_msgs/msg/Header"](stamp=self.stamp(t), frame_id=frame)

    def _channel(self, topic: str, msgtype: str) -> int:
        """Channel id of topic, registered (and its schema) on first use."""
        ch = self._channels.get(topic)
        if ch is None:
            if msgtype not in self._schemas:
                text, _ = self.ts.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self._m.schema(msgtype, "ros2msg", text.encode())
            ch = self._channels[topic] = (self._m.channel(topic, "cdr", self._schemas[msgtype]), msgtype)
        return ch[0]

    def _data(self, topic: str, msgtype: str, ns: int, parts: list, size: int) -> None:
        """One message of CDR data (parts, size bytes in all, encapsulation header included)."""
        cid = self._channel(topic, msgtype)
        head = _RECORD_HEAD.pack(Opcode.MESSAGE, _RECORD_FIELDS + size, cid, self._seq, ns, ns)
        self._m.message([head, *parts], 9 + _RECORD_FIELDS + size, cid, ns)
        self._seq += 1

    def write(self, topic: str, msgtype: str, t: float, msg) -> None:
        """Serialise msg (a rosbags message of msgtype) on topic at sim time t s."""
        data = bytes(self.ts.serialize_cdr(msg, msgtype))
        self._data(topic, msgtype, stamp_ns(t), [data], len(data))

    def _write_cdr(self, topic: str, msgtype: str, ns: int, cdr: Cdr) -> None:
        self._data(topic, msgtype, ns, [_ENC, *cdr.parts], 4 + cdr.n)

    def _layout(self, key, build):
        """(channel id, struct, record length, constant blobs) of a fixed-layout message, built on first use:
        build() -> (topic, msgtype, _Layout, constant blobs)."""
        f = self._layouts.get(key)
        if f is None:
            topic, msgtype, lay, consts = build()
            s = struct.Struct(_RECORD + "4s" + lay.fmt)
            f = self._layouts[key] = (self._channel(topic, msgtype), s, s.size - 9, consts)
        return f

    def _put(self, f, ns: int, values) -> None:
        """One fixed-layout message at ns: values fill its struct after the record fields and the header."""
        cid, s, n, _ = f
        self._m.message([s.pack(Opcode.MESSAGE, n, cid, self._seq, ns, ns, _ENC, *values)], n + 9, cid, ns)
        self._seq += 1

    def _stamp(self, t: float) -> tuple[int, int, int]:
        """(ns, sec, nanosec) of sim time t s; the messages of one tick share it."""
        if t != self._last_t:
            ns = stamp_ns(t)
            self._last_t, self._last_stamp = t, (ns, ns // _NS, ns % _NS)
        return self._last_stamp

    def flush(self) -> None:
        """Hand every complete record so far to the file and flush it."""
        self._m.drain()
        self._fh.flush()

    def close(self) -> None:
        if not self._fh.closed:
            self._m.finish()
            self._fh.close()

    # --- message helpers --------------------------------------------------------------------------
    def joint_state(self, t: float, names: list[str], position: np.ndarray) -> None:
        pos = np.asarray(position, np.float64).ravel().tolist()
        names = tuple(names)

        def build():
            lay = _Layout()
            lay.values("i", 1, 4)
            lay.values("I", 1, 4)
            c = lay.cdr()
            c.string(C.LINKS[0])
            c.u32(len(names))
            for k in names:
                c.string(k)
            c.u32(len(pos))
            if pos:
                c.pad(8)
            mid = c.bytes()
            lay.const(mid)
            lay.values("d", len(pos), 8)
            c = lay.cdr()
            c.u32(0)  # velocity, effort: empty
            c.u32(0)
            tail = c.bytes()
            lay.const(tail)
            return C.JOINT_STATES, "sensor_msgs/msg/JointState", lay, (mid, tail)

        f = self._layout((C.JOINT_STATES, names, len(pos)), build)
        ns, sec, nsec = self._stamp(t)
        mid, tail = f[3]
        self._put(f, ns, (sec, nsec, mid, *pos, tail))

    def pressure(self, t: float, topic: str, frame: str, pa: float, variance: float) -> None:
        f = self._layouts.get((topic, frame))
        if f is None:
            def build():
                lay = _Layout()
                lay.values("i", 1, 4)
                lay.values("I", 1, 4)
                c = lay.cdr()
                c.string(frame)
                blob = c.bytes()
                lay.const(blob)
                lay.values("d", 2, 8)
                return topic, "sensor_msgs/msg/FluidPressure", lay, blob
            f = self._layout((topic, frame), build)
        ns, sec, nsec = self._stamp(t)
        self._put(f, ns, (sec, nsec, f[3], float(pa), float(variance)))

    def tf(self, t: float, transforms: list[tuple[str, str, np.ndarray, np.ndarray]], static: bool = False) -> None:
        """transforms: (parent, child, translation xyz m, quaternion wxyz)."""
        frames = tuple((parent, child) for parent, child, _, _ in transforms)
        topic = C.TF_STATIC if static else C.TF

        def build():
            lay = _Layout()
            lay.values("I", 1, 4)
            blobs = []
            for parent, child in frames:
                lay.values("i", 1, 4)
                lay.values("I", 1, 4)
                c = lay.cdr()
                c.string(parent)
                c.string(child)
                blobs.append(c.bytes())
                lay.const(blobs[-1])
                lay.values("d", 7, 8)
            return topic, "tf2_msgs/msg/TFMessage", lay, blobs

        f = self._layout((topic, frames), build)
        ns, sec, nsec = self._stamp(t)
        values = [len(frames)]
        for blob, (_, _, p, q) in zip(f[3], transforms):
            values += (sec, nsec, blob, float(p[0]), float(p[1]), float(p[2]),
                       float(q[1]), float(q[2]), float(q[3]), float(q[0]))
        self._put(f, ns, values)

    def pointcloud(self, t: float, topic: str, frame: str, xyz: np.ndarray, rgb: np.ndarray | None) -> None:
        """Unorganised PointCloud2: float32 x, y, z (+ rgb packed into a float32, the ROS convention)."""
        n = len(xyz)
        names = ("x", "y", "z") if rgb is None else ("x", "y", "z", "rgb")
        arr = np.empty((n, len(names)), np.float32)
        arr[:, :3] = np.asarray(xyz, np.float32)
        if rgb is not None:
            # the uint32 0x00RRGGBB in little-endian bytes: b, g, r, 0
            c = np.asarray(rgb, np.uint32)
            arr[:, 3].view(np.uint32)[:] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        step = 4 * len(names)
        ns = stamp_ns(t)
        c = Cdr()
        c.header(ns, frame)
        c.put("II", 1, n, align=4)  # height, width
        c.u32(len(names))
        for i, k in enumerate(names):
            c.string(k)
            c.put("I", 4 * i, align=4)
            c.put("B", 7, align=1)  # FLOAT32
            c.put("I", 1, align=4)
        c.put("B", 0, align=1)  # is_bigendian
        c.put("II", step, step * n, align=4)
        c.uint8s(arr.reshape(-1).view(np.uint8))  # (a cast of an empty view would fail: a cloud may be empty)
        c.put("B", 1, align=1)  # is_dense
        self._write_cdr(topic, "sensor_msgs/msg/PointCloud2", ns, c)

    def lidar_cloud(self, t: float, topic: str, frame: str, xyz: np.ndarray, intensity: np.ndarray,
                    ring: np.ndarray, time: np.ndarray) -> None:
        """Unorganised PointCloud2 in the Velodyne driver's XYZIRT layout (22 bytes a point): float32 x, y, z (m),
        float32 intensity (0-255), uint16 ring, float32 time (s from the scan's start)."""
        n = len(xyz)
        arr = np.empty(n, LIDAR_DTYPE)
        xyz = np.asarray(xyz, np.float32).reshape(n, 3)
        arr["x"], arr["y"], arr["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        arr["intensity"], arr["ring"], arr["time"] = intensity, ring, time
        ns = stamp_ns(t)
        c = Cdr()
        c.header(ns, frame)
        c.put("II", 1, n, align=4)  # height, width
        c.u32(len(LIDAR_FIELDS))
        for name, datatype in LIDAR_FIELDS:
            c.string(name)
            c.put("I", LIDAR_DTYPE.fields[name][1], align=4)
            c.put("B", datatype, align=1)
            c.put("I", 1, align=4)
        c.put("B", 0, align=1)  # is_bigendian
        c.put("II", LIDAR_DTYPE.itemsize, LIDAR_DTYPE.itemsize * n, align=4)
        c.uint8s(arr.view(np.uint8) if n else b"")
        c.put("B", 1, align=1)  # is_dense
        self._write_cdr(topic, "sensor_msgs/msg/PointCloud2", ns, c)

    def image(self, t: float, topic: str, frame: str, img: np.ndarray) -> None:
        h, w = img.shape[:2]
        ns = stamp_ns(t)
        c = Cdr()
        c.header(ns, frame)
        c.put("II", h, w, align=4)
        c.string("rgb8")
        c.put("B", 0, align=1)  # is_bigendian
        c.put("I", 3 * w, align=4)
        c.uint8s(memoryview(np.ascontiguousarray(img, np.uint8)).cast("B"))
        self._write_cdr(topic, "sensor_msgs/msg/Image", ns, c)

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
        w = _WRITE.get(type(m))
        if w is None:
            w = next((f for cls, f in _WRITE.items() if isinstance(m, cls)), None)
            if w is None:
                raise TypeError(f"not a recording message: {type(m).__name__}")
        w(self, m)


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
class LidarCloudMsg:
    t: float
    topic: str
    frame: str
    xyz: np.ndarray        # (N,3) float32, m, in frame
    intensity: np.ndarray  # (N,) 0-255
    ring: np.ndarray       # (N,) laser index by elevation, 0 = lowest
    time: np.ndarray       # (N,) s from the scan's start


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
    """Truth only, never recorded: a camera's true pose at a capture, and how many of its pixels' rays met the
    machine or the bucket (None: not rendered at the trigger)."""
    kind: str
    index: int
    t: float
    rotation: list
    position: list
    machine_pixels: int | None = None


@dataclass
class BucketShowNote:
    """Truth only, never recorded: the bucket's true pose (bucket -> world) and loose load as a bucket-camera
    frame saw them."""
    index: int
    t: float
    rotation: list
    position: list
    loose_volume_m3: float


TRUTH_NOTES = (CameraPoseNote, BucketShowNote)  # what the recorder routes to truth.json, never to the log


_PRESSURE_TOPIC: dict[tuple[str, str], tuple[str, str]] = {}


def _write_pressure(w: RecordingWriter, m: PressureMsg) -> None:
    key = (m.cylinder, m.chamber)
    tf = _PRESSURE_TOPIC.get(key)
    if tf is None:
        tf = _PRESSURE_TOPIC[key] = (C.pressure_topic(m.cylinder, m.chamber), C.cylinder_frame(m.cylinder))
    w.pressure(m.t, tf[0], tf[1], m.pa, m.variance)


_WRITE = {
    JointStateMsg: lambda w, m: w.joint_state(m.t, C.JOINT_NAMES, m.position),
    PressureMsg: _write_pressure,
    TfMsg: lambda w, m: w.tf(m.t, m.transforms, m.static),
    CloudMsg: lambda w, m: w.pointcloud(m.t, m.topic, m.frame, m.xyz, m.rgb),
    LidarCloudMsg: lambda w, m: w.lidar_cloud(m.t, m.topic, m.frame, m.xyz, m.intensity, m.ring, m.time),
    ImageMsg: lambda w, m: w.image(m.t, m.topic, m.frame, m.img),
    CameraInfoMsg: lambda w, m: w.camera_info(m.t, m.topic, m.frame, m.K, m.width, m.height),
    DigEventMsg: lambda w, m: w.dig_event(m.t, m.index, m.phase),
}
