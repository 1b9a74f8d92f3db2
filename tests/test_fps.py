import numpy as np
import pydantic
import pytest
from scipy.spatial import cKDTree

from doughbuild.stage import StageError
from stages.fps import FpsParams, ShellParams, fps_shell, fps_volume


# The uniform test cloud below fills a volume, where the shell's stray-point test (which
# judges points by their neighbours' plane) has no meaning: the policy tests turn it off.
KEEP_ALL = {"max_plane_offset": None}


def cloud(n=5000, seed=0):
    rng = np.random.default_rng(seed)
    # Uneven density, as the wrist cameras make it: a dense cap on a sparse block.
    sparse = rng.uniform(0, 0.05, (n // 5, 3))
    dense = rng.uniform([0, 0, 0.045], [0.05, 0.05, 0.05], (n - n // 5, 3))
    points = np.vstack([sparse, dense]).astype(np.float32)
    return {"points": points, "colors": np.zeros((n, 3), np.uint8), "camera": np.zeros(n, np.int16), "attrs": {}}


def test_samples_1024_distinct_points_evenly():
    c = cloud()
    out = fps_shell(c, ShellParams(**KEEP_ALL))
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
    assert np.array_equal(a["index"], fps_shell(c, ShellParams(**KEEP_ALL))["index"])
    assert not np.array_equal(a["index"], fps_volume(c, FpsParams(start_index=5))["index"])


def test_too_few_points():
    with pytest.raises(StageError, match=r"1000 points, need ≥ 1024") as error:
        fps_shell(cloud(1000), ShellParams(**KEEP_ALL))
    # The runner prints the pipeline's stage name before it (fps_mesh reuses fps_shell): the
    # message names the field and the way out, not a function.
    assert str(error.value) == "1000 points, need ≥ 1024 (n_points; too_few: all would keep them all)"


def test_too_few_policy_is_a_documented_parameter():
    field = FpsParams.model_fields["too_few"]
    assert field.default == "fail"
    assert all(word in field.description.lower() for word in ("'fail'", "'all'", "flag", "publish"))
    with pytest.raises(pydantic.ValidationError):
        FpsParams(too_few="pad")


def test_too_few_all_keeps_every_point_in_input_order_and_flags_it():
    c = cloud(1000)
    c["viewpoints"] = np.zeros((1, 3), np.float32)
    out = fps_shell(c, ShellParams(n_points=4096, too_few="all", **KEEP_ALL),
                    partition={"session": "s", "episode": "e1", "state": "3"})
    assert np.array_equal(out["index"], np.arange(1000)) and out["index"].dtype == np.int64
    assert out["points"].tobytes() == c["points"].tobytes()
    assert np.array_equal(out["camera"], c["camera"])
    assert out["attrs"]["points_in"] == out["attrs"]["points_out"] == 1000
    assert out["attrs"]["flags"] == [{"kind": "fps", "target": "e1/3", "detail": "1000 distinct of 1000 points, "
                                      "fewer than n_points 4096: kept them all (too_few: all)"}]
    again = fps_shell(c, ShellParams(n_points=4096, too_few="all", **KEEP_ALL), partition={"episode": "e1", "state": "3"})
    assert again["points"].tobytes() == out["points"].tobytes()


def test_too_few_all_keeps_each_distinct_point_once():
    c = cloud(600)
    c["points"] = np.repeat(c["points"], 2, axis=0)  # 1200 rows, 600 distinct: too few for 1024 either way
    out = fps_volume(c, FpsParams(too_few="all"))
    assert np.array_equal(out["index"], np.arange(0, 1200, 2))  # first occurrences, input order
    assert len(np.unique(out["points"], axis=0)) == 600
    assert out["attrs"]["points_out"] == 600 and out["attrs"]["flags"][0]["kind"] == "fps"
    assert out["attrs"]["flags"][0]["detail"].startswith("600 distinct of 1200 points")


def test_too_few_all_with_enough_points_is_plain_fps():
    c = cloud()
    out = fps_shell(c, FpsParams(too_few="all"))
    assert np.array_equal(out["index"], fps_shell(c, FpsParams())["index"])
    assert "flags" not in out["attrs"]


def test_too_few_distinct_points():
    c = cloud(600)
    c["points"] = np.repeat(c["points"], 2, axis=0)
    with pytest.raises(StageError, match=r"^only \d+ distinct points among 1200, need ≥ 1024 \(n_points; too_few"):
        fps_volume(c, FpsParams())


# --- the shell leaves stray points out ------------------------------------------------------

def sphere(n=20000, radius=0.03, noise=0.0002, strays=200, seed=0):
    """A noisy sphere's surface and `strays` points 2-6 mm outside it (flying pixels), last."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n + strays, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    r = radius + np.concatenate([rng.normal(0, noise, n), rng.uniform(0.002, 0.006, strays)])
    return {"points": (direction * r[:, None]).astype(np.float32), "attrs": {}}


def test_shell_leaves_stray_points_out_that_plain_fps_seeks():
    c = sphere()
    stray = np.arange(len(c["points"])) >= 20000
    plain = fps_shell(c, ShellParams(**KEEP_ALL))
    out = fps_shell(c, ShellParams())
    # FPS seeks out what lies far from the rest: 1 % of the cloud, but a sixth of a plain shell.
    assert stray[plain["index"]].mean() > 0.15
    assert stray[out["index"]].mean() < 0.02
    assert np.array_equal(out["points"], c["points"][out["index"]])  # the index is into the input
    assert 180 <= out["attrs"]["off_surface"] <= 200 + 20000 * 0.01  # the strays, and few surface points
    assert out["attrs"]["points_in"] == len(c["points"]) and out["attrs"]["points_out"] == 1024
    again = fps_shell(c, ShellParams())
    assert again["points"].tobytes() == out["points"].tobytes()


def test_noise_ratio_follows_a_noisier_rig():
    c = sphere(noise=0.001, strays=0)  # 1 mm depth noise: a millimetre off the plane is common
    assert fps_shell(c, ShellParams(noise_ratio=None))["attrs"]["off_surface"] > 1000
    assert fps_shell(c, ShellParams())["attrs"]["off_surface"] < 200  # 1 %


def test_too_few_after_leaving_strays_out_says_so():
    c = sphere(n=1000, strays=100)
    with pytest.raises(StageError, match=r"^\d+ points, need ≥ 1024 \(n_points; too_few: all would keep them all; "
                                         r"\d+ more lay off the surface, beyond max_plane_offset\)$"):
        fps_shell(c, ShellParams())
    out = fps_shell(c, ShellParams(too_few="all"), partition={"episode": "e1", "state": "0"})
    assert out["attrs"]["flags"][0]["detail"].startswith(f"{out['attrs']['points_out']} distinct of 1100 points (")


def test_plain_fps_params_get_the_shell_defaults():
    c = sphere()
    assert fps_shell(c, FpsParams())["index"].tobytes() == fps_shell(c, ShellParams())["index"].tobytes()
