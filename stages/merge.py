"""Merge all cameras into one coloured cloud in the robot base frame (thesis 4.1.3,
fig. 4.1a/b): deproject each depth image with its intrinsics (`stages.lib.camera.deproject`)
or take the camera's PointCloud2 points, drop readings outside the camera model's valid
depth range, and move the points by the camera's pose, refined by `calibrate`'s
corrections when given.

Colour is assumed registered to depth (same H×W), as the RealSense driver publishes
with `align_depth`; `camera` records which camera saw each point."""

import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams
from stages.lib.cloud import cloud_arrays, require
from stages.lib.depth import DEPTH_RANGE, DEPTH_RANGE_HELP, camera_kinds, camera_points, check_kinds, first_per_voxel, transform
from doughbuild.stage import StageError


class MergeParams(StageParams):
    depth_range: dict[str, tuple[float, float]] = Field(DEPTH_RANGE, description=DEPTH_RANGE_HELP)
    stride: int = Field(1, ge=1, description="use every stride-th pixel in each image direction, to bound size")
    voxel: float = Field(0.0, ge=0, description="keep one point per voxel of this size, m (the first seen); 0: off")
    min_points: int = Field(200, ge=1, description="fail the state when fewer points are left")


def refined_pose(artifact: dict, camera: str, calibrate: dict | None) -> np.ndarray:
    """The camera's pose (camera -> base), with the session's ICP correction applied.

    The correction is applied in the camera frame (pose @ corrections_cam): for a static
    camera this equals corrections @ pose, and for a wrist camera it moves with the hand,
    so a correction found at the block recording's arm pose holds at every other one."""
    pose = np.asarray(artifact[f"cams/{camera}/pose"], dtype=np.float64)
    if calibrate is None:
        return pose
    cameras = calibrate["attrs"]["cameras"]
    if camera not in cameras:
        raise StageError(f"camera {camera!r} has no calibration (calibrated: {cameras})")
    return pose @ calibrate["corrections_cam"][cameras.index(camera)]


def merge(ingest: dict, params: MergeParams, calibrate: dict | None = None) -> dict:
    kinds = camera_kinds(ingest)
    check_kinds(kinds, params.depth_range)
    parts, per_camera, offered, viewpoints = [], {}, 0, []
    for index, (camera, kind) in enumerate(kinds.items()):
        points, colors, readings = camera_points(ingest, camera, params.depth_range[kind], params.stride)
        pose = refined_pose(ingest, camera, calibrate)
        viewpoints.append(pose[:3, 3])
        base = transform(pose, points)
        parts.append((base, colors, np.full(len(base), index, dtype=np.int16)))
        per_camera[camera] = len(base)
        offered += readings
    points, colors, camera_index = (np.concatenate(column) for column in zip(*parts))
    if params.voxel > 0:
        kept = first_per_voxel(points, params.voxel)
        points, colors, camera_index = points[kept], colors[kept], camera_index[kept]
    require(len(points), offered, params.min_points)
    attrs = {
        "points_in": offered,
        "points_out": len(points),
        "cameras": list(kinds),
        "points_per_camera": per_camera,
        "calibrated": calibrate is not None,
    }
    return {**cloud_arrays(points, colors, camera_index, np.array(viewpoints)), "attrs": attrs}
