"""Partition discovery: which sessions, episodes and (source-defined) states exist.

Episodes come from the sources' glob patterns with named fields. All files that share
the same field values form one partition, so an episode may span several bags (two
recording PCs). States defined by a stage's output are dynamic; plan.py reads them from
the ref of the `states_from` stage.

A pattern may be an s3://BUCKET/PREFIX/... URL (sources_s3.py): its objects are listed and
matched with the same regex, a partition's files are then URLs, and `objects` holds what the
listing said of each (ETag, size, Last-Modified: their source digest).
"""

from __future__ import annotations

import fnmatch
import glob
import os
import re
from dataclasses import dataclass, field
from fnmatch import fnmatchcase

from .bulk import gc_paused
from .config import FIELD_RE, Pipeline, SpecError


@dataclass
class Episode:
    name: str
    session: str
    files: dict[str, list[str]] = field(default_factory=dict)          # source -> files
    state_files: dict[str, dict[str, list[str]]] = field(default_factory=dict)  # source -> state -> files


@dataclass
class Partitions:
    episodes: dict[str, Episode]
    sessions: dict[str, dict[str, list[str]]]   # session -> input name -> files
    filtered: bool = False                       # --episodes narrowed the set (dataset stages skip)
    objects: dict = field(default_factory=dict)  # URL -> sources_s3.ObjectInfo, for s3:// patterns

    def session_of(self, episode: str) -> str:
        return self.episodes[episode].session


def pattern_regex(pattern: str) -> re.Pattern:
    out, i = [], 0
    for m in FIELD_RE.finditer(pattern):
        out.append(_glob_to_re(pattern[i:m.start()]))
        out.append(f"(?P<{m.group(1)}>[^/]+)")
        i = m.end()
    out.append(_glob_to_re(pattern[i:]))
    return re.compile("^" + "".join(out) + "$")


def _glob_to_re(s: str) -> str:
    r, i = [], 0
    while i < len(s):
        c = s[i]
        if s.startswith("**/", i):  # zero or more folders, as glob's recursive **
            r.append("(?:.*/)?")
            i += 3
            continue
        if s.startswith("**", i):
            r.append(".*")
            i += 2
            continue
        r.append({"*": "[^/]*", "?": "[^/]"}.get(c, re.escape(c)))
        i += 1
    return "".join(r)


def _local_matches(root: str, pattern: str, rx: re.Pattern) -> list[tuple[str, re.Match]]:
    out = []
    for path, rel in local_files(root, FIELD_RE.sub("*", pattern)):
        m = rx.match(rel)
        if m:
            out.append((path, m))
    return out


def local_files(root: str, pattern: str) -> list[tuple[str, str]]:
    """(path, path relative to root) of every file that glob.glob(root/pattern) finds, sorted
    by path. A relative pattern without `**` is walked folder by folder with os.scandir, whose
    entries know a file from a folder without a stat each (10,000 episodes: 4x faster than
    glob, relpath and isfile); the relative path is the walk's, not os.path.relpath's. As in
    glob, a wildcard part skips hidden names unless it starts with a dot, and a literal part
    names one entry."""
    parts = pattern.split("/")
    if "**" in pattern or os.path.isabs(pattern) or any(p in ("", ".", "..") for p in parts):
        return [(f, os.path.relpath(f, root).replace(os.sep, "/"))
                for f in sorted(glob.glob(os.path.join(root, pattern), recursive=True)) if os.path.isfile(f)]
    level = [(root, "")]  # (folder, its path relative to root)
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        found = []
        if not glob.has_magic(part):
            for folder, rel in level:
                path = os.path.join(folder, part)
                if os.path.isfile(path) if last else os.path.isdir(path):
                    found.append((path, f"{rel}/{part}" if rel else part))
        else:
            match = re.compile(fnmatch.translate(part)).match
            hidden = part.startswith(".")
            for folder, rel in level:
                try:
                    entries = list(os.scandir(folder))
                except OSError:  # unreadable or gone: glob finds nothing there either
                    continue
                for e in entries:
                    name = e.name
                    if (hidden or name[0] != ".") and match(name) and (e.is_file() if last else e.is_dir()):
                        found.append((e.path, f"{rel}/{name}" if rel else name))
        level = found
    level.sort()
    return level


