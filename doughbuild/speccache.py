"""Validated pipeline files, kept by their bytes: loading a file validated before is a JSON
read, without PyYAML, the schema's pydantic models or a parse (pipeline.yaml: 25 ms against
210 ms with pydantic already imported, load 4; the CLI's typer imports pydantic itself).

An entry is what config.load made of one file: the data as schema.PipelineSpec dumps it and
the line of every key (for error messages). It is keyed by the file's bytes and by the code
that validates them (config.py, schema.py, this module, pydantic's and PyYAML's versions),
so an edit to any of them is a miss, validated afresh. Only a file whose graph held is kept,
and only when JSON holds its data exactly (a YAML date, a NaN or a number as a key is
validated every time). Entries live in $DOUGHBUILD_CACHE_DIR, else $XDG_CACHE_HOME/doughbuild
or ~/.cache/doughbuild, under pipelines/, at most MAX_ENTRIES of them (oldest dropped first).
An entry that cannot be read or written only costs a validation.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path

import xxhash

from .keys import digest_text, hash_file, package_file_digest

FORMAT = 1
MAX_ENTRIES = 256
_VALIDATOR: list[str] = []


def folder() -> Path:
    root = os.environ.get("DOUGHBUILD_CACHE_DIR")
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        root = os.path.join(base, "doughbuild")
    return Path(root) / "pipelines"


def _validator() -> str:
    """The digest of what validation depends on besides the file (read once per process)."""
    if not _VALIDATOR:
        here = os.path.dirname(__file__)
        parts = [hash_file(os.path.join(here, f)) for f in ("config.py", "schema.py", "speccache.py")]
        # pydantic pins its pydantic-core exactly: its version file stands for both
        parts += [package_file_digest("pydantic", "version.py"), package_file_digest("yaml", "__init__.py")]
        _VALIDATOR.append(digest_text(f"speccache/{FORMAT}\0" + "\0".join(parts)))
    return _VALIDATOR[0]


def _path(raw: bytes) -> Path:
    h = xxhash.xxh3_128(raw)
    h.update(_validator().encode())
    return folder() / f"{h.hexdigest()}.json"


def get(raw: bytes) -> tuple[dict, dict[tuple, int]] | None:
    """(validated data, line map) of a pipeline file's bytes, if kept."""
    try:
        entry = json.loads(_path(raw).read_bytes())
        return entry["spec"], {tuple(loc): line for loc, line in entry["lines"]}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def put(raw: bytes, spec: dict, spec_json: dict, lines: dict[tuple, int]) -> None:
    """Keep what validating these bytes made, where JSON holds it exactly: the data as the
    model dumps it must be its JSON dump too, and read back equal."""
    rows = [[list(loc), line] for loc, line in lines.items()]
    if spec != spec_json or not all(isinstance(k, (str, int)) and not isinstance(k, bool)
                                    for loc, _ in rows for k in loc):
        return
    try:
        text = json.dumps({"spec": spec, "lines": rows}, allow_nan=False)
    except (TypeError, ValueError):
        return
    if json.loads(text)["spec"] != spec:
        return
    path = _path(raw)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        _prune(path.parent)
    except OSError:
        pass


def _prune(where: Path) -> None:
    entries = list(os.scandir(where))  # entries and a killed writer's temporary files alike
    if len(entries) <= MAX_ENTRIES:
        return
    entries.sort(key=lambda e: e.stat().st_mtime_ns)
    for e in entries[: len(entries) - MAX_ENTRIES]:
        try:
            os.unlink(e.path)
        except OSError:
            pass
