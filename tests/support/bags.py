"""Small bags written by the tests (the cases the real bags do not cover), and the real bags
in ../shared/real/bags.

`Msgs` builds messages with ROS1 Noetic or ROS2 Humble field names; `write_bag` writes them
to a ROS1 .bag file or a ROS2 (sqlite3) directory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from scipy.spatial.transform import Rotation

from stages.lib.bagio import ROS1_STORE, ROS2_STORE

REAL = Path(__file__).resolve().parents[2].parent / "shared" / "real"
BAGS = REAL / "bags"
REALSENSE = BAGS / "librealsense_single_depth_color_640x480.bag"
TURTLES = BAGS / "rosbagjs_example.bag"
TURTLES_BZ2 = BAGS / "rosbagjs_example-bz2.bag"
FIDUCIALS = BAGS / "fiducials_aruco_images.bag"
EMPTY = BAGS / "rosbagjs_no-messages.bag"


# --- message builders (ROS1 Noetic or ROS2 Humble field names) ---------------------------

class Msgs:
    def __init__(self, ros2: bool = False):
        self.ros2 = ros2
        self.store = ROS2_STORE if ros2 else ROS1_STORE
        self.T = self.store.types

    def _fields(self, typ: str) -> list[str]:
        return [f[0] for f in self.store.fielddefs[typ][1]]

    def header(self, stamp: float, frame: str = ""):
        ns = int(round(stamp * 1e9))
        kw = {"stamp": self.T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9), "frame_id": frame}
        if "seq" in self._fields("std_msgs/msg/Header"):
            kw["seq"] = 0
        return self.T["std_msgs/msg/Header"](**kw)

    def image(self, stamp, array: np.ndarray, encoding: str, frame="", bigendian=False, pad=0):
        a = np.ascontiguousarray(array)
        h, w = a.shape[:2]
        if bigendian:
            a = a.astype(a.dtype.newbyteorder(">"))
        rows = a.reshape(h, -1).view(np.uint8)
        data = np.concatenate([rows, np.zeros((h, pad), np.uint8)], axis=1).reshape(-1)
        return self.T["sensor_msgs/msg/Image"](header=self.header(stamp, frame), height=h, width=w, encoding=encoding,
                                               is_bigendian=int(bigendian), step=rows.shape[1] + pad, data=data)

    def compressed(self, stamp, data: bytes, fmt: str):
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(stamp), format=fmt,
                                                         data=np.frombuffer(data, np.uint8))

    def camera_info(self, stamp, K, size, frame=""):
        h, w = size
        names = ("d", "k", "r", "p") if self.ros2 else ("D", "K", "R", "P")
        P = np.zeros((3, 4))
        P[:, :3] = K
        kw = dict(zip(names, (np.zeros(5), np.asarray(K, float).reshape(-1), np.eye(3).reshape(-1), P.reshape(-1))))
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(stamp, frame), height=h, width=w,
                                                    distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi, **kw)

    def joint_state(self, stamp, names, positions):
        return self.T["sensor_msgs/msg/JointState"](header=self.header(stamp), name=list(names),
                                                    position=np.asarray(positions, float),
                                                    velocity=np.zeros(0), effort=np.zeros(0))

    def transform(self, stamp, parent, child, matrix):
        T = self.T
        q = Rotation.from_matrix(matrix[:3, :3]).as_quat()
        x, y, z = matrix[:3, 3]
        tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
                                              rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))
        return T["geometry_msgs/msg/TransformStamped"](header=self.header(stamp, parent), child_frame_id=child, transform=tr)

    def tf(self, transforms):
        return self.T["tf2_msgs/msg/TFMessage"](transforms=list(transforms))

    def pointcloud(self, stamp, xyz: np.ndarray, rgb: np.ndarray):
        T = self.T
        packed = (rgb[:, 0].astype(np.uint32) << 16) | (rgb[:, 1].astype(np.uint32) << 8) | rgb[:, 2]
        rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("pad", "<f4"), ("rgb", "<u4")])
        rec["x"], rec["y"], rec["z"], rec["rgb"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], packed
        fields = [T["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=7, count=1)
                  for n, o in (("x", 0), ("y", 4), ("z", 8), ("rgb", 16))]
        return T["sensor_msgs/msg/PointCloud2"](header=self.header(stamp), height=1, width=len(xyz), fields=fields,
                                                is_bigendian=False, point_step=20, row_step=20 * len(xyz),
                                                data=rec.view(np.uint8), is_dense=False)

    def float32(self, value):
        return self.T["std_msgs/msg/Float32"](data=value)


def write_bag(path: Path, entries, compression: str | None = None, ros2: bool = False) -> Path:
    """entries: (topic, record time s, message). ROS1 .bag file, or a ROS2 (sqlite3) directory."""
    store = ROS2_STORE if ros2 else ROS1_STORE
    writer = Writer2(path, version=9) if ros2 else Writer1(path)
    if compression:
        writer.set_compression(getattr(Writer1.CompressionFormat, compression.upper()))
    conns = {}
    with writer:
        for topic, t, msg in sorted(entries, key=lambda e: e[1]):
            typ = msg.__msgtype__
            if (topic, typ) not in conns:
                conns[topic, typ] = writer.add_connection(topic, typ, typestore=store)
            raw = store.serialize_cdr(msg, typ) if ros2 else store.serialize_ros1(msg, typ)
            writer.write(conns[topic, typ], int(round(t * 1e9)), raw)
    return path
