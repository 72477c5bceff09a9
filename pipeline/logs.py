"""Field logs from real rigs: ROS 2 bags (sqlite3 or MCAP storage), ROS 1 bags, and a topic and frame map.

One adapter per container (KISS-ICP's dataset adapters): each gives the same `Stamped` messages as
`recording.iter_messages` gives for the twin's MCAP, under the contract's topic names and frame ids, so the
stages need no change. `recording.iter_messages` / `check_recording` / `read_metadata` dispatch here when the
path is a bag (a directory, a `.db3`, a `.bag`) or when a topic map is registered for it (`use_map`, which
`monitor.run_pipeline` does for `MonitorConfig.topics`).

A topic map (YAML, `TopicMap.load`) names the log's topics for the contract's streams, renames frame ids
and says whether the joint states are strokes (m) or joint angles (rad, perception.kinematics' convention,
converted to strokes with `Linkage.strokes`)::

    topics:            # required: stereo_points, joint_states; pressures (all six) and lidar_points where the rig has them
      stereo_points: /zed/zed_node/point_cloud/cloud_registered
      joint_states: /rig/joint_states
      pressures: {boom/head: /rig/boom/p_head, boom/rod: ..., arm/head: ..., arm/rod: ..., bucket/head: ...,
                  bucket/rod: ...}
      lidar_points: /velodyne_points
      stereo_info: /zed/zed_node/left/camera_info      # optional, as are the keys of OPTIONAL below
    frames: {zed_left_camera_frame_optical: stereo_left_optical}   # log frame id -> contract frame id
    joints: {kind: angles, swing: slew, boom: boom_joint, arm: arm_joint, bucket: bucket_joint}

A contract topic the map does not name is read under its own name. A bag's metadata is its metadata.yaml
custom_data entry `extwin` (the JSON of the twin's metadata record); a log without one has none ({}).
"""
from __future__ import annotations

import json
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from perception.contract import (BUCKET_CAM_IMAGE, BUCKET_CAM_INFO, BUCKET_CAM_POINTS, CHAMBERS, CYLINDERS,
                                 DIG_EVENT_DEF, DIG_EVENT_TYPE, DIG_EVENTS, JOINT_NAMES, JOINT_STATES,
                                 LIDAR_POINTS, METADATA, STEREO_IMAGE, STEREO_INFO, STEREO_POINTS, TF, TF_STATIC, TOPIC_TYPES,
                                 pressure_topic)
from pipeline import recording as rec
from perception.files import read_yaml
from pipeline.recording import RecordingError, RecordingStatus, Stamped

# map key -> contract topic
TOPIC_KEYS = {"stereo_points": STEREO_POINTS, "joint_states": JOINT_STATES, "lidar_points": LIDAR_POINTS,
              "stereo_image": STEREO_IMAGE, "stereo_info": STEREO_INFO, "bucket_cam_points": BUCKET_CAM_POINTS,
              "bucket_cam_image": BUCKET_CAM_IMAGE, "bucket_cam_info": BUCKET_CAM_INFO, "tf_static": TF_STATIC,
              "tf": TF, "dig_events": DIG_EVENTS}
REQUIRED = ("stereo_points", "joint_states")   # a rig without pressures or LiDAR is monitored without them
PRESSURE_KEYS = {f"{c}/{s}": pressure_topic(c, s) for c in CYLINDERS for s in CHAMBERS}
ANGLE_JOINTS = (JOINT_NAMES[0], *CYLINDERS)   # the map's joint keys (swing, boom, arm, bucket), JOINT_NAMES order
STROKES, ANGLES = "strokes", "angles"
NEEDED = (STEREO_POINTS, JOINT_STATES)  # without these nothing can be monitored: said before reading the rest


def _text(v, where: str) -> str:
    if not isinstance(v, str) or not v.strip():
        raise RecordingError(f"{where}: expected a non-empty string, got {v!r}")
    return v.strip()


