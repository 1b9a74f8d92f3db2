"""Geometry fidelity on the simulated rig: the stage functions called in sequence on
simulated recordings and compared with the rig's ground truth, once per way of posing
the cameras: the published hand-eye calibration, the two `calibrate` methods, and the
true extrinsics (the upper bound the geometry stages reach with perfect calibration).

    python benchmarks/fidelity.py [--workdir DIR] [--episodes 1] [--resolution 320x240]

Simulates into DIR unless it already holds recordings. Key frames are the ground truth's
state times: this measures the geometry, not key-frame detection.

Calibration: each camera's pose error at the platform centre (mm) after correction,
"spread" the cameras' disagreement there (mean distance from their mean), the part
that layers the merged cloud. Per state: shell accuracy / completeness (mean distance
ours -> true surface / true surface -> ours, mm; the true surface includes the hidden
bottom), mesh volume error, volumetric IoU of our mesh with the true one, and the
volumetric Chamfer (mean nearest-neighbour distance each way, averaged, non-squared, mm)
of our 1024-point volumetric state against an FPS of true inside samples, beside the
floor: the same Chamfer between two independent samplings of the true volume."""

from __future__ import annotations

import argparse
import glob
import sys
import time
from pathlib import Path

import numpy as np
import point_cloud_utils as pcu
import yaml
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from doughbuild import rig  # noqa: E402
from stages.calibrate import CalibrateParams, angle_deg, calibrate  # noqa: E402
from stages.crop import CropParams, crop  # noqa: E402
from stages.errors import StageError  # noqa: E402
from stages.floor import FloorParams, floor  # noqa: E402
from stages.fps import FpsParams, farthest_points, fps_shell, fps_volume  # noqa: E402
from stages.hsv_mask import HsvParams, hsv_mask  # noqa: E402
from stages.ingest import IngestParams, ingest, ingest_block  # noqa: E402
from stages.inside_sample import InsideParams, inside_sample  # noqa: E402
from stages.merge import MergeParams, merge  # noqa: E402
from stages.mesh import MeshParams, mesh  # noqa: E402
from stages.outliers import OutlierParams, outliers  # noqa: E402
from stages.refine import RefineParams, refine  # noqa: E402

PLATFORM_CENTER = np.array([*rig.PLATFORM["center_xy"], rig.PLATFORM["top_z"] + 0.02])


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2 * 1000)


def inside(vertices, faces, points) -> np.ndarray:
    w = pcu.triangle_soup_fast_winding_number(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), points)
    return w > 0.5


def true_volume_sample(vertices, faces, rng, n=100_000) -> np.ndarray:
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    samples = low + rng.random((n, 3)) * (high - low)
    return samples[inside(vertices, faces, samples)]


def calibrations(block: dict, mesh_path: str, truth) -> dict[str, dict | None]:
    names = list(truth["camera_names"])
    pairs = zip(truth["extrinsics_published"], truth["extrinsics_true"])
    corrections_true = np.stack([np.linalg.inv(published) @ true for published, true in pairs])
    out = {"hand-eye": None}
    for method in ("reference_camera", "block_mesh"):
        t = time.perf_counter()
        try:
            out[method] = calibrate(block, [mesh_path], CalibrateParams(method=method), seed=1)
        except StageError as error:
            print(f"calibrate {method} failed: {error}")
            continue
        print(f"calibrate {method}: {time.perf_counter() - t:.1f} s")
    out["true extrinsics"] = {"corrections_cam": corrections_true, "attrs": {"cameras": names}}
    return out


def calibration_errors(block: dict, calibration: dict | None, truth) -> tuple[np.ndarray, float, float]:
    """Per camera, how far (refined pose) o (true pose)^-1 moves the platform centre, mm;
    the cameras' spread about their mean there, mm; and the largest rotation error, degrees."""
    moved, turns = [], []
    for i, camera in enumerate(truth["camera_names"]):
        pose = block[f"cams/{camera}/pose"]
        true = pose @ np.linalg.inv(truth["extrinsics_published"][i]) @ truth["extrinsics_true"][i]
        if calibration is not None:
            pose = pose @ calibration["corrections_cam"][calibration["attrs"]["cameras"].index(camera)]
        error = pose @ np.linalg.inv(true)
        moved.append(error[:3, :3] @ PLATFORM_CENTER + error[:3, 3])
        turns.append(angle_deg(error))
    moved = np.array(moved)
    spread = float(np.linalg.norm(moved - moved.mean(axis=0), axis=1).mean() * 1000)
    return np.linalg.norm(moved - PLATFORM_CENTER, axis=1) * 1000, spread, max(turns)


def state_chain(ingested: dict, calibration: dict | None, recording_hsv) -> dict:
    cloud = merge(ingested, MergeParams(), calibrate=calibration)
    surface = outliers(hsv_mask(crop(cloud, CropParams()), recording_hsv), OutlierParams())
    shell = fps_shell(surface, FpsParams())
    floored = floor(shell, FloorParams())
    surface_mesh = mesh(floored, MeshParams(), seed=1)
    dense = refine(inside_sample(surface_mesh, InsideParams(), seed=2), floored, RefineParams())
    return {"shell": shell, "mesh": surface_mesh, "dense": dense, "volume": fps_volume(dense, FpsParams())}


