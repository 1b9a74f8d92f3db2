"""Estimate the dough's unseen bottom (thesis 4.1.4, figs. 4.1g and 4.2): project the
surface onto the platform plane like a shadow, fill that shadow into a footprint, and
cover the footprint with floor points as dense as the surface, so meshing sees a closed
shell instead of a cloud with a hole where the dough meets the platform.

The footprint is an occupancy grid: the projected points marked on a fine grid, then a
morphological closing bridges the gaps between neighbouring projections. Projected points
alone would leave a sparse, hole-riddled floor. The grid's layout is `in_footprint`'s.

The shadow is larger than the dough's base: a squeezed dough bulges above the platform, its
bottom edge is rounded and unseen (the cameras lose the lowest 5-15 mm of the sides), and
depth noise spreads the outline. A floor laid to the shadow's edge makes the mesh drop a
vertical wall from the widest bulge, which overestimated the volume by up to 15 % on the
simulated rig. So the floor points cover the footprint shrunk by `inset`, and the mesh
closes the unseen edge between them and the lowest seen points. Where a wall was seen down
to within `wall_band` of the platform, though, it stands on the shadow's edge, and the
inset would round off a base that is there (an unsqueezed dough's straight walls lost
1-2 % of its volume so): the floor bridges the inset band out to such low points (a
morphological closing of the base and them), and no farther: under a cap that overhangs a
stem seen down to the platform, the floor still ends at the stem. `footprint` itself, which `refine` uses, stays the whole shadow.

A finger hole whose bottom no camera saw casts no shadow: its walls project to a ring around
an empty patch, though the dough goes on beneath the fingertips (they stop 2-12 mm above the
platform). Left empty, the patch gets no floor, the mesh opens the hole down to the platform
and refine trims the dough under it (a state of the simulated rig lost 4 cm³ so). Enclosed
holes up to `fill_holes` are therefore part of the footprint; a hole pierced to the platform
is seen through, and mesh's `carved` cuts it out again."""

import numpy as np
from pydantic import Field
from scipy import ndimage

from doughbuild.stage import StageParams
from stages.lib.platform import Platform
from stages.lib.cloud import cameras, disk, grid_cells, in_footprint, points_of, surface_spacing
from doughbuild.stage import StageError


class FloorParams(StageParams):
    platform: Platform = Field(Platform(), description="the platform (pipeline.yaml shared.platform); the floor lies on its top")
    resolution: float = Field(0.0005, gt=0, description="footprint grid cell, m")
    closing_radius: float | None = Field(
        None, gt=0, description="closing radius that bridges gaps between projected points, m; None: the point spacing"
    )
    spacing: float | None = Field(
        None, gt=0, description="floor point spacing, m; None: matched to the surface's point density"
    )
    fill_holes: float = Field(
        0.0008, ge=0,
        description="fill enclosed holes in the shadow up to this area, m² (a finger hole whose bottom no camera "
        "saw; the swept base of the simulated rig's 18 mm fingers is 3-6 cm²); 0: keep every hole",
    )
    wall_band: float | None = Field(
        0.005, ge=0,
        description="but bridge the inset band up to points at most this high over the platform, m (a wall "
        "seen down to the platform stands on the shadow's edge); None: inset everywhere",
    )
    wall_reach: float = Field(0.001, ge=0, description="bridge gaps up to 2 x (inset + this) to those points, m")
    inset: float = Field(
        0.004, ge=0,
        description="lay the floor points this far inside the shadow's outline, m (the base is smaller than "
        "the shadow of a bulging dough; benchmarks/fidelity.py measures it); 0: to the outline",
    )


def filled(footprint: np.ndarray, max_area_cells: float) -> np.ndarray:
    """`footprint` with its enclosed holes of at most `max_area_cells` cells filled."""
    holes, count = ndimage.label(ndimage.binary_fill_holes(footprint) & ~footprint)
    if count == 0 or max_area_cells <= 0:
        return footprint
    small = np.flatnonzero(np.bincount(holes.ravel(), minlength=count + 1)[1:] <= max_area_cells) + 1
    return footprint | np.isin(holes, small)


