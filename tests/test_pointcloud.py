import numpy as np
import open3d as o3d
import pytest

from doughbuild.stage import StageError
from doughbuild.stageapi import describe
from stages.pointcloud import PointcloudParams, pointcloud, pointcloud_states

PARTITION = {"session": "s1", "episode": "ep_7", "state": "003"}


def write_cloud(path, n=500, seed=0, colors=True):
    rng = np.random.default_rng(seed)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.uniform(0, 0.1, (n, 3))))
    rgb = rng.integers(0, 256, (n, 3), dtype=np.uint8)
    if colors:
        pcd.colors = o3d.utility.Vector3dVector(rgb / 255.0)
    o3d.io.write_point_cloud(str(path), pcd)
    return np.asarray(pcd.points), rgb


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_loads_points_and_exact_colours(tmp_path, suffix):
    points, rgb = write_cloud(tmp_path / f"003{suffix}")
    out = pointcloud([str(tmp_path / f"003{suffix}")], PARTITION, PointcloudParams())
    assert out["points"].dtype == np.float32 and np.allclose(out["points"], points, atol=1e-7)
    assert out["colors"].dtype == np.uint8 and np.array_equal(out["colors"], rgb)
    assert out["camera"].dtype == np.int16 and not out["camera"].any()
    assert out["attrs"]["points_in"] == out["attrs"]["points_out"] == 500


def test_picks_the_state_file_by_template(tmp_path):
    (tmp_path / "ep_7").mkdir()
    files = []
    for state, seed in [("002", 1), ("003", 2), ("004", 3)]:
        write_cloud(tmp_path / "ep_7" / f"{state}_raw.ply", seed=seed)
        files.append(str(tmp_path / "ep_7" / f"{state}_raw.ply"))
    out = pointcloud(files, PARTITION, PointcloudParams(filename="{episode}/{state}_raw.ply"))
    assert out["attrs"]["file"] == files[1]
    with pytest.raises(StageError, match=r"0 of 3 files end with '003.ply'"):
        pointcloud(files, PARTITION, PointcloudParams())


def test_errors_name_the_file(tmp_path):
    with pytest.raises(StageError, match="does not exist"):
        pointcloud([str(tmp_path / "missing.ply")], PARTITION, PointcloudParams())
    write_cloud(tmp_path / "grey.ply", colors=False)
    with pytest.raises(StageError, match="grey.ply has no colours"):
        pointcloud([str(tmp_path / "grey.ply")], PARTITION, PointcloudParams())
    write_cloud(tmp_path / "small.ply", n=50)
    with pytest.raises(StageError, match=r"small.ply holds 50 points, need ≥ 200"):
        pointcloud([str(tmp_path / "small.ply")], PARTITION, PointcloudParams())


def test_states_lists_the_episode_in_publish_keyframes_layout():
    clouds = {"ep_7/10": {"attrs": {"file": "10_raw.ply"}}, "ep_7/2": {"attrs": {"file": "2_raw.ply"}}}
    excluded = {"clouds": {"ep_7/3": "'pointcloud' failed for ep_7/3: 3_raw.ply holds 50 points"}}
    out = pointcloud_states(clouds, excluded, {"session": "default", "episode": "ep_7", "state": None})
    assert out["attrs"]["partitions"] == ["2", "3", "10"]  # natural order; a failed state is listed too
    assert out["attrs"]["session"] == "default" and out["attrs"]["n_actions"] == 0
    assert out["actions"].shape == (0, 11) and out["actions"].dtype == np.float32
    assert describe("stages.pointcloud:pointcloud_states").inputs == ("clouds",)
    with pytest.raises(StageError, match="episode ep_7: no states"):
        pointcloud_states({}, {"clouds": {}}, {"session": "default", "episode": "ep_7", "state": None})
