"""The no-op stamp: one digest of everything a whole plan reads, kept when a plan finds
every unit fresh, so the next build with the same digest says "N fresh" without reading
the refs or deciding a unit (10,000 episodes x 12 stages: most of a no-op's second).

What the digest covers, and why that is all a plan reads:
  - the engine's own sources (doughbuild/*.py): a planner fix must re-plan;
  - the validated pipeline, and each stage as the planner prepared it: its code digest
    (through the stat cache, as the plan takes it), parameters, inputs, and the overrides
    that apply to it (the pipeline's, the review's and --set's alike);
  - the partitions: every episode and session with each source file's path and content
    digest (through the stat cache);
  - the store: refs.log and tables.log by (size, mtime_ns, inode). They are only appended
    to (every append changes the size) or replaced (a new inode). Each stage's objects/
    folder by (mtime_ns, inode): adding or removing an artifact folder changes its mtime.

A folder changed twice within one tick of the file system's clock keeps its mtime, so a
stamp is kept only when every mtime it records is MARGIN_S older than the plan (git's
"racy clean" rule): the first no-op right after a build plans in full, a later one uses
the stamp. Stamps are taken before the plan reads what they describe, so a change during
the plan makes the next build miss, never hit wrongly.

Only local stores with local sources and whole builds (no targets, no --force) are stamped.
The stamps live in the store folder as noop.json, the latest KEEP digests (one per
--episodes filter, say); a missing or damaged file only costs a full plan.
"""

from __future__ import annotations

import json
import os
import stat
import time
import uuid
from pathlib import Path

import xxhash

from .keys import canonical

FORMAT = 1
MARGIN_S = 1.0
KEEP = 8
FILE = "noop.json"


class Stamp:
    """The digest of what a whole plan of `planner` reads now; `fresh()` the unit counts per
    stage that a plan with this digest found all fresh, `keep(counts)` records them."""

    def __init__(self, digest: str, mtimes: list[int], path: Path, started: float):
        self.digest, self.mtimes, self.path, self.started = digest, mtimes, path, started

    @classmethod
    def of(cls, planner) -> Stamp | None:
        """None where a plan cannot be stamped: a store or sources not on this machine, or a
        parameter value JSON cannot hold (canonical() refuses it)."""
        store, parts = planner.store, planner.parts
        if not isinstance(store.root, Path) or parts.objects:
            return None
        started = time.time()
        h = xxhash.xxh3_128(f"doughbuild-noop/{FORMAT}\0".encode())
        digest = planner.statcache.digest
        here = os.path.dirname(os.path.abspath(__file__))
        for name in sorted(os.listdir(here)):
            if name.endswith(".py"):
                h.update(f"{name}\0{digest(os.path.join(here, name))}\0".encode())
        stages = [[name, info.level, info.fn_ref, info.code, info.sorted_inputs, info.views, info.params,
                   [(match, path, value) for match, path, value, _ in info.patches]]
                  for name, info in planner.stages.items()]
        try:
            h.update(canonical([str(planner.p.path), planner.p.spec_json, stages]).encode())
        except (TypeError, ValueError):
            return None
        h.update(f"\0filtered={parts.filtered}\0".encode())
        for e, ep in parts.episodes.items():
            h.update(f"e\0{e}\0{ep.session}\0".encode())
            for src, files in ep.files.items():
                h.update(f"f\0{src}\0".encode())
                h.update("".join(f"{f}\0{digest(f)}\0" for f in files).encode())
            for src, states in ep.state_files.items():
                h.update(canonical([src, states]).encode())
        for s, inputs in parts.sessions.items():
            h.update(f"s\0{s}\0".encode())
            for name, files in inputs.items():
                h.update(f"i\0{name}\0".encode())
                h.update("".join(f"{f}\0{digest(f)}\0" for f in files).encode())
        mtimes = []
        paths = [store.refs_path, store.tables_path] + [store.objects / name for name in planner.stages]
        for p in paths:
            try:
                st = os.stat(p)
            except FileNotFoundError:
                h.update(f"{p}\0absent\0".encode())
                continue
            h.update(f"{p}\0{st.st_size if stat.S_ISREG(st.st_mode) else 0}\0{st.st_mtime_ns}\0{st.st_ino}\0".encode())
            mtimes.append(st.st_mtime_ns)
        return cls(h.hexdigest(), mtimes, store.root / FILE, started)

    def fresh(self) -> dict[str, int] | None:
        entry = self._entries().get(self.digest)
        return dict(entry) if isinstance(entry, dict) else None

    def keep(self, counts: dict[str, int]) -> bool:
        """Record that the plan found these units all fresh; False (nothing kept) when a stamp
        may be racy, or the store folder cannot be written."""
        if any(m >= (self.started - MARGIN_S) * 1e9 for m in self.mtimes):
            return False
        entries = self._entries()
        entries.pop(self.digest, None)
        entries[self.digest] = dict(counts)
        while len(entries) > KEEP:
            del entries[next(iter(entries))]
        tmp = self.path.with_name(f"{FILE}.{uuid.uuid4().hex[:8]}")
        try:
            tmp.write_text(json.dumps({"format": FORMAT, "stamps": entries}))
            os.replace(tmp, self.path)
        except OSError:
            tmp.unlink(missing_ok=True)
            return False
        return True

    def _entries(self) -> dict:
        try:
            data = json.loads(self.path.read_bytes())
            stamps = data["stamps"] if data.get("format") == FORMAT else {}
            return stamps if isinstance(stamps, dict) else {}
        except (OSError, ValueError, KeyError, AttributeError, TypeError):
            return {}

