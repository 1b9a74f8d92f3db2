"""Trim Poisson's over-smoothing (thesis 4.1.4, fig. 4.4): drop inside samples whose (x, y)
lies outside the floor footprint, the dough's shadow on the platform. Sound because the
doughs' concavities open sideways, hardly downwards; the thesis applied it to severe
cases, here it is a switch."""

import numpy as np
from pydantic import Field
from scipy import ndimage

from doughbuild.stage import StageParams
from stages.lib.cloud import disk, in_footprint, points_of, require


class RefineParams(StageParams):
    enabled: bool = Field(True, description="apply the footprint trim; off: pass the cloud through unchanged")
    margin: float = Field(0.0, ge=0, description="grow the footprint by this much before trimming, m")
    min_points: int = Field(200, ge=1, description="fail the state when fewer points are left")


def refine(cloud: dict, floor: dict, params: RefineParams) -> dict:
    points = points_of(cloud)
    if not params.enabled:
        return {"points": np.asarray(cloud["points"]), "attrs": {"points_in": len(points), "points_out": len(points)}}
    footprint = np.asarray(floor["footprint"], dtype=bool)
    resolution = float(floor["footprint_resolution"])
    if params.margin > 0:
        # Pad first so that growing does not clip at the grid's edge.
        pad = int(np.ceil(params.margin / resolution))
        footprint = ndimage.binary_dilation(np.pad(footprint, pad), structure=disk(params.margin / resolution))
        origin = np.asarray(floor["footprint_origin"]) - pad * resolution
    else:
        origin = np.asarray(floor["footprint_origin"])
    keep = in_footprint(footprint, origin, resolution, points[:, :2])
    require(int(keep.sum()), len(points), params.min_points)
    attrs = {"points_in": len(points), "points_out": int(keep.sum())}
    return {"points": np.ascontiguousarray(cloud["points"][keep]), "attrs": attrs}