@dataclass(frozen=True)
class TopicMap:
    """Which log topic carries each contract stream, frame renames, and how the joint states are given."""
    source: str                                      # the map's file, for errors
    topics: dict[str, str]                           # contract topic -> log topic
    keys: dict[str, str]                             # contract topic -> the map's field (topics.<key>)
    frames: dict[str, str] = field(default_factory=dict)   # log frame id -> contract frame id
    joint_kind: str = STROKES
    joint_names: tuple[str, ...] = JOINT_NAMES       # the log's names of swing, boom, arm, bucket (JOINT_NAMES order)
    machine: Path | None = None                      # machine YAML for angles; default: metadata's, else the project's

    @classmethod
    def load(cls, path: str | Path) -> "TopicMap":
        """A topic map from YAML (module docstring); a bad file or field is a one-line RecordingError."""
        p = Path(path)
        raw = read_yaml(p, RecordingError, "topic map")
        if not isinstance(raw, dict):
            raise RecordingError(f"{path}: expected a mapping with topics, frames, joints")
        extra = set(raw) - {"topics", "frames", "joints"}
        if extra:
            raise RecordingError(f"{path}: unknown field {sorted(extra)[0]} (expected topics, frames, joints)")
        tops = raw.get("topics")
        if not isinstance(tops, dict):
            raise RecordingError(f"{path}: topics: expected a mapping of {', '.join(REQUIRED)}, ...")
        for k in REQUIRED:
            if k not in tops:
                raise RecordingError(f"{path}: topics.{k}: missing (required: {', '.join(REQUIRED)})")
        topics, keys = {}, {}
        for k, v in tops.items():
            if k == "pressures":
                if not isinstance(v, dict) or set(v) != set(PRESSURE_KEYS):
                    raise RecordingError(f"{path}: topics.pressures: expected the six keys "
                                         f"{', '.join(PRESSURE_KEYS)}")
                for pk, pv in v.items():
                    topics[PRESSURE_KEYS[pk]] = _text(pv, f"{path}: topics.pressures.{pk}")
                    keys[PRESSURE_KEYS[pk]] = f"pressures.{pk}"
            elif k in TOPIC_KEYS:
                topics[TOPIC_KEYS[k]] = _text(v, f"{path}: topics.{k}")
                keys[TOPIC_KEYS[k]] = k
            else:
                raise RecordingError(f"{path}: topics.{k}: unknown stream (expected "
                                     f"{', '.join([*TOPIC_KEYS, 'pressures'])})")
        dup = [t for t in set(topics.values()) if list(topics.values()).count(t) > 1]
        if dup:
            raise RecordingError(f"{path}: topics: {dup[0]} is named for two streams")
        frames = raw.get("frames") or {}
        if not isinstance(frames, dict):
            raise RecordingError(f"{path}: frames: expected a mapping log frame id -> contract frame id")
        frames = {_text(a, f"{path}: frames"): _text(b, f"{path}: frames.{a}") for a, b in frames.items()}
        joints = raw.get("joints") or {}
        if not isinstance(joints, dict):
            raise RecordingError(f"{path}: joints: expected a mapping (kind, swing, boom, arm, bucket, machine)")
        bad = set(joints) - {"kind", "machine", *ANGLE_JOINTS}
        if bad:
            raise RecordingError(f"{path}: joints.{sorted(bad)[0]}: unknown field")
        kind = joints.get("kind", STROKES)
        if kind not in (STROKES, ANGLES):
            raise RecordingError(f"{path}: joints.kind: expected {STROKES} or {ANGLES}, got {kind!r}")
        names = tuple(_text(joints.get(j, d), f"{path}: joints.{j}") for j, d in zip(ANGLE_JOINTS, JOINT_NAMES))
        machine = joints.get("machine")
        machine = None if machine is None else p.parent / _text(machine, f"{path}: joints.machine")
        return cls(str(path), topics, keys, frames, kind, names, machine)

    def log_topic(self, topic: str) -> str:
        """The log's topic for a contract topic (its own name when the map does not name it)."""
        return self.topics.get(topic, topic)

    def contract_topics(self, log_topics: set[str]) -> dict[str, str]:
        """log topic -> contract topic for the log topics that carry a contract stream."""
        out = {v: k for k, v in self.topics.items()}
        for t in log_topics:
            # a log topic under a contract name is that stream, unless the map gives the stream another topic
            if t not in out and t not in self.topics:
                out[t] = t
        return out

    def check(self, log_topics: set[str], where: str, types: dict[str, str] | None = None) -> None:
        """Every topic the map names is in the log (else one line naming them and listing the log's topics),
        and carries its stream's message type where the log says its types (contract.TOPIC_TYPES)."""
        absent = [(self.keys[c], t) for c, t in self.topics.items() if t not in log_topics]
        if absent:
            names = ", ".join(f"topics.{k} = {t}" for k, t in absent)
            raise RecordingError(f"{self.source}: {names} not in {where}; the log has: "
                                 f"{', '.join(sorted(log_topics)) or 'no topics'}")
        for c, t in self.topics.items():
            want, got = TOPIC_TYPES.get(c), (types or {}).get(t)
            if want and got and _plain_type(got) != _plain_type(want):
                raise RecordingError(f"{self.source}: topics.{self.keys[c]} = {t}: in {where} it carries {got}, "
                                     f"not {want}")


