"""The artifact store: a zarr v3 hierarchy on disk, plus a ref log.

Layout (STORE = e.g. artifacts/store.zarr):
  STORE/zarr.json                  root group; attrs carry the store format version
  STORE/objects/<stage>/<key>/     one artifact: a zarr group of arrays, provenance in attrs
  STORE/staging/                   artifacts being written; renamed into objects/ when complete
  STORE/refs.log                   append-only JSON lines: (stage, partition) -> key, status
  STORE/tables.log                 append-only: digest -> parameters / code files (for `why` diffs)
  STORE/refs.snapshot              a cache of the refs as of some length of refs.log (marshal);
                                   only the log after that length is parsed. Derived, disposable
  STORE/statcache.json             source-file stat cache
  STORE/lock.json                  the build lease (lock.py)

Commit protocol: write the artifact under staging/, rename it into objects/ (atomic on one
filesystem), then append the ref line. A build killed at any instant leaves either no
artifact, or a complete one that no ref points at yet (reused by the next build as a run
cache hit). A torn last line of a log is ignored on load, as Ninja does with .ninja_log.
"""

from __future__ import annotations

import fcntl
import json
import marshal
import os
import shutil
import socket
import time
import uuid
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from . import __version__
from .bulk import gc_paused
from .keys import OutputHasher

STORE_FORMAT = 1
SNAPSHOT_FORMAT = 1
# Parsing 120,000 JSON ref lines takes ~0.7 s, loading them from a snapshot ~0.2 s. A reader
# that had to parse more than this many lines past the snapshot writes a new one.
SNAPSHOT_AFTER_LINES = 2000

warnings.filterwarnings("ignore", message=".*does not have a Zarr V3 specification.*")


class StoreError(Exception):
    pass


@dataclass
class Ref:
    stage: str
    partition: str
    key: str
    status: str                       # ok | failed | corrupt
    digest: str | None = None         # output content digest (ok only)
    code: str = ""
    params: str = ""                  # params digest; the params themselves are in the tables log
    inputs: dict[str, str] = field(default_factory=dict)
    overrides: dict[str, str] = field(default_factory=dict)   # dotted param -> where the value came from
    partitions: list[str] | None = None   # dynamic child partitions published by this artifact
    error: str | None = None
    flags: int | None = None               # quality flags the artifact raised (attrs["flags"])
    seconds: float | None = None
    time: float = 0.0

    def to_json(self) -> str:
        d = {k: v for k, v in self.__dict__.items() if v not in (None, {}, "")}
        return json.dumps(d, separators=(",", ":"))


REF_FIELDS = [f.name for f in fields(Ref)]


def _local(path: str) -> Path:
    if path.startswith("file://"):
        path = path[len("file://"):]
    elif "://" in path:
        raise StoreError(f"store URL scheme of '{path}' is not supported; use a local path or file://")
    return Path(path)


