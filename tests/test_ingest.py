"""The image pass, on small two-PC episodes written here (known frames, clocks and poses),
on the simulated rig against its ground truth, and deprojection against Open3D."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from stages.lib.camera import deproject
from doughbuild.stage import StageError
from stages.ingest import IngestParams, ingest, ingest_block
from stages.lib.recording import RecordingSpec
from stages.lib.bagio import bag_summary
from tests.support.bags import REAL, REALSENSE, Msgs, write_bag
from tests.support.rig import RIG_FPS, rig_episode, rig_recording_spec, simulated_rig

TUM = REAL / "rgbd" / "tum"
H, W = 6, 8
K = np.array([[40.0, 0, 3.5], [0, 41.0, 2.5], [0, 0, 1]])
FPS = 15.0
T0 = 500.0
PC2_AHEAD = 0.015            # pc2's clock runs ahead of the robot's
HAND_SPEED = np.array([0.05, -0.02, 0.0])   # m/s, so tf interpolation has something to do
CAM_CALIB = {
    "cam1": (False, [0.8, 0.3, 0.4], Rotation.from_euler("xyz", [-120, 0, 150], degrees=True)),
    "cam4": (False, [0.2, -0.3, 0.45], Rotation.from_euler("xyz", [-125, 5, -40], degrees=True)),
    "cam5": (True, [0.05, 0.0, 0.02], Rotation.from_euler("z", 90, degrees=True)),
}


def _matrix(xyz, rot):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot.as_matrix(), xyz
    return m


def hand_pose(t):
    return _matrix([0.4, 0.0, 0.3] + HAND_SPEED * (t - T0), Rotation.from_euler("x", 180, degrees=True))


def write_calibration(d: Path, name: str, eye_on_hand: bool, xyz, rot):
    qx, qy, qz, qw = rot.as_quat()
    parent = "robot_effector_frame: panda_hand" if eye_on_hand else "robot_base_frame: panda_link0"
    (d / f"{name}.yaml").write_text(
        f"parameters:\n  eye_on_hand: {str(eye_on_hand).lower()}\n  {parent}\n  tracking_base_frame: {name}_color_optical_frame\n"
        f"transformation: {{x: {xyz[0]}, y: {xyz[1]}, z: {xyz[2]}, qx: {qx}, qy: {qy}, qz: {qz}, qw: {qw}}}\n")


def frame_value(cam: str, k: int) -> int:
    """What frame k of a camera shows, so a test can tell which frame was picked."""
    return (int(cam[-1]) * 40 + k) % 256


def camera_entries(m, cam, stamps, clock, depth_mm=600, drop=(), depth_size=(H, W)):
    out = []
    for k, t in enumerate(stamps):
        if k in drop:
            continue
        local = t + clock
        color = np.full((H, W, 3), frame_value(cam, k), np.uint8)
        color[..., 1] = 7
        depth = np.full(depth_size, depth_mm + k, np.uint16)
        depth[0, 0] = 0          # no reading
        depth[0, 1] = 4000       # beyond the valid range
        out += [(f"/{cam}/color/image_raw", local + 0.004, m.image(local, color, "rgb8")),
                (f"/{cam}/aligned_depth_to_color/image_raw", local + 0.006, m.image(local, depth, "16UC1")),
                (f"/{cam}/color/camera_info", local + 0.004, m.camera_info(local, K, (H, W)))]
    return out


def write_episode(d: Path, duration=3.0, drop=None, depth_size=None):
    """pc1.bag: /tf (moving hand), /tf_static, cam1. pc2.bag (clock ahead by PC2_AHEAD): cam4, cam5 (wrist).
    Frames carry per-camera jitter; returns the robot-clock stamps of every camera's frames."""
    m, rng = Msgs(), np.random.default_rng(0)
    d.mkdir(parents=True, exist_ok=True)
    n = int(duration * FPS)
    stamps = {c: T0 + np.arange(n) / FPS + rng.uniform(0, 1 / FPS) for c in CAM_CALIB}
    tcp = np.eye(4)
    tcp[2, 3] = 0.1034
    pc1 = [("/tf_static", T0, m.tf([m.transform(T0, "panda_hand", "panda_hand_tcp", tcp)]))]
    pc1 += [("/tf", t, m.tf([m.transform(t, "panda_link0", "panda_hand", hand_pose(t))]))
            for t in T0 - 0.5 + np.arange(int((duration + 1) * 100)) / 100]
    pc1 += camera_entries(m, "cam1", stamps["cam1"], 0.0, drop=(drop or {}).get("cam1", ()),
                          depth_size=(depth_size or {}).get("cam1", (H, W)))
    pc2 = [e for c in ("cam4", "cam5") for e in camera_entries(m, c, stamps[c], PC2_AHEAD, depth_mm=300)]
    write_bag(d / "pc1.bag", pc1)
    write_bag(d / "pc2.bag", pc2, compression="lz4")
    calib = d / "calibration"
    calib.mkdir(exist_ok=True)
    for name, (eoh, xyz, rot) in CAM_CALIB.items():
        write_calibration(calib, name, eoh, xyz, rot)
    return stamps


