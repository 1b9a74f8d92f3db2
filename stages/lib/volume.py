"""Seen free space, and carving it out of a reconstructed solid (mesh's `carved` method).

A camera that saw a point saw through everything between itself and that point: the ray
from the camera's optical centre to any point of the scene it recorded (the dough, the
platform beside it, the table) crosses only air. Poisson closes whatever the cameras did
not see with a smooth guess; on a squeezed dough that guess fills the finger dents and
pockets no camera saw the bottom of, and the space under a bulge that overhangs the
dough's base (the floor is laid to the dough's shadow). Cameras do see through much of
that space, to the far wall of a dent or to the platform under a bulge, so the air they
saw through can be cut out of the solid.

The grid is a voxel grid (`Grid`); `seen_free` marks the voxels the rays cross, each ray
stopping `margin` short of its point (depth noise); `carve` keeps what is inside the solid,
seen free, and not within `keep` of an observed dough point (the surface there is measured,
not guessed); `boundary_samples` turns the carved region's boundary with the remaining
solid into oriented points, which the mesh stage hands to Poisson beside the cloud, as the
floor hands it the unseen base."""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


class Grid:
    """An axis-aligned voxel grid: voxel (i, j, k) is centred at origin + (i, j, k) * step."""

    def __init__(self, low, high, step: float, pad: int = 2):
        self.step = float(step)
        self.origin = np.asarray(low, dtype=np.float64) - pad * self.step
        top = np.asarray(high, dtype=np.float64) + pad * self.step
        self.shape = tuple(int(n) for n in np.ceil((top - self.origin) / self.step).astype(np.int64) + 1)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    def centres(self, flat_index: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) voxel centres, of every voxel in C order or of the given flat indices."""
        if flat_index is None:
            flat_index = np.arange(self.size)
        return np.column_stack(np.unravel_index(flat_index, self.shape)) * self.step + self.origin

    def flat(self, points: np.ndarray) -> np.ndarray:
        """Flat index of the voxel nearest each point; -1 off the grid."""
        ijk = np.rint((np.asarray(points) - self.origin) / self.step).astype(np.int64)
        on = np.all((ijk >= 0) & (ijk < np.asarray(self.shape)), axis=-1)
        out = np.full(len(ijk), -1, dtype=np.int64)
        out[on] = np.ravel_multi_index(tuple(ijk[on].T), self.shape)
        return out


def seen_free(grid: Grid, points: np.ndarray, camera: np.ndarray, viewpoints: np.ndarray, margin: float,
              chunk: int = 2048) -> np.ndarray:
    """Voxels that a ray from a camera to a point it saw crosses, each ray stopped `margin`
    short of its point; points of camera -1 (the floor: seen by none) cast no ray.

    Rays are marched at half a voxel, which marks every voxel a ray passes through the
    middle of; `grow` closes the gaps between neighbouring rays."""
    seen = camera >= 0
    ends = np.asarray(points, dtype=np.float64)[seen]
    starts = np.asarray(viewpoints, dtype=np.float64)[camera[seen]]
    direction = ends - starts
    length = np.linalg.norm(direction, axis=1)
    ok = length > margin
    ends, starts, direction, length = ends[ok], starts[ok], direction[ok], length[ok]
    direction /= length[:, None]
    # Where each ray enters and leaves the grid's box (slab test); rays that miss it cost nothing.
    low = grid.origin - grid.step / 2
    high = grid.origin + (np.asarray(grid.shape) - 0.5) * grid.step
    with np.errstate(divide="ignore", invalid="ignore"):
        t_low, t_high = (low - starts) / direction, (high - starts) / direction
    enter = np.maximum(np.nanmax(np.minimum(t_low, t_high), axis=1), 0.0)
    leave = np.minimum(np.nanmin(np.maximum(t_low, t_high), axis=1), length - margin)
    crosses = leave > enter
    starts, direction, enter, leave = starts[crosses], direction[crosses], enter[crosses], leave[crosses]
    free = np.zeros(grid.size, dtype=bool)
    step = grid.step / 2
    for first in range(0, len(starts), chunk):
        part = slice(first, first + chunk)
        count = int(np.ceil((leave[part] - enter[part]).max() / step)) + 1
        t = enter[part, None] + np.arange(count)[None, :] * step
        inside = t <= leave[part, None]
        samples = starts[part, None, :] + t[..., None] * direction[part, None, :]
        index = grid.flat(samples[inside])
        free[index[index >= 0]] = True
    return free.reshape(grid.shape)


def grow(mask: np.ndarray, distance: float, step: float) -> np.ndarray:
    """`mask` grown by `distance` (Euclidean, in voxel units of `step`)."""
    if distance <= 0 or not mask.any():
        return mask
    return ndimage.distance_transform_edt(~mask) * step <= distance


def carve(grid: Grid, inside: np.ndarray, free: np.ndarray, observed: np.ndarray, keep: float,
          min_volume: float) -> np.ndarray:
    """Voxels to cut from the solid: inside it, seen free, farther than `keep` from every
    observed point, in connected pieces of at least `min_volume` m³ (a lone voxel is noise)."""
    candidate = inside & free
    index = np.flatnonzero(candidate)
    if len(index) and len(observed):
        distance, _ = cKDTree(observed).query(grid.centres(index), distance_upper_bound=keep + 1e-12)
        near = np.zeros(grid.size, dtype=bool)
        near[index[distance <= keep]] = True
        candidate &= ~near.reshape(grid.shape)
    labels, count = ndimage.label(candidate)
    if count == 0:
        return candidate
    voxels = np.bincount(labels.ravel(), minlength=count + 1)[1:]
    big = np.flatnonzero(voxels * grid.step**3 >= min_volume) + 1
    return np.isin(labels, big)


def boundary_samples(grid: Grid, solid: np.ndarray, carved: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Oriented points on the faces between solid and carved voxels, normals towards the
    carved side (out of the solid), thinned to one point per `spacing` cell (the cloud's
    density) with the cell's mean position and normal."""
    points, normals = [], []
    for axis in range(3):
        for sign in (1, -1):
            neighbour = np.zeros_like(carved)
            src = [slice(None)] * 3
            dst = [slice(None)] * 3
            if sign == 1:
                dst[axis], src[axis] = slice(0, -1), slice(1, None)
            else:
                dst[axis], src[axis] = slice(1, None), slice(0, -1)
            neighbour[tuple(dst)] = carved[tuple(src)]
            ijk = np.argwhere(solid & neighbour)
            offset = np.zeros(3)
            offset[axis] = sign * 0.5
            points.append((ijk + offset) * grid.step + grid.origin)
            normal = np.zeros((len(ijk), 3))
            normal[:, axis] = sign
            normals.append(normal)
    points, normals = np.vstack(points), np.vstack(normals)
    if len(points) == 0:
        return points, normals
    cells = np.floor((points - grid.origin) / spacing).astype(np.int64)
    _, group = np.unique(cells, axis=0, return_inverse=True)
    group = group.ravel()
    counts = np.bincount(group)
    mean = np.column_stack([np.bincount(group, points[:, k]) for k in range(3)]) / counts[:, None]
    normal = np.column_stack([np.bincount(group, normals[:, k]) for k in range(3)])
    norm = np.linalg.norm(normal, axis=1)
    keep = norm > 1e-9  # opposite faces in one cell cancel: a one-voxel sliver, no direction
    return mean[keep], normal[keep] / norm[keep, None]
