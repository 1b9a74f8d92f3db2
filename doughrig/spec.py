"""What the simulated rig records: the facts a pipeline.yaml "recording" section
states about it.  ``RECORDING_SPEC`` mirrors that section; everything else in
``doughrig`` imports its names from here, so the rig and the generated
pipeline.yaml cannot disagree.

Clock convention: pc1 (robot state + cam1..cam3) is the reference clock.  pc2's
clock runs ``PC2_CLOCK_OFFSET_S`` ahead, so every header stamp and record time in
pc2.bag is true time + 0.015 s; subtract the offset to get pc1 time."""

from __future__ import annotations

BASE_FRAME = "panda_link0"
HAND_FRAME = "panda_hand"
TCP_FRAME = "panda_hand_tcp"

STATIC_CAMERAS = ("cam1", "cam2", "cam3", "cam4")
WRIST_CAMERAS = ("cam5", "cam6")
CAMERAS = STATIC_CAMERAS + WRIST_CAMERAS
CAMERA_KIND = {**{c: "d435i" for c in STATIC_CAMERAS}, **{c: "d405" for c in WRIST_CAMERAS}}
CAMERA_BAG = {"cam1": "pc1", "cam2": "pc1", "cam3": "pc1", "cam4": "pc2", "cam5": "pc2", "cam6": "pc2"}
BAGS = ("pc1", "pc2")
PC2_CLOCK_OFFSET_S = 0.015
CLOCK_OFFSETS_S = {"pc1": 0.0, "pc2": PC2_CLOCK_OFFSET_S}

# Range (metres) in which each camera kind returns depth; outside it the pixel is 0.
DEPTH_RANGE_M = {"d435i": (0.19, 1.2), "d405": (0.07, 0.5)}
DEPTH_SCALE_M = 0.001  # 16UC1 depth in millimetres

# OpenCV HSV convention (H 0..179, S and V 0..255), inclusive bounds.
DOUGH_HSV = {"lower": (35, 80, 40), "upper": (85, 255, 255)}

JOINT_STATES_TOPIC = "/joint_states"
TF_TOPIC = "/tf"
TF_STATIC_TOPIC = "/tf_static"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")

PLATFORM = {
    "center_xy": (0.5, 0.0),  # in BASE_FRAME
    "size_xy": (0.15, 0.15),
    "height": 0.003,
    "table_z": 0.0,
    "top_z": 0.003,
}
ROD = {"arm_length": 0.008, "thickness": 0.002, "height": 0.010}  # cross-shaped mount at the centre


def camera_topics(camera: str) -> dict[str, str]:
    """realsense-ros topic names of one camera."""
    return {
        "color": f"/{camera}/color/image_raw",
        "depth": f"/{camera}/aligned_depth_to_color/image_raw",
        "color_info": f"/{camera}/color/camera_info",
        "depth_info": f"/{camera}/aligned_depth_to_color/camera_info",
    }


def optical_frame(camera: str) -> str:
    return f"{camera}_color_optical_frame"


def bag_topics(bag: str) -> list[str]:
    robot = [JOINT_STATES_TOPIC, TF_TOPIC, TF_STATIC_TOPIC] if bag == "pc1" else []
    cams = [t for c in CAMERAS if CAMERA_BAG[c] == bag for t in camera_topics(c).values()]
    return robot + cams


def _crop_box() -> dict[str, list[float]]:
    cx, cy = PLATFORM["center_xy"]
    hx, hy = (s / 2 for s in PLATFORM["size_xy"])
    return {"min": [cx - hx, cy - hy, PLATFORM["top_z"]], "max": [cx + hx, cy + hy, PLATFORM["top_z"] + 0.08]}


RECORDING_SPEC = {
    "layout": {
        "recording": "recordings/{session}/{episode}/{bag}.bag",
        "calibration_yaml": "calibration/{session}/{camera}.yaml",
        "calibration_block_recording": "calibration/{session}/block/{bag}.bag",
        "calibration_block_mesh": "calibration/{session}/block.ply",
    },
    "bags": {bag: {"clock_offset_s": CLOCK_OFFSETS_S[bag], "topics": bag_topics(bag)} for bag in BAGS},
    "cameras": {
        cam: {
            "kind": CAMERA_KIND[cam],
            "mount": "static" if cam in STATIC_CAMERAS else "wrist",
            "bag": CAMERA_BAG[cam],
            **{f"{k}_topic": v for k, v in camera_topics(cam).items()},
            "frame_id": optical_frame(cam),
            "depth_scale_m": DEPTH_SCALE_M,
            "depth_range_m": list(DEPTH_RANGE_M[CAMERA_KIND[cam]]),
            # easy_handeye: static cameras are eye-on-base, wrist cameras eye-in-hand.
            "extrinsics_parent": BASE_FRAME if cam in STATIC_CAMERAS else HAND_FRAME,
        }
        for cam in CAMERAS
    },
    "robot": {
        "joint_states_topic": JOINT_STATES_TOPIC,
        "tf_topic": TF_TOPIC,
        "tf_static_topic": TF_STATIC_TOPIC,
        "base_frame": BASE_FRAME,
        "hand_frame": HAND_FRAME,
        "tcp_frame": TCP_FRAME,
        "arm_joints": list(ARM_JOINTS),
        "finger_joints": list(FINGER_JOINTS),
        # finger width = joint1 + joint2 = gap between the fingers' inner surfaces
        "finger_width": "sum",
        "finger_diameter_m": 0.018,
        "max_finger_width_m": 0.08,
    },
    "dough": {"hsv_lower": list(DOUGH_HSV["lower"]), "hsv_upper": list(DOUGH_HSV["upper"])},
    "platform": {**{k: list(v) if isinstance(v, tuple) else v for k, v in PLATFORM.items()}, "crop_box": _crop_box()},
}
