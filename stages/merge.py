"""Merge all cameras into one coloured cloud in the robot base frame (thesis 4.1.3,
fig. 4.1a/b): deproject each depth image with its intrinsics (`stages.camera.deproject`)
or take the camera's PointCloud2 points, drop readings outside the camera model's valid
depth range, and move the points by the camera's pose, refined by `calibrate`'s
corrections when given.

Colour is assumed registered to depth (same H×W), as the RealSense driver publishes
with `align_depth`; `camera` records which camera saw each point."""

import numpy as np
from pydantic import Field

from stages.camera import deproject
from stages.cloud import StageParams, cloud_arrays, require
from stages.errors import StageError


# Valid depth per camera kind: the thesis rig's D435i static cameras and D405 wrist cameras.
DEPTH_RANGE = {"static": (0.3, 3.0), "wrist": (0.07, 0.5)}
DEPTH_RANGE_HELP = "valid depth (min, max) in m per camera kind: D435i static 0.3–3 m, D405 wrist 0.07–0.5 m"


class MergeParams(StageParams):
    depth_range: dict[str, tuple[float, float]] = Field(DEPTH_RANGE, description=DEPTH_RANGE_HELP)
    stride: int = Field(1, ge=1, description="use every stride-th pixel in each image direction, to bound size")
    voxel: float = Field(0.0, ge=0, description="keep one point per voxel of this size, m (the first seen); 0: off")
    min_points: int = Field(200, ge=1, description="fail the state when fewer points are left")


def camera_kinds(artifact: dict, step: str) -> dict[str, str]:
    """Camera name -> kind, from the ingest attrs' parallel lists."""
    attrs = artifact.get("attrs", {})
    cameras, kinds = attrs.get("cameras"), attrs.get("kinds")
    if not cameras or kinds is None or len(kinds) != len(cameras):
        raise StageError(
            f"{step}: input attrs need parallel lists 'cameras' and 'kinds', got {attrs.get('cameras')}, {kinds}"
        )
    return dict(zip(cameras, kinds))


def camera_points(artifact: dict, camera: str, depth_range: tuple[float, float], stride: int,
                  step: str) -> tuple[np.ndarray, np.ndarray, int]:
    """One camera's points in its optical frame within its valid depth range, their RGB,
    and how many readings it offered."""
    prefix = f"cams/{camera}/"
    low, high = depth_range
    if prefix + "points" in artifact:
        points = np.asarray(artifact[prefix + "points"])
        colors = np.asarray(artifact[prefix + "colors"], dtype=np.uint8)
        keep = np.all(np.isfinite(points), axis=1) & (points[:, 2] >= low) & (points[:, 2] <= high)
        return points[keep], colors[keep], len(points)
    if prefix + "depth" not in artifact:
        raise StageError(f"{step}: camera {camera!r} has neither {prefix}depth nor {prefix}points")
    depth, color = artifact[prefix + "depth"][::stride, ::stride], artifact[prefix + "color"][::stride, ::stride]
    if color.shape[:2] != depth.shape:
        raise StageError(
            f"{step}: camera {camera!r} colour {color.shape[:2]} and depth {depth.shape} differ; "
            "colour must be registered to depth"
        )
    # Every stride-th pixel is the image of a camera with focal length and centre / stride.
    K = np.diag([1 / stride, 1 / stride, 1.0]) @ np.asarray(artifact[prefix + "K"], dtype=np.float64)
    # Out-of-range readings become "no reading" (0), which deproject skips.
    points, colors = deproject(np.where((depth >= low) & (depth <= high), depth, 0), K, color)
    return points, colors, depth.size


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def refined_pose(artifact: dict, camera: str, calibrate: dict | None, step: str) -> np.ndarray:
    """The camera's pose (camera -> base), with the session's ICP correction applied.

    The correction is applied in the camera frame (pose @ corrections_cam): for a static
    camera this equals corrections @ pose, and for a wrist camera it moves with the hand,
    so a correction found at the block recording's arm pose holds at every other one."""
    pose = np.asarray(artifact[f"cams/{camera}/pose"], dtype=np.float64)
    if calibrate is None:
        return pose
    cameras = calibrate["attrs"]["cameras"]
    if camera not in cameras:
        raise StageError(f"{step}: camera {camera!r} has no calibration (calibrated: {cameras})")
    return pose @ calibrate["corrections_cam"][cameras.index(camera)]


def first_per_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    """Sorted indices of the first point in each occupied voxel (deterministic, keeps real colours)."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def check_kinds(kinds: dict[str, str], depth_range: dict, step: str) -> None:
    unknown = sorted({k for k in kinds.values() if k not in depth_range})
    if unknown:
        raise StageError(f"{step}: no depth_range for camera kinds {unknown} (configured: {sorted(depth_range)})")


def merge(ingest: dict, params: MergeParams, calibrate: dict | None = None) -> dict:
    kinds = camera_kinds(ingest, "merge")
    check_kinds(kinds, params.depth_range, "merge")
    parts, per_camera, offered, viewpoints = [], {}, 0, []
    for index, (camera, kind) in enumerate(kinds.items()):
        points, colors, readings = camera_points(ingest, camera, params.depth_range[kind], params.stride, "merge")
        pose = refined_pose(ingest, camera, calibrate, "merge")
        viewpoints.append(pose[:3, 3])
        base = transform(pose, points)
        parts.append((base, colors, np.full(len(base), index, dtype=np.int16)))
        per_camera[camera] = len(base)
        offered += readings
    points, colors, camera_index = (np.concatenate(column) for column in zip(*parts))
    if params.voxel > 0:
        kept = first_per_voxel(points, params.voxel)
        points, colors, camera_index = points[kept], colors[kept], camera_index[kept]
    require("merge", len(points), offered, params.min_points)
    attrs = {
        "points_in": offered,
        "points_out": len(points),
        "cameras": list(kinds),
        "points_per_camera": per_camera,
        "calibrated": calibrate is not None,
    }
    return {**cloud_arrays(points, colors, camera_index, np.array(viewpoints)), "attrs": attrs}
