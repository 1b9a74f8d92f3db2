"""The artifact store: immutable artifacts under (stage, key), and a ref log naming the current ones.

Interface (two protocols, so that another backend, e.g. S3, can slot in without touching the engine):
  ArtifactStore  put · has · read · provenance · keys(stage) · iter_objects · remove · clear_staging
  RefLog         append(ref) · load_refs · remember(digest, value) · load_tables · compact · stamp
  Store          the facade the engine uses. Output digests, provenance attrs and the loaded refs
                 and tables are its job, so that every backend agrees on them (rehash included).

Backends, picked by the root given to Store(root):
  PATH or file://PATH   store_local.py: a zarr v3 directory, laid out as below
  memory://NAME         store_memory.py: zarr MemoryStores and log buffers in this process (tests, and
                        the model for a remote backend). Store.memory() makes a fresh one; the same
                        NAME reopens it. Same arrays, provenance and digests as the local store.

Local layout (STORE = e.g. artifacts/store.zarr):
  STORE/zarr.json                  root group; attrs carry the store format version
  STORE/objects/<stage>/<key>/     one artifact: a zarr group of arrays, provenance in attrs
  STORE/staging/                   artifacts being written; renamed into objects/ when complete
  STORE/logs/<stage>/<key>.log     a unit's log: its output, warnings, a failure's traceback
  STORE/refs.log                   append-only JSON lines: (stage, partition) -> key, status
  STORE/tables.log                 append-only: digest -> parameters / code files (for `why` diffs)
  STORE/refs.snapshot              a cache of the refs as of some length of refs.log (marshal);
                                   only the log after that length is parsed. Derived, disposable
  STORE/statcache.json             source-file stat cache
  STORE/lock.json                  the build lease (lock.py)

Commit protocol (every backend): an artifact is written whole before it is visible under its
(stage, key) (local: written under staging/, then renamed into objects/, atomic on one
filesystem), and never changes after: the key is a digest of everything that made it. It is
named only when a ref line is appended afterwards. A build killed at any instant leaves either
no artifact, or a complete one that no ref points at yet (reused by the next build as a run
cache hit). A torn last line of a log is ignored on load, as Ninja does with .ninja_log.
"""

from __future__ import annotations

import functools
import itertools
import json
import os
import socket
import time
import uuid
import warnings
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator, Protocol

from . import __version__
from .bulk import gc_paused
from .keys import OutputHasher

if TYPE_CHECKING:
    import numpy as np

STORE_FORMAT = 1

warnings.filterwarnings("ignore", message=".*does not have a Zarr V3 specification.*")


class StoreError(Exception):
    pass


class MissingArtifact(StoreError, FileNotFoundError):
    """No artifact under (stage, key). Also a FileNotFoundError: callers that caught OSError from
    the local store (the run cache's restore) keep working."""


@dataclass
class Ref:
    stage: str
    partition: str
    key: str
    status: str                       # ok | failed | corrupt | removed (a tombstone: `clean`)
    digest: str | None = None         # output content digest (ok only): arrays and attrs
    views: dict[str, str] | None = None   # digests of the partial views {"arrays": .., "attrs": ..}
    base: str | None = None           # a --force rebuild: the unforced key (key is salted, beside the old)
    code: str = ""
    params: str = ""                  # params digest; the params themselves are in the tables log
    inputs: dict[str, str] = field(default_factory=dict)
    overrides: dict[str, str] = field(default_factory=dict)   # dotted param -> where the value came from
    partitions: list[str] | None = None   # dynamic child partitions published by this artifact
    error: str | None = None
    flags: int | None = None               # quality flags the artifact raised (attrs["flags"])
    seconds: float | None = None
    time: float = 0.0

    @classmethod
    def of(cls, unit, status: str, *, digest: str | None = None, views: dict | None = None, partitions=None,
           flags=None, error: str | None = None, seconds: float | None = None) -> Ref:
        """The ref of a planned unit (a plan.Decision: stage, partition, key, code, params_digest,
        inputs, overrides) and its outcome. `partitions` and `flags` are as the artifact's attrs
        hold them (any list; flags may also be a count): the ref keeps the partition names and
        the number of flags, none when there are none."""
        n = len(flags) if isinstance(flags, list) else flags if isinstance(flags, int) else None
        return cls(stage=unit.stage, partition=unit.partition, key=unit.key, status=status, digest=digest,
                   views=views or None, base=getattr(unit, "base", None), code=unit.code,
                   params=unit.params_digest, inputs=unit.inputs, overrides=unit.overrides,
                   partitions=[str(p) for p in partitions] if partitions is not None else None,
                   error=error, flags=n or None, seconds=round(seconds, 4) if seconds is not None else None)

    def as_corrupt(self, problem: str) -> Ref:
        """This ref marked corrupt (verify found its bytes changed): the next build rebuilds it.
        time 0: commit_ref stamps it anew."""
        return replace(self, status="corrupt", error=problem, time=0.0)

    def to_json(self) -> str:
        d = {k: v for k, v in self.__dict__.items() if v not in (None, {}, "") or k in _REQUIRED}
        return json.dumps(d, separators=(",", ":"))


