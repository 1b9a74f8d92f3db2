"""A small synthetic dataset in the published layout, for tests and benchmarks.

Not the real publisher (that is doughbuild's publish step); this writes the same
contract so doughtrain can be exercised without the engine. Dough: a union of two
ellipsoids on the platform. Action: a parallel-jaw squeeze along a horizontal finger
axis, modelled as a volume-preserving linear squeeze (see `squeeze`), which is exactly
equivariant under rotation about the vertical platform axis and under mirroring.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from . import format as fmt
from . import ops
from .gripper import COL1, COL2, POS, WIDTH_BEFORE, WIDTH_MIN

PLATFORM_CENTRE = (0.45, 0.0, 0.01)
ACTION_LAYOUT = list(fmt.ACTION_LAYOUT)
# The simulated rig's fingers (doughrig: 9 mm radius cylinders, tips 10 mm beyond the TCP).
GRIPPER = {**fmt.GRIPPER_FRAME, "finger_shape": "cylinder", "finger_radius": 0.009, "finger_z_range": [-0.045, 0.010]}


def squeeze(points: np.ndarray, action: np.ndarray, reference: np.ndarray, floor_z: float) -> np.ndarray:
    """Squeeze `points` with a parallel gripper: along the finger axis d (action column 2)
    about the TCP, by f = (width_min / 2) / max |u| of `reference` (the dense cloud) when
    the closed fingers reach the dough; the other horizontal axis and the height above the
    floor grow by 1 / sqrt(f), keeping the volume."""
    t = action[POS]
    d = action[COL2] / np.linalg.norm(action[COL2])
    d = np.array([d[0], d[1], 0.0]) / max(np.hypot(d[0], d[1]), 1e-12)
    e = np.array([-d[1], d[0], 0.0])
    u_ref = (reference - t) @ d
    f = min(1.0, action[WIDTH_MIN] / 2 / np.abs(u_ref).max())
    rel = points - t
    u, v = rel @ d, rel @ e
    out = t + np.outer(u * f, d) + np.outer(v / math.sqrt(f), e)
    out[:, 2] = floor_z + (points[:, 2] - floor_z) / math.sqrt(f)
    return out


def planar(points: np.ndarray, action: np.ndarray, reference: np.ndarray, floor_z: float) -> np.ndarray:
    """A horizontal deformation whose mean over the grasp direction is the identity: along
    the finger axis d by f (as `squeeze`), across it by 2 - f, heights unchanged. With
    directions drawn uniformly (write_synthetic does), no model that does not see the
    action can predict anything but no change on average."""
    t = action[POS]
    d = action[COL2] / np.linalg.norm(action[COL2])
    d = np.array([d[0], d[1], 0.0]) / max(np.hypot(d[0], d[1]), 1e-12)
    e = np.array([-d[1], d[0], 0.0])
    f = min(1.0, action[WIDTH_MIN] / 2 / np.abs((reference - t) @ d).max())
    rel = points - t
    out = t + np.outer((rel @ d) * f, d) + np.outer((rel @ e) * (2 - f), e)
    out[:, 2] = points[:, 2]
    return out


PHYSICS = {"squeeze": squeeze, "planar": planar}


def _blob(rng: np.random.Generator, centre: np.ndarray, n_dense: int, n_surface: int):
    """Dense interior and surface samples of a union of two ellipsoids resting on z = centre z."""
    parts = []
    for _ in range(2):
        axes = rng.uniform([0.015, 0.01, 0.01], [0.03, 0.02, 0.018])
        yaw = rng.uniform(0, 2 * math.pi)
        offset = np.r_[rng.uniform(-0.012, 0.012, 2), axes[2] * 0.8]
        R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        parts.append((centre + offset, R, axes))

    def inside(p, part):
        c, R, a = part
        return (((p - c) @ R / a) ** 2).sum(-1) <= 1.0

    lo = centre - 0.05
    hi = centre + 0.05
    dense = []
    while sum(len(x) for x in dense) < n_dense:
        p = rng.uniform(lo, hi, (4 * n_dense, 3))
        p = p[(inside(p, parts[0]) | inside(p, parts[1])) & (p[:, 2] >= centre[2])]
        dense.append(p)
    dense = np.concatenate(dense)[:n_dense]
    surface = []
    for i, (c, R, a) in enumerate(parts):
        g = rng.normal(size=(2 * n_surface, 3))
        p = c + (g / np.linalg.norm(g, axis=1, keepdims=True) * a) @ R.T
        other = parts[1 - i]
        surface.append(p[~inside(p, other) & (p[:, 2] >= centre[2])])
    return dense, np.concatenate(surface)


def _fps(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    t = torch.from_numpy(points[None].astype(np.float32))
    idx = ops.farthest_point_sample(t, n, int(rng.integers(len(points))))[0].numpy()
    return points[idx]


def _action(rng: np.random.Generator, dense: np.ndarray, centre: np.ndarray) -> np.ndarray:
    phi = rng.uniform(0, 2 * math.pi)
    d = np.array([math.cos(phi), math.sin(phi), 0.0])      # finger axis (column 2)
    approach = np.array([0.0, 0.0, -1.0])                   # column 3, pointing down
    c1 = np.cross(d, approach)
    t = np.r_[centre[:2] + rng.uniform(-0.005, 0.005, 2), centre[2] + 0.012]
    extent = np.abs((dense - t) @ d).max()
    a = np.zeros(11)
    a[POS], a[COL1], a[COL2] = t, c1, d
    a[WIDTH_BEFORE] = 2 * extent + 0.01
    a[WIDTH_MIN] = 2 * extent * rng.uniform(0.55, 0.85)
    return a


def write_synthetic(root: str | Path, name: str = "synthetic", episodes: int = 6, states_per_episode: int = 4,
                    n_points: int = 128, n_dense: int = 1500, test_episodes: int = 2, seed: int = 0,
                    version: str = "v1", sample_split: bool = False, corresponding: bool = False,
                    gripper: bool = True, physics: str = "squeeze") -> Path:
    """Write root/name/version.zarr and root/name/latest; return the name folder.

    The last `test_episodes` episodes are "test". With sample_split, as doughbuild's
    publish(split="sample"), every episode is "mixed" and meta/state_split marks every
    other state of those episodes "test". With corresponding, state k+1's clouds are
    state k's points moved by the squeeze (point i of P_t+1 is point i of P_t: a
    supervised check for per-point models), not fresh samples of the squeezed dough.
    gripper=False leaves out the root attribute `gripper` (as older publishers did).
    physics: "squeeze" (volume-preserving) or "planar" (zero mean over directions)."""
    import zarr

    move = PHYSICS[physics]
    rng = np.random.default_rng(seed)
    centre = np.asarray(PLATFORM_CENTRE)
    shell, vol, action, has_action, state_index, dense_all = [], [], [], [], [], []
    ends, names, split = [], [], []
    for e in range(episodes):
        dense, surface = _blob(rng, centre, n_dense, 4 * n_points)
        T = int(states_per_episode if np.isscalar(states_per_episode) else states_per_episode[e])
        v_k = s_k = None
        for k in range(T):
            if not corresponding or k == 0:
                v_k, s_k = _fps(dense, n_points, rng), _fps(surface, n_points, rng)
            vol.append(v_k)
            shell.append(s_k)
            dense_all.append(dense.astype(np.float32))
            state_index.append(k)
            if k < T - 1:
                a = _action(rng, dense, centre)
                v_k, s_k = move(v_k, a, dense, centre[2]), move(s_k, a, dense, centre[2])
                dense, surface = move(dense, a, dense, centre[2]), move(surface, a, dense, centre[2])
                action.append(a)
                has_action.append(True)
            else:
                action.append(np.full(11, np.nan))
                has_action.append(False)
        ends.append(len(vol))
        names.append(f"ep{e:03d}")
        split.append("test" if e >= episodes - test_episodes else "train")

    folder = Path(root) / name
    folder.mkdir(parents=True, exist_ok=True)
    store = folder / f"{version}.zarr"
    g = zarr.open_group(str(store), mode="w", zarr_format=2)
    offsets = np.concatenate([[0], np.cumsum([len(d) for d in dense_all])]).astype(np.int64)
    arrays = {
        "data/shell": np.stack(shell).astype(np.float32),
        "data/volumetric": np.stack(vol).astype(np.float32),
        "data/action": np.stack(action).astype(np.float32),
        "data/has_action": np.array(has_action, bool),
        "dense/points": np.concatenate(dense_all).astype(np.float32),
        "dense/offsets": offsets,
        "meta/episode_ends": np.array(ends, np.int64),
        "meta/episode_name": np.array(names),
        "meta/session": np.array(["synthetic"] * episodes),
        "meta/state_index": np.array(state_index, np.int64),
        "meta/split": np.array(split),
        "meta/state_split": np.repeat(np.array(split), np.diff(np.r_[0, ends])),
    }
    if sample_split:
        row = arrays["meta/state_split"]
        arrays["meta/state_split"] = np.where((row == "test") & (np.arange(len(row)) % 2 == 0), "test", "train")
        arrays["meta/split"] = np.array(["mixed"] * episodes)
    for key, value in arrays.items():
        g.create_array(key, data=value)
    g.attrs.update({"schema_version": 1, "units": "m", "frame": "panda_link0",
                    "platform_centre": list(PLATFORM_CENTRE), "action_layout": ACTION_LAYOUT,
                    "generator": "doughtrain.synthetic", **({"gripper": GRIPPER} if gripper else {})})
    (folder / "latest").write_text(version + "\n")
    return folder
