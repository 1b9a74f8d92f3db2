"""Keep the dough by colour (thesis 4.1.4, fig. 4.1d): OpenCV HSV thresholds, H in
0–179, S and V in 0–255. A hue range whose low end exceeds its high end wraps through
red (e.g. 170–30 keeps H ≥ 170 or H ≤ 30), which reddish-beige doughs need."""

import cv2
import numpy as np
from pydantic import Field, field_validator, model_validator

from doughbuild.stage import StageParams
from stages.lib.cloud import require, subset
from doughbuild.stage import StageError


class HsvParams(StageParams):
    low: tuple[int, int, int] = Field(
        (35, 60, 40), description="lowest kept (H, S, V); default green Play-Doh as in the thesis"
    )
    high: tuple[int, int, int] = Field((85, 255, 255), description="highest kept (H, S, V), inclusive")
    min_points: int = Field(200, ge=1, description="fail the state when fewer points are left")

    @field_validator("low", "high")
    @classmethod
    def _in_opencv_range(cls, value: tuple[int, int, int]) -> tuple[int, int, int]:
        if not (0 <= value[0] <= 179 and 0 <= value[1] <= 255 and 0 <= value[2] <= 255):
            raise ValueError(f"HSV bound {value} outside OpenCV's H 0–179, S 0–255, V 0–255")
        return value

    @model_validator(mode="after")
    def _ordered(self) -> "HsvParams":
        # Only the hue may wrap; an inverted S or V range would keep nothing.
        if self.low[1] > self.high[1] or self.low[2] > self.high[2]:
            raise ValueError(f"S and V need low ≤ high, got low {self.low}, high {self.high}")
        return self


def hsv_of(colors: np.ndarray) -> np.ndarray:
    """(N,3) uint8 RGB -> (N,3) uint8 HSV, OpenCV conventions."""
    return cv2.cvtColor(np.ascontiguousarray(colors, dtype=np.uint8)[None], cv2.COLOR_RGB2HSV)[0]


def hsv_keep(hsv: np.ndarray, low: tuple[int, int, int], high: tuple[int, int, int]) -> np.ndarray:
    """Inclusive bounds; a wrapping hue range is the union of [low, 179] and [0, high]."""
    if low[0] <= high[0]:
        return cv2.inRange(hsv[None], np.array(low), np.array(high))[0] > 0
    upper = cv2.inRange(hsv[None], np.array(low), np.array([179, *high[1:]]))
    lower = cv2.inRange(hsv[None], np.array([0, *low[1:]]), np.array(high))
    return (upper | lower)[0] > 0


def hsv_mask(cloud: dict, params: HsvParams) -> dict:
    if "colors" not in cloud:
        raise StageError("input has no 'colors' array; colour masking needs RGB per point")
    colors = np.asarray(cloud["colors"])
    keep = hsv_keep(hsv_of(colors), params.low, params.high)
    require(int(keep.sum()), len(colors), params.min_points)
    return {**subset(cloud, keep), "attrs": {"points_in": len(colors), "points_out": int(keep.sum())}}
