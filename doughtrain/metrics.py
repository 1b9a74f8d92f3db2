"""Per-transition metrics of a predicted cloud against the true next state, and the shape
estimators behind the volume and IoU figures. Everything here is numpy/scipy in float64
and in metres; evaluate.py converts to the table's units.

    chamfer        mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2 (the project's convention)
    local_chamfer  the same sums restricted to the points (of either cloud) within
                   `radius` of the swept finger volume; neighbours are searched in the
                   whole other cloud
    emd            mean squared distance under the exact optimal one-to-one matching
                   (clouds of one size; scipy's linear_sum_assignment)
    BallShape      the solid a cloud of interior samples stands for, on a voxel grid: balls of
                   radius 0.5 x the sampling's nearest-neighbour spacing around the points,
                   closed by 0.6 x the spacing and hole-filled; a volume and an occupancy
                   to compare with the true mesh (on the simulated rig's measured clouds its
                   volume, scaled by one factor fitted on training states, is within ~1 %
                   of the truth, std over states)
    AlphaShape     the union of the Delaunay tetrahedra whose circumradius is below alpha
                   (kept for comparison: large alphas fill the letters' concavities)
    paired_bootstrap  percentile CI of a mean paired difference, resampling whole
                   episodes (transitions of one episode are not independent)
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import Delaunay, cKDTree

from .errors import DatasetError


def _nn_sq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared distance from every point of a to its nearest point of b."""
    if len(a) == 0:
        return np.zeros(0)
    if len(b) == 0:
        return np.full(len(a), np.nan)
    return cKDTree(b).query(a, k=1)[0] ** 2


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(_nn_sq(a, b).mean() + _nn_sq(b, a).mean())


def local_chamfer(a: np.ndarray, b: np.ndarray, near_a: np.ndarray, near_b: np.ndarray) -> float:
    """Chamfer over the points flagged near the gripper (near_a of a, near_b of b); a side
    with no flagged point contributes 0."""
    da = _nn_sq(a[near_a], b)
    db = _nn_sq(b[near_b], a)
    return float((da.mean() if len(da) else 0.0) + (db.mean() if len(db) else 0.0))


