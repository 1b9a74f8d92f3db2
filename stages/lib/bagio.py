"""Opening ROS bags and reading the messages a stage needs, on the robot clock.

An episode is several bags (one per recording PC), each with its own clock offset.
`Recording` opens them together, resolves topic names across them (relative or absolute,
several connections), and reads time windows so that a 40 GB recording is touched only
where the stages look. `TfBuffer` interpolates /tf and composes frame chains.

Every expected failure (missing file or topic, truncated or corrupt bag, undecodable
message) becomes a `StageError` that names the context (episode), the file and the topic.
"""

from __future__ import annotations

import difflib
import functools
import heapq
import struct
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag1.reader import decompressors as ROS1_DECOMPRESSORS
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from scipy.spatial.transform import Rotation

from doughbuild.stage import StageError

# Types for bags that carry no (or unparsable) message definitions. rosbags' Noetic store
# has neither tf message; both are a list of TransformStamped.
TF_TYPES = ("tf/msg/tfMessage", "tf2_msgs/msg/TFMessage")
ROS1_STORE = get_typestore(Stores.ROS1_NOETIC)
for _tf_type in TF_TYPES:
    ROS1_STORE.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", _tf_type))
ROS2_STORE = get_typestore(Stores.ROS2_HUMBLE)
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
# The key-frame pass reads robot-state messages by the thousand; rosbags' generic
# deserializer builds ~10 objects per transform and costs several times the read itself.
# So ROS1 tf and JointState messages are parsed directly from their wire format, a whole
# batch at a time (messages from one publisher share one byte layout).
_U32 = struct.Struct("<I")
_POSE = struct.Struct("<7d")      # geometry_msgs/Transform: translation xyz, rotation xyzw

# tf2 refuses to extrapolate; we allow this much past the first/last sample, which covers
# a robot-state stream starting a few samples before /tf does.
TF_EXTRAPOLATION_S = 0.1


@dataclass(frozen=True)
class Message:
    time: float     # bag record time on the robot clock, s
    stamp: float    # header stamp on the robot clock, s (the record time if there is no stamp)
    msg: object
    topic: str
    bag: str


def context_of(partition: dict | None) -> str:
    """How errors name the partition: the episode (and state) or the session."""
    p = partition or {}
    parts = [f"{k} {p[k]!r}" for k in ("session", "episode", "state") if p.get(k) is not None]
    return ", ".join(parts) if parts else "recording"


def bag_path(path: str | Path) -> Path:
    """The path rosbags opens: a ROS1 .bag file, or a ROS2 bag's directory (given it or a file in it)."""
    p = Path(path)
    if p.is_file() and p.suffix != ".bag":
        return p.parent
    return p


def _ros1_index_pos(path: Path) -> int | None:
    """The index position in a ROS1 bag header, read directly, to explain truncation."""
    try:
        with path.open("rb") as f:
            if f.readline() != b"#ROSBAG V2.0\n":
                return None
            (hlen,) = struct.unpack("<I", f.read(4))
            header, i = f.read(hlen), 0
            while i + 4 <= len(header):
                (flen,) = struct.unpack_from("<I", header, i)
                name, _, value = header[i + 4:i + 4 + flen].partition(b"=")
                if name == b"index_pos" and len(value) == 8:
                    return struct.unpack("<Q", value)[0]
                i += 4 + flen
    except (OSError, struct.error):
        return None
    return None


def _ros1_string(buf, o: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, o)
    end = o + 4 + n
    if end > len(buf):
        raise ValueError(f"a string at byte {o} runs past the end of the {len(buf)}-byte message")
    return bytes(buf[o + 4:end]).decode(), end


def _ros1_array(buf, o: int, itemsize: int) -> tuple[int, int]:
    """(count, end) of a length-prefixed array starting at byte o."""
    (n,) = _U32.unpack_from(buf, o)
    if o + 4 + n * itemsize > len(buf):
        raise ValueError(f"an array at byte {o} runs past the end of the {len(buf)}-byte message")
    return n, o + 4 + n * itemsize


