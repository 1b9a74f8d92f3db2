"""``simulate()``: sessions of recordings from the simulated rig.

Per session ``sNN``: the true camera poses (slightly different every session),
published calibration YAMLs with injected errors, the calibration-block take
and its mesh, then the episodes.  Everything is a pure function of ``seed``
(random streams are keyed by (seed, session, episode, purpose)), so equal
arguments give bit-identical bags.

Output layout (paths relative to ``outdir``)::

    recordings/<session>/<episode>/pc1.bag, pc2.bag
    calibration/<session>/camN.yaml, block.ply, block/pc1.bag, block/pc2.bag
    ground_truth/<episode>.npz, <session>_calibration.npz

Episode names are globally unique: ``s00_e000``, ``s00_e001``, ``s01_e002``...
Recording start times are fixed: 1700000000 s + 1 day per session (the block
take) + 10 min per episode within it."""

from __future__ import annotations

import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

import numpy as np

from . import calib, groundtruth
from .cameras import rig_cameras
from .deform import sample_and_squeeze
from .dough import platform_grid, surface_mesh
from .geometry import inv_T, make_T, rot_z, transform_points
from .grasps import rod_points, tcp_rotation
from .noise import CameraNoise, NoiseModel
from .recording import Rig, record
from .render import Scene
from .scene import block_mesh, static_meshes
from .shapes import SHAPE_NAMES, make_shape
from .spec import CAMERA_KIND, CAMERAS, CLOCK_OFFSETS_S, PLATFORM, bag_topics
from .trajectory import Motion, plan_grasps, plan_hover

DEFAULT_RESOLUTION = (320, 240)
DEFAULT_FPS = 3.0
EPOCH_S = 1_700_000_000
SESSION_SPACING_S = 86_400
EPISODE_SPACING_S = 600
BLOCK_TAKE_S = 3.0
BLOCK_HOVER_HEIGHT = 0.14  # TCP above the platform top during the block take
BLOCK_HOVER_WIDTH = 0.06
SUMMARY_VERSION = 1
MAX_WORKERS = 4  # each worker holds ~0.5 GB

# Purposes of the random streams, so adding one never shifts another.
_CAMERAS, _EPISODE, _RECORDING, _GROUND_TRUTH = range(4)


def simulate(
    outdir: Path,
    episodes: int = 3,
    sessions: int = 1,
    seed: int = 0,
    resolution: tuple[int, int] = DEFAULT_RESOLUTION,
    fps: float = DEFAULT_FPS,
    grasps: tuple[int, int] = (3, 5),
    progress: Callable[[str], None] | None = None,
    workers: int | None = None,
) -> dict:
    """Simulate ``episodes`` episodes in each of ``sessions`` sessions into ``outdir``.

    ``resolution`` is (width, height) of every camera, ``fps`` the image rate
    (robot state is always 200 Hz), ``grasps`` the inclusive range of grasps per
    episode.  Recordings are rendered by ``workers`` processes (default: one per
    CPU, at most MAX_WORKERS); the output does not depend on it.  Returns a
    JSON-able summary."""
    _check_arguments(episodes, sessions, seed, resolution, fps, grasps)
    outdir = Path(outdir)
    say = progress or (lambda message: None)
    started = time.perf_counter()
    model = NoiseModel()
    summary_sessions, tasks = [], []

    for s in range(sessions):
        session = f"s{s:02d}"
        rng = np.random.default_rng([seed, s, 0, _CAMERAS])
        cameras = rig_cameras(tuple(resolution), rng)
        true = {c.name: c.T_parent_cam for c in cameras}
        calibration = calib.inject_errors(true, rng)
        rig = Rig(tuple(cameras), tuple(CameraNoise.draw(model, rng) for _ in cameras), model, float(fps))
        calib_dir = outdir / "calibration" / session
        for name, T in calibration.published.items():
            calib.write_yaml(calib_dir / f"{name}.yaml", name, T)
        block_pose = _block_pose(rng)
        block_mesh().write_ply(calib_dir / "block.ply")
        groundtruth.write_session(outdir / "ground_truth" / f"{session}_calibration.npz", block_pose, true,
                                  calibration.published, calibration.bad_camera)
        session_ns = (EPOCH_S + s * SESSION_SPACING_S) * 10**9
        tasks.append((_block_take, (outdir, session, (seed, s, 0), session_ns, rig, block_pose)))
        summary_sessions.append({
            "name": session,
            "calibration": sorted(str(p.relative_to(outdir)) for p in calib_dir.glob("*.yaml")),
            "block_mesh": str((calib_dir / "block.ply").relative_to(outdir)),
            "bad_camera": calibration.bad_camera,
        })
        for e in range(episodes):
            index = s * episodes + e
            start_ns = session_ns + (e + 1) * EPISODE_SPACING_S * 10**9
            tasks.append((_episode, (outdir, session, f"{session}_e{index:03d}", (seed, s, index), start_ns, rig,
                                     tuple(grasps), true, calibration.published)))

    results = _run(tasks, workers, say)
    block_takes = [r for r in results if "block_bags" in r]
    for session_summary, take in zip(summary_sessions, block_takes):
        session_summary["block_bags"] = take["block_bags"]
    files = [p for p in outdir.rglob("*") if p.is_file()]
    return {
        "version": SUMMARY_VERSION,
        "seed": seed,
        "resolution": list(resolution),
        "fps": float(fps),
        "sessions": summary_sessions,
        "episodes": [{k: v for k, v in r.items() if k != "message"} for r in results if "block_bags" not in r],
        "sizes": {
            "total_bytes": sum(p.stat().st_size for p in files),
            "bag_bytes": sum(p.stat().st_size for p in files if p.suffix == ".bag"),
        },
        "seconds": round(time.perf_counter() - started, 3),
        "clock_offsets": {"pc1.bag": CLOCK_OFFSETS_S["pc1"], "pc2.bag": CLOCK_OFFSETS_S["pc2"]},
        "cameras": {c: CAMERA_KIND[c] for c in CAMERAS},
        "topics": {f"{b}.bag": bag_topics(b) for b in CLOCK_OFFSETS_S},
    }


