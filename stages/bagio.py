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
from scipy.spatial.transform import Rotation, Slerp

from stages.errors import StageError

# Types for bags that carry no (or unparsable) message definitions. rosbags' Noetic store
# has neither tf message; both are a list of TransformStamped.
ROS1_STORE = get_typestore(Stores.ROS1_NOETIC)
for _tf_type in ("tf/msg/tfMessage", "tf2_msgs/msg/TFMessage"):
    ROS1_STORE.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", _tf_type))
ROS2_STORE = get_typestore(Stores.ROS2_HUMBLE)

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
    offset: float   # the bag's clock offset, for stamps nested inside the message (tf)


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


def _normal_topic(topic: str) -> str:
    # Bags may record relative names; 'cam1/x' and '/cam1/x' are the same topic to us.
    return topic.strip("/")


class BagFile:
    """One bag (ROS1 file or ROS2 directory) opened for reading, with its clock offset."""

    def __init__(self, path: str | Path, offset: float = 0.0, context: str = ""):
        self.path = bag_path(path)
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
        ros1 = self.path.suffix == ".bag"
        # rosbags reports damage as its own errors but also as raw UnicodeDecodeError,
        # AssertionError or struct.error from header parsing, hence the broad catches.
        try:
            reader = AnyReader([self.path], default_typestore=ROS1_STORE if ros1 else ROS2_STORE)
            reader.open()
            self._reader, self._deserialize = reader, reader.deserialize
            return self
        except Exception as e:
            if not ros1:
                raise StageError(f"{self.where()}: cannot open ROS2 bag ({type(e).__name__}: {e})") from None
            why = f"{type(e).__name__}: {e}"
        # AnyReader could not build the bag's own types (very old or damaged definitions),
        # or the file itself is bad: the plain ROS1 reader tells the two apart.
        reader = Reader1(self.path)
        try:
            reader.open()
        except Exception as e:
            raise StageError(f"{self.where()}: {self._diagnose(e)}") from None
        self._reader, self.fallback = reader, why
        self._deserialize = ROS1_STORE.deserialize_ros1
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
        if self.path.suffix != ".bag":
            sub = self._reader.readers[0]
            return [f"{sub.compression_mode}:{sub.compression_format}"] if sub.compression_mode else ["none"]
        readers = [self._reader] if self.fallback else self._reader.readers
        names = {id(f): n for n, f in ROS1_DECOMPRESSORS.items()}
        return sorted({names.get(id(c.decompressor), "?") for r in readers for c in r.chunks.values()})

    def deserialize(self, raw, conn) -> object:
        try:
            return self._deserialize(raw, conn.msgtype)
        except Exception as e:  # rosbags raises several types for bad bytes or unknown types
            raise StageError(f"{self.where()}: topic {conn.topic}: cannot decode a {conn.msgtype} "
                             f"message ({type(e).__name__}: {e})") from None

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
        hint = f"; did you mean {near[0]!r}?" if near else ""
        raise StageError(f"{self.context}: topic {topic!r} is in none of the bags {self.names()}{hint} "
                         f"They have: {listing}")

    def read(self, topic: str, start: float | None = None, stop: float | None = None) -> Iterator[Message]:
        """Decoded messages of `topic` with record time in [start, stop) (robot clock), in time order."""
        streams = [self._decoded(b, cs, start, stop) for b, cs in self.find(topic)]
        yield from heapq.merge(*streams, key=lambda m: m.time)

    def _decoded(self, bag: BagFile, conns, start, stop) -> Iterator[Message]:
        for conn, t, raw in bag.raw_messages(conns, start, stop):
            msg = bag.deserialize(raw, conn)
            yield Message(t, stamp_of(msg, t, bag.offset), msg, conn.topic, str(bag.path), bag.offset)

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
        self._samples: dict[str, list] = defaultdict(list)   # child -> [(t, x, y, z, qx, qy, qz, qw)]
        self._parent: dict[str, str] = {}
        self._static: set[str] = set()
        self._tracks: dict[str, tuple] = {}

    def add(self, m: Message, static: bool = False) -> None:
        """Add a tf/tfMessage or tf2_msgs/TFMessage."""
        for tr in m.msg.transforms:
            parent, child = tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/")
            known = self._parent.setdefault(child, parent)
            if known != parent:
                raise StageError(f"{self.context}: bag {m.bag}: tf frame {child!r} has two parents, "
                                 f"{known!r} and {parent!r}")
            t, q = tr.transform.translation, tr.transform.rotation
            self._samples[child].append((stamp_of(tr, m.time, m.offset), t.x, t.y, t.z, q.x, q.y, q.z, q.w))
            if static:
                self._static.add(child)
            self._tracks.pop(child, None)

    def read(self, rec: Recording, topic: str, static: bool, start=None, stop=None) -> None:
        for m in rec.read(topic, start, stop):
            self.add(m, static)

    def frames(self) -> list[str]:
        return sorted(set(self._parent) | set(self._parent.values()))

    def _track(self, child: str):
        if child not in self._tracks:
            a = np.array(self._samples[child], dtype=np.float64)
            a = a[np.argsort(a[:, 0], kind="stable")]
            if child in self._static:
                a = a[-1:]   # latched static transforms: the newest publication holds
            # Repeated stamps (two publishers, re-sent static) keep the last; Slerp needs strictly increasing times.
            keep = np.append(np.diff(a[:, 0]) > 0, True)
            a = a[keep]
            if (np.linalg.norm(a[:, 4:8], axis=1) < 0.5).any():
                raise StageError(f"{self.context}: tf {self._parent[child]} -> {child} has a zero-length quaternion")
            rot = Rotation.from_quat(a[:, 4:8])
            self._tracks[child] = (a[:, 0], a[:, 1:4], rot, Slerp(a[:, 0], rot) if len(a) > 1 else None)
        return self._tracks[child]

    def _edge(self, child: str, times: np.ndarray) -> np.ndarray:
        """(N, 4, 4) parent <- child at `times`."""
        ts, xyz, rot, slerp = self._track(child)
        out = np.zeros((len(times), 4, 4))
        out[:, 3, 3] = 1.0
        if child in self._static:
            out[:, :3, :3], out[:, :3, 3] = rot.as_matrix()[0], xyz[0]
            return out
        lo, hi = ts[0] - TF_EXTRAPOLATION_S, ts[-1] + TF_EXTRAPOLATION_S
        if len(times) and (times.min() < lo or times.max() > hi):
            bad = times[(times < lo) | (times > hi)][0]
            raise StageError(f"{self.context}: no tf {self._parent[child]} -> {child} at t={bad:.3f}: "
                             f"/tf has it only for {ts[0]:.3f}..{ts[-1]:.3f} (robot clock)")
        t = np.clip(times, ts[0], ts[-1])
        if slerp is None:
            out[:, :3, :3], out[:, :3, 3] = rot.as_matrix()[0], xyz[0]
            return out
        out[:, :3, :3] = slerp(t).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(t, ts, xyz[:, k])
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
            "format": "rosbag1" if bag.path.suffix == ".bag" else "rosbag2",
            "compression": bag.compression(),
            "messages": sum(t["messages"] for t in topics.values()),
            "start": span[0] if span else None,
            "end": span[1] if span else None,
            "duration": span[1] - span[0] if span else 0.0,
            "typestore_fallback": bag.fallback,
            "topics": [{"topic": name, "types": sorted(t["types"]), "messages": t["messages"],
                        "connections": t["connections"]} for name, t in sorted(topics.items())],
        }
