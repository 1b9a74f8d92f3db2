"""The daily loop on the engine project: targets, forcing, clean, logs, params, the plan's
causes, gc of part of the run cache, and read-only access from Python."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest

import doughbuild
from doughbuild.config import UsageError
from doughbuild.store import Store, StoreError
from tests.support.build import built, run


def doughbuild_cli(*args):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args], capture_output=True, text=True)


def build_json(p, *args):
    out = doughbuild_cli("build", "-q", "--json", *args, "-p", str(p))
    assert out.returncode in (0, 1), out.stderr
    return json.loads(out.stdout)


def test_a_target_builds_only_it_and_what_it_reads(engine_project):
    j = build_json(engine_project, "quantize/e2/1")
    # read e2 (its states), per_state e2/1, quantize e2/1: nothing of e1, e3, gather
    assert j["built"] == 3 and j["failed"] == 0
    refs = Store(engine_project.parent / "artifacts" / "store.zarr").refs
    assert set(refs) == {("read", "e2"), ("per_state", "e2/1"), ("quantize", "e2/1")}
    j = build_json(engine_project, "per_state")  # a stage: all its units, and the reads they need
    assert j["built"] == 2 + 8 and j["fresh"] == 2  # reads e1, e3; 8 new per_state units
    j = build_json(engine_project, "e3")  # an episode: everything of e3
    assert j["built"] == 3  # quantize e3/0..2 (e3's read and per_state exist)


def test_status_and_why_take_targets(engine_project):
    run(engine_project)
    out = doughbuild_cli("status", "--json", "quantize/e1/0", "-p", str(engine_project))
    st = json.loads(out.stdout)
    assert {s: sum(c.values()) for s, c in st["stages"].items() if c} == {"read": 1, "per_state": 1, "quantize": 1}
    out = doughbuild_cli("why", "per_state/e2/*", "--json", "-p", str(engine_project))
    assert {r["partition"] for r in json.loads(out.stdout)} == {"e2/0", "e2/1", "e2/2"}
    out = doughbuild_cli("why", "e2/1", "quantize", "--json", "-p", str(engine_project))  # the old form
    assert [(r["stage"], r["partition"]) for r in json.loads(out.stdout)] == [("quantize", "e2/1")]
    out = doughbuild_cli("build", "mesh", "-p", str(engine_project))
    assert out.returncode == 2 and "neither a stage nor an episode" in out.stderr
    out = doughbuild_cli("build", "quantise/e1/0", "-p", str(engine_project))
    assert out.returncode == 2 and "no stage 'quantise'; did you mean quantize?" in out.stderr


def test_force_rebuilds_beside_the_old_and_downstream_is_cut_off_unless_asked(engine_project):
    run(engine_project)
    store = Store(engine_project.parent / "artifacts" / "store.zarr")
    old = store.refs[("per_state", "e1/0")]
    j = build_json(engine_project, "--force", "per_state/e1/0")
    assert j["built"] == 1 and j["fresh"] >= 1  # the same output: quantize e1/0 stays fresh (cut off)
    store.reload()
    new = store.refs[("per_state", "e1/0")]
    assert new.key != old.key and new.base == old.key and new.digest == old.digest
    assert store.has_artifact("per_state", old.key)  # the run cache keeps the old one
    assert build_json(engine_project)["built"] == 0  # a plain build after it: all fresh
    j = build_json(engine_project, "--force", "per_state/e1/0", "--force-downstream")
    assert j["built"] == 3  # per_state, quantize e1/0, gather
    out = doughbuild_cli("build", "--force-downstream", "-p", str(engine_project))
    assert out.returncode == 2 and "needs --force" in out.stderr


def test_clean_unnames_units_and_the_next_build_restores_them(engine_project):
    run(engine_project)
    out = doughbuild_cli("clean", "quantize/e1/*", "--json", "-p", str(engine_project))
    assert json.loads(out.stdout)["cleaned"] == ["quantize/e1/0", "quantize/e1/1", "quantize/e1/2"]
    store = Store(engine_project.parent / "artifacts" / "store.zarr")
    assert ("quantize", "e1/0") not in store.refs and ("quantize", "e2/0") in store.refs
    j = build_json(engine_project)
    assert j["built"] == 0 and j["restored"] == 3  # the artifacts stayed in the run cache


def test_a_failure_is_one_line_that_names_its_log(engine_project):
    out = doughbuild_cli("build", "--set", "read.fail_on=e2", "-p", str(engine_project))
    line = [l for l in out.stdout.splitlines() if l.startswith("  FAILED")]
    assert out.returncode == 1 and line == ["  FAILED read e2: episode e2: injected failure  (doughbuild log read/e2)"]
    log = doughbuild_cli("log", "read/e2", "-p", str(engine_project))
    assert log.returncode == 0 and "Traceback" in log.stdout and "StageError: episode e2: injected failure" in log.stdout
    assert "engine_stages.py" in log.stdout  # the whole traceback, down to the stage's line


def test_a_unit_log_keeps_what_the_stage_printed_and_warned(engine_project):
    engine_project.write_text(engine_project.read_text().replace(
        "tests.engine_stages:quantize", "tests.engine_stages:quantize_loudly"))
    run(engine_project)
    log = doughbuild_cli("log", "quantize/e1/0", "-p", str(engine_project))
    assert "quantizing e1/0 now" in log.stdout and "UserWarning: a loud warning" in log.stdout
    quiet = doughbuild_cli("log", "read/e1", "-p", str(engine_project))
    assert "(no output)" in quiet.stdout


def test_the_plan_leads_with_its_cause(engine_project):
    run(engine_project)
    out = doughbuild_cli("build", "--dry-run", "--set", "per_state.factor=2", "-p", str(engine_project))
    lines = out.stdout.splitlines()
    assert lines[1] == "  override: per_state.factor: 1.0 → 2.0 (from --set): 9 units (9 per_state)"
    assert lines[2] == "  then up to 10 downstream units may rebuild or be cut off (9 quantize, 1 gather)"
    run(engine_project, ["per_state.factor=2"])
    out = doughbuild_cli("build", "--dry-run", "-p", str(engine_project))  # switching back: no --set now
    assert "  override: per_state.factor: 2.0 → 1.0 (no longer set by --set): 9 units (9 per_state); all restored " \
           "from the run cache" in out.stdout
    assert "(from --set)" not in out.stdout
    src = engine_project.parent / "rec" / "s1" / "e2" / "a.bin"
    src.write_bytes(b"\x07" * 100)
    out = doughbuild_cli("build", "--dry-run", "-p", str(engine_project))
    assert "input: files: source files 'rec' changed: rec/s1/e2/a.bin changed: 1 unit (1 read)" in out.stdout


def test_params_lists_defaults_values_and_their_sources(engine_project):
    engine_project.write_text(engine_project.read_text().replace(
        "inputs: {read: read}", "inputs: {read: read}\n    params: {factor: 3.0}") +
        'overrides:\n  - {match: "e2", set: {per_state.delay: 0.01}}\n')
    out = doughbuild_cli("params", "per_state", "--set", "per_state.note=x", "--json", "-p", str(engine_project))
    rows = {r["param"]: r for r in json.loads(out.stdout)["params"]}
    assert rows["factor"]["value"] == 3.0 and rows["factor"]["default"] == 1.0 and rows["factor"]["source"] == "pipeline.yaml"
    assert rows["states"]["source"] == "default"
    assert [c["from"] for c in rows["delay"]["changed_by"]][0].startswith("overrides[0]")
    assert rows["note"]["changed_by"] == [{"match": "*", "value": "x", "from": "--set"}]


def test_params_needs_neither_recordings_nor_a_store(engine_project):
    """The repository's own pipeline.yaml has no recordings beside it: params reads the
    pipeline alone, and creates no store."""
    import shutil

    shutil.rmtree(engine_project.parent / "rec")
    out = doughbuild_cli("params", "per_state", "--json", "-p", str(engine_project))
    assert {r["param"] for r in json.loads(out.stdout)["params"]} >= {"factor", "states"}
    assert not (engine_project.parent / "artifacts").exists()


def test_schema_describes_each_stage_params(engine_project):
    out = doughbuild_cli("schema", "-p", str(engine_project))
    schema = json.loads(out.stdout)
    ref = schema["properties"]["stages"]["properties"]["per_state"]["properties"]["params"]["$ref"]
    props = schema["$defs"][ref.split("/")[-1]]["properties"]
    assert {"factor", "states", "fail_on", "delay", "note"} <= set(props)


def test_gc_can_keep_part_of_the_run_cache(engine_project):
    run(engine_project)
    for f in (2, 3, 4):
        run(engine_project, [f"per_state.factor={f}"])
        time.sleep(0.01)
    # per_state e1/0 now has 3 unreferenced artifacts (factors 1, 2, 3): keep the newest one of each unit
    out = doughbuild_cli("gc", "--keep-last", "1", "--dry-run", "--json", "-p", str(engine_project))
    would = json.loads(out.stdout)["would_remove"]
    everything = json.loads(doughbuild_cli("gc", "--dry-run", "--json", "-p", str(engine_project)).stdout)["would_remove"]
    assert 0 < would < everything
    assert json.loads(doughbuild_cli("gc", "--older-than", "1", "--dry-run", "--json",
                                     "-p", str(engine_project)).stdout)["would_remove"] == 0  # all made just now
    doughbuild_cli("gc", "--keep-last", "1", "-p", str(engine_project))
    res, _ = run(engine_project, ["per_state.factor=3"])  # the newest old one was kept: restored, not rebuilt
    assert not {s for s, _ in built(res)} & {"per_state"} and len(res.restored) >= 9


def test_open_store_reads_artifacts_and_never_creates_a_store(engine_project, tmp_path):
    run(engine_project)
    store = doughbuild.open_store(engine_project)
    art = store.artifact("per_state", "e1/0")
    assert art["values"].size and not art["values"].flags.writeable
    assert store.provenance("per_state", "e1/0")["doughbuild"]["partition"] == "e1/0"
    assert store.partitions("read") == ["e1", "e2", "e3"]
    with pytest.raises(UsageError, match="per_state e9/0 was never built"):
        store.artifact("per_state", "e9/0")
    with pytest.raises(UsageError, match="no stage 'mesh'"):
        store.artifact("mesh", "e1/0")
    fresh = tmp_path / "other" / "pipeline.yaml"
    fresh.parent.mkdir()
    fresh.write_text(engine_project.read_text())
    (tmp_path / "other" / "rec").symlink_to(engine_project.parent / "rec")
    with pytest.raises(StoreError):
        doughbuild.open_store(fresh)
    assert not (tmp_path / "other" / "artifacts").exists()
    assert np.array_equal(store.artifact("read", "e1")["values"], store.artifact("read", "e1")["values"])