def _plain_type(name: str) -> str:
    """A message type without its ROS 2 'msg' part (sensor_msgs/msg/Image and ROS 1's sensor_msgs/Image alike)."""
    return name.replace("/msg/", "/")


IDENTITY = TopicMap("(no topic map)", {}, {})

_MAPS: dict[Path, TopicMap] = {}   # recording path (resolved) -> its topic map, while a run reads it


def _key(path: str | Path) -> Path:
    return Path(path).resolve()


@contextmanager
def use_map(recording: str | Path, topic_map: TopicMap | str | Path | None) -> Iterator[TopicMap | None]:
    """Read `recording` through `topic_map` (a TopicMap or its YAML) inside the block; None: no map."""
    tm = TopicMap.load(topic_map) if isinstance(topic_map, (str, Path)) else topic_map
    k = _key(recording)
    before = _MAPS.pop(k, None)
    if tm is not None:
        _MAPS[k] = tm
    try:
        yield tm
    finally:
        _MAPS.pop(k, None)
        if before is not None:
            _MAPS[k] = before


def is_bag(path: str | Path) -> bool:
    """A ROS 2 bag (a directory or a .db3) or a ROS 1 .bag, i.e. not a single MCAP file."""
    p = Path(path)
    return p.is_dir() or p.suffix in (".db3", ".bag")


def adapter(path: str | Path) -> "FieldLog | None":
    """The adapter that reads `path` (a bag, or a recording with a registered map); None: a plain MCAP file."""
    tm = _MAPS.get(_key(path))
    p = Path(path)
    if p.suffix == ".bag" and p.is_file():
        return FieldLog(_Rosbag1(p), tm or IDENTITY)
    if is_bag(p):
        return FieldLog(_Rosbag2(p), tm or IDENTITY)
    if tm is not None:
        return FieldLog(_Mcap(p), tm)
    return None


def _typestore():
    """ROS 2 Humble types plus the contract's dig event (a bag that lost its definition still reads)."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(DIG_EVENT_DEF, DIG_EVENT_TYPE))
    return ts


def _register(ts, msgtype: str, msgdef, where: str) -> None:
    """Register a connection's message type from its stored definition when the typestore lacks it."""
    if msgtype in ts.types:
        return
    data = getattr(msgdef, "data", "") or ""
    if not data:
        raise RecordingError(f"{where}: type {msgtype} is not a ROS 2 Humble type and the log has no definition")
    try:
        types = {}
        # the main type, then its dependencies after '=' * 80 lines headed 'MSG: pkg/Type' (ROS 1 and 2 alike)
        for k, part in enumerate(data.split("\n" + "=" * 80 + "\n")):
            name, text = (msgtype, part) if k == 0 else part.partition("\n")[::2]
            name = name.removeprefix("MSG: ").strip()
            if "/msg/" not in name:
                name = name.replace("/", "/msg/", 1)
            if name not in ts.types:
                types.update(get_types_from_msg(text, name))
        ts.register(types)
    except Exception as exc:
        raise RecordingError(f"{where}: type {msgtype}: its definition cannot be parsed ({exc.__class__.__name__})") \
            from None
    if msgtype not in ts.types:
        raise RecordingError(f"{where}: type {msgtype}: its definition does not define it")


