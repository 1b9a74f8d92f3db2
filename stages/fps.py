"""Farthest point sampling to a fixed size (thesis 4.1.4, fig. 4.1f and 4.1k): evens out
the camera-dependent density. `fps_shell` makes the shell state from the filtered
surface; `fps_volume` the volumetric state from the refined inside samples.

fpsample's kd-line bucket FPS with a fixed start index is deterministic and ~10x faster
than Open3D's (which can also return fewer points than asked, Open3D #7350). Colours end
here; camera indices and viewpoints go on (mesh orients normals by them); `index` points
back into the input for review.

Too few points (`too_few`): `fail` (the default) fails the state; `all` keeps every
distinct input point, in input order, and raises a quality flag of kind `fps`. `all` gives
fewer than `n_points` rows, so it suits a sampling whose consumers take any size (the
denser `fps_mesh` cloud that floor and mesh work on), not the fixed-size shell and
volumetric states that publish stacks."""

from typing import Literal

import fpsample
import numpy as np
from pydantic import Field

from doughbuild.stage import StageError, StageParams
from stages.lib.cloud import cameras, points_of


class FpsParams(StageParams):
    n_points: int = Field(1024, ge=1, description="points in the state (thesis: 1024, as PointNet++ uses)")
    bucket_height: int = Field(7, ge=1, description="kd-tree height h of fpsample's bucket FPS (bucket 2^h points)")
    start_index: int = Field(
        0, ge=0,
        description="fpsample's start index; fixed, so the state is reproducible (fpsample 0.3.3's kd-line "
        "variant applies it in its own point order: the input row need not be among the samples)",
    )
    too_few: Literal["fail", "all"] = Field(
        "fail",
        description="when the input has fewer than n_points distinct points: 'fail' fails the state; 'all' keeps "
        "every distinct input point (input order, first occurrence; fewer than n_points rows) and raises a "
        "quality flag of kind 'fps'. Publish stacks fixed-size shell and volumetric states, so keep 'fail' "
        "there; 'all' is for a denser intermediate sampling (fps_mesh) on a rig that sees fewer dough points",
    )


def _distinct(points: np.ndarray) -> np.ndarray:
    """Indices of the distinct rows, first occurrence each, in input order."""
    return np.sort(np.unique(points, axis=0, return_index=True)[1]).astype(np.int64)


def farthest_points(points: np.ndarray, params: FpsParams) -> np.ndarray:
    """Indices of `n_points` distinct rows of `points` by FPS; under `too_few: all`, with fewer
    distinct rows than that, the index of every distinct row instead (fewer than n_points)."""
    hint = "(n_points; too_few: all would keep them all)" if params.too_few == "fail" else "(n_points)"
    if len(points) < params.n_points:
        if params.too_few == "all":
            return _distinct(points)
        raise StageError(f"{len(points)} points, need ≥ {params.n_points} {hint}")
    if params.start_index >= len(points):
        raise StageError(f"start_index {params.start_index} beyond the {len(points)} input points")
    index = fpsample.bucket_fps_kdline_sampling(
        points, params.n_points, h=params.bucket_height, start_idx=params.start_index
    )
    index = np.asarray(index, dtype=np.int64)
    # With fewer distinct points than asked, FPS repeats one (fpsample does not dedupe);
    # checking the 1024 picked rows is far cheaper than deduplicating the input.
    distinct = len(np.unique(points[index], axis=0))
    if distinct < params.n_points:
        if params.too_few == "all" and len(every := _distinct(points)) < params.n_points:
            return every
        raise StageError(f"only {distinct} distinct points among {len(points)}, need ≥ {params.n_points} {hint}")
    return index


def _sample(cloud: dict, params: FpsParams, partition: dict | None) -> dict:
    points = np.asarray(points_of(cloud), dtype=np.float32)
    index = farthest_points(points, params)
    attrs = {"points_in": len(points), "points_out": len(index)}
    if len(index) < params.n_points:  # too_few: all kept every distinct point
        part = partition or {}
        target = "/".join(str(part[k]) for k in ("episode", "state") if part.get(k) is not None) or "?"
        attrs["flags"] = [{"kind": "fps", "target": target,
                           "detail": f"{len(index)} distinct of {len(points)} points, fewer than n_points "
                                     f"{params.n_points}: kept them all (too_few: all)"}]
    return {"points": np.ascontiguousarray(cloud["points"][index], dtype=np.float32), "index": index,
            **cameras(cloud, index), "attrs": attrs}


def fps_shell(cloud: dict, params: FpsParams, partition: dict | None = None) -> dict:
    return _sample(cloud, params, partition)


def fps_volume(cloud: dict, params: FpsParams, partition: dict | None = None) -> dict:
    return _sample(cloud, params, partition)
