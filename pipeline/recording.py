"""Read ROS 2 MCAP recordings (the twin's or a field rig's) into messages and arrays.

Message types are decoded from the schemas stored in the file, so a field log with the same topics
needs nothing from the simulator. The file's framing is checked record by record (opcode, length, the
chunks' CRCs, the summary's message count): a file cut short (a killed run) is read up to its last complete
message and said to be truncated; a bad record followed by more readable records is corruption: reading
resumes at the next valid record and the file is said to be corrupt. `check_recording` reports both
(`RecordingStatus`); anything unusable is a `RecordingError`, one line naming the file.
"""
from __future__ import annotations

import io
import json
import mmap
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from mcap.opcode import Opcode
from mcap.data_stream import ReadDataStream
from mcap.exceptions import UnsupportedCompressionError
from mcap.records import Channel, Chunk, Metadata, Schema, Statistics
from mcap.stream_reader import get_chunk_data_stream
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from perception.contract import (CHAMBERS, DIG_EVENTS, HINGE_AXIS, JOINT_NAMES, JOINT_STATES, LINKS, METADATA,
                                 PRESSURE_TOPICS, TF, WORLD)

MAGIC = b"\x89MCAP0\r\n"
_HEAD = struct.Struct("<BQ")          # record opcode and content length
_MSG = struct.Struct("<HIQQ")         # message record: channel id, sequence, log time, publish time
_OPCODES = frozenset(int(o) for o in Opcode)
_PRIVATE = 0x80                       # opcodes 0x80-0xFF are private records: skipped
_CHAIN = 3                            # valid records in a row that resynchronise after a bad one
_MAX_CHUNK = 1 << 31                  # a chunk claiming more uncompressed bytes is corrupt
_CANDIDATE = re.compile(rb"(?=[\x01-\x0f][\x00-\xff]{4}\x00\x00\x00\x00)", re.S)  # opcode + a length < 4 GiB
ENCODING, SCHEMA_ENCODING = "cdr", "ros2msg"


class RecordingError(ValueError):
    """A recording that cannot be used; one line naming the file and what is wrong."""


@dataclass
class RecordingStatus:
    """How much of a recording is readable: byte and time extents, truncation and corruption found."""
    path: str
    size_bytes: int
    messages: int = 0                          # message records read
    messages_expected: int | None = None       # the summary's count, where the file has one
    first_ns: int | None = None
    last_ns: int | None = None
    readable_bytes: int = 0                    # offset where reading stopped
    footer: bool = False
    truncated: bool = False                    # the file stops before its footer
    corrupt: bool = False                      # a bad record with readable data after it, or lost messages
    problems: list[str] = field(default_factory=list)

    @property
    def readable_until_s(self) -> float | None:
        """Log time of the last readable message, s from the first; None without a message."""
        return None if self.first_ns is None else (self.last_ns - self.first_ns) * 1e-9

    def t_of(self, ns: int) -> float:
        return (ns - self.first_ns) * 1e-9 if self.first_ns is not None else 0.0

    def problem(self, text: str, corrupt: bool = True) -> None:
        self.corrupt |= corrupt
        if len(self.problems) < 20:
            self.problems.append(text)

    def as_dict(self) -> dict:
        """metrics.json's `recording` entry."""
        return {"readable_until_s": self.readable_until_s, "truncated": self.truncated, "corrupt": self.corrupt,
                "messages": self.messages, "messages_expected": self.messages_expected,
                "size_bytes": self.size_bytes, "readable_bytes": self.readable_bytes, "problems": list(self.problems)}

    def notice(self) -> str | None:
        """One line for people when the file is not whole; None when it is."""
        if not (self.truncated or self.corrupt):
            return None
        until = "nothing" if self.readable_until_s is None else f"{self.readable_until_s:.3f} s"
        what = " and ".join(w for w, on in (("truncated", self.truncated), ("corrupt", self.corrupt)) if on)
        return f"recording {what}: readable until {until} (byte {self.readable_bytes} of {self.size_bytes})" + \
            "".join(f"; {p}" for p in self.problems[:3]) + ("; ..." if len(self.problems) > 3 else "")


