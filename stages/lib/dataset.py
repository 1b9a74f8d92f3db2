"""The published dataset's format: array names and dimensions, the action layout, the
gripper description and the schema version. The publish stage writes from here; the
engine's export copies whatever the artifact declares in `attrs["dims"]`; `doughtrain`
keeps its own copy (`doughtrain/format.py`, checked equal by tests/test_dataset.py),
since training never imports the engine or the stages.

Layout (diffusion_policy's ReplayBuffer: time-major `data/*` with S rows, cumulative
`meta/episode_ends`). Row i with has_action[i] transitions to row i + 1 of its episode."""

SCHEMA_VERSION = 1

ARRAYS: dict[str, tuple[str, ...]] = {
    "data/shell": ("state", "point", "xyz"),
    "data/volumetric": ("state", "point", "xyz"),
    "data/action": ("state", "action_dim"),
    "data/has_action": ("state",),
    "dense/points": ("dense_point", "xyz"),
    "dense/offsets": ("state_edge",),
    "meta/episode_ends": ("episode",),
    "meta/episode_name": ("episode",),
    "meta/session": ("episode",),
    "meta/split": ("episode",),
    "meta/state_index": ("state",),
    "meta/state_split": ("state",),
}

ACTION_LAYOUT = ["tcp_x", "tcp_y", "tcp_z", "r00", "r10", "r20", "r01", "r11", "r21",
                 "width_before", "width_min"]

# The fixed part of the root attribute "gripper"; the finger's size comes from pipeline.yaml.
GRIPPER_FRAME = {
    "frame": "tcp",                 # the geometry below is in the TCP frame of the action
    "closing_axis": "y",            # TCP y = action columns r01, r11, r21
    "approach_axis": "z",           # along the fingers towards their tips; z = x × y
    "finger_axis_offset": "width/2 + finger_radius",  # finger axes at y = ±(w/2 + r), x = 0
    "width_columns": ["width_before", "width_min"],
}
GRIPPER_KEYS = ("frame", "closing_axis", "approach_axis", "finger_shape", "finger_radius", "finger_z_range",
                "finger_axis_offset", "width_columns")

ROOT_ATTRS = ("schema_version", "units", "frame", "platform_centre", "action_layout", "gripper", "split_mode",
              "test_fraction", "n_states", "n_episodes", "n_transitions", "excluded", "qa_flags")
