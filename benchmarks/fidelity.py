"""Geometry fidelity on the simulated rig, against the targets of issue 5: the stage
functions called in sequence on simulated recordings and compared with the rig's ground
truth, once per way of posing the cameras: no calibrate (the published hand-eye
calibration), `calibrate` by each method (block_mesh with its platform anchor, the
default; block_mesh with the mean anchor, the default before the platform datum; the
thesis's reference_camera), and the true extrinsics (the upper bound the geometry stages
reach with perfect calibration).

    python benchmarks/fidelity.py [--workdir DIR] [--episodes 1] [--sessions 1] [--resolution 320x240]
                                  [--mesh-points N] [--floor-inset M]

It calls the stage functions directly (ingest_block, calibrate, ingest, merge ... mesh) with
their default parameters, which pipeline.yaml leaves as they are for these stages, except:
the rig's own dough HSV range (pipeline.yaml's default is wider), and a looser frame skew
(0.2 s for states, any for the still block take), since key frames here are the ground
truth's state times. It does not read a built store.
--mesh-points (pipeline.yaml: fps_mesh's 4096) and --floor-inset (FloorParams.inset) show
what another setting would give. It
simulates into DIR unless DIR already holds recordings. Key frames are the ground truth's
state times: this measures the geometry, not key-frame detection.

Figures, with the targets (a state that fails to build fails every state target):
- pose error, per camera: how far (refined pose) o (true pose)^-1 moves a point, mm, and
  its rotation, degrees; at the platform centre for the block take, and at the dough's
  centroid for every state (wrist cameras move with the hand, so theirs changes): target
  ≤ 1.5 mm and ≤ 0.3°. "spread" is the cameras' disagreement (mean distance from their
  mean), the part that layers the merged cloud;
- accuracy: mean distance from the shell's points (fps_shell) to the true surface, mm:
  target ≤ 1.5 (p90 shown beside);
- completeness: share of the true surface (20k samples, the hidden bottom included) within
  2 mm of our mesh, %: target ≥ 95;
- IoU: volumetric IoU of our mesh with the true one: target ≥ 0.90;
- volume error: of our mesh against the true volume, %: target |.| ≤ 5;
- volumetric Chamfer (no target): mean nearest-neighbour distance each way, averaged,
  non-squared, mm, of our 1024-point volumetric state against an FPS of true inside
  samples, beside its floor: the same between two independent samplings of the true volume."""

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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import doughrig as rig  # noqa: E402
from benchmarks.common import REPO, simulate_unless_recorded  # noqa: E402
from stages.calibrate import CalibrateParams, angle_deg, calibrate  # noqa: E402
from stages.crop import CropParams, crop  # noqa: E402
from doughbuild.stage import StageError  # noqa: E402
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
COMPLETENESS_TAU = 0.002  # m
NO_CALIBRATE = "no calibrate"
TRUE = "true extrinsics"
CALIBRATIONS = {  # name -> calibrate parameters
    "block_mesh": {"method": "block_mesh"},
    "block_mesh mean": {"method": "block_mesh", "anchor": "mean"},
    "reference_camera": {"method": "reference_camera"},
}
# name -> (comparison, limit, unit); pose targets are per camera, the others per state.
TARGETS = {
    "pose_mm": ("≤", 1.5, " mm"),
    "pose_deg": ("≤", 0.3, "°"),
    "accuracy_mm": ("≤", 1.5, " mm"),
    "completeness_pct": ("≥", 95.0, " %"),
    "iou": ("≥", 0.90, ""),
    "volume_error_pct": ("|≤|", 5.0, " %"),
}
STATE_TARGETS = ("accuracy_mm", "completeness_pct", "iou", "volume_error_pct")


