"""The robot's timeline for one recording, and its joint trajectory.

Grasp cycle (times in seconds from the recording start)::

    hover (still, HOVER_S)                      <- dough state P_0 at its middle
    for each grasp i:
        descend along the finger axis (DESCEND_S, smooth)
        settle (still, SETTLE_S)
        close at CLOSE_SPEED to the minimum width  <- grasp start: fingers start to move
        hold (HOLD_S)                              <- grasp end: fingers closest, about to open
        open at OPEN_SPEED back to the open width
        settle (SETTLE_S), lift back to the hover pose (LIFT_S)
        hover (still, HOVER_S)                  <- dough state P_{i+1} at its middle
        transit to the next grasp's hover pose, adjusting the opening (TRANSIT_S)

The hover pose is the grasp pose moved HOVER_BACKOFF back along the finger axis,
so the fingertips hover ~12 cm above the platform, clear of the dough, and the
wrist cameras see it from ~0.2 m.  During a grasp the arm joints are locked and
only the fingers move, as in the thesis.

The TCP path is planned in Cartesian space (minimum-jerk timing, slerp), solved
with IK at IK_HZ plus every phase boundary, and joints are interpolated linearly
in between; /tf is FK of those joints, so both streams agree exactly and still
phases are exactly still."""

from __future__ import annotations

from bisect import bisect_right
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial.transform import Rotation

from .geometry import inv_T, make_T
from .grasps import Grasp
from .kinematics import Q_READY, T_HAND_TCP, solve_ik

STATE_HZ = 200.0  # /joint_states and /tf
IK_HZ = 25.0
HOVER_S = 1.5
DESCEND_S = 0.8
SETTLE_S = 0.25
CLOSE_SPEED = 0.05  # m/s of finger width
HOLD_S = 0.3
OPEN_SPEED = 0.1
LIFT_S = 0.8
TRANSIT_S = 1.0
HOVER_BACKOFF = 0.11  # m along the finger axis


@dataclass(frozen=True)
class Segment:
    kind: str  # hover, descend, settle, close, hold, open, lift, transit
    t0: float
    t1: float
    pose0: np.ndarray  # TCP pose in panda_link0
    pose1: np.ndarray
    width0: float
    width1: float

    def at(self, t: float) -> tuple[np.ndarray, float]:
        tau = 0.0 if self.t1 == self.t0 else min(max((t - self.t0) / (self.t1 - self.t0), 0.0), 1.0)
        s = tau**3 * (10 - 15 * tau + 6 * tau * tau)  # minimum jerk
        width = self.width0 + (self.width1 - self.width0) * (tau if self.kind in ("close", "open") else s)
        if self.kind in ("descend", "lift", "transit"):
            turn = Rotation.from_matrix(self.pose1[:3, :3] @ self.pose0[:3, :3].T).as_rotvec()
            R = Rotation.from_rotvec(s * turn).as_matrix() @ self.pose0[:3, :3]
            return make_T(R, (1 - s) * self.pose0[:3, 3] + s * self.pose1[:3, 3]), width
        return self.pose0, width


@dataclass(frozen=True)
class Plan:
    segments: tuple[Segment, ...]
    state_times: tuple[float, ...]  # middle of each still hover: P_0 .. P_G
    grasp_start_times: tuple[float, ...]
    grasp_end_times: tuple[float, ...]

    @property
    def duration(self) -> float:
        return self.segments[-1].t1

    @cached_property
    def _ends(self) -> list[float]:
        return [s.t1 for s in self.segments]

    def segment(self, t: float) -> Segment:
        return self.segments[min(bisect_right(self._ends, t), len(self.segments) - 1)]

    def boundaries(self) -> np.ndarray:
        return np.array([self.segments[0].t0] + [s.t1 for s in self.segments])


def hover_pose(T_tcp: np.ndarray) -> np.ndarray:
    return make_T(T_tcp[:3, :3], T_tcp[:3, 3] - HOVER_BACKOFF * T_tcp[:3, 2])


def plan_grasps(grasps: list[Grasp]) -> Plan:
    segments: list[Segment] = []
    states, starts, ends = [], [], []

    def add(kind, duration, pose0, pose1, width0, width1):
        t0 = segments[-1].t1 if segments else 0.0
        segments.append(Segment(kind, t0, t0 + duration, pose0, pose1, width0, width1))
        return segments[-1]

    def hover(pose, width):
        seg = add("hover", HOVER_S, pose, pose, width, width)
        states.append((seg.t0 + seg.t1) / 2)

    for i, g in enumerate(grasps):
        above, at = hover_pose(g.T_base_tcp), g.T_base_tcp
        wo, wm = g.width_open, g.width_min
        if i == 0:
            hover(above, wo)
        add("descend", DESCEND_S, above, at, wo, wo)
        add("settle", SETTLE_S, at, at, wo, wo)
        starts.append(add("close", (wo - wm) / CLOSE_SPEED, at, at, wo, wm).t0)
        ends.append(add("hold", HOLD_S, at, at, wm, wm).t1)
        add("open", (wo - wm) / OPEN_SPEED, at, at, wm, wo)
        add("settle", SETTLE_S, at, at, wo, wo)
        add("lift", LIFT_S, at, above, wo, wo)
        hover(above, wo)
        if i + 1 < len(grasps):
            nxt = grasps[i + 1]
            add("transit", TRANSIT_S, above, hover_pose(nxt.T_base_tcp), wo, nxt.width_open)
    return Plan(tuple(segments), tuple(states), tuple(starts), tuple(ends))


def plan_hover(T_tcp: np.ndarray, width: float, duration: float) -> Plan:
    """The robot holding still (the calibration-block recording)."""
    return Plan((Segment("hover", 0.0, duration, T_tcp, T_tcp, width, width),), (duration / 2,), (), ())


@dataclass(frozen=True)
class Motion:
    """Joint trajectory of a plan: IK knots, linearly interpolated."""

    plan: Plan
    knot_times: np.ndarray
    knot_joints: np.ndarray  # (M, 7)

    @staticmethod
    def solve(plan: Plan) -> "Motion":
        grid = np.arange(0.0, plan.duration, 1 / IK_HZ)
        times = np.unique(np.concatenate([grid, plan.boundaries()]))
        q = Q_READY
        joints = []
        for t in times:
            pose, _ = plan.segment(t).at(t)
            q = solve_ik(pose @ inv_T(T_HAND_TCP), q)
            joints.append(q)
        return Motion(plan, times, np.array(joints))

    def joints(self, t: np.ndarray) -> np.ndarray:
        """Arm joints (N, 7) at times ``t`` (N,)."""
        t = np.atleast_1d(t)
        return np.column_stack([np.interp(t, self.knot_times, self.knot_joints[:, j]) for j in range(7)])

    def width(self, t: np.ndarray) -> np.ndarray:
        return np.array([self.plan.segment(x).at(x)[1] for x in np.atleast_1d(t)])
