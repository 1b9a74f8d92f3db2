"""qa on attrs only: the checks each input enables, and a rig without calibrate or ingest."""

import pytest

from doughbuild.stageapi import describe
from stages.qa import QaParams, qa

PARTITION = {"session": "s1", "episode": "e1", "state": None}


def a(**attrs):
    return {"attrs": attrs}


def inputs():
    # State 2's mesh is 30 % off the median and disagrees with its cloud; state 1's outlier
    # step kept too few points; e1/3 failed upstream.
    mesh = {"e1/0": a(volume_m3=60e-6, cloud_to_mesh_p95_mm=1.0), "e1/1": a(volume_m3=61e-6, cloud_to_mesh_p95_mm=1.2),
            "e1/2": a(volume_m3=80e-6, cloud_to_mesh_p95_mm=4.5)}
    retention = {"e1/0": a(points_in=2000, points_out=1900), "e1/1": a(points_in=2000, points_out=300),
                 "e1/2": a(points_in=2000, points_out=1800)}
    excluded = {"mesh": {"e1/3": "'fps_mesh' failed for e1/3: 900 points"}, "retention": {}}
    return mesh, retention, excluded


CALIBRATE = a(per_camera={"cam1": {"rmse_mm": 0.4, "correction_mm": 6.0},
                          "cam2": {"rmse_mm": 3.1, "correction_mm": 25.0}})
INGEST = {"e1/0": a(skew={"cam1": 0.01, "cam2": 0.30})}


def kinds(out):
    return sorted((f["kind"], f["target"]) for f in out["attrs"]["flags"])


def test_without_calibrate_or_ingest_the_other_checks_still_run():
    mesh, retention, excluded = inputs()
    out = qa(mesh=mesh, retention=retention, excluded=excluded, params=QaParams(), partition=PARTITION)
    assert kinds(out) == [("failed", "e1/3"), ("mesh", "e1/2"), ("retention", "e1/1"), ("volume", "e1/2")]
    assert out["attrs"]["checks"] == ["failed", "mesh", "retention", "volume"]
    assert list(out["volume_states"]) == ["e1/0", "e1/1", "e1/2"]


def test_with_calibrate_and_ingest_their_flags_join():
    mesh, retention, excluded = inputs()
    out = qa(mesh=mesh, retention=retention, excluded=excluded, params=QaParams(), partition=PARTITION,
             ingest=INGEST, calibrate=CALIBRATE)
    assert kinds(out) == [("calibration", "s1"), ("calibration", "s1"), ("failed", "e1/3"), ("mesh", "e1/2"),
                          ("retention", "e1/1"), ("skew", "e1/0"), ("volume", "e1/2")]
    details = [f["detail"] for f in out["attrs"]["flags"] if f["kind"] == "calibration"]
    assert details == ["cam2 ICP RMSE 3.10 mm > 2.0 mm", "cam2 correction 25.0 mm > 20.0 mm"]
    assert out["attrs"]["checks"] == ["calibration", "failed", "mesh", "retention", "skew", "volume"]


def test_the_engine_may_leave_calibrate_and_ingest_unwired():
    stage = describe("stages.qa:qa")
    assert stage.optional == {"calibrate", "ingest"}
    assert set(stage.inputs) == {"mesh", "retention", "calibrate", "ingest"}


def test_volume_check_uses_the_mesh_choice_prior_and_reports_the_drift():
    # As mesh_choice gives them: each state's deviation from the median of the episode's other states.
    mesh = {"e1/0": a(volume_m3=100e-6, prior_m3=101e-6), "e1/1": a(volume_m3=101e-6, prior_m3=100.5e-6),
            "e1/2": a(volume_m3=104.5e-6, prior_m3=100.5e-6), "e1/3": a(volume_m3=98e-6, prior_m3=None)}
    retention = {p: a(points_in=2000, points_out=1900) for p in mesh}
    out = qa(mesh=mesh, retention=retention, excluded={}, params=QaParams(), partition=PARTITION)
    assert kinds(out) == [("volume", "e1/2")]  # +4.0 % > 3 %; e1/3 (no prior): -1.5 % from the median
    assert "+4.0 % from the median of the episode's other states, 100.5 cm³" in out["attrs"]["flags"][0]["detail"]
    assert out["attrs"]["volume_drift"] == pytest.approx(104.5 / 98 - 1)
