"""ROS1 bag writing with rosbags, using the Noetic message definitions.

``tf2_msgs/TFMessage`` is not in rosbags' Noetic store, so it is registered from
its one-line definition (md5 94810edda583a504dfda3829e70d7eec, as in ROS).
Chunks are lz4-compressed: on these noisy images it saves ~10-25 % for little
time (see benchmarks/rig.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from .geometry import quat_xyzw

TYPESTORE = get_typestore(Stores.ROS1_NOETIC)
TYPESTORE.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
T = TYPESTORE.types
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
JOINT_STATE = "sensor_msgs/msg/JointState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"


def _header(seq: int, stamp_ns: int, frame_id: str):
    return T["std_msgs/msg/Header"](
        seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9), frame_id=frame_id
    )


def image(seq: int, stamp_ns: int, frame_id: str, pixels: np.ndarray):
    """rgb8 for (H, W, 3) uint8, 16UC1 (little endian) for (H, W) uint16."""
    h, w = pixels.shape[:2]
    encoding = "rgb8" if pixels.ndim == 3 else "16UC1"
    data = np.ascontiguousarray(pixels).astype(pixels.dtype.newbyteorder("<"), copy=False).view(np.uint8).ravel()
    return T[IMAGE](header=_header(seq, stamp_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
                    step=data.size // h, data=data)


def camera_info(seq: int, stamp_ns: int, frame_id: str, width: int, height: int, K: np.ndarray):
    P = np.hstack([K, np.zeros((3, 1))])
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return T[CAMERA_INFO](header=_header(seq, stamp_ns, frame_id), height=height, width=width, distortion_model="plumb_bob",
                          D=np.zeros(5), K=K.ravel().astype(float), R=np.eye(3).ravel(), P=P.ravel(), binning_x=0,
                          binning_y=0, roi=roi)


def joint_state(seq: int, stamp_ns: int, names: list[str], position, velocity):
    return T[JOINT_STATE](header=_header(seq, stamp_ns, ""), name=names, position=np.asarray(position, float),
                          velocity=np.asarray(velocity, float), effort=np.zeros(len(names)))


def tf_message(seq: int, stamp_ns: int, frames: list[tuple[str, str]], transforms: np.ndarray, quats: np.ndarray | None = None):
    """``frames``: (parent, child) pairs; ``transforms`` (K, 4, 4) parent <- child;
    ``quats`` (K, 4) their rotations (pass them when they are computed in bulk)."""
    quats = quat_xyzw(transforms[:, :3, :3]) if quats is None else quats
    out = []
    for (parent, child), M, q in zip(frames, transforms, quats):
        x, y, z = (float(v) for v in M[:3, 3])
        qx, qy, qz, qw = (float(v) for v in q)
        out.append(T["geometry_msgs/msg/TransformStamped"](
            header=_header(seq, stamp_ns, parent), child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                                                       rotation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))))
    return T[TF_MESSAGE](transforms=out)


class BagWriter:
    """One bag file; ``write`` takes messages in record-time order."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            path.unlink()  # rosbags refuses to overwrite
        self.path = path
        self._writer = Writer(path)
        self._writer.set_compression(Writer.CompressionFormat.LZ4)
        self._connections: dict[str, object] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> "BagWriter":
        self._writer.open()
        return self

    def __exit__(self, *exc) -> None:
        self._writer.close()

    def write(self, topic: str, msg, record_ns: int, latching: bool = False) -> None:
        if topic not in self._connections:
            self._connections[topic] = self._writer.add_connection(
                topic, msg.__msgtype__, typestore=TYPESTORE, latching=1 if latching else None
            )
        self._writer.write(self._connections[topic], record_ns, TYPESTORE.serialize_ros1(msg, msg.__msgtype__))
        self.counts[topic] = self.counts.get(topic, 0) + 1
