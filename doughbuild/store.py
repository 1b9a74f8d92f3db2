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

import json
import socket
import time
import uuid
import warnings
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Iterable, Iterator, Protocol

import numpy as np

from . import __version__
from .bulk import gc_paused
from .keys import OutputHasher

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
        self.refs: dict[tuple[str, str], Ref] = {}
        self.tables: dict[str, Any] = {}
        self._loaded_stamp: object = None
        if load_logs:  # workers only read and write artifacts; they never need the logs
            self.reload()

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
    def reload_if_changed(self) -> None:
        """Re-read the logs only if another process appended to them since we read them."""
        if self.log.stamp() != self._loaded_stamp:
            self.reload()

    @gc_paused
    def reload(self) -> None:
        self._loaded_stamp = self.log.stamp()
        self.refs = self.log.load_refs()
        self.tables = self.log.load_tables()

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
    import zarr

    # The attrs go in with the group's creation: a later attrs update is one more metadata
    # round trip through zarr's event loop per artifact (2.3 ms of a cheap unit's ~10).
    g = zarr.open_group(store=zstore, mode="w", zarr_format=3, attributes=attrs)
    for name in sorted(arrays):
        a = arrays[name]
        g.create_array(name, data=a, chunks=_chunks(a), write_data=True)


def read_group(zstore) -> dict:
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


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return o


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
