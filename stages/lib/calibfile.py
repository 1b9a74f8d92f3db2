"""easy_handeye calibration results (YAML) -> a 4x4 camera pose.

easy_handeye writes two blocks: `parameters:` (eye_on_hand, robot_base_frame,
robot_effector_frame, tracking_base_frame, ...) and `transformation:` (x, y, z, qx, qy,
qz, qw). The transformation is the tf it publishes: parent = robot_base_frame
(eye-on-base) or robot_effector_frame (eye-in-hand), child = tracking_base_frame (the
camera). So the matrix maps points in the camera frame to the parent frame. The camera
frame is the optical frame when, as usual, the marker tracker reports poses in the
image's frame. Older easy_handeye versions wrote the parameters at the top level; both
layouts are read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from doughbuild.stage import StageError

TRANSFORM_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
# Every state re-reads the session's calibration files; libyaml parses them ~10x faster.
SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
# A hand-edited or truncated quaternion is an error; float round-off in the file is not.
QUATERNION_NORM_TOLERANCE = 1e-3


@dataclass(frozen=True)
class HandEyeCalibration:
    path: str
    eye_on_hand: bool
    parent_frame: str    # robot_base_frame (eye-on-base) or robot_effector_frame (eye-in-hand)
    camera_frame: str    # tracking_base_frame
    matrix: np.ndarray   # (4, 4) float64, parent <- camera


def pose_matrix(xyz, quat_xyzw) -> np.ndarray:
    """4x4 from a translation and an (x, y, z, w) quaternion."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    m[:3, 3] = xyz
    return m


def read_calibration(path: str | Path) -> HandEyeCalibration:
    path = Path(path)
    try:
        doc = yaml.load(path.read_text(), Loader=SAFE_LOADER)
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise StageError(f"calibration file {path}: cannot be read as YAML: {e}") from None
    if not isinstance(doc, dict):
        raise StageError(f"calibration file {path}: expected an easy_handeye mapping with "
                         f"'parameters' and 'transformation', got {type(doc).__name__}")
    params = doc.get("parameters", doc)
    transform = doc.get("transformation")
    if not isinstance(params, dict):
        raise StageError(f"calibration file {path}: field 'parameters' must be a mapping")
    if not isinstance(transform, dict):
        raise StageError(f"calibration file {path}: missing field 'transformation' (a mapping of {', '.join(TRANSFORM_FIELDS)})")

    def field(block: dict, name: str, where: str):
        if name not in block:
            raise StageError(f"calibration file {path}: missing field '{where}{name}'")
        return block[name]

    eye_on_hand = field(params, "eye_on_hand", "parameters.")
    if not isinstance(eye_on_hand, bool):
        raise StageError(f"calibration file {path}: field 'parameters.eye_on_hand' must be true or false, got {eye_on_hand!r}")
    parent_key = "robot_effector_frame" if eye_on_hand else "robot_base_frame"
    frames = {}
    for key in (parent_key, "tracking_base_frame"):
        value = field(params, key, "parameters.")
        if not isinstance(value, str) or not value:
            raise StageError(f"calibration file {path}: field 'parameters.{key}' must be a frame name, got {value!r}")
        frames[key] = value.lstrip("/")

    values = {}
    for name in TRANSFORM_FIELDS:
        v = field(transform, name, "transformation.")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise StageError(f"calibration file {path}: field 'transformation.{name}' must be a finite number, got {v!r}")
        values[name] = float(v)
    quat = np.array([values["qx"], values["qy"], values["qz"], values["qw"]])
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise StageError(f"calibration file {path}: field 'transformation.q*' is not a unit quaternion (norm {norm:.6f})")
    matrix = pose_matrix([values["x"], values["y"], values["z"]], quat / norm)
    return HandEyeCalibration(str(path), eye_on_hand, frames[parent_key], frames["tracking_base_frame"], matrix)


def find_calibration(files: list[str], name: str, context: str) -> HandEyeCalibration:
    """The session calibration file called `name` (matched on the file name), parsed."""
    matches = [f for f in files if Path(f).name == name]
    if not matches:
        have = sorted(Path(f).name for f in files)
        raise StageError(f"{context}: no calibration file named {name!r} among the session's calibration files {have}")
    if len(matches) > 1:
        raise StageError(f"{context}: calibration file name {name!r} is ambiguous: {sorted(matches)}")
    return read_calibration(matches[0])