def spec(**camera_overrides):
    cams = [{"name": "cam1", "kind": "static"}, {"name": "cam4", "kind": "static", "depth_range": [0.2, 3.0]},
            {"name": "cam5", "kind": "wrist"}]
    for c in cams:
        c.update(camera_overrides.get(c["name"], {}))
    return RecordingSpec(cameras=cams, clock_offsets={"pc2*.bag": -PC2_AHEAD})


def sources(d: Path):
    return [str(d / "pc1.bag"), str(d / "pc2.bag")], sorted(str(p) for p in (d / "calibration").glob("*.yaml"))


def run_state(d, times, state, params=None):
    bags, calib = sources(d)
    kf = {"times": np.asarray(times, np.float64), "attrs": {"partitions": [str(i) for i in range(len(times))]}}
    return ingest(bags, calib, kf, {"session": "s1", "episode": "e1", "state": str(state)}, params or IngestParams(recording=spec()))


def test_each_camera_gets_its_nearest_frame_pose_and_intrinsics(tmp_path):
    stamps = write_episode(tmp_path)
    t_k = T0 + 1.234
    out = run_state(tmp_path, [T0 + 0.7, t_k], 1)
    assert out["attrs"]["cameras"] == ["cam1", "cam4", "cam5"] and out["attrs"]["kinds"] == ["static", "static", "wrist"]
    assert out["attrs"]["state"] == 1 and out["attrs"]["time"] == t_k
    for cam in ("cam1", "cam4", "cam5"):
        k = int(np.argmin(np.abs(stamps[cam] - t_k)))
        color, depth = out[f"cams/{cam}/color"], out[f"cams/{cam}/depth"]
        assert color.shape == (H, W, 3) and color.dtype == np.uint8
        assert color[0, 0, 0] == frame_value(cam, k) and color[0, 0, 1] == 7      # RGB order kept
        assert depth.shape == (H, W) and depth.dtype == np.float32
        base_mm = 600 if cam == "cam1" else 300
        assert depth[3, 3] == np.float32((base_mm + k) * 0.001)
        assert depth[0, 0] == 0 and depth[0, 1] == 0                             # no reading; beyond range
        np.testing.assert_array_equal(out[f"cams/{cam}/K"], K)
        stamp = float(out[f"cams/{cam}/stamp"])
        assert out[f"cams/{cam}/stamp"].shape == () and stamp == pytest.approx(stamps[cam][k], abs=1e-6)
        assert float(out[f"cams/{cam}/skew"]) == pytest.approx(stamp - t_k, abs=1e-6)
        assert abs(out["attrs"]["skew"][cam]) <= 0.5 / FPS + 1e-6
        eoh, xyz, rot = CAM_CALIB[cam]
        expected = hand_pose(stamp) @ _matrix(xyz, rot) if eoh else _matrix(xyz, rot)
        np.testing.assert_allclose(out[f"cams/{cam}/pose"], expected, atol=1e-9)


