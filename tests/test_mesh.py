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


# --- carved: Poisson told what the cameras saw through ----------------------------------------

# A squeezed dough's worst case in miniature: a 60 x 40 x 10 mm cap on a 40 x 30 x 10 mm stem,
# standing on a platform at z = 0. No camera sees under the cap's overhang from above, so the
# floor (the shadow, 4 mm inset) reaches beyond the stem and Poisson closes a wall down from the
# cap's edge; two low cameras see the platform under the overhang, through that wall.
STEM = trimesh.creation.box((0.04, 0.03, 0.01), trimesh.transformations.translation_matrix([0, 0, 0.005]))
CAP = trimesh.creation.box((0.06, 0.04, 0.01), trimesh.transformations.translation_matrix([0, 0, 0.015]))
MUSHROOM_VOLUME = STEM.volume + CAP.volume
RIG = np.array([[0.0, 0.0, 0.35], [0.3, 0.0, 0.08], [-0.3, 0.0, 0.08], [0.0, 0.3, 0.08], [0.0, -0.3, 0.08],
                [0.2, 0.2, 0.25], [-0.2, -0.2, 0.25]])


def seen_scene(seed=0):
    """The dough surface and the platform around it as the RIG cameras see them: each point kept
    where some camera's ray reaches it first, labelled with the camera that sees it most squarely."""
    rng = np.random.default_rng(seed)
    solid = trimesh.util.concatenate([STEM, CAP])
    points, faces = trimesh.sample.sample_surface(solid, 30000, seed=seed)
    normals = solid.face_normals[faces]
    # Drop the faces the two boxes share or stand on: the stem's top, the cap's bottom over the stem, z = 0.
    hidden = (np.isclose(points[:, 2], 0.01) & (np.abs(points[:, 0]) < 0.02) & (np.abs(points[:, 1]) < 0.015)) \
        | np.isclose(points[:, 2], 0.0)
    points, normals = points[~hidden], normals[~hidden]
    table = rng.uniform([-0.06, -0.05], [0.06, 0.05], size=(15000, 2))
    table = table[~((np.abs(table[:, 0]) < 0.02) & (np.abs(table[:, 1]) < 0.015))]
    points = np.vstack([points, np.column_stack([table, np.zeros(len(table))])])
    normals = np.vstack([normals, np.tile([0.0, 0.0, 1.0], (len(table), 1))])
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(solid.vertices.astype(np.float32)), o3d.core.Tensor(solid.faces.astype(np.uint32)))
    best = np.full(len(points), -1)
    best_cos = np.zeros(len(points))
    for c, eye in enumerate(RIG):
        view = points - eye
        length = np.linalg.norm(view, axis=1)
        rays = np.hstack([np.tile(eye, (len(points), 1)), view / length[:, None]]).astype(np.float32)
        blocked = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() < length - 1e-5
        cos = -np.einsum("ij,ij->i", view / length[:, None], normals)
        better = ~blocked & (cos > 0.05) & (cos > best_cos)
        best[better], best_cos[better] = c, cos[better]
    seen = best >= 0
    return points[seen].astype(np.float32), best[seen].astype(np.int16), ~np.isclose(points[seen, 2], 0.0)


def mushroom_state():
    from stages.floor import FloorParams, floor

    points, camera, dough = seen_scene()
    keep = fpsample.bucket_fps_kdline_sampling(points[dough], 4096, h=7, start_idx=0)
    cloud = {"points": points[dough][keep], "camera": camera[dough][keep], "viewpoints": RIG.astype(np.float32)}
    floored = floor(cloud, FloorParams(platform={"top_z": 0.0}))
    scene = {"points": points, "camera": camera, "viewpoints": RIG.astype(np.float32)}
    return floored, scene


def test_carved_cuts_the_air_seen_under_an_overhang():
    floored, scene = mushroom_state()
    poisson_only = mesh(floored, MeshParams(methods=["poisson"]), seed=1)
    out = mesh(floored, MeshParams(), seed=1, scene=scene)
    a = out["attrs"]
    assert a["method"] == "carved" and a["carved_m3"] > 1e-6 and a["carve_points"] > 0
    poisson_error = poisson_only["attrs"]["volume_m3"] / MUSHROOM_VOLUME - 1
    carved_error = a["volume_m3"] / MUSHROOM_VOLUME - 1
    assert poisson_error > 0.05  # the wall under the overhang
    assert abs(carved_error) < 0.03 and abs(carved_error) < poisson_error / 2
    # Under the overhang, beside the stem: inside Poisson's mesh, outside the carved one.
    probes = [[0.026, 0.0, 0.004], [-0.026, 0.0, 0.004]]
    assert (winding_at(poisson_only, probes) > 0.5).all() and (winding_at(out, probes) < 0.5).all()
    # Both are kept for the volume choice, the carved first.
    assert list(out["candidate_methods"]) == ["carved", "poisson"] and [c["method"] for c in a["candidates"]] == \
        ["carved", "poisson"]
    assert out["candidate_vertex_counts"].sum() == len(out["candidate_vertices"])
    again = mesh(floored, MeshParams(), seed=1, scene=scene)
    assert all(again[k].tobytes() == out[k].tobytes() for k in out if k != "attrs") and again["attrs"] == a


