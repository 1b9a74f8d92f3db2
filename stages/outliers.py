"""Remove depth-camera noise (thesis 4.1.4, fig. 4.1e): Open3D's statistical outlier
removal, optionally followed by radius outlier removal. The thesis warns against a strict
setting: it eats the sparse lower edges of the dough next to the platform."""

import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams
from stages.lib.cloud import o3d_cloud, points_of, require, subset


class OutlierParams(StageParams):
    nb_neighbors: int = Field(50, ge=2, description="neighbours for the mean distance (RoboCraft's value)")
    std_ratio: float = Field(1.5, gt=0, description="drop points whose mean distance exceeds mean + std_ratio·std")
    radius: float | None = Field(
        None, gt=0, description="then drop points with too few neighbours within this radius, m; None: skip"
    )
    radius_min_points: int = Field(16, ge=1, description="neighbours a point needs within `radius`")
    min_points: int = Field(200, ge=1, description="fail the state when fewer points are left")


def outlier_keep(points: np.ndarray, params: OutlierParams) -> tuple[np.ndarray, int]:
    """Indices kept (ascending) and how many the statistical pass alone kept."""
    pcd = o3d_cloud(points)
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=params.nb_neighbors, std_ratio=params.std_ratio)
    kept = np.asarray(kept, dtype=np.int64)
    after_statistical = len(kept)
    if params.radius is not None:
        _, inner = pcd.select_by_index(kept).remove_radius_outlier(params.radius_min_points, params.radius)
        kept = kept[np.asarray(inner, dtype=np.int64)]
    return kept, after_statistical


def outliers(cloud: dict, params: OutlierParams) -> dict:
    points = points_of(cloud)
    require(len(points), len(points), params.nb_neighbors + 1)
    kept, after_statistical = outlier_keep(points, params)
    require(len(kept), len(points), params.min_points)
    attrs = {"points_in": len(points), "points_out": len(kept), "after_statistical": after_statistical}
    return {**subset(cloud, kept), "attrs": attrs}
