"""ICP fine-tuning on a synthetic block recording: four static cameras around an
asymmetric block (an L-prism with a ball on one arm) on a 15 cm platform 3 mm above the
table, rendered by ray casting, with 0.5 mm depth noise; camera 2's published pose is off
by 6 mm and 0.8°. A second take has every camera off, and a wrist camera (eye-in-hand)
looking down from the hand, for the platform anchor, which needs no camera to be right."""

import numpy as np
import open3d as o3d
import pytest
import trimesh

from stages.calibrate import CalibrateParams, angle_deg, calibrate, fit_platform, icp, rotation
from doughbuild.stage import StageError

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


def offset(mm, deg, axis=(0.3, 0.5, 0.8), direction=(1.0, -1.0, 0.5)) -> np.ndarray:
    """A rotation of `deg` about the platform centre, then a shift of `mm`."""
    axis, direction = np.asarray(axis, dtype=float), np.asarray(direction, dtype=float)
    t = np.eye(4)
    t[:3, :3] = rotation(axis / np.linalg.norm(axis) * np.radians(deg))
    t[:3, 3] = CENTER - t[:3, :3] @ CENTER + direction / np.linalg.norm(direction) * mm / 1000
    return t


def error(t) -> tuple[float, float]:
    """mm at the platform centre and degrees of a residual transform."""
    return float(np.linalg.norm(t[:3, :3] @ CENTER + t[:3, 3] - CENTER) * 1000), angle_deg(t)


def world() -> tuple[list[trimesh.Trimesh], np.ndarray]:
    """The block placed on the platform, the platform, the table; and the block's pose."""
    placed = block_mesh()
    yaw = trimesh.transformations.rotation_matrix(np.radians(30), [0, 0, 1])
    yaw[:3, 3] = [0.51, 0.01, 0.003]
    placed.apply_transform(yaw)
    platform = trimesh.creation.box((0.15, 0.15, 0.003))
    platform.apply_translation([0.5, 0, 0.0015])
    table = trimesh.creation.box((0.9, 0.8, 0.01))
    table.apply_translation([0.5, 0, -0.005])
    return [placed, platform, table], yaw


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    rng = np.random.default_rng(0)
    meshes, yaw = world()
    elevation = np.radians(40)
    true_poses = [
        look_at(CENTER + 0.42 * np.array([np.cos(a) * np.cos(elevation), np.sin(a) * np.cos(elevation),
                                          np.sin(elevation)]), CENTER)
        for a in np.radians([45, 135, 225, 315])
    ]
    cameras = [f"cam{i}" for i in range(4)]
    block = {"attrs": {"cameras": cameras, "kinds": ["static"] * len(cameras)}}
    for i, (camera, pose) in enumerate(zip(cameras, true_poses)):
        block[f"cams/{camera}/depth"] = render(meshes, pose, rng)
        block[f"cams/{camera}/color"] = np.zeros((*SHAPE, 3), np.uint8)
        block[f"cams/{camera}/K"] = K
        block[f"cams/{camera}/pose"] = (offset(6, 0.8) if i == 2 else np.eye(4)) @ pose
    path = tmp_path_factory.mktemp("block") / "block.ply"
    block_mesh().export(path)
    return block, true_poses, str(path), yaw


# The hand above the platform, pointing down, and the wrist camera's true and published
# poses in the hand frame (published: off by a 0.9° turn and a 7 mm shift there).
HAND = np.array([[1.0, 0, 0, 0.5], [0, -1, 0, 0.0], [0, 0, -1, 0.4], [0, 0, 0, 1]])
WRIST_TRUE = np.linalg.inv(HAND) @ look_at(np.array([0.55, 0.04, 0.30]), CENTER)
WRIST_PUBLISHED = WRIST_TRUE @ np.linalg.inv(offset(7, 0.9, (1, 0, 0.2), (0.2, 1, -0.3)))
ALL_OFF = [(9, 0.6, (0, 0, 1), (1, 0.2, 0)), (5, 1.0, (1, 1, 0), (0, 1, 1)), (6, 0.8, (0.3, 0.5, 0.8), (1, -1, 0.5)),
           (15, 0.7, (-0.5, 0.2, 1), (-1, -0.5, 0.2))]


@pytest.fixture(scope="module")
def all_off(scene):
    """The scene's take with every static camera's pose off by 5-15 mm and 0.6-1°, all in
    different directions, and a wrist camera added; and the true poses."""
    block, true_poses, mesh_path, block_pose = scene
    off = {k: v for k, v in block.items() if k != "attrs"}
    for i, (mm, deg, axis, direction) in enumerate(ALL_OFF):
        off[f"cams/cam{i}/pose"] = offset(mm, deg, axis, direction) @ true_poses[i]
    wrist_true = HAND @ WRIST_TRUE
    off["cams/wrist/depth"] = render(world()[0], wrist_true, np.random.default_rng(1), noise=0.0004)
    off["cams/wrist/color"] = np.zeros((*SHAPE, 3), np.uint8)
    off["cams/wrist/K"] = K
    off["cams/wrist/pose"] = HAND @ WRIST_PUBLISHED
    off["attrs"] = {"cameras": [*block["attrs"]["cameras"], "wrist"], "kinds": [*block["attrs"]["kinds"], "wrist"]}
    return off, [*true_poses, wrist_true], mesh_path, block_pose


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


