import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.lib.calibfile import find_calibration, read_calibration
from doughbuild.stage import StageError

EYE_ON_BASE = """\
parameters:
  eye_on_hand: false
  freehand_robot_movement: false
  move_group: panda_arm
  move_group_namespace: /
  namespace: /easy_handeye_eye_on_base/
  robot_base_frame: panda_link0
  robot_effector_frame: panda_hand
  tracking_base_frame: cam1_color_optical_frame
  tracking_marker_frame: aruco_marker_frame
transformation:
  qw: {qw}
  qx: {qx}
  qy: {qy}
  qz: {qz}
  x: 0.61
  y: -0.32
  z: 0.41
"""

EYE_IN_HAND_FLAT = """\
eye_on_hand: true
robot_base_frame: panda_link0
robot_effector_frame: /panda_hand
tracking_base_frame: cam5_color_optical_frame
transformation: {x: 0.05, y: 0.0, z: 0.04, qx: 0.0, qy: 0.0, qz: 0.7071067811865476, qw: 0.7071067811865476}
"""


def _quat(rot):
    qx, qy, qz, qw = rot.as_quat()
    return dict(qx=qx, qy=qy, qz=qz, qw=qw)


def test_eye_on_base_maps_camera_points_to_base(tmp_path):
    rot = Rotation.from_euler("xyz", [150, 10, -40], degrees=True)
    p = tmp_path / "cam1.yaml"
    p.write_text(EYE_ON_BASE.format(**_quat(rot)))
    c = read_calibration(p)
    assert not c.eye_on_hand and c.parent_frame == "panda_link0" and c.camera_frame == "cam1_color_optical_frame"
    point_cam = np.array([0.01, -0.02, 0.5])
    np.testing.assert_allclose(c.matrix[:3, :3] @ point_cam + c.matrix[:3, 3],
                               rot.apply(point_cam) + [0.61, -0.32, 0.41], atol=1e-12)
    np.testing.assert_array_equal(c.matrix[3], [0, 0, 0, 1])


def test_eye_in_hand_old_flat_layout(tmp_path):
    p = tmp_path / "cam5.yaml"
    p.write_text(EYE_IN_HAND_FLAT)
    c = read_calibration(p)
    assert c.eye_on_hand and c.parent_frame == "panda_hand"   # leading '/' of old tf names dropped
    np.testing.assert_allclose(c.matrix[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert find_calibration([str(tmp_path / "cam1.yaml"), str(p)], "cam5.yaml", "ctx").path == str(p)


@pytest.mark.parametrize("text, match", [
    ("parameters: {eye_on_hand: false}\n", r"missing field 'transformation'"),
    (EYE_ON_BASE.replace("  x: 0.61\n", "").format(qx=0, qy=0, qz=0, qw=1), r"missing field 'transformation.x'"),
    (EYE_ON_BASE.replace("  robot_base_frame: panda_link0\n", "").format(qx=0, qy=0, qz=0, qw=1),
     r"missing field 'parameters.robot_base_frame'"),
    (EYE_ON_BASE.replace("eye_on_hand: false", "eye_on_hand: maybe").format(qx=0, qy=0, qz=0, qw=1),
     r"field 'parameters.eye_on_hand' must be true or false"),
    (EYE_ON_BASE.format(qx=0, qy=0, qz=0, qw="abc"), r"field 'transformation.qw' must be a finite number, got 'abc'"),
    (EYE_ON_BASE.format(qx=0, qy=0, qz=0.5, qw=1), r"field 'transformation.q\*' is not a unit quaternion \(norm 1.118034\)"),
    ("parameters: [1, 2\n", r"cannot be read as YAML"),
    ("- just\n- a list\n", r"expected an easy_handeye mapping"),
])
def test_bad_files_name_file_and_field(tmp_path, text, match):
    p = tmp_path / "camX.yaml"
    p.write_text(text)
    with pytest.raises(StageError, match=rf"calibration file .*camX.yaml: {match}"):
        read_calibration(p)


def test_missing_calibration_file_lists_the_session_files(tmp_path):
    with pytest.raises(StageError, match=r"episode 'e1': camera cam3: no calibration file named 'cam3.yaml' "
                                         r"among the session's calibration files \['cam1.yaml', 'cam2.yaml'\]"):
        find_calibration([str(tmp_path / "cam2.yaml"), str(tmp_path / "cam1.yaml")], "cam3.yaml", "episode 'e1': camera cam3")
