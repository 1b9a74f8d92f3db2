"""The pipeline files shipped in pipelines/: each one plans from where it lies, against a
memory store (nothing is written into the repository); and the RoboCook file's wiring.
Building and publishing pipelines/pointcloud.yaml is in tests/test_robocook.py, next to
the RoboCook reader and Chamfer it checks the result with."""

from pathlib import Path

import pytest

from doughbuild.config import load
from doughbuild.partitions import discover
from doughbuild.plan import Planner
from doughbuild.stageapi import describe
from doughbuild.store import Store

PIPELINES = sorted((Path(__file__).resolve().parents[1] / "pipelines").glob("*.yaml"))


def test_pipelines_are_shipped():
    assert "pointcloud.yaml" in [p.name for p in PIPELINES]


@pytest.mark.parametrize("path", PIPELINES, ids=[p.name for p in PIPELINES])
def test_every_shipped_pipeline_plans_from_its_own_folder(path):
    pipeline = load(path)  # schema, graph, states_from
    assert Path(pipeline.store_path).is_relative_to(path.parent)  # its store goes beside it by default
    parts = discover(pipeline)
    assert parts.episodes, f"{path.name}: no source file found from {path.parent}"
    # The planner imports every stage, checks the wiring against its signature and its
    # params against its model; every unit is then to be built, none blocked.
    decisions = Planner(pipeline, Store.memory(), parts).plan()
    assert {d.status for d in decisions} <= {"stale", "pending"}
    assert {d.stage for d in decisions} == set(pipeline.spec.stages)
    for name, stage in pipeline.spec.stages.items():
        if stage.partition == "state" and name not in ("fps_mesh",):
            assert stage.view is not None, f"{path.name}: stages.{name} has no view"


def test_pointcloud_pipeline_wiring():
    pipeline = load(Path(__file__).resolve().parents[1] / "pipelines" / "pointcloud.yaml")
    stages = pipeline.spec.stages
    # One platform, RoboCook's, for the crop box, the floor plane and the published centre.
    platforms = {name: stages[name].params["platform"] for name in ("crop", "floor", "publish")}
    assert all(p == platforms["crop"] for p in platforms.values()) and platforms["crop"]["center"] == [0.425, -0.075]
    # The published shell keeps its fixed 1024 points (fail on too few); the denser cloud
    # the floor and mesh work on takes every dough point a RoboCook capture has.
    assert stages["fps_shell"].params.get("too_few", "fail") == "fail"
    assert stages["fps_shell"].params.get("n_points", 1024) == 1024
    assert stages["fps_mesh"].params == {"n_points": 4096, "too_few": "all"}
    assert stages["floor"].inputs["cloud"] == "fps_mesh#arrays"
    # No calibration stage and no camera frames: qa leaves those inputs unwired.
    assert set(stages["qa"].inputs) == {"mesh", "retention"}
    assert {"calibrate", "ingest"} <= describe(stages["qa"].function).optional
    assert stages["publish"].inputs["keyframes"] == "states"
