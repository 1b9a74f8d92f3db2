"""The published format has one owner (stages/lib/dataset.py); the facts it publishes
about the rig (platform, gripper) come from pipeline.yaml and agree with the simulator."""

from pathlib import Path

import numpy as np
import yaml

import doughrig.grasps as grasps
import doughrig.scene as scene
from doughrig.spec import PLATFORM
from stages.lib import dataset
from stages.publish import PublishParams, publish

ROOT = Path(__file__).resolve().parents[1]


def shared() -> dict:
    return yaml.safe_load((ROOT / "pipeline.yaml").read_text())["shared"]


def test_pipeline_gripper_is_the_simulated_fingers():
    g = shared()["gripper"]
    assert g["finger_shape"] == "cylinder"
    assert np.isclose(g["finger_radius"], scene.FINGER_RADIUS)
    assert np.allclose(g["finger_z_range"], [grasps.TOP_Z, grasps.TIP_Z])


def test_pipeline_platform_is_the_simulated_platform():
    p = shared()["platform"]
    assert np.allclose(p["center"], PLATFORM["center_xy"]) and np.allclose(p["size"], PLATFORM["size_xy"])
    assert np.isclose(p["top_z"], PLATFORM["top_z"]) and np.isclose(p["height"], PLATFORM["height"])


def test_publish_writes_the_format_it_declares():
    rng = np.random.default_rng(0)
    kf = {"e0": {"actions": rng.normal(size=(2, 11)).astype(np.float32), "attrs": {"partitions": ["0", "1", "2"]}}}
    clouds = {f"e0/{k}": {"points": rng.normal(size=(1024, 3)).astype(np.float32)} for k in range(3)}
    params = PublishParams(platform={"center": (0.4, 0.1), "top_z": 0.01, "height": 0.004},
                           gripper={"finger_radius": 0.01})
    out = publish(kf, clouds, clouds, clouds, {}, params)
    arrays = {k for k in out if k != "attrs"}
    assert arrays == set(dataset.ARRAYS)
    attrs = out["attrs"]
    assert attrs["schema_version"] == dataset.SCHEMA_VERSION and attrs["action_layout"] == dataset.ACTION_LAYOUT
    assert attrs["dims"] == {k: list(v) for k, v in dataset.ARRAYS.items()}
    for name, dims in dataset.ARRAYS.items():
        assert out[name].ndim == len(dims), name
    assert set(attrs) - {"dims"} == set(dataset.ROOT_ATTRS)
    # The platform centre is derived from the one platform model: on the table under its top.
    assert np.allclose(attrs["platform_centre"], [0.4, 0.1, 0.006])
    g = attrs["gripper"]
    assert set(g) == set(dataset.GRIPPER_KEYS)
    assert g["finger_radius"] == 0.01 and g["finger_z_range"] == [-0.045, 0.010] and g["closing_axis"] == "y"


def test_doughtrain_reads_the_format_the_publisher_writes():
    """doughtrain keeps its own copy of the format (it imports nothing of ours): it must agree."""
    import doughtrain.format as theirs

    for name in ("SCHEMA_VERSION", "ARRAYS", "ACTION_LAYOUT", "GRIPPER_FRAME", "GRIPPER_KEYS", "ROOT_ATTRS"):
        assert getattr(theirs, name) == getattr(dataset, name), name
    assert set(theirs.READ_ATTRS) <= set(dataset.ROOT_ATTRS) and set(theirs.REQUIRED_ARRAYS) <= set(dataset.ARRAYS)
