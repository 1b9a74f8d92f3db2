"""Geometry fidelity on the simulated rig, worst state first (issue 19): the stage functions
called in pipeline.yaml's order on simulated recordings and compared with the rig's ground
truth, state by state, and printed as a distribution with the worst state of every figure
named beside its target.

    python benchmarks/fidelity.py [--workdir DIR] [--seed S] [--episodes 5] [--sessions 5]
                                  [--resolution 320x240] [--baseline] [--poses pipeline|all]
                                  [--json FILE] [--limit N]
    python benchmarks/fidelity.py --robocook

It simulates into DIR (seed S, sessions x episodes) unless DIR already holds recordings,
which are reused. Quote figures from a seed nobody tuned on: the defaults (seed 202, 5 x 5
episodes, about 125 states) were not used to choose any parameter (seed 101 was).

The chain is pipeline.yaml's, with its parameters: ingest_block and calibrate per session
(calibrate's parameters from pipeline.yaml), then per state ingest, merge, crop, hsv_mask,
outliers, fps_shell, fps_mesh, floor, mesh (given crop's cloud as its `scene`: the air the
cameras saw through), per episode volume_prior, per state choose, inside_sample, refine.
Key frames are the ground truth's state times (this measures the geometry, not key-frame
detection), with a looser frame skew (0.2 s; any for the still block take).
`--baseline` runs the chain as it was before issue 19 (mesh: Poisson then alpha, first
accepted, mesh-to-cloud limit 4 mm, no scene, no volume choice; FPS keeps stray points; the
floor keeps the shadow's holes and the inset everywhere): the before/after table on the
same states. `--poses all` adds the calibration comparison of issue 5 (no
calibrate, each calibrate method, the true extrinsics) on the first session only.

Figures, per state unless said (a state that fails to build fails every state target):
- shell accuracy: mean distance from the 1024-point shell (fps_shell) to the true surface
  (the true mesh), mm: target <= 1.0. `acc20k` beside it is the figure before issue 19, the
  distance to the nearest of the ground truth's 20,000 surface samples, which adds their
  own spacing (about 0.9 mm apart: +0.3 mm on average);
- dense precision: share of the dense cloud (refine) inside the true mesh or within 1 mm
  of it, %: target >= 98;
- dense completeness: share of the true volume (uniform samples inside the true mesh)
  with a dense point within 2 mm, %: target >= 98;
- IoU: volumetric IoU of the chosen mesh with the true one: target >= 0.95;
- volume error: of the chosen mesh against the true volume, %: target |.| <= 3;
- volume drift, per episode: max/min - 1 of its states' mesh volumes, %: target <= 3 (the
  true meshes drift by up to 0.3 %: the simulator's voxel model conserves volume);
- where the error lies: the volume the mesh has and the truth has not (FP) and the reverse
  (FN), cm³, below and above 6 mm over the platform (the floor's and the unseen base's
  band, and the rest).

`--robocook` instead runs pipelines/pointcloud.yaml's chain, with its parameters, on the real
RoboCook capture (../shared/real/dough/robocook/alphabet_B_000, state 000) and compares the
dense cloud with their 000_dense.h5: Chamfer (mean nearest-neighbour distance each way,
non-squared, averaged, mm) beside the sampling floor (the same Chamfer between a random part
of our dense cloud as large as theirs and the rest), whose own spread over 20 random splits
is printed too: target Chamfer - floor <= 0.05 mm."""

from __future__ import annotations

import argparse
import glob
import json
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
from doughbuild.stage import StageError  # noqa: E402
from stages.calibrate import CalibrateParams, angle_deg, calibrate  # noqa: E402
from stages.crop import CropParams, crop  # noqa: E402
from stages.floor import FloorParams, floor  # noqa: E402
from stages.fps import ShellParams, fps_shell  # noqa: E402
from stages.hsv_mask import HsvParams, hsv_mask  # noqa: E402
from stages.ingest import IngestParams, ingest, ingest_block  # noqa: E402
from stages.inside_sample import InsideParams, inside_sample  # noqa: E402
from stages.merge import MergeParams, merge  # noqa: E402
from stages.mesh import ChooseParams, MeshParams, PriorParams, choose, mesh, volume_prior  # noqa: E402
from stages.outliers import OutlierParams, outliers  # noqa: E402
from stages.refine import RefineParams, refine  # noqa: E402