def _head(buf, pos: int, n: int) -> tuple[int, int] | None:
    """(opcode, length) of a record that fits in the file at pos, or None."""
    if n - pos < 9:
        return None
    op, length = _HEAD.unpack_from(buf, pos)
    if not (op in _OPCODES or op >= _PRIVATE) or pos + 9 + length > n:
        return None
    if (op == Opcode.MESSAGE and length < _MSG.size) or (op == Opcode.FOOTER and length != 20):
        return None
    return op, length


def _resync(buf, start: int, n: int) -> int | None:
    """Offset of the first record at or after start that begins _CHAIN valid records (or ends the file)."""
    for m in _CANDIDATE.finditer(buf, start):
        p = q = m.start()
        for _ in range(_CHAIN):
            h = _head(buf, p, n)
            if h is None:
                break
            p += 9 + h[1]
            if p == n or h[0] == Opcode.FOOTER:
                return q
        else:
            return q
    return None


def _read(cls, data: bytes):
    """A record class's read() over its content bytes; None if the content is not a valid record."""
    try:
        return cls.read(ReadDataStream(io.BytesIO(data)))
    except Exception:  # short strings, bad UTF-8, lengths past the end: a corrupt record
        return None


def _chunk_records(data: bytes, at: int, path, status: RecordingStatus) -> Iterator[tuple]:
    """The schema, channel and message records inside a chunk record's content (at: its file offset)."""
    ch = _read(Chunk, data)
    if ch is None or ch.uncompressed_size > _MAX_CHUNK:
        status.problem(f"chunk at byte {at}: unreadable")
        return
    if ch.compression not in ("", "zstd", "lz4"):
        raise RecordingError(f"{path}: chunk at byte {at}: compression '{ch.compression}' is not supported")
    try:
        stream, size = get_chunk_data_stream(ch, validate_crc=True)
        inner = stream.read(size)
    except UnsupportedCompressionError as exc:
        raise RecordingError(f"{path}: chunk at byte {at}: {exc} (install its package to read this file)") from None
    except Exception as exc:  # CRC mismatch, a broken compressed frame
        status.problem(f"chunk at byte {at}: {exc.__class__.__name__}")
        return
    n, pos = len(inner), 0
    while pos < n:
        h = _head(inner, pos, n)
        if h is None:
            status.problem(f"chunk at byte {at}: bad record at offset {pos}")
            return
        op, length = h
        yield from _record(op, inner, pos + 9, pos + 9 + length, at, path, status)
        pos += 9 + length


def _record(op: int, buf, a: int, b: int, at: int, path, status: RecordingStatus) -> Iterator[tuple]:
    """Parsed record of content buf[a:b] (file offset at): ("message", channel, log ns, a, b) or an object."""
    if op == Opcode.MESSAGE:
        cid, _, log_ns, _ = _MSG.unpack_from(buf, a)
        status.messages += 1
        if status.first_ns is None:
            status.first_ns = status.last_ns = log_ns
        status.last_ns = max(status.last_ns, log_ns)
        yield "message", cid, log_ns, buf, a + _MSG.size, b
    elif op in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.METADATA, Opcode.STATISTICS):
        cls = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata,
               Opcode.STATISTICS: Statistics}[op]
        rec = _read(cls, buf[a:b])
        if rec is None:
            status.problem(f"{cls.__name__.lower()} record at byte {at}: unreadable")
        else:
            if op == Opcode.STATISTICS:
                status.messages_expected = rec.message_count
            yield (rec,)
    elif op == Opcode.CHUNK:
        yield from _chunk_records(buf[a:b], at, path, status)