def state_metrics(result: dict, truth, k: int, rng) -> dict[str, float]:
    surface = truth["surface_points"][k].astype(np.float64)
    vertices, faces = truth[f"mesh_vertices_{k}"].astype(np.float64), truth[f"mesh_faces_{k}"]
    shell = result["shell"]["points"].astype(np.float64)
    ours_v, ours_f = result["mesh"]["vertices"], result["mesh"]["faces"]
    both = np.vstack([vertices, ours_v])
    probes = both.min(axis=0) + rng.random((200_000, 3)) * np.ptp(both, axis=0)
    a, b = inside(vertices, faces, probes), inside(ours_v, ours_f, probes)
    true_dense = true_volume_sample(vertices, faces, rng)
    params = FpsParams()
    true_state = true_dense[farthest_points(true_dense, params, "fidelity")]
    other = true_volume_sample(vertices, faces, rng)
    return {
        "shell_accuracy_mm": float(cKDTree(surface).query(shell)[0].mean() * 1000),
        "shell_completeness_mm": float(cKDTree(shell).query(surface)[0].mean() * 1000),
        "volume_error_pct": float((result["mesh"]["attrs"]["volume_m3"] / truth["volume"][k] - 1) * 100),
        "iou": float((a & b).sum() / (a | b).sum()),
        "volumetric_chamfer_mm": chamfer_mm(result["volume"]["points"].astype(np.float64), true_state),
        "floor_chamfer_mm": chamfer_mm(other[farthest_points(other, params, "fidelity")], true_state),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/doughbuild-fidelity"))
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--resolution", default="320x240", help="camera WxH when simulating")
    args = parser.parse_args()
    out = args.workdir
    if not (out / "recordings").exists():
        width, height = (int(v) for v in args.resolution.split("x"))
        t = time.perf_counter()
        rig.simulate(out, episodes=args.episodes, resolution=(width, height))
        print(f"simulated {args.episodes} episode(s) at {args.resolution} in {time.perf_counter() - t:.0f} s")
    recording = yaml.safe_load((REPO / "pipeline.yaml").read_text())["shared"]["recording"]
    hsv = HsvParams(low=tuple(rig.spec.DOUGH_HSV["lower"]), high=tuple(rig.spec.DOUGH_HSV["upper"]))
    rng = np.random.default_rng(0)
    for session_dir in sorted((out / "calibration").iterdir()):
        session = session_dir.name
        calibration_files = sorted(glob.glob(str(session_dir / "*.yaml")))
        # The block take is still: any frame of it will do, so frame skew does not matter.
        block = ingest_block(sorted(glob.glob(str(session_dir / "block" / "*.bag"))), calibration_files,
                             IngestParams(recording=recording, max_skew=1.0), {"session": session})
        session_truth = np.load(out / "ground_truth" / f"{session}_calibration.npz")
        poses = calibrations(block, str(session_dir / "block.ply"), session_truth)
        print(f"\nsession {session} (bad camera {session_truth['bad_camera']}): error at the platform centre, mm")
        for name, calibration in poses.items():
            mm, spread, deg = calibration_errors(block, calibration, session_truth)
            per_camera = " ".join(f"{m:5.1f}" for m in mm)
            print(f"  {name:17s} per camera {per_camera}  spread {spread:4.1f}  max turn {deg:4.2f}°")
        metrics: dict[str, list[dict]] = {name: [] for name in poses}
        for episode_dir in sorted((out / "recordings" / session).iterdir()):
            truth = np.load(out / "ground_truth" / f"{episode_dir.name}.npz")
            bags = sorted(glob.glob(str(episode_dir / "*.bag")))
            for k in range(len(truth["state_times"])):
                partition = {"session": session, "episode": episode_dir.name, "state": str(k)}
                ingested = ingest(bags, calibration_files, {"times": truth["state_times"]}, partition,
                                  IngestParams(recording=recording, max_skew=0.2))
                for name, calibration in poses.items():
                    t = time.perf_counter()
                    try:
                        result = state_chain(ingested, calibration, hsv)
                    except StageError as error:
                        print(f"  {episode_dir.name}/{k} {name}: {error}")
                        continue
                    metrics[name].append({**state_metrics(result, truth, k, rng), "seconds": time.perf_counter() - t})
        keys = list(metrics["true extrinsics"][0])
        print("\nper state, mean over the states that built")
        print(f"  {'':17s} {'states':>6s} " + " ".join(f"{k:>22s}" for k in keys))
        for name, rows in metrics.items():
            print(f"  {name:17s} {len(rows):6d} " + " ".join(f"{np.mean([r[k] for r in rows]):22.2f}" for k in keys))


if __name__ == "__main__":
    main()