BAND = 0.006  # m above the platform top: the floor's and the unseen base's band
# name -> (comparison, limit, unit, label)
TARGETS = {
    "accuracy_mm": ("≤", 1.0, " mm", "shell accuracy"),
    "dense_precision_pct": ("≥", 98.0, " %", "dense precision"),
    "dense_completeness_pct": ("≥", 98.0, " %", "dense completeness"),
    "iou": ("≥", 0.95, "", "mesh IoU"),
    "volume_error_pct": ("|≤|", 3.0, " %", "volume error"),
}
DRIFT = ("≤", 3.0, " %", "volume drift (episode)")
POSE = {"pose_mm": ("≤", 1.5, " mm", "pose error"), "pose_deg": ("≤", 0.3, "°", "pose rotation")}
NO_CALIBRATE, TRUE = "no calibrate", "true extrinsics"
CALIBRATIONS = {"block_mesh": {"method": "block_mesh"}, "block_mesh mean": {"method": "block_mesh", "anchor": "mean"},
                "reference_camera": {"method": "reference_camera"}}
PLATFORM_CENTER = np.array([*rig.PLATFORM["center_xy"], rig.PLATFORM["top_z"] + 0.02])


def badness(target: tuple, value: float) -> float:
    """How far `value` is from meeting the target: > 0 misses it."""
    comparison, limit = target[0], target[1]
    return {"≤": value - limit, "≥": limit - value, "|≤|": abs(value) - limit}[comparison]


def inside(vertices, faces, points) -> np.ndarray:
    w = pcu.triangle_soup_fast_winding_number(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                                              np.asarray(points, np.float64))
    return w > 0.5


# --- the chain ---------------------------------------------------------------------------------

class Chain:
    """pipeline.yaml's stages and parameters (or the baseline's), called as the engine would."""

    def __init__(self, baseline: bool):
        spec = yaml.safe_load((REPO / "pipeline.yaml").read_text())
        stages = spec["stages"]
        self.recording = spec["shared"]["recording"]

        def params(name):
            return (stages.get(name) or {}).get("params") or {}

        self.baseline = baseline
        self.calibrate = CalibrateParams(**params("calibrate"))
        self.crop = CropParams(**params("crop"))
        self.hsv = HsvParams(**params("hsv_mask"))
        self.outliers = OutlierParams(**params("outliers"))
        self.shell = ShellParams(**params("fps_shell"))
        self.fps_mesh = ShellParams(**params("fps_mesh"))
        self.floor = FloorParams(**params("floor"))
        self.mesh = MeshParams(**params("mesh"))
        if baseline:  # the parameters before issue 19
            self.mesh = self.mesh.model_copy(update={"methods": ["poisson", "alpha"], "alternatives": 1,
                                                     "max_mesh_to_cloud": 0.004})
            self.shell, self.fps_mesh = (p.model_copy(update={"max_plane_offset": None})
                                         for p in (self.shell, self.fps_mesh))
            self.floor = self.floor.model_copy(update={"fill_holes": 0.0, "wall_band": None})
        self.prior = PriorParams(**params("volume_prior"))
        self.choose = ChooseParams(**params("mesh_choice"))
        self.inside = InsideParams(**params("inside_sample"))
        self.refine = RefineParams(**params("refine"))

    def surface(self, ingested: dict, calibration: dict | None) -> dict:
        """merge to fps_mesh: the shell, the floored cloud and the scene (crop's cloud)."""
        cloud = merge(ingested, MergeParams(), calibrate=calibration)
        scene = crop(cloud, self.crop)
        dough = outliers(hsv_mask(scene, self.hsv), self.outliers)
        return {"shell": fps_shell(dough, self.shell), "floor": floor(fps_shell(dough, self.fps_mesh), self.floor),
                "scene": scene}

    def meshes(self, state: dict, seed: int) -> dict:
        return mesh(state["floor"], self.mesh, seed=seed, scene=None if self.baseline else state["scene"])

    def episode(self, meshes: dict[str, dict], episode: str) -> dict[str, dict]:
        """volume_prior over the episode's meshes, then choose, inside_sample and refine per state."""
        if self.baseline:
            chosen = meshes
        else:
            prior = volume_prior({p: {"attrs": m["attrs"]} for p, m in meshes.items()}, self.prior)
            chosen = {p: choose(m, prior, self.choose, {"episode": episode, "state": p.split("/")[1]})
                      for p, m in meshes.items()}
        return chosen

    def dense(self, chosen: dict, floored: dict, seed: int) -> dict:
        return refine(inside_sample(chosen, self.inside, seed=seed), floored, self.refine)


