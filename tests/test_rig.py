"""End-to-end tests of the simulated rig: one tiny episode (96x72 px, 2 Hz, 3 grasps)
read back through rosbags' AnyReader, checked against the ground truth."""

import hashlib
import json

import cv2
import numpy as np
import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from doughrig import RECORDING_SPEC, simulate
from doughrig.grasps import finger_region
from doughrig.spec import (CAMERA_BAG, CAMERAS, DOUGH_HSV, PC2_CLOCK_OFFSET_S, STATIC_CAMERAS, bag_topics,
                                 camera_topics)

ARGS = dict(episodes=1, sessions=1, seed=3, resolution=(96, 72), fps=2.0, grasps=(3, 3))
EPISODE = "s00_e000"
NOETIC = get_typestore(Stores.ROS1_NOETIC)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig")
    return out, simulate(out, workers=1, **ARGS)


def read_bag(path):
    """topic -> list of (stamp s, record time s, message), plus topic -> msgtype."""
    topics, types = {}, {}
    with AnyReader([path], default_typestore=NOETIC) as reader:
        for conn, record_ns, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            header = getattr(msg, "header", None) or msg.transforms[0].header
            stamp = header.stamp.sec + header.stamp.nanosec * 1e-9
            topics.setdefault(conn.topic, []).append((stamp, record_ns * 1e-9, msg))
            types[conn.topic] = conn.msgtype
    return topics, types


@pytest.fixture(scope="module")
def bags(sim):
    out, _ = sim
    return {b: read_bag(out / "recordings" / "s00" / EPISODE / f"{b}.bag") for b in ("pc1", "pc2")}


@pytest.fixture(scope="module")
def gt(sim):
    out, _ = sim
    return dict(np.load(out / "ground_truth" / f"{EPISODE}.npz"))


