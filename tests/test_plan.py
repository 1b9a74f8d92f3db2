"""The planner's rebuild sets and reasons: exactly what rebuilds, and why."""

import os
import time

from doughbuild.cli import Project

from tests.conftest import write_engine_project
from tests.support.build import built, run


def reasons(path, sets=()):
    proj = Project(path, None, list(sets))
    return {(d.stage, d.partition): d.reason for d in proj.planner().plan() if d.status != "fresh"}


def test_first_build_then_noop(engine_project):
    res, _ = run(engine_project)
    assert len(res.built) == 3 + 9 + 9 + 1 and not res.failed
    res, _ = run(engine_project)
    assert built(res) == set() and res.fresh == 22


def test_parameter_change_rebuilds_that_stage_and_downstream(engine_project):
    run(engine_project)
    text = engine_project.read_text().replace(
        'inputs: {read: read}', 'inputs: {read: read}\n    params: {factor: 3.0}')
    engine_project.write_text(text)
    r = reasons(engine_project)
    assert r[("per_state", "e1/0")].kind == "params"
    assert "factor: 1.0 → 3.0" in r[("per_state", "e1/0")].detail
    res, _ = run(engine_project)
    # per_state everywhere; quantize only where its input changed; gather only if a total changed
    assert {s for s, _ in built(res)} >= {"per_state"}
    assert {p for s, p in built(res) if s == "per_state"} == {f"{e}/{k}" for e in ("e1", "e2", "e3") for k in "012"}
    assert not any(s == "read" for s, _ in built(res))


def test_set_is_keyed_like_a_parameter_and_switching_back_reuses(engine_project):
    run(engine_project)
    r = reasons(engine_project, ["per_state.factor=2"])
    assert r[("per_state", "e2/1")].kind == "override" and "--set" in r[("per_state", "e2/1")].detail
    res, _ = run(engine_project, ["per_state.factor=2"])
    assert {s for s, _ in built(res)} - {"quantize", "gather"} == {"per_state"}
    res, _ = run(engine_project)  # back to the default: the run cache has every artifact
    assert built(res) == set() and len(res.restored) >= 9


def test_per_episode_and_per_state_override(tmp_path):
    p = write_engine_project(tmp_path, extra="""
overrides:
  - {match: "e2", set: {per_state.factor: 5}}
""")
    res, _ = run(p)
    assert not res.failed
    p.write_text(p.read_text().replace('match: "e2"', 'match: "e3/1"'))
    r = reasons(p)
    ps = {k for k in r if k[0] == "per_state"}
    assert ps == {("per_state", "e2/0"), ("per_state", "e2/1"), ("per_state", "e2/2"), ("per_state", "e3/1")}
    assert all(r[k].kind == "override" for k in ps)
    res, _ = run(p)
    assert {x for x in built(res) if x[0] == "per_state"} == ps


def test_code_change_names_the_module(tmp_path, monkeypatch):
    import doughbuild.stageapi as sa

    p = write_engine_project(tmp_path)
    run(p)
    real = sa.code_digest

    def fake(ref):
        d, files = real(ref)
        if ref.endswith(":quantize"):
            return "0" * 32, (("tests.engine_stages", "edited"),)
        return d, files

    monkeypatch.setattr("doughbuild.plan.code_digest", fake)
    r = reasons(p)
    assert {k[0] for k in r} - {"gather"} == {"quantize"}
    assert r[("quantize", "e1/0")].kind == "code" and "tests.engine_stages" in r[("quantize", "e1/0")].detail


def test_touched_identical_source_is_not_reread(engine_project):
    # written a minute ago: a file younger than keys.RACY_S is read again by every plan
    ago = time.time_ns() - 60 * 10**9
    for path in (engine_project.parent / "rec").rglob("*"):
        os.utime(path, ns=(ago, ago))
    _, proj = run(engine_project)
    f = engine_project.parent / "rec" / "s1" / "e1" / "a.bin"
    data = f.read_bytes()
    f.write_bytes(data)  # a new mtime, the same bytes
    os.utime(f, ns=(ago + 10**9, ago + 10**9))
    res, proj = run(engine_project)
    assert built(res) == set()
    assert proj.statcache.bytes_read == len(data)  # re-hashed once, because the stat changed
    res, proj = run(engine_project)
    assert proj.statcache.bytes_read == 0  # and never read again


def test_changed_source_rebuilds_only_that_episode(engine_project):
    run(engine_project)
    f = engine_project.parent / "rec" / "s1" / "e2" / "a.bin"
    f.write_bytes(b"\x05" * 3000)
    r = reasons(engine_project)
    assert r[("read", "e2")].kind == "input" and "rec" in r[("read", "e2")].detail
    res, _ = run(engine_project)
    eps = {p.split("/")[0] for s, p in built(res) if s != "gather"}
    assert eps == {"e2"}