def test_carved_is_skipped_without_a_scene_and_poisson_comes_first():
    floored, _ = mushroom_state()
    out = mesh(floored, MeshParams(), seed=1)
    assert out["attrs"]["method"] == "poisson"
    assert out["attrs"]["attempts"][0] == {"method": "carved", "setting": 6, "rejected": None,
                                           "skipped": "no scene input with cameras"}


def test_the_volume_prior_leaves_each_state_out():
    from stages.mesh import PriorParams, volume_prior

    volumes = {"e/0": 100e-6, "e/1": 101e-6, "e/2": 130e-6, "e/10": 99e-6}
    out = volume_prior({p: {"attrs": {"volume_m3": v}} for p, v in volumes.items()}, PriorParams())
    assert list(out["states"]) == ["e/0", "e/1", "e/2", "e/10"]  # in state order
    assert out["prior_m3"] == pytest.approx([101e-6, 100e-6, 100e-6, 101e-6])
    assert out["attrs"]["drift"] == pytest.approx(130 / 99 - 1)
    two = volume_prior({p: {"attrs": {"volume_m3": volumes[p]}} for p in ("e/0", "e/1")}, PriorParams())
    assert np.isnan(two["prior_m3"]).all()  # too few states to tell


def candidates_of(*volumes):
    """A mesh artifact with one candidate per volume: cubes of those volumes, carved first."""
    cubes = [trimesh.creation.box([v ** (1 / 3)] * 3) for v in volumes]
    methods = ["carved", "poisson", "alpha"][: len(volumes)]
    return {"vertices": cubes[0].vertices.astype(np.float32), "faces": cubes[0].faces.astype(np.int32),
            "candidate_vertices": np.concatenate([c.vertices for c in cubes]).astype(np.float32),
            "candidate_faces": np.concatenate([c.faces for c in cubes]).astype(np.int32),
            "candidate_vertex_counts": np.array([len(c.vertices) for c in cubes]),
            "candidate_face_counts": np.array([len(c.faces) for c in cubes]),
            "candidate_methods": np.array(methods),
            "attrs": {"method": "carved", "volume_m3": volumes[0], "carved_m3": 1e-6, "points_in": 10,
                      "candidates": [{"method": m, "volume_m3": v, "cloud_to_mesh_p95_mm": i + 1.0,
                                      **({"carved_m3": 1e-6} if m == "carved" else {})}
                                     for i, (m, v) in enumerate(zip(methods, volumes))]}}


PRIOR = {"states": np.array(["e/0", "e/1"]), "prior_m3": np.array([100e-6, np.nan])}


def test_choose_prefers_the_first_candidate_that_agrees_with_the_episode():
    from stages.mesh import ChooseParams, choose

    params, state0 = ChooseParams(), {"episode": "e", "state": "0"}
    first = choose(candidates_of(101e-6, 100e-6), PRIOR, params, state0)
    assert first["attrs"]["chosen"] == 0 and first["attrs"]["agrees"] is True
    # The carved one is 8 % off the other states, Poisson agrees: Poisson, with its own metrics.
    second = choose(candidates_of(92e-6, 99e-6), PRIOR, params, state0)
    a = second["attrs"]
    assert a["chosen"] == 1 and a["method"] == "poisson" and a["agrees"] is True
    assert a["volume_m3"] == pytest.approx(99e-6, rel=1e-5) and a["prior_deviation"] == pytest.approx(-0.01, abs=1e-5)
    assert a["cloud_to_mesh_p95_mm"] == 2.0 and "carved_m3" not in a and a["points_in"] == 10
    assert len(second["vertices"]) == 8 and second["faces"].dtype == np.int32
    # None agrees: the nearest, and it says so (qa flags it).
    neither = choose(candidates_of(92e-6, 120e-6), PRIOR, params, state0)["attrs"]
    assert neither["chosen"] == 0 and neither["agrees"] is False
    # No prior (too few states): the first.
    alone = choose(candidates_of(92e-6, 99e-6), PRIOR, params, {"episode": "e", "state": "1"})["attrs"]
    assert alone["chosen"] == 0 and alone["prior_m3"] is None and alone["agrees"] is None


def test_choose_names_a_state_the_prior_lacks():
    from stages.mesh import ChooseParams, choose

    with pytest.raises(StageError, match=r"volume_prior of episode e has no state 7 \(has e/0, e/1\)"):
        choose(candidates_of(1e-4), PRIOR, ChooseParams(), {"episode": "e", "state": "7"})
