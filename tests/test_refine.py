import numpy as np
import pytest

from doughbuild.stage import StageError
from stages.refine import RefineParams, refine

# A 4 x 2 cm footprint on a 1 mm grid whose cell (0, 0) starts at (0.01, 0.02).
FLOOR = {
    "footprint": np.pad(np.ones((40, 20), bool), 5),
    "footprint_origin": np.array([0.01 - 0.005, 0.02 - 0.005]),
    "footprint_resolution": np.asarray(0.001),
    "attrs": {},
}


def volume(seed=0):
    rng = np.random.default_rng(seed)
    points = rng.uniform([0.0, 0.01, 0.0], [0.06, 0.05, 0.02], size=(20000, 3)).astype(np.float32)
    return {"points": points, "attrs": {}}


def in_footprint(p, grow=0.0):
    return (p[:, 0] >= 0.01 - grow) & (p[:, 0] < 0.05 + grow) & (p[:, 1] >= 0.02 - grow) & (p[:, 1] < 0.04 + grow)


def test_removes_points_outside_the_footprint():
    cloud = volume()
    out = refine(cloud, FLOOR, RefineParams())
    expected = in_footprint(cloud["points"].astype(np.float64))
    assert np.array_equal(out["points"], cloud["points"][expected])
    assert out["attrs"] == {"points_in": 20000, "points_out": int(expected.sum())}


def test_margin_grows_the_footprint():
    cloud = volume()
    out = refine(cloud, FLOOR, RefineParams(margin=0.003))
    p = cloud["points"].astype(np.float64)
    assert in_footprint(p).sum() < len(out["points"]) <= in_footprint(p, grow=0.0031).sum()


def test_disabled_passes_through():
    cloud = volume()
    out = refine(cloud, FLOOR, RefineParams(enabled=False))
    assert out["points"].tobytes() == cloud["points"].tobytes()
    assert out["attrs"] == {"points_in": 20000, "points_out": 20000}


def test_too_few_points():
    cloud = {"points": np.full((500, 3), 0.5, np.float32), "attrs": {}}
    with pytest.raises(StageError, match=r"0 of 500 points kept, need ≥ 200"):
        refine(cloud, FLOOR, RefineParams())
