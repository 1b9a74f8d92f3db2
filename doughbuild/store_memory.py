"""The in-memory store backend (memory://NAME): the local store's contract without a disk.

For tests, and as the shape a remote backend takes. Each artifact is a zarr MemoryStore, so
arrays and attrs pass through the same codecs and JSON as on disk and read back exactly as
the local store returns them. The logs are byte buffers parsed by the same code as refs.log,
torn last line included. A named store lives as long as the process (forget() drops it) and
is not shared with other processes: run builds on it with an in-process scheduler.
"""

from __future__ import annotations

import json
import threading
from typing import TYPE_CHECKING, Any, Iterable, Iterator

from .store import MissingArtifact, Ref, StoreError, parse_refs, parse_tables, read_group, table_line, write_group

if TYPE_CHECKING:
    import numpy as np

_STORES: dict[str, tuple[MemoryArtifacts, MemoryRefLog]] = {}
_LOCK = threading.Lock()


def open_memory(url: str, create: bool) -> tuple[str, MemoryArtifacts, MemoryRefLog]:
    with _LOCK:
        if url not in _STORES:
            if not create:
                raise StoreError(f"{url}: no store here (run 'doughbuild build' first)")
            _STORES[url] = (MemoryArtifacts(url), MemoryRefLog())
        return (url, *_STORES[url])


def forget(url: str) -> None:
    """Drop a named memory store (its artifacts and logs)."""
    with _LOCK:
        _STORES.pop(url, None)


class MemoryArtifacts:
    def __init__(self, url: str):
        self.url = url
        self.groups: dict[str, dict[str, dict]] = {}   # stage -> key -> the zarr MemoryStore's dict
        self.logs: dict[tuple[str, str], str] = {}

    def _group(self, stage: str, key: str) -> dict:
        try:
            return self.groups[stage][key]
        except KeyError:
            raise MissingArtifact(f"artifact {stage}/{key} is not in the store at {self.url}") from None

    def put(self, stage: str, key: str, arrays: dict[str, np.ndarray], attrs: dict) -> None:
        from zarr.storage import MemoryStore

        staged: dict = {}  # the staging area: nobody sees it until it is complete
        try:
            write_group(MemoryStore(staged), arrays, attrs)
        except OSError as e:  # as the local store reports it (a test may make writes fail)
            raise StoreError(f"cannot write artifact {stage}/{key[:12]} to {self.url}: "
                             f"{e.strerror or e} (errno {e.errno})") from None
        with _LOCK:  # publish it whole; a racing identical write keeps the first
            self.groups.setdefault(stage, {}).setdefault(key, staged)

    def has(self, stage: str, key: str) -> bool:
        return key in self.groups.get(stage, ())

    def read(self, stage: str, key: str) -> dict:
        from zarr.storage import MemoryStore

        return read_group(MemoryStore(self._group(stage, key), read_only=True))

    def provenance(self, stage: str, key: str) -> dict:
        return json.loads(self._group(stage, key)["zarr.json"].to_bytes()).get("attributes", {})

    def keys(self, stage: str) -> set[str]:
        return set(self.groups.get(stage, ()))

    def iter_objects(self) -> Iterator[tuple[str, str]]:
        for stage in sorted(self.groups):
            for key in sorted(self.groups[stage]):
                yield stage, key

    def remove(self, stage: str, key: str) -> None:
        self._group(stage, key)
        with _LOCK:
            del self.groups[stage][key]

    def clear_staging(self) -> int:
        return 0  # a staged artifact is put()'s local: a failed write leaves nothing behind

    def put_log(self, stage: str, key: str, text: str) -> None:
        self.logs[(stage, key)] = text

    def get_log(self, stage: str, key: str) -> str | None:
        return self.logs.get((stage, key))


class MemoryRefLog:
    def __init__(self):
        self.refs_log = bytearray()     # the bytes refs.log would hold
        self.tables_log = bytearray()
        self._appends = 0               # the stamp: bumped by every write
        self._lock = threading.Lock()

    def stamp(self) -> int:
        return self._appends

    def _append(self, log: bytearray, line: str) -> None:
        with self._lock:
            if log and log[-1:] != b"\n":  # end a torn last line first, as the local log does
                log += b"\n"
            log += line.encode() + b"\n"
            self._appends += 1

    def append(self, ref: Ref) -> None:
        self._append(self.refs_log, ref.to_json())

    def remember(self, digest: str, value: Any) -> None:
        self._append(self.tables_log, table_line(digest, value))

    def load_refs(self) -> dict[tuple[str, str], Ref]:
        refs: dict[tuple[str, str], Ref] = {}
        parse_refs(bytes(self.refs_log), refs)
        return refs

    def load_tables(self) -> dict[str, Any]:
        return parse_tables(bytes(self.tables_log))

    def compact(self, refs: Iterable[Ref], tables: dict[str, Any]) -> None:
        refs_log = bytearray("".join(r.to_json() + "\n" for r in refs).encode())
        tables_log = bytearray("".join(table_line(d, v) + "\n" for d, v in tables.items()).encode())
        with self._lock:
            self.refs_log, self.tables_log = refs_log, tables_log
            self._appends += 1
