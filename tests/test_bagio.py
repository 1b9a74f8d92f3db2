"""Bag reading: the real bags in ../shared/real/bags, and small bags written here for the
cases the real ones do not cover (encodings, ROS2, damage, clock offsets), with the message
builders and `write_bag` of tests.support.bags."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Reader as Reader1
from rosbags.rosbag1 import Writer as Writer1

from stages.lib.bagio import (ROS1_STORE, Recording, TfBuffer, bag_summary, ros1_joint_samples,
                          ros1_tf_samples)
from stages.lib.camera import decode_color, decode_depth, decode_pointcloud, intrinsics
from doughbuild.stage import StageError
from tests.support.bags import BAGS, EMPTY, FIDUCIALS, REALSENSE, TURTLES, TURTLES_BZ2, Msgs, write_bag


def recording(paths, offsets=None, context="episode 'e1'") -> Recording:
    offsets = offsets or {}
    return Recording([str(p) for p in paths], lambda p: offsets.get(Path(p).name, 0.0), context)


# --- real bags ----------------------------------------------------------------------------

def test_summary_of_every_real_bag():
    by_name = {p.name: bag_summary(p) for p in sorted(BAGS.glob("*.bag"))}
    assert len(by_name) == 5
    turtles = by_name[TURTLES.name]
    topics = {t["topic"]: t for t in turtles["topics"]}
    assert turtles["messages"] == 8647 and turtles["compression"] == ["none"]
    assert topics["/tf"] == {"topic": "/tf", "types": ["tf/msg/tfMessage"], "messages": 2688, "connections": 2}
    assert topics["/tf_static"]["types"] == ["tf2_msgs/msg/TFMessage"]
    assert turtles["duration"] == pytest.approx(21.7, abs=0.01)
    assert by_name[TURTLES_BZ2.name]["compression"] == ["bz2"]
    assert by_name[TURTLES_BZ2.name]["messages"] == 8647
    assert by_name[REALSENSE.name]["compression"] == ["lz4"]
    assert by_name[FIDUCIALS.name]["messages"] == 16
    empty = by_name[EMPTY.name]
    assert empty["messages"] == 0 and empty["topics"] == [] and empty["start"] is None


def test_realsense_d435_depth_and_colour_decode_with_intrinsics_and_units():
    depth_topic = "/device_0/sensor_0/Depth_0/image/data"
    with recording([REALSENSE]) as rec:
        units = rec.first("/device_0/sensor_0/option/Depth Units/value").msg.data
        depth_msgs = list(rec.read(depth_topic))
        color_msg = rec.first("/device_0/sensor_1/Color_0/image/data").msg
        depth_info = rec.first("/device_0/sensor_0/Depth_0/info/camera_info").msg
        color_info = rec.first("/device_0/sensor_1/Color_0/info/camera_info").msg
    assert units == pytest.approx(0.001)
    assert len(depth_msgs) == 2 and depth_msgs[0].msg.encoding == "mono16"
    depth = decode_depth(depth_msgs[0].msg, units, "test")
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    # an office wall about 1.47 m away
    assert np.median(depth[depth > 0]) == pytest.approx(1.47, abs=0.05)
    raw = np.frombuffer(bytes(depth_msgs[0].msg.data), "<u2").reshape(480, 640)
    np.testing.assert_array_equal(depth, (raw * float(units)).astype(np.float32))

    color = decode_color(color_msg, "test")
    assert color.shape == (480, 640, 3) and color.dtype == np.uint8
    np.testing.assert_array_equal(color, np.asarray(color_msg.data).reshape(480, 640, 3))

    assert depth_info.header.frame_id == "" and color_info.header.frame_id == ""
    K, size = intrinsics(depth_info, "test")   # ROS1 names: K, D
    assert size == (480, 640)
    np.testing.assert_allclose([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], [390.43, 390.43, 331.39, 242.19], atol=0.01)
    Kc, _ = intrinsics(color_info, "test")
    np.testing.assert_allclose([Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]], [613.20, 613.42, 319.94, 239.18], atol=0.01)
    # depth is not aligned to colour: different intrinsics, so ingest's alignment check relies on camera_info
    assert not np.allclose(K, Kc)


def _turtle_tf(path) -> tuple[TfBuffer, list]:
    with recording([path]) as rec:
        tf = TfBuffer("test")
        tf.read(rec, "/tf", static=False)
        tf.read(rec, "tf_static", static=True)   # relative name finds /tf_static
        poses = [(m.time, m.msg.x, m.msg.y, m.msg.theta) for m in rec.read("/turtle1/pose")]
    return tf, poses


def test_tf_from_both_message_types_and_two_connections():
    tf, poses = _turtle_tf(TURTLES)
    assert tf.frames() == ["carrot", "turtle1", "turtle2", "world"]
    # turtle_tf_broadcaster publishes world->turtle1 from each /turtle1/pose (2D pose, yaw theta)
    times = np.array([p[0] for p in poses[100:1300:50]])
    T = tf.lookup("world", "turtle1", times)
    pose_xyt = np.array([p[1:] for p in poses[100:1300:50]])
    np.testing.assert_allclose(T[:, 0, 3], pose_xyt[:, 0], atol=0.02)
    np.testing.assert_allclose(T[:, 1, 3], pose_xyt[:, 1], atol=0.02)
    yaw = np.arctan2(T[:, 1, 0], T[:, 0, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - pose_xyt[:, 2]))), 0, atol=0.05)
    # static chain: the carrot is 1 m ahead of turtle1, composed through tf2_msgs/TFMessage
    carrot = tf.lookup("world", "carrot", times)
    np.testing.assert_allclose(carrot[:, :3, 3], (T @ np.array([1.0, 0, 0, 1]))[:, :3], atol=1e-9)
    # inverse direction and a lookup between siblings
    np.testing.assert_allclose(tf.lookup("turtle1", "world", times) @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-9)
    assert tf.lookup("turtle2", "turtle1", times[0]).shape == (4, 4)


def test_bz2_bag_reads_the_same_tf():
    tf_a, poses_a = _turtle_tf(TURTLES)
    tf_b, poses_b = _turtle_tf(TURTLES_BZ2)
    assert poses_a == poses_b
    times = np.linspace(poses_a[0][0] + 1, poses_a[-1][0] - 1, 20)
    np.testing.assert_array_equal(tf_a.lookup("world", "turtle2", times), tf_b.lookup("world", "turtle2", times))


def test_tf_refuses_to_extrapolate_and_names_missing_frames():
    tf, poses = _turtle_tf(TURTLES)
    with pytest.raises(StageError, match=r"no tf world -> turtle1 at t=.*has it only for"):
        tf.lookup("world", "turtle1", poses[-1][0] + 5.0)
    with pytest.raises(StageError, match=r"tf has no frame 'panda_hand'.*turtle1"):
        tf.lookup("world", "panda_hand", poses[0][0])


def _expected_tf(msgs_and_times):
    rows = {}
    for msg, t in msgs_and_times:
        for tr in msg.transforms:
            st = tr.header.stamp
            stamp = st.sec + st.nanosec * 1e-9 if st.sec or st.nanosec else t
            p, q = tr.transform.translation, tr.transform.rotation
            rows.setdefault((tr.header.frame_id, tr.child_frame_id), []).append((stamp, p.x, p.y, p.z, q.x, q.y, q.z, q.w))
    return {k: np.array(sorted(v)) for k, v in rows.items()}


def _as_dict(samples):
    out = {}
    for parent, child, stamps, poses in samples:
        out.setdefault((parent, child), []).append(np.column_stack([stamps, poses]))
    return {k: np.array(sorted(map(tuple, np.concatenate(v)))) for k, v in out.items()}


def test_fast_robot_state_parsers_match_rosbags():
    with recording([TURTLES]) as rec:
        for topic in ("/tf", "/tf_static"):
            for _, bag, conn, record, raws in rec.batches([topic]):
                expect = _expected_tf((bag.deserialize(r, conn), t) for r, t in zip(raws, record))
                got = _as_dict(ros1_tf_samples(raws, record, 0.0))
                assert got.keys() == expect.keys()
                for k in expect:
                    np.testing.assert_array_equal(got[k], expect[k])
    m = Msgs()
    # two layouts (another joint set; a zero stamp, which falls back to the record time)
    msgs = [m.joint_state(12.5 + i, ["a", "bb", ""], [0.1 * i, -2.0, 3e-9]) for i in range(3)]
    msgs += [m.joint_state(0.0, ["f1", "f2"], [0.04, 0.03])]
    raws = [ROS1_STORE.serialize_ros1(x, "sensor_msgs/msg/JointState") for x in msgs]
    got = {names: (stamps, pos) for names, stamps, pos in ros1_joint_samples(raws, np.array([1.0, 2.0, 3.0, 99.0]), 0.5)}
    np.testing.assert_allclose(got["a", "bb", ""][0], [13.0, 14.0, 15.0])
    np.testing.assert_array_equal(got["a", "bb", ""][1], [[0.0, -2.0, 3e-9], [0.1, -2.0, 3e-9], [0.2, -2.0, 3e-9]])
    np.testing.assert_array_equal(got["f1", "f2"][0], [99.0])
    with pytest.raises(ValueError, match="runs past the end"):
        ros1_joint_samples([raws[0][:30]], np.zeros(1), 0.0)      # cut inside the second name


def test_robot_state_topic_of_the_wrong_type_or_damaged(tmp_path):
    m = Msgs()
    path = write_bag(tmp_path / "w.bag", [("/tf", 1.0, m.joint_state(1.0, ["a"], [1.0]))])
    with recording([path]) as rec:
        with pytest.raises(StageError, match=r"w.bag: topic /tf has type sensor_msgs/msg/JointState; expected "
                                             r"tf/msg/tfMessage or tf2_msgs/msg/TFMessage"):
            TfBuffer("t").read(rec, "/tf", static=False)
    good = ROS1_STORE.serialize_ros1(m.tf([m.transform(1.0, "a", "b", np.eye(4))]), "tf2_msgs/msg/TFMessage")
    with Writer1(tmp_path / "cut.bag") as w:
        conn = w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=ROS1_STORE)
        w.write(conn, 10**9, bytes(good)[:-10])
    with recording([tmp_path / "cut.bag"]) as rec:
        with pytest.raises(StageError, match=r"cut.bag: topic /tf: cannot decode a tf2_msgs/msg/TFMessage message"):
            TfBuffer("t").read(rec, "/tf", static=False)


def test_compressed_jpeg_from_fiducials_bag():
    with recording([FIDUCIALS]) as rec:
        m = rec.first("raspicam_node/image/compressed")    # relative name
        info = rec.first("/raspicam_node/camera_info").msg
    assert m.msg.format == "jpg"
    color = decode_color(m.msg, "test")
    assert color.shape == (960, 1280, 3) and color.dtype == np.uint8
    bgr = cv2.imdecode(np.asarray(m.msg.data), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(color, bgr[..., ::-1])
    K, size = intrinsics(info, "test")
    assert size == (960, 1280) and K[0, 0] == pytest.approx(1014.3, abs=0.1)


def test_empty_bag_gives_a_clear_error():
    with recording([EMPTY]) as rec:
        with pytest.raises(StageError, match=r"episode 'e1': topic '/joint_states' not found: the bags "
                                             r"\['rosbagjs_no-messages.bag'\] hold no messages at all"):
            rec.find("/joint_states")
        with pytest.raises(StageError, match="hold no messages"):
            rec.time_range()


def test_missing_topic_lists_what_the_bags_have():
    with recording([FIDUCIALS]) as rec:
        with pytest.raises(StageError) as e:
            rec.find("/raspicam_node/camera_infos")
    msg = str(e.value)
    assert "fiducials_aruco_images.bag" in msg and "did you mean '/raspicam_node/camera_info'" in msg
    assert "/raspicam_node/image/compressed [sensor_msgs/msg/CompressedImage]" in msg


# --- damaged bags -------------------------------------------------------------------------

def test_truncated_bag_names_the_byte_offset(tmp_path):
    data = TURTLES.read_bytes()
    bad = tmp_path / "cut.bag"
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(StageError, match=rf"episode 'e1': bag .*cut.bag: the bag is truncated: it is "
                                         rf"{len(data) // 2} bytes but its index should start at byte \d+"):
        recording([bad]).__enter__()


def test_unindexed_and_garbage_bags(tmp_path):
    data = bytearray(TURTLES.read_bytes())
    pos = data.index(b"index_pos=") + len(b"index_pos=")
    data[pos:pos + 8] = bytes(8)
    (tmp_path / "noindex.bag").write_bytes(bytes(data))
    with pytest.raises(StageError, match="has no index.*rosbag reindex noindex.bag"):
        recording([tmp_path / "noindex.bag"]).__enter__()
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all\n" * 10)
    with pytest.raises(StageError, match="junk.bag: not a readable ROS1 bag"):
        recording([tmp_path / "junk.bag"]).__enter__()
    (tmp_path / "zero.bag").write_bytes(b"")
    with pytest.raises(StageError, match="zero.bag: the file is empty"):
        recording([tmp_path / "zero.bag"]).__enter__()
    with pytest.raises(StageError, match="missing.bag: file does not exist"):
        recording([tmp_path / "missing.bag"]).__enter__()


def test_corrupt_chunk_data_is_a_stage_error(tmp_path):
    m = Msgs()
    for comp in ("lz4", "bz2"):
        bag = write_bag(tmp_path / f"{comp}.bag", [("/js", i * 0.01, m.joint_state(i * 0.01, ["a"], [i])) for i in range(200)],
                        compression=comp)
        reader = Reader1(bag)
        reader.open()
        (chunk,) = reader.chunks.values()
        reader.close()
        data = bytearray(bag.read_bytes())
        middle = chunk.datapos + chunk.datasize // 2
        data[middle:middle + 64] = bytes(64)          # zero a stretch inside the compressed chunk
        bag.write_bytes(bytes(data))
        with pytest.raises(StageError, match=rf"episode 'e1': bag .*{comp}.bag: corrupt data while reading \['/js'\]"):
            with recording([bag]) as rec:
                list(rec.read("/js"))


def test_old_message_definitions_fall_back_to_noetic_types(tmp_path):
    m = Msgs()
    path = tmp_path / "old.bag"
    with Writer1(path) as w:
        # a definition AnyReader cannot parse, as in some very old bags; the payload is a normal JointState
        conn = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", msgdef="%% not a msg definition %%",
                                md5sum="3066dcd76a6cfaef579bd0f34173e9fd")
        w.write(conn, 10**9, ROS1_STORE.serialize_ros1(m.joint_state(1.0, ["j"], [0.5]), "sensor_msgs/msg/JointState"))
    with recording([path]) as rec:
        msg = rec.first("/joint_states")
        assert rec.bags[0].fallback is not None
    assert list(msg.msg.name) == ["j"] and msg.stamp == 1.0
    assert bag_summary(path)["typestore_fallback"]


# --- synthetic bags: topics, connections, clocks, ROS2 ------------------------------------

def test_relative_names_several_connections_and_compression(tmp_path):
    m = Msgs()
    for comp in (None, "bz2", "lz4"):
        path = tmp_path / f"rel-{comp}.bag"
        entries = [("cam1/color/image_raw", 1.0 + i / 10, m.image(1.0 + i / 10, np.full((2, 3, 3), i, np.uint8), "rgb8"))
                   for i in range(5)]
        entries += [("/cam1/color/image_raw", 1.05 + i / 10, m.image(1.05 + i / 10, np.full((2, 3, 3), 50 + i, np.uint8), "rgb8"))
                    for i in range(5)]
        write_bag(path, entries, compression=comp)
        with recording([path]) as rec:
            (bag, conns), = rec.find("/cam1/color/image_raw")
            assert len(conns) == 2
            got = [(round(x.time, 3), int(decode_color(x.msg, "t")[0, 0, 0])) for x in rec.read("cam1/color/image_raw", 1.1, 1.3)]
        assert got == [(1.1, 1), (1.15, 51), (1.2, 2), (1.25, 52)]
        assert bag_summary(path)["compression"] == [comp or "none"]


def test_clock_offsets_move_record_times_and_stamps(tmp_path):
    m = Msgs()
    a = write_bag(tmp_path / "pc1.bag", [("/x", 10.0, m.joint_state(10.0, ["j"], [1]))])
    b = write_bag(tmp_path / "pc2.bag", [("/x", 10.02, m.joint_state(10.02, ["j"], [2]))])
    with recording([a, b], {"pc2.bag": -0.015}) as rec:
        got = [(x.time, x.stamp, x.msg.position[0]) for x in rec.read("/x")]
        # windows are on the robot clock too
        assert [x.msg.position[0] for x in rec.read("/x", 10.001, 10.01)] == [2]
    np.testing.assert_allclose([g[:2] for g in got], [[10.0, 10.0], [10.005, 10.005]], atol=1e-9)


def test_ros2_bag_with_lowercase_camera_info_tf_and_joint_states(tmp_path):
    m = Msgs(ros2=True)
    K = np.array([[500.0, 0, 4], [0, 501.0, 3], [0, 0, 1]])
    hand = np.eye(4)
    hand[:3, 3] = [0.4, 0.1, 0.3]
    path = write_bag(tmp_path / "ros2bag", [
        ("/cam/color/camera_info", 1.0, m.camera_info(1.0, K, (6, 8))),
        ("/cam/depth", 1.0, m.image(1.0, np.full((6, 8), 700, np.uint16), "16UC1")),
        ("/tf", 1.0, m.tf([m.transform(1.0, "panda_link0", "panda_hand", hand)])),
        ("/joint_states", 1.0, m.joint_state(1.0, ["f1", "f2"], [0.01, 0.02])),
    ], ros2=True)
    with recording([path]) as rec:
        tf = TfBuffer("t")
        tf.read(rec, "/tf", static=False)
        (_, bag, conn, record, raws), = rec.batches(["/joint_states"])
        (names, stamps, pos), = bag.joint_samples(conn, raws, record)
    np.testing.assert_allclose(tf.lookup("panda_link0", "panda_hand", 1.0), hand)
    assert names == ("f1", "f2") and list(stamps) == [1.0] and pos.tolist() == [[0.01, 0.02]]
    assert bag_summary(path)["format"] == "rosbag2"
    # the source glob may name the directory or a file inside it
    for given in (path, next(path.glob("*.db3"))):
        with recording([given]) as rec:
            Kr, size = intrinsics(rec.first("/cam/color/camera_info").msg, "t")
            depth = decode_depth(rec.first("cam/depth").msg, 0.001, "t")
        np.testing.assert_array_equal(Kr, K)
        assert size == (6, 8) and depth[0, 0] == np.float32(0.7)


# --- decoders -----------------------------------------------------------------------------

def test_image_encodings_padding_and_endianness():
    m = Msgs()
    rgb = np.random.default_rng(0).integers(0, 255, (4, 5, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_color(m.image(0, rgb, "rgb8", pad=3), "t"), rgb)
    np.testing.assert_array_equal(decode_color(m.image(0, rgb[..., ::-1], "bgr8"), "t"), rgb)
    mm = np.array([[0, 1000, 65535], [300, 0, 1]], np.uint16)
    for enc in ("16UC1", "mono16"):
        np.testing.assert_allclose(decode_depth(m.image(0, mm, enc, pad=2), 0.001, "t"), mm * 0.001, rtol=1e-6)
    np.testing.assert_allclose(decode_depth(m.image(0, mm, "16UC1", bigendian=True), 0.001, "t"), mm * 0.001, rtol=1e-6)
    metres = np.array([[0.5, np.nan], [np.inf, 1.25]], np.float32)
    np.testing.assert_array_equal(decode_depth(m.image(0, metres, "32FC1"), 0.001, "t"), [[0.5, 0], [0, 1.25]])
    with pytest.raises(StageError, match=r"where: colour encoding 'yuv422' is not supported"):
        decode_color(m.image(0, mm, "yuv422"), "where")
    short = m.image(0, rgb, "rgb8")
    short.data = short.data[:-1]
    with pytest.raises(StageError, match="needs step >= 15 and 60 bytes"):
        decode_color(short, "t")


def test_compressed_colour_and_compressed_depth():
    m = Msgs()
    rgb = np.random.default_rng(1).integers(0, 255, (6, 7, 3), dtype=np.uint8)
    png_bgr = cv2.imencode(".png", rgb[..., ::-1])[1].tobytes()
    np.testing.assert_array_equal(decode_color(m.compressed(0, png_bgr, "rgb8; png compressed bgr8"), "t"), rgb)
    np.testing.assert_array_equal(decode_color(m.compressed(0, png_bgr, "png"), "t"), rgb)
    png_rgb = cv2.imencode(".png", rgb)[1].tobytes()
    np.testing.assert_array_equal(decode_color(m.compressed(0, png_rgb, "rgb8; png compressed rgb8"), "t"), rgb)
    red = np.broadcast_to(np.array([200, 30, 10], np.uint8), (16, 16, 3))   # JPEG is lossy: a flat colour shows the order
    jpeg = cv2.imencode(".jpg", red[..., ::-1].copy())[1].tobytes()
    np.testing.assert_allclose(decode_color(m.compressed(0, jpeg, "bgr8; jpeg compressed bgr8"), "t"), red, atol=3)

    mm = np.array([[0, 450, 1200], [65535, 7, 0]], np.uint16)
    header = np.array([0], "<i4").tobytes() + np.array([0, 0], "<f4").tobytes()
    msg = m.compressed(0, header + cv2.imencode(".png", mm)[1].tobytes(), "16UC1; compressedDepth png")
    np.testing.assert_allclose(decode_depth(msg, 0.001, "t"), mm * 0.001, rtol=1e-6)
    # 32FC1: quantised inverse depth v = A / d + B (compressed_depth_image_transport)
    A, B = 100.0, 10.0
    d = np.array([[0.5, 1.0], [2.0, 0.0]])
    inv = np.where(d > 0, A / np.where(d > 0, d, 1) + B, 0).astype(np.uint16)
    header = np.array([0], "<i4").tobytes() + np.array([A, B], "<f4").tobytes()
    msg = m.compressed(0, header + cv2.imencode(".png", inv)[1].tobytes(), "32FC1; compressedDepth png")
    np.testing.assert_allclose(decode_depth(msg, 0.001, "t"), d, rtol=1e-6)
    with pytest.raises(StageError, match="rvl.*not supported"):
        decode_depth(m.compressed(0, header + b"xx", "16UC1; compressedDepth rvl"), 0.001, "t")
    with pytest.raises(StageError, match="does not decode"):
        decode_color(m.compressed(0, b"\xff\xd8garbage", "jpeg"), "t")


def test_pointcloud_xyz_and_packed_rgb():
    m = Msgs()
    xyz = np.array([[0.1, 0.2, 0.3], [np.nan, 0, 0], [1.0, -1.0, 2.0]], np.float32)
    rgb = np.array([[255, 0, 10], [1, 2, 3], [7, 200, 99]], np.uint8)
    pts, colors = decode_pointcloud(m.pointcloud(0, xyz, rgb), "t")
    np.testing.assert_array_equal(pts, xyz[[0, 2]])
    np.testing.assert_array_equal(colors, rgb[[0, 2]])
