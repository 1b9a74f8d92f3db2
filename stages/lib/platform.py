"""The manipulation platform: one model owns its geometry. `pipeline.yaml` states it once
(`shared.platform`) and passes it to crop, floor, calibrate and publish, so the crop box,
the floor plane, the calibration datum and the augmentation centre cannot disagree."""

import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams


class Platform(StageParams):
    center: tuple[float, float] = Field(
        (0.5, 0.0), description="platform centre (x, y) in the robot base frame, m (the simulated rig's)")
    size: tuple[float, float] = Field((0.15, 0.15), description="platform extent (x, y), m (thesis: 15 cm square)")
    top_z: float = Field(0.003, description="height of the platform top in the base frame, m (thesis rig: 3 mm)")
    height: float = Field(0.003, gt=0, description="how far the top stands above the table around it, m")

    @property
    def table_z(self) -> float:
        return self.top_z - self.height

    def box(self, z_min: float, z_max: float) -> "Box":
        return Box(center=self.center, size=self.size, z_min=z_min, z_max=z_max)


class Box(StageParams):
    """An axis-aligned box in the base frame: the platform square and a height range."""

    center: tuple[float, float]
    size: tuple[float, float]
    z_min: float
    z_max: float

    def contains(self, points: np.ndarray) -> np.ndarray:
        half = np.asarray(self.size) / 2
        low = np.array([*(np.asarray(self.center) - half), self.z_min])
        high = np.array([*(np.asarray(self.center) + half), self.z_max])
        return np.all((points >= low) & (points <= high), axis=1)