class Store:
    def __init__(self, root: str | Path, create: bool = True, load_logs: bool = True):
        self.root = _local(str(root)).resolve()
        self.objects = self.root / "objects"
        self.staging = self.root / "staging"
        self.refs_path = self.root / "refs.log"
        self.tables_path = self.root / "tables.log"
        if create:
            self._init()
        elif not (self.root / "zarr.json").exists():
            raise StoreError(f"{self.root}: no store here (run 'doughbuild build' first)")
        self._check_format()
        self.refs: dict[tuple[str, str], Ref] = {}
        self.tables: dict[str, Any] = {}
        if load_logs:  # workers only read and write artifacts; they never need the logs
            self.reload()

    # --- layout ---------------------------------------------------------------------------
    def _init(self) -> None:
        if (self.root / "zarr.json").exists():
            return
        self.root.mkdir(parents=True, exist_ok=True)
        for d in (self.objects, self.staging):
            d.mkdir(exist_ok=True)
        _write_group_json(self.objects, {})
        _write_group_json(self.root, {"doughbuild_store_format": STORE_FORMAT, "created_by": __version__})

    def _check_format(self) -> None:
        meta = json.loads((self.root / "zarr.json").read_text())
        fmt = meta.get("attributes", {}).get("doughbuild_store_format")
        if fmt != STORE_FORMAT:
            raise StoreError(f"{self.root}: store format {fmt}, this doughbuild reads format {STORE_FORMAT}. "
                             "Move the store aside (or delete it) and rebuild.")

    def artifact_path(self, stage: str, key: str) -> Path:
        return self.objects / stage / key

    def has_artifact(self, stage: str, key: str) -> bool:
        return os.path.exists(os.path.join(self.objects, stage, key, "zarr.json"))

    def object_keys(self, stage: str) -> set[str]:
        """Keys stored for a stage, from one directory listing (cheaper than a stat per unit)."""
        try:
            return {e.name for e in os.scandir(os.path.join(self.objects, stage)) if e.is_dir()}
        except FileNotFoundError:
            return set()

    # --- logs -----------------------------------------------------------------------------
    def _log_stamp(self) -> tuple:
        return tuple((p.stat().st_size, p.stat().st_mtime_ns) if p.exists() else None
                     for p in (self.refs_path, self.tables_path))

    def reload_if_changed(self) -> None:
        """Re-read the logs only if another process appended to them since we read them."""
        if self._log_stamp() != getattr(self, "_loaded_stamp", None):
            self.reload()

    @gc_paused
    def reload(self) -> None:
        self._loaded_stamp = self._log_stamp()
        self.refs, offset = self._read_snapshot()
        tail = _read_bytes(self.refs_path, offset)
        parsed = 0
        for d in _parse_log(tail):
            try:
                r = Ref(**d)
            except TypeError:
                continue
            self.refs[(r.stage, r.partition)] = r
            parsed += 1
        if parsed > SNAPSHOT_AFTER_LINES:
            self._write_snapshot(offset, tail)
        self.tables = {}
        for d in _parse_log(_read_bytes(self.tables_path)):
            if "d" in d:
                self.tables[d["d"]] = d.get("v")

    # --- the refs snapshot: a cache of refs.log up to a byte offset ------------------------
    @property
    def snapshot_path(self) -> Path:
        return self.root / "refs.snapshot"

    def _read_snapshot(self) -> tuple[dict, int]:
        """(refs, log offset they cover); ({}, 0) when there is no snapshot that fits the log."""
        try:
            snap = marshal.loads(self.snapshot_path.read_bytes())
            if snap["format"] != SNAPSHOT_FORMAT or snap["fields"] != REF_FIELDS:
                return {}, 0
            offset, tail = snap["offset"], snap["tail"]
            with open(self.refs_path, "rb") as f:  # the log it covers must still be a prefix of this one
                f.seek(max(0, offset - len(tail)))
                if f.read(len(tail)) != tail:
                    return {}, 0
            refs = {}
            for row in snap["rows"]:
                r = Ref(*row)
                refs[(r.stage, r.partition)] = r
            return refs, offset
        except (OSError, EOFError, ValueError, TypeError, KeyError):
            return {}, 0  # missing, torn or foreign: read the whole log

    def _write_snapshot(self, offset: int, tail: bytes) -> None:
        """Snapshot the refs as loaded: the old snapshot's `offset` plus the `tail` of the log
        parsed after it. Best effort: a read-only store or a full disk only costs the next
        reader a full parse."""
        end = tail.rfind(b"\n") + 1  # whole lines only: a torn last line is re-read later
        if end == 0:
            return
        try:
            snap = {"format": SNAPSHOT_FORMAT, "fields": REF_FIELDS, "offset": offset + end,
                    "tail": tail[max(0, end - 256):end],
                    "rows": [tuple(getattr(r, k) for k in REF_FIELDS) for r in self.refs.values()]}
            tmp = self.staging / f"refs.snapshot.{uuid.uuid4().hex[:8]}"  # a killed writer's leftover: clear_staging
            tmp.write_bytes(marshal.dumps(snap))
            os.replace(tmp, self.snapshot_path)
        except OSError:
            pass

    def commit_ref(self, ref: Ref) -> None:
        ref.time = ref.time or time.time()
        _append_line(self.refs_path, ref.to_json())
        self.refs[(ref.stage, ref.partition)] = ref

    def remember(self, digest: str, value: Any) -> None:
        """Record what a digest stands for (parameters, code files), once."""
        if digest in self.tables:
            return
        _append_line(self.tables_path, json.dumps({"d": digest, "v": value}, separators=(",", ":")))
        self.tables[digest] = value

    def compact(self) -> None:
        """Rewrite the logs with only live lines (atomic replace)."""
        _rewrite(self.refs_path, (r.to_json() for r in self.refs.values()))
        self.snapshot_path.unlink(missing_ok=True)  # it indexes the old log's bytes
        live = {r.params for r in self.refs.values()} | {r.code for r in self.refs.values()}
        _rewrite(self.tables_path, (json.dumps({"d": d, "v": v}, separators=(",", ":"))
                                    for d, v in self.tables.items() if d in live))

    # --- artifacts ------------------------------------------------------------------------
    def write_artifact(self, stage: str, key: str, result: dict, provenance: dict) -> str:
        """Write a stage result atomically; returns its output digest."""
        arrays, attrs = split_result(result)
        hasher = OutputHasher()
        for name in sorted(arrays):
            hasher.add_array(name, arrays[name])
        hasher.add_attrs(attrs)
        digest = hasher.hexdigest()
        final = self.artifact_path(stage, key)
        if final.exists():  # same key, same inputs: a previous build already committed it
            return digest
        tmp = self.staging / f"{stage}-{key[:12]}-{uuid.uuid4().hex[:8]}"
        # The lock marks this staging dir as in use until we exit: a new build's clear_staging()
        # must not delete it under a worker orphaned by a killed build (flock dies with us).
        lock = _hold_lock(f"{tmp}.lock")
        try:
            return self._write_staged(stage, key, arrays, attrs, provenance, digest, tmp, final)
        finally:
            Path(f"{tmp}.lock").unlink(missing_ok=True)
            lock.close()

    def _write_staged(self, stage, key, arrays, attrs, provenance, digest, tmp: Path, final: Path) -> str:
        import zarr
        from zarr.storage import LocalStore

        try:
            g = zarr.open_group(store=LocalStore(str(tmp)), mode="w", zarr_format=3)
            for name in sorted(arrays):
                a = arrays[name]
                g.create_array(name, data=a, chunks=_chunks(a), write_data=True)
            g.attrs.update({"metrics": _jsonable(attrs),
                            "doughbuild": {**provenance, "output_digest": digest, "doughbuild_version": __version__,
                                           "host": socket.gethostname()}})
        except OSError as e:  # disk full, quota, permissions: nothing half-written may stay
            shutil.rmtree(tmp, ignore_errors=True)
            raise StoreError(f"cannot write artifact {stage}/{key[:12]} to {self.staging}: "
                             f"{e.strerror or e} (errno {e.errno})") from None
        stage_dir = self.objects / stage
        if not (stage_dir / "zarr.json").exists():
            stage_dir.mkdir(parents=True, exist_ok=True)
            _write_group_json(stage_dir, {})
        try:
            os.rename(tmp, final)
        except OSError:
            if final.exists():  # lost a race with an identical write
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                raise
        return digest

    def read_artifact(self, stage: str, key: str) -> dict:
        import zarr
        from zarr.storage import LocalStore

        path = self.artifact_path(stage, key)
        if not (path / "zarr.json").exists():
            raise StoreError(f"artifact {stage}/{key} is not in the store at {path}")
        g = zarr.open_group(store=LocalStore(str(path), read_only=True), mode="r")
        out: dict[str, Any] = {}
        _walk(g, "", out)
        out["attrs"] = dict(g.attrs.get("metrics", {}))
        return out

    def read_current(self, stage: str, partition: str) -> dict | None:
        """The artifact the ref of (stage, partition) points at; None if it has no good one."""
        ref = self.refs.get((stage, partition))
        if ref is None or ref.status != "ok":
            return None
        return self.read_artifact(stage, ref.key)

    def provenance(self, stage: str, key: str) -> dict:
        meta = json.loads((self.artifact_path(stage, key) / "zarr.json").read_text())
        return meta.get("attributes", {})

    def rehash(self, stage: str, key: str) -> str:
        art = self.read_artifact(stage, key)
        attrs = art.pop("attrs")
        h = OutputHasher()
        for name in sorted(art):
            h.add_array(name, art[name])
        h.add_attrs(attrs)
        return h.hexdigest()

    def iter_objects(self) -> Iterator[tuple[str, str]]:
        if not self.objects.exists():
            return
        for sd in sorted(self.objects.iterdir()):
            if sd.is_dir():
                for kd in sorted(sd.iterdir()):
                    if kd.is_dir():
                        yield sd.name, kd.name

    def clear_staging(self) -> int:
        """Remove what killed writers left in staging/, sparing dirs a live writer still locks."""
        n = 0
        if not self.staging.exists():
            return 0
        for p in sorted(self.staging.iterdir()):
            if p.suffix == ".lock":
                continue
            if _locked(p.with_name(p.name + ".lock")):
                continue  # a live (maybe orphaned) worker is writing it; it renames or removes it itself
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
        for lk in self.staging.glob("*.lock"):
            try:
                with open(lk) as f:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    lk.unlink(missing_ok=True)  # while we hold it: see _hold_lock
            except (BlockingIOError, FileNotFoundError):
                continue
        return n

    def remove_artifact(self, stage: str, key: str) -> None:
        # Move out of objects/ first so a reader never sees a half-deleted artifact.
        src = self.artifact_path(stage, key)
        tmp = self.staging / f"gc-{stage}-{key}-{uuid.uuid4().hex[:6]}"
        os.rename(src, tmp)
        shutil.rmtree(tmp, ignore_errors=True)