def emd(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape != b.shape:
        return float("nan")
    d = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    r, c = linear_sum_assignment(d)
    return float(d[r, c].mean())


def median_spacing(clouds: np.ndarray) -> float:
    """Median nearest-neighbour distance over a stack of clouds (K, N, 3)."""
    return float(np.median(np.concatenate([cKDTree(c).query(c, k=2)[0][:, 1] for c in clouds])))


class AlphaShape:
    """Tetrahedra of the Delaunay triangulation with circumradius < alpha."""

    def __init__(self, points: np.ndarray, alpha: float):
        self.tri = Delaunay(np.asarray(points, np.float64))
        p = self.tri.points[self.tri.simplices]                         # (T,4,3)
        a, rest = p[:, 0], p[:, 1:] - p[:, :1]                          # edges from vertex 0
        vol6 = np.linalg.det(rest)
        # circumcentre c - a solves 2 rest (c - a) = |rest|^2
        with np.errstate(divide="ignore", invalid="ignore"):
            rhs = (rest ** 2).sum(-1)
            ok = np.abs(vol6) > 1e-18
            centre = np.zeros_like(a)
            centre[ok] = np.linalg.solve(2 * rest[ok], rhs[ok][..., None])[..., 0]
            radius = np.where(ok, np.linalg.norm(centre, axis=-1), np.inf)
        self.keep = radius < alpha
        self.volume = float(np.abs(vol6[self.keep]).sum() / 6)
        self._inverse = None

    def contains(self, q: np.ndarray, candidates: int = 48) -> np.ndarray:
        """Inside any kept tetrahedron: barycentric tests against the `candidates` kept
        tetrahedra with the nearest centroids (a kept tetrahedron is small, radius < alpha;
        scipy's find_simplex walk is ~100x slower here)."""
        keep = np.flatnonzero(self.keep)
        if len(keep) == 0:
            return np.zeros(len(q), bool)
        if self._inverse is None:                     # barycentric maps of the kept tetrahedra
            v = self.tri.points[self.tri.simplices[keep]]                # (K,4,3)
            self._inverse = np.linalg.inv(np.transpose(v[:, :3] - v[:, 3:], (0, 2, 1)))
            self._origin, self._tree = v[:, 3], cKDTree(v.mean(1))
        k = min(candidates, len(keep))
        _, near = self._tree.query(q, k=k)
        near = near.reshape(len(q), k)
        b = (self._inverse[near] @ (q[:, None, :] - self._origin[near])[..., None])[..., 0]
        bary = np.concatenate([b, 1 - b.sum(-1, keepdims=True)], -1)
        return (bary >= -1e-12).all(-1).any(-1)


class Grid:
    """A voxel grid: centres origin + (i, j, k) * voxel."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, voxel: float):
        self.voxel = float(voxel)
        self.origin = np.asarray(lo, np.float64)
        self.shape = tuple(int(n) for n in np.ceil((np.asarray(hi) - self.origin) / voxel) + 1)

    def centres(self) -> np.ndarray:
        axes = [self.origin[a] + self.voxel * np.arange(n) for a, n in enumerate(self.shape)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def ball_shape(points: np.ndarray, spacing: float, grid: Grid, closing: float = 0.6) -> np.ndarray:
    """(grid.shape) occupancy of the BallShape of a cloud whose nearest-neighbour spacing
    is `spacing`: balls of radius spacing / 2, a Euclidean closing by `closing` x spacing
    that bridges the gaps between neighbouring balls, then the enclosed holes filled."""
    from scipy import ndimage
    radius, c = 0.5 * spacing, closing * spacing
    pad = int(np.ceil(c / grid.voxel)) + 1
    d, _ = cKDTree(points).query(grid.centres(), k=1, distance_upper_bound=radius)
    occ = np.pad((d <= radius).reshape(grid.shape), pad)
    grown = ndimage.distance_transform_edt(~occ, sampling=grid.voxel) <= c
    closed = ndimage.distance_transform_edt(grown, sampling=grid.voxel) > c
    closed = closed[tuple(slice(pad, -pad) for _ in range(3))]
    return ndimage.binary_fill_holes(closed | (d <= radius).reshape(grid.shape))


def voxel_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = (a | b).sum()
    return float((a & b).sum() / union) if union else float("nan")


def mesh_contains(vertices: np.ndarray, faces: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Inside test of a closed triangle mesh by generalized winding number (> 0.5)."""
    import point_cloud_utils as pcu
    w = pcu.triangle_soup_fast_winding_number(np.ascontiguousarray(vertices, np.float64),
                                              np.ascontiguousarray(faces, np.int64),
                                              np.ascontiguousarray(q, np.float64))
    return np.asarray(w) > 0.5


def iou(shape: AlphaShape, inside_truth: np.ndarray, q: np.ndarray) -> float:
    mine = shape.contains(q)
    union = (mine | inside_truth).sum()
    return float((mine & inside_truth).sum() / union) if union else float("nan")


def paired_bootstrap(diff: np.ndarray, groups: np.ndarray, n: int = 2000, seed: int = 0,
                     level: float = 0.95) -> tuple[float, float]:
    """CI of mean(diff) by resampling whole groups (episodes) with replacement."""
    diff, groups = np.asarray(diff, np.float64), np.asarray(groups)
    if len(diff) == 0:
        return float("nan"), float("nan")
    ids, inv = np.unique(groups, return_inverse=True)
    sums = np.bincount(inv, diff, len(ids))
    counts = np.bincount(inv, None, len(ids))
    rng = np.random.default_rng(seed)
    pick = rng.integers(len(ids), size=(n, len(ids)))
    means = sums[pick].sum(1) / counts[pick].sum(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


class GroundTruth:
    """The simulator's per-episode ground truth (`ground_truth/<episode>.npz`): true
    volume and closed surface mesh per state. Read directly (doughtrain never imports
    the simulator)."""

    def __init__(self, folder):
        from pathlib import Path
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DatasetError(f"--ground-truth {self.folder}: not a folder (expected the simulator's "
                               "ground_truth/ with one <episode>.npz per episode)")
        self._cache: dict[str, dict] = {}

    def _episode(self, episode: str) -> dict:
        if episode not in self._cache:
            f = self.folder / f"{episode}.npz"
            if not f.is_file():
                raise DatasetError(f"ground truth {f} is missing (episode {episode} of the dataset)")
            with np.load(f) as z:
                self._cache[episode] = {k: z[k] for k in z.files if k == "volume" or k.startswith("mesh_")}
        return self._cache[episode]

    def volume(self, episode: str, state: int) -> float:
        v = self._episode(episode)["volume"]
        if state >= len(v):
            raise DatasetError(f"ground truth of {episode} has {len(v)} states; state {state} is missing")
        return float(v[state])

    def mesh(self, episode: str, state: int) -> tuple[np.ndarray, np.ndarray]:
        e = self._episode(episode)
        key = f"mesh_vertices_{state}"
        if key not in e:
            raise DatasetError(f"ground truth of {episode} lacks {key}")
        return e[key], e[f"mesh_faces_{state}"]
