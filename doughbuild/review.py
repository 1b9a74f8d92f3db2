"""Review decisions: a reviewable reviews.yaml next to pipeline.yaml, written by the CLI.

Each decision targets an episode or EPISODE/STATE:
  accept / reject (with a reason): rejections reach every dataset-level stage whose
      parameter model has a `rejected` field (publish leaves those out, with the reason);
  set: a per-target parameter override, keyed like any override, so it rebuilds only
      that target's affected stages.
Later decisions on the same target replace earlier ones; the file keeps the history.
"""

from __future__ import annotations

import getpass
import os
import socket
import time
from pathlib import Path

import yaml

from .config import Pipeline, SpecError, read_yaml

FILE = "reviews.yaml"


def path_for(pipeline: Pipeline) -> Path:
    return pipeline.root / FILE


def load(pipeline: Pipeline) -> list[dict]:
    p = path_for(pipeline)
    if not p.exists():
        return []
    data = read_yaml(p)[0] or {}
    if not isinstance(data, dict):
        raise SpecError(f"{p}: expected a mapping with 'decisions'")
    items = data.get("decisions", [])
    if not isinstance(items, list):
        raise SpecError(f"{p}: decisions: expected a list")
    for i, d in enumerate(items):
        if not isinstance(d, dict) or "target" not in d or not ({"decision", "set"} & set(d)):
            raise SpecError(f"{p}: decisions[{i}]: expected a mapping with 'target' and 'decision' or 'set'")
        if d.get("decision") not in (None, "accept", "reject"):
            raise SpecError(f"{p}: decisions[{i}].decision: expected accept or reject, got {d['decision']!r}")
    return items


def current(items: list[dict]) -> tuple[dict[str, str], dict[str, dict]]:
    """(rejected target -> reason, target -> merged parameter patch), latest decision wins."""
    verdict: dict[str, dict] = {}
    patches: dict[str, dict] = {}
    for d in items:
        if "decision" in d:
            verdict[d["target"]] = d
        if "set" in d:
            patches.setdefault(d["target"], {}).update(d["set"] or {})
    rejected = {t: d.get("reason") or "rejected by a reviewer" for t, d in verdict.items() if d["decision"] == "reject"}
    return rejected, patches


def overrides(pipeline: Pipeline) -> list[tuple[str, dict, str]]:
    """Planner overrides for the current review decisions."""
    from .stageapi import describe

    rejected, patches = current(load(pipeline))
    out = [(target, patch, f"{FILE} ({target})") for target, patch in sorted(patches.items())]
    if rejected:
        for name, st in pipeline.spec.stages.items():
            model = describe(st.function).params_model if st.partition == "dataset" else None
            if model is not None and "rejected" in model.model_fields:
                out.append(("*", {f"{name}.rejected": dict(sorted(rejected.items()))}, f"{FILE} (rejections)"))
    return out


def record(pipeline: Pipeline, target: str, decision: str | None, reason: str | None,
           sets: dict | None) -> dict:
    p = path_for(pipeline)
    items = load(pipeline)
    entry = {"target": target}
    if decision:
        entry["decision"] = decision
    if reason:
        entry["reason"] = reason
    if sets:
        entry["set"] = sets
    entry["by"] = f"{getpass.getuser()}@{socket.gethostname()}"
    entry["at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    items.append(entry)
    tmp = p.with_suffix(f".tmp{os.getpid()}")
    tmp.write_text("# Review decisions, written by `doughbuild review`. Later entries win.\n" +
                   yaml.safe_dump({"decisions": items}, sort_keys=False))
    os.replace(tmp, p)
    return entry
