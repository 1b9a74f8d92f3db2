"""Hand-eye calibration results as easy_handeye would save them, with the errors
the thesis reports: each camera's published pose is off by 5-8 mm in a random
direction and 0.5-1.0 deg about a random axis through the camera, except one
static camera per session (drawn at random), which is off by ~15 mm (14-16 mm).

easy_handeye conventions: static cameras are eye-on-base calibrations
(``transformation`` = pose of ``camN_color_optical_frame`` in ``panda_link0``),
wrist cameras eye-in-hand (pose in ``panda_hand``).  In matrix terms the
transformation is parent <- camera: it maps camera-frame points into the parent."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .geometry import make_T, quat_xyzw, random_unit_vector, rotvec
from .spec import BASE_FRAME, HAND_FRAME, STATIC_CAMERAS, optical_frame

TRANSLATION_ERROR_M = (0.005, 0.008)
BAD_TRANSLATION_ERROR_M = (0.014, 0.016)
ROTATION_ERROR_DEG = (0.5, 1.0)


@dataclass(frozen=True)
class Calibration:
    published: dict[str, np.ndarray]  # camera -> parent <- camera, as written to the YAML
    bad_camera: str


def inject_errors(true_poses: dict[str, np.ndarray], rng: np.random.Generator) -> Calibration:
    bad = STATIC_CAMERAS[rng.integers(len(STATIC_CAMERAS))]
    published = {}
    for name, T in true_poses.items():
        shift = random_unit_vector(rng) * rng.uniform(*(BAD_TRANSLATION_ERROR_M if name == bad else TRANSLATION_ERROR_M))
        turn = rotvec(random_unit_vector(rng) * np.radians(rng.uniform(*ROTATION_ERROR_DEG)))
        published[name] = make_T(turn @ T[:3, :3], T[:3, 3] + shift)
    return Calibration(published, bad)


def write_yaml(path: Path, camera: str, T_parent_cam: np.ndarray) -> None:
    eye_on_hand = camera not in STATIC_CAMERAS
    mode = "eye_on_hand" if eye_on_hand else "eye_on_base"
    x, y, z = (float(v) for v in T_parent_cam[:3, 3])
    qx, qy, qz, qw = (float(v) for v in quat_xyzw(T_parent_cam[:3, :3]))
    doc = {
        "parameters": {
            "eye_on_hand": eye_on_hand,
            "freehand_robot_movement": False,
            "move_group": "panda_arm",
            "move_group_namespace": "/",
            "namespace": f"/easy_handeye_{camera}_{mode}/",
            "robot_base_frame": BASE_FRAME,
            "robot_effector_frame": HAND_FRAME,
            "tracking_base_frame": optical_frame(camera),
            "tracking_marker_frame": "aruco_marker_frame",
        },
        "transformation": {"x": x, "y": y, "z": z, "qx": qx, "qy": qy, "qz": qz, "qw": qw},
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
