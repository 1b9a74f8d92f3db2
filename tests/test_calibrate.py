"""ICP fine-tuning on a synthetic block recording: four static cameras around an
asymmetric block (an L-prism with a ball on one arm), rendered by ray casting, with
0.5 mm depth noise; camera 2's published pose is off by 6 mm and 0.8°."""

import numpy as np
import open3d as o3d
import pytest
import trimesh

from stages.calibrate import CalibrateParams, angle_deg, calibrate, rotation
from stages.errors import StageError

CENTER = np.array([0.5, 0.0, 0.02])  # the platform centre, as CalibrateParams assumes
K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
SHAPE = (240, 320)


def l_prism(outer=(0.08, 0.05), notch=(0.05, 0.025), height=0.04) -> trimesh.Trimesh:
    ox, oy = outer
    nx, ny = notch
    ring = np.array([[0, 0], [ox, 0], [ox, oy - ny], [ox - nx, oy - ny], [ox - nx, oy], [0, oy]]) - [ox / 2, oy / 2]
    n = len(ring)
    vertices = np.vstack([np.column_stack([ring, np.zeros(n)]), np.column_stack([ring, np.full(n, height)])])
    fan = [(3, (3 + k) % n, (3 + k + 1) % n) for k in range(1, n - 1)]  # from the reflex corner
    faces = [(a, c, b) for a, b, c in fan] + [(a + n, b + n, c + n) for a, b, c in fan]
    for i in range(n):
        j = (i + 1) % n
        faces += [(i, j, j + n), (i, j + n, i + n)]
    return trimesh.Trimesh(vertices, np.array(faces), process=False)


def block_mesh() -> trimesh.Trimesh:
    ball = trimesh.creation.icosphere(3, radius=0.015)
    ball.apply_translation([0.025, -0.012, 0.05])
    return trimesh.util.concatenate([l_prism(), ball])


def look_at(eye, target) -> np.ndarray:
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = eye
    return pose


