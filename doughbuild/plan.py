"""The planner: for every (stage, partition), fresh or stale, and if stale exactly one reason.

Reasons (kind: detail), checked in this order:
  missing    never built, or its artifact is gone from the store
  failed     the same key failed last time (the error is shown)
  corrupt    `verify` found the stored bytes differ from their digest
  code       the stage's code digest changed (names the module)
  override   a parameter changed and the change came from an override / review / --set
  params     a parameter changed (names it, old -> new)
  input      an input's content digest changed (names the input)
  upstream   an upstream unit rebuilds first; this unit's key is known only after it
             (it may turn out fresh: early cutoff)

The planner reads refs and tables from the store and never runs a stage. The runner calls
`plan_stage` stage by stage, so downstream decisions see what upstream produced.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from fnmatch import fnmatchcase
from operator import attrgetter
from typing import Any, Callable

from .bulk import gc_paused
from .config import Pipeline, SpecError, format_validation_error, input_views, stage_inputs
from .keys import StatCache, canonical, combine, digest_text, package_file_digest, stage_key, stage_keyer
from .partitions import Partitions, state_sort_key
from .stageapi import StageLoadError, add_pythonpath, code_digest, describe, explicit_version_digest
from .store import Store

RANK = {"session": 0, "episode": 1, "state": 2, "dataset": 3}


@dataclass(frozen=True)
class Scope:
    level: str
    name: str
    session: str | None = None
    episode: str | None = None
    state: str | None = None

    def as_dict(self) -> dict:
        return {"session": self.session, "episode": self.episode, "state": self.state}


@dataclass
class Reason:
    kind: str
    detail: str

    def __str__(self) -> str:
        return f"{self.kind}: {self.detail}"


@dataclass(slots=True)  # one per input per unit (not frozen: a frozen dataclass is twice as slow to make)
class Load:
    """How a worker gets one input: source files, one upstream artifact, or a fan-in of
    upstream artifacts (with the partitions left out and why). `view` "attrs" passes only
    the upstream metrics (a `STAGE#attrs` input), "arrays" only the arrays (`STAGE#arrays`)."""

    kind: str                                      # files | artifact | fanin
    files: tuple[str, ...] = ()
    artifacts: dict[str, tuple[str, str]] = field(default_factory=dict)  # partition -> (stage, key)
    excluded: dict[str, str] = field(default_factory=dict)
    view: str = "full"

    def keys(self) -> object:
        """What provenance records of this input: file names, or stage/key per partition."""
        if self.kind == "files":
            return [os.path.basename(f) for f in self.files]
        named = {n: f"{s}/{k}" for n, (s, k) in self.artifacts.items()}
        return next(iter(named.values())) if self.kind == "artifact" else named


@dataclass(slots=True)  # 10^5 of them per plan: slots make them cheaper to create and read
class Decision:
    stage: str
    scope: Scope
    status: str                        # fresh | stale | pending | blocked | failed (after a run)
    reason: Reason | None = None
    key: str | None = None
    params: dict | None = None
    params_digest: str = ""
    code: str = ""
    inputs: dict[str, str] = field(default_factory=dict)
    loads: dict[str, Load] = field(default_factory=dict)
    overrides: dict[str, str] = field(default_factory=dict)
    base: str | None = None            # --force: the key this unit has unforced (its own key is salted)

    @property
    def partition(self) -> str:
        return self.scope.name


@dataclass
class _StageInfo:
    name: str
    level: str
    fn_ref: str
    inputs: dict[str, tuple[str, str]]
    views: dict[str, str]             # argument -> 'attrs' | 'arrays' (one view of an upstream)
    params: dict
    code: str
    code_files: tuple
    patches: list                      # [(match, subpath list, value, label)]
    validate: Any                      # params dict -> canonical dict
    cache: dict = field(default_factory=dict)

    def __post_init__(self):
        self.sorted_inputs = sorted(self.inputs.items())
        self.single: dict[str, str] = {}   # argument -> upstream level, for inputs of one upstream unit


class Planner:
    def __init__(self, pipeline: Pipeline, store: Store, parts: Partitions,
                 sets: list[str] | None = None, extra_overrides: list[tuple[str, dict, str]] | None = None,
                 statcache: StatCache | None = None, before_import: Callable[[list[str]], None] | None = None):
        self.p = pipeline
        # Called once, before the plan first imports a stage's module: its code is new to this
        # store's stat cache, so a build is about to run (project.build_locked starts a slow
        # executor then, beside the imports), with the stages it will most likely run (new_code)
        self.before_import = before_import
        self.store = store
        self.parts = parts
        self.statcache = statcache or StatCache(None)
        self.decided: dict[tuple[str, str], Decision] = {}
        self._stored: dict[str, set[str]] = {}  # stage -> keys in objects/, listed once per plan
        self._scopes: dict[str, tuple[list[Scope], list[Decision]]] = {}
        self.skipped_dataset = False
        self._episode_scopes: list[Scope] | None = None  # the same for every episode-level stage
        self._by_session: dict[str, list[str]] | None = None
        self._root_prefix = os.path.join(os.path.normpath(str(pipeline.root)), "")
        # While plan() runs: the stages it planned whose every unit is fresh (a reader of one
        # need not look each unit up; nothing else decides units meanwhile)
        self._settled: set[str] | None = None
        add_pythonpath(str((pipeline.root / d).resolve()) for d in pipeline.spec.pythonpath)
        overrides = [(o.match, o.set, f"overrides[{i}] (match '{o.match}', line {pipeline.line_of('overrides', i)})")
                     for i, o in enumerate(pipeline.spec.overrides)]
        overrides += list(extra_overrides or [])
        overrides += [("*", patch, "--set") for patch in _parse_sets(sets or [], pipeline)]
        self.stages = {name: self._prepare(name, overrides) for name in pipeline.order}

    # --- set-up -------------------------------------------------------------------------
    def _prepare(self, name: str, overrides) -> _StageInfo:
        st = self.p.spec.stages[name]
        code, files = explicit_version_digest(st.version) if st.version else code_digest(st.function)
        facts = self._stage_facts(name, st, None if st.version else code)
        wired = stage_inputs(st)
        for arg in wired:
            if arg not in facts["inputs"]:
                raise self.p.error(("stages", name, "inputs", arg), f"'{st.function}' has no input argument '{arg}'; "
                                   f"its inputs are {list(facts['inputs'])}")
        for arg in facts["inputs"]:
            if arg not in wired and arg not in facts["optional"]:
                raise self.p.error(("stages", name, "inputs"), f"input '{arg}' of '{st.function}' is not wired")
        for arg, (kind, ref) in wired.items():
            if kind == "stage" and st.partition != "dataset" and self.p.spec.stages[ref].partition == "dataset":
                raise self.p.error(("stages", name, "inputs", arg), "only dataset-level stages may read a dataset-level stage")
        if not facts["model"] and st.params:
            raise self.p.error(("stages", name, "params"), f"'{st.function}' takes no params")
        patches = []
        for match, patch, label in overrides:
            for dotted, value in patch.items():
                stage, _, sub = dotted.partition(".")
                if stage not in self.p.spec.stages:
                    raise SpecError(f"{label}: '{dotted}': unknown stage '{stage}'")
                if not sub:
                    raise SpecError(f"{label}: '{dotted}': expected STAGE.PARAM")
                if stage == name:
                    patches.append((match, sub.split("."), value, label))

        def validate(raw: dict, loc=("stages", name, "params"), label=None) -> dict:
            if not facts["model"]:
                return {}
            try:
                text = canonical(raw)
            except TypeError:  # e.g. a YAML date: not a memo key, but the model may take it
                text = None
            hit = facts["valid"].get(text) if text is not None else None
            if hit is not None:
                return _deepcopy(hit)
            from pydantic import ValidationError  # here: a no-op plan validates from its memo

            model = self._describe(name, st).params_model
            try:
                out = model.model_validate(raw).model_dump(mode="json")
            except ValidationError as e:
                msg = format_validation_error(e, self.p.path, self.p._lines, loc)
                if label:
                    msg = f"{label}: {msg}"
                raise SpecError(msg) from None
            if text is not None:
                facts["valid"][text] = _deepcopy(out)
                self.statcache.dirty = True
            return out

        info = _StageInfo(name, st.partition, st.function, wired, input_views(st), st.params, code, files,
                          patches, validate)
        for arg, (kind, ref) in wired.items():
            if kind == "stage":
                up = self.p.spec.stages[ref].partition
                if not (RANK[up] > RANK[st.partition] or (st.partition == "dataset" and up != "dataset")):
                    info.single[arg] = up
        validate(st.params)  # fail at load time, with the line, not at run time
        for _, path, value, label in patches:  # each override alone must fit the model too
            raw = _deepcopy(st.params)
            _set_path(raw, path, value)
            validate(raw, label=label)
        return info

    def _describe(self, name: str, st):
        try:
            return describe(st.function)
        except StageLoadError as e:
            raise self.p.error(("stages", name, "function"), str(e)) from None

    def _stage_facts(self, name: str, st, code: str | None) -> dict:
        """What planning needs of a stage function: its input names, which are optional, whether
        it takes params, and the validated form of each raw params dict met so far. Getting them
        imports the stage's module (numpy, Open3D, ...: most of a no-op's time), so they are
        kept in the stat cache under the function's code digest (which covers its module and
        the modules of its package that it imports) and the stage API's own sources: while
        those are unchanged, a plan never imports a stage. A stage with an explicit `version:`
        is always described afresh."""
        key, facts = self._known_facts(st, code)
        if facts is not None:
            return facts
        if self.before_import is not None:
            hook, self.before_import = self.before_import, None
            hook(self.new_code())
        desc = self._describe(name, st)
        facts = {"inputs": list(desc.inputs), "optional": sorted(desc.optional),
                 "model": desc.params_model is not None, "valid": {}}
        if key:
            self.statcache.remember(key, facts)
        return facts

    def _known_facts(self, st, code: str | None) -> tuple[str | None, dict | None]:
        """(the stat cache's key for the stage's facts, the facts if it holds them)."""
        key = combine([("function", st.function), ("code", code), ("api", _api_digest())]) if code else None
        facts = self.statcache.memo.get(key) if key else None
        return key, facts if facts is not None and {"inputs", "optional", "model", "valid"} <= facts.keys() else None

    def new_code(self) -> list[str]:
        """The stages whose code is new to this store's stat cache (or that have an explicit
        `version:`), and every stage that reads one, directly or not, in pipeline order: what
        a build about to run will most likely run."""
        new: set[str] = set()
        for name in self.p.order:
            st = self.p.spec.stages[name]
            if st.version or self._known_facts(st, code_digest(st.function)[0])[1] is None or \
                    any(kind == "stage" and ref in new for kind, ref in stage_inputs(st).values()):
                new.add(name)
        return [name for name in self.p.order if name in new]

    # --- partitions ---------------------------------------------------------------------
    def scopes(self, stage: str) -> tuple[list[Scope], list[Decision]]:
        """(scopes, placeholder decisions for episodes whose states are not known yet)."""
        if stage in self._scopes:
            return self._scopes[stage]
        info = self.stages[stage]
        out: list[Scope] = []
        placeholders: list[Decision] = []
        if info.level == "session":
            out = [Scope("session", s, session=s) for s in self.parts.sessions]
        elif info.level == "episode":
            if self._episode_scopes is None:
                self._episode_scopes = [Scope("episode", e, session=ep.session, episode=e)
                                        for e, ep in self.parts.episodes.items()]
            out = self._episode_scopes
        elif info.level == "dataset":
            if self.parts_filtered:
                self.skipped_dataset = True
            else:
                out = [Scope("dataset", "all")]
        else:
            for e in self.parts.episodes:
                states, placeholder = self.episode_states(stage, e)
                out += states
                if placeholder is not None:
                    placeholders.append(placeholder)
        self._scopes[stage] = (out, placeholders)
        return out, placeholders

    def episode_states(self, stage: str, episode: str) -> tuple[list[Scope], Decision | None]:
        """The state scopes of a state-level stage in one episode, or a placeholder decision
        while its states_from stage has not run there (pending) or failed there (blocked)."""
        ep = self.parts.episodes[episode]
        sf = self.p.spec.stages[stage].states_from
        if sf.startswith("source."):
            states = sorted(ep.state_files.get(sf[7:], {}), key=state_sort_key)
        else:
            d = self.decided.get((sf, episode))
            if d is not None and d.status != "fresh":
                status = "pending" if d.status in ("stale", "pending") else "blocked"
                why = (Reason("upstream", f"states of {episode} are known after '{sf}' runs") if status == "pending"
                       else Reason("blocked", f"blocked by FAILED {sf} {episode}"))
                return [], Decision(stage, Scope("state", f"{episode}/*", ep.session, episode, "*"), status, why)
            ref = self.store.refs.get((sf, episode))
            states = list(ref.partitions or []) if ref is not None and ref.status == "ok" else []
        return [Scope("state", f"{episode}/{s}", ep.session, episode, s) for s in states], None

    def unit_deps(self, stage: str, sc: Scope) -> list[tuple[str, str, str]]:
        """What a unit waits for, by structure alone (before anything is decided): ("u", stage,
        partition) for one upstream unit, ("g", stage, episode) for every unit of a state-level
        stage in one episode (a fan-in)."""
        out = []
        for _, (kind, up) in self.stages[stage].sorted_inputs:
            if kind != "stage":
                continue
            ul = self.stages[up].level
            if not (RANK[ul] > RANK[sc.level] or (sc.level == "dataset" and ul != "dataset")):
                out.append(("u", up, _ancestor(sc, ul)))
                continue
            episodes = ([sc.episode] if sc.level == "episode" else self.episodes_of(sc.session)
                        if sc.level == "session" else list(self.parts.episodes))
            if ul == "state":
                out += [("g", up, e) for e in episodes]
            elif ul == "episode":
                out += [("u", up, e) for e in episodes]
            else:  # a dataset unit reading a session stage
                out += [("u", up, s) for s in self.parts.sessions]
        return out

    def episodes_of(self, session: str) -> list[str]:
        if self._by_session is None:
            self._by_session = {}
            for e, ep in self.parts.episodes.items():
                self._by_session.setdefault(ep.session, []).append(e)
        return self._by_session.get(session, [])

    @property
    def parts_filtered(self) -> bool:
        return self.parts.filtered

    def forget_scopes(self, stage: str) -> None:
        self._scopes.pop(stage, None)

    # --- decisions ----------------------------------------------------------------------
    def plan(self) -> list[Decision]:
        """Decide every unit of every stage, looking ahead through stale upstream units."""
        out = []
        self._settled = set()
        try:
            for stage in self.p.order:
                decisions = self.plan_stage(stage)
                if all(d.status == "fresh" for d in decisions):
                    self._settled.add(stage)
                out += decisions
        finally:
            self._settled = None
        return out

    @gc_paused
    def plan_stage(self, stage: str) -> list[Decision]:
        self.forget_scopes(stage)
        scopes, placeholders = self.scopes(stage)
        decisions = self._decide_all(stage, scopes) + placeholders
        decided = self.decided
        for d in decisions:
            decided[(stage, d.scope.name)] = d
        return decisions

    def _decide_all(self, stage: str, scopes: list[Scope]) -> list[Decision]:
        """decide() for every scope of a stage. Where the stage's parameters are the same in
        every partition and each input is one upstream unit or source files (most stages), a
        unit that is fresh is recognised in one tight loop, by decide()'s own rules (same key,
        a good ref, its artifact stored); every other unit goes through decide(), which says
        why. A no-op plan of 120,000 units spends most of its time here."""
        info = self.stages[stage]
        if info.patches or any(kind == "stage" and arg not in info.single for arg, (kind, _) in info.sorted_inputs):
            return [self.decide(stage, sc) for sc in scopes]
        params, pdigest, sources = self._params_for(info, scopes[0]) if scopes else (None, "", {})
        # Per input: (argument, kind, upstream, the upstream partition of a scope, view, whether
        # every upstream unit is known fresh)
        settled = self._settled or ()
        spec = [(arg, kind, ref, _ANCESTOR[info.single[arg]] if arg in info.single else None,
                 info.views.get(arg, "full"), ref in settled) for arg, (kind, ref) in info.sorted_inputs]
        stored = self._stored.get(stage)
        if stored is None:
            stored = self._stored[stage] = self.store.object_keys(stage)
        refs_get, decided_get, code, digest = self.store.refs.get, self.decided.get, info.code, self.statcache.digest
        key_of = stage_keyer(stage, code, pdigest)
        out = []
        for sc in scopes:
            old = refs_get((stage, sc.name))
            if old is None or old.status != "ok":
                out.append(self.decide(stage, sc))
                continue
            inputs, loads = {}, {}
            for arg, kind, ref, part_of, view, fresh_up in spec:
                if part_of is None:  # source files
                    files = self._files(kind, ref, sc)
                    inputs[arg] = combine((self._relative(f), digest(f)) for f in files)
                    loads[arg] = Load("files", files=tuple(files))
                    continue
                part = part_of(sc)
                unit = (ref, part)
                if not fresh_up:
                    up = decided_get(unit)
                    if up is not None and up.status != "fresh":
                        break
                got = refs_get(unit)
                if got is None or got.status != "ok":
                    break
                inputs[arg] = got.digest if view == "full" else _view_digest(got, view)
                loads[arg] = Load("artifact", (), {part: (ref, got.key)}, {}, view)
            else:
                key = key_of(sc.name, inputs)
                base = None
                if old.base == key:  # a --force rebuild of exactly this: its artifact stands
                    key, base = old.key, old.base
                if key == old.key and key in stored:
                    out.append(Decision(stage, sc, "fresh", None, key, params, pdigest, code, inputs, loads, sources,
                                        base))
                    continue
            out.append(self.decide(stage, sc))
        return out

    def _params_for(self, info: _StageInfo, scope: Scope) -> tuple[dict, str, dict]:
        applied = tuple(i for i, (match, _, _, _) in enumerate(info.patches) if _matches(match, scope)) \
            if info.patches else ()
        hit = info.cache.get(applied)
        if hit is None:
            raw = _deepcopy(info.params)
            sources = {}
            label = None
            for i in applied:
                _, path, value, label = info.patches[i]
                _set_path(raw, path, value)
                sources[".".join(path)] = label
            params = info.validate(raw, label=label)
            hit = info.cache[applied] = (params, digest_text(canonical(params)), sources)
        return hit

    def decide(self, stage: str, scope: Scope) -> Decision:
        info = self.stages[stage]
        params, pdigest, sources = self._params_for(info, scope)
        d = Decision(stage, scope, "stale", params=params, params_digest=pdigest, code=info.code, overrides=sources)
        pending = blocked = None
        refs, decided = self.store.refs, self.decided
        for arg, (kind, ref) in info.sorted_inputs:
            if kind == "stage":
                level = info.single.get(arg)
                if level is not None:  # the common case, inline: one upstream unit, final and good
                    part = _ancestor(scope, level)
                    up = decided.get((ref, part))
                    got = refs.get((ref, part)) if up is None or up.status == "fresh" else None
                    if got is not None and got.status == "ok":
                        view = info.views.get(arg, "full")
                        d.inputs[arg] = got.digest if view == "full" else _view_digest(got, view)
                        d.loads[arg] = Load("artifact", artifacts={part: (ref, got.key)}, view=view)
                        continue
                dig, load, why = self._stage_input(ref, scope, info.views.get(arg, "full"))
                if why is not None:
                    if why.kind == "upstream":
                        pending = pending or why
                    else:
                        blocked = blocked or why
                    continue
            else:
                files = self._files(kind, ref, scope)
                dig = combine((self._relative(f), self.statcache.digest(f)) for f in files)
                load = Load("files", files=tuple(files))
            d.inputs[arg] = dig
            d.loads[arg] = load
        old = refs.get((stage, scope.name))
        if blocked is not None:
            d.status, d.reason = "blocked", blocked
            return d
        if pending is not None:
            d.status = "pending"
            d.reason = self._own_change(info, d, old) or pending
            return d
        d.key = stage_key(stage, scope.name, info.code, pdigest, d.inputs)
        if old is not None and old.base == d.key:  # a --force rebuild of exactly this: its artifact stands
            d.key, d.base = old.key, old.base
        d.reason = self._reason(info, d, old)
        d.status = "fresh" if d.reason is None else "stale"
        return d

    def _relative(self, path: str) -> str:
        """`path` relative to the pipeline's folder (os.path.relpath costs 18 µs a call)."""
        root = self._root_prefix
        return path[len(root):] if path.startswith(root) else os.path.relpath(path, root)

    def _stage_input(self, up: str, scope: Scope, view: str = "full"):
        """(digest, load spec, blocking reason) for an upstream stage's output(s), or one view
        of it (`view`: full, attrs, arrays), keyed by that view's own digest."""
        upinfo = self.stages[up]
        fan_in = RANK[upinfo.level] > RANK[scope.level] or (scope.level == "dataset" and upinfo.level != "dataset")
        if not fan_in:
            part = _ancestor(scope, upinfo.level)
            got = self._one(up, part)
            if isinstance(got, Reason):
                return None, None, got
            return _view_digest(got, view), Load("artifact", artifacts={part: (up, got.key)}, view=view), None
        # fan-in: every partition of the finer upstream stage inside this scope
        if scope.level == "episode" and upinfo.level == "state":  # one episode's states: no scan of all
            inside, ph = self.episode_states(up, scope.episode)
            placeholders = [ph] if ph is not None else []
        else:
            scopes, placeholders = self.scopes(up)
            inside = [s for s in scopes if _within(s, scope)]
        for ph in placeholders:
            if _within(ph.scope, scope) and ph.status == "pending":
                return None, None, Reason("upstream", f"'{up}' partitions of {ph.scope.episode} are not known yet")
        items, excluded = {}, {}
        for s in inside:
            got = self._one(up, s.name)
            if isinstance(got, Reason):
                if got.kind == "upstream":
                    return None, None, got
                excluded[s.name] = got.detail
            else:
                items[s.name] = (up, got.key, _view_digest(got, view))
        for ph in placeholders:
            if _within(ph.scope, scope):
                excluded[ph.scope.name] = ph.reason.detail if ph.reason else "blocked"
        dig = combine([(n, v[2]) for n, v in items.items()] + [(n, "excluded") for n in excluded])
        return dig, Load("fanin", artifacts={n: (v[0], v[1]) for n, v in items.items()}, excluded=excluded,
                         view=view), None

    def _one(self, up: str, part: str):
        d = self.decided.get((up, part))
        if d is not None and d.status != "fresh":
            if d.status in ("stale", "pending"):
                return Reason("upstream", f"'{up}' for {part} rebuilds first")
            if d.status == "blocked" and d.reason is not None:
                return Reason("blocked", d.reason.detail)  # name the root cause, not the messenger
        ref = self.store.refs.get((up, part))
        if ref is not None and ref.status == "failed":
            return Reason("blocked", f"blocked by FAILED {up} {part}: {_first_line(ref.error)}")
        if ref is None or ref.status != "ok" or (d is not None and d.status != "fresh"):
            return Reason("blocked", f"'{up}' has no output for {part}" +
                          (f" ({ref.status})" if ref is not None else ""))
        return ref

    def _files(self, kind: str, name: str, scope: Scope) -> list[str]:
        if kind == "session":
            sessions = [scope.session] if scope.session else list(self.parts.sessions)
            return [f for s in sessions for f in self.parts.sessions.get(s, {}).get(name, [])]
        eps = [scope.episode] if scope.episode else [e for e, ep in self.parts.episodes.items()
                                                     if scope.session is None or ep.session == scope.session]
        out = []
        for e in eps:
            ep = self.parts.episodes[e]
            if scope.state is not None and name in ep.state_files:
                out += ep.state_files[name].get(scope.state, [])
            else:
                out += ep.files.get(name, [])
        return out

    # --- reasons ------------------------------------------------------------------------
    def _reason(self, info: _StageInfo, d: Decision, old) -> Reason | None:
        if old is None:
            return Reason("missing", "never built")
        if old.key == d.key:
            if old.status == "failed":
                return Reason("failed", f"failed last time: {_first_line(old.error)}")
            if old.status == "corrupt":
                return Reason("corrupt", old.error or "stored bytes do not match their digest")
            stored = self._stored.get(d.stage)
            if stored is None:
                stored = self._stored[d.stage] = self.store.object_keys(d.stage)
            if d.key not in stored:
                return Reason("missing", "artifact is not in the store")
            return None
        own = self._own_change(info, d, old)
        if own:
            return own
        for arg in sorted(set(d.inputs) | set(old.inputs)):
            if d.inputs.get(arg) != old.inputs.get(arg):
                kind, ref = info.inputs.get(arg, ("?", arg))
                if kind == "stage":
                    return Reason("input", f"{arg}: output of '{ref}' changed")
                return Reason("input", f"{arg}: {kind} files '{ref}' changed{self._files_changed(d, arg, old)}")
        return Reason("code", "key recipe changed (doughbuild upgrade)")

    def _own_change(self, info: _StageInfo, d: Decision, old) -> Reason | None:
        if old is None:
            return Reason("missing", "never built")
        if old.code != d.code:
            before = dict(self.store.tables.get(old.code) or [])
            now = dict(info.code_files)
            changed = sorted(m for m in set(before) | set(now) if before.get(m) != now.get(m))
            detail = ", ".join(changed[:4]) + (" ..." if len(changed) > 4 else "") if changed else "digest differs"
            return Reason("code", f"{detail} changed")
        if old.params != d.params_digest:
            before = self.store.tables.get(old.params)
            diffs = _dict_diff(before, d.params) if isinstance(before, dict) else []
            text = "; ".join(f"{k}: {_short(a)} → {_short(b)}" for k, a, b in diffs[:3]) or "parameters differ"
            if len(diffs) > 3:
                text += f"; and {len(diffs) - 3} more"
            keys = [k for k, _, _ in diffs]
            if keys and all(k.startswith("rejected") for k in keys) and any("reviews.yaml" in (d.overrides.get(k) or
                                                                            old.overrides.get(k) or "") for k in keys):
                return Reason("override", f"review: rejections in reviews.yaml changed ({text})")
            now = sorted({d.overrides[k] for k in keys if k in d.overrides})
            gone = sorted({old.overrides[k] for k in keys if k in old.overrides and k not in d.overrides})
            if keys and all(k in d.overrides for k in keys):  # this run's overrides (or --set) are the cause
                return Reason("override", f"{info.name}.{text} (from {', '.join(now)})")
            if keys and gone and all(k in d.overrides or k in old.overrides for k in keys):
                return Reason("override", f"{info.name}.{text} (no longer set by {', '.join(gone)})")
            return Reason("params", f"{info.name}.{text}")
        return None

    def _file_digests(self, d: Decision, arg: str) -> list[list[str]]:
        return sorted([self._relative(f), self.statcache.digest(f)] for f in d.loads[arg].files)

    def _files_changed(self, d: Decision, arg: str, old) -> str:
        """': pc1.bag changed, pc3.bag added' from the file digests remembered at the last build."""
        before = self.store.tables.get(old.inputs.get(arg, ""))
        if not isinstance(before, list) or arg not in d.loads:
            return ""
        a, b = dict(map(tuple, before)), dict(map(tuple, self._file_digests(d, arg)))
        what = [f"{n} changed" for n in sorted(a.keys() & b.keys()) if a[n] != b[n]]
        what += [f"{n} added" for n in sorted(b.keys() - a.keys())] + [f"{n} removed" for n in sorted(a.keys() - b.keys())]
        return ": " + ", ".join(what[:3]) + (f" and {len(what) - 3} more" if len(what) > 3 else "") if what else ""

    def remember(self, d: Decision) -> None:
        """Store what a decision's digests stand for, so a later `why` can show diffs: its
        parameters, its code files, and the files behind each source input."""
        self.store.remember(d.params_digest, d.params)
        self.store.remember(d.code, [list(x) for x in self.stages[d.stage].code_files])
        for arg, load in d.loads.items():
            if load.kind == "files" and arg in d.inputs:
                self.store.remember(d.inputs[arg], self._file_digests(d, arg))


