"""stages/lib/volume.py: the free space the cameras saw through, and carving it out of a solid."""

import numpy as np
import pytest

from stages.lib.volume import Grid, boundary_samples, carve, grow, seen_free


def test_grid_centres_and_flat_index_round_trip():
    grid = Grid([0, 0, 0], [0.01, 0.02, 0.005], 0.001, pad=1)
    assert grid.shape == (13, 23, 8)
    index = np.array([0, 17, grid.size - 1])
    assert np.array_equal(grid.flat(grid.centres(index)), index)
    assert grid.flat(np.array([[1.0, 1.0, 1.0]])).tolist() == [-1]  # off the grid


def test_rays_free_the_space_before_the_point_they_saw_and_not_behind_it():
    # One camera 10 cm above a wall of points at z = 0 seen from straight above.
    grid = Grid([-0.01, -0.01, -0.01], [0.01, 0.01, 0.02], 0.001, pad=0)
    xy = np.stack(np.meshgrid(*(np.arange(-0.01, 0.0101, 0.001),) * 2), -1).reshape(-1, 2)
    wall = np.column_stack([xy, np.zeros(len(xy))])
    free = seen_free(grid, wall, np.zeros(len(wall), np.int64), np.array([[0.0, 0.0, 0.1]]), margin=0.002)
    centres = grid.centres().reshape(*grid.shape, 3)
    z, central = centres[..., 2], np.abs(centres[..., :2]).max(axis=-1) <= 0.005
    assert free[central & (z > 0.0025)].all()  # above the wall, short of the 2 mm margin: seen through
    assert not free[z < 0.0015].any()  # the margin and everything behind the wall: not
    # A floor point (camera -1) casts no ray.
    assert not seen_free(grid, wall, np.full(len(wall), -1), np.array([[0.0, 0.0, 0.1]]), 0.002).any()


def test_grow_reaches_the_distance():
    mask = np.zeros((21, 21, 21), bool)
    mask[10, 10, 10] = True
    grown = grow(mask, 0.003, 0.001)
    assert grown.sum() == sum(1 for i in range(-3, 4) for j in range(-3, 4) for k in range(-3, 4)
                              if i * i + j * j + k * k <= 9)


def cube_with_free_notch():
    """A 20 mm solid cube on a 1 mm grid, and a free 6 x 6 x 6 mm notch cut into one corner of its top."""
    grid = Grid([0, 0, 0], [0.019, 0.019, 0.019], 0.001, pad=0)
    inside = np.ones(grid.shape, bool)
    free = np.zeros(grid.shape, bool)
    free[:6, :6, 14:] = True
    return grid, inside, free


def test_carve_cuts_the_seen_notch_but_not_near_observed_points():
    grid, inside, free = cube_with_free_notch()
    cut = carve(grid, inside, free, observed=np.empty((0, 3)), keep=0.002, min_volume=0)
    assert cut.sum() == 6 * 6 * 6
    # An observed point in the notch's corner protects everything within 2 mm of it.
    corner = np.array([[0.0, 0.0, 0.019]])
    cut = carve(grid, inside, free, observed=corner, keep=0.002, min_volume=0)
    distance = np.linalg.norm(grid.centres() - corner, axis=1).reshape(grid.shape)
    assert not cut[distance <= 0.002].any() and cut[free & (distance > 0.002)].all()
    # Pieces smaller than min_volume are noise.
    assert not carve(grid, inside, free, np.empty((0, 3)), 0.002, min_volume=300e-9).any()


def test_boundary_samples_face_out_of_the_solid_into_the_cut():
    grid, inside, free = cube_with_free_notch()
    cut = carve(grid, inside, free, np.empty((0, 3)), keep=0.002, min_volume=0)
    points, normals = boundary_samples(grid, inside & ~cut, cut, spacing=0.002)
    assert len(points) > 0 and np.allclose(np.linalg.norm(normals, axis=1), 1)
    # The notch's floor is at z = 13.5 mm facing up into it; its walls at x or y = 5.5 mm facing - x or - y.
    floor = np.isclose(points[:, 2], 0.0135)
    assert floor.any() and np.allclose(normals[floor], [0, 0, 1])
    wall = np.isclose(points[:, 0], 0.0055) & (points[:, 2] > 0.014)
    assert wall.any() and (normals[wall, 0] < -0.7).all()
    assert len(points) == pytest.approx((3 * 3) + 2 * (3 * 3), abs=6)  # one per 2 mm cell of the three faces
