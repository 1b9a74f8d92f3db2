"""Fill the mesh with points (thesis 4.1.4, fig. 4.1i): uniform samples in the mesh's
bounding box, kept where the generalized winding number exceeds 0.5. The winding number
stays right with a few percent of the faces missing, where ray-parity tests
(`trimesh.contains`, Open3D's `compute_occupancy`) misclassify; it also runs at about
1 M points/s, against 400/s for trimesh without embree."""

import numpy as np
import point_cloud_utils as pcu
from pydantic import Field

from doughbuild.stage import StageParams
from stages.lib.cloud import require
from doughbuild.stage import StageError


class InsideParams(StageParams):
    n_samples: int = Field(100_000, ge=1, description="uniform samples in the mesh's bounding box (thesis: 100,000)")
    threshold: float = Field(0.5, gt=0, lt=1, description="keep samples whose winding number exceeds this")
    min_points: int = Field(200, ge=1, description="fail the state when fewer samples are inside")


def inside_sample(mesh: dict, params: InsideParams, seed: int = 0) -> dict:
    vertices = np.asarray(mesh["vertices"], dtype=np.float64)
    faces = np.asarray(mesh["faces"], dtype=np.int64)
    if len(faces) == 0:
        raise StageError("the mesh has no faces")
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    samples = low + np.random.default_rng(seed).random((params.n_samples, 3)) * (high - low)
    winding = pcu.triangle_soup_fast_winding_number(vertices, faces, samples)
    keep = winding > params.threshold
    require(int(keep.sum()), params.n_samples, params.min_points)
    attrs = {
        "points_in": params.n_samples,
        "points_out": int(keep.sum()),
        "inside_fraction": float(keep.mean()),
        # Monte-Carlo volume of what the winding number calls inside; compare with the mesh's.
        "volume_m3": float(keep.mean() * np.prod(high - low)),
    }
    return {"points": samples[keep].astype(np.float32), "attrs": attrs}
