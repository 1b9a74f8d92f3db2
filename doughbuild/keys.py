"""Keys and digests.

key = xxh3-128(stage name, partition, code digest, canonical parameters, input digests).

Input digests are *content* digests: an upstream artifact contributes the digest of its
output bytes (so a rebuild with identical output leaves downstream keys unchanged: early
cutoff), and a source file contributes the digest of its bytes. Source digests sit behind
a stat cache of (size, mtime_ns, inode), so an unchanged 40 GB bag is never read again.
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable

import xxhash

if TYPE_CHECKING:
    import numpy as np

KEY_FORMAT = 1  # bump when the key recipe changes: every key changes, so everything rebuilds once


def canonical(obj: Any) -> str:
    """A stable JSON text for parameters: sorted keys, no whitespace, floats as repr."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_default, allow_nan=True)


def _default(o):
    import numpy as np  # only values json cannot encode get here: a no-op plan never imports numpy

    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot hash a {type(o).__name__} parameter value")


def digest_text(text: str) -> str:
    return xxhash.xxh3_128_hexdigest(text.encode())


def package_file_digest(package: str, name: str) -> str:
    """The digest of one file of an installed package (its version file, say), found without
    importing the package: what a cached fact derived with a library's help records of it."""
    import importlib.util

    spec = importlib.util.find_spec(package)
    if spec is None or not spec.origin:
        return "absent"
    try:
        return hash_file(os.path.join(os.path.dirname(spec.origin), name))
    except OSError:
        return "absent"


def stage_key(stage: str, partition: str, code: str, params_digest: str, inputs: dict[str, str]) -> str:
    return stage_keyer(stage, code, params_digest)(partition, inputs)


def stage_keyer(stage: str, code: str, params_digest: str) -> Callable[[str, dict[str, str]], str]:
    """stage_key with the parts a stage's units share fixed: key(partition, inputs). A plan of
    10^5 units builds their text once per stage, not once per unit."""
    # The partition is part of the key: a stage may read its partition name (e.g. the state
    # index), so two partitions with equal inputs are still different units.
    head, mid = f"doughbuild-key/{KEY_FORMAT}\0{stage}\0", f"\0{code}\0{params_digest}\0"
    hexdigest = xxhash.xxh3_128_hexdigest

    def key(partition: str, inputs: dict[str, str]) -> str:
        if len(inputs) == 1:  # most units: the same text, without the sort and join
            (name, digest), = inputs.items()
            return hexdigest(f"{head}{partition}{mid}{name}={digest}\0".encode())
        tail = "".join(f"{name}={inputs[name]}\0" for name in sorted(inputs))
        return hexdigest(f"{head}{partition}{mid}{tail}".encode())
    return key


def seed_from(partition: str, inputs: dict[str, str]) -> int:
    """A stage's seed: from its partition and its data inputs' digests only. Never the code
    or the key: a comment edit must leave outputs bit-identical, so early cutoff holds."""
    return int(combine([("\0partition", partition), *inputs.items()])[:16], 16) & ((1 << 63) - 1)


def combine(items: Iterable[tuple[str, str]]) -> str:
    """Digest of a set of (name, digest) pairs, independent of order."""
    h = xxhash.xxh3_128()
    for name, d in sorted(items):
        h.update(f"{name}={d}\0".encode())
    return h.hexdigest()


# --- output digests ----------------------------------------------------------------------