def _tf_layout(raw) -> tuple[list, list]:
    """Frame pairs with the byte offsets of their stamp and pose in a ROS1 tf/tfMessage or
    tf2_msgs/TFMessage (one layout for both), and the byte ranges that vary between messages."""
    n, o = _U32.unpack_from(raw, 0)[0], 4
    fields, variable = [], []
    for _ in range(n):
        parent, end = _ros1_string(raw, o + 12)
        child, pose = _ros1_string(raw, end)
        fields.append((parent, child, o + 4, pose))
        variable += [(o, o + 12), (pose, pose + _POSE.size)]
        o = pose + _POSE.size
    if o > len(raw):
        raise ValueError(f"the last transform runs past the end of the {len(raw)}-byte message")
    return fields, variable


def _joint_state_layout(raw) -> tuple[tuple, list]:
    """(names, position offset, position count) of a ROS1 sensor_msgs/JointState, and its
    varying byte ranges."""
    _, o = _ros1_string(raw, 12)          # frame_id
    (n,), o = _U32.unpack_from(raw, o), o + 4
    names = []
    for _ in range(n):
        name, o = _ros1_string(raw, o)
        names.append(name)
    variable, position = [(0, 12)], o + 4
    count, _ = _ros1_array(raw, o, 8)
    for _ in range(3):                     # position, velocity, effort
        _, end = _ros1_array(raw, o, 8)
        variable.append((o + 4, end))
        o = end
    return (tuple(names), position, count), variable


def _uniform_groups(raws: list, layout):
    """Split messages into groups that share one layout: same length and same bytes outside
    the varying ranges (stamps, values). Yields (layout, (M, L) uint8 rows, indices)."""
    by_length = defaultdict(list)
    for i, r in enumerate(raws):
        by_length[len(r)].append(i)
    todo = list(by_length.values())
    while todo:
        idx = np.asarray(todo.pop())
        info, variable = layout(raws[idx[0]])
        rows = np.frombuffer(b"".join(raws[i] for i in idx), np.uint8).reshape(len(idx), -1)
        fixed = np.ones(rows.shape[1], bool)
        for a, b in variable:
            fixed[a:b] = False
        same = (rows[:, fixed] == rows[0, fixed]).all(axis=1)
        yield info, rows[same], idx[same]
        if not same.all():
            todo.append(list(idx[~same]))


def _column(rows: np.ndarray, at: int, dtype: str, count: int) -> np.ndarray:
    return np.ascontiguousarray(rows[:, at:at + np.dtype(dtype).itemsize * count]).view(dtype)


def _stamps(rows: np.ndarray, at: int, record: np.ndarray, offset: float) -> np.ndarray:
    """Header stamps on the robot clock; a zero stamp means "unknown": the record time stands in."""
    sec_nsec = _column(rows, at, "<u4", 2).astype(np.float64)
    stamp = sec_nsec[:, 0] + sec_nsec[:, 1] * 1e-9 + offset
    return np.where(sec_nsec.any(axis=1), stamp, record)


def ros1_tf_samples(raws: list, record: np.ndarray, offset: float) -> list[tuple]:
    """(parent, child, stamps (M,), poses (M, 7): x y z qx qy qz qw) per frame pair in ROS1 tf messages."""
    out = []
    for fields, rows, idx in _uniform_groups(raws, _tf_layout):
        for parent, child, stamp, pose in fields:
            out.append((parent, child, _stamps(rows, stamp, record[idx], offset), _column(rows, pose, "<f8", 7)))
    return out


