"""Depth images to camera-frame points: the valid range per camera kind, one camera's
points from an ingest artifact, and the rigid transform into the base frame. Used by
`merge` and by `calibrate`'s block views."""

import numpy as np

from doughbuild.stage import StageError
from stages.lib.camera import deproject

# Valid depth per camera kind: the thesis rig's D435i static cameras and D405 wrist cameras.
DEPTH_RANGE = {"static": (0.3, 3.0), "wrist": (0.07, 0.5)}
DEPTH_RANGE_HELP = "valid depth (min, max) in m per camera kind: D435i static 0.3–3 m, D405 wrist 0.07–0.5 m"


def camera_kinds(artifact: dict) -> dict[str, str]:
    """Camera name -> kind, from the ingest attrs' parallel lists."""
    attrs = artifact.get("attrs", {})
    cameras, kinds = attrs.get("cameras"), attrs.get("kinds")
    if not cameras or kinds is None or len(kinds) != len(cameras):
        raise StageError(
            f"input attrs need parallel lists 'cameras' and 'kinds', got {attrs.get('cameras')}, {kinds}"
        )
    return dict(zip(cameras, kinds))


def camera_points(artifact: dict, camera: str, depth_range: tuple[float, float], stride: int) -> tuple[np.ndarray, np.ndarray, int]:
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
        raise StageError(f"camera {camera!r} has neither {prefix}depth nor {prefix}points")
    depth, color = artifact[prefix + "depth"][::stride, ::stride], artifact[prefix + "color"][::stride, ::stride]
    if color.shape[:2] != depth.shape:
        raise StageError(
            f"camera {camera!r} colour {color.shape[:2]} and depth {depth.shape} differ; "
            "colour must be registered to depth"
        )
    # Every stride-th pixel is the image of a camera with focal length and centre / stride.
    K = np.diag([1 / stride, 1 / stride, 1.0]) @ np.asarray(artifact[prefix + "K"], dtype=np.float64)
    # Out-of-range readings become "no reading" (0), which deproject skips.
    points, colors = deproject(np.where((depth >= low) & (depth <= high), depth, 0), K, color)
    return points, colors, depth.size


def transform(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ pose[:3, :3].T + pose[:3, 3]


def first_per_voxel(points: np.ndarray, voxel: float) -> np.ndarray:
    """Sorted indices of the first point in each occupied voxel (deterministic, keeps real colours)."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def check_kinds(kinds: dict[str, str], depth_range: dict) -> None:
    unknown = sorted({k for k in kinds.values() if k not in depth_range})
    if unknown:
        raise StageError(f"no depth_range for camera kinds {unknown} (configured: {sorted(depth_range)})")
