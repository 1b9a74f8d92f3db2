"""Plastic squeeze model on the voxel grid.

Play-Doh barely springs back, so a grasp is modelled as pure displacement:

1. Every dough voxel inside the volume the fingers sweep while closing from the
   open width to the minimum width (inflated by half a voxel) is removed (n voxels).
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
open is not modelled.

A squeeze can fail (``SqueezeError``): the search box has too few free cells, or
the fill does not settle (trimming the cheapest connected cells to exactly n can
cut off cheap cells that hang on a trimmed expensive one; lengthening the prefix
only adds cells that are trimmed again, so the shortfall never closes).  Such a
grasp cannot be simulated; ``sample_and_squeeze`` redraws it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .dough import Grid
from .geometry import transform_points
from .grasps import FINGER_RADIUS, TIP_Z, TOP_Z, Grasp, finger_region, sample_grasp

MARGIN = 0.025  # m: the search box around the swept volume; material never moves farther
OUTWARD_PENALTY = 0.5
JITTER_MM = 0.7
# The fill settles in <= 6 rounds on every squeeze of seeds 0-99; one that has not
# settled by then is stuck (see the module docstring), each round costs ~50 ms.
MAX_FILL_ROUNDS = 30
MAX_REDRAWS = 20  # grasps redrawn in a row before sample_and_squeeze gives up


class SqueezeError(RuntimeError):
    """The squeeze cannot place the displaced dough: the grasp cannot be simulated."""


@dataclass(frozen=True)
class SqueezeReport:
    removed: int  # voxels
    reach_mm: float  # the highest cost (mm) at which material was added


def squeeze(grid: Grid, occupancy: np.ndarray, grasp: Grasp, rng: np.random.Generator) -> tuple[np.ndarray, SqueezeReport]:
    """The dough after ``grasp``; ``occupancy`` is not modified."""
    occ = occupancy.copy()
    box = _search_box(grid, grasp)
    local = occ[box]  # a view: edits write through to occ
    q = _tcp_coordinates(grid, box, grasp)
    # Inflated by half a voxel so the surface meshed from the voxels, not just the
    # voxel centres, stays out of the fingers.
    swept = finger_region(q, grasp.width_open, grasp.width_min, clearance=grid.voxel / 2)
    removed = local & swept
    n = int(removed.sum())
    if n == 0:
        return occ, SqueezeReport(0, 0.0)
    local &= ~removed

    closed_axis = grasp.width_min / 2 + FINGER_RADIUS
    outward_mm = np.maximum(np.abs(q[..., 1]) - closed_axis, 0) * 1000
    jitter = ndimage.gaussian_filter(rng.standard_normal(local.shape, dtype=np.float32), 2.0)
    jitter *= JITTER_MM / (np.abs(jitter).max() + 1e-12)
    cost = ndimage.distance_transform_edt(~removed, sampling=grid.voxel * 1000) + OUTWARD_PENALTY * outward_mm + jitter
    reach = _fill(local, ~local & ~swept & (cost < MARGIN * 1000), cost, n)
    return occ, SqueezeReport(n, reach)


def sample_and_squeeze(grid: Grid, occupancy: np.ndarray, rng: np.random.Generator,
                       redraws: int = MAX_REDRAWS) -> tuple[Grasp, np.ndarray, SqueezeReport, int]:
    """A grasp sampled on ``occupancy``, the dough after it, its report and how many
    grasps were redrawn because their squeeze failed (``SqueezeError``).

    Every draw and every squeeze takes its numbers from ``rng`` in turn, so the
    result is a pure function of the generator's state, and when the first grasp
    can be squeezed it consumes exactly what ``sample_grasp`` + ``squeeze`` would.
    After ``redraws`` redraws it raises ``SqueezeError``."""
    for attempt in range(redraws + 1):
        grasp = sample_grasp(grid, occupancy, rng)
        try:
            after, report = squeeze(grid, occupancy, grasp, rng)
        except SqueezeError as error:
            last = error
            continue
        return grasp, after, report, attempt
    raise SqueezeError(f"no simulable grasp in {redraws + 1} draws; the last failed with: {last}")


def _search_box(grid: Grid, grasp: Grasp) -> tuple[slice, slice, slice]:
    """Grid index box around the swept finger volume, grown by MARGIN."""
    extent_y = grasp.width_open / 2 + 2 * FINGER_RADIUS
    corners = np.array([[x, y, z] for x in (-FINGER_RADIUS, FINGER_RADIUS) for y in (-extent_y, extent_y) for z in (TOP_Z, TIP_Z)])
    world = transform_points(grasp.T_base_tcp, corners)
    lo = np.floor((world.min(0) - MARGIN - grid.origin) / grid.voxel).astype(int)
    hi = np.ceil((world.max(0) + MARGIN - grid.origin) / grid.voxel).astype(int)
    lo, hi = np.clip(lo, 0, grid.shape), np.clip(hi, 0, grid.shape)
    return tuple(slice(a, b) for a, b in zip(lo, hi))


def _tcp_coordinates(grid: Grid, box: tuple[slice, slice, slice], grasp: Grasp) -> np.ndarray:
    """TCP-frame coordinates of the voxel centres in ``box``, shape (nx, ny, nz, 3).
    Voxel centres are affine in the index, so this is a sum of three broadcasts."""
    R, t = grasp.T_base_tcp[:3, :3], grasp.T_base_tcp[:3, 3]
    x, y, z = (grid.centres(a)[box[a]] for a in range(3))
    # q = R^T (p - t), written for row vectors: p @ R - t @ R
    q = np.broadcast_to(-t @ R, (len(x), len(y), len(z), 3)).copy()
    q += x[:, None, None, None] * R[0]
    q += y[None, :, None, None] * R[1]
    q += z[None, None, :, None] * R[2]
    return q


def _fill(dough: np.ndarray, candidates: np.ndarray, cost: np.ndarray, n: int) -> float:
    """Add exactly ``n`` candidate cells to ``dough`` (in place), cheapest first,
    each connected to the dough; return the highest cost added.

    Each round takes the cheapest ``length`` candidates, keeps those connected to
    the dough and lengthens the prefix by the shortfall; an overshoot (a cell that
    connects a whole group) is trimmed from the expensive end.  Raises
    ``SqueezeError`` when the candidates run out or after MAX_FILL_ROUNDS rounds."""
    flat = np.flatnonzero(candidates)
    order = flat[np.argsort(cost.ravel()[flat], kind="stable")]
    length, count, rounds = 0, 0, 0
    while count != n:
        if rounds == MAX_FILL_ROUNDS:
            raise SqueezeError(f"squeeze: the displaced dough ({n} voxels) did not settle connected to the rest "
                               f"in {rounds} rounds ({count} placed)")
        rounds += 1
        length += max(n - count, 0)
        if length > len(order):
            raise SqueezeError("squeeze: no room left around the fingers for the displaced dough")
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
