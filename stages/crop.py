"""Crop to the manipulation platform (thesis 4.1.4, fig. 4.1c): an axis-aligned box in
the base frame, the platform square plus a height range above the table."""

from pydantic import Field

from doughbuild.stage import StageParams
from stages.lib.cloud import points_of, require, subset
from stages.lib.platform import Platform


class CropParams(StageParams):
    platform: Platform = Field(Platform(), description="the platform (pipeline.yaml shared.platform)")
    z_min: float = Field(0.0, description="lowest kept height, m (the table; the platform top is 3 mm above)")
    z_max: float = Field(0.1, description="highest kept height, m")
    min_points: int = Field(200, ge=1, description="fail the state when fewer points are left")


def crop(cloud: dict, params: CropParams) -> dict:
    points = points_of(cloud)
    keep = params.platform.box(params.z_min, params.z_max).contains(points)
    require(int(keep.sum()), len(points), params.min_points)
    return {**subset(cloud, keep), "attrs": {"points_in": len(points), "points_out": int(keep.sum())}}
