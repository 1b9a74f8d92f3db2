"""Key frames and grasp actions from the robot state alone (thesis 4.1.2 and 4.3.2).

The only pass over a whole episode: it reads /joint_states and /tf (a few MB), never an
image. The finger width w(t) is the sum of the finger joints.

- Grasp start: the last sample before the fingers start closing. The thesis rule is
  "velocity zero, acceleration non-zero"; on the smoothed width we find closing phases
  (dw/dt < -velocity_eps), keep those whose onset accelerates by at least accel_eps,
  that close by at least min_close and during most of which the hand is still (the arm
  is locked while squeezing; a width adjusted in transit is no grasp), then step back to
  the last raw sample still on the rest plateau (within the measured width noise),
  because smoothing blurs the onset earlier, when the arm may still be descending.
- Grasp end: the last sample at the minimum width (fingers closest, about to reopen).
- "Still": the smoothed hand moves slower than still_speed and turns slower than
  still_angular_speed (tf base -> hand, sampled at the joint-state times).
- Dough states: a hover frame is a sample at the centre of a hover_still_time window in
  which the hand is still, with the hand at least hover_min_lift above its height at the
  grasp. P_0 is the last hover frame before the first grasp; P_{i+1} the first hover
  frame after grasp i ends (and before grasp i+1). Ingest matches camera frames up to
  its max_skew away, so hover_still_time >= 2 * max_skew keeps them inside the hover.
- Action per grasp: TCP position in the base frame, the first and second column of the
  TCP rotation, the width before the grasp and the minimum width (11 floats).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams

from stages.lib.bagio import Recording, TfBuffer, context_of
from doughbuild.stage import StageError
from stages.lib.recording import RecordingSpec, RobotSpec

# Width changes below this are not motion even on noise-free data (encoder resolution).
WIDTH_RESOLUTION_M = 1e-6
# Median absolute deviation -> standard deviation for Gaussian noise.
MAD_TO_SIGMA = 1.4826
# A raw sample within this many noise sigmas of the rest width still counts as at rest.
REST_SIGMAS = 4.0


class KeyframeParams(StageParams):

    recording: RecordingSpec = Field(default_factory=RecordingSpec, description="the recording description")
    smooth_window: float = Field(0.05, gt=0, description="moving-average window (s) for width and hand position before differentiating")
    velocity_eps: float = Field(0.005, gt=0, description="finger-width speed (m/s) below which the fingers are at rest")
    accel_eps: float = Field(0.05, ge=0, description="width acceleration (m/s^2) a grasp onset must reach; slower creeping is not a grasp")
    min_close: float = Field(0.005, gt=0, description="minimum width decrease (m) for a closing to count as a grasp")
    still_speed: float = Field(0.005, gt=0, description="hand speed (m/s) below which the arm is still, "
                                                      "as it must be while squeezing and at a hover frame")
    still_angular_speed: float = Field(0.05, gt=0, description="hand angular speed (rad/s) below which the arm is still")
    hover_still_time: float = Field(0.4, gt=0, description="length (s) of the still window centred on a hover frame; "
                                                         ">= 2 x ingest max_skew keeps matched frames in the hover")
    hover_min_lift: float = Field(0.02, description="height (m) of the hand above its grasp height for a hover frame")


@dataclass(frozen=True)
class Grasp:
    start: int          # index into the width trace
    end: int
    width_before: float
    width_min: float


def finger_width(rec: Recording, robot: RobotSpec, batches) -> tuple[np.ndarray, np.ndarray, str]:
    """(times, width, bag file) from joint-state batches; width = sum of the finger joints."""
    times, widths, seen, bag = [], [], set(), ""
    for _, bag_file, conn, record, raws in batches:
        for names, stamps, positions in bag_file.joint_samples(conn, raws, record):
            seen.update(names)
            if not set(robot.finger_joints) <= set(names) or positions.shape[1] != len(names):
                continue
            times.append(stamps)
            widths.append(positions[:, [names.index(j) for j in robot.finger_joints]].sum(axis=1))
            bag = str(bag_file.path)
    if not times:
        raise StageError(f"{rec.context}: no {robot.joint_states} message in {rec.names()} carries positions of "
                         f"all of {robot.finger_joints}; joint names seen: {sorted(seen) or 'none (topic empty)'}")
    t, w = np.concatenate(times), np.concatenate(widths)
    order = np.argsort(t, kind="stable")
    t, w = t[order], w[order]
    keep = np.append(True, np.diff(t) > 0)   # repeated stamps carry no new information
    if keep.sum() < 3:
        raise StageError(f"{rec.context}: {robot.joint_states} in {bag} has {keep.sum()} distinct stamps; "
                         "a width trace needs at least 3")
    return t[keep], w[keep], bag


def smooth(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples (odd), edges padded with the end values."""
    if n <= 1:
        return x.astype(np.float64)
    pad = [(n // 2, n // 2)] + [(0, 0)] * (x.ndim - 1)
    c = np.cumsum(np.pad(x.astype(np.float64), pad, mode="edge"), axis=0)
    c = np.concatenate([np.zeros((1,) + x.shape[1:]), c])
    return (c[n:] - c[:-n]) / n


def window_samples(t: np.ndarray, seconds: float) -> int:
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    return max(1, int(round(seconds / dt))) | 1


def _runs(labels: np.ndarray, max_gap: int) -> list[tuple[int, int, int]]:
    """(sign, first, last) of the motion phases. Same-sign runs split by at most `max_gap`
    rest samples are one phase: noise flickers the velocity around its threshold."""
    runs = []
    for i in np.flatnonzero(labels):
        s = int(labels[i])
        if runs and runs[-1][0] == s and i - runs[-1][2] <= max_gap + 1:
            runs[-1][2] = int(i)
        else:
            runs.append([s, int(i), int(i)])
    return [tuple(r) for r in runs]


def detect_grasps(t: np.ndarray, w: np.ndarray, still: np.ndarray, p: KeyframeParams) -> tuple[list[Grasp], dict]:
    """Grasps in a finger-width trace (`still`: where the hand is still), and counts of the
    closing phases rejected and why."""
    n = window_samples(t, p.smooth_window)
    ws = smooth(w, n)
    v = np.gradient(ws, t)
    a = np.gradient(v, t)
    labels = np.where(v < -p.velocity_eps, -1, np.where(v > p.velocity_eps, 1, 0))
    rest_tol = max(REST_SIGMAS * MAD_TO_SIGMA * float(np.median(np.abs(w - ws))), WIDTH_RESOLUTION_M)
    runs = _runs(labels, n)
    grasps, rejected = [], {"starts_closing": 0, "gradual": 0, "small": 0, "hand_moving": 0}
    for k, (sign, first, last) in enumerate(runs):
        if sign > 0:
            continue
        if first == 0:
            rejected["starts_closing"] += 1   # no rest before it: its starting width is unknown
            continue
        i0 = first - 1                        # last smoothed sample before the closing phase
        if a[i0:first + n].min() > -p.accel_eps:
            rejected["gradual"] += 1
            continue
        # The minimum lies before the fingers have reopened (the smoothed opening starts
        # early, so search to its end) and before any later closing; else before the trace ends.
        later = runs[k + 1:]
        stop = min(next((last for s, _, last in later if s > 0), len(w) - 1),
                   next((f - 1 for s, f, _ in later if s < 0), len(w) - 1))
        seg = w[i0:stop + 1]
        bottom = int(np.argmin(seg))
        rest = w[max(0, i0 - n):i0 + 1][labels[max(0, i0 - n):i0 + 1] == 0]
        w0 = float(np.median(rest)) if rest.size else float(w[i0])
        on_rest = np.flatnonzero(seg[:bottom + 1] >= w0 - rest_tol)
        start = i0 + int(on_rest[-1]) if on_rest.size else i0
        near_min = np.flatnonzero(seg[bottom:] <= seg[bottom] + rest_tol)
        # the bottom plateau ends where the width first rises out of it
        gaps = np.flatnonzero(np.diff(near_min) > 1)
        end = i0 + bottom + int(near_min[gaps[0]] if gaps.size else near_min[-1])
        w_min = float(np.median(w[i0 + bottom:end + 1]))
        if w0 - w_min < p.min_close:
            rejected["small"] += 1
            continue
        # Smoothing may blur a descent's end into the first samples, so "still" is a majority.
        if still[start:end + 1].mean() < 0.5:
            rejected["hand_moving"] += 1
            continue
        grasps.append(Grasp(start, end, w0, w_min))
    return grasps, rejected


def hand_still(t: np.ndarray, hand: np.ndarray, p: KeyframeParams) -> np.ndarray:
    """Where the hand (N, 4, 4 poses) neither translates nor rotates, after smoothing."""
    n = window_samples(t, p.smooth_window)
    speed = np.linalg.norm(np.gradient(smooth(hand[:, :3, 3], n), t, axis=0), axis=1)
    # rotation angle between successive samples: trace(R1 R0^T) = 1 + 2 cos(angle)
    cos = (np.einsum("nij,nij->n", hand[1:, :3, :3], hand[:-1, :3, :3]) - 1) / 2
    turn = np.arccos(np.clip(cos, -1.0, 1.0)) / np.diff(t)
    angular = smooth(np.concatenate([turn[:1], (turn[1:] + turn[:-1]) / 2, turn[-1:]]), n)
    return (speed < p.still_speed) & (angular < p.still_angular_speed)


def _hover_mask(t: np.ndarray, still: np.ndarray, p: KeyframeParams) -> np.ndarray:
    """Samples at the centre of a hover_still_time window in which the hand stays still."""
    mask = np.zeros(len(t), dtype=bool)
    half = p.hover_still_time / 2
    for first, last in _intervals(still):
        mask[first:last + 1] = (t[first:last + 1] >= t[first] + half) & (t[first:last + 1] <= t[last] - half)
    return mask


def _intervals(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2], edges[1::2] - 1))