def tf_pose(tf_msg, static_msg, child):
    """panda_link0 <- child from one /tf message and the /tf_static message."""
    edges = {}
    for t in list(tf_msg.transforms) + list(static_msg.transforms):
        tr, q = t.transform.translation, t.transform.rotation
        M = np.eye(4)
        M[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        M[:3, 3] = [tr.x, tr.y, tr.z]
        edges[t.child_frame_id] = (t.header.frame_id, M)
    T = np.eye(4)
    while child != "panda_link0":
        child, M = edges[child][0], edges[child][1] @ np.eye(4)
        T = M @ T
    return T


def at(stream, t):
    return min(stream, key=lambda item: abs(item[0] - t))


def last_before(stream, t):
    return max((item for item in stream if item[0] <= t), key=lambda item: item[0])


def test_layout_and_summary(sim):
    out, summary = sim
    json.dumps(summary)
    (ep,) = summary["episodes"]
    assert ep["name"] == EPISODE and ep["session"] == "s00" and ep["n_grasps"] == 3 and ep["n_states"] == 4
    for rel in [*ep["files"].values(), ep["ground_truth"], "ground_truth/s00_calibration.npz",
                "calibration/s00/block.ply", "calibration/s00/block/pc1.bag", "calibration/s00/block/pc2.bag",
                *[f"calibration/s00/{c}.yaml" for c in CAMERAS]]:
        assert (out / rel).is_file(), rel
    assert summary["clock_offsets"] == {"pc1.bag": 0.0, "pc2.bag": PC2_CLOCK_OFFSET_S}
    assert summary["cameras"] == {c: ("d435i" if c in STATIC_CAMERAS else "d405") for c in CAMERAS}
    assert summary["sizes"]["total_bytes"] > summary["sizes"]["bag_bytes"] > 0
    assert set(RECORDING_SPEC["cameras"]) == set(CAMERAS)
    json.dumps(RECORDING_SPEC)


def test_topics_types_and_counts(bags, sim):
    _, summary = sim
    duration = summary["episodes"][0]["duration_s"]
    for bag, (topics, types) in bags.items():
        assert set(topics) == set(bag_topics(bag))
        for cam in (c for c in CAMERAS if CAMERA_BAG[c] == bag):
            t = camera_topics(cam)
            assert types[t["color"]] == types[t["depth"]] == "sensor_msgs/msg/Image"
            assert types[t["color_info"]] == types[t["depth_info"]] == "sensor_msgs/msg/CameraInfo"
            counts = {k: len(topics[v]) for k, v in t.items()}
            assert len(set(counts.values())) == 1 and abs(counts["color"] - duration * ARGS["fps"]) <= 1.5
            _, _, colour = topics[t["color"]][0]
            _, _, depth = topics[t["depth"]][0]
            _, _, info = topics[t["color_info"]][0]
            assert (colour.encoding, colour.width, colour.height, colour.step) == ("rgb8", 96, 72, 288)
            assert (depth.encoding, depth.step, depth.is_bigendian) == ("16UC1", 192, 0)
            assert colour.header.frame_id == depth.header.frame_id == info.header.frame_id == f"{cam}_color_optical_frame"
            assert info.distortion_model == "plumb_bob" and not info.D.any()
            assert info.K.shape == (9,) and info.P.shape == (12,) and np.allclose(info.R, np.eye(3).ravel())
            stamps = [s for s, _, _ in topics[t["color"]]]
            assert stamps == [s for s, _, _ in topics[t["depth"]]], "colour and aligned depth share stamps"
    pc1 = bags["pc1"][1]
    assert pc1["/joint_states"] == "sensor_msgs/msg/JointState" and pc1["/tf"] == pc1["/tf_static"] == "tf2_msgs/msg/TFMessage"


def test_pc2_clock_runs_ahead(bags, gt):
    # Both PCs see the same true start; pc2 stamps are true time + 15 ms.
    start = gt["state_times"][0] - 0.75  # the first hover starts the recording
    pc1_first = min(s for topic, items in bags["pc1"][0].items() for s, _, _ in items if topic.startswith("/cam"))
    pc2_first = min(s for items in bags["pc2"][0].values() for s, _, _ in items)
    assert pc1_first >= start - 1e-6 and pc2_first >= start + PC2_CLOCK_OFFSET_S - 1e-6
    for items in bags["pc2"][0].values():
        for stamp, record, _ in items:
            assert 0.02 <= record - stamp <= 0.04 + 1e-6  # USB latency, on pc2's own clock


def test_robot_state_rates_and_fields(bags):
    topics, _ = bags["pc1"]
    for topic in ("/joint_states", "/tf"):
        stamps = np.array([s for s, _, _ in topics[topic]])
        assert (len(stamps) - 1) / (stamps[-1] - stamps[0]) >= 100
        assert (np.diff(stamps) > 0).all()
    js = topics["/joint_states"][0][2]
    assert list(js.name) == [f"panda_joint{i}" for i in range(1, 8)] + ["panda_finger_joint1", "panda_finger_joint2"]
    fingers = np.array([m.position[7:] for _, _, m in topics["/joint_states"]])
    assert (fingers >= 0).all() and (fingers <= 0.04).all() and np.allclose(fingers[:, 0], fingers[:, 1])
    children = {t.child_frame_id for t in topics["/tf"][0][2].transforms}
    assert {"panda_link1", "panda_link7", "panda_leftfinger", "panda_rightfinger"} <= children
    (static,) = topics["/tf_static"]
    tcp = [t for t in static[2].transforms if t.child_frame_id == "panda_hand_tcp"][0]
    assert tcp.header.frame_id == "panda_hand" and tcp.transform.translation.z == pytest.approx(0.1034)


def test_tf_and_joint_states_match_the_true_grasps(bags, gt):
    topics, _ = bags["pc1"]
    static = topics["/tf_static"][0][2]
    for k, action in enumerate(gt["actions"]):
        for t, width in ((gt["grasp_start_times"][k], action[9]), (gt["grasp_end_times"][k], action[10])):
            # the last sample before the fingers start to move / before they open again
            T = tf_pose(last_before(topics["/tf"], t)[2], static, "panda_hand_tcp")
            assert np.allclose(T[:3, 3], action[:3], atol=1e-5)
            assert np.allclose(T[:3, 0], action[3:6], atol=1e-5) and np.allclose(T[:3, 1], action[6:9], atol=1e-5)
            js = last_before(topics["/joint_states"], t)[2]
            assert js.position[7] + js.position[8] == pytest.approx(width, abs=1e-6)
        assert action[9] > action[10] and action[9] <= 0.08


def test_robot_is_still_at_state_times(bags, gt):
    topics, _ = bags["pc1"]
    stamps = np.array([s for s, _, _ in topics["/joint_states"]])
    q = np.array([m.position for _, _, m in topics["/joint_states"]])
    for t in gt["state_times"]:
        near = np.abs(stamps - t) <= 0.5
        assert np.ptp(q[near], axis=0).max() < 1e-9, "still for >= 1 s around each state time"


def test_volume_conserved(gt):
    volume = gt["volume"]
    assert volume[0] == pytest.approx(130e-6, rel=0.05)
    assert np.abs(volume / volume[0] - 1).max() < 0.03
    assert gt["surface_points"].shape == (4, 20000, 3) and gt["surface_points"].dtype == np.float32
    z = gt["surface_points"][..., 2]
    assert z.min() == pytest.approx(0.003, abs=1e-3), "bottom included, on the platform top"


def test_no_dough_inside_the_closed_fingers(gt):
    for k, action in enumerate(gt["actions"]):
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 3] = action[3:6], action[6:9], action[:3]
        T[:3, 2] = np.cross(action[3:6], action[6:9])
        q = (gt[f"mesh_vertices_{k + 1}"] - T[:3, 3]) @ T[:3, :3]
        assert not finger_region(q, action[10], action[10], clearance=-0.0006).any()  # surface within 0.6 mm


