"""The simulated rig in the tests: two small episodes simulated once per test session, the
rig's recording facts in this project's recording schema, and one episode's files."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from stages.lib.recording import RecordingSpec

RIG_FPS = 3.0                # the rig's default image rate


def rig_recording_spec() -> RecordingSpec:
    """The rig's RECORDING_SPEC facts in this project's recording schema."""
    from doughrig import RECORDING_SPEC as rig
    cams = [{"name": name, "kind": c["mount"], "color": c["color_topic"], "depth": c["depth_topic"],
             "camera_info": c["color_info_topic"], "depth_scale": c["depth_scale_m"], "depth_range": c["depth_range_m"]}
            for name, c in rig["cameras"].items()]
    r = rig["robot"]
    robot = {"joint_states": r["joint_states_topic"], "tf": r["tf_topic"], "tf_static": r["tf_static_topic"],
             "finger_joints": r["finger_joints"], "base_frame": r["base_frame"], "hand_frame": r["hand_frame"],
             "tcp_frame": r["tcp_frame"]}
    # the rig states how far each PC's clock runs ahead; the spec wants what to add
    offsets = {f"{bag}.bag": -b["clock_offset_s"] for bag, b in rig["bags"].items() if b["clock_offset_s"]}
    return RecordingSpec(cameras=cams, robot=robot, clock_offsets=offsets)


@functools.lru_cache(maxsize=None)
def _simulate(root: Path) -> dict:
    from doughrig import simulate
    return simulate(root, episodes=2, seed=1, resolution=(96, 72), fps=RIG_FPS)


def simulated_rig(tmp_path_factory) -> tuple[Path, dict]:
    """Two small episodes of the rig, simulated once per test session (test_ingest and
    test_keyframes share them)."""
    root = tmp_path_factory.getbasetemp() / "rig"
    return root, _simulate(root)


def rig_episode(root: Path, summary: dict, i: int):
    e = summary["episodes"][i]
    bags = sorted(str(root / f) for f in e["files"].values())
    session = next(s for s in summary["sessions"] if s["name"] == e["session"])
    calibration = sorted(str(root / f) for f in session["calibration"])
    return e["name"], bags, calibration, np.load(root / e["ground_truth"])