REF_FIELDS = [f.name for f in fields(Ref)]
_REQUIRED = ("stage", "partition", "key", "status")


# --- the interface ------------------------------------------------------------------------

class ArtifactStore(Protocol):
    """Immutable artifacts, each a group of named arrays plus provenance attrs, under (stage, key)."""

    def put(self, stage: str, key: str, arrays: dict[str, np.ndarray], attrs: dict) -> None:
        """Store whole or not at all (a failure raises StoreError and leaves nothing); a no-op
        if (stage, key) is already there (same key, same content)."""

    def has(self, stage: str, key: str) -> bool: ...

    def read(self, stage: str, key: str) -> dict:
        """The arrays by name ('a/b' for nested groups; 0-d ones as numpy scalars) and
        'attrs': the stage's own attrs. MissingArtifact if absent."""

    def provenance(self, stage: str, key: str) -> dict:
        """All attrs: {'metrics': the stage's attrs, 'doughbuild': provenance}. MissingArtifact if absent."""

    def keys(self, stage: str) -> set[str]: ...

    def iter_objects(self) -> Iterator[tuple[str, str]]:
        """Every (stage, key), sorted."""

    def remove(self, stage: str, key: str) -> None:
        """Gone at once for readers (never half-deleted). MissingArtifact if absent."""

    def clear_staging(self) -> int:
        """Drop what killed writers left half-written; returns how many."""

    def put_log(self, stage: str, key: str, text: str) -> None:
        """A unit's log (its output, warnings, a failure's traceback), replaced whole."""

    def get_log(self, stage: str, key: str) -> str | None: ...


class RefLog(Protocol):
    """Append-only logs: refs ((stage, partition) -> key, last line wins) and tables (digest -> value)."""

    def append(self, ref: Ref) -> None: ...

    def load_refs(self) -> dict[tuple[str, str], Ref]:
        """The current ref of each (stage, partition); a torn last line is ignored."""

    def remember(self, digest: str, value: Any) -> None: ...

    def load_tables(self) -> dict[str, Any]: ...

    def compact(self, refs: Iterable[Ref], tables: dict[str, Any]) -> None:
        """Replace the logs with just these (atomically)."""

    def stamp(self) -> object:
        """Changes whenever anyone appends: a cheap 'did the logs change since I read them'."""


def _open(root: str, create: bool) -> tuple[Any, ArtifactStore, RefLog]:
    # Imported here: the backends import this module's names.
    if root.startswith("memory://"):
        from .store_memory import open_memory
        return open_memory(root, create)
    if root.startswith("s3://"):
        from .store_s3 import open_s3
        return open_s3(root, create)
    if root.startswith("file://"):
        root = root[len("file://"):]
    elif "://" in root:
        raise StoreError(f"store URL scheme of '{root}' is not supported; use a local path, file://, memory:// "
                         "or s3://BUCKET/PREFIX")
    from .store_local import open_local
    return open_local(Path(root), create)


# --- the facade ---------------------------------------------------------------------------

