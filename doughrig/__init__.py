"""The simulated recording rig: a Franka Panda squeezing Play-Doh on a platform,
watched by 4 static D435i-like and 2 wrist D405-like cameras, recorded to ROS1
bags the way the thesis rig recorded them (see thesis 4.1, 5.1, 5.2).

Modules, in data-flow order: ``spec`` (what is recorded; pipeline.yaml facts),
``shapes`` -> ``dough`` (voxel grid and surface) -> ``grasps`` -> ``deform``
(squeeze model) -> ``trajectory`` / ``kinematics`` (robot motion) -> ``scene``,
``cameras``, ``render``, ``noise`` (RGB-D frames) -> ``bags``, ``recording``
(ROS1 bags) ; ``calib`` (easy_handeye YAMLs), ``groundtruth`` (npz);
``simulate`` ties them together."""

from .simulate import DEFAULT_FPS, DEFAULT_RESOLUTION, simulate
from .spec import PLATFORM, RECORDING_SPEC

__all__ = ["simulate", "DEFAULT_RESOLUTION", "DEFAULT_FPS", "RECORDING_SPEC", "PLATFORM"]