def test_pc2_clock_offset_is_applied(tmp_path):
    stamps = write_episode(tmp_path)
    t_k = float(stamps["cam4"][20])            # exactly on a cam4 frame, robot clock
    out = run_state(tmp_path, [t_k], 0)
    assert float(out["cams/cam4/skew"]) == pytest.approx(0.0, abs=1e-6)
    assert out["cams/cam4/color"][0, 0, 0] == frame_value("cam4", 20)
    # without the offset, pc2's stamps are 15 ms late and the same state sees a skew
    no_offset = IngestParams(recording=spec().model_copy(update={"clock_offsets": {}}))
    assert float(run_state(tmp_path, [t_k], 0, no_offset)["cams/cam4/skew"]) == pytest.approx(PC2_AHEAD, abs=1e-6)


def test_skew_beyond_the_limit_fails_with_the_gap(tmp_path):
    stamps = write_episode(tmp_path, drop={"cam1": range(10, 16)})
    t_k = float(stamps["cam1"][13])
    with pytest.raises(StageError, match=r"session 's1', episode 'e1', state '0': camera cam1: nearest frame on "
                                         r"/cam1/aligned_depth_to_color/image_raw in .*pc1.bag is [+-]0\.\d+ s from the "
                                         r"key frame t=\d+\.\d+; the limit is max_skew=0.05 s"):
        run_state(tmp_path, [t_k], 0)
    with pytest.raises(StageError, match=r"camera cam1: no frame on /cam1/aligned_depth_to_color/image_raw within ±2.0 s"):
        run_state(tmp_path, [T0 + 60.0], 0)


def test_depth_size_must_match_camera_info(tmp_path):
    write_episode(tmp_path, depth_size={"cam1": (H - 2, W)})
    with pytest.raises(StageError, match=r"bag .*pc1.bag: topic /cam1/aligned_depth_to_color/image_raw: depth image "
                                         r"is 8x4 but camera_info /cam1/color/camera_info says 8x6"):
        run_state(tmp_path, [T0 + 1.0], 0)


def test_depth_scale_from_a_topic(tmp_path):
    stamps = write_episode(tmp_path)
    m = Msgs()
    write_bag(tmp_path / "pc3.bag", [("/cam1/depth_units", T0, m.float32(0.0005))])
    bags, calib = sources(tmp_path)
    params = IngestParams(recording=spec(cam1={"depth_scale": "/cam1/depth_units"}))
    kf = {"times": np.array([T0 + 1.0]), "attrs": {}}
    out = ingest(bags + [str(tmp_path / "pc3.bag")], calib, kf, {"episode": "e1", "state": "0"}, params)
    k = int(np.argmin(np.abs(stamps["cam1"] - (T0 + 1.0))))
    assert out["cams/cam1/depth"][3, 3] == np.float32((600 + k) * 0.0005)


def test_calibration_problems_name_the_camera_and_file(tmp_path):
    write_episode(tmp_path)
    bags, calib = sources(tmp_path)
    kf = {"times": np.array([T0 + 1.0]), "attrs": {}}
    wrong_kind = IngestParams(recording=spec(cam5={"kind": "static", "depth_range": [0.07, 3]}))
    with pytest.raises(StageError, match=r"camera cam5 is static but calibration file .*cam5.yaml says eye_on_hand: true"):
        ingest(bags, calib, kf, {"episode": "e1", "state": "0"}, wrong_kind)
    with pytest.raises(StageError, match=r"episode 'e1', state '0': camera cam4: no calibration file named 'cam4.yaml'"):
        ingest(bags, [c for c in calib if "cam4" not in c], kf, {"episode": "e1", "state": "0"}, IngestParams(recording=spec()))
    with pytest.raises(StageError, match=r"state 3 does not exist; keyframes found 1 states"):
        ingest(bags, calib, kf, {"episode": "e1", "state": "3"}, IngestParams(recording=spec()))


def test_missing_camera_topic_lists_the_bag_topics(tmp_path):
    write_episode(tmp_path)
    params = IngestParams(recording=spec(cam4={"color": "/cam4/color/image_rect"}))
    with pytest.raises(StageError, match=r"topic '/cam4/color/image_rect' is in none of the bags \['pc1.bag', 'pc2.bag'\]; "
                                         r"did you mean '/cam4/color/image_raw'\?"):
        run_state(tmp_path, [T0 + 1.0], 0, params)