def ros1_joint_samples(raws: list, record: np.ndarray, offset: float) -> list[tuple]:
    """(names, stamps (M,), positions (M, P)) per layout in ROS1 JointState messages (P is
    normally the number of names, but publishers may leave positions empty)."""
    out = []
    for (names, position, count), rows, idx in _uniform_groups(raws, _joint_state_layout):
        out.append((names, _stamps(rows, 4, record[idx], offset), _column(rows, position, "<f8", count)))
    return out


def _normal_topic(topic: str) -> str:
    # Bags may record relative names; 'cam1/x' and '/cam1/x' are the same topic to us.
    return topic.strip("/")


class BagFile:
    """One bag (ROS1 file or ROS2 directory) opened for reading, with its clock offset."""

    def __init__(self, path: str | Path, offset: float = 0.0, context: str = ""):
        self.path = bag_path(path)
        self.ros1 = self.path.suffix == ".bag"
        self.offset = float(offset)
        self.context = context
        self.fallback: str | None = None   # why the Noetic typestore replaced the bag's own types
        self._reader = None
        self._deserialize: Callable[[bytes, str], object] | None = None

    def where(self) -> str:
        return f"{self.context}: bag {self.path}" if self.context else f"bag {self.path}"

    def __enter__(self) -> BagFile:
        if not self.path.exists():
            raise StageError(f"{self.where()}: file does not exist")
        if not self.ros1:
            try:
                reader = AnyReader([self.path], default_typestore=ROS2_STORE)
                reader.open()
            except Exception as e:
                raise StageError(f"{self.where()}: cannot open ROS2 bag ({type(e).__name__}: {e})") from None
            self._reader, self._deserialize = reader, reader.deserialize
            return self
        # ROS1: what AnyReader does, with the parsed types cached, because every state of an
        # episode reopens its bags and parsing the definitions is most of an open's cost.
        # rosbags reports damage as its own errors but also as raw UnicodeDecodeError,
        # AssertionError or struct.error from header parsing, hence the broad catches.
        reader = Reader1(self.path)
        try:
            reader.open()
        except Exception as e:
            raise StageError(f"{self.where()}: {self._diagnose(e)}") from None
        definitions = tuple(sorted({(c.msgtype, c.msgdef.data, c.digest) for c in reader.connections if c.msgdef.data}))
        store = ROS1_STORE
        if definitions:
            try:
                store = _ros1_typestore(definitions)
            except Exception as e:   # very old or damaged definitions: the Noetic types decode the same bytes
                self.fallback = f"{type(e).__name__}: {e}"
        self._reader, self._deserialize = reader, store.deserialize_ros1
        return self

    def __exit__(self, *exc) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def _diagnose(self, err: Exception) -> str:
        size = self.path.stat().st_size
        index_pos = _ros1_index_pos(self.path)
        if size == 0:
            return "the file is empty (0 bytes); expected a ROS1 bag"
        if index_pos == 0:
            return (f"the bag has no index (recording interrupted?); run `rosbag reindex {self.path.name}`"
                    f" ({err})")
        if index_pos is not None and index_pos >= size:
            return (f"the bag is truncated: it is {size} bytes but its index should start at byte "
                    f"{index_pos}; copy it again or run `rosbag reindex` ({err})")
        at = f", index at byte {index_pos} of {size}" if index_pos else f", {size} bytes"
        return f"not a readable ROS1 bag ({type(err).__name__}: {err}{at})"

    @property
    def connections(self):
        return self._reader.connections

    @property
    def time_range(self) -> tuple[float, float] | None:
        """(first, last) record time on the robot clock, or None for a bag without messages."""
        r = self._reader
        if not r.message_count:
            return None
        return r.start_time * 1e-9 + self.offset, (r.end_time - 1) * 1e-9 + self.offset

    def compression(self) -> list[str]:
        if not self.ros1:
            sub = self._reader.readers[0]
            return [f"{sub.compression_mode}:{sub.compression_format}"] if sub.compression_mode else ["none"]
        names = {id(f): n for n, f in ROS1_DECOMPRESSORS.items()}
        return sorted({names.get(id(c.decompressor), "?") for c in self._reader.chunks.values()})

    def deserialize(self, raw, conn) -> object:
        try:
            return self._deserialize(raw, conn.msgtype)
        except Exception as e:  # rosbags raises several types for bad bytes or unknown types
            raise StageError(f"{self.where()}: topic {conn.topic}: cannot decode a {conn.msgtype} "
                             f"message ({type(e).__name__}: {e})") from None

    def _check_type(self, conn, expected: tuple[str, ...]) -> None:
        if conn.msgtype not in expected:
            raise StageError(f"{self.where()}: topic {conn.topic} has type {conn.msgtype}; expected {' or '.join(expected)}")

    def _fast(self, parse, raws, record, conn):
        try:
            return parse(raws, record, self.offset)
        except (struct.error, ValueError, UnicodeDecodeError) as e:
            raise StageError(f"{self.where()}: topic {conn.topic}: cannot decode a {conn.msgtype} message "
                             f"({type(e).__name__}: {e})") from None

    def tf_samples(self, conn, raws: list, record: np.ndarray) -> list[tuple]:
        """`ros1_tf_samples` of a batch of tf messages, from either bag format."""
        self._check_type(conn, TF_TYPES)
        if self.ros1:
            return self._fast(ros1_tf_samples, raws, record, conn)
        rows = defaultdict(list)
        for raw, t in zip(raws, record):
            for tr in self.deserialize(raw, conn).transforms:
                tt, q = tr.transform.translation, tr.transform.rotation
                rows[tr.header.frame_id, tr.child_frame_id].append(
                    (stamp_of(tr, t, self.offset), tt.x, tt.y, tt.z, q.x, q.y, q.z, q.w))
        return [(p, c, np.array(v)[:, 0], np.array(v)[:, 1:]) for (p, c), v in rows.items()]

    def joint_samples(self, conn, raws: list, record: np.ndarray) -> list[tuple]:
        """`ros1_joint_samples` of a batch of JointState messages, from either bag format."""
        self._check_type(conn, (JOINT_STATE_TYPE,))
        if self.ros1:
            return self._fast(ros1_joint_samples, raws, record, conn)
        groups = defaultdict(list)
        for raw, t in zip(raws, record):
            msg = self.deserialize(raw, conn)
            groups[tuple(msg.name), len(msg.position)].append((stamp_of(msg, t, self.offset), *msg.position))
        return [(names, np.array(v)[:, 0], np.array(v)[:, 1:]) for (names, _), v in groups.items()]

    def raw_messages(self, conns, start: float | None = None, stop: float | None = None):
        """(connection, record time on the robot clock, raw bytes) in [start, stop) robot-clock seconds."""
        ns = lambda t: None if t is None else int(round((t - self.offset) * 1e9))  # noqa: E731
        it = self._reader.messages(connections=conns, start=ns(start), stop=ns(stop))
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except Exception as e:  # corrupt chunk data surfaces as reader, lz4, bz2 or struct errors
                topics = sorted({c.topic for c in conns})
                raise StageError(f"{self.where()}: corrupt data while reading {topics} "
                                 f"({type(e).__name__}: {e})") from None
            yield conn, t * 1e-9 + self.offset, raw


