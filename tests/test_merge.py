from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from stages.lib.camera import deproject
from doughbuild.stage import StageError
from stages.merge import MergeParams, merge

TUM = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "rgbd" / "tum"
K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])


def test_matches_open3d_on_a_real_kinect_frame():
    depth = cv2.imread(str(TUM / "TUM_depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 5000
    color = cv2.imread(str(TUM / "TUM_color.png"))[..., ::-1].copy()
    intrinsic = o3d.io.read_pinhole_camera_intrinsic(str(TUM / "camera_primesense.json"))
    arrays = {"depth": depth, "color": color, "K": intrinsic.intrinsic_matrix, "pose": np.eye(4)}
    art = ingest({"kinect": ("static", arrays)})
    ours = merge(art, MergeParams(depth_range={"static": (0.0, 100.0)}))
    theirs = o3d.geometry.PointCloud.create_from_rgbd_image(
        o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(color), o3d.geometry.Image(depth), depth_scale=1.0, depth_trunc=100.0,
            convert_rgb_to_intensity=False,
        ),
        intrinsic,
    )
    assert (depth == 0).mean() > 0.1  # the frame has holes; they must be skipped
    assert np.allclose(ours["points"], np.asarray(theirs.points), atol=1e-5)
    assert np.array_equal(ours["colors"], np.round(np.asarray(theirs.colors) * 255).astype(np.uint8))


def flat_camera(depth_m: float, shape=(48, 64), kind_color=(10, 200, 30)):
    depth = np.full(shape, depth_m, np.float32)
    depth[0, 0] = 0  # no reading
    return depth, np.broadcast_to(np.array(kind_color, np.uint8), (*shape, 3)).copy()


def ingest(cameras: dict) -> dict:
    """cameras: name -> (kind, arrays without the cams/<name>/ prefix)."""
    out = {"attrs": {"cameras": list(cameras), "kinds": [kind for kind, _ in cameras.values()]}}
    for name, (_, arrays) in cameras.items():
        out.update({f"cams/{name}/{key}": value for key, value in arrays.items()})
    return out


def pose(t=(0.0, 0.0, 0.0), flip=True) -> np.ndarray:
    p = np.eye(4)
    if flip:  # looking straight down: optical z -> base -z
        p[:3, :3] = np.diag([1.0, -1.0, -1.0])
    p[:3, 3] = t
    return p


def test_merges_cameras_into_the_base_frame_keeping_colour_and_camera():
    depth_a, color_a = flat_camera(0.4)
    depth_b, color_b = flat_camera(0.2, kind_color=(1, 2, 3))
    art = ingest({
        "top": ("static", {"depth": depth_a, "color": color_a, "K": K, "pose": pose((0.45, 0, 0.4))}),
        "wrist": ("wrist", {"depth": depth_b, "color": color_b, "K": K, "pose": pose((0.45, 0, 0.2))}),
    })
    out = merge(art, MergeParams())
    n = depth_a.size - 1
    assert len(out["points"]) == 2 * n and out["points"].dtype == np.float32
    assert np.allclose(out["points"][:, 2], 0.0, atol=1e-6)  # both see the table plane z = 0
    assert np.array_equal(out["camera"], np.repeat(np.array([0, 1], np.int16), n))
    assert np.array_equal(out["colors"][n:], np.broadcast_to([1, 2, 3], (n, 3)))
    # The principal point lands under the camera.
    centre = np.argmin(np.linalg.norm(out["points"][:n, :2] - [0.45, 0], axis=1))
    assert np.allclose(out["points"][centre], [0.45, 0, 0], atol=1e-6)
    assert out["attrs"]["points_per_camera"] == {"top": n, "wrist": n}
    assert out["attrs"]["points_in"] == 2 * depth_a.size


def test_clips_depth_per_camera_kind():
    depth, color = flat_camera(0.6)
    depth[:24] = 0.3  # upper half within the D405 range, lower half beyond it
    depth[0, 0] = 0
    art = ingest({"wrist": ("wrist", {"depth": depth, "color": color, "K": K, "pose": pose()})})
    out = merge(art, MergeParams(min_points=1))
    assert len(out["points"]) == 24 * 64 - 1
    out = merge(art, MergeParams(depth_range={"wrist": (0.07, 1.0)}, min_points=1))
    assert len(out["points"]) == depth.size - 1
    with pytest.raises(StageError, match=r"no depth_range for camera kinds \['wrist'\]"):
        merge(art, MergeParams(depth_range={"static": (0.3, 3.0)}))


def test_pointcloud2_cameras_and_their_nans():
    points = np.array([[0, 0, 0.5], [np.nan, 0, 1], [0.1, 0, 4.0]] * 100, np.float32)
    colors = np.tile(np.array([[9, 8, 7]], np.uint8), (300, 1))
    art = ingest({"pc": ("static", {"points": points, "colors": colors, "pose": pose((0, 0, 1.0))})})
    out = merge(art, MergeParams(min_points=1))
    assert len(out["points"]) == 100  # the NaN rows and the 4 m reading are gone
    assert np.allclose(out["points"], [0, 0, 0.5])


def test_applies_calibration_in_the_camera_frame():
    depth, color = flat_camera(0.3)
    shift = np.eye(4)
    shift[:3, 3] = [0.002, 0, 0]  # 2 mm along the camera's x
    calibrate = {"corrections_cam": shift[None], "attrs": {"cameras": ["wrist"]}}
    for arm in (pose((0.4, 0, 0.3)), pose((0.5, 0.1, 0.3)) @ np.diag([-1.0, -1.0, 1.0, 1.0])):
        art = ingest({"wrist": ("wrist", {"depth": depth, "color": color, "K": K, "pose": arm})})
        plain, refined = merge(art, MergeParams()), merge(art, MergeParams(), calibrate=calibrate)
        # The correction moves with the hand: along the camera's x at every arm pose.
        assert np.allclose(refined["points"] - plain["points"], arm[:3, 0] * 0.002, atol=1e-6)
    with pytest.raises(StageError, match="camera 'wrist' has no calibration"):
        merge(art, MergeParams(), calibrate={"corrections_cam": shift[None], "attrs": {"cameras": ["other"]}})


def test_stride_and_voxel_bound_the_size():
    depth, color = flat_camera(0.4, shape=(96, 128))
    art = ingest({"top": ("static", {"depth": depth, "color": color, "K": K, "pose": pose()})})
    assert len(merge(art, MergeParams(stride=2))["points"]) == 48 * 64 - 1
    out = merge(art, MergeParams(voxel=0.005))
    points = deproject(depth, K).astype(np.float64)
    voxels = np.unique(np.floor((points @ pose()[:3, :3].T) / 0.005), axis=0)
    assert len(out["points"]) == len(voxels) < depth.size / 10


def test_misregistered_colour_is_an_error():
    depth, color = flat_camera(0.4)
    art = ingest({"top": ("static", {"depth": depth, "color": color[:10], "K": K, "pose": pose()})})
    with pytest.raises(StageError, match="colour must be registered to depth"):
        merge(art, MergeParams())