def badness(target: str, value: float) -> float:
    """How far `value` is from meeting `target`'s limit: > 0 misses it."""
    comparison, limit, _ = TARGETS[target]
    return {"≤": value - limit, "≥": limit - value, "|≤|": abs(value) - limit}[comparison]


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
    """Per way of posing the cameras: what merge takes as `calibrate` (None: no calibrate)."""
    names = list(truth["camera_names"])
    pairs = zip(truth["extrinsics_published"], truth["extrinsics_true"])
    corrections_true = np.stack([np.linalg.inv(published) @ true for published, true in pairs])
    out = {NO_CALIBRATE: None}
    for name, params in CALIBRATIONS.items():
        t = time.perf_counter()
        try:
            out[name] = calibrate(block, [mesh_path], CalibrateParams(**params), seed=1)
        except StageError as error:
            print(f"calibrate {name} failed: {error}")
            continue
        print(f"calibrate {name}: {time.perf_counter() - t:.1f} s")
    out[TRUE] = {"corrections_cam": corrections_true, "attrs": {"cameras": names}}
    return out


def error_transforms(capture: dict, calibration: dict | None, truth) -> list[np.ndarray]:
    """Per camera of one capture (the block take or a state): (refined pose) o (true pose)^-1."""
    out = []
    for i, camera in enumerate(truth["camera_names"]):
        pose = capture[f"cams/{camera}/pose"]
        true = pose @ np.linalg.inv(truth["extrinsics_published"][i]) @ truth["extrinsics_true"][i]
        if calibration is not None:
            pose = pose @ calibration["corrections_cam"][calibration["attrs"]["cameras"].index(camera)]
        out.append(pose @ np.linalg.inv(true))
    return out


