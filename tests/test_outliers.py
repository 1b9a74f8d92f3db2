import numpy as np
import pytest

from doughbuild.stage import StageError
from stages.outliers import OutlierParams, outliers


def noisy_sphere(n=3000, n_far=30, seed=0):
    rng = np.random.default_rng(seed)
    surface = rng.normal(size=(n, 3))
    surface = 0.03 * surface / np.linalg.norm(surface, axis=1, keepdims=True)
    far = rng.uniform(-0.1, 0.1, size=(n_far, 3))
    far = far[np.linalg.norm(far, axis=1) > 0.06]
    points = np.vstack([surface, far]).astype(np.float32)
    m = len(points)
    colors, camera = np.full((m, 3), 7, np.uint8), np.arange(m, dtype=np.int16)
    cloud = {"points": points, "colors": colors, "camera": camera, "attrs": {}}
    return cloud, n


def test_removes_far_outliers_and_keeps_the_surface():
    cloud, n = noisy_sphere()
    out = outliers(cloud, OutlierParams())
    kept = out["camera"].astype(int)  # the camera column doubles as the original row index
    assert np.all(kept[kept >= n] < 0)  # no far point survives
    assert len(kept) > 0.95 * n
    assert np.array_equal(out["points"], cloud["points"][kept])
    assert out["attrs"]["points_in"] == len(cloud["points"]) and out["attrs"]["points_out"] == len(kept)


def test_radius_pass_runs_after_the_statistical_one():
    cloud, _ = noisy_sphere()
    out = outliers(cloud, OutlierParams(std_ratio=10.0, radius=0.005, radius_min_points=5))
    assert out["attrs"]["after_statistical"] > out["attrs"]["points_out"]
    assert np.all(np.linalg.norm(out["points"], axis=1) < 0.031)


def test_deterministic():
    cloud, _ = noisy_sphere()
    a, b = outliers(cloud, OutlierParams()), outliers(cloud, OutlierParams())
    assert all(np.array_equal(a[k], b[k]) for k in ("points", "colors", "camera"))


def test_too_few_points():
    cloud, _ = noisy_sphere(n=150, n_far=0)
    with pytest.raises(StageError, match=r"\d+ of 150 points kept, need ≥ 200"):
        outliers(cloud, OutlierParams())
