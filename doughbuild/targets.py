"""Build targets, as make takes them: what a command is asked about.

    fps_shell              every unit of a stage
    mesh/s00_e001/3        one unit (a stage at a partition); the partition may be a glob
    mesh/s00_e001/*        a stage in one episode
    s00_e00*               every unit of the matching episodes (no stage named)
    s00_e001/3             the units of one state, and its episode's

A target that names an unknown stage or matches no episode is a usage error, with the
closest names. `closure` adds what the targets need: the units they read, transitively.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from fnmatch import fnmatchcase

from .config import UsageError


@dataclass(frozen=True)
class Target:
    stage: str | None      # None: every stage of the matching episodes
    pattern: str           # a glob over partition names (stage given) or episode names (none)
    text: str

    def matches(self, stage: str, scope) -> bool:
        if self.stage is None:  # EPISODE or EPISODE/STATE globs: the state's units and its episode's
            if scope.episode is None:
                return False
            ep, _, state = self.pattern.partition("/")
            return fnmatchcase(scope.episode, ep) and (not state or scope.state is None or
                                                       fnmatchcase(scope.state, state))
        return stage == self.stage and fnmatchcase(scope.name, self.pattern)

    def could_hold(self, episode: str) -> bool:
        """Whether units of this episode may match (to know whose states to discover)."""
        return fnmatchcase(episode, self.pattern.split("/", 1)[0])


def parse(texts: list[str], pipeline, episodes) -> list[Target]:
    stages = pipeline.spec.stages
    out = []
    for text in texts:
        stage, sep, pattern = text.partition("/")
        if text in stages:
            out.append(Target(text, "*", text))
        elif sep and stage not in stages and any(fnmatchcase(e, stage) for e in episodes):
            out.append(Target(None, text, text))  # EPISODE/STATE, as `why` has always taken it
        elif sep:
            if stage not in stages:
                raise UsageError(f"target '{text}': no stage '{stage}'{_near(stage, stages)}")
            out.append(Target(stage, pattern, text))
        elif any(fnmatchcase(e, text) for e in episodes):
            out.append(Target(None, text, text))
        else:
            raise UsageError(f"target '{text}' is neither a stage nor an episode{_near(text, [*stages, *episodes])}; "
                             "targets are STAGE, STAGE/PARTITION or an episode glob")
    return out


def _near(name: str, names) -> str:
    close = difflib.get_close_matches(name, list(names), n=3)
    return f"; did you mean {', '.join(close)}?" if close else ""


def closure(planner, decisions, targets: list[Target]) -> list:
    """The decisions of the targets' units and of every unit they read, transitively."""
    by_unit = {(d.stage, d.partition): d for d in decisions}
    by_group: dict[tuple[str, str], list] = {}
    for d in decisions:
        if d.scope.level == "state":
            by_group.setdefault((d.stage, d.scope.episode), []).append(d)
    def wanted(d) -> bool:
        if d.scope.state == "*":  # a placeholder: the states of its episode are not known yet
            return any(t.stage in (None, d.stage) and t.could_hold(d.scope.episode) for t in targets)
        return any(t.matches(d.stage, d.scope) for t in targets)

    todo = [d for d in decisions if wanted(d)]
    seen = {(d.stage, d.partition) for d in todo}
    while todo:
        d = todo.pop()
        deps = planner.unit_deps(d.stage, d.scope) if d.scope.state != "*" else []
        if d.scope.state == "*":  # its states come from its states_from unit
            sf = planner.p.spec.stages[d.stage].states_from
            deps = [] if sf.startswith("source.") else [("u", sf, d.scope.episode)]
        for kind, stage, name in deps:
            ups = [by_unit.get((stage, name))] if kind == "u" else by_group.get((stage, name), [])
            for up in ups:
                if up is not None and (up.stage, up.partition) not in seen:
                    seen.add((up.stage, up.partition))
                    todo.append(up)
    return [d for d in decisions if (d.stage, d.partition) in seen]
