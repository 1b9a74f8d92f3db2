import fpsample
import numpy as np
import pytest
from scipy.spatial import cKDTree

from stages.lib.cloud import in_footprint
from doughbuild.stage import StageError
from stages.floor import FloorParams, floor

# An L-shaped footprint: a 6 x 6 cm square with a 3 x 3 cm notch, area 27 cm².
L_AREA = 0.06 * 0.06 - 0.03 * 0.03


def in_l(xy):
    inside_square = np.all((xy >= 0) & (xy <= 0.06), axis=1)
    return inside_square & ~np.all(xy > 0.03, axis=1)


def l_shell(spacing=0.0008, height=0.015, plane_z=0.003, seed=0, hole=None):
    """Top and walls of an L-shaped dough, no bottom, as fps_shell hands it over: 1024
    points farthest-point sampled from a dense random sampling of what cameras see.
    `hole`: (x, y, radius, depth) of a finger hole in the top whose bottom nobody saw."""
    rng = np.random.default_rng(seed)
    top = rng.uniform(0, 0.06, size=(int(0.0036 / spacing**2 * 1.3), 2))
    top = top[in_l(top)]
    extra = []
    if hole is not None:
        x, y, radius, depth = hole
        top = top[np.hypot(top[:, 0] - x, top[:, 1] - y) > radius]
        angle = rng.uniform(0, 2 * np.pi, int(2 * np.pi * radius * depth / spacing**2))
        z = rng.uniform(plane_z + height - depth, plane_z + height, len(angle))
        extra.append(np.column_stack([x + radius * np.cos(angle), y + radius * np.sin(angle), z]))
    outline = np.array([[0, 0], [0.06, 0], [0.06, 0.03], [0.03, 0.03], [0.03, 0.06], [0, 0.06], [0, 0]])
    walls = []
    for a, b in zip(outline[:-1], outline[1:]):
        t = rng.uniform(0, 1, size=(int(np.linalg.norm(b - a) * height / spacing**2), 1))
        z = rng.uniform(plane_z, plane_z + height, size=(len(t), 1))
        walls.append(np.hstack([a + t * (b - a), z]))
    top3 = np.column_stack([top, np.full(len(top), plane_z + height)])
    points = np.vstack([top3, *walls, *extra]).astype(np.float32)
    return {"points": points[fpsample.bucket_fps_kdline_sampling(points, 1024, h=7, start_idx=0)], "attrs": {}}


def test_fills_the_l_shaped_footprint():
    shell = l_shell()
    out = floor(shell, FloorParams(platform={"top_z": 0.003}, inset=0))
    area = out["attrs"]["footprint_area_m2"]
    assert abs(area - L_AREA) / L_AREA < 0.06
    grid, origin, res = out["footprint"], out["footprint_origin"], float(out["footprint_resolution"])
    assert grid.dtype == bool and origin.shape == (2,)
    # The notch stays empty and the inside is solid, not just the projected points.
    probes = np.array([[0.045, 0.045], [0.015, 0.015], [0.045, 0.015], [0.015, 0.045], [0.02, 0.02]])
    assert in_footprint(grid, origin, res, probes).tolist() == [False, True, True, True, True]
    floor_points = out["floor_points"]
    assert np.all(floor_points[:, 2] == np.float32(0.003))
    near_notch_corner = cKDTree([[0.03, 0.03]]).query(floor_points[:, :2])[0] < 0.004
    assert np.all(in_l(floor_points[:, :2].astype(np.float64)) | near_notch_corner)
    # Density matches the surface: one floor point per spacing² of footprint.
    spacing = out["attrs"]["spacing_mm"] / 1000
    assert abs(len(floor_points) * spacing**2 - L_AREA) / L_AREA < 0.15
    assert len(out["points"]) == len(shell["points"]) + len(floor_points)
    assert out["attrs"]["points_out"] == len(out["points"])


def test_no_gaps_in_the_floor():
    out = floor(l_shell(), FloorParams(platform={"top_z": 0.003}, inset=0))
    # Every point of the true L is within about a spacing of a floor point.
    rng = np.random.default_rng(1)
    probes = rng.uniform(0.002, 0.058, size=(5000, 2))
    probes = probes[in_l(probes) & (np.min(np.abs(probes - 0.03), axis=1) > 0.002)]
    d, _ = cKDTree(out["floor_points"][:, :2]).query(probes)
    assert d.max() < out["attrs"]["spacing_mm"] / 1000


def test_deterministic():
    a, b = floor(l_shell(), FloorParams()), floor(l_shell(), FloorParams())
    assert all(a[k].tobytes() == b[k].tobytes() for k in a if k != "attrs")


