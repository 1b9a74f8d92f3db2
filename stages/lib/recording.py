"""What a recording holds: the cameras, the robot's topics and frames, and the clocks.

This is the `recording:` section of pipeline.yaml. It describes facts about the rig, not
processing choices: the key-frame thresholds live in `keyframes.KeyframeParams` and the
frame-skew limit in `ingest.IngestParams`, so that tuning one stage does not re-key the
other. The defaults describe the thesis rig (4 static D435i, 2 wrist D405, realsense-ros
topic names, a Franka Panda), which the simulated rig reproduces.
"""

from __future__ import annotations

from fnmatch import fnmatch
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

# Valid depth per camera model (datasheet ideal ranges): the thesis rig uses D435i for the
# static and D405 for the wrist cameras.
from stages.lib.depth import DEPTH_RANGE as DEPTH_RANGE_BY_KIND


class CameraSpec(BaseModel):
    """One camera: either colour + depth + camera-info topics, or one PointCloud2 topic."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(description="camera name, used in output array names (cams/<name>/...)")
    kind: Literal["static", "wrist"] = Field(
        "static", description="static: eye-on-base calibration; wrist: eye-in-hand, pose follows tf")
    color: str | None = Field(
        None, description="sensor_msgs/Image or CompressedImage colour topic; default /<name>/color/image_raw")
    depth: str | None = Field(
        None, description="depth topic, aligned to colour; default /<name>/aligned_depth_to_color/image_raw")
    camera_info: str | None = Field(
        None, description="CameraInfo of the colour stream; default /<name>/color/camera_info")
    pointcloud: str | None = Field(
        None, description="sensor_msgs/PointCloud2 topic (RoboCraft-style rigs); replaces the three image topics")
    calibration: str | None = Field(
        None, description="easy_handeye YAML file name among the session's calibration files; default <name>.yaml")
    depth_scale: float | str = Field(
        0.001, description="metres per depth unit for integer depth, or the topic that carries it "
                           "(e.g. librealsense '/device_0/sensor_0/option/Depth Units/value')")
    depth_range: tuple[float, float] | None = Field(
        None, description="valid depth [min, max] in metres; readings outside become 0. "
                          "Default by kind: static (D435i) 0.3-3.0, wrist (D405) 0.07-0.5")

    @model_validator(mode="after")
    def _fill_defaults(self) -> CameraSpec:
        # realsense-ros names its topics after the camera namespace; filling them here makes
        # an explicit and a defaulted spec canonicalise (and so hash) the same.
        if self.pointcloud is not None:
            if any(t is not None for t in (self.color, self.depth, self.camera_info)):
                raise ValueError(f"camera {self.name!r}: give either pointcloud or color/depth/camera_info, not both")
        else:
            self.color = self.color or f"/{self.name}/color/image_raw"
            self.depth = self.depth or f"/{self.name}/aligned_depth_to_color/image_raw"
            self.camera_info = self.camera_info or f"/{self.name}/color/camera_info"
        self.calibration = self.calibration or f"{self.name}.yaml"
        if self.depth_range is None:
            self.depth_range = DEPTH_RANGE_BY_KIND[self.kind]
        if not 0 <= self.depth_range[0] < self.depth_range[1]:
            raise ValueError(f"camera {self.name!r}: depth_range must be 0 <= min < max, got {self.depth_range}")
        return self


class RobotSpec(BaseModel):
    """Where the robot state is and what its frames are called (Panda URDF names)."""

    model_config = ConfigDict(extra="forbid")

    joint_states: str = Field("/joint_states", description="sensor_msgs/JointState topic")
    finger_joints: list[str] = Field(
        ["panda_finger_joint1", "panda_finger_joint2"],
        description="prismatic finger joints; the finger width is their sum")
    tf: str = Field("/tf", description="tf/tfMessage or tf2_msgs/TFMessage topic")
    tf_static: str = Field("/tf_static", description="static transforms topic")
    base_frame: str = Field("panda_link0", description="robot base: the frame of every output pose")
    hand_frame: str = Field("panda_hand", description="hand frame, whose motion decides hover stillness")
    tcp_frame: str = Field("panda_hand_tcp", description="tool centre point between the fingertips (the action's pose)")


def _thesis_cameras() -> list[CameraSpec]:
    return [CameraSpec(name=f"cam{i}", kind="static" if i <= 4 else "wrist") for i in range(1, 7)]


class RecordingSpec(BaseModel):
    """The recording description shared by the keyframes and ingest stages."""

    model_config = ConfigDict(extra="forbid")

    cameras: list[CameraSpec] = Field(
        default_factory=_thesis_cameras, description="cameras; default the thesis rig cam1..cam4 static, cam5..cam6 wrist")
    robot: RobotSpec = Field(default_factory=RobotSpec, description="robot-state topics and frame names")
    clock_offsets: dict[str, float] = Field(
        default_factory=dict,
        description="bag file-name glob -> seconds to ADD to that bag's stamps to bring them to the robot "
                    "clock; the first matching glob wins, unmatched bags get 0")

    @model_validator(mode="after")
    def _unique_names(self) -> RecordingSpec:
        names = [c.name for c in self.cameras]
        if dupes := sorted({n for n in names if names.count(n) > 1}):
            raise ValueError(f"camera names must be unique; repeated: {dupes}")
        return self

    def clock_offset(self, path: str | Path) -> float:
        """Seconds to add to the stamps of the bag at `path` (matched on its file name)."""
        name = Path(path).name
        return next((s for g, s in self.clock_offsets.items() if fnmatch(name, g)), 0.0)
