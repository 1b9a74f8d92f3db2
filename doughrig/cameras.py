"""The six RealSense cameras: intrinsics and true mounting poses.

cam1..cam4 are D435i-like, fixed at the four platform corners, 0.37-0.39 m from
the platform centre, looking down at ~44 deg.  cam5/cam6 are D405-like, mounted
on both sides of the Panda hand and looking down past the fingers, so they see
the dough from ~0.2 m when the gripper hovers.  Every camera's depth is aligned
to its colour image: one pinhole model (square pixels, zero distortion) and one
optical frame (z forward, x right, y down) per camera.

True poses change a little between sessions (cameras get bumped); the published
calibration adds the hand-eye errors on top (see ``calib``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import look_at, make_T, random_unit_vector, rotvec
from .spec import CAMERA_KIND, CAMERAS, DEPTH_RANGE_M, PLATFORM, STATIC_CAMERAS

HFOV_DEG = {"d435i": 69.4, "d405": 87.0}  # colour sensor horizontal field of view
STATIC_LAYOUT = {"azimuth_deg": (45, 135, 225, 315), "horizontal_m": 0.27, "height_m": 0.26, "target_z": 0.02}
# Wrist mounts in the panda_hand frame (hand z points along the fingers).
WRIST_LAYOUT = {"cam5": (0.07, 0.0, 0.05), "cam6": (-0.07, 0.0, 0.05), "target": (0.0, 0.0, 0.24)}
SESSION_JITTER = {"static": (0.008, np.radians(1.5)), "wrist": (0.002, np.radians(1.0))}  # (m, rad)


@dataclass(frozen=True)
class Camera:
    name: str
    width: int
    height: int
    K: np.ndarray
    T_parent_cam: np.ndarray  # true pose: parent is panda_link0 (static) or panda_hand (wrist)
    _rays: np.ndarray = field(init=False, repr=False, compare=False)
    _lengths: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        # Ray direction through each pixel centre (u, v integer), scaled to z = 1 so
        # the ray parameter of a hit is its depth.
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        rays = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones(u.shape)], -1)
        object.__setattr__(self, "_rays", rays.reshape(-1, 3).astype(np.float32))
        object.__setattr__(self, "_lengths", np.linalg.norm(self._rays, axis=1))

    @property
    def kind(self) -> str:
        return CAMERA_KIND[self.name]

    @property
    def static(self) -> bool:
        return self.name in STATIC_CAMERAS

    @property
    def depth_range(self) -> tuple[float, float]:
        return DEPTH_RANGE_M[self.kind]

    @property
    def ray_directions(self) -> np.ndarray:
        """(H*W, 3) camera-frame directions with z = 1, row-major pixels."""
        return self._rays

    @property
    def ray_lengths(self) -> np.ndarray:
        """Lengths of ``ray_directions`` (rotations keep them)."""
        return self._lengths


def intrinsics(kind: str, width: int, height: int, rng: np.random.Generator) -> np.ndarray:
    f = width / 2 / np.tan(np.radians(HFOV_DEG[kind]) / 2)
    # Real principal points sit a little off the image centre.
    cx = (width - 1) / 2 + rng.uniform(-0.01, 0.01) * width
    cy = (height - 1) / 2 + rng.uniform(-0.01, 0.01) * height
    return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])


def rig_cameras(resolution: tuple[int, int], rng: np.random.Generator) -> list[Camera]:
    """The six cameras of one session, with their true poses."""
    width, height = resolution
    cx, cy = PLATFORM["center_xy"]
    cameras = []
    for name in CAMERAS:
        K = intrinsics(CAMERA_KIND[name], width, height, rng)
        if name in STATIC_CAMERAS:
            az = np.radians(STATIC_LAYOUT["azimuth_deg"][STATIC_CAMERAS.index(name)] + rng.uniform(-5, 5))
            r = STATIC_LAYOUT["horizontal_m"]
            eye = (cx + r * np.cos(az), cy + r * np.sin(az), STATIC_LAYOUT["height_m"])
            target = (cx, cy, PLATFORM["top_z"] + STATIC_LAYOUT["target_z"])
            T = look_at(eye, target, down_hint=(0, 0, -1))
            jitter = SESSION_JITTER["static"]
        else:
            T = look_at(WRIST_LAYOUT[name], WRIST_LAYOUT["target"], down_hint=(0, 1, 0))
            jitter = SESSION_JITTER["wrist"]
        cameras.append(Camera(name, width, height, K, _perturb(T, *jitter, rng)))
    return cameras


def _perturb(T: np.ndarray, max_shift: float, max_angle: float, rng: np.random.Generator) -> np.ndarray:
    shift = random_unit_vector(rng) * rng.uniform(0, max_shift)
    turn = rotvec(random_unit_vector(rng) * rng.uniform(0, max_angle))
    return make_T(turn @ T[:3, :3], T[:3, 3] + shift)