def _records(buf, path, status: RecordingStatus) -> Iterator[tuple]:
    """Every readable record of a whole MCAP file in buf, checking framing; fills status as it goes."""
    n = len(buf)
    pos = len(MAGIC)
    while True:
        if pos >= n:
            status.truncated = True
            status.problem(f"no footer: the file ends at byte {n}", corrupt=False)
            break
        h = _head(buf, pos, n)
        if h is None:
            q = _resync(buf, pos + 1, n)
            after = "" if status.last_ns is None else f" (after {status.t_of(status.last_ns):.3f} s)"
            if q is None:
                status.truncated = True
                op = buf[pos]
                if op in _OPCODES or op >= _PRIVATE:
                    status.problem(f"cut inside a record at byte {pos}{after}", corrupt=False)
                else:
                    status.problem(f"bytes {pos}-{n} are not MCAP records{after}")
                break
            status.problem(f"bytes {pos}-{q} unreadable{after}")
            pos = q
            continue
        op, length = h
        if op == Opcode.DATA_END and length >= 4:
            crc = int.from_bytes(buf[pos + 9:pos + 13], "little")
            # 0 means "not computed"; otherwise a mismatch is damage that kept the records' framing
            if crc and zlib.crc32(buf[:pos]) != crc:
                status.problem(f"data section CRC mismatch: bytes before {pos} were changed")
        yield from _record(op, buf, pos + 9, pos + 9 + length, pos, path, status)
        pos += 9 + length
        if op == Opcode.FOOTER:
            status.footer = True
            if buf[pos:pos + len(MAGIC)] == MAGIC:
                pos += len(MAGIC)
            else:
                status.problem(f"no closing magic after the footer at byte {pos}", corrupt=False)
            break
    status.readable_bytes = pos


class _Open:
    """The file mapped read-only, its magic checked; a context manager."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"{path}: no such recording")
        self.fh = open(self.path, "rb")
        size = self.path.stat().st_size
        if size < len(MAGIC) or self.fh.read(len(MAGIC)) != MAGIC:
            self.fh.close()
            raise RecordingError(f"{path}: not an MCAP file (bad magic)" if size else f"{path}: empty file")
        self.buf = mmap.mmap(self.fh.fileno(), 0, access=mmap.ACCESS_READ)
        self.status = RecordingStatus(str(path), size)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.buf.close()
        self.fh.close()

    def records(self) -> Iterator[tuple]:
        yield from _records(self.buf, self.path, self.status)
        st = self.status
        if st.footer and st.messages_expected is not None and st.messages_expected != st.messages:
            st.problem(f"{st.messages_expected - st.messages} of {st.messages_expected} messages unreadable")


def check_recording(path: str | Path) -> RecordingStatus:
    """Walk a recording's records without decoding messages: what is readable, truncated or corrupt.

    Raises RecordingError for a file that is not MCAP or has no readable message before its damage. A ROS 2 or
    ROS 1 bag, or a recording read through a topic map, is checked by its pipeline.logs adapter.
    """
    from pipeline import logs  # lazy: pipeline.logs reads MCAP files through this module
    log = logs.adapter(path)
    if log is not None:
        return log.status()
    return mcap_check(path)


def mcap_topics(path: str | Path) -> set[str]:
    """The topics of an MCAP file's readable channel records (pipeline.logs checks a topic map against them)."""
    with _Open(path) as f:
        return {r[0].topic for r in f.records() if isinstance(r[0], Channel)}


def mcap_topic_types(path: str | Path) -> dict[str, str]:
    """Topic -> its schema's name (the message type) for an MCAP file's readable channel records."""
    schemas, out = {}, {}
    with _Open(path) as f:
        for r in f.records():
            if isinstance(r[0], Schema):
                schemas[r[0].id] = r[0].name
            elif isinstance(r[0], Channel):
                out[r[0].topic] = schemas.get(r[0].schema_id, "")
    return out


def mcap_check(path: str | Path) -> RecordingStatus:
    """check_recording of an MCAP file (no adapter)."""
    with _Open(path) as f:
        for _ in f.records():
            pass
        st = f.status
    if st.messages == 0 and (st.truncated or st.corrupt):
        raise RecordingError(f"{path}: truncated or corrupt before its first message ({st.problems[0]})")
    return st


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