def _object_matches(pipeline: Pipeline, loc: tuple, pattern: str, rx: re.Pattern,
                    objects: dict) -> list[tuple[str, re.Match]]:
    from .sources_s3 import list_matching
    from .store import StoreError

    try:
        found = list_matching(pattern, rx)
    except StoreError as e:
        raise pipeline.error(loc, str(e)) from None
    for info, _ in found:
        objects[info.url] = info
    return [(info.url, m) for info, m in found]


def _where(pattern: str, root: str) -> str:
    if pattern.startswith("s3://"):
        from .sources_s3 import literal_prefix

        bucket, prefix = literal_prefix(pattern)
        return f"s3://{bucket}/{prefix}" if prefix else f"s3://{bucket}"
    return root


@gc_paused
def discover(pipeline: Pipeline, episodes_glob: str | None = None) -> Partitions:
    root = str(pipeline.root)
    episodes: dict[str, Episode] = {}
    objects: dict = {}
    for sname, src in pipeline.spec.sources.items():
        rx = pattern_regex(src.glob)
        loc = ("sources", sname, "glob")
        matches = (_object_matches(pipeline, loc, src.glob, rx, objects) if src.glob.startswith("s3://")
                   else _local_matches(root, src.glob, rx))
        for path, m in matches:
            f = m.groupdict()
            ep_name = f["episode"]
            session = f.get("session") or "default"
            ep = episodes.get(ep_name)
            if ep is None:
                ep = episodes[ep_name] = Episode(ep_name, session)
            elif ep.session != session:
                raise SpecError(f"{pipeline.path}: sources.{sname}.glob: episode '{ep_name}' appears in sessions "
                                f"'{ep.session}' and '{session}'; episode names must be unique")
            ep.files.setdefault(sname, []).append(path)
            if "state" in f:
                ep.state_files.setdefault(sname, {}).setdefault(f["state"], []).append(path)
        if not matches:  # a mistyped glob must not read as "nothing to do"
            raise pipeline.error(loc, f"'{src.glob}' matches no file under {_where(src.glob, root)}")
    if episodes_glob:
        every = episodes
        episodes = {k: v for k, v in episodes.items() if fnmatchcase(k, episodes_glob)}
        if not episodes:
            raise SpecError(f"--episodes '{episodes_glob}' matches none of the {len(every)} episodes of "
                            f"{pipeline.path} (e.g. {', '.join(list(every)[:3])})")
    sessions: dict[str, dict[str, list[str]]] = {}
    for ep in episodes.values():
        if ep.session in sessions:
            continue
        sessions[ep.session] = {}
        for iname, pat in pipeline.spec.sessions.inputs.items():
            p = pat.replace("{session}", ep.session)
            loc = ("sessions", "inputs", iname)
            if p.startswith("s3://"):
                files = [u for u, _ in _object_matches(pipeline, loc, p, pattern_regex(p), objects)]
            else:
                files = [f for f, _ in local_files(root, p)]
            if not files:
                raise pipeline.error(loc, f"'{pat}' matches no file for session '{ep.session}' under "
                                     f"{_where(p, root)}")
            sessions[ep.session][iname] = files
    return Partitions(dict(sorted(episodes.items())), dict(sorted(sessions.items())), bool(episodes_glob), objects)


def state_sort_key(s: str) -> list:
    """The one order of state names: natural, so 2 before 10, and names that mix digits and
    words ("g2_after") compare their digit runs as numbers."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in _RUNS.findall(s)]


_RUNS = re.compile(r"\d+|\D+")
