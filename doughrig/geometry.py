"""Small rigid-transform helpers shared by the rig modules.

Conventions: a 4x4 matrix ``T_a_b`` maps points from frame b into frame a
(``p_a = T_a_b @ p_b``); quaternions are (x, y, z, w) like ROS."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_T(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def translation(t) -> np.ndarray:
    return make_T(np.eye(3), t)


def rot_z(angle: float) -> np.ndarray:
    return Rotation.from_euler("z", angle).as_matrix()


def rotvec(v) -> np.ndarray:
    """Rotation matrix of the axis-angle vector ``v`` (radians)."""
    return Rotation.from_rotvec(v).as_matrix()


def rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """URDF ``rpy``: fixed-axis roll about x, then pitch about y, then yaw about z."""
    return Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()


def inv_T(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    # einsum, not @: OpenBLAS threading makes (N, 3) @ (3, 3) slow on busy machines.
    return np.einsum("ij,kj->ik", points, T[:3, :3]) + T[:3, 3]


def quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternion(s) (..., 4) of rotation matrices (..., 3, 3), with w >= 0."""
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(*R.shape[:-2], 4)
    # A canonical sign keeps the serialised bags bit-stable.
    return np.where(q[..., 3:] < 0, -q, q)


def look_at(eye, target, down_hint) -> np.ndarray:
    """Camera-to-parent transform of a camera at ``eye`` looking at ``target``.

    ROS optical convention: z forward, x right, y down.  ``down_hint`` is the
    parent-frame direction that should appear as "down" in the image."""
    eye, target, down_hint = (np.asarray(v, float) for v in (eye, target, down_hint))
    z = target - eye
    z /= np.linalg.norm(z)
    y = down_hint - (down_hint @ z) * z
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return make_T(np.column_stack([x, y, z]), eye)


def random_unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)