def test_icp_recovers_a_known_offset():
    """Point-to-plane ICP of one sampling of the block onto another, moved by 3 mm and 1.5°."""
    mesh = block_mesh()
    target, faces = trimesh.sample.sample_surface(mesh, 6000, seed=np.random.default_rng(0))
    source, source_faces = trimesh.sample.sample_surface(mesh, 3000, seed=np.random.default_rng(1))
    center = np.array([0.0, 0.0, 0.02])
    known = np.eye(4)  # 1.5° about the block's centre, then 3 mm
    known[:3, :3] = rotation(np.radians(1.5) * np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8]))
    known[:3, 3] = center - known[:3, :3] @ center + np.array([2.0, -2.0, 1.0]) / 1000
    away = np.linalg.inv(known)
    moved = source @ away[:3, :3].T + away[:3, 3]
    fit = icp(moved, mesh.face_normals[source_faces] @ away[:3, :3].T, target, mesh.face_normals[faces], np.eye(4),
              [0.01, 0.005, 0.0025], 30, 0.001)
    mm = np.linalg.norm(fit.transform[:3, :3] @ center + fit.transform[:3, 3] - known[:3, :3] @ center - known[:3, 3])
    assert mm * 1000 < 0.05 and angle_deg(fit.transform @ away) < 0.02, (mm * 1000, angle_deg(fit.transform @ away))
    assert fit.fitness > 0.99 and fit.rmse < 0.001


def test_platform_fit_puts_each_camera_where_its_view_of_the_platform_says(scene):
    block, true_poses, _, _ = scene
    params = CalibrateParams(method="block_mesh")
    for i in (0, 2):  # right, and off by 6 mm and 0.8°
        correction, view = fit_platform(block, f"cam{i}", params)
        mm, deg = error(correction @ block[f"cams/cam{i}/pose"] @ np.linalg.inv(true_poses[i]))
        assert mm < 0.3 and deg < 0.1, (i, mm, deg)  # about 0.7 mm without the side-wall correction
        assert len(view.plane) > 1000 and len(view.ray_top) > 200
        assert set(zip(view.axis.tolist(), view.sign.tolist())) == {(0, -1.0), (0, 1.0), (1, -1.0), (1, 1.0)}


def test_platform_anchor_recovers_every_camera_and_is_deterministic(all_off):
    """No camera is right, so an anchor of hand-eye poses (mean, reference) keeps their
    error; the platform fixes each camera on its own, the wrist camera in its hand frame."""
    block, true_poses, mesh_path, block_pose = all_off
    params = CalibrateParams(method="block_mesh", joint_rounds=1)
    out = calibrate(block, [mesh_path], params, seed=1)
    for i, true in enumerate(true_poses):
        before = error(block[f"cams/{out['attrs']['cameras'][i]}/pose"] @ np.linalg.inv(true))
        mm, deg = error(out["refined_poses"][i] @ np.linalg.inv(true))
        assert before[0] > 2.5 and mm < 0.5 and deg < 0.15, (i, before, mm, deg)
    mm, deg = error(np.asarray(out["attrs"]["block_pose"]) @ np.linalg.inv(block_pose))
    assert mm < 0.5 and deg < 0.2
    # Eye-in-hand: the correction holds in the hand frame, so at any other hand pose too.
    assert np.allclose(out["corrections_cam"][4], np.linalg.inv(WRIST_PUBLISHED) @ WRIST_TRUE, atol=2e-3)
    per = out["attrs"]["per_camera"]
    assert all(per[c]["outline_points"] > 200 and per[c]["outline_rmse_mm"] < 1.0 for c in per)
    assert all(per[c]["platform_points"] > 1000 and per[c]["platform_rmse_mm"] < 1.0 for c in per)
    again = calibrate(block, [mesh_path], params, seed=1)
    assert all(out[k].tobytes() == again[k].tobytes() for k in ("corrections", "corrections_cam", "refined_poses"))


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


def test_platform_out_of_view_fails(scene):
    block, _, mesh_path, _ = scene
    elsewhere = CalibrateParams(method="block_mesh", platform={"center": (0.5, 0.3)})
    with pytest.raises(StageError, match=r"camera 'cam0' sees \d+ points of the platform top and \d+ of its outline, "
                                         r"need ≥ 200 and ≥ 100; check platform"):
        calibrate(block, [mesh_path], elsewhere)
    clouds = dict(block)
    del clouds["cams/cam0/depth"]
    clouds["cams/cam0/points"] = np.zeros((10, 3), np.float32)
    with pytest.raises(StageError, match="anchor platform needs depth images, and camera 'cam0' has none"):
        calibrate(clouds, [mesh_path], CalibrateParams(method="block_mesh"))


def test_implausible_correction_fails(scene):
    block, _, _, _ = scene
    with pytest.raises(StageError, match=r"implausible corrections \(mm, degrees\) \{'cam2': \(6\.\d, 0\.\d+\)\}"):
        calibrate(block, [], CalibrateParams(max_correction_mm=3, start_offset=0, joint_rounds=0))
