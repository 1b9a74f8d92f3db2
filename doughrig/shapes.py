"""Hand-made initial dough shapes.

Each shape is a 2-D outline (a signed distance function, mm, negative inside),
extruded to a height of 2.8-3.8 cm with a rounded top edge (6 mm fillet) and a
slightly rounded bottom edge (2 mm), then scaled in the plane so the voxelised
volume is ``TARGET_VOLUME`` (130 cm^3, i.e. 168 g of Play-Doh).  Outlines are
unions of rounded boxes, discs, an ellipse, an arc and a polygon, joined with a
smooth minimum so inner corners are rounded too, the way hands leave them.

The dough is placed with a random yaw so that the mounting rod lies inside it
(the dough is pushed onto the rod) and the whole shape stays at least 12 mm
inside the platform."""

from __future__ import annotations

from typing import Callable

import numpy as np

from .dough import Grid
from .spec import PLATFORM

TARGET_VOLUME = 130e-6  # m^3
TOP_FILLET_MM = 6.0
BOTTOM_FILLET_MM = 2.0
EDGE_MARGIN_MM = 12
ROD_CLEARANCE_MM = 6.0  # the rod must be at least this deep inside the outline

Sdf2d = Callable[[np.ndarray], np.ndarray]  # (N, 2) mm -> (N,) mm


def rounded_box(center, half_size, radius: float = 6.0) -> Sdf2d:
    c, b = np.asarray(center, float), np.asarray(half_size, float)

    def sdf(p):
        q = np.abs(p - c) - b + radius
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0) - radius

    return sdf


def disc(center, radius: float) -> Sdf2d:
    c = np.asarray(center, float)
    return lambda p: np.linalg.norm(p - c, axis=1) - radius


def ellipse(center, a: float, b: float) -> Sdf2d:
    """Approximate distance (exact zero level), good enough for a 6 mm fillet."""
    c = np.asarray(center, float)
    return lambda p: (np.linalg.norm((p - c) / [a, b], axis=1) - 1) * min(a, b)


def arc(radius: float, half_thickness: float, aperture: float) -> Sdf2d:
    """A ring segment with round ends, symmetric about +y, spanning +-aperture (rad)."""
    sc = np.array([np.sin(aperture), np.cos(aperture)])

    def sdf(p):
        p = np.column_stack([np.abs(p[:, 0]), p[:, 1]])
        cap = sc[1] * p[:, 0] > sc[0] * p[:, 1]
        return np.where(cap, np.linalg.norm(p - sc * radius, axis=1), np.abs(np.linalg.norm(p, axis=1) - radius)) - half_thickness

    return sdf


def polygon(vertices) -> Sdf2d:
    v = np.asarray(vertices, float)
    e = np.roll(v, -1, axis=0) - v

    def sdf(p):
        w = p[:, None, :] - v[None]  # (N, E, 2)
        t = np.clip((w * e).sum(-1) / (e * e).sum(-1), 0, 1)
        dist = np.linalg.norm(w - t[..., None] * e, axis=-1).min(1)
        # even-odd rule: count edges crossed by a ray towards +x
        crosses = ((v[None, :, 1] > p[:, None, 1]) != (np.roll(v, -1, 0)[None, :, 1] > p[:, None, 1])) & (
            p[:, None, 0] < v[None, :, 0] + e[None, :, 0] * (p[:, None, 1] - v[None, :, 1]) / (e[None, :, 1] + 1e-12)
        )
        return np.where(crosses.sum(1) % 2 == 1, -dist, dist)

    return sdf


def inflate(part: Sdf2d, radius: float) -> Sdf2d:
    """Grow an outline by ``radius`` mm, which also rounds its convex corners."""
    return lambda p: part(p) - radius


def union(*parts: Sdf2d, k: float = 5.0) -> Sdf2d:
    """Smooth union (polynomial smooth minimum with blend width ``k`` mm)."""

    def sdf(p):
        d = parts[0](p)
        for part in parts[1:]:
            other = part(p)
            h = np.maximum(k - np.abs(d - other), 0) / k
            d = np.minimum(d, other) - h * h * k / 4
        return d

    return sdf