def _run(tasks: list, workers: int | None, say: Callable[[str], None]) -> list[dict]:
    """Run (function, args) tasks, in worker processes when more than one; results in task order."""
    workers = min(len(tasks), workers or min(os.cpu_count() or 1, MAX_WORKERS))
    # Spawned workers re-import the parent's __main__ from its file; a script fed on
    # stdin has no such file, so that parent must work alone.
    main_file = getattr(sys.modules["__main__"], "__file__", None)
    if workers <= 1 or (main_file is not None and not os.path.exists(main_file)):
        results = []
        for fn, args in tasks:
            results.append(fn(*args))
            say(results[-1]["message"])
        return results
    # spawn, not fork: Open3D deadlocks in forked children once the parent used it.
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(fn, *args) for fn, args in tasks]
        for future in as_completed(futures):
            say(future.result()["message"])
        return [f.result() for f in futures]


def _block_take(outdir, session, key, start_ns, rig, block_pose) -> dict:
    """The calibration-block recording: the robot hovers still above the platform."""
    seed, s, _ = key
    t0 = time.perf_counter()
    calib_dir = outdir / "calibration" / session
    world = Scene({**static_meshes(), "block": block_mesh().transformed(block_pose)})
    hover = make_T(tcp_rotation(0.0, np.zeros(3)), [*PLATFORM["center_xy"], PLATFORM["top_z"] + BLOCK_HOVER_HEIGHT])
    motion = Motion.solve(plan_hover(hover, BLOCK_HOVER_WIDTH, BLOCK_TAKE_S))
    bags = record(calib_dir / "block", start_ns, motion, lambda t: world, rig, (seed, s, 0, _RECORDING))
    return {
        "block_bags": {b: str(info["path"].relative_to(outdir)) for b, info in bags.items()},
        "message": f"{session}: calibration block take, {time.perf_counter() - t0:.1f} s",
    }