def test_far_dough_unchanged(gt):
    """Surface samples 3+ cm from a grasp's swept fingers lie on the previous surface."""
    for k, action in enumerate(gt["actions"]):
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 3] = action[3:6], action[6:9], action[:3]
        T[:3, 2] = np.cross(action[3:6], action[6:9])
        after = gt["surface_points"][k + 1]
        q = (after - T[:3, 3]) @ T[:3, :3]
        near = finger_region(q, action[9], action[10], clearance=0.03, up=1.0)
        distance, _ = cKDTree(gt["surface_points"][k]).query(after[~near])
        assert np.percentile(distance, 99) < 0.0015


def test_same_seed_gives_identical_bags(sim, tmp_path):
    out, _ = sim
    again = tmp_path / "again"
    simulate(again, workers=2, **ARGS)  # the worker count must not matter either

    def digests(root):
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*.bag"))}

    first = digests(out)
    assert len(first) == 4 and first == digests(again)


def test_calibration_yaml_has_the_injected_errors(sim, gt):
    out, _ = sim
    session = np.load(out / "ground_truth" / "s00_calibration.npz")
    assert (session["extrinsics_published"] == gt["extrinsics_published"]).all()
    errors = {}
    for i, cam in enumerate(CAMERAS):
        doc = yaml.safe_load((out / "calibration" / "s00" / f"{cam}.yaml").read_text())
        p, tr = doc["parameters"], doc["transformation"]
        assert p["eye_on_hand"] == (cam not in STATIC_CAMERAS)
        assert p["robot_base_frame"] == "panda_link0" and p["robot_effector_frame"] == "panda_hand"
        assert p["tracking_base_frame"] == f"{cam}_color_optical_frame"
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([tr["qx"], tr["qy"], tr["qz"], tr["qw"]]).as_matrix()
        T[:3, 3] = [tr["x"], tr["y"], tr["z"]]
        assert np.allclose(T, gt["extrinsics_published"][i], atol=1e-9)
        true = gt["extrinsics_true"][i]
        angle = np.degrees(Rotation.from_matrix(T[:3, :3] @ true[:3, :3].T).magnitude())
        errors[cam] = np.linalg.norm(T[:3, 3] - true[:3, 3]) * 1000
        assert 0.5 - 1e-6 <= angle <= 1.0 + 1e-6
    bad = str(session["bad_camera"])
    assert bad in STATIC_CAMERAS and 14 <= errors.pop(bad) <= 16
    assert all(5 <= e <= 8 for e in errors.values()), errors


