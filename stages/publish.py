"""publish: gather every episode's states and actions into the training layout.

The layout follows diffusion_policy's ReplayBuffer (time-major `data/*` arrays with
exactly S rows, `meta/episode_ends` cumulative), so existing loaders read it. Dense clouds
have a different length per state, so they sit outside `data/` as a ragged array.
The engine's `doughbuild publish` copies this artifact into a versioned zarr v2 store.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import xxhash
from pydantic import Field

from doughbuild.stage import StageParams
from stages.lib.dataset import ACTION_LAYOUT, ARRAYS, GRIPPER_FRAME, SCHEMA_VERSION
from stages.lib.platform import Platform

from doughbuild.stage import StageError



class Gripper(StageParams):
    """The fingers, for models that need the gripper's geometry (published as root attr
    `gripper`). The simulated rig's cylinders are the default; a real rig states its own."""

    finger_shape: Literal["cylinder"] = Field("cylinder", description="each finger a cylinder along TCP z")
    finger_radius: float = Field(0.009, gt=0, description="finger radius, m (thesis: 18 mm diameter)")
    finger_z_range: tuple[float, float] = Field(
        (-0.045, 0.010), description="TCP z of the fingers' upper end and tip, m (tips 10 mm beyond the TCP)")


class PublishParams(StageParams):
    split: Literal["episode", "sample"] = Field(
        "episode", description="Assign train/test by episode (default) or by single sample, as the thesis did. "
        "A sample split lets states of one trajectory fall on both sides, so test scores leak.")
    test_fraction: float = Field(0.1, ge=0.0, lt=1.0, description="Fraction of episodes (or samples) in test.")
    split_seed: int = Field(0, description="Seed of the split. The split of an episode depends only on its name "
                            "and this seed, so adding episodes never moves existing ones.")
    platform: Platform = Field(Platform(), description="the platform (pipeline.yaml shared.platform); its centre "
                               "on the table is the augmentation's rotation centre (attr platform_centre)")
    gripper: Gripper = Field(Gripper(), description="the fingers' geometry (attr gripper)")
    frame: str = Field("panda_link0", description="The base frame all points and actions are in.")
    min_states: int = Field(1, ge=1, description="Episodes with fewer included states are left out.")
    rejected: dict[str, str] = Field({}, description="EPISODE or EPISODE/STATE -> reason; filled from "
                                     "reviews.yaml by `doughbuild review ... reject`.")


def _unit(name: str, seed: int) -> float:
    return xxhash.xxh64_intdigest(f"{seed}:{name}".encode()) / 2**64


def _excluded(left_out: dict[str, str]) -> dict:
    """What was left out, each episode once: an episode left out whole is listed alone (not
    also its states); `episodes` counts every episode that lost anything."""
    whole = {k for k in left_out if "/" not in k}
    why = {k: v for k, v in sorted(left_out.items()) if "/" not in k or k.split("/", 1)[0] not in whole}
    states = sum("/" in k for k in why)
    return {"count": len(why), "episodes": len({k.split("/", 1)[0] for k in why}), "whole_episodes": len(whole),
            "states": states, "why": why}


