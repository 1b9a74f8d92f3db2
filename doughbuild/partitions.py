"""Partition discovery: which sessions, episodes and (source-defined) states exist.

Episodes come from the sources' glob patterns with named fields. All files that share
the same field values form one partition, so an episode may span several bags (two
recording PCs). States defined by a stage's output are dynamic; plan.py reads them from
the ref of the `states_from` stage.
"""

from __future__ import annotations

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
        if s.startswith("**", i):
            r.append(".*")
            i += 2
            continue
        r.append({"*": "[^/]*", "?": "[^/]"}.get(c, re.escape(c)))
        i += 1
    return "".join(r)


@gc_paused
def discover(pipeline: Pipeline, episodes_glob: str | None = None) -> Partitions:
    root = str(pipeline.root)
    episodes: dict[str, Episode] = {}
    for sname, src in pipeline.spec.sources.items():
        rx = pattern_regex(src.glob)
        g = FIELD_RE.sub("*", src.glob)
        matched = 0
        for path in sorted(glob.glob(os.path.join(root, g), recursive=True)):
            rel = os.path.relpath(path, root).replace(os.sep, "/")
            m = rx.match(rel)
            if not m or not os.path.isfile(path):
                continue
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
            matched += 1
            if "state" in f:
                ep.state_files.setdefault(sname, {}).setdefault(f["state"], []).append(path)
        if not matched:  # a mistyped glob must not read as "nothing to do"
            raise pipeline.error(("sources", sname, "glob"), f"'{src.glob}' matches no file under {root}")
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
            g = os.path.join(root, pat.replace("{session}", ep.session))
            files = sorted(p for p in glob.glob(g, recursive=True) if os.path.isfile(p))
            if not files:
                raise pipeline.error(("sessions", "inputs", iname),
                                     f"'{pat}' matches no file for session '{ep.session}' under {root}")
            sessions[ep.session][iname] = files
    return Partitions(dict(sorted(episodes.items())), dict(sorted(sessions.items())), bool(episodes_glob))


def state_sort_key(s: str) -> list:
    """The one order of state names: natural, so 2 before 10, and names that mix digits and
    words ("g2_after") compare their digit runs as numbers."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in _RUNS.findall(s)]


_RUNS = re.compile(r"\d+|\D+")
