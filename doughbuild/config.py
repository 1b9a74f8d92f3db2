"""pipeline.yaml: loading it, with errors that name file, line and field, into the records
the engine reads.

The schema itself (pydantic models) is schema.py, imported only when a file's bytes were not
validated before (speccache.py). The engine reads only this module's records; it never
interprets stage parameters beyond validating them against the stage's own parameter
model (see stageapi.py).
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from pydantic import ValidationError

FIELD_RE = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)\}")


class SpecError(Exception):
    """A specification error found at load time. The message is complete; print it as is."""


class UsageError(Exception):
    """A command's arguments cannot work (an unknown episode, stage or scheduler): exit 2."""


# --- the validated pipeline, as the engine reads it -----------------------------------------
# Plain records of what schema.py's models validated (their dump), field for field and under
# the same names: a pipeline file validated before is loaded from speccache.py's entry
# without importing pydantic. tests/test_config.py checks the fields against the models.

@dataclass
class SourceSpec:
    glob: str


@dataclass
class SessionsSpec:
    inputs: dict[str, str]


@dataclass
class ViewSpec:
    kind: str
    without: list[str]
    thumbnail: bool


@dataclass
class StageSpec:
    function: str
    partition: str
    inputs: dict[str, str]
    params: dict[str, Any]
    states_from: str | None
    version: str | None
    view: ViewSpec | None


@dataclass
class OverrideSpec:
    match: str
    set: dict[str, Any]
    reason: str | None


@dataclass
class PipelineSpec:
    version: int
    store: str
    pythonpath: list[str]
    shared: dict[str, Any]
    sources: dict[str, SourceSpec]
    sessions: SessionsSpec
    stages: dict[str, StageSpec]
    overrides: list[OverrideSpec]

    @classmethod
    def from_dump(cls, d: dict) -> PipelineSpec:
        """The records of schema.PipelineSpec's model_dump()."""
        stages = {name: StageSpec(**{**st, "view": ViewSpec(**st["view"]) if st["view"] is not None else None})
                  for name, st in d["stages"].items()}
        return cls(d["version"], d["store"], d["pythonpath"], d["shared"],
                   {name: SourceSpec(**src) for name, src in d["sources"].items()}, SessionsSpec(**d["sessions"]),
                   stages, [OverrideSpec(**o) for o in d["overrides"]])


class Pipeline:
    """A validated pipeline, with its file location and stages in dependency order."""

    def __init__(self, spec: PipelineSpec, spec_json: dict, path: Path, lines: dict[tuple, int]):
        self.spec = spec
        self.spec_json = spec_json  # the validated file as JSON data (publish digests it)
        self.path = path
        self.root = path.parent
        self._lines = lines
        self.order, self.deps = _check_graph(spec, path, lines)

    def levels(self) -> list[list[str]]:
        """The stages in waves: each stage one past the deepest stage it reads, so no stage
        reads another of its wave and a wave's units can all run at once (the runner's
        unit of parallelism: calibrate runs beside ingest, fps_shell beside fps_mesh)."""
        depth: dict[str, int] = {}
        for name in self.order:  # dependencies come first
            depth[name] = 1 + max((depth[d] for d in self.deps[name]), default=-1)
        waves: list[list[str]] = [[] for _ in range(max(depth.values(), default=-1) + 1)]
        for name in self.order:
            waves[depth[name]].append(name)
        return waves

    @property
    def store_path(self) -> str:
        s = self.spec.store
        if "://" in s:
            return s
        return str((self.root / s).resolve())

    def line_of(self, *loc) -> int | None:
        return _line_for(self._lines, tuple(loc))

    def error(self, loc: tuple, message: str) -> SpecError:
        return SpecError(_fmt(self.path, self._lines, loc, message))


def stage_inputs(st: StageSpec) -> dict[str, tuple[str, str]]:
    """argument -> (kind, name) with kind in {'stage', 'source', 'session'}."""
    out = {}
    for arg, ref in st.inputs.items():
        if ref.startswith("source."):
            out[arg] = ("source", ref[len("source."):])
        elif ref.startswith("session."):
            out[arg] = ("session", ref[len("session."):])
        else:
            out[arg] = ("stage", ref.partition("#")[0])
    return out


# 'mesh#attrs': pass only the upstream artifact's attrs (metrics); 'mesh#arrays': only its
# arrays. Each view is keyed by its own digest, so a metrics-only change re-runs no consumer
# of the arrays, and an arrays-only change no consumer of the metrics.
VIEWS = ("attrs", "arrays")


def input_views(st: StageSpec) -> dict[str, str]:
    """argument -> 'attrs' | 'arrays' for inputs that read one view of an upstream artifact."""
    return {arg: ref.partition("#")[2] for arg, ref in st.inputs.items() if "#" in ref}