def test_early_cutoff(engine_project):
    """quantize's output rarely changes: downstream of an unchanged output stays fresh."""
    run(engine_project)
    # factor 1.000001 changes per_state's bytes but not quantize's floor(total / 1e6)
    res, _ = run(engine_project, ["per_state.factor=1.000001"])
    stages = {s for s, _ in built(res)}
    assert "per_state" in stages and "quantize" in stages
    assert "gather" not in stages  # quantize rebuilt with identical output: gather is cut off


def test_added_episode_builds_only_it(engine_project):
    run(engine_project)
    d = engine_project.parent / "rec" / "s1" / "e9"
    d.mkdir(parents=True)
    (d / "a.bin").write_bytes(b"\x01" * 50)
    res, _ = run(engine_project)
    assert {p.split("/")[0] for s, p in built(res) if s != "gather"} == {"e9"}
    assert ("gather", "all") in built(res)


def test_failure_is_isolated_and_retried(engine_project):
    res, _ = run(engine_project, ["read.fail_on=e2"])
    assert [(d.stage, d.partition) for d, _ in res.failed] == [("read", "e2")]
    assert "injected failure" in res.failed[0][1]
    assert {p.split("/")[0] for s, p in built(res) if s == "quantize"} == {"e1", "e3"}
    gathered = [d for d in res.built if d.stage == "gather"]
    assert gathered  # the dataset still builds from the good episodes
    r = reasons(engine_project, ["read.fail_on=e2"])
    assert r[("read", "e2")].kind == "failed"


def test_episodes_filter_skips_dataset_stages(engine_project):
    res, _ = run(engine_project, episodes="e1")
    assert {p.split("/")[0] for s, p in built(res)} == {"e1"}


def test_a_code_change_of_a_seeded_stage_with_equal_output_is_cut_off(engine_project):
    """per_state draws seeded noise. Its seed comes from its partition and data inputs, not
    its code: a new code version (a comment edit) re-runs it with the same seed, its output
    is bit-identical, and quantize is cut off (with a seed from the key it was not)."""
    run(engine_project)
    before = Project(engine_project).store.refs[("per_state", "e1/0")]
    text = engine_project.read_text().replace("inputs: {read: read}", 'inputs: {read: read}\n    version: "2"')
    engine_project.write_text(text)
    assert reasons(engine_project)[("per_state", "e1/0")].kind == "code"
    res, proj = run(engine_project)
    assert {s for s, _ in built(res)} == {"per_state"}
    after = proj.store.refs[("per_state", "e1/0")]
    assert after.key != before.key and after.digest == before.digest


def test_a_metrics_only_change_reruns_no_consumer_of_the_arrays(engine_project):
    """quantize reads per_state#arrays: a change in per_state's attrs alone (a QA setting)
    leaves it fresh; a consumer of the whole artifact still re-runs."""
    text = engine_project.read_text().replace("inputs: {per_state: per_state}", "inputs: {per_state: per_state#arrays}")
    engine_project.write_text(text)
    run(engine_project)
    res, proj = run(engine_project, ["per_state.note=second"])
    assert {s for s, _ in built(res)} == {"per_state"}
    assert proj.store.provenance("per_state", proj.store.refs[("per_state", "e1/0")].key)["metrics"]["note"] == "second"
    engine_project.write_text(text.replace("per_state#arrays", "per_state"))
    res, _ = run(engine_project, ["per_state.note=third"])
    assert {s for s, _ in built(res)} == {"per_state", "quantize"}


def test_an_input_view_other_than_attrs_or_arrays_is_a_spec_error(engine_project):
    import pytest

    from doughbuild.config import SpecError, load

    engine_project.write_text(engine_project.read_text().replace("inputs: {read: read}", "inputs: {read: read#points}"))
    with pytest.raises(SpecError, match="may end in #attrs or #arrays"):
        load(engine_project)


def test_a_plan_does_not_import_the_stages_while_their_code_is_unchanged(engine_project, monkeypatch):
    import pytest

    import doughbuild.plan
    from doughbuild.config import SpecError

    run(engine_project)  # the build saves each stage function's description in the stat cache
    first = [(d.stage, d.partition, d.status, d.key) for d in Project(engine_project).planner().plan()]

    def no_import(ref):
        raise AssertionError(f"described {ref}")

    monkeypatch.setattr(doughbuild.plan, "describe", no_import)
    again = [(d.stage, d.partition, d.status, d.key) for d in Project(engine_project).planner().plan()]
    assert again == first and all(s == "fresh" for _, _, s, _ in again)
    with pytest.raises(AssertionError, match="per_state"):  # a value not validated before: the model decides
        Project(engine_project, None, ["per_state.factor=2"]).planner()
    monkeypatch.undo()
    with pytest.raises(SpecError, match="factor"):  # and still says what is wrong with it
        Project(engine_project, None, ["per_state.factor=not-a-number"]).planner()


