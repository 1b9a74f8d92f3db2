"""noop.Stamp: a whole build whose inputs are as they were when a plan found every unit fresh
answers without reading the refs; any change to what a plan reads makes it plan in full."""

import json
import os
import textwrap
import time

import pytest

from doughbuild import noop
from doughbuild.project import Project, build_locked
from doughbuild.stageapi import code_digest

from tests.conftest import REPO, write_engine_project

UNITS = 3 + 9 + 9 + 1  # read per episode, per_state and quantize per state, one gather


def _build(path, sets=None, episodes=None):
    proj = Project(path, episodes, sets)
    res, _ = build_locked(proj, 1, "sync", show_plan=False, progress=False)
    return res, proj


def _age(path, seconds=30):
    """Let time pass for what the stamp records by mtime (git's racy-clean rule waits for it)."""
    store = path.parent / "artifacts" / "store.zarr"
    old = time.time() - seconds
    for p in [store / "refs.log", store / "tables.log", *(store / "objects").iterdir()]:
        os.utime(p, (old, old))


@pytest.fixture
def stamped(tmp_path):
    """An engine project built, aged, and no-op built once: its stamp is kept."""
    path = write_engine_project(tmp_path)
    assert _build(path)[0].built
    _age(path)
    res, proj = _build(path)
    assert res.fresh == UNITS and proj.store.logs_loaded  # planned in full, then kept
    res, proj = _build(path)
    assert (res.fresh, res.built, proj.store.logs_loaded) == (UNITS, [], False)  # the stamp answered
    return path


def test_a_kept_stamp_answers_the_next_no_op_with_the_same_counts_and_plan(stamped, capsys):
    proj = Project(stamped)
    said = []
    res, cut = build_locked(proj, 1, "sync", show_plan=True, progress=False, say=said.append)
    assert (res.fresh, res.skipped, cut, proj.store.logs_loaded) == (UNITS, [], 0, False)
    assert res.to_json()["stamped"] and not _build(stamped, sets=["quantize.factor=1"])[0].stamped
    assert said == [f"  {UNITS} fresh"]  # what a full plan of an all-fresh build renders


def test_a_changed_source_file_plans_in_full(stamped):
    f = stamped.parent / "rec" / "s1" / "e2" / "a.bin"
    f.write_bytes(bytes(reversed(f.read_bytes())))  # same size; the stat cache sees a new mtime
    res, proj = _build(stamped)
    assert proj.store.logs_loaded and {d.stage for d in res.built} >= {"read"}
    assert [d.partition for d in res.built if d.stage == "read"] == ["e2"]


def test_a_new_episode_plans_in_full(stamped):
    write_engine_project(stamped.parent, episodes=("e1", "e2", "e3", "e4"))
    res, proj = _build(stamped)
    assert proj.store.logs_loaded and "e4" in {d.partition for d in res.built}


def test_an_artifact_removed_by_hand_is_rebuilt(stamped):
    import shutil

    objects = stamped.parent / "artifacts" / "store.zarr" / "objects" / "quantize"
    victim = sorted(objects.iterdir())[0]
    shutil.rmtree(victim)
    res, proj = _build(stamped)
    assert proj.store.logs_loaded and [d.key for d in res.built + res.restored if d.stage == "quantize"] == \
        [victim.name]


def test_a_ref_removed_from_the_log_is_rebuilt(stamped):
    proj = Project(stamped)
    proj.store.remove_ref("read", "e1")  # what `clean` does: a tombstone line in refs.log
    res, proj = _build(stamped)
    assert proj.store.logs_loaded and ("read", "e1") in {(d.stage, d.partition) for d in res.built + res.restored}


def test_a_set_a_review_and_an_episodes_filter_are_stamped_apart(stamped):
    res, proj = _build(stamped, sets=["quantize.factor=3"])
    assert proj.store.logs_loaded and "quantize" in {d.stage for d in res.built}
    res, proj = _build(stamped, episodes="e1")
    # the --set build moved quantize's refs: they come back from the run cache; no dataset stage
    assert proj.store.logs_loaded and res.fresh + len(res.restored) == 1 + 3 + 3 and res.restored
    from doughbuild.review import record

    record(proj.pipeline, "e2/1", None, None, {"quantize.factor": 2.0})
    res, proj = _build(stamped)
    assert proj.store.logs_loaded and [d.partition for d in res.built if d.stage == "quantize"] == ["e2/1"]


def test_a_changed_pipeline_or_stage_code_plans_in_full(tmp_path):
    pkg = tmp_path / "mystages"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "one.py").write_text(textwrap.dedent("""
        import numpy as np

        def first(files: list[str]) -> dict:
            return {"n": np.array(len(files))}
        """))
    rec = tmp_path / "rec" / "s1" / "e1"
    rec.mkdir(parents=True)
    (rec / "a.bin").write_bytes(b"abc")
    path = tmp_path / "pipeline.yaml"
    text = textwrap.dedent(f"""
        pythonpath: [{tmp_path}, {REPO}]
        sources:
          rec: {{glob: "rec/{{session}}/{{episode}}/*.bin"}}
        stages:
          first: {{function: "mystages.one:first", partition: episode, inputs: {{files: source.rec}}}}
        """)
    path.write_text(text)
    assert _build(path)[0].built
    _age(path)
    _build(path)
    assert not _build(path)[1].store.logs_loaded
    (pkg / "one.py").write_text((pkg / "one.py").read_text() + "\n# a comment changes the code digest\n")
    code_digest.cache_clear()  # a process digests a module once; each command is a new process
    res, proj = _build(path)
    assert proj.store.logs_loaded and len(res.built) == 1
    _age(path)
    _build(path)
    assert not _build(path)[1].store.logs_loaded
    path.write_text(text.replace("partition: episode,", "partition: episode, version: '2',"))
    res, proj = _build(path)
    assert proj.store.logs_loaded and len(res.built) == 1


def test_no_stamp_is_kept_right_after_a_build_or_for_targets(tmp_path):
    path = write_engine_project(tmp_path)
    _build(path)
    res, proj = _build(path)  # refs.log and objects/ changed within MARGIN_S: may be racy
    assert proj.store.logs_loaded and not (proj.store.root / noop.FILE).exists()
    _age(path)
    proj = Project(path)
    build_locked(proj, 1, "sync", show_plan=False, progress=False, targets=proj.targets(["read"]))
    assert not (proj.store.root / noop.FILE).exists()


def test_a_damaged_stamp_file_costs_a_full_plan(stamped):
    store = stamped.parent / "artifacts" / "store.zarr"
    for junk in (b"\x00not json", b"[1, 2]", json.dumps({"format": 1, "stamps": [1]}).encode()):
        (store / noop.FILE).write_bytes(junk)
        res, proj = _build(stamped)
        assert res.fresh == UNITS and proj.store.logs_loaded
    _build(stamped)
    assert not _build(stamped)[1].store.logs_loaded  # kept again
