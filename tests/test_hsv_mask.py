import cv2
import numpy as np
import pytest

from doughbuild.stage import StageError
from stages.hsv_mask import HsvParams, hsv_mask, hsv_of


def cloud_of(colors, repeat=100):
    colors = np.repeat(np.asarray(colors, dtype=np.uint8), repeat, axis=0)
    n = len(colors)
    return {"points": np.zeros((n, 3), np.float32), "colors": colors, "camera": np.zeros(n, np.int16), "attrs": {}}


GREEN, DARK_GREEN, GREY = (40, 180, 60), (20, 90, 30), (128, 128, 128)
WHITE, RED, BEIGE = (250, 250, 250), (200, 30, 40), (250, 215, 195)


def test_default_keeps_green_only():
    out = hsv_mask(cloud_of([GREEN, DARK_GREEN, GREY, WHITE, RED, BEIGE]), HsvParams())
    assert {tuple(c) for c in out["colors"]} == {GREEN, DARK_GREEN}
    assert out["attrs"] == {"points_in": 600, "points_out": 200}


def test_hue_range_wraps_through_red():
    # Hues 0–179: 178 and 3 are both red; 90 is cyan.
    hsv = np.array([[[178, 200, 200], [3, 200, 200], [90, 200, 200]]], np.uint8)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0]
    assert np.abs(hsv_of(rgb).astype(int)[:, 0] - [178, 3, 90]).max() <= 1
    out = hsv_mask(cloud_of(rgb), HsvParams(low=(170, 50, 50), high=(10, 255, 255)))
    kept = {tuple(c) for c in out["colors"]}
    assert kept == {tuple(rgb[0]), tuple(rgb[1])}


def test_beige_dough_config_rejects_grey_table():
    # RoboCook-style: beige/pink dough on a grey-violet table (see test_robocook).
    table = (142, 121, 136)
    out = hsv_mask(cloud_of([BEIGE, (230, 190, 160), table, GREY]), HsvParams(low=(170, 45, 100), high=(40, 255, 255)))
    assert {tuple(c) for c in out["colors"]} == {BEIGE, (230, 190, 160)}


def test_bounds_are_validated():
    with pytest.raises(ValueError):
        HsvParams(low=(0, 0, 0), high=(180, 255, 255))
    with pytest.raises(ValueError):
        HsvParams(low=(0, 200, 0), high=(179, 100, 255))


def test_too_few_points():
    with pytest.raises(StageError, match=r"0 of 300 points kept, need ≥ 200"):
        hsv_mask(cloud_of([GREY, WHITE, RED]), HsvParams())
