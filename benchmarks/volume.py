"""How the evaluation's volume figure reads clouds of one true shape sampled unevenly.

    python benchmarks/volume.py [--workdir DIR] [--states 12]

`doughtrain evaluate --ground-truth` scores a predicted cloud's volume with the BallShape
of `doughtrain.evaluate.ShapeScorer` (balls of half the clouds' median spacing, closed and
hole-filled, scaled by a factor calibrated on the measured clouds). This benchmark takes
true meshes of training states (WORKDIR/ground_truth, as written by `benchmarks/learn.py`),
samples each one's inside and prints the mean volume error of:

  fps        farthest-point sampling to 1024 points, as the pipeline publishes
  gradient   FPS of a sample whose density rises 1:3 across the shape
  crowded    the FPS cloud with a third of its points moved 40 % of the way to their
             nearest neighbour (piles, as a Chamfer-trained prediction makes)
  random     1024 independent uniform samples
  scaled     the FPS cloud shrunk by 2 % about its centroid: the true volume -5.9 %

Every cloud but `scaled` has the true shape, so its error is the estimator's, not the
shape's: the figure measures how evenly a cloud is spread as well as its volume.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402


def fps(p: np.ndarray, n: int) -> np.ndarray:
    import torch
    from doughtrain.ops import farthest_point_sample
    return p[farthest_point_sample(torch.from_numpy(p)[None], n)[0].numpy()]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "doughbuild-learn",
                    help="simulation, published dataset and runs (reused when it holds them)")
    ap.add_argument("--dataset", help="the published vN.zarr (default: WORKDIR/artifacts/published/dough/latest)")
    ap.add_argument("--states", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from doughtrain import metrics as M
    from doughtrain.data import load_dataset
    from doughtrain.evaluate import ShapeScorer

    ds = load_dataset(args.dataset or args.workdir / "artifacts/published/dough/latest")
    sc = ShapeScorer(ds, "volumetric", args.workdir / "ground_truth")
    rng = np.random.default_rng(args.seed)
    train = ds.states("train")
    errors: dict[str, list[float]] = {}
    for i in train[np.linspace(0, len(train) - 1, args.states).round().astype(int)]:
        v, f = sc.gt.mesh(*sc.state_key(i))
        lo, hi = v.min(0), v.max(0)
        q = rng.uniform(lo, hi, size=(100_000, 3))
        q = q[M.mesh_contains(v, f, q)]
        w = 1 + 2 * (q[:, 0] - lo[0]) / (hi[0] - lo[0])
        even = fps(q, 1024)
        crowded = even.copy()
        near = cKDTree(even).query(even, k=2)[1][:, 1]
        moved = rng.random(len(even)) < 1 / 3
        crowded[moved] += 0.4 * (even[near[moved]] - even[moved])
        centre = even.mean(0)
        clouds = {"fps": even, "gradient": fps(q[rng.choice(len(q), 6000, replace=False, p=w / w.sum())], 1024),
                  "crowded": crowded, "random": q[rng.choice(len(q), 1024, replace=False)],
                  "scaled": centre + 0.98 * (even - centre)}
        grid, inside = sc.truth(i, [q])
        vt = sc.true_volume(i)
        for name, cloud in clouds.items():
            err, _ = sc.score(cloud, vt * (0.98 ** 3 if name == "scaled" else 1.0), grid, inside)
            errors.setdefault(name, []).append(err)
    print(f"{len(errors['fps'])} true shapes; BallShape volume error against each cloud's true volume:")
    for name, e in errors.items():
        print(f"  {name:9s} {np.mean(e):+7.1%}   (range {np.min(e):+.1%} .. {np.max(e):+.1%})")


if __name__ == "__main__":
    main()