def iter_messages(path: str | Path, topics: set[str] | None = None, tolerate: frozenset[str] = frozenset(),
                  skipped: list | None = None) -> Iterator[Stamped]:
    """Decoded messages in file order; t in s from the first message's log time.

    A truncated file ends at its last complete message; after a corrupt stretch reading goes on at the next
    valid record (check_recording says what was found). A message that cannot be decoded, or a channel in
    another encoding, is a RecordingError, except on the `tolerate` topics, where it is left out and its
    (topic, t s) appended to `skipped` (a stream sampled at 100 Hz loses one sample, not the run). A bag, or a
    recording read through a topic map, is read by its pipeline.logs adapter (contract topic and frame names).
    """
    from pipeline import logs
    log = logs.adapter(path)
    if log is not None:
        yield from log.messages(topics, tolerate, skipped)
        return
    yield from mcap_messages(path, topics, tolerate, skipped)


def mcap_messages(path: str | Path, topics: set[str] | None = None, tolerate: frozenset[str] = frozenset(),
                  skipped: list | None = None) -> Iterator[Stamped]:
    """iter_messages of an MCAP file under its own topic names (no topic map); t in s."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    ready: set[int] = set()     # channels whose type is registered
    with _Open(path) as f:
        st = f.status
        for rec in f.records():
            if rec[0] != "message":
                r = rec[0]
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                continue
            _, cid, log_ns, buf, a, b = rec
            ch = channels.get(cid)
            if ch is None:
                if st.corrupt:
                    continue  # its channel record was lost with the corrupt bytes
                raise RecordingError(f"{path}: message on unknown channel {cid}")
            if topics is not None and ch.topic not in topics:
                continue
            t = st.t_of(log_ns)
            if cid not in ready:
                _prepare(ts, ch, schemas, path, st)
                ready.add(cid)
            try:
                msg = ts.deserialize_cdr(buf[a:b], schemas[ch.schema_id].name)
            except Exception as exc:
                if ch.topic in tolerate:
                    if skipped is not None:
                        skipped.append((ch.topic, t))
                    continue
                raise RecordingError(f"{path}: {ch.topic}: the message at {t:.3f} s cannot be decoded "
                                     f"({exc.__class__.__name__}): the recording is corrupt") from None
            yield Stamped(ch.topic, t, msg)
    if st.messages == 0 and (st.truncated or st.corrupt):
        raise RecordingError(f"{path}: truncated or corrupt before its first message ({st.problems[0]})")


def _prepare(ts, ch: Channel, schemas: dict[int, Schema], path, st: RecordingStatus) -> None:
    """Check a channel's encodings and register its message type."""
    if ch.message_encoding != ENCODING:
        raise RecordingError(f"{path}: {ch.topic}: message encoding '{ch.message_encoding}', expected {ENCODING}")
    sch = schemas.get(ch.schema_id)
    if sch is None:
        raise RecordingError(f"{path}: {ch.topic}: no schema for its channel"
                             + (" (lost in a corrupt stretch)" if st.corrupt else ""))
    if sch.encoding != SCHEMA_ENCODING:
        raise RecordingError(f"{path}: {ch.topic}: schema encoding '{sch.encoding}', expected {SCHEMA_ENCODING}")
    if sch.name not in ts.types:
        try:
            _register(ts, sch)
        except Exception as exc:
            raise RecordingError(f"{path}: {ch.topic}: schema {sch.name} cannot be parsed "
                                 f"({exc.__class__.__name__})") from None
    if sch.name not in ts.types:
        raise RecordingError(f"{path}: {ch.topic}: schema {sch.name} does not define its type")


def read_metadata(path: str | Path) -> dict:
    """The contract's metadata record (scenario, seed, dig region, machine), JSON-decoded; {} if absent."""
    from pipeline import logs
    log = logs.adapter(path)
    if log is not None:
        return log.metadata()
    return mcap_metadata(path)


def mcap_metadata(path: str | Path) -> dict:
    """read_metadata of an MCAP file (no adapter)."""
    with _Open(path) as f:
        for rec in f.records():
            r = rec[0]
            if isinstance(r, Metadata) and r.name == METADATA:
                out = {}
                for k, v in r.metadata.items():
                    try:
                        out[k] = json.loads(v)
                    except ValueError:
                        raise RecordingError(f"{path}: metadata '{METADATA}': key '{k}' is not JSON") from None
                return out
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