def distance_to_l_outline(xy):
    """Distance from points inside the L to its outline."""
    x, y = xy[:, 0], xy[:, 1]
    d = np.minimum.reduce([x, y, 0.06 - x, 0.06 - y])
    # The notch's two edges, where the point is beside them.
    d = np.where(y > 0.03, np.minimum(d, np.abs(0.03 - x)), d)
    d = np.where(x > 0.03, np.minimum(d, np.abs(0.03 - y)), d)
    return d


def test_inset_keeps_the_floor_off_the_outline_and_the_footprint_whole():
    shell = l_shell()
    whole = floor(shell, FloorParams(inset=0))
    out = floor(shell, FloorParams(inset=0.004, wall_band=None))
    # The footprint (refine's) is still the whole shadow; only the floor points move in.
    assert out["footprint"].tobytes() == whole["footprint"].tobytes()
    xy = out["floor_points"][:, :2].astype(np.float64)
    assert in_l(xy).all() and distance_to_l_outline(xy).min() > 0.004 - 0.0015
    # The inset base is the L eroded by 4 mm, measured on a fine grid.
    g = np.stack(np.meshgrid(*(np.arange(0, 0.06, 0.0002),) * 2, indexing="ij"), axis=-1).reshape(-1, 2)
    eroded = (in_l(g) & (distance_to_l_outline(g) >= 0.004)).mean() * 0.06**2
    assert abs(out["attrs"]["floor_area_m2"] - eroded) / eroded < 0.08
    spacing = out["attrs"]["spacing_mm"] / 1000
    assert abs(len(xy) * spacing**2 - out["attrs"]["floor_area_m2"]) / eroded < 0.15


def test_an_inset_that_empties_the_footprint_fails_with_the_sizes():
    with pytest.raises(StageError, match="vanishes when inset by 40 mm"):
        floor(l_shell(), FloorParams(inset=0.04))


def test_floor_points_get_camera_minus_one():
    shell = l_shell()
    shell["camera"] = np.zeros(len(shell["points"]), np.int16)
    shell["viewpoints"] = np.array([[0.03, 0.03, 0.5]], np.float32)
    out = floor(shell, FloorParams())
    assert out["camera"].tolist() == [0] * len(shell["points"]) + [-1] * len(out["floor_points"])
    assert out["viewpoints"].tolist() == shell["viewpoints"].tolist()


def test_a_finger_hole_whose_bottom_nobody_saw_is_floored():
    # Its walls cast a ring around an empty patch; the dough goes on beneath the fingertip.
    shell = l_shell(hole=(0.015, 0.015, 0.006, 0.008))
    centre = np.array([[0.015, 0.015]])
    out = floor(shell, FloorParams(inset=0))
    assert in_footprint(out["footprint"], out["footprint_origin"], float(out["footprint_resolution"]), centre)[0]
    assert cKDTree(out["floor_points"][:, :2]).query(centre)[0][0] < out["attrs"]["spacing_mm"] / 1000
    assert abs(out["attrs"]["footprint_area_m2"] - L_AREA) / L_AREA < 0.06
    assert 0.6 * np.pi * 0.006**2 < out["attrs"]["holes_filled_m2"] < 1.2 * np.pi * 0.006**2
    kept = floor(shell, FloorParams(inset=0, fill_holes=0))
    assert not in_footprint(kept["footprint"], kept["footprint_origin"], float(kept["footprint_resolution"]), centre)[0]
    assert kept["attrs"]["holes_filled_m2"] == 0
    # A hole larger than fill_holes stays open (a dough pierced wide open: mesh's carving sees to that).
    assert floor(shell, FloorParams(inset=0, fill_holes=0.5 * np.pi * 0.006**2))["attrs"]["holes_filled_m2"] == 0


def test_walls_seen_down_to_the_platform_keep_their_base():
    shell = l_shell()
    # The L's walls reach the platform: where they were seen that low, the floor reaches the outline.
    out = floor(shell, FloorParams(inset=0.004))
    assert distance_to_l_outline(out["floor_points"][:, :2].astype(np.float64)).min() < 0.0015
    assert out["attrs"]["floor_area_m2"] > 0.93 * out["attrs"]["footprint_area_m2"]
    # Seen only from 8 mm up (an overhang, or the cameras lose the lowest part), they get the inset.
    points = shell["points"]
    high = {"points": points[(points[:, 2] > 0.003 + 0.008)], "attrs": {}}
    inset = floor(high, FloorParams(inset=0.004))
    assert distance_to_l_outline(inset["floor_points"][:, :2].astype(np.float64)).min() > 0.004 - 0.0015
    assert inset["attrs"]["floor_area_m2"] == floor(high, FloorParams(inset=0.004, wall_band=None))["attrs"]["floor_area_m2"]