def pose_errors(errors: list[np.ndarray], point: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Per camera, how far its error transform moves `point`, mm, and its rotation, degrees;
    and the cameras' spread there (mean distance from their mean), mm."""
    moved = np.array([t[:3, :3] @ point + t[:3, 3] for t in errors])
    spread = float(np.linalg.norm(moved - moved.mean(axis=0), axis=1).mean() * 1000)
    return np.linalg.norm(moved - point, axis=1) * 1000, np.array([angle_deg(t) for t in errors]), spread


def state_chain(ingested: dict, calibration: dict | None, recording_hsv, mesh_points: int,
                floor_params: FloorParams) -> dict:
    """pipeline.yaml's state stages, merge to fps_volume; floor and mesh take an FPS of
    `mesh_points` of the surface (pipeline.yaml's fps_mesh)."""
    cloud = merge(ingested, MergeParams(), calibrate=calibration)
    surface = outliers(hsv_mask(crop(cloud, CropParams()), recording_hsv), OutlierParams())
    shell = fps_shell(surface, FpsParams())
    to_mesh = shell if mesh_points == FpsParams().n_points else fps_shell(surface, FpsParams(n_points=mesh_points))
    floored = floor(to_mesh, floor_params)
    surface_mesh = mesh(floored, MeshParams(), seed=1)
    dense = refine(inside_sample(surface_mesh, InsideParams(), seed=2), floored, RefineParams())
    return {"shell": shell, "mesh": surface_mesh, "dense": dense, "volume": fps_volume(dense, FpsParams())}


def volumetric_reference(truth, k: int, rng) -> tuple[np.ndarray, float]:
    """State k's true volumetric state (FPS of true inside samples) and its floor: the
    Chamfer between two independent samplings. The same for every way of posing."""
    vertices, faces = truth[f"mesh_vertices_{k}"].astype(np.float64), truth[f"mesh_faces_{k}"]
    params = FpsParams()
    true_dense = true_volume_sample(vertices, faces, rng)
    true_state = true_dense[farthest_points(true_dense, params)]
    other = true_volume_sample(vertices, faces, rng)
    return true_state, chamfer_mm(other[farthest_points(other, params)], true_state)


def state_metrics(result: dict, truth, k: int, rng, reference: tuple[np.ndarray, float]) -> dict[str, float]:
    surface = truth["surface_points"][k].astype(np.float64)
    vertices, faces = truth[f"mesh_vertices_{k}"].astype(np.float64), truth[f"mesh_faces_{k}"]
    shell = result["shell"]["points"].astype(np.float64)
    ours_v = np.asarray(result["mesh"]["vertices"], np.float64)
    ours_f = np.asarray(result["mesh"]["faces"], np.int64)
    both = np.vstack([vertices, ours_v])
    probes = both.min(axis=0) + rng.random((200_000, 3)) * np.ptp(both, axis=0)
    a, b = inside(vertices, faces, probes), inside(ours_v, ours_f, probes)
    to_mesh, _, _ = pcu.closest_points_on_mesh(surface, ours_v, ours_f)
    true_state, floor_chamfer = reference
    accuracy = cKDTree(surface).query(shell)[0]
    return {
        "accuracy_mm": float(accuracy.mean() * 1000),
        "accuracy_p90_mm": float(np.percentile(accuracy, 90) * 1000),
        "completeness_pct": float((to_mesh < COMPLETENESS_TAU).mean() * 100),
        "iou": float((a & b).sum() / (a | b).sum()),
        "volume_error_pct": float((result["mesh"]["attrs"]["volume_m3"] / truth["volume"][k] - 1) * 100),
        "volumetric_chamfer_mm": chamfer_mm(result["volume"]["points"].astype(np.float64), true_state),
        "floor_chamfer_mm": floor_chamfer,
    }


def mark(target: str, value: float) -> str:
    return "!" if badness(target, value) > 0 else " "


def cameras_line(mm: np.ndarray, deg: np.ndarray) -> str:
    return " ".join(f"{m:5.2f}{mark('pose_mm', m)}/{d:4.2f}{mark('pose_deg', d)}" for m, d in zip(mm, deg))


def state_line(m: dict[str, float]) -> str:
    return (f"{m['accuracy_mm']:5.2f}{mark('accuracy_mm', m['accuracy_mm'])} ({m['accuracy_p90_mm']:5.2f}) "
            f"{m['completeness_pct']:7.1f}{mark('completeness_pct', m['completeness_pct'])} "
            f"{m['iou']:5.2f}{mark('iou', m['iou'])} "
            f"{m['volume_error_pct']:+6.1f}{mark('volume_error_pct', m['volume_error_pct'])} "
            f"{m['volumetric_chamfer_mm']:12.2f} ({m['floor_chamfer_mm']:.2f})")


class Tally:
    """Per way of posing, per target: the worst value seen, whether every one met the target,
    and how many states failed to build (each fails every state target)."""

    def __init__(self, names):
        self.worst = {n: {} for n in names}
        self.passed = {n: {t: True for t in TARGETS} for n in names}
        self.failed_states = {n: 0 for n in names}

    def add(self, name: str, target: str, values) -> None:
        for v in np.atleast_1d(values):
            self.passed[name][target] &= bool(badness(target, v) <= 0)
            worst = self.worst[name].get(target)
            if worst is None or badness(target, v) > badness(target, worst):
                self.worst[name][target] = float(v)

    def fail_state(self, name: str) -> None:
        self.failed_states[name] += 1
        for target in STATE_TARGETS:
            self.passed[name][target] = False

    def print(self) -> None:
        print("\ntargets: the worst value over cameras and states; PASS when every one meets the target")
        heads = [f"{t} {c} {limit:g}{unit}" for t, (c, limit, unit) in TARGETS.items()]
        print(f"  {'':17s} " + " ".join(f"{h:>27s}" for h in heads) + "  failed states")
        for name in self.worst:
            cells = []
            for target in TARGETS:
                worst = self.worst[name].get(target)
                verdict = "PASS" if self.passed[name][target] and worst is not None else "FAIL"
                cells.append(f"{verdict} {'-' if worst is None else f'{worst:.2f}':>8s}")
            print(f"  {name:17s} " + " ".join(f"{c:>27s}" for c in cells) + f"  {self.failed_states[name]:13d}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/doughbuild-fidelity"))
    parser.add_argument("--episodes", type=int, default=1, help="episodes per session when simulating")
    parser.add_argument("--sessions", type=int, default=1, help="sessions when simulating")
    parser.add_argument("--resolution", default="320x240", help="camera WxH when simulating")
    pipeline = yaml.safe_load((REPO / "pipeline.yaml").read_text())
    parser.add_argument("--mesh-points", type=int, default=pipeline["stages"]["fps_mesh"]["params"]["n_points"],
                        help="floor and mesh an FPS of this many surface points (default: pipeline.yaml's fps_mesh); "
                        "the shell scored for accuracy stays the 1024-point one")
    parser.add_argument("--floor-inset", type=float, default=FloorParams().inset,
                        help="floor points this far inside the shadow's outline, m (default: FloorParams')")
    args = parser.parse_args()
    floor_params = FloorParams(inset=args.floor_inset)
    out = args.workdir
    width, height = (int(v) for v in args.resolution.split("x"))
    simulated = simulate_unless_recorded(out, episodes=args.episodes, sessions=args.sessions, resolution=(width, height))
    if simulated.simulated:
        print(f"simulated {args.sessions} session(s) of {args.episodes} episode(s) at {args.resolution} "
              f"in {simulated.seconds:.0f} s")
    recording = pipeline["shared"]["recording"]
    hsv = HsvParams(low=tuple(rig.spec.DOUGH_HSV["lower"]), high=tuple(rig.spec.DOUGH_HSV["upper"]))
    rng = np.random.default_rng(0)
    names = [NO_CALIBRATE, *CALIBRATIONS, TRUE]
    tally = Tally(names)
    for session_dir in sorted((out / "calibration").iterdir()):
        session = session_dir.name
        calibration_files = sorted(glob.glob(str(session_dir / "*.yaml")))
        # The block take is still: any frame of it will do, so frame skew does not matter.
        block = ingest_block(sorted(glob.glob(str(session_dir / "block" / "*.bag"))), calibration_files,
                             IngestParams(recording=recording, max_skew=1.0), {"session": session})
        session_truth = np.load(out / "ground_truth" / f"{session}_calibration.npz")
        poses = calibrations(block, str(session_dir / "block.ply"), session_truth)
        cameras = " ".join(f"{c:>11s}" for c in session_truth["camera_names"])
        print(f"\nsession {session} (bad camera {session_truth['bad_camera']}): pose error at the platform centre "
              f"in the block take, mm/degrees ('!': misses ≤ 1.5 mm, ≤ 0.3°)")
        print(f"  {'':17s} {cameras}  spread")
        for name, calibration in poses.items():
            mm, deg, spread = pose_errors(error_transforms(block, calibration, session_truth), PLATFORM_CENTER)
            tally.add(name, "pose_mm", mm)
            tally.add(name, "pose_deg", deg)
            print(f"  {name:17s} {cameras_line(mm, deg)}  {spread:5.2f}")
        for episode_dir in sorted((out / "recordings" / session).iterdir()):
            truth = np.load(out / "ground_truth" / f"{episode_dir.name}.npz")
            bags = sorted(glob.glob(str(episode_dir / "*.bag")))
            for k in range(len(truth["state_times"])):
                partition = {"session": session, "episode": episode_dir.name, "state": str(k)}
                ingested = ingest(bags, calibration_files, {"times": truth["state_times"]}, partition,
                                  IngestParams(recording=recording, max_skew=0.2))
                dough = truth["surface_points"][k].astype(np.float64).mean(axis=0)
                reference = volumetric_reference(truth, k, rng)
                print(f"\n{episode_dir.name}/{k}: pose error at the dough's centroid, mm/degrees; the geometry "
                      "('!': misses its target)")
                print(f"  {'':17s} {cameras}  {'accuracy (p90)':>15s} {'complete':>9s} {'IoU':>6s} "
                      f"{'volume':>8s} {'vol. Chamfer (floor)':>21s}")
                for name, calibration in poses.items():
                    mm, deg, _ = pose_errors(error_transforms(ingested, calibration, truth), dough)
                    tally.add(name, "pose_mm", mm)
                    tally.add(name, "pose_deg", deg)
                    line = f"  {name:17s} {cameras_line(mm, deg)}"
                    try:
                        result = state_chain(ingested, calibration, hsv, args.mesh_points, floor_params)
                    except StageError as error:
                        tally.fail_state(name)
                        print(f"{line}  failed: {error}")
                        continue
                    m = state_metrics(result, truth, k, rng, reference)
                    for target in STATE_TARGETS:
                        tally.add(name, target, m[target])
                    print(f"{line}  {state_line(m)}")
    tally.print()

if __name__ == "__main__":
    main()