@functools.lru_cache(maxsize=32)
def _ros1_typestore(definitions: tuple[tuple[str, str, str], ...]):
    """A typestore of a ROS1 bag's embedded (msgtype, definition, md5sum)s, checked as AnyReader checks them."""
    types = {}
    for msgtype, msgdef, _ in definitions:
        types.update(get_types_from_msg(msgdef, msgtype))
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    for msgtype, _, md5 in definitions:
        if md5 and store.generate_msgdef(msgtype)[1] != md5:
            raise ValueError(f"message type {msgtype!r} does not match its md5sum {md5}")
    return store


def stamp_of(msg, fallback: float, offset: float) -> float:
    """Header stamp on the robot clock; messages without a header (or a zero stamp) use `fallback`."""
    header = getattr(msg, "header", None)
    if header is None or (header.stamp.sec == 0 and header.stamp.nanosec == 0):
        return fallback
    return header.stamp.sec + header.stamp.nanosec * 1e-9 + offset


class Recording:
    """Several bags of one episode (or session recording), read together on the robot clock."""

    def __init__(self, paths: list[str], clock_offset: Callable[[str], float], context: str):
        unique = list(dict.fromkeys(bag_path(p) for p in paths))
        if not unique:
            raise StageError(f"{context}: no bag files given")
        self.context = context
        self.bags = [BagFile(p, clock_offset(str(p)), context) for p in unique]

    def __enter__(self) -> Recording:
        opened = []
        try:
            for b in self.bags:
                opened.append(b.__enter__())
        except BaseException:
            for b in opened:
                b.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        for b in self.bags:
            b.__exit__()

    def names(self) -> list[str]:
        return [b.path.name for b in self.bags]

    def topic_types(self) -> dict[str, set[str]]:
        out: dict[str, set[str]] = defaultdict(set)
        for b in self.bags:
            for c in b.connections:
                out[c.topic].add(c.msgtype)
        return dict(out)

    def has(self, topic: str) -> bool:
        return any(_normal_topic(c.topic) == _normal_topic(topic) for b in self.bags for c in b.connections)

    def find(self, topic: str) -> list[tuple[BagFile, list]]:
        """The connections of `topic` in each bag that has it; a StageError listing what exists if none does."""
        key = _normal_topic(topic)
        found = [(b, cs) for b in self.bags if (cs := [c for c in b.connections if _normal_topic(c.topic) == key])]
        if found:
            return found
        types = self.topic_types()
        if not types:
            raise StageError(f"{self.context}: topic {topic!r} not found: the bags {self.names()} hold no messages at all")
        listing = ", ".join(f"{t} [{'|'.join(sorted(ty))}]" for t, ty in sorted(types.items()))
        near = difflib.get_close_matches(topic, list(types), n=1)
        hint = f"; did you mean {near[0]!r}?" if near else "."
        raise StageError(f"{self.context}: topic {topic!r} is in none of the bags {self.names()}{hint} "
                         f"They have: {listing}")

    def raw(self, topic: str, start: float | None = None, stop: float | None = None):
        """(bag, connection, record time, raw bytes) of `topic` in [start, stop) (robot clock), in time order."""
        def tagged(bag, conns):
            for c, t, raw in bag.raw_messages(conns, start, stop):
                yield bag, c, t, raw
        yield from heapq.merge(*(tagged(b, cs) for b, cs in self.find(topic)), key=lambda m: m[2])

    def read(self, topic: str, start: float | None = None, stop: float | None = None) -> Iterator[Message]:
        """Decoded messages of `topic` with record time in [start, stop) (robot clock), in time order."""
        for bag, conn, t, raw in self.raw(topic, start, stop):
            msg = bag.deserialize(raw, conn)
            yield Message(t, stamp_of(msg, t, bag.offset), msg, conn.topic, str(bag.path))

    def batches(self, topics: list[str], start: float | None = None, stop: float | None = None):
        """(topic as asked, bag, connection, record times (M,), raw messages) per bag, topic and
        message type, in [start, stop): for the robot-state decoders, which take whole batches.
        One pass per bag reads all the topics, so chunks they share are decompressed once."""
        wanted = {t: self.find(t) for t in topics}
        for bag in self.bags:
            asked = {id(c): t for t, found in wanted.items() for b, cs in found if b is bag for c in cs}
            conns = [c for c in bag.connections if id(c) in asked]
            groups = defaultdict(lambda: ([], []))
            for conn, t, raw in bag.raw_messages(conns, start, stop) if conns else ():
                record, raws = groups[asked[id(conn)], conn.msgtype]
                record.append(t)
                raws.append(raw)
            for (topic, msgtype), (record, raws) in groups.items():
                conn = next(c for c in conns if asked[id(c)] == topic and c.msgtype == msgtype)
                yield topic, bag, conn, np.array(record), raws

    def first(self, topic: str) -> Message:
        for m in self.read(topic):
            return m
        raise StageError(f"{self.context}: topic {topic!r} has no messages in {self.names()}")

    def time_range(self) -> tuple[float, float]:
        """The span all bags cover together (robot clock), e.g. to pick the middle of a recording."""
        ranges = [r for b in self.bags if (r := b.time_range) is not None]
        if not ranges:
            raise StageError(f"{self.context}: the bags {self.names()} hold no messages")
        return max(r[0] for r in ranges), min(r[1] for r in ranges)


