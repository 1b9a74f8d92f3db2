"""Render and write one recording (an episode, or the calibration-block take) as
pc1.bag (robot state + cam1..cam3) and pc2.bag (cam4..cam6).

Timing model:
* robot state (/joint_states and /tf, one message each) at STATE_HZ on pc1's
  clock, recorded 0.5 ms after its stamp;
* each camera streams at ``fps`` with its own random phase (the cameras are not
  hardware-synchronised); a frame is stamped with its capture time and recorded
  20-40 ms later (USB transfer); colour, aligned depth and both camera_infos of a
  frame share the stamp;
* pc2's clock is ``PC2_CLOCK_OFFSET_S`` ahead: its stamps and record times are
  true time + offset.
Messages are written in record-time order, as rosbag record would."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from . import bags, kinematics
from .cameras import Camera
from .geometry import quat_xyzw
from .noise import CameraNoise, NoiseModel
from .render import Hits, Scene, camera_rays, cast_in_view, image
from .scene import robot_meshes
from .spec import (ARM_JOINTS, CAMERA_BAG, CLOCK_OFFSETS_S, FINGER_JOINTS, HAND_FRAME, JOINT_STATES_TOPIC,
                   TCP_FRAME, TF_STATIC_TOPIC, TF_TOPIC, camera_topics, optical_frame)
from .trajectory import STATE_HZ, Motion

ROBOT_LATENCY_S = 0.0005
JOINT_NAMES = list(ARM_JOINTS + FINGER_JOINTS)
CAMERA_LATENCY_S = (0.02, 0.04)
STATIC_TF_FRAMES = [("panda_link7", "panda_link8"), ("panda_link8", HAND_FRAME), (HAND_FRAME, TCP_FRAME)]
STATIC_TF = np.stack([kinematics.T_LINK7_LINK8, kinematics.T_LINK8_HAND, kinematics.T_HAND_TCP])
TF_FRAMES = [(f"panda_link{i}", f"panda_link{i + 1}") for i in range(7)] + [
    (HAND_FRAME, "panda_leftfinger"), (HAND_FRAME, "panda_rightfinger")]


@dataclass(frozen=True)
class Rig:
    """What stays fixed during a session."""

    cameras: tuple[Camera, ...]  # true poses
    camera_noise: tuple[CameraNoise, ...]
    noise: NoiseModel
    fps: float


def _ns(seconds) -> int:
    return int(round(seconds * 1e9))


def record(directory: Path, start_ns: int, motion: Motion, world_at: Callable[[float], Scene], rig: Rig,
           seed_key: tuple[int, ...]) -> dict[str, dict]:
    """Write ``directory``/pc1.bag and pc2.bag; return per-bag paths and message counts."""
    duration = motion.plan.duration
    times = np.arange(int(duration * STATE_HZ) + 1) / STATE_HZ
    joints = motion.joints(times)
    widths = motion.width(times)

    events = [(start_ns + _ns(t + ROBOT_LATENCY_S), -1, k) for k, t in enumerate(times)]
    frames = {}
    for c, cam in enumerate(rig.cameras):
        rng = np.random.default_rng([*seed_key, c])
        frame_times = rng.uniform(0, 1 / rig.fps) + np.arange(int(duration * rig.fps) + 1) / rig.fps
        frame_times = frame_times[frame_times <= duration]
        latency = rng.uniform(*CAMERA_LATENCY_S, len(frame_times))
        offset = CLOCK_OFFSETS_S[CAMERA_BAG[cam.name]]
        for n, (t, lat) in enumerate(zip(frame_times, latency)):
            stamp = start_ns + _ns(t + offset)
            frames[(c, n)] = (t, stamp)
            events.append((stamp + _ns(lat), c, n))
    events.sort()

    renderer = _CachedRenderer(rig)
    with bags.BagWriter(directory / "pc1.bag") as pc1, bags.BagWriter(directory / "pc2.bag") as pc2:
        writers = {"pc1": pc1, "pc2": pc2}
        pc1.write(TF_STATIC_TOPIC, bags.tf_message(0, start_ns, STATIC_TF_FRAMES, STATIC_TF), start_ns, latching=True)
        velocities = np.gradient(joints, times, axis=0)
        finger_speed = np.gradient(widths, times) / 2
        tf = _tf_transforms(joints, widths)
        tf_quats = quat_xyzw(tf[..., :3, :3])
        for record_ns, c, n in events:
            if c < 0:
                stamp = start_ns + _ns(times[n])
                positions = [*joints[n], widths[n] / 2, widths[n] / 2]
                pc1.write(JOINT_STATES_TOPIC, bags.joint_state(n, stamp, JOINT_NAMES, positions,
                                                               [*velocities[n], finger_speed[n], finger_speed[n]]), record_ns)
                pc1.write(TF_TOPIC, bags.tf_message(n, stamp, TF_FRAMES, tf[n], tf_quats[n]), record_ns)
                continue
            t, stamp = frames[(c, n)]
            rng = np.random.default_rng([*seed_key, c, n, 1])
            rgb, depth = renderer.frame(c, motion.joints(t)[0], float(motion.width(t)[0]), world_at(t), rng)
            cam = rig.cameras[c]
            _write_frame(writers[CAMERA_BAG[cam.name]], cam, n, stamp, record_ns, rgb, depth)
    return {name: {"path": w.path, "counts": dict(w.counts)} for name, w in writers.items()}


class _CachedRenderer:
    """Renders frames, reusing ray casts where nothing moved: a static camera's
    rays and view of the world per dough state, and every camera's whole view
    while the robot holds still (hovering, holding the grasp).  Noise is always
    drawn afresh."""

    def __init__(self, rig: Rig):
        self.rig = rig
        self._robot: tuple[bytes, Scene, np.ndarray] | None = None  # (pose key, scene, panda_link0 <- hand)
        self._static_rays: dict[int, np.ndarray] = {}
        self._world_hits: dict[tuple[int, Scene], Hits] = {}
        self._last: dict[int, tuple[tuple, Hits]] = {}  # camera -> ((pose key, world), hits)

    def frame(self, c: int, q: np.ndarray, width: float, world: Scene, rng):
        cam = self.rig.cameras[c]
        key = q.tobytes() + np.float64(width).tobytes()
        if self._robot is None or self._robot[0] != key:
            links = kinematics.link_poses(q)[0]
            T_hand = links[6] @ kinematics.T_LINK7_HAND
            self._robot = (key, Scene(robot_meshes(links, T_hand, width)), T_hand)
        _, robot, T_hand = self._robot
        if cam.static:
            T_base_cam = cam.T_parent_cam
            if c not in self._static_rays:
                self._static_rays[c] = camera_rays(cam, T_base_cam)
            rays = self._static_rays[c]
        else:
            T_base_cam = T_hand @ cam.T_parent_cam
            rays = camera_rays(cam, T_base_cam)
        if self._last.get(c, (None,))[0] != (key, world):
            hits = self._world_view(c, world, rays).nearest(cast_in_view(robot, cam, T_base_cam, rays))
            self._last[c] = ((key, world), hits)
        return image(cam, rays, self._last[c][1], self.rig.noise, self.rig.camera_noise[c], rng)

    def _world_view(self, c: int, world: Scene, rays: np.ndarray) -> Hits:
        if not self.rig.cameras[c].static:
            return world.cast(rays)
        if (c, world) not in self._world_hits:
            self._world_hits[(c, world)] = world.cast(rays)
        return self._world_hits[(c, world)]


def _tf_transforms(joints: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """(N, 9, 4, 4): the arm chain link0 -> ... -> link7, then hand -> each finger."""
    fingers = np.broadcast_to(np.eye(4), (len(widths), 2, 4, 4)).copy()
    fingers[:, :, 2, 3] = kinematics.FINGER_JOINT_Z
    fingers[:, 0, 1, 3], fingers[:, 1, 1, 3] = widths / 2, -widths / 2  # joint2's axis is -y
    return np.concatenate([kinematics.joint_transforms(joints), fingers], axis=1)


def _write_frame(bag, cam: Camera, seq, stamp, record_ns, rgb, depth):
    topics = camera_topics(cam.name)
    frame = optical_frame(cam.name)
    info = bags.camera_info(seq, stamp, frame, cam.width, cam.height, cam.K)
    bag.write(topics["color"], bags.image(seq, stamp, frame, rgb), record_ns)
    bag.write(topics["depth"], bags.image(seq, stamp, frame, depth), record_ns)
    bag.write(topics["color_info"], info, record_ns)
    bag.write(topics["depth_info"], info, record_ns)