def _deproject(colour_msg, depth_msg, info, mask_fn):
    rgb = np.frombuffer(colour_msg.data, np.uint8).reshape(colour_msg.height, colour_msg.width, 3)
    depth = np.frombuffer(depth_msg.data, "<u2").reshape(depth_msg.height, depth_msg.width) * 0.001
    v, u = np.nonzero(mask_fn(rgb) & (depth > 0))
    z = depth[v, u]
    K = info.K.reshape(3, 3)
    return np.column_stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])


def _green(rgb):
    return cv2.inRange(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV), DOUGH_HSV["lower"], DOUGH_HSV["upper"]) > 0


@pytest.mark.parametrize("cam", ["cam1", "cam5"])
def test_hover_frames_deproject_onto_the_true_dough(bags, gt, cam):
    """Pixel convention, intrinsics, optical frame, extrinsics and tf all agree."""
    topics, _ = bags[CAMERA_BAG[cam]]
    offset = PC2_CLOCK_OFFSET_S if CAMERA_BAG[cam] == "pc2" else 0.0
    t_true = gt["state_times"][1]
    names = camera_topics(cam)
    stamp, _, colour = at(topics[names["color"]], t_true + offset)
    depth, info = at(topics[names["depth"]], stamp)[2], at(topics[names["color_info"]], stamp)[2]
    points = _deproject(colour, depth, info, _green)
    assert len(points) > 30
    T = gt["extrinsics_true"][CAMERAS.index(cam)]
    if cam not in STATIC_CAMERAS:
        pc1 = bags["pc1"][0]
        T = tf_pose(at(pc1["/tf"], stamp - offset)[2], pc1["/tf_static"][0][2], "panda_hand") @ T
    world = points @ T[:3, :3].T + T[:3, 3]
    distance, _ = cKDTree(gt["surface_points"][1]).query(world)
    assert np.median(distance) < 0.002


def test_block_take(sim):
    out, _ = sim
    session = np.load(out / "ground_truth" / "s00_calibration.npz")
    topics, _ = read_bag(out / "calibration" / "s00" / "block" / "pc1.bag")
    assert set(topics) == set(bag_topics("pc1"))
    import trimesh

    mesh = trimesh.load(out / "calibration" / "s00" / "block.ply")
    assert mesh.is_watertight and mesh.volume == pytest.approx(26e-6, rel=1e-3)
    names = camera_topics("cam1")
    _, _, colour = topics[names["color"]][len(topics[names["color"]]) // 2]
    stamp = colour.header.stamp.sec + colour.header.stamp.nanosec * 1e-9
    depth, info = at(topics[names["depth"]], stamp)[2], at(topics[names["color_info"]], stamp)[2]
    orange = lambda rgb: cv2.inRange(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV), (5, 120, 60), (25, 255, 255)) > 0
    points = _deproject(colour, depth, info, orange)
    T = session["extrinsics_true"][0]
    world = points @ T[:3, :3].T + T[:3, 3]
    block = trimesh.Trimesh(mesh.vertices, mesh.faces).apply_transform(session["block_pose_true"])
    distance, _ = cKDTree(block.sample(5000, seed=0)).query(world)
    assert len(points) > 20 and np.median(distance) < 0.002