# --- figures -----------------------------------------------------------------------------------

def state_metrics(shell: np.ndarray, chosen: dict, dense: np.ndarray, truth, k: int, rng) -> dict:
    vertices, faces = truth[f"mesh_vertices_{k}"].astype(np.float64), truth[f"mesh_faces_{k}"].astype(np.int64)
    ours_v, ours_f = np.asarray(chosen["vertices"], np.float64), np.asarray(chosen["faces"], np.int64)
    shell = shell.astype(np.float64)
    to_surface, _, _ = pcu.closest_points_on_mesh(shell, vertices, faces)
    to_samples = cKDTree(truth["surface_points"][k].astype(np.float64)).query(shell)[0]
    both = np.vstack([vertices, ours_v])
    low, high = both.min(axis=0), both.max(axis=0)
    probes = low + rng.random((200_000, 3)) * (high - low)
    a, b = inside(vertices, faces, probes), inside(ours_v, ours_f, probes)
    cell = float(np.prod(high - low)) / len(probes) * 1e6  # cm³ per probe
    band = probes[:, 2] < rig.PLATFORM["top_z"] + BAND
    dense = dense.astype(np.float64)
    good = inside(vertices, faces, dense)
    if (~good).any():
        good[~good] = pcu.closest_points_on_mesh(dense[~good], vertices, faces)[0] <= 0.001
    true_low, true_high = vertices.min(axis=0), vertices.max(axis=0)
    volume = true_low + rng.random((100_000, 3)) * (true_high - true_low)
    volume = volume[inside(vertices, faces, volume)]
    reached = cKDTree(dense).query(volume, distance_upper_bound=0.002)[0] <= 0.002
    attrs = chosen["attrs"]
    return {
        "accuracy_mm": float(to_surface.mean() * 1000),
        "acc20k_mm": float(to_samples.mean() * 1000),
        "dense_precision_pct": float(good.mean() * 100),
        "dense_completeness_pct": float(reached.mean() * 100),
        "iou": float((a & b).sum() / (a | b).sum()),
        "volume_error_pct": float((attrs["volume_m3"] / truth["volume"][k] - 1) * 100),
        "volume_cm3": float(attrs["volume_m3"] * 1e6),
        "true_volume_cm3": float(truth["volume"][k] * 1e6),
        "fp_base_cm3": float((b & ~a & band).sum() * cell), "fp_above_cm3": float((b & ~a & ~band).sum() * cell),
        "fn_base_cm3": float((a & ~b & band).sum() * cell), "fn_above_cm3": float((a & ~b & ~band).sum() * cell),
        "method": str(attrs.get("method")),
        "carved_cm3": float((attrs.get("carved_m3") or 0) * 1e6),
        "height_mm": float((vertices[:, 2].max() - rig.PLATFORM["top_z"]) * 1000),
    }