def status_word(d: Decision) -> str:
    """fresh | stale | failed | missing | blocked: how status and the report show a unit."""
    if d.status in ("fresh", "blocked"):
        return d.status
    if d.reason is not None and d.reason.kind in ("failed", "missing"):
        return d.reason.kind
    return "stale"


# --- helpers ------------------------------------------------------------------------------

_API: list[str] = []


def _api_digest() -> str:
    """What a stage's description depends on besides its own code: the stage API (the
    StageParams base, the rules of describe) and pydantic."""
    if not _API:  # their files, read without importing them (pydantic: its version file)
        here = os.path.dirname(__file__)
        api = [(f"doughbuild.{m}", digest_text(open(os.path.join(here, f"{m}.py"), encoding="utf-8").read()))
               for m in ("stage", "stageapi")]
        _API.append(combine(api + [("pydantic", package_file_digest("pydantic", "version.py"))]))
    return _API[0]


def _view_digest(ref, view: str) -> str:
    """The digest a consumer of one view of `ref`'s artifact is keyed by. A ref written before
    views were recorded offers only its whole digest: tagged, so the view still differs."""
    if view == "full":
        return ref.digest
    if ref.views and view in ref.views:
        return ref.views[view]
    return combine([(f"{view}-of", ref.digest)])