class _Rosbag2:
    """A ROS 2 bag (sqlite3 or MCAP storage) through rosbags.rosbag2.Reader; messages are CDR."""

    def __init__(self, path: Path):
        from rosbags.rosbag2 import Reader
        self.path = path
        if not path.exists():
            raise RecordingError(f"{path}: no such recording")
        try:
            self.reader = Reader(path)
            self.reader.open()
        except Exception as exc:  # no metadata.yaml, a broken database, an unknown storage
            raise RecordingError(f"{path}: not a readable ROS 2 bag ({exc})".replace("\n", " ")) from None
        self.ts = _typestore()

    def topics(self) -> set[str]:
        return {c.topic for c in self.reader.connections}

    def topic_types(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self.reader.connections}

    def span_ns(self) -> tuple[int, int, int]:
        r = self.reader
        return r.message_count, r.start_time, r.end_time - 1

    def size_bytes(self) -> int:
        p = self.path
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size

    def metadata(self) -> dict:
        custom = getattr(getattr(self.reader.storage, "metadata", None), "custom", None) or {}
        text = custom.get(METADATA)
        if text is None:
            return {}
        try:
            out = json.loads(text)
        except ValueError:
            out = None
        if not isinstance(out, dict):
            raise RecordingError(f"{self.path}: metadata.yaml custom_data '{METADATA}': not a JSON object")
        return out

    def raw(self, topics: set[str] | None) -> Iterator[tuple[str, int, bytes, str]]:
        """(log topic, log time ns, CDR bytes, type) in time order."""
        conns = [c for c in self.reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        for c in conns:
            _register(self.ts, c.msgtype, c.msgdef, f"{self.path}: {c.topic}")
        for c, ns, data in self.reader.messages(connections=conns):
            yield c.topic, ns, data, c.msgtype

    def decode(self, data, msgtype: str):
        return self.ts.deserialize_cdr(data, msgtype)

    def close(self) -> None:
        self.reader.close()


class _Rosbag1(_Rosbag2):
    """A ROS 1 bag through rosbags.rosbag1.Reader (type names normalised to ROS 2's); messages are converted
    from ROS 1 serialisation to CDR and decoded as the ROS 2 types (Header loses its seq)."""

    def __init__(self, path: Path):
        from rosbags.rosbag1 import Reader
        self.path = path
        try:
            self.reader = Reader(path)
            self.reader.open()
        except Exception as exc:
            raise RecordingError(f"{path}: not a readable ROS 1 bag ({exc})".replace("\n", " ")) from None
        self.ts = _typestore()

    def metadata(self) -> dict:
        return {}   # a ROS 1 bag has no place for the twin's metadata record

    def decode(self, data, msgtype: str):
        return self.ts.deserialize_cdr(self.ts.ros1_to_cdr(data, msgtype), msgtype)


class _Mcap:
    """A single MCAP file read through a topic map (recording.py's framing checks and decoding)."""

    def __init__(self, path: Path):
        self.path = path
        self._topics: set[str] | None = None

    def topics(self) -> set[str]:
        if self._topics is None:
            self._topics = rec.mcap_topics(self.path)
        return self._topics

    def metadata(self) -> dict:
        return rec.mcap_metadata(self.path)

    def topic_types(self) -> dict[str, str]:
        return rec.mcap_topic_types(self.path)

    def close(self) -> None:
        pass


class FieldLog:
    """A log read under the contract's names: topics and frames renamed through a map, angles made strokes."""

    def __init__(self, source, topic_map: TopicMap):
        self.src, self.map, self.path = source, topic_map, source.path
        self._linkage = None

    def _check_topics(self) -> set[str]:
        """The log's topics; a map naming absent ones, or (without a map) a log lacking NEEDED, is one line."""
        have = self.src.topics()
        self.map.check(have, str(self.path), self.src.topic_types() if self.map is not IDENTITY else None)
        if self.map is IDENTITY:
            missing = [t for t in NEEDED if t not in have]
            if missing:
                raise RecordingError(f"{self.path}: no topic {', '.join(missing)} (name the log's topics with "
                                     f"--topics MAP.yaml); the log has: {', '.join(sorted(have)) or 'no topics'}")
        return have

    def status(self) -> RecordingStatus:
        """What is readable: a bag is read whole by its reader (its framing is the database's / rosbags')."""
        try:
            self._check_topics()
            if isinstance(self.src, _Mcap):
                return rec.mcap_check(self.path)
            n, first, last = self.src.span_ns()
            size = self.src.size_bytes()
            return RecordingStatus(str(self.path), size, messages=n, messages_expected=n,
                                   first_ns=first if n else None, last_ns=last if n else None,
                                   readable_bytes=size, footer=True)
        finally:
            self.src.close()

    def metadata(self) -> dict:
        """The log's metadata record ({} if it has none)."""
        try:
            return self.src.metadata()
        finally:
            self.src.close()

    def messages(self, topics: set[str] | None, tolerate: frozenset[str] = frozenset(),
                 skipped: list | None = None) -> Iterator[Stamped]:
        """recording.iter_messages under contract names; t in s from the log's first message."""
        try:
            have = self._check_topics()
            to_contract = self.map.contract_topics(have)
            want = None if topics is None else {self.map.log_topic(t) for t in topics} & set(to_contract)
            for m in self._decoded(want, {self.map.log_topic(t) for t in tolerate}, skipped, to_contract):
                yield self._renamed(m)
        finally:
            self.src.close()

    def _decoded(self, want, tolerate, skipped, to_contract) -> Iterator[Stamped]:
        if isinstance(self.src, _Mcap):
            for m in rec.mcap_messages(self.path, want, frozenset(tolerate), skipped):
                yield Stamped(to_contract[m.topic], m.t, m.msg)
            return
        first = self.src.span_ns()[1]
        for topic, ns, data, msgtype in self.src.raw(want):
            t = (ns - first) * 1e-9
            try:
                msg = self.src.decode(data, msgtype)
            except Exception as exc:
                if topic in tolerate:
                    if skipped is not None:
                        skipped.append((to_contract[topic], t))
                    continue
                raise RecordingError(f"{self.path}: {topic}: the message at {t:.3f} s cannot be decoded "
                                     f"({exc.__class__.__name__}): the log is corrupt") from None
            yield Stamped(to_contract[topic], t, msg)

    def _renamed(self, m: Stamped) -> Stamped:
        """Frame ids renamed through the map; joint states in contract names (and strokes)."""
        fr = self.map.frames
        msg = m.msg
        if fr:
            h = getattr(msg, "header", None)
            if h is not None and h.frame_id in fr:
                h.frame_id = fr[h.frame_id]
            for tf in getattr(msg, "transforms", ()) or ():
                tf.header.frame_id = fr.get(tf.header.frame_id, tf.header.frame_id)
                tf.child_frame_id = fr.get(tf.child_frame_id, tf.child_frame_id)
        if m.topic == JOINT_STATES and (self.map.joint_kind == ANGLES or self.map.joint_names != JOINT_NAMES):
            msg = self._joints(msg, m.t)
        return Stamped(m.topic, m.t, msg)

    def _joints(self, msg, t: float):
        """A joint state in contract order and names: swing rad, then strokes m (from angles when so mapped)."""
        names = list(msg.name)
        missing = [n for n in self.map.joint_names if n not in names]
        if missing:
            raise RecordingError(f"{self.path}: {self.map.log_topic(JOINT_STATES)} at {t:.3f} s: no joint "
                                 f"{', '.join(missing)} (named in {self.map.source} joints); it has "
                                 f"{', '.join(names)}")
        q = np.asarray(msg.position, float)[[names.index(n) for n in self.map.joint_names]]
        if self.map.joint_kind == ANGLES:
            q = np.concatenate([q[:1], self.linkage().strokes(q[None, 1:])[0]])
        # velocities and efforts were of the log's joints (angles): not the contract's strokes, left out
        return replace(msg, name=list(JOINT_NAMES), position=q, velocity=np.zeros(0), effort=np.zeros(0))

    def linkage(self):
        """The machine's linkage for angles -> strokes: the map's machine, else the log's metadata's, else the
        project's."""
        if self._linkage is None:
            from perception.kinematics import Linkage
            from perception.machine import Machine
            if self.map.machine is not None:
                m = Machine.load(self.map.machine)
            else:
                raw = self.src.metadata().get("machine")
                m = Machine.from_dict(raw, f"{self.path}: metadata machine") if isinstance(raw, dict) \
                    else Machine.load()
            self._linkage = Linkage.from_machine(m)
        return self._linkage
