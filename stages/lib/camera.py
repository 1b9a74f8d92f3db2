"""Camera data as arrays: decoding image / point-cloud messages, intrinsics, deprojection.

Decoders take a deserialized rosbags message and a `where` string for errors (episode,
file, topic). Colour comes out as (H, W, 3) uint8 RGB; depth as (H, W) float32 metres
with 0 meaning "no reading", the convention every later stage relies on.
"""

from __future__ import annotations

import cv2
import numpy as np

from doughbuild.stage import StageError

COLOR_ENCODINGS = ("rgb8", "bgr8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
# compressed_depth_image_transport prefixes the PNG with a ConfigHeader:
# int32 format + float32 depthQuantA + float32 depthQuantB.
COMPRESSED_DEPTH_HEADER = 12
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def _is_compressed(msg) -> bool:
    return hasattr(msg, "format")   # sensor_msgs/CompressedImage; Image has `encoding`


def _raw_pixels(msg, where: str, dtype: str, channels: int) -> np.ndarray:
    """An Image's data as (H, W[, C]) honouring `step` padding and endianness."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize * channels
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * item or data.size < h * step:
        raise StageError(f"{where}: {msg.encoding} image {w}x{h} needs step >= {w * item} and "
                         f"{h * step} bytes, got step {step} and {data.size} bytes")
    rows = data[:h * step].reshape(h, step)[:, :w * item]
    order = ">" if msg.is_bigendian else "<"
    px = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order) if item > 1 else dtype)
    px = px.reshape((h, w, channels) if channels > 1 else (h, w))
    return px.astype(np.dtype(dtype).newbyteorder("="), copy=False)


def _imdecode(data, where: str, flags: int) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(np.asarray(data, dtype=np.uint8), dtype=np.uint8), flags)
    if img is None:
        raise StageError(f"{where}: compressed image data does not decode (corrupt JPEG/PNG?)")
    return img


def decode_color(msg, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from sensor_msgs/Image (rgb8, bgr8) or CompressedImage (JPEG/PNG)."""
    if _is_compressed(msg):
        # image_transport writes "<orig>; <codec> compressed <packed>"; plain "jpeg"/"png"/"jpg"
        # from other drivers. OpenCV decodes to BGR unless the packed order was RGB.
        packed = msg.format.rsplit("compressed", 1)[-1].strip().lower() if "compressed" in msg.format else ""
        if "compresseddepth" in msg.format.lower():
            raise StageError(f"{where}: expected a colour image, got compressedDepth ({msg.format!r})")
        img = _imdecode(msg.data, where, cv2.IMREAD_COLOR)
        return img if packed.startswith("rgb") else img[..., ::-1].copy()
    if msg.encoding == "rgb8":
        return _raw_pixels(msg, where, "u1", 3).copy()
    if msg.encoding == "bgr8":
        return _raw_pixels(msg, where, "u1", 3)[..., ::-1].copy()
    raise StageError(f"{where}: colour encoding {msg.encoding!r} is not supported; expected one of {COLOR_ENCODINGS}")


def decode_depth(msg, scale: float, where: str) -> np.ndarray:
    """(H, W) float32 metres, 0 = no reading. Integer depth is multiplied by `scale` (m/unit);
    32FC1 is already metres."""
    if _is_compressed(msg):
        return _decode_compressed_depth(msg, scale, where)
    if msg.encoding in ("16UC1", "mono16"):
        # scaled in float64 so that e.g. 700 mm becomes exactly float32(0.7)
        return (_raw_pixels(msg, where, "u2", 1) * float(scale)).astype(np.float32)
    if msg.encoding == "32FC1":
        depth = _raw_pixels(msg, where, "f4", 1).copy()
        depth[~np.isfinite(depth)] = 0.0
        return depth
    raise StageError(f"{where}: depth encoding {msg.encoding!r} is not supported; expected one of {DEPTH_ENCODINGS}")


def _decode_compressed_depth(msg, scale: float, where: str) -> np.ndarray:
    fmt = msg.format.replace(" ", "")
    if "compressedDepth" not in fmt or fmt.endswith("rvl"):
        raise StageError(f"{where}: depth CompressedImage format {msg.format!r} is not supported; "
                         "expected '16UC1; compressedDepth png' or '32FC1; compressedDepth png'")
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size <= COMPRESSED_DEPTH_HEADER:
        raise StageError(f"{where}: compressedDepth message has only {data.size} bytes")
    quant_a, quant_b = np.frombuffer(data[4:COMPRESSED_DEPTH_HEADER].tobytes(), "<f4")
    png = _imdecode(data[COMPRESSED_DEPTH_HEADER:], where, cv2.IMREAD_UNCHANGED)
    if fmt.startswith("32FC1"):
        # stored as quantised inverse depth: v = A / d + B, 0 where invalid
        v = png.astype(np.float32)
        with np.errstate(divide="ignore"):
            depth = np.where(v > quant_b, quant_a / (v - quant_b), 0.0).astype(np.float32)
        return depth
    return (png * float(scale)).astype(np.float32)


def intrinsics(msg, where: str) -> tuple[np.ndarray, tuple[int, int]]:
    """(K (3, 3) float64, (height, width)) from CameraInfo with ROS1 (K) or ROS2 (k) field names."""
    k = getattr(msg, "K", None)
    if k is None:
        k = getattr(msg, "k", None)
    if k is None or np.size(k) != 9:
        raise StageError(f"{where}: CameraInfo has no 9-element K/k matrix")
    K = np.asarray(k, dtype=np.float64).reshape(3, 3)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise StageError(f"{where}: CameraInfo K has no focal length (fx={K[0, 0]}, fy={K[1, 1]}): uncalibrated camera?")
    return K, (int(msg.height), int(msg.width))


def decode_pointcloud(msg, where: str) -> tuple[np.ndarray, np.ndarray | None]:
    """(points (N, 3) float32, colors (N, 3) uint8 or None) from PointCloud2 with x, y, z and
    optionally packed rgb/rgba. Points with a non-finite coordinate are dropped."""
    fields = {f.name: f for f in msg.fields}
    if not {"x", "y", "z"} <= set(fields):
        raise StageError(f"{where}: PointCloud2 needs fields x, y, z; it has {sorted(fields)}")
    color_field = next((n for n in ("rgb", "rgba") if n in fields), None)
    names = ["x", "y", "z"] + ([color_field] if color_field else [])
    order = ">" if msg.is_bigendian else "<"
    try:
        formats = [order + POINTFIELD_DTYPES[fields[n].datatype] for n in names]
    except KeyError as e:
        raise StageError(f"{where}: PointCloud2 field datatype {e} is not a known PointField type") from None
    if color_field:
        formats[3] = order + "u4"   # packed 0x00RRGGBB, stored as float32 or uint32 bits
    dtype = np.dtype({"names": names, "formats": formats,
                      "offsets": [fields[n].offset for n in names], "itemsize": int(msg.point_step)})
    h, w, row = int(msg.height), int(msg.width), int(msg.row_step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if row < w * msg.point_step or data.size < h * row:
        raise StageError(f"{where}: PointCloud2 {w}x{h} with point_step {msg.point_step} needs "
                         f"{h * row} bytes, got {data.size}")
    rows = np.ascontiguousarray(data[:h * row].reshape(h, row)[:, :w * msg.point_step])
    pts = rows.view(dtype).reshape(-1)
    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float32)
    ok = np.isfinite(xyz).all(axis=1)
    colors = None
    if color_field:
        packed = pts[color_field][ok].astype(np.uint32)
        colors = np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)
    return xyz[ok], colors


def deproject(depth_m: np.ndarray, K: np.ndarray, color: np.ndarray | None = None):
    """Pinhole back-projection of the pixels with depth > 0, row-major like Open3D's
    `PointCloud.create_from_depth_image` / `create_from_rgbd_image`.

    Returns points (N, 3) float32 in the camera optical frame (x right, y down, z forward),
    and with `color`, also colors (N, 3) uint8 of the same pixels.
    """
    depth = np.asarray(depth_m, dtype=np.float32)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pts = np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=1).astype(np.float32)
    if color is None:
        return pts
    return pts, np.asarray(color)[v, u]
