import numpy as np
import pytest
from scipy.spatial import cKDTree

from doughbuild.stage import StageError
from stages.fps import FpsParams, fps_shell, fps_volume


def cloud(n=5000, seed=0):
    rng = np.random.default_rng(seed)
    # Uneven density, as the wrist cameras make it: a dense cap on a sparse block.
    sparse = rng.uniform(0, 0.05, (n // 5, 3))
    dense = rng.uniform([0, 0, 0.045], [0.05, 0.05, 0.05], (n - n // 5, 3))
    points = np.vstack([sparse, dense]).astype(np.float32)
    return {"points": points, "colors": np.zeros((n, 3), np.uint8), "camera": np.zeros(n, np.int16), "attrs": {}}


def test_samples_1024_distinct_points_evenly():
    c = cloud()
    out = fps_shell(c, FpsParams())
    assert out["points"].shape == (1024, 3) and out["points"].dtype == np.float32
    assert len(np.unique(out["index"])) == 1024
    assert np.array_equal(out["points"], c["points"][out["index"]])
    assert "colors" not in out and "camera" not in out
    # Even coverage: every input point is near a sample, despite the 4:1 density contrast.
    d, _ = cKDTree(out["points"]).query(c["points"])
    assert d.max() < 0.006
    assert out["attrs"] == {"points_in": 5000, "points_out": 1024}


def test_deterministic_and_volume_alike():
    c = cloud()
    a, b = fps_volume(c, FpsParams()), fps_volume(c, FpsParams())
    assert a["points"].tobytes() == b["points"].tobytes()
    assert np.array_equal(a["index"], fps_shell(c, FpsParams())["index"])
    assert not np.array_equal(a["index"], fps_volume(c, FpsParams(start_index=5))["index"])


def test_too_few_points():
    with pytest.raises(StageError, match=r"1000 points, need ≥ 1024"):
        fps_shell(cloud(1000), FpsParams())


def test_too_few_distinct_points():
    c = cloud(600)
    c["points"] = np.repeat(c["points"], 2, axis=0)
    with pytest.raises(StageError, match=r"only \d+ distinct points among 1200, need ≥ 1024"):
        fps_volume(c, FpsParams())