STATE_LINE = ("{name:14s} {accuracy_mm:5.2f}{m_accuracy_mm} ({acc20k_mm:4.2f}) {dense_precision_pct:6.1f}"
              "{m_dense_precision_pct} {dense_completeness_pct:6.1f}{m_dense_completeness_pct} {iou:5.3f}{m_iou} "
              "{volume_error_pct:+5.1f}{m_volume_error_pct}  {fp_base_cm3:4.1f} {fp_above_cm3:4.1f} "
              "{fn_base_cm3:4.1f} {fn_above_cm3:4.1f}  {method:8s} {carved_cm3:4.1f}")
STATE_HEAD = (f"{'state':14s} {'acc mm (20k)':>13s} {'prec %':>7s} {'compl %':>7s} {'IoU':>6s} {'vol %':>6s}   "
              f"FP base/above, FN base/above cm³   mesh   carved cm³")


def state_line(name: str, m: dict) -> str:
    marks = {f"m_{t}": "!" if badness(TARGETS[t], m[t]) > 0 else " " for t in TARGETS}
    return STATE_LINE.format(name=name, **m, **marks)


def distribution(rows: list[tuple[str, dict]], failed: list[str], drifts: dict[str, float]) -> list[str]:
    """Per figure: the distribution over states, its worst state named, and the verdict."""
    out = [f"\n{len(rows)} states built, {len(failed)} failed{': ' + ', '.join(failed) if failed else ''}; "
           "a failed state fails every state target",
           f"  {'figure':24s} {'target':>9s} {'min':>7s} {'p5':>7s} {'median':>7s} {'p95':>7s} {'max':>7s}  "
           f"{'worst (state)':>26s}  missed  verdict"]

    def line(label, target, values, names):
        values = np.asarray(values, dtype=np.float64)
        worst = int(np.argmax([badness(target, v) for v in values]))
        missed = sum(badness(target, v) > 0 for v in values) + (len(failed) if target is not DRIFT else 0)
        q = np.percentile(values, [0, 5, 50, 95, 100])
        verdict = "PASS" if missed == 0 else "FAIL"
        out.append(f"  {label:24s} {target[0] + ' ' + f'{target[1]:g}' + target[2]:>9s} "
                   + " ".join(f"{v:7.3f}" for v in q)
                   + f"  {values[worst]:8.3f} ({names[worst]:>15s})  {missed:6d}  {verdict}")

    names = [n for n, _ in rows]
    for t, target in TARGETS.items():
        line(target[3], target, [m[t] for _, m in rows], names)
    line("  (accuracy to 20k pts)", ("≤", 1.0, " mm"), [m["acc20k_mm"] for _, m in rows], names)
    line(DRIFT[3], DRIFT, list(drifts.values()), list(drifts))
    return out


# --- calibration (issue 5), --poses all --------------------------------------------------------

def calibrations(block: dict, mesh_path: str, truth, chain: Chain) -> dict[str, dict | None]:
    names = list(truth["camera_names"])
    corrections = np.stack([np.linalg.inv(p) @ t for p, t in zip(truth["extrinsics_published"], truth["extrinsics_true"])])
    out = {NO_CALIBRATE: None}
    for name, params in CALIBRATIONS.items():
        try:
            out[name] = calibrate(block, [mesh_path], CalibrateParams(**params), seed=1)
        except StageError as error:
            print(f"calibrate {name} failed: {error}")
    out[TRUE] = {"corrections_cam": corrections, "attrs": {"cameras": names}}
    return out


