"""pipeline.yaml validation: every error names file, line, field path and what was expected."""

import json
import subprocess
import sys

import pytest

from doughbuild.cli import Project
from doughbuild.config import SpecError, load



def err(path) -> str:
    with pytest.raises(SpecError) as e:
        Project(path).planner()
    return str(e.value)


def test_unknown_key_names_line_and_path(engine_project):
    t = engine_project.read_text().replace("  read: {function", "  read: {colour: red, function")
    engine_project.write_text(t)
    msg = err(engine_project)
    assert "stages.read.colour" in msg and "unknown key" in msg
    line = [i for i, l in enumerate(t.splitlines(), 1) if "colour" in l][0]
    assert f"pipeline.yaml:{line}:" in msg


def test_wrong_param_type_and_unknown_param(engine_project):
    t = engine_project.read_text().replace("inputs: {read: read}", "inputs: {read: read}\n    params: {factor: lots}")
    engine_project.write_text(t)
    msg = err(engine_project)
    assert "stages.per_state.params.factor" in msg and "lots" in msg
    engine_project.write_text(t.replace("factor: lots", "factr: 2"))
    assert "stages.per_state.params.factr: unknown key" in err(engine_project)


def test_unknown_stage_reference_suggests(engine_project):
    engine_project.write_text(engine_project.read_text().replace("inputs: {read: read}", "inputs: {read: reed}"))
    msg = err(engine_project)
    assert "unknown stage 'reed'" in msg and "did you mean 'read'" in msg


def test_cycle_is_printed_as_a_path(engine_project):
    t = engine_project.read_text().replace("inputs: {read: read}", "inputs: {read: quantize}")
    engine_project.write_text(t)
    msg = err(engine_project)
    assert "cycle" in msg and "per_state -> quantize -> per_state" in msg.replace("quantize -> per_state -> quantize", "per_state -> quantize -> per_state")


def test_bad_function_and_unwired_input(engine_project):
    engine_project.write_text(engine_project.read_text().replace("engine_stages:read", "engine_stages:raed"))
    assert "has no function 'raed'" in err(engine_project)


def test_glob_needs_episode_field(engine_project):
    engine_project.write_text(engine_project.read_text().replace("{episode}", "{ep}"))
    msg = err(engine_project)
    assert "sources.rec.glob" in msg and "{episode}" in msg


def test_bad_set_and_bad_yaml(engine_project, tmp_path):
    with pytest.raises(SpecError, match="expected STAGE.PARAM=VALUE"):
        Project(engine_project, None, ["factor=2"]).planner()
    with pytest.raises(SpecError, match="unknown stage 'mesh'"):
        Project(engine_project, None, ["mesh.depth=2"]).planner()
    bad = tmp_path / "bad.yaml"
    bad.write_text("sources: [\n")
    with pytest.raises(SpecError, match="bad.yaml:.*not valid YAML"):
        load(bad)


def test_schema_command_prints_json_schema():
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "schema"], capture_output=True, text=True, check=True)
    schema = json.loads(out.stdout)
    assert "stages" in schema["properties"] and schema["additionalProperties"] is False


