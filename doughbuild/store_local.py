"""The local store backend: a zarr v3 directory (layout and commit protocol: store.py).

Artifacts are written under staging/ and renamed into objects/; the logs are files appended
a line at a time. refs.snapshot spares a reader most of a long refs.log.
"""

from __future__ import annotations

import fcntl
import itertools
import json
import marshal
import os
import shutil
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Iterator

from . import __version__
from .store import (REF_FIELDS, STORE_FORMAT, MissingArtifact, Ref, StoreError, decode_group, encode_group,
                    parse_refs, parse_tables, read_group, read_objects, table_line, write_group, write_objects)

if TYPE_CHECKING:
    import numpy as np

SNAPSHOT_FORMAT = 2
# Parsing 120,000 JSON ref lines takes ~0.7 s, loading them from a snapshot ~0.2 s. A reader
# that had to parse more than this many lines past the snapshot writes a new one.
SNAPSHOT_AFTER_LINES = 2000


def open_local(root: Path, create: bool) -> tuple[Path, LocalArtifacts, LocalRefLog]:
    root = root.resolve()
    if create:
        try:
            _init(root)
        except OSError as e:  # a read-only or full filesystem, or a folder not ours: one clear line
            raise StoreError(f"cannot create the store at {root}: {e.strerror} ({e.filename})") from None
    elif not (root / "zarr.json").exists():
        raise StoreError(f"{root}: no store here (run 'doughbuild build' first)")
    _check_format(root)
    return root, LocalArtifacts(root), LocalRefLog(root)


def _init(root: Path) -> None:
    if (root / "zarr.json").exists():
        return
    root.mkdir(parents=True, exist_ok=True)
    for d in (root / "objects", root / "staging"):
        d.mkdir(exist_ok=True)
    _write_group_json(root / "objects", {})
    _write_group_json(root, {"doughbuild_store_format": STORE_FORMAT, "created_by": __version__})


def _check_format(root: Path) -> None:
    meta = json.loads((root / "zarr.json").read_text())
    fmt = meta.get("attributes", {}).get("doughbuild_store_format")
    if fmt != STORE_FORMAT:
        raise StoreError(f"{root}: store format {fmt}, this doughbuild reads format {STORE_FORMAT}. "
                         "Move the store aside (or delete it) and rebuild.")


# --- artifacts: objects/<stage>/<key>/ -----------------------------------------------------

class LocalArtifacts:
    def __init__(self, root: Path):
        self.objects = root / "objects"
        self.staging = root / "staging"
        self.logs = root / "logs"

    def path(self, stage: str, key: str) -> Path:
        return self.objects / stage / key

    def _missing(self, stage: str, key: str) -> MissingArtifact:
        return MissingArtifact(f"artifact {stage}/{key} is not in the store at {self.path(stage, key)}")

    def has(self, stage: str, key: str) -> bool:
        return os.path.exists(os.path.join(self.objects, stage, key, "zarr.json"))

    def keys(self, stage: str) -> set[str]:
        try:
            return {e.name for e in os.scandir(os.path.join(self.objects, stage)) if e.is_dir()}
        except FileNotFoundError:
            return set()

    def iter_objects(self) -> Iterator[tuple[str, str]]:
        if not self.objects.exists():
            return
        for sd in sorted(self.objects.iterdir()):
            if sd.is_dir():
                for kd in sorted(sd.iterdir()):
                    if kd.is_dir():
                        yield sd.name, kd.name

    def put(self, stage: str, key: str, arrays: dict[str, np.ndarray], attrs: dict) -> None:
        tmp = self.staging / f"{stage}-{key[:12]}-{uuid.uuid4().hex[:8]}"
        # The lock marks this staging dir as in use until we exit: a new build's clear_staging()
        # must not delete it under a worker orphaned by a killed build (flock dies with us).
        lock = _hold_lock(f"{tmp}.lock")
        try:
            self._write_staged(stage, key, arrays, attrs, tmp, self.path(stage, key))
        finally:
            Path(f"{tmp}.lock").unlink(missing_ok=True)
            lock.close()

    def _write_staged(self, stage, key, arrays, attrs, tmp: Path, final: Path) -> None:
        try:
            objects = encode_group(arrays, attrs)  # numeric arrays: written without zarr-python (store.py)
            if objects is not None:
                write_objects(str(tmp), objects)
            else:
                from zarr.storage import LocalStore

                write_group(LocalStore(str(tmp)), arrays, attrs)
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

    def read(self, stage: str, key: str) -> dict:
        path = self.path(stage, key)
        try:
            objects = read_objects(str(path))
        except FileNotFoundError:
            objects = {}
        if "zarr.json" not in objects:
            raise self._missing(stage, key)
        out = decode_group(objects)
        if out is None:  # something encode_group does not write: zarr-python reads it
            from zarr.storage import LocalStore

            out = read_group(LocalStore(str(path), read_only=True))
        return out

    def provenance(self, stage: str, key: str) -> dict:
        try:  # the group's zarr.json alone: much cheaper than opening the group
            meta = json.loads((self.path(stage, key) / "zarr.json").read_text())
        except FileNotFoundError:
            raise self._missing(stage, key) from None
        return meta.get("attributes", {})

    def remove(self, stage: str, key: str) -> None:
        # Move out of objects/ first so a reader never sees a half-deleted artifact.
        tmp = self.staging / f"gc-{stage}-{key}-{uuid.uuid4().hex[:6]}"
        try:
            os.rename(self.path(stage, key), tmp)
        except FileNotFoundError:
            raise self._missing(stage, key) from None
        shutil.rmtree(tmp, ignore_errors=True)

    def put_log(self, stage: str, key: str, text: str) -> None:
        """logs/<stage>/<key>.log, written whole (staged, then renamed over)."""
        d = self.logs / stage
        d.mkdir(parents=True, exist_ok=True)
        tmp = self.staging / f"log-{stage}-{key}-{uuid.uuid4().hex[:6]}"
        tmp.write_text(text)
        os.replace(tmp, d / f"{key}.log")

    def get_log(self, stage: str, key: str) -> str | None:
        try:
            return (self.logs / stage / f"{key}.log").read_text()
        except FileNotFoundError:
            return None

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


