import fpsample
import numpy as np
import point_cloud_utils as pcu
import pytest
import trimesh

from doughbuild.stage import StageError
from stages.mesh import MeshParams, mesh


def shell(shape: trimesh.Trimesh, n=1024, seed=0) -> dict:
    """An evenly sampled closed surface, as fps_shell + floor would hand it over."""
    dense = trimesh.sample.sample_surface(shape, 20000, seed=seed)[0].astype(np.float32)
    return {"points": dense[fpsample.bucket_fps_kdline_sampling(dense, n, h=7, start_idx=0)], "attrs": {}}


SPHERE = trimesh.creation.icosphere(5, radius=0.03)
SLAB = trimesh.creation.box((0.06, 0.04, 0.02))  # dough-like proportions


def winding_at(out, points):
    return pcu.triangle_soup_fast_winding_number(
        out["vertices"].astype(np.float64), out["faces"].astype(np.int64), np.asarray(points, dtype=np.float64)
    )


@pytest.mark.parametrize("shape", [SPHERE, SLAB], ids=["sphere", "slab"])
def test_poisson_volume_and_agreement(shape):
    out = mesh(shell(shape), MeshParams(methods=["poisson"]))
    a = out["attrs"]
    assert a["method"] == "poisson" and a["watertight"]
    assert abs(a["volume_m3"] / shape.volume - 1) < 0.03
    assert a["cloud_to_mesh_p95_mm"] < 1.5 and a["mesh_to_cloud_p95_mm"] < 3.0
    assert a["points_in"] == 1024 and a["points_out"] == len(out["vertices"])
    # Outward faces: the winding number is 1 inside, 0 outside.
    assert winding_at(out, [[0, 0, 0], [0.1, 0, 0]]) == pytest.approx([1, 0], abs=0.02)
    assert out["vertices"].dtype == np.float32 and out["faces"].dtype == np.int32


def test_alpha_schedule_rejects_the_hollow_skin_then_accepts():
    # Below half the slab's thickness the interior tetrahedra drop out: a hollow skin.
    out = mesh(shell(SLAB), MeshParams(methods=["alpha"], alphas=[0.004, 0.015]))
    a = out["attrs"]
    assert [t["setting"] for t in a["attempts"]] == [0.004, 0.015]
    assert a["attempts"][0]["rejected"] and a["attempts"][1]["rejected"] is None
    assert a["method"] == "alpha" and a["setting"] == 0.015
    assert abs(a["volume_m3"] / SLAB.volume - 1) < 0.03
    assert winding_at(out, [[0, 0, 0], [0.1, 0, 0]]) == pytest.approx([1, 0], abs=0.02)


def test_fallback_order_and_failure_lists_every_attempt():
    params = MeshParams(methods=["alpha", "poisson"], alphas=[0.004], max_cloud_to_mesh=1e-6, spacing_allowance=1e-4)
    expected = r"no reconstruction of 1024 points accepted \(alpha 0.004: .*; poisson 6: .*\)"
    with pytest.raises(StageError, match=expected):
        mesh(shell(SPHERE), params)
    out = mesh(shell(SPHERE), MeshParams(methods=["alpha", "poisson"], alphas=[0.004]))
    assert out["attrs"]["method"] == "poisson" and len(out["attrs"]["attempts"]) == 2


def test_deterministic():
    a, b = mesh(shell(SLAB), MeshParams(), seed=3), mesh(shell(SLAB), MeshParams(), seed=3)
    assert a["vertices"].tobytes() == b["vertices"].tobytes() and a["faces"].tobytes() == b["faces"].tobytes()
    assert a["attrs"] == b["attrs"]


# Four cameras around the platform and above it, as on the rig.
VIEWPOINTS = np.array([[0.3, 0, 0.3], [-0.3, 0, 0.3], [0, 0.3, 0.3], [0, -0.3, 0.3]], dtype=np.float32)


def seen_by_cameras(shape: trimesh.Trimesh, n=4096, seed=0) -> dict:
    """A cloud of `shape` resting on z = its bottom: each top or side point labelled with the
    camera that faces it most squarely, each bottom point (the floor) with -1."""
    points, faces = trimesh.sample.sample_surface(shape, 20000, seed=seed)
    normals = shape.face_normals[faces]
    keep = fpsample.bucket_fps_kdline_sampling(points.astype(np.float32), n, h=7, start_idx=0)
    points, normals = points[keep], normals[keep]
    view = VIEWPOINTS[None] - points[:, None]
    cosine = np.einsum("ikj,ij->ik", view / np.linalg.norm(view, axis=2, keepdims=True), normals)
    camera = np.where(normals[:, 2] < -0.9, -1, cosine.argmax(axis=1)).astype(np.int16)
    return {"points": points.astype(np.float32), "camera": camera, "viewpoints": VIEWPOINTS, "attrs": {}}, normals


def test_normals_turn_towards_the_camera_that_saw_them():
    from stages.mesh import camera_oriented

    cloud, true_normals = seen_by_cameras(SLAB)
    points = cloud["points"].astype(np.float64)
    rng = np.random.default_rng(0)
    scrambled = true_normals * rng.choice([-1.0, 1.0], size=(len(points), 1))  # unoriented, as estimated
    oriented = camera_oriented(points, scrambled, cloud["camera"].astype(np.int64), VIEWPOINTS.astype(np.float64), 15)
    agree = np.einsum("ij,ij->i", oriented, true_normals) > 0
    assert agree.mean() > 0.995


def test_poisson_with_cameras_records_it_and_keeps_the_volume():
    cloud, _ = seen_by_cameras(SLAB)
    out = mesh(cloud, MeshParams(methods=["poisson"]))
    assert out["attrs"]["normals"] == "camera"
    assert abs(out["attrs"]["volume_m3"] / SLAB.volume - 1) < 0.03
    without = mesh({"points": cloud["points"], "attrs": {}}, MeshParams(methods=["poisson"]))
    assert without["attrs"]["normals"] == "propagated"


def test_camera_indices_beyond_the_viewpoints_are_a_clear_error():
    cloud, _ = seen_by_cameras(SLAB)
    cloud["camera"][0] = 7
    with pytest.raises(StageError, match=r"'camera' must be \(4096,\) indices into the 4 viewpoints"):
        mesh(cloud, MeshParams())


def test_volume_of_a_mesh_with_a_small_hole_does_not_depend_on_where_it_sits():
    from stages.mesh import signed_volume

    box = trimesh.creation.box((0.06, 0.04, 0.02))
    box = trimesh.Trimesh(box.vertices, box.faces[1:], process=False)  # one triangle missing
    far = box.vertices + [0.5, 0.3, 0.1]  # where the dough sits in the robot base frame
    assert signed_volume(far, box.faces) == pytest.approx(signed_volume(box.vertices, box.faces), rel=1e-9)
    assert signed_volume(far, box.faces) == pytest.approx(0.06 * 0.04 * 0.02, rel=0.2)
