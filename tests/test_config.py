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