class TfBuffer:
    """/tf and /tf_static samples, interpolated in time (lerp + slerp) and composed along the tree.

    A transform with parent P and child C maps points in C to P; `lookup(P, C, t)` returns
    that 4x4 (P <- C), composing the edges between the two frames.
    """

    def __init__(self, context: str):
        self.context = context
        self._samples: dict[str, list] = defaultdict(list)   # child -> [(M, 8) t, x, y, z, qx, qy, qz, qw]
        self._parent: dict[str, str] = {}
        self._static: set[str] = set()
        self._tracks: dict[str, tuple] = {}

    def read(self, rec: Recording, topic: str, static: bool, start=None, stop=None) -> None:
        """Add the tf messages of `topic` recorded in [start, stop)."""
        for _, bag, conn, record, raws in rec.batches([topic], start, stop):
            self.add(bag, conn, record, raws, static)

    def add(self, bag: BagFile, conn, record: np.ndarray, raws: list, static: bool) -> None:
        """Add a batch of tf/tfMessage or tf2_msgs/TFMessage messages (see Recording.batches)."""
        for parent, child, stamps, poses in bag.tf_samples(conn, raws, record):
            parent, child = parent.lstrip("/"), child.lstrip("/")
            known = self._parent.setdefault(child, parent)
            if known != parent:
                raise StageError(f"{self.context}: bag {bag.path}: tf frame {child!r} has two parents, "
                                 f"{known!r} and {parent!r}")
            self._samples[child].append(np.column_stack([stamps, poses]))
            if static:
                self._static.add(child)
            self._tracks.pop(child, None)

    def frames(self) -> list[str]:
        return sorted(set(self._parent) | set(self._parent.values()))

    def _track(self, child: str):
        """(times, translations, unit quaternions) of one edge, sorted, one sample per stamp."""
        if child not in self._tracks:
            a = np.concatenate(self._samples[child])
            a = a[np.argsort(a[:, 0], kind="stable")]
            if child in self._static:
                a = a[-1:]   # latched static transforms: the newest publication holds
            a = a[np.append(np.diff(a[:, 0]) > 0, True)]   # a repeated stamp keeps its last sample
            norm = np.linalg.norm(a[:, 4:8], axis=1, keepdims=True)
            if (norm < 0.5).any():
                raise StageError(f"{self.context}: tf {self._parent[child]} -> {child} has a zero-length quaternion")
            self._tracks[child] = (a[:, 0], a[:, 1:4], a[:, 4:8] / norm)
        return self._tracks[child]

    def _edge(self, child: str, times: np.ndarray) -> np.ndarray:
        """(N, 4, 4) parent <- child at `times`."""
        ts, xyz, quat = self._track(child)
        if child in self._static or len(ts) == 1:
            q, p = np.broadcast_to(quat[0], (len(times), 4)), np.broadcast_to(xyz[0], (len(times), 3))
        else:
            lo, hi = ts[0] - TF_EXTRAPOLATION_S, ts[-1] + TF_EXTRAPOLATION_S
            if len(times) and (times.min() < lo or times.max() > hi):
                bad = times[(times < lo) | (times > hi)][0]
                raise StageError(f"{self.context}: no tf {self._parent[child]} -> {child} at t={bad:.3f}: "
                                 f"/tf has it only for {ts[0]:.3f}..{ts[-1]:.3f} (robot clock)")
            t = np.clip(times, ts[0], ts[-1])
            i = np.clip(np.searchsorted(ts, t, side="right"), 1, len(ts) - 1)
            alpha = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
            q = slerp(quat[i - 1], quat[i], alpha)
            p = xyz[i - 1] + alpha[:, None] * (xyz[i] - xyz[i - 1])
        out = np.zeros((len(times), 4, 4))
        out[:, :3, :3] = Rotation.from_quat(q).as_matrix()
        out[:, :3, 3] = p
        out[:, 3, 3] = 1.0
        return out

    def _chain(self, frame: str) -> list[str]:
        if frame not in self._parent and frame not in self._parent.values():
            raise StageError(f"{self.context}: tf has no frame {frame!r}; it has {self.frames()}")
        chain = [frame]
        while chain[-1] in self._parent:
            chain.append(self._parent[chain[-1]])
            if len(chain) > len(self._parent) + 1:
                raise StageError(f"{self.context}: tf has a cycle through {chain}")
        return chain

    def _from_ancestor(self, chain: list[str], times: np.ndarray) -> np.ndarray:
        """ancestor <- chain[0], for chain = [frame, parent, ..., ancestor]."""
        m = np.broadcast_to(np.eye(4), (len(times), 4, 4)).copy()
        for child in reversed(chain[:-1]):
            m = m @ self._edge(child, times)
        return m

    def lookup(self, target: str, source: str, times) -> np.ndarray:
        """(N, 4, 4) target <- source at each robot-clock time (or (4, 4) for a scalar time)."""
        scalar = np.ndim(times) == 0
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        cs, ct = self._chain(source), self._chain(target)
        common = next((f for f in cs if f in ct), None)
        if common is None:
            raise StageError(f"{self.context}: tf frames {target!r} and {source!r} are not connected "
                             f"({target} chain {ct}, {source} chain {cs})")
        a = self._from_ancestor(cs[:cs.index(common) + 1], times)
        b = self._from_ancestor(ct[:ct.index(common) + 1], times)
        out = invert(b) @ a
        return out[0] if scalar else out


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (N, 4) at fractions alpha (N,), shortest arc."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-9                       # (nearly) equal rotations: lerp is exact enough
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1 - alpha, np.sin((1 - alpha) * theta) / safe)
    w1 = np.where(near, alpha, np.sin(alpha * theta) / safe)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def invert(m: np.ndarray) -> np.ndarray:
    """Inverse of rigid 4x4 transforms (..., 4, 4)."""
    out = np.zeros_like(m)
    rt = np.swapaxes(m[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ m[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def bag_summary(path: str | Path) -> dict:
    """Topics, types, message counts, connections, time range and compression of one bag."""
    with BagFile(path) as bag:
        topics = defaultdict(lambda: {"types": set(), "messages": 0, "connections": 0})
        for c in bag.connections:
            t = topics[c.topic]
            t["types"].add(c.msgtype)
            t["messages"] += c.msgcount
            t["connections"] += 1
        span = bag.time_range
        return {
            "path": str(bag.path),
            "format": "rosbag1" if bag.ros1 else "rosbag2",
            "compression": bag.compression(),
            "messages": sum(t["messages"] for t in topics.values()),
            "start": span[0] if span else None,
            "end": span[1] if span else None,
            "duration": span[1] - span[0] if span else 0.0,
            "typestore_fallback": bag.fallback,
            "topics": [{"topic": name, "types": sorted(t["types"]), "messages": t["messages"],
                        "connections": t["connections"]} for name, t in sorted(topics.items())],
        }