# level -> the name of a scope's partition at that level (what _ancestor says, without its tests)
_ANCESTOR = {"dataset": lambda sc: "all", "session": attrgetter("session"), "episode": attrgetter("episode"),
             "state": attrgetter("name")}


def _ancestor(scope: Scope, level: str) -> str:
    if level == "dataset":
        return "all"
    if level == "session":
        return scope.session
    if level == "episode":
        return scope.episode
    return scope.name


def _within(s: Scope, outer: Scope) -> bool:
    if outer.level == "dataset":
        return True
    if outer.level == "session":
        return s.session == outer.session
    if outer.level == "episode":
        return s.episode == outer.episode
    return s.name == outer.name


def _matches(match: str, scope: Scope) -> bool:
    if match == "*":
        return True
    if "/" in match:
        return scope.level == "state" and fnmatchcase(scope.name, match)
    if scope.episode is not None:
        return fnmatchcase(scope.episode, match)
    if scope.level == "session":
        return fnmatchcase(scope.session or "", match)
    return False


def _parse_sets(sets: list[str], pipeline: Pipeline) -> list[dict]:
    out = []
    for s in sets:
        if "=" not in s or "." not in s.split("=", 1)[0]:
            raise SpecError(f"--set '{s}': expected STAGE.PARAM=VALUE, e.g. --set mesh.poisson_depth=7")
        import yaml  # here: most builds have no --set

        k, v = s.split("=", 1)
        try:
            value = yaml.safe_load(v) if v.strip() else ""
        except yaml.YAMLError:
            value = v
        out.append({k.strip(): value})
    return out