def publish(keyframes: dict, shell: dict, volumetric: dict, dense: dict, excluded: dict,
            params: PublishParams, qa: dict | None = None) -> dict:
    left_out: dict[str, str] = {}
    for arg in ("shell", "volumetric", "dense"):
        for part, why in excluded.get(arg, {}).items():
            left_out.setdefault(part, why)
    for ep, why in excluded.get("keyframes", {}).items():
        left_out.setdefault(ep, why)

    rows = []  # (episode, session, state index, shell, volumetric, dense, action or None)
    episodes = []
    for ep in sorted(keyframes):
        kf = keyframes[ep]
        states = [str(s) for s in kf["attrs"].get("partitions", [])]
        actions = np.asarray(kf["actions"], dtype=np.float32)
        session = kf["attrs"].get("session", "default")
        have = [s for s in states if f"{ep}/{s}" in shell and f"{ep}/{s}" in volumetric and f"{ep}/{s}" in dense]
        for s in states:
            if s not in have:
                left_out.setdefault(f"{ep}/{s}", "no shell/volumetric/dense output")
        if len(have) < params.min_states:
            left_out[ep] = f"only {len(have)} usable states (min_states {params.min_states})"
            continue
        if ep in params.rejected:
            left_out[ep] = f"rejected: {params.rejected[ep]}"
            continue
        for s in states:  # a reviewer's reason wins over a stage failure's
            if f"{ep}/{s}" in params.rejected:
                left_out[f"{ep}/{s}"] = f"rejected: {params.rejected[f'{ep}/{s}']}"
                if s in have:
                    have.remove(s)
        ep_rows = []
        for s in have:
            k = int(s)
            nxt = str(k + 1)
            act = actions[k] if (nxt in have and k < len(actions)) else None
            p = f"{ep}/{s}"
            ep_rows.append((ep, session, k, shell[p]["points"], volumetric[p]["points"], dense[p]["points"], act))
        rows += ep_rows
        episodes.append((ep, session, len(ep_rows)))
    if not rows:
        raise StageError(f"no usable states; left out: {dict(list(left_out.items())[:5])}")

    S = len(rows)
    shell_a = np.stack([r[3] for r in rows]).astype(np.float32)
    vol_a = np.stack([r[4] for r in rows]).astype(np.float32)
    action = np.full((S, 11), np.nan, dtype=np.float32)
    has_action = np.zeros(S, dtype=bool)
    for i, r in enumerate(rows):
        if r[6] is not None:
            action[i] = r[6]
            has_action[i] = True
    dense_list = [np.asarray(r[5], dtype=np.float32).reshape(-1, 3) for r in rows]
    offsets = np.zeros(S + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(d) for d in dense_list])
    names = np.array([e[0] for e in episodes])
    sessions = np.array([e[1] for e in episodes])
    ends = np.cumsum([e[2] for e in episodes]).astype(np.int64)

    if params.split == "episode":
        u = np.array([_unit(n, params.split_seed) for n in names])
        test = u < params.test_fraction
        if params.test_fraction > 0 and len(names) > 1 and not test.any():
            test[np.argmin(u)] = True  # a tiny dataset still gets one test episode
        split = np.where(test, "test", "train")
        row_split = np.repeat(split, [e[2] for e in episodes])
    else:
        u = np.array([_unit(f"{r[0]}/{r[2]}", params.split_seed) for r in rows])
        row_split = np.where(u < params.test_fraction, "test", "train")
        split = np.array(["mixed"] * len(names))

    return {
        "data/shell": shell_a, "data/volumetric": vol_a, "data/action": action, "data/has_action": has_action,
        "dense/points": np.concatenate(dense_list), "dense/offsets": offsets,
        "meta/episode_ends": ends, "meta/episode_name": names, "meta/session": sessions,
        "meta/state_index": np.array([r[2] for r in rows], dtype=np.int64),
        "meta/split": split, "meta/state_split": row_split,
        "attrs": {"schema_version": SCHEMA_VERSION, "units": "m", "frame": params.frame,
                  "platform_centre": [*params.platform.center, params.platform.table_z],
                  "gripper": {**GRIPPER_FRAME, **params.gripper.model_dump(mode="json")}, "action_layout": ACTION_LAYOUT,
                  "split_mode": params.split, "test_fraction": params.test_fraction,
                  "n_states": S, "n_episodes": len(names), "n_transitions": int(has_action.sum()),
                  "excluded": _excluded(left_out),
                  "qa_flags": [f for ep in sorted(qa or {}) for f in qa[ep]["attrs"].get("flags", [])],
                  "dims": {name: list(dims) for name, dims in ARRAYS.items()}},
    }
