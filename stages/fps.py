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
volumetric states that publish stacks.

FPS seeks out what lies far from everything else, so a surface cloud's stray points (flying
pixels beside a silhouette edge, which keep the dough's colour) are picked first: on the
simulated rig 1.2 % of the outlier-filtered points lie over 2 mm outside the dough, but
9.7 % of a 1024-point FPS of them, and Poisson's surface bulges towards them. `fps_shell`
therefore drops, before sampling, every point farther than `max_plane_offset` (or
`noise_ratio` times the cloud's median such distance, where more: a noisier rig) from the
plane through its `noise_neighbors` nearest points (`ShellParams`); `fps_volume` samples
inside points, which lie in no plane, and keeps them all."""

from typing import Literal

import fpsample
import numpy as np
from pydantic import Field

from doughbuild.stage import StageError, StageParams
from stages.lib.cloud import cameras, plane_offsets, points_of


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


class ShellParams(FpsParams):
    max_plane_offset: float | None = Field(
        0.001, gt=0,
        description="before FPS, drop points farther than this from the plane through their noise_neighbors nearest "
        "points, m (stray points, which FPS would seek out); None: keep all",
    )
    noise_ratio: float | None = Field(
        5.0, gt=0,
        description="or, where more, this many times the cloud's median such distance (a noisier rig's surface "
        "lies less flat; the simulated rig's median is 0.2 mm, RoboCook's 0.95 mm); None: max_plane_offset alone",
    )
    noise_neighbors: int = Field(16, ge=3, description="neighbours whose plane judges a point (max_plane_offset)")


def surface_points(points: np.ndarray, params: ShellParams) -> np.ndarray | None:
    """Indices (ascending) of the points that lie on the surface their neighbours describe;
    None when every point is kept (max_plane_offset None)."""
    if params.max_plane_offset is None:
        return None
    offsets = plane_offsets(points, params.noise_neighbors)
    limit = params.max_plane_offset
    if params.noise_ratio is not None and len(offsets):
        limit = max(limit, params.noise_ratio * float(np.median(offsets)))
    return np.flatnonzero(offsets <= limit)


def _distinct(points: np.ndarray) -> np.ndarray:
    """Indices of the distinct rows, first occurrence each, in input order."""
    return np.sort(np.unique(points, axis=0, return_index=True)[1]).astype(np.int64)


def farthest_points(points: np.ndarray, params: FpsParams, dropped: int = 0) -> np.ndarray:
    """Indices of `n_points` distinct rows of `points` by FPS; under `too_few: all`, with fewer
    distinct rows than that, the index of every distinct row instead (fewer than n_points).
    `dropped`: how many stray points were left out before (for the message)."""
    hint = "(n_points; too_few: all would keep them all)" if params.too_few == "fail" else "(n_points)"
    if dropped:
        hint = f"{hint[:-1]}; {dropped} more lay off the surface, beyond max_plane_offset)"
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


def _sample(cloud: dict, params: FpsParams, partition: dict | None, candidates: np.ndarray | None = None) -> dict:
    """FPS of the cloud's points, or of its `candidates` rows (ascending indices) only."""
    points = np.asarray(points_of(cloud), dtype=np.float32)
    attrs = {"points_in": len(points)}
    if candidates is None:
        index = farthest_points(points, params)
    else:
        dropped = len(points) - len(candidates)
        index = candidates[farthest_points(points[candidates], params, dropped)]
        attrs["off_surface"] = dropped
    attrs["points_out"] = len(index)
    if len(index) < params.n_points:  # too_few: all kept every distinct point
        part = partition or {}
        target = "/".join(str(part[k]) for k in ("episode", "state") if part.get(k) is not None) or "?"
        attrs["flags"] = [{"kind": "fps", "target": target,
                           "detail": f"{len(index)} distinct of {len(points)} points"
                                     + (f" ({attrs['off_surface']} off the surface left out)" if attrs.get("off_surface") else "")
                                     + f", fewer than n_points {params.n_points}: kept them all (too_few: all)"}]
    return {"points": np.ascontiguousarray(cloud["points"][index], dtype=np.float32), "index": index,
            **cameras(cloud, index), "attrs": attrs}


def fps_shell(cloud: dict, params: ShellParams, partition: dict | None = None) -> dict:
    """FPS of a surface cloud, its stray points left out (`max_plane_offset`). Plain
    FpsParams get ShellParams' defaults for the rest."""
    if not isinstance(params, ShellParams):
        params = ShellParams(**params.model_dump())
    return _sample(cloud, params, partition, candidates=surface_points(points_of(cloud), params))


def fps_volume(cloud: dict, params: FpsParams, partition: dict | None = None) -> dict:
    """FPS of a volumetric cloud (inside samples): every point is a candidate."""
    return _sample(cloud, params, partition)
