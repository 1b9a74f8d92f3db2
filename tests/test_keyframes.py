"""Key frames and actions: on robot-state bags written here with known grasps (with and
without noise), and on the simulated rig's episodes against its ground truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from doughbuild.stage import StageError
from stages.keyframes import KeyframeParams, detect_grasps, keyframes
from stages.lib.recording import RecordingSpec
from tests.support.bags import EMPTY, Msgs, write_bag
from tests.support.rig import rig_episode, rig_recording_spec, simulated_rig

TCP_OFFSET = 0.1034          # panda_hand -> panda_hand_tcp along the hand z axis (URDF)
ARM = [f"panda_joint{i}" for i in range(1, 8)]
FINGERS = ["panda_finger_joint1", "panda_finger_joint2"]


@dataclass
class GraspPlan:
    x: float
    y: float
    yaw: float           # rad
    tilt: float          # rad about the hand x axis
    z: float             # hand height during the grasp
    width_min: float


def _smooth01(s):
    s = np.clip(s, 0, 1)
    return s * s * (3 - 2 * s)


def hand_rotation(yaw, tilt):
    return (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi + tilt)).as_matrix()


def robot_trace(plans, rate=100.0, hover_z=0.30, w_open=0.08, close_speed=0.04, end_hover=1.0):
    """Time samples of (hand xyz, yaw, tilt, width) for: hover, then per grasp descend ->
    close at constant speed -> hold -> open -> lift -> hover -> move to the next grasp.
    Returns t, pose rows, width, and the true grasp-start times and hover windows."""
    keys = []   # (t, x, y, z, yaw, tilt, w), interpolated with smoothstep except the finger ramps
    t, first = 0.0, plans[0]
    keys.append((t, first.x, first.y, hover_z, first.yaw, first.tilt, w_open))
    hovers, starts = [], []
    t += 1.5
    hovers.append((0.0, t))
    for i, g in enumerate(plans):
        if i:
            keys.append((t, keys[-1][1], keys[-1][2], hover_z, keys[-1][4], keys[-1][5], w_open))
            t += 0.8                                              # move at hover height
            keys.append((t, g.x, g.y, hover_z, g.yaw, g.tilt, w_open))
            t += 0.5                                              # hover above the next grasp
        keys.append((t, g.x, g.y, hover_z, g.yaw, g.tilt, w_open))
        t += 0.6                                                  # descend; closing starts on arrival
        keys.append((t, g.x, g.y, g.z, g.yaw, g.tilt, w_open))
        starts.append(t)
        t += (w_open - g.width_min) / close_speed
        keys.append((t, g.x, g.y, g.z, g.yaw, g.tilt, g.width_min))
        t += 0.2                                                  # hold
        keys.append((t, g.x, g.y, g.z, g.yaw, g.tilt, g.width_min))
        t += 0.3                                                  # open
        keys.append((t, g.x, g.y, g.z, g.yaw, g.tilt, w_open))
        t += 0.6                                                  # lift
        keys.append((t, g.x, g.y, hover_z, g.yaw, g.tilt, w_open))
        hover_start = t
        t += end_hover if i == len(plans) - 1 else 0.8
        hovers.append((hover_start, t))
    keys.append((t, *keys[-1][1:]))
    keys = np.array(keys)
    ts = np.arange(0.0, t, 1.0 / rate)
    seg = np.clip(np.searchsorted(keys[:, 0], ts, side="right") - 1, 0, len(keys) - 2)
    s = (ts - keys[seg, 0]) / (keys[seg + 1, 0] - keys[seg, 0])
    pose = keys[seg, 1:6] + _smooth01(s)[:, None] * (keys[seg + 1, 1:6] - keys[seg, 1:6])
    width = keys[seg, 6] + np.clip(s, 0, 1) * (keys[seg + 1, 6] - keys[seg, 6])   # constant-speed fingers
    return ts, pose, width, np.array(starts), hovers


def write_robot_bag(path, plans, t0=1000.0, finger_noise=0.0, hand_noise=0.0, tf_phase=0.0, seed=0, **trace_kw):
    """pc1-style bag: /joint_states and /tf (panda_link0 -> panda_hand) at the trace rate, /tf_static hand -> tcp.
    Gaussian noise (m) on each finger joint and each hand coordinate."""
    m, rng = Msgs(), np.random.default_rng(seed)
    ts, pose, width, starts, hovers = robot_trace(plans, **trace_kw)
    fingers = width[:, None] / 2 + rng.normal(0, finger_noise, (len(ts), 2))
    hand_xyz = pose[:, :3] + rng.normal(0, hand_noise, (len(ts), 3))
    tcp = np.eye(4)
    tcp[2, 3] = TCP_OFFSET
    entries = [("/tf_static", t0, m.tf([m.transform(t0, "panda_hand", "panda_hand_tcp", tcp)]))]
    for k, t in enumerate(ts):
        entries.append(("/joint_states", t0 + t, m.joint_state(t0 + t, ARM + FINGERS, [0.0] * 7 + list(fingers[k]))))
        T = np.eye(4)
        T[:3, :3] = hand_rotation(pose[k, 3], pose[k, 4])
        T[:3, 3] = hand_xyz[k]
        tt = t0 + t + tf_phase
        entries.append(("/tf", tt, m.tf([m.transform(tt, "panda_link0", "panda_hand", T)])))
    write_bag(path, entries)
    truth_actions = []
    for g in plans:
        R = hand_rotation(g.yaw, g.tilt)
        pos = np.array([g.x, g.y, g.z]) + R[:, 2] * TCP_OFFSET
        truth_actions.append(np.concatenate([pos, R[:, 0], R[:, 1], [0.08, g.width_min]]))
    return np.array(truth_actions), t0 + starts, [(t0 + a, t0 + b) for a, b in hovers]


PLANS = [GraspPlan(0.50, 0.01, 0.3, 0.00, 0.12, 0.030),
         GraspPlan(0.48, -0.02, 1.4, 0.05, 0.125, 0.022),
         GraspPlan(0.52, 0.00, -0.7, -0.08, 0.118, 0.035)]


def _rotation_error_deg(a, b):
    """Angle between the rotations whose first two columns are given (6-D representation)."""
    def full(v):
        c0, c1 = v[:3], v[3:6]
        return np.stack([c0, c1, np.cross(c0, c1)], axis=1)
    return np.degrees(Rotation.from_matrix(full(a).T @ full(b)).magnitude())


def assert_actions_match(actions, truth, pos_mm=2.0, rot_deg=1.0, width_mm=1.0):
    assert actions.shape == truth.shape and actions.dtype == np.float32
    for a, g in zip(actions.astype(np.float64), truth):
        assert np.linalg.norm(a[:3] - g[:3]) * 1000 <= pos_mm, (a[:3], g[:3])
        assert _rotation_error_deg(a[3:9], g[3:9]) <= rot_deg
        assert np.abs(a[9:] - g[9:]).max() * 1000 <= width_mm, (a[9:], g[9:])


def test_noise_free_grasps_are_exact(tmp_path):
    truth, starts, hovers = write_robot_bag(tmp_path / "pc1.bag", PLANS)
    out = keyframes([str(tmp_path / "pc1.bag")], KeyframeParams(), {"session": "s", "episode": "e1", "state": None})
    assert_actions_match(out["actions"], truth, pos_mm=0.01, rot_deg=0.01, width_mm=0.01)
    # the start is the last sample before the fingers move (samples every 10 ms)
    np.testing.assert_allclose(out["grasp_start"], starts, atol=0.0101)
    assert np.all(out["grasp_start"] <= starts + 1e-9)
    assert np.all(out["grasp_end"] > out["grasp_start"])
    S = len(PLANS) + 1
    assert out["times"].shape == (S,) and out["times"].dtype == np.float64
    assert out["attrs"]["partitions"] == [str(k) for k in range(S)]
    assert out["attrs"]["n_states"] == S and out["attrs"]["n_grasps"] == len(PLANS)
    # P_0 lies at the end of the first hover, P_{i+1} at the start of the hover after grasp i
    p = KeyframeParams()
    assert hovers[0][1] - p.hover_still_time / 2 - 0.05 <= out["times"][0] <= hovers[0][1]
    for k in range(1, S):
        assert hovers[k][0] <= out["times"][k] <= hovers[k][0] + p.hover_still_time / 2 + 0.1
    assert out["width"].dtype == np.float32 and out["width_t"].shape == out["width"].shape
    assert out["attrs"]["width"]["max"] == pytest.approx(0.08)


def test_noisy_robot_state_within_tolerance(tmp_path):
    # 0.1 mm per finger joint, 50 um per hand coordinate (tf from joint encoders is steadier
    # still), tf sampled between the joint states
    truth, _, _ = write_robot_bag(tmp_path / "pc1.bag", PLANS, finger_noise=1e-4, hand_noise=5e-5, tf_phase=0.004, seed=3)
    out = keyframes([str(tmp_path / "pc1.bag")], KeyframeParams(), {"episode": "e1"})
    assert out["attrs"]["n_grasps"] == len(PLANS) and out["attrs"]["n_states"] == len(PLANS) + 1
    assert_actions_match(out["actions"], truth)


def test_slow_joint_states_and_fast_closing(tmp_path):
    truth, _, _ = write_robot_bag(tmp_path / "pc1.bag", PLANS[:2], rate=30.0, close_speed=0.1)
    out = keyframes([str(tmp_path / "pc1.bag")], KeyframeParams(), {"episode": "e1"})
    assert_actions_match(out["actions"], truth)


def test_no_grasp_gives_width_statistics(tmp_path):
    write_robot_bag(tmp_path / "pc1.bag", [GraspPlan(0.5, 0, 0, 0, 0.12, 0.078)])   # closes by only 2 mm
    with pytest.raises(StageError, match=r"episode 'e7': no grasp found in /joint_states of .*pc1.bag: width "
                                         r"panda_finger_joint1\+panda_finger_joint2 ranges 0.0780..0.0800 m .*"
                                         r"'small': 1"):
        keyframes([str(tmp_path / "pc1.bag")], KeyframeParams(), {"episode": "e7"})
    # the same closing counts once min_close allows it
    out = keyframes([str(tmp_path / "pc1.bag")], KeyframeParams(min_close=0.001), {"episode": "e7"})
    assert out["attrs"]["n_grasps"] == 1


def test_recording_that_ends_before_the_hover(tmp_path):
    write_robot_bag(tmp_path / "pc1.bag", PLANS[:1], end_hover=0.05)
    with pytest.raises(StageError, match=r"no hover frame after grasp 1 \(t=.*\): need the hand still \(< 0.005 m/s\) "
                                         r"for 0.4 s at >= 0.02 m above its grasp height; there it rises at most 0.18"):
        keyframes([str(tmp_path / "pc1.bag")], KeyframeParams(), {"episode": "e1"})


def test_missing_finger_joints_and_empty_bag(tmp_path):
    write_robot_bag(tmp_path / "pc1.bag", PLANS[:1])
    spec = RecordingSpec(robot={"finger_joints": ["gripper_left", "gripper_right"]})
    with pytest.raises(StageError, match=r"no /joint_states message .* carries positions of all of \['gripper_left', "
                                         r"'gripper_right'\]; joint names seen: \['panda_finger_joint1'"):
        keyframes([str(tmp_path / "pc1.bag")], KeyframeParams(recording=spec), {"episode": "e1"})
    with pytest.raises(StageError, match=r"episode 'e1': topic '/joint_states' not found: the bags "
                                         r"\['rosbagjs_no-messages.bag'\] hold no messages"):
        keyframes([str(EMPTY)], KeyframeParams(), {"episode": "e1"})


def test_detect_grasps_rejects_slow_creep():
    t = np.arange(0, 20, 0.01)
    w = np.where(t < 5, 0.08, np.maximum(0.08 - 0.002 * (t - 5) ** 2, 0.05))   # drift accelerating at 0.004 m/s^2
    still = np.ones(len(t), bool)
    grasps, rejected = detect_grasps(t, w, still, KeyframeParams(accel_eps=0.01))
    assert grasps == [] and rejected["gradual"] == 1
    grasps, _ = detect_grasps(t, w, still, KeyframeParams(accel_eps=0.0))
    assert len(grasps) == 1
    # the same closing while the hand moves (a width change in transit) is no grasp
    grasps, rejected = detect_grasps(t, w, t < 6, KeyframeParams(accel_eps=0.0))
    assert grasps == [] and rejected["hand_moving"] == 1


def test_rig_episodes_match_ground_truth(tmp_path_factory):
    from doughrig.trajectory import HOVER_S
    root, summary = simulated_rig(tmp_path_factory)
    params = KeyframeParams(recording=rig_recording_spec())
    for i in range(len(summary["episodes"])):
        name, bags, _, gt = rig_episode(root, summary, i)
        out = keyframes(bags, params, {"episode": name})
        assert out["attrs"]["n_states"] == len(gt["state_times"]) == len(gt["actions"]) + 1
        assert_actions_match(out["actions"], gt["actions"].astype(np.float64))
        # every state time lies in its still hover (the truth marks the hover's middle)
        assert np.all(np.abs(out["times"] - gt["state_times"]) < HOVER_S / 2)
        assert np.all(np.abs(out["grasp_start"] - gt["grasp_start_times"]) <= 0.0051)    # 200 Hz samples
