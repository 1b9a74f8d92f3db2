import numpy as np
import pytest
import trimesh

from doughbuild.stage import StageError
from stages.inside_sample import InsideParams, inside_sample


def as_artifact(shape: trimesh.Trimesh) -> dict:
    return {"vertices": shape.vertices.astype(np.float32), "faces": shape.faces.astype(np.int32), "attrs": {}}


def test_cube_turned_45_degrees_fills_half_its_box():
    cube = trimesh.creation.box((0.04, 0.04, 0.04))
    cube.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 4, [0, 0, 1]))
    out = inside_sample(as_artifact(cube), InsideParams(), seed=1)
    # Turned about z its bounding box is twice its volume.
    assert out["attrs"]["inside_fraction"] == pytest.approx(0.5, abs=0.01)
    assert out["attrs"]["volume_m3"] == pytest.approx(cube.volume, rel=0.02)
    assert out["points"].dtype == np.float32 and out["points"].shape[1] == 3
    assert out["attrs"]["points_in"] == 100_000 and out["attrs"]["points_out"] == len(out["points"])


def test_torus_matches_the_analytic_volume_ratio():
    major, minor = 0.03, 0.01
    torus = trimesh.creation.torus(major_radius=major, minor_radius=minor, major_sections=96, minor_sections=48)
    out = inside_sample(as_artifact(torus), InsideParams(), seed=2)
    analytic = (2 * np.pi**2 * major * minor**2) / ((2 * (major + minor)) ** 2 * 2 * minor)
    assert out["attrs"]["inside_fraction"] == pytest.approx(analytic, abs=0.01)
    # The hole stays empty: no sample within the inner radius.
    radial = np.linalg.norm(out["points"][:, :2], axis=1)
    assert radial.min() > major - minor - 0.0005


def test_open_mesh_still_classifies():
    # Winding numbers tolerate a missing face patch that would break ray parity.
    sphere = trimesh.creation.icosphere(4, radius=0.03)
    keep = np.ones(len(sphere.faces), bool)
    keep[np.argsort(sphere.triangles_center[:, 2])[-len(keep) // 50 :]] = False  # drop the top 2 %
    holed = trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)
    out = inside_sample(as_artifact(holed), InsideParams(), seed=3)
    assert out["attrs"]["volume_m3"] == pytest.approx(sphere.volume, rel=0.03)


def test_seeded_and_deterministic():
    cube = as_artifact(trimesh.creation.box((0.04, 0.03, 0.02)))
    a, b = inside_sample(cube, InsideParams(), seed=5), inside_sample(cube, InsideParams(), seed=5)
    assert a["points"].tobytes() == b["points"].tobytes()
    assert a["points"].tobytes() != inside_sample(cube, InsideParams(), seed=6)["points"].tobytes()


def test_too_few_inside():
    with pytest.raises(StageError, match=r"\d+ of 100 points kept, need ≥ 200"):
        inside_sample(as_artifact(trimesh.creation.box((0.04, 0.03, 0.02))), InsideParams(n_samples=100), seed=0)