# name -> (outline in nominal mm before scaling, extrusion height mm)
SHAPES: dict[str, tuple[Sdf2d, float]] = {
    "H": (union(rounded_box((-25, 0), (10, 35)), rounded_box((25, 0), (10, 35)), rounded_box((0, 0), (20, 10))), 30),
    "C": (arc(25, 10, np.radians(135)), 32),
    "fish": (union(ellipse((6, 0), 26, 19), inflate(polygon([(-12, 0), (-35, 14), (-29, 0), (-35, -14)]), 2.5)), 34),
    "disc": (disc((0, 0), 32), 36),
    "square": (rounded_box((0, 0), (30, 30), 8), 34),
    "L": (union(rounded_box((-22, 0), (12, 38)), rounded_box((6, -26), (28, 12))), 32),
    "T": (union(rounded_box((0, 26), (38, 12)), rounded_box((0, -8), (12, 30))), 32),
    "cross": (union(rounded_box((0, 0), (40, 12)), rounded_box((0, 0), (12, 40))), 30),
}
SHAPE_NAMES = tuple(SHAPES)


def _height_inset(z_mm: np.ndarray, height: float) -> np.ndarray:
    """How far (mm) the outline is inset at height z: quarter-circle fillets."""
    inset = np.zeros_like(z_mm)
    top = z_mm > height - TOP_FILLET_MM
    dz = z_mm[top] - (height - TOP_FILLET_MM)
    inset[top] = TOP_FILLET_MM - np.sqrt(np.maximum(TOP_FILLET_MM**2 - dz**2, 0))
    bottom = z_mm < BOTTOM_FILLET_MM
    dz = BOTTOM_FILLET_MM - z_mm[bottom]
    inset[bottom] = BOTTOM_FILLET_MM - np.sqrt(np.maximum(BOTTOM_FILLET_MM**2 - dz**2, 0))
    inset[z_mm > height] = np.inf
    return inset


def _occupancy(grid: Grid, sdf_world_mm: np.ndarray, height: float) -> np.ndarray:
    z_mm = (grid.centres(2) - PLATFORM["top_z"]) * 1000
    return sdf_world_mm[:, :, None] <= -_height_inset(z_mm, height)[None, None, :]


def make_shape(name: str, grid: Grid, rng: np.random.Generator) -> np.ndarray:
    """Occupancy grid of shape ``name`` with ~TARGET_VOLUME, random yaw, on the rod."""
    sdf, nominal_height = SHAPES[name]
    height = nominal_height + rng.uniform(-2, 2)
    x, y = np.meshgrid(grid.centres(0), grid.centres(1), indexing="ij")
    xy_mm = (np.column_stack([x.ravel(), y.ravel()]) - PLATFORM["center_xy"]) * 1000

    scale = _scale_for_volume(sdf, height, xy_mm, grid, TARGET_VOLUME / grid.voxel**3)
    # Candidate anchors (shape-frame points that will sit on the rod): deep inside
    # the outline and among the quarter nearest to its area centroid.
    local = xy_mm / scale
    d = sdf(local) * scale
    inside = local[d <= -ROD_CLEARANCE_MM]
    centroid = local[d <= 0].mean(0)
    anchors = inside[np.argsort(np.linalg.norm(inside - centroid, axis=1))[: max(1, len(inside) // 4)]]
    for _ in range(100):
        yaw = rng.uniform(0, 2 * np.pi)
        c, s = np.cos(yaw), np.sin(yaw)
        R = np.array([[c, -s], [s, c]])
        anchor = anchors[rng.integers(len(anchors))]
        # world point p <-> shape point u = R^T p / scale + anchor (rows: p @ R = R^T p)
        sdf_world = sdf(xy_mm @ R / scale + anchor) * scale
        occupancy = _occupancy(grid, sdf_world.reshape(x.shape), height)
        footprint = np.argwhere(occupancy.any(2))
        m = round(EDGE_MARGIN_MM / (grid.voxel * 1000))
        if footprint.min() >= m and (footprint.max(0) < np.array(grid.shape[:2]) - m).all():
            return occupancy
    raise ValueError(f"shape {name!r} does not fit on the platform with its rod inside; shrink it in SHAPES")


def _scale_for_volume(sdf: Sdf2d, height: float, local_mm: np.ndarray, grid: Grid, target_voxels: float) -> float:
    """In-plane scale giving ``target_voxels``; the fillets do not scale, so iterate."""
    scale = 1.0
    shape2d = (grid.shape[0], grid.shape[1])
    for _ in range(4):
        voxels = _occupancy(grid, (sdf(local_mm / scale) * scale).reshape(shape2d), height).sum()
        scale *= np.sqrt(target_voxels / voxels)
    return scale
