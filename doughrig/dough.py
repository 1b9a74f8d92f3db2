"""The dough as a 1 mm voxel occupancy grid over the platform, and its surface.

The grid is axis-aligned with ``panda_link0``, covers exactly the platform
footprint and starts at the platform top, so dough can never leave the platform
or sink into it.  The surface is the 0.5 iso-surface of the occupancy smoothed
with a 1-voxel Gaussian (Open3D's flying-edges ``create_isosurfaces``): a closed,
outward-oriented mesh, bottom included, whose volume is within a fraction of a
percent of the voxel count.

The mounting rod is not carved out of the dough: it sits inside it, and its
0.3 cm^3 is negligible next to the 130 cm^3 of dough."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage

from .scene import Mesh
from .spec import PLATFORM

VOXEL = 0.001  # m
GRID_HEIGHT = 0.07  # m above the platform top; squeezed dough rises, the initial shapes are <= 4 cm
SMOOTHING_SIGMA = 1.0  # voxels


@dataclass(frozen=True)
class Grid:
    """Voxel (i, j, k) spans origin + [i, i+1) * voxel along x, y, z."""

    origin: np.ndarray
    shape: tuple[int, int, int]
    voxel: float = VOXEL

    def centres(self, axis: int) -> np.ndarray:
        return self.origin[axis] + (np.arange(self.shape[axis]) + 0.5) * self.voxel

    def points(self, index: np.ndarray) -> np.ndarray:
        """World coordinates of voxel centres for integer indices (N, 3)."""
        return self.origin + (index + 0.5) * self.voxel


def platform_grid() -> Grid:
    cx, cy = PLATFORM["center_xy"]
    sx, sy = PLATFORM["size_xy"]
    shape = (round(sx / VOXEL), round(sy / VOXEL), round(GRID_HEIGHT / VOXEL))
    return Grid(np.array([cx - sx / 2, cy - sy / 2, PLATFORM["top_z"]]), shape)


def surface_mesh(grid: Grid, occupancy: np.ndarray) -> Mesh:
    """Closed surface of the occupied voxels (see module docstring)."""
    lo = np.maximum(np.argwhere(occupancy).min(0) - 3, 0)
    hi = np.argwhere(occupancy).max(0) + 4
    crop = occupancy[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32)
    # One empty layer everywhere (the bottom one stands for the platform) closes the surface.
    field = ndimage.gaussian_filter(np.pad(crop, 1), SMOOTHING_SIGMA)
    # create_isosurfaces indexes the volume [z, y, x] and puts voxel centres at integer coordinates.
    iso = o3d.t.geometry.TriangleMesh.create_isosurfaces(o3d.core.Tensor(np.ascontiguousarray(field.transpose(2, 1, 0))), [0.5])
    index_xyz = iso.vertex.positions.numpy().astype(np.float64) - 1 + lo
    return Mesh(grid.points(index_xyz), iso.triangle.indices.numpy().astype(np.int32))


def mesh_volume(mesh: Mesh) -> float:
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def sample_surface(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniformly distributed over the mesh surface (area-weighted)."""
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    tri = rng.choice(len(area), size=n, p=area / area.sum())
    u, v = rng.random((2, n))
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    return a[tri] + u[:, None] * (b[tri] - a[tri]) + v[:, None] * (c[tri] - a[tri])