class Store:
    """A backend's artifacts and ref log, with the refs and tables as last loaded (.refs, .tables).

    .root is the store's directory (a Path) for a local store, its URL (a str) for a memory one;
    str(store.root) reopens the same store, as the workers do."""

    def __init__(self, root: str | Path, create: bool = True, load_logs: bool = True):
        self.root, self.artifacts, self.log = _open(str(root), create)
        # The logs are read on first use of .refs or .tables: a no-op build that its stamp
        # answers (noop.py) never reads them. Workers only read and write artifacts; they
        # never need the logs (load_logs=False: both start empty and stay so).
        self._refs: dict[tuple[str, str], Ref] | None = None if load_logs else {}
        self._tables: dict[str, Any] | None = None if load_logs else {}
        self._loaded_stamp: object = None

    @classmethod
    def memory(cls, name: str | None = None, **kw) -> Store:
        """An in-process store: a fresh one, or the one called `name` (store_memory.forget drops it)."""
        return cls(f"memory://{name or uuid.uuid4().hex}", **kw)

    # --- artifacts ------------------------------------------------------------------------
    def write_artifact(self, stage: str, key: str, result: dict, provenance: dict) -> str:
        """Write a stage result atomically; returns its output digest."""
        return self.write(stage, key, result, provenance)[0]

    def write(self, stage: str, key: str, result: dict, provenance: dict) -> tuple[str, dict[str, str]]:
        """Write a stage result atomically; returns its output digest and the digests of its
        partial views (arrays only, attrs only), which consumers of one view are keyed by."""
        arrays, metrics = split_result(result)
        digest, views = output_digests(arrays, metrics)
        if not self.artifacts.has(stage, key):  # same key, same inputs: a previous build already committed it
            self.artifacts.put(stage, key, arrays, {
                "metrics": _jsonable(metrics),
                "doughbuild": {**provenance, "output_digest": digest, "output_views": views,
                               "doughbuild_version": __version__, "host": socket.gethostname()}})
        return digest, views

    def read_artifact(self, stage: str, key: str) -> dict:
        return self.artifacts.read(stage, key)

    def read_current(self, stage: str, partition: str) -> dict | None:
        """The artifact the ref of (stage, partition) points at; None if it has no good one."""
        ref = self.refs.get((stage, partition))
        if ref is None or ref.status != "ok":
            return None
        return self.artifacts.read(stage, ref.key)

    def provenance(self, stage: str, key: str) -> dict:
        return self.artifacts.provenance(stage, key)

    def rehash(self, stage: str, key: str) -> str:
        """The output digest of the bytes stored now (verify compares it with the ref's)."""
        art = self.artifacts.read(stage, key)
        metrics = art.pop("attrs")
        return output_digest(art, metrics)

    def has_artifact(self, stage: str, key: str) -> bool:
        return self.artifacts.has(stage, key)

    def object_keys(self, stage: str) -> set[str]:
        """Keys stored for a stage, in one listing (cheaper than a lookup per unit)."""
        return self.artifacts.keys(stage)

    def iter_objects(self) -> Iterator[tuple[str, str]]:
        return self.artifacts.iter_objects()

    def remove_artifact(self, stage: str, key: str) -> None:
        self.artifacts.remove(stage, key)

    def clear_staging(self) -> int:
        return self.artifacts.clear_staging()

    def put_log(self, stage: str, key: str, text: str) -> None:
        self.artifacts.put_log(stage, key, text)

    def get_log(self, stage: str, key: str) -> str | None:
        return self.artifacts.get_log(stage, key)

    # The local layout, for callers that work with paths (gc's sizes, tests); a memory store has none.
    def artifact_path(self, stage: str, key: str) -> Path:
        return self.artifacts.path(stage, key)

    objects = property(lambda self: self.artifacts.objects)
    staging = property(lambda self: self.artifacts.staging)
    refs_path = property(lambda self: self.log.refs_path)
    tables_path = property(lambda self: self.log.tables_path)
    snapshot_path = property(lambda self: self.log.snapshot_path)

    # --- logs -----------------------------------------------------------------------------
    @property
    def refs(self) -> dict[tuple[str, str], Ref]:
        if self._refs is None:
            self.reload()
        return self._refs

    @property
    def tables(self) -> dict[str, Any]:
        if self._tables is None:
            self.reload()
        return self._tables

    @property
    def logs_loaded(self) -> bool:
        return self._refs is not None

    def reload_if_changed(self) -> None:
        """Re-read the logs only if another process appended to them since we read them (logs
        not read yet are read as they are on first use)."""
        if self._refs is not None and self.log.stamp() != self._loaded_stamp:
            self.reload()

    @gc_paused
    def reload(self) -> None:
        self._loaded_stamp = self.log.stamp()
        self._refs = self.log.load_refs()
        self._tables = self.log.load_tables()

    def commit_ref(self, ref: Ref) -> None:
        ref.time = ref.time or time.time()
        self.log.append(ref)
        self.refs[(ref.stage, ref.partition)] = ref

    def remove_ref(self, stage: str, partition: str) -> None:
        """Unname a unit (its artifact stays in the run cache until gc): the next build finds
        it missing and restores or rebuilds it."""
        self.log.append(Ref(stage, partition, "", "removed", time=time.time()))
        self.refs.pop((stage, partition), None)

    def remember(self, digest: str, value: Any) -> None:
        """Record what a digest stands for (parameters, code files), once."""
        if digest in self.tables:
            return
        self.log.remember(digest, value)
        self.tables[digest] = value

    def compact(self) -> None:
        """Rewrite the logs with only live lines: the current refs, the tables they name."""
        live = {r.params for r in self.refs.values()} | {r.code for r in self.refs.values()} | \
            {d for r in self.refs.values() for d in r.inputs.values()}
        self.log.compact(self.refs.values(), {d: v for d, v in self.tables.items() if d in live})