def _hold_lock(path: str):
    """Create and flock a lock file. If a cleaner unlinked it between our open and our flock,
    the lock we hold is on a dead inode: retry until the path is the file we hold."""
    while True:
        f = open(path, "w")
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            if os.stat(path).st_ino == os.fstat(f.fileno()).st_ino:
                return f
        except FileNotFoundError:
            pass
        f.close()


def _locked(lock: Path) -> bool:
    """Whether a live process holds this staging lock (flock is released when it dies)."""
    try:
        with open(lock) as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except FileNotFoundError:
        return False
    except BlockingIOError:
        return True
    return False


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


def _write_group_json(path: Path, attrs: dict) -> None:
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / f".zarr.json.{uuid.uuid4().hex[:6]}"
    tmp.write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": attrs}))
    os.replace(tmp, path / "zarr.json")


def _read_bytes(path: Path, offset: int = 0) -> bytes:
    """A log's bytes from `offset` on; none if it does not exist yet."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read()
    except FileNotFoundError:
        return b""


def _parse_log(data: bytes) -> Iterator[dict]:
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


def _append_line(path: Path, line: str) -> None:
    # If a killed writer left a torn last line, end it first so this line stays parseable.
    with open(path, "ab+") as f:
        if f.tell() > 0:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                f.write(b"\n")
        f.write(line.encode() + b"\n")


def _rewrite(path: Path, lines) -> None:
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    with open(tmp, "w") as f:
        for line in lines:
            f.write(line + "\n")
    os.replace(tmp, path)