class OutputHasher:
    """Digest of a stage result: array names, dtypes, shapes, bytes, and the stage's attrs."""

    def __init__(self):
        self._parts: dict[str, str] = {}

    def add_array(self, name: str, arr: np.ndarray) -> None:
        import numpy as np

        a = np.ascontiguousarray(arr)
        h = xxhash.xxh3_128()
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.view(np.uint8).reshape(-1) if a.size else b"")
        self._parts[name] = h.hexdigest()

    def add_attrs(self, attrs: dict) -> None:
        self._parts["\0attrs"] = digest_text(canonical(_clean_nan(attrs)))

    def hexdigest(self) -> str:
        return combine(self._parts.items())

    def views(self) -> dict[str, str]:
        """Digests of the arrays alone and of the attrs alone: a consumer of one view is cut
        off when only the other changes (a metric that moved while the mesh stayed)."""
        attrs = self._parts.get("\0attrs", "")
        return {"arrays": combine((k, v) for k, v in self._parts.items() if k != "\0attrs"),
                "attrs": combine([("attrs", attrs)])}


def _clean_nan(o):
    if isinstance(o, float) and math.isnan(o):
        return "NaN"
    if isinstance(o, dict):
        return {k: _clean_nan(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean_nan(v) for v in o]
    return o


# --- source files ------------------------------------------------------------------------

MEMO_ENTRIES = 256
RACY_S = 1.0  # see StatCache.digest


class StatCache:
    """path -> (size, mtime_ns, inode, digest). Persisted as JSON in the store.

    Beside the file digests, `memo` keeps facts derived from source code, under a digest of
    what they derive from (plan.py: each stage function's description), at most MEMO_ENTRIES
    of them, newest last. A reader that does not know the memo ignores it."""

    def __init__(self, path: Path | None):
        self.path = path
        self.entries: dict[str, list] = {}
        self.memo: dict[str, Any] = {}
        self.dirty = False
        self.bytes_read = 0
        self._pass: dict[str, str] | None = None  # one_pass: path -> its digest, stat'ed once
        if path is not None and path.exists():
            try:
                data = json.loads(path.read_text())
                if data.get("format") == 1:
                    self.entries = data["entries"]
                    memo = data.get("memo", {})
                    self.memo = memo if isinstance(memo, dict) else {}
            except (ValueError, KeyError, AttributeError):
                self.entries, self.memo = {}, {}  # a damaged cache only costs a re-hash

    def remember(self, key: str, value: Any) -> None:
        """Keep a derived fact (saved with the cache)."""
        self.memo.pop(key, None)
        self.memo[key] = value
        while len(self.memo) > MEMO_ENTRIES:
            del self.memo[next(iter(self.memo))]
        self.dirty = True

    def digest(self, path: str) -> str:
        if self._pass is not None:
            known = self._pass.get(path)
            if known is not None:
                return known
        st = os.stat(path)
        sig = [st.st_size, st.st_mtime_ns, st.st_ino]
        hit = self.entries.get(path)
        if hit is not None and hit[:3] == sig:
            d = hit[3]
        else:
            stated = time.time_ns()  # of the stat, not of the read's end: a 40 GB read takes minutes
            d = hash_file(path)
            self.bytes_read += st.st_size
            # git's "racy clean" rule: a file written again within one tick of the file
            # system's clock keeps its (size, mtime), so a digest is remembered only for a
            # file whose mtime is RACY_S older than its stat; a younger one is read again.
            if st.st_mtime_ns < stated - RACY_S * 1e9:
                self.entries[path] = sig + [d]
                self.dirty = True
            elif self.entries.pop(path, None) is not None:
                self.dirty = True
        if self._pass is not None:
            self._pass[path] = d
        return d

    @contextmanager
    def one_pass(self):
        """Within it, each file is stat'ed once: the no-op stamp and then the plan read every
        source file's digest, and the plan takes the stamp's (10,000 stats, 45 ms)."""
        self._pass = {}
        try:
            yield self
        finally:
            self._pass = None

    def save(self) -> None:
        if self.path is None or not self.dirty:
            return
        tmp = self.path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(json.dumps({"format": 1, "entries": self.entries, "memo": self.memo}))
        os.replace(tmp, self.path)
        self.dirty = False


def hash_file(path: str, chunk: int = 8 << 20) -> str:
    h = xxhash.xxh3_128()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()
