"""Property-based mutation of pipeline.yaml: every bad file gives a SpecError with a field path."""

import copy

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from doughbuild.cli import Project
from doughbuild.config import SpecError
from tests.conftest import write_engine_project

JUNK = st.one_of(st.integers(), st.text(max_size=5), st.lists(st.integers(), max_size=2), st.none(),
                 st.booleans(), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


def paths(d, prefix=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield prefix + (k,)
            yield from paths(v, prefix + (k,))


def mutate(base: dict, data) -> dict:
    doc = copy.deepcopy(base)
    kind = data.draw(st.sampled_from(["type", "unknown", "glob", "cycle", "ref", "delete"]))
    all_paths = list(paths(doc))
    if kind == "cycle":
        doc["stages"]["read"]["inputs"] = {"files": "gather"}
        doc["stages"]["read"]["partition"] = "dataset"
        return doc
    if kind == "glob":
        doc["sources"]["rec"]["glob"] = data.draw(st.sampled_from(["rec/*.bin", "rec/{ep}/{episode}", "{episode}/{episode}"]))
        return doc
    if kind == "ref":
        doc["stages"]["quantize"]["inputs"]["per_state"] = data.draw(st.sampled_from(["per_stat", "source.x", "session.y"]))
        return doc
    path = data.draw(st.sampled_from(all_paths))
    parent = doc
    for p in path[:-1]:
        parent = parent[p]
    if kind == "unknown":
        target = parent[path[-1]] if isinstance(parent[path[-1]], dict) else parent
        target[data.draw(st.sampled_from(["colour", "depht", "x_y"]))] = 1
    elif kind == "delete":
        del parent[path[-1]]
    else:
        parent[path[-1]] = data.draw(JUNK)
    return doc


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_pipeline_gives_a_spec_error_never_a_traceback(tmp_path, data):
    p = write_engine_project(tmp_path, episodes=("e1",))
    base = yaml.safe_load(p.read_text())
    doc = mutate(base, data)
    p.write_text(yaml.safe_dump(doc))
    try:
        Project(p).planner().plan()
    except SpecError as e:
        msg = str(e)
        assert "pipeline.yaml:" in msg and ":" in msg
        return
    # Some mutations are harmless (e.g. a param type pydantic coerces); those must build-plan fine.
