"""The stage API: how the engine finds, describes and calls a stage function.

What a stage may take and return is in `doughbuild.stage` (the one module stages import).
This module imports a stage function by its `module:function` reference, reads its
signature (inputs, the `params` model, the reserved arguments) and computes its code digest.

Code digest rule: the xxh3-128 of the source file of the function's module, plus the
source of every module *inside the same top-level package* that it imports, transitively
(found by reading import statements, not by running them). Editing a helper module that a
stage imports therefore re-runs that stage; editing numpy does not. An explicit
`version:` in pipeline.yaml replaces the rule for that stage.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import inspect
import sys
import typing
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import xxhash

if typing.TYPE_CHECKING:
    from pydantic import BaseModel


class StageLoadError(Exception):
    pass


@dataclass(frozen=True)
class StageFunction:
    func: typing.Callable
    params_model: type[BaseModel] | None
    inputs: tuple[str, ...]           # names of input parameters, in signature order
    optional: frozenset[str]          # inputs that have a default (may be left unwired)
    wants_partition: bool
    wants_seed: bool
    wants_excluded: bool              # fan-in stages may ask which upstream partitions were left out


def import_function(ref: str) -> typing.Callable:
    mod_name, _, fn_name = ref.partition(":")
    if not mod_name or not fn_name:
        raise StageLoadError(f"'{ref}' is not 'module:function'")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as e:
        raise StageLoadError(f"cannot import module '{mod_name}': {e}") from None
    except Exception as e:  # a module that fails as it runs, or a name importlib refuses ('.x')
        raise StageLoadError(f"cannot import module '{mod_name}': {type(e).__name__}: {e}") from None
    fn = getattr(mod, fn_name, None)
    if fn is None or not callable(fn):
        names = [n for n, v in vars(mod).items() if inspect.isfunction(v) and v.__module__ == mod.__name__]
        raise StageLoadError(f"module '{mod_name}' has no function '{fn_name}'; it defines {names}")
    return fn


@lru_cache(maxsize=None)
def describe(ref: str) -> StageFunction:
    from pydantic import BaseModel  # here: a no-op plan describes no stage (plan.py's stat cache)

    from .stage import RESERVED

    fn = import_function(ref)
    sig = inspect.signature(fn)
    try:
        hints = typing.get_type_hints(fn)
    except Exception as e:  # e.g. a NameError in an annotation: say so, not "must be annotated"
        raise StageLoadError(f"'{ref}': cannot resolve its annotations: {type(e).__name__}: {e}") from None
    model = hints.get("params")
    if "params" in sig.parameters:
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            raise StageLoadError(f"'{ref}': the 'params' argument must be annotated with a pydantic model "
                                 "(derive it from doughbuild.stage.StageParams)")
        if model.model_config.get("extra") != "forbid":
            raise StageLoadError(f"'{ref}': params model {model.__name__} allows unknown keys; derive it from "
                                 "doughbuild.stage.StageParams so a misspelt parameter is an error")
    names = tuple(n for n in sig.parameters if n not in RESERVED)
    optional = frozenset(n for n in names if sig.parameters[n].default is not inspect.Parameter.empty)
    return StageFunction(fn, model if "params" in sig.parameters else None, names, optional,
                         "partition" in sig.parameters, "seed" in sig.parameters,
                         "excluded" in sig.parameters)


# --- code digests --------------------------------------------------------------------------

_IMPORTS: dict[tuple[str, str, str], frozenset[str]] = {}  # (file digest, module, package) -> its local imports


def _local_imports(data: bytes, digest: str, path: Path, module: str, package: str) -> frozenset[str]:
    """The modules of `package` that a module's source (`data`) imports, anywhere in it. Parsed
    once per process per file content (stages share helper modules), and only statement
    bodies are walked: an import is a statement, never part of an expression."""
    hit = _IMPORTS.get((digest, module, package))
    if hit is not None:
        return hit
    found = set()
    todo: list = [ast.parse(data, filename=str(path))]
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import):
            for a in node.names:
                found.add(a.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = module.split(".")
                # a module's package is its dotted prefix; each extra level climbs one package
                anchor = ".".join(parts[: len(parts) - node.level]) if len(parts) >= node.level else ""
                mod = f"{anchor}.{node.module}" if node.module else anchor
            else:
                mod = node.module or ""
            found.add(mod)
            for a in node.names:
                found.add(f"{mod}.{a.name}")  # 'from pkg import helper' may name a module
        else:  # compound statements: their bodies, branches, handlers and match cases
            for f in ("body", "orelse", "finalbody", "handlers", "cases"):
                todo.extend(getattr(node, f, ()))
    out = _IMPORTS[(digest, module, package)] = frozenset(m for m in found if m == package or m.startswith(package + "."))
    return out


def _module_file(name: str) -> Path | None:
    spec = _find_spec(name) if name else None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin)


def _find_spec(name: str):
    """importlib.util.find_spec(name) without importing the parent packages: find_spec runs
    each parent's __init__ (stages.lib.cloud's imports SciPy and Open3D: a second of a no-op),
    where a digest needs only where the module's file is. The parent's spec gives the folders
    to search, as its __path__ would (a package that edits its own __path__ is not followed);
    then the import system's own finders search them."""
    mod = sys.modules.get(name)
    if mod is not None:
        return getattr(mod, "__spec__", None)
    parent, _, _ = name.rpartition(".")
    if not parent:
        return importlib.util.find_spec(name)  # a top-level name: nothing above it to import
    up = _find_spec(parent)
    if up is None or up.submodule_search_locations is None:  # not a package: it has no submodules
        return None
    for finder in sys.meta_path:
        find = getattr(finder, "find_spec", None)
        spec = find(name, list(up.submodule_search_locations)) if find is not None else None
        if spec is not None:
            return spec
    return None


@lru_cache(maxsize=None)
def code_digest(ref: str) -> tuple[str, tuple[tuple[str, str], ...]]:
    """(digest, ((module, file digest), ...)) under the rule in the module docstring."""
    mod_name = ref.split(":", 1)[0]
    package = mod_name.split(".")[0]
    seen: dict[str, str] = {}
    todo = [mod_name]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        try:
            f = _module_file(m)
        except (ImportError, ValueError):
            f = None
        if f is None:
            continue
        data = f.read_bytes()
        seen[m] = xxhash.xxh3_128_hexdigest(data)
        todo.extend(_local_imports(data, seen[m], f, m if f.name != "__init__.py" else m + ".__init__", package)
                    - set(seen))
    files = tuple(sorted(seen.items()))
    h = xxhash.xxh3_128()
    for m, d in files:
        h.update(f"{m}={d};".encode())
    return h.hexdigest(), files


def explicit_version_digest(version: str) -> tuple[str, tuple]:
    return xxhash.xxh3_128_hexdigest(f"version:{version}".encode()), (("version", version),)


def add_pythonpath(paths: typing.Iterable[str]) -> None:
    for p in paths:
        if p not in sys.path:
            sys.path.insert(0, p)