def test_an_edited_stage_module_is_described_afresh(tmp_path):
    import pytest

    from doughbuild.config import SpecError

    (tmp_path / "rec" / "s1" / "e1").mkdir(parents=True)
    (tmp_path / "rec" / "s1" / "e1" / "a.bin").write_bytes(b"x")
    mod = tmp_path / "memo_stages_mod.py"
    mod.write_text("import numpy as np\n\ndef count(files: list):\n    return {'n': np.array(len(files))}\n")
    p = tmp_path / "pipeline.yaml"
    p.write_text(f"pythonpath: [{tmp_path}]\nsources:\n  rec: {{glob: 'rec/{{session}}/{{episode}}/*.bin'}}\n"
                 "stages:\n  count: {function: 'memo_stages_mod:count', partition: episode, inputs: {files: source.rec}}\n")
    res, _ = run(p)
    assert len(res.built) == 1
    mod.write_text(mod.read_text().replace("files: list", "files: list, other"))  # a new input, not wired
    from doughbuild.stageapi import code_digest, describe

    describe.cache_clear()
    code_digest.cache_clear()
    import sys

    sys.modules.pop("memo_stages_mod", None)
    with pytest.raises(SpecError, match="input 'other' of 'memo_stages_mod:count' is not wired"):
        Project(p).planner()


def test_the_fresh_units_fast_path_decides_exactly_as_decide(engine_project, monkeypatch):
    import shutil

    from doughbuild.plan import Planner
    from doughbuild.run import build
    from doughbuild.executors import SyncExecutor
    from doughbuild.targets import parse

    run(engine_project)
    proj = Project(engine_project)
    force = parse(["per_state/e1/1"], proj.pipeline, proj.parts.episodes)
    build(proj.planner(), SyncExecutor(), force=force)  # a forced artifact: its ref keeps the unforced key as base
    store = Project(engine_project).store
    shutil.rmtree(store.artifact_path("per_state", store.refs[("per_state", "e2/0")].key))  # one artifact gone
    store.commit_ref(store.refs[("read", "e3")].as_corrupt("flipped byte"))  # and one ref marked corrupt

    def fields(decisions):
        return [(d.stage, d.partition, d.status, d.reason, d.key, d.base, d.params, d.params_digest, d.code,
                 d.inputs, d.loads, d.overrides) for d in decisions]

    def fast_and_decided():
        fast = fields(Project(engine_project).planner().plan())
        with monkeypatch.context() as m:
            m.setattr(Planner, "_decide_all", lambda self, stage, scopes: [self.decide(stage, sc) for sc in scopes])
            return fast, fields(Project(engine_project).planner().plan())

    fast, decided = fast_and_decided()
    assert fast == decided
    status = {(s, p): st for s, p, st, *_ in fast}
    assert status[("per_state", "e1/1")] == "fresh" and status[("per_state", "e2/0")] == "stale"
    assert status[("read", "e3")] == "stale" and status[("read", "e1")] == "fresh"
    run(engine_project)  # every unit fresh: each stage's readers also skip looking its units up
    fast, decided = fast_and_decided()
    assert fast == decided and {status for _, _, status, *_ in fast} == {"fresh"}


def test_the_plan_says_which_stages_have_new_code_before_it_imports_one(tmp_path):
    """before_import is handed the stages new to the store and every stage that reads one: the
    modules a local cluster's workers start with."""
    import sys

    from doughbuild.stageapi import code_digest, describe

    (tmp_path / "rec" / "s1" / "e1").mkdir(parents=True)
    (tmp_path / "rec" / "s1" / "e1" / "a.bin").write_bytes(b"x")
    for name in ("newcode_one", "newcode_two", "newcode_three"):
        (tmp_path / f"{name}.py").write_text(
            "import numpy as np\n\ndef count(files: list):\n    return {'n': np.array(len(files))}\n\n"
            "def double(up: dict):\n    return {'n': up['n'] * 2}\n")
    p = tmp_path / "pipeline.yaml"
    p.write_text(f"pythonpath: [{tmp_path}]\nsources:\n  rec: {{glob: 'rec/{{session}}/{{episode}}/*.bin'}}\n"
                 "stages:\n"
                 "  a: {function: 'newcode_one:count', partition: episode, inputs: {files: source.rec}}\n"
                 "  b: {function: 'newcode_two:double', partition: episode, inputs: {up: a}}\n"
                 "  c: {function: 'newcode_one:count', partition: episode, inputs: {files: source.rec}}\n"
                 "  d: {function: 'newcode_three:double', partition: episode, inputs: {up: b}}\n")

    def hooked() -> list:
        calls: list = []
        proj = Project(p)
        proj.before_import = calls.append
        proj.planner()
        return calls

    assert hooked() == [["a", "b", "c", "d"]]   # a new store: everything
    run(p)
    assert hooked() == []                        # nothing new: nothing imported, no hook
    (tmp_path / "newcode_two.py").write_text((tmp_path / "newcode_two.py").read_text() + "# edited\n")
    describe.cache_clear()
    code_digest.cache_clear()
    sys.modules.pop("newcode_two", None)
    assert hooked() == [["b", "d"]]              # the edited stage and what reads it, not a or c