# --- shared by the backends: results, digests, zarr groups, log lines ----------------------

def split_result(result: dict) -> tuple[dict[str, np.ndarray], dict]:
    import numpy as np

    if not isinstance(result, dict):
        raise TypeError(f"a stage must return a dict of arrays, got {type(result).__name__}")
    attrs = result.get("attrs", {}) or {}
    arrays = {}
    for k, v in result.items():
        if k == "attrs":
            continue
        a = np.asarray(v)
        if a.dtype == object:
            raise TypeError(f"output '{k}' has dtype object; return numeric, bool or fixed-width string arrays")
        arrays[k] = a
    return arrays, attrs


def output_digest(arrays: dict[str, np.ndarray], metrics: dict) -> str:
    return output_digests(arrays, metrics)[0]


def output_digests(arrays: dict[str, np.ndarray], metrics: dict) -> tuple[str, dict[str, str]]:
    """The whole output's digest, and the digests of its arrays alone and its attrs alone."""
    h = OutputHasher()
    for name in sorted(arrays):
        h.add_array(name, arrays[name])
    h.add_attrs(metrics)
    return h.hexdigest(), h.views()


def write_group(zstore, arrays: dict[str, np.ndarray], attrs: dict) -> None:
    """One artifact into an empty zarr store (a staging directory, a MemoryStore)."""
    objects = encode_group(arrays, attrs)
    if objects is not None:
        root = getattr(zstore, "root", None)
        if root is not None and type(zstore).__name__ == "LocalStore":
            write_objects(str(root), objects)
            return
        if isinstance(getattr(zstore, "_store_dict", None), dict):  # a MemoryStore: zarr's buffers
            from zarr.core.buffer import default_buffer_prototype

            buf = default_buffer_prototype().buffer
            zstore._store_dict.update((k, buf.from_bytes(v)) for k, v in objects.items())
            return
    _write_group_zarr(zstore, arrays, attrs)


def _write_group_zarr(zstore, arrays: dict[str, np.ndarray], attrs: dict) -> None:
    import zarr

    # The attrs go in with the group's creation: a later attrs update is one more metadata
    # round trip through zarr's event loop per artifact (2.3 ms of a cheap unit's ~10).
    g = zarr.open_group(store=zstore, mode="w", zarr_format=3, attributes=attrs)
    for name in sorted(arrays):
        a = arrays[name]
        g.create_array(name, data=a, chunks=_chunks(a), write_data=True)


