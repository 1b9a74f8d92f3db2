import numpy as np
import pytest

from stages.crop import CropParams, crop
from doughbuild.stage import StageError


def grid_cloud():
    # 1 cm lattice over 0.3 x 0.3 x 0.2 m around the default platform centre.
    axes = [np.arange(0.30, 0.601, 0.01), np.arange(-0.15, 0.151, 0.01), np.arange(-0.05, 0.151, 0.01)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)
    n = len(points)
    return {
        "points": points,
        "colors": np.arange(n * 3, dtype=np.uint32).reshape(n, 3).astype(np.uint8),
        "camera": (np.arange(n) % 3).astype(np.int16),
        "attrs": {},
    }


def test_keeps_exactly_the_box_and_the_rows_with_it():
    cloud = grid_cloud()
    params = CropParams(platform={"center": (0.45, 0.0), "size": (0.1, 0.06)}, z_min=0.0, z_max=0.05)
    out = crop(cloud, params)
    p = out["points"]
    assert np.all(np.abs(p[:, 0] - 0.45) <= 0.05 + 1e-6) and np.all(np.abs(p[:, 1]) <= 0.03 + 1e-6)
    assert np.all((p[:, 2] >= 0) & (p[:, 2] <= 0.05 + 1e-6))
    # float32 lattice values on the boundary may fall either side; count the interior.
    inner = np.all(np.abs(cloud["points"] - [0.45, 0, 0.025]) < [0.0495, 0.0295, 0.0245], axis=1)
    assert inner.sum() <= len(p) <= 11 * 7 * 6
    keep = params.platform.box(params.z_min, params.z_max).contains(cloud["points"].astype(np.float64))
    assert np.array_equal(out["colors"], cloud["colors"][keep])
    assert np.array_equal(out["camera"], cloud["camera"][keep])
    assert out["points"].dtype == np.float32 and out["camera"].dtype == np.int16
    assert out["attrs"] == {"points_in": len(cloud["points"]), "points_out": len(p)}


def test_too_few_points_names_the_step_and_counts():
    cloud = grid_cloud()
    with pytest.raises(StageError, match=r"\d+ of \d+ points kept, need ≥ 200"):
        crop(cloud, CropParams(platform={"size": (0.01, 0.01)}))


def test_unknown_parameter_is_rejected():
    with pytest.raises(ValueError):
        CropParams(centre=(0, 0))