def footprint_of(xy: np.ndarray, resolution: float, closing_radius: float) -> tuple[np.ndarray, np.ndarray]:
    # Pad by the closing radius: scipy's erosion treats the border as empty, which would
    # otherwise eat into a footprint that touches the grid edge.
    pad = (np.ceil(closing_radius / resolution) + 2) * resolution
    origin = xy.min(axis=0) - pad
    shape = tuple(np.ceil((xy.max(axis=0) + pad - origin) / resolution).astype(int))
    grid = np.zeros(shape, dtype=bool)
    ij = grid_cells(xy, origin, resolution)
    grid[ij[:, 0], ij[:, 1]] = True
    return ndimage.binary_closing(grid, structure=disk(closing_radius / resolution)), origin


def floor(cloud: dict, params: FloorParams) -> dict:
    points = points_of(cloud).astype(np.float64)
    step = params.spacing or surface_spacing(points)
    shadow, origin = footprint_of(points[:, :2], params.resolution, params.closing_radius or step)
    footprint = filled(shadow, params.fill_holes / params.resolution**2)
    base = footprint
    if params.inset > 0:
        base = ndimage.binary_erosion(footprint, structure=disk(params.inset / params.resolution))
        if not base.any():
            raise StageError(f"the footprint ({footprint.sum() * params.resolution**2 * 1e4:.1f} cm²) "
                             f"vanishes when inset by {params.inset * 1000:g} mm")
        if params.wall_band is not None:
            # Where a wall was seen down to the platform, its base is the shadow's edge: no inset there.
            low = points[points[:, 2] <= params.platform.top_z + params.wall_band, :2]
            if len(low):
                seen = np.zeros_like(footprint)
                ij = grid_cells(low, origin, params.resolution)
                on = np.all((ij >= 0) & (ij < footprint.shape), axis=1)
                seen[ij[on, 0], ij[on, 1]] = True
                # Bridge the inset band between the base and those walls, and reach no farther out than they do.
                r = int(np.ceil((params.inset + params.wall_reach) / params.resolution))
                bridged = ndimage.binary_closing(np.pad(base | seen, r), structure=disk(r))[r:-r, r:-r]
                base = footprint & bridged
    # A lattice at the surface's spacing over the grid; its nodes in the base are the floor.
    extent = origin + np.asarray(footprint.shape) * params.resolution
    gx, gy = (np.arange(origin[k] + step / 2, extent[k], step) for k in range(2))
    lattice = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1).reshape(-1, 2)
    lattice = lattice[in_footprint(base, origin, params.resolution, lattice)]
    floor_points = np.column_stack([lattice, np.full(len(lattice), params.platform.top_z)]).astype(np.float32)
    attrs = {
        "points_in": len(points),
        "points_out": len(points) + len(floor_points),
        "floor_points": len(floor_points),
        "spacing_mm": step * 1000,
        "footprint_area_m2": float(footprint.sum() * params.resolution**2),
        "floor_area_m2": float(base.sum() * params.resolution**2),
        "holes_filled_m2": float((footprint & ~shadow).sum() * params.resolution**2),
        # Far above zero means the platform's top_z or the crop is off: the floor would float under the dough.
        "gap_to_plane_mm": float((points[:, 2].min() - params.platform.top_z) * 1000),
    }
    return {
        **cameras(cloud, unseen=len(floor_points)),  # floor points were seen by no camera: -1
        "points": np.concatenate([np.asarray(cloud["points"], dtype=np.float32), floor_points]),
        "floor_points": floor_points,
        "footprint": footprint,
        "footprint_origin": origin,
        "footprint_resolution": np.asarray(params.resolution, dtype=np.float64),
        "attrs": attrs,
    }
