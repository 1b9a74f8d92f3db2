"""Franka Panda forward and inverse kinematics (numbers copied from the Panda URDF,
example-robot-data ``panda.urdf``).

The rig plans the hand in Cartesian space, solves IK at a modest rate and
interpolates joints; ``/tf`` is then FK of the published ``/joint_states``, the way
``robot_state_publisher`` does it, so joint states and tf always agree."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .geometry import make_T, rot_z, rpy, translation

# (xyz, rpy) of panda_joint1..7 relative to the parent link; every axis is +z.
_JOINT_ORIGINS = [
    make_T(rpy(*r), t)
    for t, r in [
        ((0, 0, 0.333), (0, 0, 0)),
        ((0, 0, 0), (-np.pi / 2, 0, 0)),
        ((0, -0.316, 0), (np.pi / 2, 0, 0)),
        ((0.0825, 0, 0), (np.pi / 2, 0, 0)),
        ((-0.0825, 0.384, 0), (-np.pi / 2, 0, 0)),
        ((0, 0, 0), (np.pi / 2, 0, 0)),
        ((0.088, 0, 0), (np.pi / 2, 0, 0)),
    ]
]
JOINT_LOWER = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
JOINT_UPPER = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
# The Franka "ready" pose: hand pointing straight down; IK is pulled towards it.
Q_READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])

# Fixed joints of the URDF: link7 -> link8 -> hand -> hand_tcp, hand -> fingers.
T_LINK7_LINK8 = translation((0, 0, 0.107))
T_LINK8_HAND = make_T(rot_z(-np.pi / 4), (0, 0, 0))
T_LINK7_HAND = T_LINK7_LINK8 @ T_LINK8_HAND
HAND_TCP_OFFSET = 0.1034
T_HAND_TCP = translation((0, 0, HAND_TCP_OFFSET))
FINGER_JOINT_Z = 0.0584  # panda_finger_joint origin on the hand z axis


def joint_transforms(q: np.ndarray) -> np.ndarray:
    """panda_link{i-1} <- panda_link{i} for i = 1..7, for joint vectors ``q`` (N, 7) -> (N, 7, 4, 4)."""
    q = np.atleast_2d(q)
    c, s = np.cos(q), np.sin(q)
    Rz = np.zeros((*q.shape, 4, 4))
    Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1] = c, -s, s, c
    Rz[..., 2, 2] = Rz[..., 3, 3] = 1.0
    return np.stack(_JOINT_ORIGINS) @ Rz


def link_poses(q: np.ndarray) -> np.ndarray:
    """Poses of panda_link1..7 in panda_link0 for joint vectors ``q`` (N, 7) -> (N, 7, 4, 4)."""
    local = joint_transforms(q)
    out = np.empty_like(local)
    out[:, 0] = local[:, 0]
    for i in range(1, 7):
        out[:, i] = out[:, i - 1] @ local[:, i]
    return out


def hand_pose(q: np.ndarray) -> np.ndarray:
    """panda_link0 <- panda_hand for one joint vector (7,)."""
    return link_poses(q)[0, 6] @ T_LINK7_HAND


def _jacobian(links: np.ndarray, p_hand: np.ndarray) -> np.ndarray:
    """Geometric Jacobian (6, 7) of the hand origin; ``links`` (7, 4, 4)."""
    J = np.empty((6, 7))
    for i in range(7):
        z, o = links[i, :3, 2], links[i, :3, 3]
        J[:3, i] = np.cross(z, p_hand - o)
        J[3:, i] = z
    return J


def solve_ik(T_target_hand: np.ndarray, q_init: np.ndarray, iters: int = 200, tol: float = 1e-7) -> np.ndarray:
    """Damped least squares IK for the hand pose.

    While far from the target a null-space term pulls the redundant joint towards
    Q_READY (so the elbow stays in a natural place); close to it, plain Newton steps
    converge quadratically.  Raises ValueError when the pose is not reached (the rig
    only asks for poses well inside the workspace, so this indicates a planning bug)."""
    q = np.array(q_init, float)
    for _ in range(iters):
        links = link_poses(q)[0]
        T = links[6] @ T_LINK7_HAND
        err = np.concatenate(
            [T_target_hand[:3, 3] - T[:3, 3], Rotation.from_matrix(T_target_hand[:3, :3] @ T[:3, :3].T).as_rotvec()]
        )
        err_norm = np.linalg.norm(err)
        if err_norm < tol:
            return q
        J = _jacobian(links, T[:3, 3])
        J_pinv = J.T @ np.linalg.inv(J @ J.T + 1e-8 * np.eye(6))
        step = J_pinv @ err
        if err_norm > 1e-4:
            step += (np.eye(7) - J_pinv @ J) @ (0.1 * (Q_READY - q))
        q = np.clip(q + step, JOINT_LOWER, JOINT_UPPER)
    raise ValueError(f"Panda IK did not converge for hand pose\n{T_target_hand}\n(residual {np.linalg.norm(err):.2e})")


# The hand orientation in the ready pose; grasp yaws are measured from it.
R_HAND_READY = hand_pose(Q_READY)[:3, :3]
