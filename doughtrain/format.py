"""The published dataset's format, as doughtrain reads it: array names and dimensions, the
root attributes it needs, the action layout, the gripper description and the schema
version. A plain module of constants (no imports), the one place the loader takes names
from. The publisher keeps its own copy (stages/lib/dataset.py); a test compares the two,
since doughtrain never imports the engine or the stages.

Layout (diffusion_policy's ReplayBuffer: time-major `data/*` with S rows, cumulative
`meta/episode_ends`). Row i with has_action[i] transitions to row i + 1 of its episode.
"""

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
REQUIRED_ARRAYS = ("data/shell", "data/volumetric", "data/action", "data/has_action",
                   "meta/episode_ends", "meta/episode_name", "meta/split")   # the rest are optional

ACTION_LAYOUT = ["tcp_x", "tcp_y", "tcp_z", "r00", "r10", "r20", "r01", "r11", "r21",
                 "width_before", "width_min"]
ACTION_SIZE = len(ACTION_LAYOUT)

# The root attribute "gripper": the fingers' geometry in the TCP frame of the action.
GRIPPER_FRAME = {
    "frame": "tcp",                 # the geometry below is in the TCP frame of the action
    "closing_axis": "y",            # TCP y = action columns r01, r11, r21
    "approach_axis": "z",           # along the fingers towards their tips; z = x × y
    "finger_axis_offset": "width/2 + finger_radius",  # finger axes at y = ±(w/2 + r), x = 0
    "width_columns": ["width_before", "width_min"],
}
GRIPPER_KEYS = ("frame", "closing_axis", "approach_axis", "finger_shape", "finger_radius", "finger_z_range",
                "finger_axis_offset", "width_columns")
FINGER_SHAPES = ("cylinder",)

ROOT_ATTRS = ("schema_version", "units", "frame", "platform_centre", "action_layout", "gripper", "split_mode",
              "test_fraction", "n_states", "n_episodes", "n_transitions", "excluded", "qa_flags")
READ_ATTRS = ("schema_version", "units", "platform_centre", "gripper")   # what doughtrain reads