def _check_graph(spec: PipelineSpec, path: Path, lines) -> tuple[list[str], dict[str, list[str]]]:
    import difflib

    def near(name, pool):
        m = difflib.get_close_matches(name, list(pool), n=1)
        return f" (did you mean '{m[0]}'?)" if m else ""

    deps: dict[str, list[str]] = {}
    for name, st in spec.stages.items():
        deps[name] = []
        for arg, (kind, ref) in stage_inputs(st).items():
            loc = ("stages", name, "inputs", arg)
            if kind == "source" and ref not in spec.sources:
                raise SpecError(_fmt(path, lines, loc, f"unknown source '{ref}'{near(ref, spec.sources)}; "
                                     f"sources are {sorted(spec.sources)}"))
            if kind == "session" and ref not in spec.sessions.inputs:
                raise SpecError(_fmt(path, lines, loc, f"unknown session input '{ref}'"
                                     f"{near(ref, spec.sessions.inputs)}; declared: {sorted(spec.sessions.inputs)}"))
            if kind == "stage":
                if ref not in spec.stages:
                    raise SpecError(_fmt(path, lines, loc, f"unknown stage '{ref}'{near(ref, spec.stages)}"))
                deps[name].append(ref)
        if st.partition == "state":
            loc = ("stages", name, "states_from")
            sf = st.states_from
            if sf is None:
                raise SpecError(_fmt(path, lines, ("stages", name, "partition"),
                                     "a state-level stage needs 'states_from' (a stage or source.NAME)"))
            if sf.startswith("source."):
                src = spec.sources.get(sf[7:])
                if src is None or "{state}" not in src.glob:
                    raise SpecError(_fmt(path, lines, loc, f"'{sf}' must be a source whose glob has a {{state}} field"))
            elif sf not in spec.stages:
                raise SpecError(_fmt(path, lines, loc, f"unknown stage '{sf}'{near(sf, spec.stages)}"))
            elif spec.stages[sf].partition != "episode":
                raise SpecError(_fmt(path, lines, loc, f"states_from stage '{sf}' must be episode-level"))
            elif sf not in deps[name]:
                deps[name].append(sf)
        elif st.states_from is not None:
            raise SpecError(_fmt(path, lines, ("stages", name, "states_from"),
                                 "states_from is only allowed on partition: state"))
    # Topological order with cycle detection; the cycle is printed as a path.
    order, state = [], {}

    def visit(n, stack):
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            cyc = stack[stack.index(n):] + [n]
            raise SpecError(_fmt(path, lines, ("stages", n, "inputs"), "dependency cycle: " + " -> ".join(cyc)))
        state[n] = 1
        for d in deps[n]:
            visit(d, stack + [n])
        state[n] = 2
        order.append(n)

    for n in spec.stages:
        visit(n, [])
    return order, deps


# --- YAML with line numbers -------------------------------------------------------------

class DuplicateKey(Exception):
    pass


def _line_map(node, loc=(), out=None) -> dict[tuple, int]:
    """(key path) -> line, for every node. A key given twice in one mapping is an error: YAML
    loaders keep the last silently, so a second `mesh:` would replace the first unseen."""
    import yaml

    out = {} if out is None else out
    if node is None:
        return out
    out[loc] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        first: dict[str, int] = {}
        for k, v in node.value:
            key = k.value
            if key != "<<" and isinstance(key, str):
                line = k.start_mark.line + 1
                if key in first:
                    where = ".".join(str(x) for x in loc + (key,))
                    raise DuplicateKey(f"{where}: key '{key}' appears twice, on lines {first[key]} and {line}")
                first[key] = line
            out[loc + (key,)] = k.start_mark.line + 1
            _line_map(v, loc + (key,), out)
            out[loc + (key,)] = k.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _line_map(v, loc + (i,), out)
    return out


def _line_for(lines, loc: tuple) -> int | None:
    loc = tuple(loc)
    while loc:
        if loc in lines:
            return lines[loc]
        loc = loc[:-1]
    return lines.get((), None)


def _fmt(path: Path, lines, loc: tuple, message: str) -> str:
    line = _line_for(lines, loc)
    field = ".".join(str(p) for p in loc) or "(top level)"
    return f"{path}:{line or '?'}: {field}: {message}"


def format_validation_error(e: ValidationError, path: Path, lines, prefix: tuple = ()) -> str:
    msgs = []
    for err in e.errors():
        loc = prefix + tuple(err["loc"])
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (not allowed here)"
        elif err["type"] == "missing":
            msg = "required field is missing"
        else:
            msg = f"{msg} (got {err.get('input')!r})" if "input" in err and not isinstance(err.get("input"), dict) else msg
        msgs.append(_fmt(path, lines, loc, msg))
    return "\n".join(msgs)


def read_yaml(path: Path) -> tuple[Any, dict[tuple, int]]:
    """(data, line map) of a YAML file; invalid YAML and duplicate keys are SpecErrors naming
    the file and line."""
    return parse_yaml(path.read_text(), path)


def parse_yaml(text: str, path: Path) -> tuple[Any, dict[tuple, int]]:
    """read_yaml of a file's text. One parse: the node tree gives the lines and constructs the data."""
    import yaml  # here: a pipeline loaded from speccache is never parsed

    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark else str(path)
        raise SpecError(f"{where}: not valid YAML: {getattr(e, 'problem', e)}") from None
    finally:
        loader.dispose()
    try:
        return data, _line_map(node)
    except DuplicateKey as e:
        raise SpecError(f"{path}: {e}") from None


def load(path: str | Path) -> Pipeline:
    from . import speccache

    path = Path(path).resolve()
    if not path.is_file():
        raise SpecError(f"{path}: pipeline file not found (pass --pipeline PATH)")
    raw = path.read_bytes()
    hit = speccache.get(raw)
    if hit is not None:
        dump, lines = hit
        return Pipeline(PipelineSpec.from_dump(dump), dump, path, lines)
    # The same bytes the entry is keyed by, decoded as path.read_text() would.
    data, lines = parse_yaml(io.TextIOWrapper(io.BytesIO(raw)).read(), path)
    if not isinstance(data, dict):
        raise SpecError(f"{path}:1: (top level): expected a mapping with 'sources' and 'stages'")
    from .schema import validate

    dump, dump_json = validate(data, path, lines)
    pipeline = Pipeline(PipelineSpec.from_dump(dump), dump_json, path, lines)
    speccache.put(raw, dump, dump_json, lines)  # a file whose graph holds: loading it again is a lookup
    return pipeline