def _write_group_json(path: Path, attrs: dict) -> None:
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / f".zarr.json.{uuid.uuid4().hex[:6]}"
    tmp.write_text(json.dumps({"zarr_format": 3, "node_type": "group", "attributes": attrs}))
    os.replace(tmp, path / "zarr.json")


# --- logs: refs.log, tables.log, refs.snapshot ----------------------------------------------

class LocalRefLog:
    def __init__(self, root: Path):
        self.refs_path = root / "refs.log"
        self.tables_path = root / "tables.log"
        self.snapshot_path = root / "refs.snapshot"
        self.staging = root / "staging"

    def stamp(self) -> tuple:
        return tuple((p.stat().st_size, p.stat().st_mtime_ns) if p.exists() else None
                     for p in (self.refs_path, self.tables_path))

    def append(self, ref: Ref) -> None:
        _append_line(self.refs_path, ref.to_json())

    def remember(self, digest: str, value: Any) -> None:
        _append_line(self.tables_path, table_line(digest, value))

    def load_refs(self) -> dict[tuple[str, str], Ref]:
        refs, offset = self._read_snapshot()
        tail = _read_bytes(self.refs_path, offset)
        if parse_refs(tail, refs) > SNAPSHOT_AFTER_LINES:
            self._write_snapshot(refs, offset, tail)
        return refs

    def load_tables(self) -> dict[str, Any]:
        return parse_tables(_read_bytes(self.tables_path))

    def compact(self, refs: Iterable[Ref], tables: dict[str, Any]) -> None:
        _rewrite(self.refs_path, (r.to_json() for r in refs))
        self.snapshot_path.unlink(missing_ok=True)  # it indexes the old log's bytes
        _rewrite(self.tables_path, (table_line(d, v) for d, v in tables.items()))

    # --- the refs snapshot: a cache of refs.log up to a byte offset ------------------------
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
            # the keys come made (and hashed) with the rows: no per-ref tuple or insert in Python
            return dict(zip(snap["keys"], itertools.starmap(Ref, snap["rows"]))), offset
        except (OSError, EOFError, ValueError, TypeError, KeyError):
            return {}, 0  # missing, torn or foreign: read the whole log

    def _write_snapshot(self, refs: dict, offset: int, tail: bytes) -> None:
        """Snapshot the refs as loaded: the old snapshot's `offset` plus the `tail` of the log
        parsed after it. Best effort: a read-only store or a full disk only costs the next
        reader a full parse."""
        end = tail.rfind(b"\n") + 1  # whole lines only: a torn last line is re-read later
        if end == 0:
            return
        try:
            shared: dict = {}
            snap = {"format": SNAPSHOT_FORMAT, "fields": REF_FIELDS, "offset": offset + end,
                    "tail": tail[max(0, end - 256):end],
                    "rows": [tuple(_shared(getattr(r, k), shared) for k in REF_FIELDS) for r in refs.values()]}
            snap["keys"] = [(row[0], row[1]) for row in snap["rows"]]  # the same string objects: stored once
            tmp = self.staging / f"refs.snapshot.{uuid.uuid4().hex[:8]}"  # a killed writer's leftover: clear_staging
            tmp.write_bytes(marshal.dumps(snap))
            os.replace(tmp, self.snapshot_path)
        except OSError:
            pass


def _shared(v, seen: dict):
    """v with each string in it replaced by the first equal one seen: marshal writes a repeated
    object once, so the digests that recur (an upstream's output digest is its readers' input
    digest; a stage's code and params digests) are read back once (120,000 refs: 3x faster)."""
    if isinstance(v, str):
        return seen.setdefault(v, v)
    if isinstance(v, dict):
        return {seen.setdefault(k, k): _shared(x, seen) for k, x in v.items()}
    if isinstance(v, list):
        return [_shared(x, seen) for x in v]
    return v


def _read_bytes(path: Path, offset: int = 0) -> bytes:
    """A log's bytes from `offset` on; none if it does not exist yet."""
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read()
    except FileNotFoundError:
        return b""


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
