"""Farthest point sampling to a fixed size (thesis 4.1.4, fig. 4.1f and 4.1k): evens out
the camera-dependent density. `fps_shell` makes the shell state from the filtered
surface; `fps_volume` the volumetric state from the refined inside samples.

fpsample's kd-line bucket FPS with a fixed start index is deterministic and ~10x faster
than Open3D's (which can also return fewer points than asked, Open3D #7350). Colours end
here; camera indices and viewpoints go on (mesh orients normals by them); `index` points
back into the input for review."""

import fpsample
import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams
from stages.lib.cloud import cameras, points_of
from doughbuild.stage import StageError


class FpsParams(StageParams):
    n_points: int = Field(1024, ge=1, description="points in the state (thesis: 1024, as PointNet++ uses)")
    bucket_height: int = Field(7, ge=1, description="kd-tree height h of fpsample's bucket FPS (bucket 2^h points)")
    start_index: int = Field(
        0, ge=0,
        description="fpsample's start index; fixed, so the state is reproducible (fpsample 0.3.3's kd-line "
        "variant applies it in its own point order: the input row need not be among the samples)",
    )


def farthest_points(points: np.ndarray, params: FpsParams) -> np.ndarray:
    if len(points) < params.n_points:
        raise StageError(f"{len(points)} points, need ≥ {params.n_points}")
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
        raise StageError(f"only {distinct} distinct points among {len(points)}, need ≥ {params.n_points}")
    return index


def _sample(cloud: dict, params: FpsParams) -> dict:
    points = np.asarray(points_of(cloud), dtype=np.float32)
    index = farthest_points(points, params)
    attrs = {"points_in": len(points), "points_out": len(index)}
    return {"points": np.ascontiguousarray(cloud["points"][index], dtype=np.float32), "index": index,
            **cameras(cloud, index), "attrs": attrs}


def fps_shell(cloud: dict, params: FpsParams) -> dict:
    return _sample(cloud, params)


def fps_volume(cloud: dict, params: FpsParams) -> dict:
    return _sample(cloud, params)
