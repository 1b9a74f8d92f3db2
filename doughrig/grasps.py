"""Grasps: the finger geometry and a sampler of random but meaningful grasps.

TCP frame (``panda_hand_tcp``): z runs along the fingers towards their tips (down
at a grasp), y is the closing direction.  Finger width w is the gap between the
fingers' inner surfaces, w = panda_finger_joint1 + panda_finger_joint2, so each
joint is w/2 and the finger axes are at y = +-(w/2 + r).  The fingertips are
10 mm beyond the TCP, the fingers' upper ends 45 mm before it.

A sampled grasp approaches along the TCP z axis; it is accepted only if the open
fingers (and the column above them that they descend through) are clear of dough,
both fingers sweep through dough while closing, 3-20 % of the dough is displaced,
the fingers stay clear of the mounting rod and the fingertips stay 2-12 mm above
the platform."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .dough import Grid
from .geometry import inv_T, make_T, rot_z, rotvec, transform_points
from .kinematics import HAND_TCP_OFFSET, R_HAND_READY
from .scene import FINGER_JOINT_Z, FINGER_RADIUS, FINGER_TIP_Z, MAX_FINGER_WIDTH
from .spec import PLATFORM, ROD

TIP_Z = FINGER_TIP_Z - HAND_TCP_OFFSET  # +0.010 in the TCP frame
TOP_Z = FINGER_JOINT_Z - HAND_TCP_OFFSET  # -0.045

MAX_TILT = np.radians(10)
TIP_HEIGHT = (0.002, 0.012)  # lowest fingertip point above the platform top, m
MIN_WIDTH = 0.008
MIN_CLOSING = 0.015  # the fingers close by at least this much
DISPLACED_FRACTION = (0.03, 0.20)
CLEARANCE = 0.002  # open fingers keep this far from the dough, fingers this far from the rod


@dataclass(frozen=True)
class Grasp:
    T_base_tcp: np.ndarray  # TCP pose during the squeeze (the joints are locked)
    width_open: float  # finger width before the grasp
    width_min: float  # finger width when fully closed

    def action(self) -> np.ndarray:
        """Thesis action layout (11,): TCP xyz, first and second column of the TCP
        rotation (base frame), width before the grasp, minimum width."""
        R = self.T_base_tcp[:3, :3]
        return np.concatenate([self.T_base_tcp[:3, 3], R[:, 0], R[:, 1], [self.width_open, self.width_min]]).astype(np.float32)

    def to_tcp(self, points: np.ndarray) -> np.ndarray:
        return transform_points(inv_T(self.T_base_tcp), points)


def finger_region(q: np.ndarray, width_a: float, width_b: float, clearance: float = 0.0, up: float = 0.0) -> np.ndarray:
    """Which TCP-frame points ``q`` (..., 3) lie in the volume swept by the two
    fingers while the width moves between ``width_a`` and ``width_b`` (equal widths:
    the fingers themselves).  ``clearance`` inflates the fingers, ``up`` extends them
    beyond their upper end (the column they descend through)."""
    lo, hi = sorted((width_a / 2 + FINGER_RADIUS, width_b / 2 + FINGER_RADIUS))
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    inside = np.zeros(x.shape, bool)
    for along in (y, -y):
        dy = np.clip(along, lo, hi) - along
        inside |= x**2 + dy**2 < (FINGER_RADIUS + clearance) ** 2
    return inside & (z <= TIP_Z + clearance) & (z >= TOP_Z - up)


def finger_tip_lowest_z(T_base_tcp: np.ndarray, width: float) -> float:
    """Lowest world z of the two fingertip discs at ``width``."""
    R, t = T_base_tcp[:3, :3], T_base_tcp[:3, 3]
    axis = R[:, 2]
    drop = FINGER_RADIUS * np.sqrt(max(0.0, 1 - axis[2] ** 2))
    centres = [t + TIP_Z * axis + s * (width / 2 + FINGER_RADIUS) * R[:, 1] for s in (1, -1)]
    return min(c[2] for c in centres) - drop


def rod_points() -> np.ndarray:
    """Dense samples of the mounting rod (two crossed boxes)."""
    cx, cy = PLATFORM["center_xy"]
    a, th = ROD["arm_length"] / 2, ROD["thickness"] / 2
    z = PLATFORM["top_z"] + np.linspace(0, ROD["height"], 11)
    s_long, s_short = np.linspace(-a, a, 17), np.linspace(-th, th, 5)
    g1 = np.array(np.meshgrid(s_long, s_short, z, indexing="ij")).reshape(3, -1).T
    g2 = g1[:, [1, 0, 2]]
    return np.vstack([g1, g2]) + [cx, cy, 0]


def tcp_rotation(yaw: float, tilt: np.ndarray) -> np.ndarray:
    """TCP orientation: the ready pose's downward hand, turned by ``yaw`` about the
    vertical, then tilted by the horizontal rotation vector ``tilt``."""
    return rotvec(tilt) @ rot_z(yaw) @ R_HAND_READY


def sample_grasp(grid: Grid, occupancy: np.ndarray, rng: np.random.Generator, attempts: int = 1000) -> Grasp:
    """A random grasp on the dough ``occupancy``.

    Proposal: a yaw, a tilt and a target on the dough (half the time near the
    dough's centre, where grasps reshape the most); the open width is the narrowest
    one whose fingers clear the dough plus up to 1 cm; the minimum width is uniform
    below it.  Proposals failing the checks in the module docstring are redrawn."""
    points = grid.points(np.argwhere(occupancy))
    # The top voxel of each dough column decides whether a descending finger hits it.
    heights = np.where(occupancy.any(2), occupancy.shape[2] - 1 - np.argmax(occupancy[:, :, ::-1], axis=2), -1)
    columns = np.argwhere(heights >= 0)
    tops = grid.points(np.column_stack([columns, heights[tuple(columns.T)]]))
    rod = rod_points()
    platform_top = PLATFORM["top_z"]
    centre = points.mean(0)
    near_centre = tops[np.linalg.norm(tops[:, :2] - centre[:2], axis=1) < 0.015]
    for _ in range(attempts):
        # Yaw in [-90, 90) deg covers every grasp: the gripper is symmetric under 180 deg.
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        heading = rng.uniform(0, 2 * np.pi)
        tilt = rng.uniform(0, MAX_TILT) * np.array([np.cos(heading), np.sin(heading), 0.0])
        pool = near_centre if len(near_centre) and rng.random() < 0.5 else tops
        target = pool[rng.integers(len(pool))]
        T = make_T(tcp_rotation(yaw, tilt), [target[0], target[1], platform_top + 0.05])
        # The lower fingertip is lowest at the widest opening, so this bounds every width.
        T[2, 3] += platform_top + rng.uniform(*TIP_HEIGHT) - finger_tip_lowest_z(T, MAX_FINGER_WIDTH)
        narrowest = _straddle_width(transform_points(inv_T(T), tops))
        if narrowest is None:
            continue
        width_open = min(narrowest + rng.uniform(0, 0.01), MAX_FINGER_WIDTH)
        width_min = rng.uniform(MIN_WIDTH, width_open - MIN_CLOSING)
        grasp = Grasp(T, width_open, width_min)
        q = grasp.to_tcp(points)
        if finger_region(q, width_open, width_open, clearance=CLEARANCE, up=0.3).any():
            continue
        swept = finger_region(q, width_open, width_min)
        if not DISPLACED_FRACTION[0] <= swept.mean() <= DISPLACED_FRACTION[1]:
            continue
        if not ((swept & (q[:, 1] > 0)).any() and (swept & (q[:, 1] < 0)).any()):
            continue  # one finger would only push the dough, not squeeze it
        if finger_region(grasp.to_tcp(rod), width_open, width_min, clearance=CLEARANCE).any():
            continue
        return grasp
    raise RuntimeError(f"no valid grasp found in {attempts} attempts; the dough may be too wide for the gripper")


def _straddle_width(tops: np.ndarray) -> float | None:
    """Narrowest open width (>= MIN_WIDTH + MIN_CLOSING) at which both open fingers,
    and the column above them, clear the dough column tops ``tops`` (TCP frame);
    None if the gripper cannot open that wide."""
    reach = FINGER_RADIUS + CLEARANCE
    slab = tops[(np.abs(tops[:, 0]) < reach) & (tops[:, 2] <= TIP_Z + CLEARANCE), 1]
    # A finger axis at offset a (either sign) is blocked by a point at y if
    # |a - y| < reach or |a + y| < reach: blocked intervals centred on +-y.
    a0 = (MIN_WIDTH + MIN_CLOSING) / 2 + FINGER_RADIUS
    c = np.sort(np.concatenate([slab, -slab]))
    c = c[c + reach > a0]
    if len(c) == 0:
        a = a0
    else:
        # Sweep the intervals by start: the first start beyond everything before it is a gap.
        prev_end = np.maximum(a0, np.concatenate([[a0], np.maximum.accumulate(c + reach)[:-1]]))
        gap = np.flatnonzero(c - reach >= prev_end)
        a = prev_end[gap[0]] if len(gap) else (c + reach).max()
    width = 2 * (a - FINGER_RADIUS) + 1e-4
    return width if width <= MAX_FINGER_WIDTH else None
