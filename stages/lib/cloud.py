"""What the point-cloud stages share: the artifact layout,
subsetting that keeps the per-point arrays together, and the too-few-points failure.

A cloud artifact holds `points` (N,3) float32 metres in the robot base frame and,
until FPS, `colors` (N,3) uint8 RGB and `camera` (N,) int16 camera index; a cloud merged
from cameras also holds `viewpoints` (C,3) float32, each camera's optical centre in the base
frame, indexed by `camera` (it orients the surface normals for meshing). `camera` and
`viewpoints` survive FPS and the floor, whose points have camera -1."""

import numpy as np
from scipy.spatial import cKDTree

from doughbuild.stage import StageError

PER_POINT = ("points", "colors", "camera")
PER_CLOUD = ("viewpoints",)  # carried unchanged by any subset


def points_of(artifact: dict) -> np.ndarray:
    """The artifact's (N,3) points, checked, as stored (no copy)."""
    if "points" not in artifact:
        raise StageError(f"input has no 'points' array (has {sorted(k for k in artifact if k != 'attrs')})")
    points = np.asarray(artifact["points"])
    if points.ndim != 2 or points.shape[1] != 3:
        raise StageError(f"'points' must be (N,3), got {points.shape}")
    return points


def subset(artifact: dict, keep: np.ndarray) -> dict:
    """The per-point arrays of `artifact` restricted to `keep` (mask or indices), in order,
    and its per-cloud arrays as they are."""
    out = {name: np.ascontiguousarray(artifact[name][keep]) for name in PER_POINT if name in artifact}
    out.update({name: np.asarray(artifact[name]) for name in PER_CLOUD if name in artifact})
    return out


def cameras(artifact: dict, keep=slice(None), unseen: int = 0) -> dict:
    """`camera` restricted to `keep` with `unseen` points of camera -1 appended (points no
    camera saw, like the floor), plus the per-cloud arrays; {} unless the artifact says which
    camera saw each point (has both `camera` and `viewpoints`). FPS and floor carry them on."""
    if "camera" not in artifact or "viewpoints" not in artifact:
        return {}
    camera = np.asarray(artifact["camera"], dtype=np.int16)[keep]
    return {"camera": np.concatenate([camera, np.full(unseen, -1, dtype=np.int16)]),
            **{name: np.asarray(artifact[name]) for name in PER_CLOUD if name in artifact}}


def cloud_arrays(points: np.ndarray, colors: np.ndarray, camera: np.ndarray,
                 viewpoints: np.ndarray | None = None) -> dict:
    """The canonical dtypes of a cloud artifact."""
    out = {
        "points": np.ascontiguousarray(points, dtype=np.float32),
        "colors": np.ascontiguousarray(colors, dtype=np.uint8),
        "camera": np.ascontiguousarray(camera, dtype=np.int16),
    }
    if viewpoints is not None:
        out["viewpoints"] = np.ascontiguousarray(viewpoints, dtype=np.float32).reshape(-1, 3)
    return out


def require(kept: int, total: int, need: int) -> None:
    """Fail the state when a step leaves fewer points than the next steps need."""
    if kept < need:
        raise StageError(f"{kept} of {total} points kept, need ≥ {need}")


def open3d():
    """Open3D, imported where a stage first runs it. Importing it (and trimesh) at module level
    cost every planning command ~1.1 s: the planner imports each stage module for its
    parameter model, though it never runs one."""
    import open3d

    return open3d


def o3d_cloud(points: np.ndarray) -> "open3d.geometry.PointCloud":  # noqa: F821
    o3d = open3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def surface_spacing(points: np.ndarray, k: int = 8, tree: cKDTree | None = None) -> float:
    """1/sqrt(points per area) of a surface cloud, from the radius holding k neighbours.

    Unlike the nearest-neighbour distance this reads the same for random and for evenly
    (FPS) sampled surfaces, so a lattice at this spacing matches the surface's density."""
    distances, _ = (tree if tree is not None else cKDTree(points)).query(points, k=k + 1)
    return float(np.median(distances[:, k]) * np.sqrt(np.pi / k))


def plane_offsets(points: np.ndarray, k: int, tree: cKDTree | None = None, chunk: int = 50_000) -> np.ndarray:
    """Each point's distance from the least-squares plane through its k nearest other points.

    On a surface cloud a point on the surface lies in its neighbours' plane up to the depth
    noise; an isolated stray point (a flying pixel beside a silhouette edge) lies off it by
    about its distance from the surface, however sparse the cloud around it."""
    points = np.asarray(points, dtype=np.float64)
    k = min(k, len(points) - 1)
    if k < 3:
        return np.zeros(len(points))
    _, near = (tree if tree is not None else cKDTree(points)).query(points, k=k + 1)
    out = np.empty(len(points))
    for first in range(0, len(points), chunk):
        part = slice(first, first + chunk)
        neighbours = points[near[part, 1:]]  # column 0 is the point itself
        centre = neighbours.mean(axis=1)
        spread = neighbours - centre[:, None]
        _, vectors = np.linalg.eigh(spread.transpose(0, 2, 1) @ spread)
        out[part] = np.abs(np.einsum("ni,ni->n", points[part] - centre, vectors[:, :, 0]))
    return out


def disk(radius_cells: float) -> np.ndarray:
    """A disk-shaped structuring element for grid morphology."""
    r = int(np.ceil(radius_cells))
    i, j = np.mgrid[-r : r + 1, -r : r + 1]
    return i**2 + j**2 <= radius_cells**2


def grid_cells(xy: np.ndarray, origin: np.ndarray, resolution: float) -> np.ndarray:
    return np.floor((xy - origin) / resolution).astype(np.int64)


def in_footprint(footprint: np.ndarray, origin: np.ndarray, resolution: float, xy: np.ndarray) -> np.ndarray:
    """Whether each (x, y) falls in an occupied cell of a footprint grid (off the grid: no).

    Cell (i, j) covers x in origin[0] + [i, i+1)·resolution, y in origin[1] + [j, j+1)·resolution."""
    ij = grid_cells(xy, origin, resolution)
    on_grid = np.all((ij >= 0) & (ij < footprint.shape), axis=1)
    hit = np.zeros(len(xy), dtype=bool)
    hit[on_grid] = footprint[ij[on_grid, 0], ij[on_grid, 1]]
    return hit