class JointStateRows:
    """Joint-state messages collected one by one, each as a row in contract order (JOINT_NAMES): swing rad,
    then the strokes m."""

    def __init__(self, path: str | Path):
        self.path, self.order, self.t, self.rows = path, None, [], []

    def add(self, m: Stamped) -> None:
        if self.order is None:
            missing = [n for n in JOINT_NAMES if n not in m.msg.name]
            if missing:
                raise RecordingError(f"{self.path}: {JOINT_STATES}: missing joints {', '.join(missing)}")
            self.order = [list(m.msg.name).index(n) for n in JOINT_NAMES]
        self.t.append(m.t)
        self.rows.append(np.asarray(m.msg.position)[self.order])

    def proprio(self, **pressures_and_events) -> Proprio:
        """The rows as a Proprio (times s, swing rad, strokes m); none is a one-line RecordingError."""
        if not self.rows:
            raise RecordingError(f"{self.path}: topic {JOINT_STATES} is missing or empty")
        a = np.asarray(self.rows)
        return Proprio(np.asarray(self.t), a[:, 0], a[:, 1:], **pressures_and_events)


class ProprioRows:
    """Joint states, the six cylinder pressures and the dig events, collected message by message (so a reader
    that walks the file for other topics takes them in the same pass)."""

    def __init__(self, path: str | Path):
        self.path = path
        self.pres_topics = {topic: f"{c}/{s}" for topic, (c, s) in PRESSURE_TOPICS.items()}
        self.js = JointStateRows(path)
        self.pt: dict[str, list] = {k: [] for k in self.pres_topics.values()}
        self.pv: dict[str, list] = {k: [] for k in self.pres_topics.values()}
        self.events: list[tuple[float, int, str]] = []

    @property
    def topics(self) -> set[str]:
        return {JOINT_STATES, DIG_EVENTS, *self.pres_topics}

    def add(self, m: Stamped) -> None:
        if m.topic == JOINT_STATES:
            self.js.add(m)
        elif m.topic == DIG_EVENTS:
            self.events.append((m.t, int(m.msg.index), str(m.msg.phase)))
        elif m.topic in self.pres_topics:
            k = self.pres_topics[m.topic]
            self.pt[k].append(m.t)
            self.pv[k].append(m.msg.fluid_pressure)

    def proprio(self, require_pressures: bool = True) -> Proprio:
        """The streams as a Proprio; no joint states (or, if required, a pressure topic) is a RecordingError."""
        if not self.js.rows:
            raise RecordingError(f"{self.path}: topic {JOINT_STATES} is missing or empty")
        if require_pressures:
            for topic, k in self.pres_topics.items():
                if not self.pv[k]:
                    raise RecordingError(f"{self.path}: topic {topic} is missing or empty")
        have = [k for k in self.pres_topics.values() if self.pv[k]]
        return self.js.proprio(pressure_t={k: np.asarray(self.pt[k]) for k in have},
                               pressure={k: np.asarray(self.pv[k]) for k in have}, events=self.events)


HINGE_TOL = 1e-3        # a hinge link's turn off its axis (the quaternion's off-axis part) beyond which it is no hinge
HOUSE_TILT_TOL = 0.05   # the house's (~5.7 deg of tilt: a machine standing on uneven ground still swings about z)
MAX_GAP_S = 0.25        # s: a link pose farther than this from its link's samples is not interpolated


def link_angles(quats: np.ndarray, axis: np.ndarray, tol: float = HINGE_TOL) -> np.ndarray:
    """(N,) angles rad in [-pi, pi] of (N,4) quaternions (wxyz) that turn about `axis` (unit 3-vector); NaN where
    a quaternion is not finite, not unit, or turns off the axis by more than tol (its off-axis part)."""
    q = np.asarray(quats, float)
    q = np.where(q[:, :1] < 0, -q, q)  # q and -q are one turn: w >= 0 puts the angle in [-pi, pi]
    ax = np.asarray(axis, float)
    n = np.linalg.norm(q, axis=1)
    along = q[:, 1:] @ ax
    off = np.linalg.norm(q[:, 1:] - along[:, None] * ax, axis=1)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(n) & (np.abs(n - 1.0) < 1e-3) & (off < tol)
    return np.where(ok, 2.0 * np.arctan2(np.where(ok, along, 0.0), np.where(ok, q[:, 0], 1.0)), np.nan)