def _state_times(t, z, still, grasps: list[Grasp], p: KeyframeParams, context: str) -> np.ndarray:
    idx = np.arange(len(t))
    hover = _hover_mask(t, still, p)
    states = []
    for i, g in enumerate([grasps[0]] + grasps):
        lifted = z >= z[g.start] + p.hover_min_lift
        if i == 0:
            span = idx < g.start
            cand = idx[hover & lifted & span]
            pick, what = (cand[-1] if cand.size else None), "before grasp 1"
        else:
            nxt = grasps[i].start if i < len(grasps) else len(t)
            span = (idx > g.end) & (idx < nxt)
            cand = idx[hover & lifted & span]
            pick, what = (cand[0] if cand.size else None), f"after grasp {i} (t={t[g.end]:.3f}..{t[min(nxt, len(t) - 1)]:.3f})"
        if pick is None:
            lift = float(z[span].max() - z[g.start]) if span.any() else 0.0
            longest = max((t[b] - t[a] for a, b in _intervals(still & lifted & span)), default=0.0)
            raise StageError(
                f"{context}: no hover frame {what}: need the hand still (< {p.still_speed} m/s) for "
                f"{p.hover_still_time} s at >= {p.hover_min_lift} m above its grasp height; there it rises at most "
                f"{lift:.3f} m above it and stays still up there for at most {longest:.2f} s")
        states.append(t[pick])
    return np.asarray(states, dtype=np.float64)


