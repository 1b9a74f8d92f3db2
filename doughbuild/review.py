"""Review decisions: a reviewable reviews.yaml next to pipeline.yaml, written by the CLI.

Each decision targets an episode or EPISODE/STATE:
  accept / reject (with a reason): rejections reach every dataset-level stage whose
      parameter model has a `rejected` field (publish leaves those out, with the reason);
  set: a per-target parameter override, keyed like any override, so it rebuilds only
      that target's affected stages;
  remove: true: withdraws the target's accept/reject decision (its overrides stay);
  unset: [STAGE.PARAM, ...]: drops those overrides of the target.
Later entries on the same target replace earlier ones; the file keeps the history, and
`current` replays it.
"""

from __future__ import annotations

import getpass
import os
import socket
import time
from pathlib import Path

from .config import Pipeline, SpecError, read_yaml

FILE = "reviews.yaml"
ACTIONS = ("decision", "set", "remove", "unset")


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
        if not isinstance(d, dict) or "target" not in d or not (set(ACTIONS) & set(d)):
            raise SpecError(f"{p}: decisions[{i}]: expected a mapping with 'target' and one of {', '.join(ACTIONS)}")
        if "unset" in d and not (isinstance(d["unset"], list) and all(isinstance(k, str) for k in d["unset"])):
            raise SpecError(f"{p}: decisions[{i}].unset: expected a list of STAGE.PARAM names")
        if d.get("decision") not in (None, "accept", "reject"):
            raise SpecError(f"{p}: decisions[{i}].decision: expected accept or reject, got {d['decision']!r}")
    return items


def replay(items: list[dict]) -> tuple[dict[str, dict], dict[str, dict]]:
    """(target -> its standing decision entry, target -> merged parameter patch): the history
    replayed in order, later entries winning; targets with nothing left are absent."""
    verdict: dict[str, dict] = {}
    patches: dict[str, dict] = {}
    for d in items:
        t = d["target"]
        if d.get("remove"):
            verdict.pop(t, None)
        if d.get("decision") is not None:
            verdict[t] = d
        if "set" in d:
            patches.setdefault(t, {}).update(d["set"] or {})
        for k in d.get("unset") or ():
            patches.get(t, {}).pop(k, None)
        if t in patches and not patches[t]:
            del patches[t]
    return verdict, patches


def current(items: list[dict]) -> tuple[dict[str, str], dict[str, dict]]:
    """(rejected target -> reason, target -> merged parameter patch), latest decision wins."""
    verdict, patches = replay(items)
    rejected = {t: d.get("reason") or "rejected by a reviewer" for t, d in verdict.items() if d["decision"] == "reject"}
    return rejected, patches


def standing(items: list[dict]) -> list[dict]:
    """One row per target with a decision or an override in force: target, decision, reason,
    set (the merged patch), by and at (of the latest entry that shaped it), in target order."""
    from .partitions import state_sort_key

    verdict, patches = replay(items)
    last: dict[str, dict] = {}
    for d in items:
        last[d["target"]] = d
    rows = []
    for t in sorted(set(verdict) | set(patches), key=state_sort_key):
        v = verdict.get(t, {})
        rows.append({"target": t, "decision": v.get("decision"), "reason": v.get("reason"),
                     "set": patches.get(t, {}), "by": last[t].get("by"), "at": last[t].get("at")})
    return rows


def overrides(pipeline: Pipeline) -> list[tuple[str, dict, str]]:
    """Planner overrides for the current review decisions."""
    from .stageapi import describe

    rejected, patches = current(load(pipeline))
    out = [(target, patch, f"the review of {target} in {FILE}") for target, patch in sorted(patches.items())]
    if rejected:
        for name, st in pipeline.spec.stages.items():
            model = describe(st.function).params_model if st.partition == "dataset" else None
            if model is not None and "rejected" in model.model_fields:
                out.append(("*", {f"{name}.rejected": dict(sorted(rejected.items()))}, f"the rejections in {FILE}"))
    return out


def record(pipeline: Pipeline, target: str, decision: str | None, reason: str | None,
           sets: dict | None, remove: bool = False, unset: list[str] | None = None) -> dict:
    """Append one entry (and keep the history). remove: withdraw the target's decision;
    unset: drop these STAGE.PARAM overrides of the target."""
    p = path_for(pipeline)
    items = load(pipeline)
    entry: dict = {"target": target}
    if remove:
        entry["remove"] = True
    if unset:
        entry["unset"] = list(unset)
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
                   _yaml().safe_dump({"decisions": items}, sort_keys=False))
    os.replace(tmp, p)
    return entry


def _yaml():
    import yaml  # on use: loading a pipeline without reviews.yaml imports no YAML library

    return yaml