class LinkTfRows:
    """The machine's link chain on /tf (contract.LINKS, each under the one before, the house under `world`),
    collected transform by transform: a rig's robot_state_publisher output, for posing the machine where the
    joint states are missing. Only the rotations are read: the machine model stands where its description
    puts its base."""

    def __init__(self, path: str | Path):
        self.path = path
        self.parent = dict(zip(LINKS, (WORLD,) + LINKS[:-1]))
        self.t: dict[str, list] = {k: [] for k in LINKS}
        self.q: dict[str, list] = {k: [] for k in LINKS}

    def add(self, m: Stamped) -> None:
        for tf in m.msg.transforms:
            child = tf.child_frame_id
            if child not in self.parent:
                continue
            if tf.header.frame_id != self.parent[child]:
                raise RecordingError(f"{self.path}: {TF}: {child} is given in '{tf.header.frame_id}', expected "
                                     f"'{self.parent[child]}' (the link chain {WORLD} -> {' -> '.join(LINKS)})")
            r = tf.transform.rotation
            self.t[child].append(m.t)
            self.q[child].append((r.w, r.x, r.y, r.z))

    def _series(self, k: str, axis: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
        """(stamps s, increasing and unique: the last of equal stamps; unwrapped angles rad) of one link."""
        if not self.t[k]:
            raise RecordingError(f"{self.path}: {TF}: no transform of the link '{k}'")
        a = link_angles(np.asarray(self.q[k]), axis, tol)
        if np.isnan(a).mean() > 0.5:
            raise RecordingError(f"{self.path}: {TF}: the link '{k}' does not turn about its axis "
                                 f"{axis.tolist()} of '{self.parent[k]}'")
        t = np.asarray(self.t[k], float)
        ok = np.isfinite(a) & np.isfinite(t)
        t, a = t[ok], a[ok]
        o = np.argsort(t, kind="stable")
        t, a = t[o], a[o]
        last = np.append(np.diff(t) > 0, True)
        return t[last], np.unwrap(a[last])

    def joints(self, lk) -> tuple[Proprio, int]:
        """(the chain as joint states at the house's stamps: swing rad, the house about z, and the strokes m of
        the hinge angles through lk, a Linkage; how many stamps were left out). Left out: stamps outside the span
        every link covers, or farther than MAX_GAP_S from a link's samples, and poses outside the joints' or the
        cylinders' ranges (lk.within_limits). A missing link, or one that turns about another axis, or no pose
        left, is a one-line RecordingError."""
        axes = {LINKS[0]: np.array([0.0, 0.0, 1.0]), **{k: np.asarray(HINGE_AXIS, float) for k in LINKS[1:]}}
        series = {k: self._series(k, axes[k], HOUSE_TILT_TOL if k == LINKS[0] else HINGE_TOL) for k in LINKS}
        t, swing = series[LINKS[0]]
        keep = np.ones(len(t), bool)
        q = []
        for k in LINKS[1:]:
            tk, ak = series[k]
            j = np.clip(np.searchsorted(tk, t), 1, max(len(tk) - 1, 1))
            lo, hi = tk[j - 1], tk[np.minimum(j, len(tk) - 1)]
            inside = (t >= tk[0]) & (t <= tk[-1])
            keep &= inside & ((hi - lo <= MAX_GAP_S) | (np.minimum(np.abs(t - lo), np.abs(t - hi)) < 1e-9))
            q.append(np.interp(t, tk, ak))
        q = np.stack(q, axis=1)
        keep &= lk.within_limits(q)
        if not keep.any():
            raise RecordingError(f"{self.path}: {TF}: no link pose lies within the machine's joint and cylinder "
                                 f"ranges at a stamp every link covers")
        return Proprio(t[keep], swing[keep], lk.strokes(q[keep])), int((~keep).sum())


def load_proprio(path: str | Path) -> Proprio:
    """Joint states, the six cylinder pressures and dig events of a recording."""
    rows = ProprioRows(path)
    for m in iter_messages(path, rows.topics):
        rows.add(m)
    return rows.proprio()
