"""The image pass: for one dough state, each camera's frames nearest the key-frame time.

We read only a short window of the camera topics around the key-frame time (record time
is a little after the header stamp), in one pass per bag, and per camera keep the frame
whose header stamp is nearest (thesis 4.1.1: cameras are not hardware-synchronised, so
each is matched on its own); the state fails if that frame is further than max_skew away. Depth is aligned to
colour (realsense-ros `aligned_depth_to_color`), so the colour camera's intrinsics apply.

Camera poses (base <- camera optical frame): a static camera's pose is its eye-on-base
calibration; a wrist camera's is tf base -> effector at the depth frame's stamp, composed
with its eye-in-hand calibration. The session-level ICP correction is a later stage.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams

from stages.lib.bagio import Message, Recording, TfBuffer, context_of, stamp_of
from stages.lib.calibfile import HandEyeCalibration, find_calibration
from stages.lib.camera import decode_color, decode_depth, decode_pointcloud, intrinsics
from doughbuild.stage import StageError
from stages.lib.recording import CameraSpec, RecordingSpec

# /tf read around the chosen frames: enough samples on both sides to interpolate even when
# tf record times lag their stamps.
TF_READ_MARGIN_S = 0.5


class IngestParams(StageParams):

    recording: RecordingSpec = Field(default_factory=RecordingSpec, description="the recording description")
    max_skew: float = Field(0.05, gt=0, description="largest allowed |frame stamp - key-frame time| (s); "
                                                   "half a frame period at 15 Hz is 0.033")
    stamp_latency: float = Field(0.1, ge=0, description="largest expected delay (s) from a frame's header stamp to "
                                                      "its bag record time; bounds the read window")
    search_window: float = Field(2.0, gt=0, description="half-width (s) of the wider second search made when the read "
                                                      "window has no frame within max_skew, to find the gap")


def window_frames(rec: Recording, topics: list[str], t: float, p: IngestParams) -> dict[str, Message]:
    """Per topic, the message whose header stamp is nearest t among those recorded in the read
    window. One pass per bag reads every topic, so chunks they share are decompressed once."""
    best: dict[str, Message] = {}
    for topic, bag, conn, record, raws in rec.batches(topics, t - p.max_skew, t + p.max_skew + p.stamp_latency):
        for time, raw in zip(record, raws):
            msg = bag.deserialize(raw, conn)
            stamp = stamp_of(msg, time, bag.offset)
            if topic not in best or abs(stamp - t) < abs(best[topic].stamp - t):
                best[topic] = Message(time, stamp, msg, conn.topic, str(bag.path))
    return best


def _scan(rec: Recording, topic: str, t: float, start: float, stop: float) -> Message | None:
    best = None
    for m in rec.read(topic, start, stop):
        if best is None or abs(m.stamp - t) < abs(best.stamp - t):
            best = m
        if m.stamp - t > abs(best.stamp - t):
            break   # stamps only grow from here: later frames are further away
    return best


def _frame(rec: Recording, cam: CameraSpec, topic: str, t: float, p: IngestParams, window: dict) -> Message:
    m = window.get(topic)
    if m is None or abs(m.stamp - t) > p.max_skew:
        # Rare: a long record delay, or no frame near t at all (then this finds the gap).
        wide = _scan(rec, topic, t, t - p.search_window, t + p.search_window + p.stamp_latency)
        if wide is not None and (m is None or abs(wide.stamp - t) < abs(m.stamp - t)):
            m = wide
    if m is None:
        raise StageError(f"{rec.context}: camera {cam.name}: no frame on {topic} within ±{p.search_window} s "
                         f"of the key frame t={t:.3f} (bags {rec.names()})")
    if abs(m.stamp - t) > p.max_skew:
        raise StageError(f"{rec.context}: camera {cam.name}: nearest frame on {topic} in {m.bag} is "
                         f"{m.stamp - t:+.3f} s from the key frame t={t:.3f}; the limit is max_skew={p.max_skew} s")
    return m


def _depth_scale(rec: Recording, cam: CameraSpec) -> float:
    if not isinstance(cam.depth_scale, str):
        return float(cam.depth_scale)
    m = rec.first(cam.depth_scale)
    value = float(getattr(m.msg, "data", float("nan")))
    if not np.isfinite(value) or value <= 0:
        raise StageError(f"{rec.context}: camera {cam.name}: depth scale topic {cam.depth_scale} in {m.bag} "
                         f"holds {value!r}; expected a positive number of metres per unit")
    return value


def _rgbd(rec: Recording, cam: CameraSpec, t: float, p: IngestParams, window: dict) -> tuple[dict, float, float]:
    """Arrays of an image camera, its geometry stamp (the depth frame's) and its signed skew."""
    depth_m = _frame(rec, cam, cam.depth, t, p, window)
    color_m = _frame(rec, cam, cam.color, t, p, window)
    # intrinsics do not change within a recording; a latched single CameraInfo is common too
    info_m = window.get(cam.camera_info) or rec.first(cam.camera_info)
    at = lambda m: f"{rec.context}: camera {cam.name}: bag {m.bag}: topic {m.topic}"  # noqa: E731
    K, (h, w) = intrinsics(info_m.msg, at(info_m))
    depth = decode_depth(depth_m.msg, _depth_scale(rec, cam), at(depth_m))
    color = decode_color(color_m.msg, at(color_m))
    if depth.shape != (h, w):
        raise StageError(f"{at(depth_m)}: depth image is {depth.shape[1]}x{depth.shape[0]} but camera_info "
                         f"{cam.camera_info} says {w}x{h}; ingest needs depth aligned to colour")
    if color.shape[:2] != (h, w):
        raise StageError(f"{at(color_m)}: colour image is {color.shape[1]}x{color.shape[0]} but camera_info "
                         f"{cam.camera_info} says {w}x{h}")
    lo, hi = cam.depth_range
    depth[(depth < lo) | (depth > hi)] = 0.0
    skew = max((depth_m.stamp - t, color_m.stamp - t), key=abs)
    return {"color": color, "depth": depth, "K": K}, depth_m.stamp, skew


def _cloud(rec: Recording, cam: CameraSpec, t: float, p: IngestParams, window: dict) -> tuple[dict, float, float]:
    m = _frame(rec, cam, cam.pointcloud, t, p, window)
    at = f"{rec.context}: camera {cam.name}: bag {m.bag}: topic {m.topic}"
    points, colors = decode_pointcloud(m.msg, at)
    if colors is None:
        raise StageError(f"{at}: PointCloud2 has no rgb/rgba field; the dough is found by colour")
    return {"points": points, "colors": colors}, m.stamp, m.stamp - t


def camera_pose(cam: CameraSpec, calib: HandEyeCalibration, tf: TfBuffer, base: str, stamp: float) -> np.ndarray:
    """base <- camera: the calibration, moved along tf where its parent frame is not the base."""
    expect = cam.kind == "wrist"
    if calib.eye_on_hand != expect:
        raise StageError(f"{tf.context}: camera {cam.name} is {cam.kind} but calibration file {calib.path} says "
                         f"eye_on_hand: {str(calib.eye_on_hand).lower()}")
    if calib.parent_frame == base:
        return calib.matrix.copy()
    return tf.lookup(base, calib.parent_frame, stamp) @ calib.matrix


def capture(bags: list[str], calibration: list[str], t: float | None, params: IngestParams, context: str) -> dict:
    """Every camera's arrays at robot-clock time t (or, with t None, the middle of the recording)."""
    spec = params.recording
    base = spec.robot.base_frame
    calibs = {c.name: find_calibration(calibration, c.calibration, f"{context}: camera {c.name}") for c in spec.cameras}
    out, skews, stamps = {}, {}, {}
    with Recording(bags, spec.clock_offset, context) as rec:
        if t is None:
            lo, hi = rec.time_range()
            t = (lo + hi) / 2
        topics = [x for c in spec.cameras for x in ((c.pointcloud,) if c.pointcloud else (c.depth, c.color, c.camera_info))]
        window = window_frames(rec, topics, t, params)
        for cam in spec.cameras:
            arrays, stamps[cam.name], skews[cam.name] = (_cloud if cam.pointcloud else _rgbd)(rec, cam, t, params, window)
            out.update({f"cams/{cam.name}/{k}": v for k, v in arrays.items()})
        tf = TfBuffer(context)
        if any(calibs[c.name].parent_frame != base for c in spec.cameras):
            # Only moving or re-parented cameras need tf, and only around their frames.
            if rec.has(spec.robot.tf_static):
                tf.read(rec, spec.robot.tf_static, static=True)
            tf.read(rec, spec.robot.tf, static=False,
                    start=min(stamps.values()) - TF_READ_MARGIN_S, stop=max(stamps.values()) + TF_READ_MARGIN_S)
    for cam in spec.cameras:
        out[f"cams/{cam.name}/pose"] = camera_pose(cam, calibs[cam.name], tf, base, stamps[cam.name])
        out[f"cams/{cam.name}/stamp"] = np.array(stamps[cam.name], dtype=np.float64)
        out[f"cams/{cam.name}/skew"] = np.array(skews[cam.name], dtype=np.float64)
    out["attrs"] = {
        "cameras": [c.name for c in spec.cameras],
        "kinds": [c.kind for c in spec.cameras],
        "time": float(t),
        "skew": {k: float(v) for k, v in skews.items()},
        "max_abs_skew": float(max(abs(v) for v in skews.values())) if skews else 0.0,
    }
    return out


def ingest(bags: list[str], calibration: list[str], keyframes: dict, partition: dict, params: IngestParams) -> dict:
    """State level: the frames, intrinsics and poses of every camera at key frame `partition['state']`."""
    context = context_of(partition)
    times = np.asarray(keyframes["times"])
    try:
        k = int(partition["state"])
    except (KeyError, TypeError, ValueError):
        raise StageError(f"{context}: ingest runs per state; partition['state'] must be an index, got "
                         f"{partition.get('state')!r}") from None
    if not 0 <= k < len(times):
        raise StageError(f"{context}: state {k} does not exist; keyframes found {len(times)} states")
    out = capture(bags, calibration, float(times[k]), params, context)
    out["attrs"]["state"] = k
    return out


def ingest_block(bags: list[str], calibration: list[str], params: IngestParams, partition: dict | None = None) -> dict:
    """Session level: the calibration-block recording at its middle (the robot is still; no key frames)."""
    return capture(bags, calibration, None, params, context_of(partition))