def render(meshes, pose, rng, noise=0.0005) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
    v, u = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1).reshape(-1, 3)
    rays = np.hstack([np.broadcast_to(pose[:3, 3], rays_cam.shape), rays_cam @ pose[:3, :3].T]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(SHAPE)  # = depth, as ray z = 1
    depth = np.where(np.isfinite(t), t, 0).astype(np.float32)
    depth[depth > 0] += rng.normal(0, noise, int((depth > 0).sum())).astype(np.float32)
    return depth


def offset(mm, deg) -> np.ndarray:
    """A rotation of `deg` about the platform centre, then a shift of `mm`."""
    axis, direction = np.array([0.3, 0.5, 0.8]), np.array([1.0, -1.0, 0.5])
    t = np.eye(4)
    t[:3, :3] = rotation(axis / np.linalg.norm(axis) * np.radians(deg))
    t[:3, 3] = CENTER - t[:3, :3] @ CENTER + direction / np.linalg.norm(direction) * mm / 1000
    return t


def error(t) -> tuple[float, float]:
    """mm at the platform centre and degrees of a residual transform."""
    return float(np.linalg.norm(t[:3, :3] @ CENTER + t[:3, 3] - CENTER) * 1000), angle_deg(t)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    rng = np.random.default_rng(0)
    placed = block_mesh()
    yaw = trimesh.transformations.rotation_matrix(np.radians(30), [0, 0, 1])
    yaw[:3, 3] = [0.51, 0.01, 0.003]
    placed.apply_transform(yaw)
    platform = trimesh.creation.box((0.15, 0.15, 0.003))
    platform.apply_translation([0.5, 0, 0.0015])
    table = trimesh.creation.box((0.9, 0.8, 0.01))
    table.apply_translation([0.5, 0, -0.005])
    elevation = np.radians(40)
    true_poses = [
        look_at(CENTER + 0.42 * np.array([np.cos(a) * np.cos(elevation), np.sin(a) * np.cos(elevation),
                                          np.sin(elevation)]), CENTER)
        for a in np.radians([45, 135, 225, 315])
    ]
    cameras = [f"cam{i}" for i in range(4)]
    block = {"attrs": {"cameras": cameras, "kinds": ["static"] * len(cameras)}}
    for i, (camera, pose) in enumerate(zip(cameras, true_poses)):
        block[f"cams/{camera}/depth"] = render([placed, platform, table], pose, rng)
        block[f"cams/{camera}/color"] = np.zeros((*SHAPE, 3), np.uint8)
        block[f"cams/{camera}/K"] = K
        block[f"cams/{camera}/pose"] = (offset(6, 0.8) if i == 2 else np.eye(4)) @ pose
    path = tmp_path_factory.mktemp("block") / "block.ply"
    block_mesh().export(path)
    return block, true_poses, str(path), yaw


# Camera-to-camera registration of partial views leaves more rotation than registering
# each view to the complete mesh.
MAX_DEG = {"reference_camera": 0.4, "block_mesh": 0.2}


@pytest.mark.parametrize("method", ["reference_camera", "block_mesh"])
def test_recovers_a_6_mm_08_degree_offset(scene, method):
    block, true_poses, mesh_path, block_pose = scene
    out = calibrate(block, [mesh_path], CalibrateParams(method=method, anchor="reference"), seed=1)
    before = error(block["cams/cam2/pose"] @ np.linalg.inv(true_poses[2]))
    assert before == pytest.approx((6.0, 0.8), abs=0.01)
    for i, true in enumerate(true_poses):
        mm, deg = error(out["refined_poses"][i] @ np.linalg.inv(true))
        assert mm < 0.6 and deg < MAX_DEG[method], (method, i, mm, deg)
    per = out["attrs"]["per_camera"]
    assert per["cam2"]["correction_mm"] == pytest.approx(6.0, abs=0.6)
    assert per["cam2"]["correction_deg"] == pytest.approx(0.8, abs=0.3)
    assert all(per[c]["fitness"] > 0.8 and per[c]["rmse_mm"] < 2.0 for c in per)
    assert out["attrs"]["reference"] != "cam2"
    # The contract: refined_pose = corrections @ pose = pose @ corrections_cam.
    poses = np.stack([block[f"cams/cam{i}/pose"] for i in range(4)])
    assert np.allclose(out["refined_poses"], out["corrections"] @ poses)
    assert np.allclose(out["refined_poses"], poses @ out["corrections_cam"])
    if method == "block_mesh":
        mm, deg = error(np.asarray(out["attrs"]["block_pose"]) @ np.linalg.inv(block_pose))
        assert mm < 0.6 and deg < 0.2


def test_mean_anchor_keeps_the_cameras_right_on_average(scene):
    block, true_poses, mesh_path, _ = scene
    out = calibrate(block, [mesh_path], CalibrateParams(method="block_mesh", anchor="mean", joint_rounds=1), seed=1)
    # The cameras agree with each other as well as with the reference anchor ...
    errors = [out["refined_poses"][i] @ np.linalg.inv(true) for i, true in enumerate(true_poses)]
    moved = np.array([e[:3, :3] @ CENTER + e[:3, 3] for e in errors])
    assert np.linalg.norm(moved - moved.mean(axis=0), axis=1).max() < 0.0003
    # ... and the corrections average to none: the 6 mm of camera 2 is shared by all four.
    shifts = np.array([c[:3, :3] @ CENTER + c[:3, 3] - CENTER for c in out["corrections"]])
    assert np.linalg.norm(shifts.mean(axis=0)) < 1e-6
    assert np.linalg.norm(moved.mean(axis=0) - CENTER) == pytest.approx(1.5e-3, abs=0.4e-3)


def test_deterministic_and_skip(scene):
    block, _, _, _ = scene
    params = CalibrateParams(skip=["cam3"], joint_rounds=1, start_offset=0)
    a, b = calibrate(block, [], params), calibrate(block, [], params)
    assert all(a[k].tobytes() == b[k].tobytes() for k in ("corrections", "corrections_cam", "refined_poses"))
    assert np.array_equal(a["corrections"][3], np.eye(4)) and a["attrs"]["per_camera"]["cam3"]["skipped"]


def test_camera_without_block_points_fails(scene):
    block, _, _, _ = scene
    empty = dict(block)
    empty["cams/cam1/depth"] = np.zeros(SHAPE, np.float32)
    with pytest.raises(StageError, match=r"camera 'cam1' sees 0 block points in the region, need ≥ 200"):
        calibrate(empty, [], CalibrateParams())
    with pytest.raises(StageError, match="block_mesh needs the block's mesh"):
        calibrate(block, [], CalibrateParams(method="block_mesh"))


def test_implausible_correction_fails(scene):
    block, _, _, _ = scene
    with pytest.raises(StageError, match=r"implausible corrections \(mm, degrees\) \{'cam2': \(6\.\d, 0\.\d+\)\}"):
        calibrate(block, [], CalibrateParams(max_correction_mm=3, start_offset=0, joint_rounds=0))