def _episode(outdir, session, name, key, start_ns, rig, grasp_range, true, published) -> dict:
    seed, s, index = key
    t0 = time.perf_counter()
    static = static_meshes()
    grid = platform_grid()
    shape, states, grasps, redraws = _episode_states(name, key, grasp_range)
    meshes = [surface_mesh(grid, occ) for occ in states]
    plan = plan_grasps(grasps)

    # The dough takes its post-grasp shape as the fingers start closing: the
    # fingers then move only through space the squeeze has already emptied.
    worlds: dict[int, Scene] = {}

    def world_at(t: float) -> Scene:
        k = int(np.searchsorted(plan.grasp_start_times, t, side="right"))
        if k not in worlds:
            worlds[k] = Scene({**static, "dough": meshes[k]})
        return worlds[k]

    bag_dir = outdir / "recordings" / session / name
    bags = record(bag_dir, start_ns, Motion.solve(plan), world_at, rig, (seed, s, index, _RECORDING))
    start_s = start_ns / 1e9
    gt_path = outdir / "ground_truth" / f"{name}.npz"
    groundtruth.write_episode(
        gt_path, meshes, np.stack([g.action() for g in grasps]), start_s + np.array(plan.state_times),
        start_s + np.array(plan.grasp_start_times), start_s + np.array(plan.grasp_end_times), true, published, shape,
        np.random.default_rng([seed, s, index, _GROUND_TRUTH]),
    )
    files = {b: str(info["path"].relative_to(outdir)) for b, info in bags.items()}
    size = sum(info["path"].stat().st_size for info in bags.values())
    seconds = round(time.perf_counter() - t0, 3)
    return {
        "name": name,
        "session": session,
        "shape": shape,
        "files": files,
        "ground_truth": str(gt_path.relative_to(outdir)),
        "n_states": len(states),
        "n_grasps": len(grasps),
        "grasp_redraws": redraws,
        "duration_s": round(plan.duration, 3),
        "message_counts": {b: info["counts"] for b, info in bags.items()},
        "bytes": size,
        "seconds": seconds,
        "message": f"{name}: {shape}, {len(grasps)} grasps{f' ({redraws} redrawn)' if redraws else ''}, "
                   f"{size / 1e6:.1f} MB, {seconds:.1f} s",
    }


def _episode_states(name: str, key: tuple[int, int, int], grasp_range: tuple[int, int]) -> tuple[str, list, list, int]:
    """The episode's shape name, dough states (occupancies), grasps and the number of
    grasps redrawn because they could not be squeezed; all from the episode's own
    random stream, so a redraw changes no other episode."""
    seed, s, index = key
    rng = np.random.default_rng([seed, s, index, _EPISODE])
    grid = platform_grid()
    shape = SHAPE_NAMES[index % len(SHAPE_NAMES)]
    states = [make_shape(shape, grid, rng)]
    grasps, redraws = [], 0
    for k in range(int(rng.integers(grasp_range[0], grasp_range[1] + 1))):
        try:
            grasp, after, _, redrawn = sample_and_squeeze(grid, states[-1], rng)
        except RuntimeError as error:  # SqueezeError, or sample_grasp finding no grasp at all
            raise RuntimeError(f"episode {name} (seed {seed}), grasp {k + 1}: {error}") from error
        grasps.append(grasp)
        states.append(after)
        redraws += redrawn
    return shape, states, grasps, redraws


def _block_pose(rng: np.random.Generator) -> np.ndarray:
    """A random pose of the block flat on the platform, clear of the rod, fully on the platform."""
    mesh = block_mesh()
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    half = np.array(PLATFORM["size_xy"]) / 2 - 0.005
    for _ in range(1000):
        offset = rng.uniform(-0.045, 0.045, 2)
        T = make_T(rot_z(rng.uniform(0, 2 * np.pi)), [*(np.array(PLATFORM["center_xy"]) + offset), PLATFORM["top_z"]])
        corners = transform_points(T, mesh.vertices)[:, :2] - PLATFORM["center_xy"]
        rod = transform_points(inv_T(T), rod_points())
        rod_under = ((rod[:, :2] > lo[:2] - 0.002) & (rod[:, :2] < hi[:2] + 0.002)).all(1).any()
        if (np.abs(corners) <= half).all() and not rod_under:
            return T
    raise RuntimeError("could not place the calibration block on the platform")


def _check_arguments(episodes, sessions, seed, resolution, fps, grasps) -> None:
    problems = []
    if episodes < 0:
        problems.append(f"episodes={episodes}: must be >= 0")
    if sessions < 1:
        problems.append(f"sessions={sessions}: must be >= 1")
    if seed < 0:
        problems.append(f"seed={seed}: must be >= 0 (it seeds numpy SeedSequence)")
    if len(resolution) != 2 or min(resolution) < 16:
        problems.append(f"resolution={resolution}: expected (width, height), each >= 16")
    if not fps > 0:
        problems.append(f"fps={fps}: must be > 0")
    if not 1 <= grasps[0] <= grasps[1]:
        problems.append(f"grasps={grasps}: expected (min, max) with 1 <= min <= max")
    if problems:
        raise ValueError("simulate: " + "; ".join(problems))
