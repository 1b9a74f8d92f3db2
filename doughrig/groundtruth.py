"""Ground-truth files for evaluating the pipeline (stages never read them).

``ground_truth/<episode>.npz``:
  surface_points (S, 20000, 3) f4   uniform samples of each state's true surface, bottom included, m, panda_link0
  volume (S,) f8                    m^3, of the state meshes
  mesh_vertices_<k>, mesh_faces_<k> state k's closed surface mesh
  actions (G, 11) f4                TCP xyz; TCP rotation columns 0 and 1 (its x and y axes, base frame); width before; min width
  state_times (S,) f8               robot-clock (pc1) epoch seconds of the still hovers chosen as states
  grasp_start_times, grasp_end_times (G,) f8   fingers start closing / fingers closest, about to open
  camera_names (C,), extrinsics_true, extrinsics_published (C, 4, 4)
                                    parent <- camera: base for static cameras, panda_hand for wrist cameras
  shape                             the initial shape's name
S = G + 1 states: P_0 is the hover before grasp 1, P_{i+1} the hover after grasp i.

``ground_truth/<session>_calibration.npz``:
  block_pose_true (4, 4)            panda_link0 <- block frame (origin at the block's bottom centre)
  camera_names, extrinsics_true, extrinsics_published, bad_camera
  clock_offset_names, clock_offsets (seconds each bag's clock is ahead of pc1's)"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .dough import mesh_volume, sample_surface
from .scene import Mesh
from .spec import CAMERAS, CLOCK_OFFSETS_S

SURFACE_POINTS = 20000


def _extrinsics(poses: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([poses[c] for c in CAMERAS])


def write_episode(path: Path, meshes: list[Mesh], actions: np.ndarray, state_times, grasp_start_times, grasp_end_times,
                  true_poses: dict[str, np.ndarray], published: dict[str, np.ndarray], shape: str,
                  rng: np.random.Generator) -> None:
    arrays = {
        "surface_points": np.stack([sample_surface(m, SURFACE_POINTS, rng) for m in meshes]).astype(np.float32),
        "volume": np.array([mesh_volume(m) for m in meshes]),
        "actions": actions.astype(np.float32),
        "state_times": np.asarray(state_times, float),
        "grasp_start_times": np.asarray(grasp_start_times, float),
        "grasp_end_times": np.asarray(grasp_end_times, float),
        "camera_names": np.array(CAMERAS),
        "extrinsics_true": _extrinsics(true_poses),
        "extrinsics_published": _extrinsics(published),
        "shape": np.array(shape),
    }
    for k, m in enumerate(meshes):
        arrays[f"mesh_vertices_{k}"] = m.vertices.astype(np.float32)
        arrays[f"mesh_faces_{k}"] = m.faces
    _save(path, arrays)


def write_session(path: Path, block_pose: np.ndarray, true_poses, published, bad_camera: str) -> None:
    _save(path, {
        "block_pose_true": block_pose,
        "camera_names": np.array(CAMERAS),
        "extrinsics_true": _extrinsics(true_poses),
        "extrinsics_published": _extrinsics(published),
        "bad_camera": np.array(bad_camera),
        "clock_offset_names": np.array(list(CLOCK_OFFSETS_S)),
        "clock_offsets": np.array(list(CLOCK_OFFSETS_S.values())),
    })


def _save(path: Path, arrays: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)
