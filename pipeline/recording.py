"""Read ROS 2 MCAP recordings (the twin's or a field rig's) into messages and arrays.

Message types are decoded from the schemas stored in the file, so a field log with the same topics
needs nothing from the simulator. A truncated file (a killed run) is read up to its last complete message.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from perception.contract import CHAMBERS, DIG_EVENTS, JOINT_NAMES, JOINT_STATES, METADATA, PRESSURE_TOPICS


class RecordingError(ValueError):
    """A recording that cannot be used; one line naming the file and what is wrong."""


def _register(ts, schema: Schema) -> None:
    """Register a ros2msg schema (main type plus '=====' separated dependencies) with a typestore."""
    parts = schema.data.decode().split("\n" + "=" * 80 + "\n")
    types = {}
    for k, part in enumerate(parts):
        if k == 0:
            name, text = schema.name, part
        else:
            head, _, text = part.partition("\n")
            name = head.removeprefix("MSG: ").strip()
            if "/msg/" not in name:
                name = name.replace("/", "/msg/", 1)
        if name not in ts.types:
            types.update(get_types_from_msg(text, name))
    if types:
        ts.register(types)


@dataclass
class Stamped:
    topic: str
    t: float  # s since the first message of the recording
    msg: object


def iter_messages(path: str | Path, topics: set[str] | None = None) -> Iterator[Stamped]:
    """Decoded messages in file order; t in s from the first message's log time."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such recording")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    t0 = None
    with open(path, "rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(f"{path}: not an MCAP file (bad magic)")
        fh.seek(0)
        try:
            reader = StreamReader(fh, skip_magic=False)
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        raise RecordingError(f"{path}: message on unknown channel {rec.channel_id}")
                    if t0 is None:
                        t0 = rec.log_time
                    if topics is not None and ch.topic not in topics:
                        continue
                    sch = schemas[ch.schema_id]
                    if sch.name not in ts.types:
                        _register(ts, sch)
                    yield Stamped(ch.topic, (rec.log_time - t0) * 1e-9, ts.deserialize_cdr(rec.data, sch.name))
        except (McapError, EOFError, struct.error) as exc:
            if t0 is None:
                raise RecordingError(f"{path}: truncated or corrupt before its first message "
                                     f"({exc.__class__.__name__})") from None
            return  # truncated tail: everything complete so far has been yielded


def read_metadata(path: str | Path) -> dict:
    """The contract's metadata record (scenario, seed, dig region, machine), JSON-decoded; {} if absent."""
    if not Path(path).is_file():
        raise RecordingError(f"{path}: no such recording")
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Metadata) and rec.name == METADATA:
                    return {k: json.loads(v) for k, v in rec.metadata.items()}
        except (McapError, EOFError, struct.error):
            pass
    return {}


@dataclass
class Proprio:
    """Proprioceptive streams as arrays: times in s, strokes in m, swing in rad, pressures in Pa."""
    t: np.ndarray
    swing: np.ndarray
    strokes: np.ndarray                       # (N, 3) in contract.CYLINDERS order
    pressure_t: dict[str, np.ndarray] = field(default_factory=dict)
    pressure: dict[str, np.ndarray] = field(default_factory=dict)  # "<cyl>/head" -> (M,)
    events: list[tuple[float, int, str]] = field(default_factory=list)

    def pressures_at(self, cyl: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Head and rod pressure of a cylinder interpolated at times t, Pa."""
        return tuple(np.interp(t, self.pressure_t[f"{cyl}/{side}"], self.pressure[f"{cyl}/{side}"])
                     for side in CHAMBERS)


def load_proprio(path: str | Path) -> Proprio:
    """Joint states, the six cylinder pressures and dig events of a recording."""
    pres_topics = {topic: f"{c}/{s}" for topic, (c, s) in PRESSURE_TOPICS.items()}
    t, rows = [], []
    pt: dict[str, list] = {k: [] for k in pres_topics.values()}
    pv: dict[str, list] = {k: [] for k in pres_topics.values()}
    events = []
    order = None
    for m in iter_messages(path, {JOINT_STATES, DIG_EVENTS, *pres_topics}):
        if m.topic == JOINT_STATES:
            if order is None:
                missing = [n for n in JOINT_NAMES if n not in m.msg.name]
                if missing:
                    raise RecordingError(f"{path}: {JOINT_STATES}: missing joints {', '.join(missing)}")
                order = [list(m.msg.name).index(n) for n in JOINT_NAMES]
            t.append(m.t)
            rows.append(np.asarray(m.msg.position)[order])
        elif m.topic == DIG_EVENTS:
            events.append((m.t, int(m.msg.index), str(m.msg.phase)))
        else:
            k = pres_topics[m.topic]
            pt[k].append(m.t)
            pv[k].append(m.msg.fluid_pressure)
    if not rows:
        raise RecordingError(f"{path}: topic {JOINT_STATES} is missing or empty")
    for topic, k in pres_topics.items():
        if not pv[k]:
            raise RecordingError(f"{path}: topic {topic} is missing or empty")
    a = np.asarray(rows)
    return Proprio(np.asarray(t), a[:, 0], a[:, 1:], {k: np.asarray(v) for k, v in pt.items()},
                   {k: np.asarray(v) for k, v in pv.items()}, events)
