"""Crop to the manipulation platform (thesis 4.1.4, fig. 4.1c): an axis-aligned box in
the base frame, the platform square plus a height range above the table."""

import numpy as np
from pydantic import Field

from stages.cloud import StageParams, points_of, require, subset


class Box(StageParams):
    center: tuple[float, float] = Field(
        (0.5, 0.0),
        description="platform centre (x, y) in the robot base frame, m (the simulated rig's; thesis: workspace centre)",
    )
    size: tuple[float, float] = Field((0.15, 0.15), description="platform extent (x, y), m (thesis: 15 cm square)")
    z_min: float = Field(0.0, description="lowest kept height, m (the table; the platform top is 3 mm above)")
    z_max: float = Field(0.1, description="highest kept height, m")

    def contains(self, points: np.ndarray) -> np.ndarray:
        half = np.asarray(self.size) / 2
        low = np.array([*(np.asarray(self.center) - half), self.z_min])
        high = np.array([*(np.asarray(self.center) + half), self.z_max])
        return np.all((points >= low) & (points <= high), axis=1)


class CropParams(Box):
    min_points: int = Field(200, ge=1, description="fail the state when fewer points are left")


def crop(cloud: dict, params: CropParams) -> dict:
    points = points_of(cloud, "crop")
    keep = params.contains(points)
    require("crop", int(keep.sum()), len(points), params.min_points)
    return {**subset(cloud, keep), "attrs": {"points_in": len(points), "points_out": int(keep.sum())}}