def test_block_recording_is_captured_at_its_middle(tmp_path):
    write_episode(tmp_path)
    bags, calib = sources(tmp_path)
    out = ingest_block(bags, calib, IngestParams(recording=spec()), {"session": "s1"})
    pc1, pc2 = bag_summary(bags[0]), bag_summary(bags[1])
    # the span both PCs recorded, on the robot clock
    lo, hi = max(pc1["start"], pc2["start"] - PC2_AHEAD), min(pc1["end"], pc2["end"] - PC2_AHEAD)
    assert out["attrs"]["time"] == pytest.approx((lo + hi) / 2, abs=1e-6)
    assert "state" not in out["attrs"] and max(abs(v) for v in out["attrs"]["skew"].values()) <= 0.5 / FPS
    assert set(out) >= {"cams/cam5/pose", "cams/cam1/depth", "cams/cam4/color"}


def test_pointcloud_camera(tmp_path):
    m = Msgs()
    rng = np.random.default_rng(2)
    xyz = rng.uniform(-0.1, 0.1, (50, 3)).astype(np.float32)
    rgb = rng.integers(0, 255, (50, 3)).astype(np.uint8)
    entries = [("/cloud1/points", T0 + k / FPS, m.pointcloud(T0 + k / FPS, xyz + k, rgb)) for k in range(30)]
    write_bag(tmp_path / "pc1.bag", entries)
    write_calibration(tmp_path, "cloud1", False, *CAM_CALIB["cam1"][1:])
    params = IngestParams(recording=RecordingSpec(cameras=[{"name": "cloud1", "pointcloud": "/cloud1/points"}]))
    kf = {"times": np.array([T0 + 10 / FPS + 0.01]), "attrs": {}}
    out = ingest([str(tmp_path / "pc1.bag")], [str(tmp_path / "cloud1.yaml")], kf, {"episode": "e1", "state": "0"}, params)
    np.testing.assert_array_equal(out["cams/cloud1/points"], xyz + 10)
    np.testing.assert_array_equal(out["cams/cloud1/colors"], rgb)
    np.testing.assert_allclose(out["cams/cloud1/pose"], _matrix(*CAM_CALIB["cam1"][1:]))


def test_outputs_are_deterministic(tmp_path):
    write_episode(tmp_path)
    a = run_state(tmp_path, [T0 + 1.1], 0)
    b = run_state(tmp_path, [T0 + 1.1], 0)
    assert a.keys() == b.keys() and a["attrs"] == b["attrs"]
    json.dumps(a["attrs"])
    for k in a:
        if k != "attrs":
            np.testing.assert_array_equal(a[k], b[k])


def test_tum_frame_deprojects_like_open3d():
    o3d = pytest.importorskip("open3d")
    depth_raw = cv2.imread(str(TUM / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    color = np.ascontiguousarray(cv2.imread(str(TUM / "TUM_color.png"))[..., ::-1])
    intr = o3d.io.read_pinhole_camera_intrinsic(str(TUM / "camera_primesense.json"))
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(color), o3d.geometry.Image(depth_raw), depth_scale=5000.0, depth_trunc=1e6,
        convert_rgb_to_intensity=False)
    ref = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intr)
    depth_m = (depth_raw / 5000.0).astype(np.float32)
    pts, cols = deproject(depth_m, intr.intrinsic_matrix, color)
    assert pts.dtype == np.float32 and cols.dtype == np.uint8
    assert len(pts) == len(ref.points) == np.count_nonzero(depth_raw)
    np.testing.assert_allclose(pts, np.asarray(ref.points), rtol=0, atol=4 * np.finfo(np.float32).eps * depth_m.max())
    np.testing.assert_array_equal(cols, np.round(np.asarray(ref.colors) * 255).astype(np.uint8))
    only = o3d.geometry.PointCloud.create_from_depth_image(o3d.geometry.Image(depth_m), intr, depth_scale=1.0, depth_trunc=1e6)
    np.testing.assert_allclose(deproject(depth_m, intr.intrinsic_matrix), np.asarray(only.points), rtol=0, atol=1e-6)


# --- the simulated rig ----------------------------------------------------------------------

@pytest.fixture(scope="session")
def rig(tmp_path_factory):
    return simulated_rig(tmp_path_factory)


