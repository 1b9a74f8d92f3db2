"""Plastic squeeze model on the voxel grid.

Play-Doh barely springs back, so a grasp is modelled as pure displacement:

1. Every dough voxel inside the volume the fingers sweep while closing from the
   open width to the minimum width is removed (n voxels).
2. The same n voxels are added back in the free cells "cheapest" to reach from
   where the material was: cost = distance to the removed voxels
   + 0.5 x how far the cell lies outward of the closed fingers along the closing
   axis (material is pushed inward and escapes up and sideways, not backwards)
   + a smooth, seeded jitter of up to ~0.7 mm that gives the bulges an irregular,
   hand-made look.
   Cells are taken in increasing cost; a cell counts only if it is 6-connected to
   the dough through other new cells (no floating material), so the front grows
   from the dough surface like a rising level.
3. Cells inside the swept volume or outside the grid (below the platform top, off
   the platform) never receive material.

Consequences the tests check: the voxel count, hence the volume, is conserved
exactly (the meshed volume to a fraction of a percent); no dough remains in the
swept finger volume; nothing changes farther than the final cost level (in
practice < 2 cm) from the removed material.  Sticking to the fingers while they
open is not modelled."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .dough import Grid
from .grasps import FINGER_RADIUS, Grasp, finger_region

MARGIN = 0.03  # m: the search box around the removed voxels
OUTWARD_PENALTY = 0.5
JITTER_MM = 0.7


@dataclass(frozen=True)
class SqueezeReport:
    removed: int  # voxels
    reach_mm: float  # the highest cost (mm) at which material was added


def squeeze(grid: Grid, occupancy: np.ndarray, grasp: Grasp, rng: np.random.Generator) -> tuple[np.ndarray, SqueezeReport]:
    occ = occupancy.copy()
    index = np.argwhere(occ)
    q = grasp.to_tcp(grid.points(index))
    removed_idx = index[finger_region(q, grasp.width_open, grasp.width_min)]
    n = len(removed_idx)
    if n == 0:
        return occ, SqueezeReport(0, 0.0)

    pad = int(np.ceil(MARGIN / grid.voxel))
    lo = np.maximum(removed_idx.min(0) - pad, 0)
    hi = np.minimum(removed_idx.max(0) + pad + 1, grid.shape)
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    local = occ[box]  # a view: edits write through to occ
    removed = np.zeros(local.shape, bool)
    removed[tuple((removed_idx - lo).T)] = True
    local &= ~removed

    cells = np.argwhere(np.ones(local.shape, bool))
    q_box = grasp.to_tcp(grid.points(cells + lo))
    swept = finger_region(q_box, grasp.width_open, grasp.width_min).reshape(local.shape)
    closed_axis = grasp.width_min / 2 + FINGER_RADIUS
    outward = np.maximum(np.abs(q_box[:, 1]) - closed_axis, 0).reshape(local.shape) * 1000
    jitter = ndimage.gaussian_filter(rng.standard_normal(local.shape), 2.0)
    jitter *= JITTER_MM / (np.abs(jitter).max() + 1e-12)
    cost = ndimage.distance_transform_edt(~removed, sampling=grid.voxel * 1000) + OUTWARD_PENALTY * outward + jitter
    candidates = ~local & ~swept
    reach = _fill(local, candidates, cost, n)
    return occ, SqueezeReport(n, reach)


def _fill(dough: np.ndarray, candidates: np.ndarray, cost: np.ndarray, n: int) -> float:
    """Add exactly ``n`` candidate cells to ``dough`` (in place), cheapest first,
    each connected to the dough; return the highest cost added.

    Each round takes the cheapest ``length`` candidates, keeps those connected to
    the dough and lengthens the prefix by the shortfall; an overshoot (a cell that
    connects a whole group) is trimmed from the expensive end."""
    flat = np.flatnonzero(candidates)
    order = flat[np.argsort(cost.ravel()[flat], kind="stable")]
    length, count = 0, 0
    while count != n:
        length += max(n - count, 0)
        if length > len(order):
            raise RuntimeError("squeeze: no room left around the fingers for the displaced dough")
        added = np.zeros(dough.shape, bool)
        added.ravel()[order[:length]] = True
        added = _attached(added, dough)
        if added.sum() > n:
            chosen = np.flatnonzero(added)
            added.ravel()[chosen[np.argsort(cost.ravel()[chosen], kind="stable")[n:]]] = False
            added = _attached(added, dough)
        count = int(added.sum())
    dough |= added
    return float(cost[added].max())


def _attached(added: np.ndarray, dough: np.ndarray) -> np.ndarray:
    """The cells of ``added`` 6-connected to ``dough`` through ``added``."""
    labels, _ = ndimage.label(added | dough)
    attached = np.unique(labels[dough])
    return added & np.isin(labels, attached[attached > 0])