def doughbuild(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_a_source_glob_matching_nothing_is_a_spec_error(engine_project):
    t = engine_project.read_text().replace('"rec/{session}/{episode}/*.bin"', '"recs/{session}/{episode}/*.bin"')
    engine_project.write_text(t)
    out = doughbuild("build", "-p", str(engine_project))
    line = [i for i, l in enumerate(t.splitlines(), 1) if "recs/" in l][0]
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert f"pipeline.yaml:{line}: sources.rec.glob: 'recs/{{session}}/{{episode}}/*.bin' matches no file" in out.stderr


def test_a_session_input_matching_nothing_names_the_session(engine_project):
    engine_project.write_text(engine_project.read_text() + 'sessions:\n  inputs: {cal: "cal/{session}/*.yaml"}\n')
    msg = err(engine_project)
    assert "sessions.inputs.cal" in msg and "'cal/{session}/*.yaml' matches no file for session 's1'" in msg


def test_episodes_matching_nothing_is_a_spec_error(engine_project):
    out = doughbuild("build", "--episodes", "x*", "-p", str(engine_project))
    assert out.returncode == 2 and "--episodes 'x*' matches none of the 3 episodes" in out.stderr


def test_duplicate_keys_name_both_lines(engine_project, tmp_path):
    t = engine_project.read_text().replace("stages:\n", "stages:\n  gather: {function: x, partition: dataset}\n", 1)
    engine_project.write_text(t)
    lines = [i for i, l in enumerate(t.splitlines(), 1) if l.startswith("  gather:")]
    with pytest.raises(SpecError, match=rf"stages.gather: key 'gather' appears twice, on lines {lines[0]} and {lines[1]}"):
        load(engine_project)
    reviews = engine_project.parent / "reviews.yaml"
    engine_project.write_text(t.replace("  gather: {function: x, partition: dataset}\n", "", 1))
    reviews.write_text("decisions: []\ndecisions: []\n")
    out = doughbuild("status", "-p", str(engine_project))
    assert out.returncode == 2 and "reviews.yaml: decisions: key 'decisions' appears twice, on lines 1 and 2" in out.stderr


def test_no_pipeline_creates_no_store(tmp_path):
    for cmd in ("build", "status", "verify", "gc", "publish"):
        out = doughbuild(cmd, cwd=tmp_path)
        assert out.returncode == 2 and "pipeline file not found" in out.stderr, cmd
    assert list(tmp_path.iterdir()) == []


# --- the validated-file cache (speccache.py) ---------------------------------------------------

def test_records_have_the_schemas_fields():
    """config.py's records, which the engine reads, mirror schema.py's models field for field."""
    import dataclasses

    from doughbuild import config, schema

    for name in ("SourceSpec", "SessionsSpec", "ViewSpec", "StageSpec", "OverrideSpec", "PipelineSpec"):
        model, record = getattr(schema, name), getattr(config, name)
        assert list(model.model_fields) == [f.name for f in dataclasses.fields(record)], name


def test_a_file_validated_before_loads_without_pydantic_or_yaml(engine_project, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv("DOUGHBUILD_CACHE_DIR", str(cache))
    t = engine_project.read_text() + "overrides:\n  - {match: 'e1', set: {per_state.factor: 3}, reason: why}\n"
    engine_project.write_text(t + "shared: {a: &x [1, 2.5, null, true]}\n")
    first = load(engine_project)  # validated, then kept
    assert len(list((cache / "pipelines").iterdir())) == 1
    check = ("import json, sys; from doughbuild.config import load; p = load(sys.argv[1]); "
             "print(json.dumps([p.spec_json, sorted([list(k), v] for k, v in p._lines.items()), "
             "'pydantic' in sys.modules, 'yaml' in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", check, str(engine_project)], capture_output=True, text=True,
                         check=True)
    spec, lines, pydantic, yaml = json.loads(out.stdout)
    assert not pydantic and not yaml
    assert spec == first.spec_json and lines == sorted([list(k), v] for k, v in first._lines.items())
    again = load(engine_project)
    assert again.spec == first.spec and again.order == first.order and again.line_of("overrides", 0) == \
        first.line_of("overrides", 0) == t.splitlines().index("overrides:") + 2


def test_an_edited_file_is_validated_again(engine_project, tmp_path, monkeypatch):
    monkeypatch.setenv("DOUGHBUILD_CACHE_DIR", str(tmp_path / "cache"))
    load(engine_project)
    engine_project.write_text(engine_project.read_text().replace("  read: {function", "  read: {colour: red, function"))
    with pytest.raises(SpecError, match="stages.read.colour: unknown key"):
        load(engine_project)


def test_data_json_cannot_hold_is_validated_every_time(engine_project, tmp_path, monkeypatch):
    """A YAML date keeps its type, as validation gave it; such a file is not kept."""
    import datetime

    cache = tmp_path / "cache"
    monkeypatch.setenv("DOUGHBUILD_CACHE_DIR", str(cache))
    engine_project.write_text(engine_project.read_text() + "shared: {when: 2024-05-01}\n")
    for _ in range(2):
        assert load(engine_project).spec.shared == {"when": datetime.date(2024, 5, 1)}
    assert not (cache / "pipelines").exists()