def keyframes(bags: list[str], params: KeyframeParams, partition: dict | None = None) -> dict:
    """Episode level: key-frame (dough state) times, grasp times and 11-D actions."""
    context = context_of(partition)
    robot = params.recording.robot
    with Recording(bags, params.recording.clock_offset, context) as rec:
        topics = [robot.joint_states, robot.tf] + ([robot.tf_static] if rec.has(robot.tf_static) else [])
        batches = list(rec.batches(topics))    # one pass: these topics share chunks
        tf = TfBuffer(context)
        for batch in batches:
            if batch[0] != robot.joint_states:
                tf.add(*batch[1:], static=batch[0] == robot.tf_static)
        t, w, js_bag = finger_width(rec, robot, [b for b in batches if b[0] == robot.joint_states])

    hand = tf.lookup(robot.base_frame, robot.hand_frame, t)
    still = hand_still(t, hand, params)
    grasps, rejected = detect_grasps(t, w, still, params)
    stats = {"min": float(w.min()), "max": float(w.max()), "median": float(np.median(w)),
             "samples": int(len(w)), "rate_hz": float((len(t) - 1) / (t[-1] - t[0])) if len(t) > 1 else 0.0}
    if not grasps:
        raise StageError(
            f"{context}: no grasp found in {robot.joint_states} of {js_bag}: width "
            f"{'+'.join(robot.finger_joints)} ranges {stats['min']:.4f}..{stats['max']:.4f} m "
            f"(median {stats['median']:.4f}) over {stats['samples']} samples, {t[-1] - t[0]:.1f} s; a grasp "
            f"closes by >= {params.min_close} m at > {params.velocity_eps} m/s with the hand still "
            f"(rejected closings: {rejected})")
    times = _state_times(t, hand[:, 2, 3], still, grasps, params, context)

    starts = np.array([t[g.start] for g in grasps])
    tcp = tf.lookup(robot.base_frame, robot.tcp_frame, starts)
    widths = np.array([[g.width_before, g.width_min] for g in grasps])
    actions = np.concatenate([tcp[:, :3, 3], tcp[:, :3, 0], tcp[:, :3, 1], widths], axis=1).astype(np.float32)
    return {
        "times": times,
        "grasp_start": starts,
        "grasp_end": np.array([t[g.end] for g in grasps]),
        "actions": actions,
        "width_t": t,
        "width": w.astype(np.float32),
        "attrs": {
            "partitions": [str(k) for k in range(len(times))],
            "session": (partition or {}).get("session"),  # publish's meta/session
            "n_states": len(times),
            "n_grasps": len(grasps),
            "width": stats,
            "rejected_closings": rejected,
        },
    }
