"""Source stage for clouds that were merged elsewhere (e.g. RoboCook's `*_raw.ply`): one
PLY or PCD file per dough state, already in the robot base frame. It enters the pipeline
at `crop`; the camera index is unknown and recorded as 0.

`pointcloud_states` is the episode-level companion (pipelines/pointcloud.yaml): it lists
the episode's states in the layout publish reads from `keyframes` (attrs `partitions`,
`session`; an `actions` array), with no actions: a folder of captures holds no robot trace."""

import re
from pathlib import Path

import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams
from stages.lib.cloud import cloud_arrays, open3d
from doughbuild.stage import StageError


class PointcloudParams(StageParams):
    filename: str = Field(
        "{state}.ply",
        description="when several files are given: the one whose path ends with this, "
        "formatted with the partition's session, episode and state",
    )
    min_points: int = Field(200, ge=1, description="fail the state when the file holds fewer points")


def pick(files: list[str], partition: dict, filename: str) -> str:
    """The state's file: the only one given, or the one matching the filename template."""
    if len(files) == 1:
        return files[0]
    try:
        wanted = filename.format(**partition)
    except KeyError as error:
        raise StageError(
            f"filename {filename!r} uses {error}, not in partition {sorted(partition)}"
        ) from error
    matches = [f for f in files if Path(f).as_posix().endswith("/" + wanted) or Path(f).as_posix() == wanted]
    if len(matches) != 1:
        raise StageError(f"{len(matches)} of {len(files)} files end with {wanted!r}, need exactly 1")
    return matches[0]


def pointcloud(files: list[str], partition: dict, params: PointcloudParams) -> dict:
    path = pick(files, partition, params.filename)
    if Path(path).suffix.lower() not in (".ply", ".pcd"):
        raise StageError(f"{path} is not a .ply or .pcd file")
    if not Path(path).is_file():
        raise StageError(f"{path} does not exist")
    pcd = open3d().io.read_point_cloud(path)
    points = np.asarray(pcd.points)
    if len(points) < params.min_points:
        raise StageError(f"{path} holds {len(points)} points, need ≥ {params.min_points}")
    if not pcd.has_colors():
        raise StageError(f"{path} has no colours; the HSV mask needs RGB per point")
    # Open3D scales 8-bit colours to [0, 1]; rounding recovers the stored bytes exactly.
    colors = np.round(np.asarray(pcd.colors) * 255)
    attrs = {"points_in": len(points), "points_out": len(points), "file": path}
    return {**cloud_arrays(points, colors, np.zeros(len(points))), "attrs": attrs}


def _natural(name: str) -> list:
    """State order: digit runs compare as numbers (2 before 10)."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.findall(r"\d+|\D+", name)]


def pointcloud_states(clouds: dict, excluded: dict, partition: dict) -> dict:
    """The episode's states (those `clouds` read and those it left out, so publish can say
    why), as publish's `keyframes` input: `partitions`, `session`, and (0, 11) actions."""
    parts = set(clouds) | set(excluded.get("clouds", {}))
    states = sorted({p.split("/", 1)[1] for p in parts if "/" in p}, key=_natural)
    if not states:
        raise StageError(f"episode {partition.get('episode')}: no states among its capture files")
    return {"actions": np.zeros((0, 11), dtype=np.float32),
            "attrs": {"partitions": states, "session": partition.get("session") or "default", "n_actions": 0}}