def _points_in_base(out, cam, pose):
    pts = deproject(out[f"cams/{cam}/depth"], out[f"cams/{cam}/K"])
    return pts @ pose[:3, :3].T + pose[:3, 3]


def test_rig_frames_deproject_onto_the_true_dough(rig):
    """Every state and camera: decoded depth, intrinsics, the chosen frame and the pose chain
    (static calibration; tf at the frame stamp for wrist cameras, across pc2's clock offset)
    put the dough where the ground truth has it. The true extrinsics replace the published
    ones (which carry injected 5-15 mm errors) so that millimetres mean something."""
    from doughrig import PLATFORM
    from stages.keyframes import KeyframeParams, keyframes
    root, summary = rig
    spec_ = rig_recording_spec()
    name, bags, calibration, gt = rig_episode(root, summary, 0)
    kf = keyframes(bags, KeyframeParams(recording=spec_), {"episode": name})
    params = IngestParams(recording=spec_, max_skew=0.5 / RIG_FPS + 0.01)
    cx, cy = PLATFORM["center_xy"]
    hx, hy = np.array(PLATFORM["size_xy"]) / 2
    top = PLATFORM["top_z"]
    for k in range(len(kf["times"])):
        out = ingest(bags, calibration, kf, {"episode": name, "state": str(k)}, params)
        tree = cKDTree(gt["surface_points"][k])
        kinds = dict(zip(out["attrs"]["cameras"], out["attrs"]["kinds"]))
        for i, cam in enumerate(gt["camera_names"]):
            published, true = gt["extrinsics_published"][i], gt["extrinsics_true"][i]
            pose = out[f"cams/{cam}/pose"]
            if kinds[cam] == "static":
                np.testing.assert_allclose(pose, published, atol=1e-9)
                pose_true = true
            else:
                pose_true = pose @ np.linalg.inv(published) @ true     # base <- hand at the stamp, then the truth
            world = _points_in_base(out, cam, pose_true)
            # dough only: inside the platform, above its top (the rod is small; fingers hover higher)
            keep = ((np.abs(world[:, 0] - cx) < hx) & (np.abs(world[:, 1] - cy) < hy)
                    & (world[:, 2] > top + 0.004) & (world[:, 2] < top + 0.08))
            assert keep.sum() >= 50, (k, cam)
            assert np.median(tree.query(world[keep])[0]) < 0.0015, (k, cam)


def test_rig_block_take(rig):
    root, summary = rig
    session = summary["sessions"][0]
    bags = sorted(str(root / f) for f in session["block_bags"].values())
    calibration = sorted(str(root / f) for f in session["calibration"])
    out = ingest_block(bags, calibration, IngestParams(recording=rig_recording_spec(), max_skew=0.5 / RIG_FPS + 0.01),
                       {"session": session["name"]})
    assert out["attrs"]["cameras"] == ["cam1", "cam2", "cam3", "cam4", "cam5", "cam6"]
    for cam in out["attrs"]["cameras"]:
        assert np.count_nonzero(out[f"cams/{cam}/depth"]) > 0
        assert out[f"cams/{cam}/color"].shape == out[f"cams/{cam}/depth"].shape + (3,)


def test_realsense_device_bag_stamps_on_another_clock_fail_clearly(tmp_path):
    """rs-record bags stamp images with the device clock (~360 s) but record them from 0 s:
    the frame search reports the gap instead of pairing unrelated times."""
    write_calibration(tmp_path, "d435", False, [0, 0, 0.5], Rotation.identity())
    cam = {"name": "d435", "color": "/device_0/sensor_1/Color_0/image/data",
           "depth": "/device_0/sensor_0/Depth_0/image/data", "camera_info": "/device_0/sensor_0/Depth_0/info/camera_info",
           "depth_scale": "/device_0/sensor_0/option/Depth Units/value"}
    params = IngestParams(recording=RecordingSpec(cameras=[cam]))
    with pytest.raises(StageError, match=r"session 's1': camera d435: nearest frame on /device_0/sensor_0/Depth_0/image/data "
                                         r"in .*librealsense_single_depth_color_640x480.bag is \+360\.\d+ s from the key frame"):
        ingest_block([str(REALSENSE)], [str(tmp_path / "d435.yaml")], params, {"session": "s1"})