def read_group(zstore) -> dict:
    if type(zstore).__name__ == "LocalStore":
        out = decode_group(read_objects(str(zstore.root)))
    elif isinstance(getattr(zstore, "_store_dict", None), dict):
        out = decode_group({k: v.to_bytes() for k, v in zstore._store_dict.items()})
    else:
        out = None
    return out if out is not None else _read_group_zarr(zstore)


def _read_group_zarr(zstore) -> dict:
    import zarr

    g = zarr.open_group(store=zstore, mode="r")
    out: dict[str, Any] = {}
    _walk(g, "", out)
    out["attrs"] = dict(g.attrs.get("metrics", {}))
    return out


def _chunks(a: np.ndarray):
    # Chunk along the first axis only, at about 4 MB, so a partial read stays cheap.
    if a.ndim == 0 or a.nbytes <= 4 << 20:
        return a.shape if a.ndim else ()
    row = max(1, a.nbytes // max(1, a.shape[0]))
    return (max(1, (4 << 20) // row),) + a.shape[1:]


def _walk(g, prefix: str, out: dict) -> None:
    import zarr

    for name, m in g.members():
        if isinstance(m, zarr.Array):
            out[prefix + name] = m[...]
        else:
            _walk(m, prefix + name + "/", out)


# --- zarr v3 groups of numeric arrays, without zarr-python ---------------------------------
# zarr-python spends ~4 ms of event-loop round trips and codec threads on writing a small
# artifact, and ~2 ms on reading it: most of a cheap unit. Numeric and bool arrays have a
# specified v3 encoding (bytes + zstd), so we write and read those objects ourselves, byte
# for byte as zarr-python 3.1 writes them (tests/test_store.py compares the two on every
# dtype and shape): any zarr reader reads them, and the store format is unchanged. Anything
# else (strings, whose v3 data type has no specification yet; other codecs on read) goes
# through zarr-python.

_V3_TYPES = {"|b1": "bool", "|i1": "int8", "<i2": "int16", "<i4": "int32", "<i8": "int64", "|u1": "uint8",
             "<u2": "uint16", "<u4": "uint32", "<u8": "uint64", "<f2": "float16", "<f4": "float32",
             "<f8": "float64"}
_NUMPY_TYPES = {v: k for k, v in _V3_TYPES.items()}
_CHUNK_KEYS = {"name": "default", "configuration": {"separator": "/"}}
_NAME_RE = None
_ZSTD = None


def _zstd():
    global _ZSTD
    if _ZSTD is None:
        from numcodecs.zstd import Zstd

        _ZSTD = Zstd(level=0, checksum=False)  # zarr-python's default compressor for v3
    return _ZSTD


def _meta_json(d: dict) -> bytes:
    return json.dumps(d, indent=2, allow_nan=True).encode()  # as zarr-python (json_indent 2)


_EMPTY_GROUP = _meta_json({"attributes": {}, "zarr_format": 3, "node_type": "group"})  # a nested name's parents


@functools.lru_cache(maxsize=1024)  # indented JSON takes json's pure-Python encoder: once per shape
def _array_meta(shape: tuple, chunks: tuple, v3: str, kind: str, itemsize: int) -> bytes:
    codecs = [{"name": "bytes"} if itemsize == 1 else {"name": "bytes", "configuration": {"endian": "little"}},
              {"name": "zstd", "configuration": {"level": 0, "checksum": False}}]
    return _meta_json({
        "shape": list(shape), "data_type": v3,
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(chunks)}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": False if kind == "b" else 0.0 if kind == "f" else 0, "codecs": codecs,
        "attributes": {}, "zarr_format": 3, "node_type": "array", "storage_transformers": []})


def _plain_name(name: str) -> bool:
    global _NAME_RE
    if _NAME_RE is None:
        import re

        _NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*(/[A-Za-z0-9_][A-Za-z0-9_.\-]*)*")
    return _NAME_RE.fullmatch(name) is not None


def encode_group(arrays: dict[str, np.ndarray], attrs: dict) -> dict[str, bytes] | None:
    """The objects of one artifact's zarr v3 group, {relative path: bytes}; None when an array
    is not plainly numeric (or a name is not plain), so zarr-python has to write it."""
    import numpy as np

    groups = {"/".join(n.split("/")[:i]) for n in arrays for i in range(1, n.count("/") + 1)}
    if groups & arrays.keys() or not all(_plain_name(n) and _v3_type(a.dtype) for n, a in arrays.items()):
        return None
    # The group's own zarr.json (the provenance) is compact: indented, it would cost json's
    # pure-Python encoder ~0.2 ms per artifact. The same JSON to every reader.
    objects = {"zarr.json": json.dumps({"attributes": attrs, "zarr_format": 3, "node_type": "group"},
                                       allow_nan=True, separators=(",", ":")).encode()}
    for g in sorted(groups):
        objects[f"{g}/zarr.json"] = _EMPTY_GROUP
    for name in sorted(arrays):
        a = arrays[name]
        dt, v3 = _v3_type(a.dtype)
        chunks = _chunks(a)
        objects[f"{name}/zarr.json"] = _array_meta(tuple(a.shape), tuple(chunks), v3, dt.kind, dt.itemsize)
        if a.size == 0:
            continue
        a = np.asarray(a, dtype=dt, order="C")  # (ascontiguousarray would make a 0-d array 1-d)
        for key, raw in _chunk_bytes(a, chunks):
            # zarr-python leaves out a chunk that is all fill value (bit for bit: -0.0 is kept)
            if np.frombuffer(raw, np.uint8).any():
                objects[f"{name}/{key}"] = _zstd().encode(raw)
    return objects


def _v3_type(dt: np.dtype) -> tuple[np.dtype, str] | None:
    """(the little-endian dtype, its v3 data type name), or None for a dtype left to zarr-python."""
    if dt.byteorder == ">" and dt.kind in "iuf":
        dt = dt.newbyteorder("<")
    v3 = _V3_TYPES.get(dt.str)
    return (dt, v3) if v3 is not None else None


def _chunk_bytes(a: np.ndarray, chunks: tuple) -> Iterator[tuple[str, bytes]]:
    """(chunk key, bytes) of each chunk of a C-contiguous array chunked along its first axis."""
    import numpy as np

    if a.ndim == 0:
        yield "c", a.tobytes()
        return
    step, rest = chunks[0], "/0" * (a.ndim - 1)
    for i, start in enumerate(range(0, a.shape[0], step)):
        part = a[start:start + step]
        if part.shape[0] < step:  # the last chunk is stored whole, padded with the fill value
            padded = np.zeros(chunks, dtype=a.dtype)
            padded[: part.shape[0]] = part
            part = padded
        yield f"c/{i}{rest}", part.tobytes()


def decode_group(objects: dict[str, bytes]) -> dict | None:
    """read_group's result from a group's objects; None when something in them is not what
    encode_group writes (another codec, data type or fill value): zarr-python reads those."""
    try:
        root = json.loads(objects["zarr.json"])
    except KeyError:
        return None
    if root.get("zarr_format") != 3 or root.get("node_type") != "group":
        return None
    out: dict[str, Any] = {}
    for path in sorted(objects):
        if not path.endswith("/zarr.json"):
            continue
        meta = json.loads(objects[path])
        name = path[: -len("/zarr.json")]
        if meta.get("node_type") == "group" and meta.get("zarr_format") == 3:
            continue
        a = _decode_array(meta, name, objects)
        if a is None:
            return None
        out[name] = a
    out["attrs"] = dict(root.get("attributes", {}).get("metrics", {}))
    return out


def _decode_array(meta: dict, name: str, objects: dict[str, bytes]):
    import numpy as np

    if meta.get("node_type") != "array" or meta.get("zarr_format") != 3 or meta.get("storage_transformers"):
        return None
    dts = _NUMPY_TYPES.get(meta.get("data_type")) if isinstance(meta.get("data_type"), str) else None
    grid, cke, fill = meta.get("chunk_grid", {}), meta.get("chunk_key_encoding", {}), meta.get("fill_value")
    codecs = meta.get("codecs", [])
    if dts is None or grid.get("name") != "regular" or cke != _CHUNK_KEYS or isinstance(fill, str) or fill != 0 \
            or not codecs or codecs[0].get("name") != "bytes" \
            or codecs[0].get("configuration", {}).get("endian", "little") != "little" \
            or [c.get("name") for c in codecs[1:]] not in ([], ["zstd"]):
        return None
    dt = np.dtype(dts)
    shape, chunks = tuple(meta["shape"]), tuple(grid["configuration"]["chunk_shape"])
    if len(shape) != len(chunks):
        return None
    size = 1
    for c in chunks:
        size *= c
    compressed = len(codecs) > 1

    def chunk(idx: tuple):
        data = objects.get(name + "/c" + "".join(f"/{i}" for i in idx))
        if data is None:
            return None  # a chunk left out is all fill value
        raw = _zstd().decode(data) if compressed else data
        if len(raw) != size * dt.itemsize:
            raise StoreError(f"array {name}: chunk {idx} holds {len(raw)} bytes, expected {size * dt.itemsize}")
        return np.frombuffer(raw, dtype=dt).reshape(chunks)

    if shape == chunks:  # one chunk: most artifacts
        c = chunk((0,) * len(shape)) if size else None
        out = np.zeros(shape, dtype=dt) if c is None else c.copy()  # writeable, as zarr-python returns it
    else:
        out = np.zeros(shape, dtype=dt)
        if out.size:
            counts = [-(-n // c) for n, c in zip(shape, chunks)]
            for idx in itertools.product(*(range(n) for n in counts)):
                c = chunk(idx)
                if c is not None:
                    sel = tuple(slice(i * k, min((i + 1) * k, n)) for i, k, n in zip(idx, chunks, shape))
                    out[sel] = c[tuple(slice(0, s.stop - s.start) for s in sel)]
    return out[()] if out.ndim == 0 else out


def write_objects(root: str, objects: dict[str, bytes]) -> None:
    """A group's objects as files under root (which need not exist yet; its parent must)."""
    dirs = {""}
    for rel in objects:
        while rel:
            rel = os.path.dirname(rel)
            if rel in dirs:
                break
            dirs.add(rel)
    for d in sorted(dirs):  # a parent sorts before its children
        try:
            os.mkdir(os.path.join(root, d) if d else root)
        except FileExistsError:
            pass
    for rel, data in objects.items():
        with open(os.path.join(root, rel), "wb") as f:
            f.write(data)


def read_objects(root: str) -> dict[str, bytes]:
    """Every file under root, by path relative to it. FileNotFoundError if root is not there."""
    out: dict[str, bytes] = {}
    todo = [""]
    while todo:
        rel = todo.pop()
        with os.scandir(os.path.join(root, rel)) as it:
            for e in it:
                if e.is_dir(follow_symlinks=False):
                    todo.append(rel + e.name + "/")
                else:
                    with open(e.path, "rb") as f:
                        out[rel + e.name] = f.read()
    return out


def _jsonable(o):
    import numpy as np

    def plain(o):
        if isinstance(o, dict):
            return {str(k): plain(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        return o
    return plain(o)


def parse_log(data: bytes) -> Iterator[dict]:
    if not data.strip():
        return
    try:  # fast path: the whole log as one JSON array (one parser call for 10^5 lines)
        yield from json.loads(b"[" + data.rstrip(b"\n").replace(b"\n", b",") + b"]")
        return
    except ValueError:
        pass
    for line in data.splitlines():
        try:
            yield json.loads(line)
        except ValueError:
            continue  # a torn line from a killed writer


def parse_refs(data: bytes, into: dict[tuple[str, str], Ref]) -> int:
    """Apply refs.log lines to `into` (the last line wins); returns how many were refs."""
    n = 0
    for d in parse_log(data):
        try:
            r = Ref(**d)
        except TypeError:
            continue
        if r.status == "removed":  # `doughbuild clean`: a tombstone unnames the unit (its artifact stays)
            into.pop((r.stage, r.partition), None)
        else:
            into[(r.stage, r.partition)] = r
        n += 1
    return n


def parse_tables(data: bytes) -> dict[str, Any]:
    return {d["d"]: d.get("v") for d in parse_log(data) if "d" in d}


def table_line(digest: str, value: Any) -> str:
    return json.dumps({"d": digest, "v": value}, separators=(",", ":"))