def pose_errors(capture: dict, calibration: dict | None, truth, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per camera: how far (refined pose) o (true pose)^-1 moves `point`, mm, and its rotation, degrees."""
    mm, deg = [], []
    for i, camera in enumerate(truth["camera_names"]):
        pose = capture[f"cams/{camera}/pose"]
        true = pose @ np.linalg.inv(truth["extrinsics_published"][i]) @ truth["extrinsics_true"][i]
        if calibration is not None:
            pose = pose @ calibration["corrections_cam"][calibration["attrs"]["cameras"].index(camera)]
        error = pose @ np.linalg.inv(true)
        mm.append(np.linalg.norm(error[:3, :3] @ point + error[:3, 3] - point) * 1000)
        deg.append(angle_deg(error))
    return np.array(mm), np.array(deg)


# --- the RoboCook capture, --robocook ----------------------------------------------------------

ROBOCOOK = REPO / ".." / "shared" / "real" / "dough" / "robocook" / "alphabet_B_000"


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2 * 1000)


def robocook() -> None:
    import h5py

    from stages.pointcloud import PointcloudParams, pointcloud

    stages = yaml.safe_load((REPO / "pipelines" / "pointcloud.yaml").read_text())["stages"]

    def params(name):
        return (stages.get(name) or {}).get("params") or {}

    cloud = pointcloud([str(ROBOCOOK / "000_raw.ply")], {"session": "robocook", "episode": ROBOCOOK.name,
                                                          "state": "000"}, PointcloudParams(**params("pointcloud")))
    dough = outliers(hsv_mask(crop(cloud, CropParams(**params("crop"))), HsvParams(**params("hsv_mask"))),
                     OutlierParams(**params("outliers")))
    sampled = fps_shell(dough, ShellParams(**params("fps_mesh")))
    floored = floor(sampled, FloorParams(**params("floor")))
    surface = mesh(floored, MeshParams(**params("mesh")), seed=11)
    ours = refine(inside_sample(surface, InsideParams(**params("inside_sample")), seed=12), floored,
                  RefineParams(**params("refine")))["points"].astype(np.float64)
    theirs = h5py.File(ROBOCOOK / "000_dense.h5")["positions"][:].astype(np.float64)
    floors = []
    for split in range(20):
        order = np.random.default_rng(split).permutation(len(ours))
        floors.append(chamfer_mm(ours[order[: len(theirs)]], ours[order[len(theirs):]]))
    value, floor_mm = chamfer_mm(ours, theirs), float(np.mean(floors))
    print(f"RoboCook {ROBOCOOK.name}/000, pipelines/pointcloud.yaml chain: {len(dough['points'])} dough points, "
          f"{sampled['attrs'].get('off_surface', 0)} off the surface; mesh {surface['attrs']['method']}, "
          f"{surface['attrs']['volume_m3'] * 1e6:.1f} cm³; dense {len(ours)} points vs their {len(theirs)}")
    print(f"  Chamfer {value:.3f} mm; sampling floor {floor_mm:.3f} mm (20 splits: sd {np.std(floors):.3f}, "
          f"{min(floors):.3f}-{max(floors):.3f}); above the floor {value - floor_mm:+.3f} mm (target ≤ 0.05): "
          f"{'PASS' if value - floor_mm <= 0.05 else 'FAIL'}")


# --- main --------------------------------------------------------------------------------------

def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, default=None, help="default /tmp/doughbuild-fidelity-seed<S>")
    parser.add_argument("--seed", type=int, default=202, help="simulation seed (101 was tuned on; do not quote it)")
    parser.add_argument("--episodes", type=int, default=5, help="episodes per session when simulating")
    parser.add_argument("--sessions", type=int, default=5, help="sessions when simulating")
    parser.add_argument("--resolution", default="320x240", help="camera WxH when simulating")
    parser.add_argument("--baseline", action="store_true", help="the chain as before issue 19")
    parser.add_argument("--poses", choices=["pipeline", "all"], default="pipeline",
                        help="all: also compare the ways of posing the cameras (first session)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N episodes")
    parser.add_argument("--json", type=Path, default=None, help="write every state's figures here")
    parser.add_argument("--robocook", action="store_true", help="only the RoboCook capture against their dense cloud")
    args = parser.parse_args()
    if args.robocook:
        robocook()
        return
    out = args.workdir or Path(f"/tmp/doughbuild-fidelity-seed{args.seed}")
    width, height = (int(v) for v in args.resolution.split("x"))
    simulated = simulate_unless_recorded(out, episodes=args.episodes, sessions=args.sessions, seed=args.seed,
                                         resolution=(width, height))
    if simulated.simulated:
        print(f"simulated {args.sessions} session(s) of {args.episodes} episode(s), seed {args.seed}, at "
              f"{args.resolution} in {simulated.seconds:.0f} s")
    elif simulated.summary is not None and simulated.summary.get("seed", args.seed) != args.seed:
        raise SystemExit(f"{out} holds seed {simulated.summary['seed']}, not {args.seed}")
    chain = Chain(args.baseline)
    print(f"{out}: {'baseline (before issue 19)' if args.baseline else 'pipeline.yaml'} chain")
    rng = np.random.default_rng(0)
    rows, failed, drifts, started, done = [], [], {}, time.perf_counter(), 0
    for session_dir in sorted((out / "calibration").iterdir()):
        if args.limit is not None and done >= args.limit:
            break
        session = session_dir.name
        calibration_files = sorted(glob.glob(str(session_dir / "*.yaml")))
        block = ingest_block(sorted(glob.glob(str(session_dir / "block" / "*.bag"))), calibration_files,
                             IngestParams(recording=chain.recording, max_skew=1.0), {"session": session})
        session_truth = np.load(out / "ground_truth" / f"{session}_calibration.npz")
        calibration = calibrate(block, [str(session_dir / "block.ply")], chain.calibrate, seed=1)
        if args.poses == "all" and session_dir == sorted((out / "calibration").iterdir())[0]:
            print(f"\nsession {session}: pose error at the platform centre, worst camera (target ≤ 1.5 mm, ≤ 0.3°)")
            for name, other in calibrations(block, str(session_dir / "block.ply"), session_truth, chain).items():
                mm, deg = pose_errors(block, other, session_truth, PLATFORM_CENTER)
                print(f"  {name:17s} {mm.max():6.2f} mm {deg.max():5.2f}°")
        for episode_dir in sorted((out / "recordings" / session).iterdir()):
            if args.limit is not None and done >= args.limit:
                break
            done += 1
            episode = episode_dir.name
            truth = np.load(out / "ground_truth" / f"{episode}.npz")
            bags = sorted(glob.glob(str(episode_dir / "*.bag")))
            states, meshes = {}, {}
            for k in range(len(truth["state_times"])):
                part = f"{episode}/{k}"
                partition = {"session": session, "episode": episode, "state": str(k)}
                try:
                    ingested = ingest(bags, calibration_files, {"times": truth["state_times"]}, partition,
                                      IngestParams(recording=chain.recording, max_skew=0.2))
                    states[part] = chain.surface(ingested, calibration)
                    meshes[part] = chain.meshes(states[part], seed=1)
                except StageError as error:
                    failed.append(part)
                    print(f"{part:14s} failed: {error}")
            chosen = chain.episode(meshes, episode)
            volumes = []
            for part, result in chosen.items():
                k = int(part.split("/")[1])
                try:
                    dense = chain.dense(result, states[part]["floor"], seed=2)
                except StageError as error:
                    failed.append(part)
                    print(f"{part:14s} failed: {error}")
                    continue
                m = state_metrics(states[part]["shell"]["points"], result, dense["points"], truth, k, rng)
                rows.append((part, m))
                volumes.append(m["volume_cm3"])
                if len(rows) == 1 or k == 0:
                    print(STATE_HEAD)
                print(state_line(part, m), flush=True)
            if len(volumes) >= 2:
                drifts[episode] = (max(volumes) / min(volumes) - 1) * 100
                true_drift = (truth["volume"].max() / truth["volume"].min() - 1) * 100
                print(f"{episode}: volume drift {drifts[episode]:.2f} % (the truth's {true_drift:.2f} %); "
                      f"{time.perf_counter() - started:.0f} s")
    for line in distribution(rows, failed, drifts):
        print(line)
    if args.json:
        args.json.write_text(json.dumps({"seed": args.seed, "baseline": args.baseline, "failed": failed,
                                         "drift_pct": drifts, "states": dict(rows)}, indent=1))


if __name__ == "__main__":
    main()