def _set_path(d: dict, path: list[str], value) -> None:
    for p in path[:-1]:
        nxt = d.get(p)
        if not isinstance(nxt, dict):
            nxt = d[p] = {}
        d = nxt
    d[path[-1]] = value


def _deepcopy(o):
    if isinstance(o, dict):
        return {k: _deepcopy(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_deepcopy(v) for v in o]
    return o


def _flatten(d, prefix=""):
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        if not d and prefix:
            out[prefix[:-1]] = {}
    else:
        out[prefix[:-1]] = d
    return out


def _dict_diff(a: dict, b: dict) -> list[tuple[str, Any, Any]]:
    fa, fb = _flatten(a), _flatten(b)
    missing = object()
    out = []
    for k in sorted(set(fa) | set(fb)):
        va, vb = fa.get(k, missing), fb.get(k, missing)
        if va != vb:
            out.append((k, "(absent)" if va is missing else va, "(absent)" if vb is missing else vb))
    return out


def _short(v) -> str:
    t = canonical(v) if not isinstance(v, str) else v
    return t if len(t) <= 40 else t[:37] + "..."


def _first_line(s: str | None) -> str:
    return (s or "").strip().splitlines()[0] if s else "(no message)"


def render_plan(decisions, order: list[str] | None = None, restorable=None, fresh: int = 0) -> list[str]:
    """The plan, cause first: each own reason (a parameter, code, source, missing unit) with
    the units it makes rebuild per stage in pipeline order, then what may rebuild below them
    (or be cut off), and what a failure blocks; `restorable(d)` says which stale units the
    run cache holds already. `fresh`: units known fresh without a decision (a no-op stamp)."""
    rank = {s: i for i, s in enumerate(order or [])}
    causes: dict[tuple[str, str], Counter] = {}
    downstream, blocked, restore = Counter(), {}, Counter()
    for d in decisions:
        r = d.reason
        if d.status == "fresh":
            fresh += 1
        elif d.status == "blocked":
            blocked.setdefault(r.detail if r else "?", Counter())[d.stage] += 1
        elif r is None or r.kind == "upstream" or d.status == "pending":
            downstream[d.stage] += 1
        else:
            causes.setdefault((r.kind, r.detail), Counter())[d.stage] += 1
            if restorable is not None and d.key and restorable(d):
                restore[(r.kind, r.detail)] += 1

    def _units(n: int, noun: str = "unit") -> str:
        return f"{n} {noun}" + ("" if n == 1 else "s")

    def stages(c: Counter) -> str:
        return ", ".join(f"{n} {s}" for s, n in sorted(c.items(), key=lambda kv: (rank.get(kv[0], 1e9), kv[0])))

    lines = []
    for (kind, detail), c in sorted(causes.items(), key=lambda kv: min(rank.get(s, 1e9) for s in kv[1])):
        cached = restore.get((kind, detail), 0)
        note = "" if not cached else "; all restored from the run cache" if cached == sum(c.values()) else \
            f"; {cached} restored from the run cache"
        lines.append(f"  {kind}: {detail}: {_units(sum(c.values()))} ({stages(c)}){note}")
    if downstream:
        lines.append(f"  then up to {_units(sum(downstream.values()), 'downstream unit')} may rebuild or be cut off "
                     f"({stages(downstream)})")
    for detail, c in sorted(blocked.items()):
        lines.append(f"  skipped, {detail}: {_units(sum(c.values()))} ({stages(c)})")
    lines.append(f"  {fresh} fresh")
    return lines
