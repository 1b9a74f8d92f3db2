"""Point-to-plane ICP in numpy on scipy's kd-tree, with Tikhonov-damped Gauss-Newton steps.

Not Open3D's: Open3D sums its normal equations across OpenMP threads in completion order,
so its results can differ in the last bits from run to run, and outputs must be
bit-identical."""

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from stages.lib.cloud import o3d_cloud, open3d
from stages.lib.depth import transform

COMPATIBLE = np.cos(np.radians(30))  # |cos| of the largest angle between paired normals
MAX_TURN = np.radians(0.5)  # largest rotation of one ICP iteration
SCREEN_ITERATIONS = 10  # ICP iterations per cut-off when screening starts or placements


class Registration(NamedTuple):
    transform: np.ndarray
    fitness: float
    rmse: float


def rotation(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation by |omega| radians about omega."""
    angle = np.linalg.norm(omega)
    if angle < 1e-15:
        return np.eye(3)
    k = omega / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def damped(jtj: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """Normal equations with a little Tikhonov damping, scaled per block (rotation, translation).

    Views that overlap only on a plane leave in-plane motion unconstrained; undamped,
    noise then drives huge steps along those directions instead of none."""
    out = jtj.copy()
    out[:3, :3] += damping * np.trace(jtj[:3, :3]) / 3 * np.eye(3)
    out[3:, 3:] += damping * np.trace(jtj[3:, 3:]) / 3 * np.eye(3)
    return out


def icp(source, source_normals, target, target_normals, init, distances, iterations, spacing,
        tree=None, prior=None) -> Registration:
    """Point-to-plane ICP of source onto target, coarse to fine over the distance cut-offs.

    The coarse cut-offs solve for translation only: at the block, a camera's small turn
    error shows as a shift, and letting wrong early pairs turn the view can lock it into
    a minimum degrees away; the finest cut-off solves for all six degrees of freedom.

    Views overlap only partly, and two kinds of pair bias the fit there, so both are
    dropped: pairs whose normals differ by more than 30° (a wall point matched to the
    other view's top face), and pairs whose offset along the surface exceeds the target's
    point spacing, or half the cut-off while that is larger (a point beyond the edge of
    the other view, pulled towards that edge). `tree`, the target's kd-tree, saves
    rebuilding it for repeated registrations to one target. `prior(current, center)`
    returns more normal equations (J'J, J'b about `center`) to add at every iteration:
    the platform's constraints on the same camera."""
    tree = cKDTree(target) if tree is None else tree
    current = init.copy()
    for cutoff in distances:
        for _ in range(iterations):
            moved = transform(current, source)
            dist, idx = tree.query(moved, distance_upper_bound=cutoff)
            hit = np.flatnonzero(np.isfinite(dist))
            turned = source_normals[hit] @ current[:3, :3].T
            hit = hit[np.abs(np.einsum("ij,ij->i", turned, target_normals[idx[hit]])) > COMPATIBLE]
            along = np.einsum("ij,ij->i", target[idx[hit]] - moved[hit], target_normals[idx[hit]])
            hit = hit[dist[hit] ** 2 - along**2 < max(spacing, cutoff / 2) ** 2]
            if len(hit) < 6:
                break
            p, q, n = moved[hit], target[idx[hit]], target_normals[idx[hit]]
            # Linearise about the source centroid: rotations about a far origin (the robot
            # base) would couple with translation and condition the 6x6 system badly.
            center = p.mean(axis=0)
            jtj, jtb = normal_equations(p, n, np.einsum("ij,ij->i", q - p, n), center)
            if prior is not None:
                more = prior(current, center)
                jtj, jtb = jtj + more[0], jtb + more[1]
            jtj = damped(jtj)
            x = np.zeros(6)
            if cutoff == distances[-1]:
                x = np.linalg.solve(jtj, jtb)
            else:
                x[3:] = np.linalg.solve(jtj[3:, 3:], jtb[3:])
            # A trust region: wrong pairs early on can ask for a big turn that no later
            # iteration undoes; small steps let the pairs improve first.
            turn, shift = np.linalg.norm(x[:3]), np.linalg.norm(x[3:])
            x *= min(1.0, MAX_TURN / max(turn, 1e-15), cutoff / 2 / max(shift, 1e-15))
            current = step_transform(x, center) @ current
            if np.linalg.norm(x) < 1e-7:  # 0.1 µm, 0.1 µrad
                break
    return score(tree, source, current, distances[-1])


def normal_equations(points, normals, b, center) -> tuple[np.ndarray, np.ndarray]:
    """J'J and J'b of point-to-plane residuals: moving `points` by a small turn omega about
    `center` and a shift t changes their distance along `normals` by (p - c) x n . omega +
    n . t, which should equal b."""
    a = np.hstack([np.cross(points - center, normals), normals])
    return np.einsum("ni,nj->ij", a, a), np.einsum("ni,n->i", a, b)


def step_transform(x: np.ndarray, center: np.ndarray) -> np.ndarray:
    """The rigid transform of a Gauss-Newton step: turn x[:3] about `center`, shift x[3:]."""
    step = np.eye(4)
    step[:3, :3] = rotation(x[:3])
    step[:3, 3] = center + x[3:] - step[:3, :3] @ center
    return step


def score(tree: cKDTree, source: np.ndarray, t: np.ndarray, cutoff: float) -> Registration:
    """Fitness (share of source points with a target point within cutoff) and their RMSE."""
    dist, _ = tree.query(transform(t, source), distance_upper_bound=cutoff)
    hit = np.isfinite(dist)
    rmse = float(np.sqrt(np.mean(dist[hit] ** 2))) if hit.any() else None
    return Registration(t, float(hit.mean()), rmse)


def normals(points: np.ndarray, radius: float) -> np.ndarray:
    pcd = o3d_cloud(points)
    pcd.estimate_normals(open3d().geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return np.asarray(pcd.normals)
