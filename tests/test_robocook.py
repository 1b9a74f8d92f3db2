"""The shell and volumetric chain on a real capture: RoboCook's merged 4-camera cloud
of a beige dough on a grey table (alphabet_B_000, state 000), against RoboCook's own
volumetric result for it (Poisson meshing + inside sampling, like ours); first stage by
stage, then built and published by the shipped `pipelines/pointcloud.yaml`.

Chamfer convention here: for each point the distance to the nearest point of the other
cloud, non-squared, averaged over each cloud, and the two means averaged; in mm."""

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import yaml
import zarr
from scipy.spatial import cKDTree

from doughbuild.publish import latest

from stages.crop import CropParams, crop
from stages.floor import FloorParams, floor
from stages.fps import FpsParams, fps_shell, fps_volume
from stages.hsv_mask import HsvParams, hsv_mask
from stages.inside_sample import InsideParams, inside_sample
from stages.mesh import MeshParams, mesh
from stages.outliers import OutlierParams, outliers
from stages.pointcloud import PointcloudParams, pointcloud
from stages.refine import RefineParams, refine

REPO = Path(__file__).resolve().parents[1]
CAPTURE = REPO / ".." / "shared" / "real" / "dough" / "robocook" / "alphabet_B_000"
PIPELINE = REPO / "pipelines" / "pointcloud.yaml"
PARTITION = {"session": "robocook", "episode": "alphabet_B_000", "state": "000"}
# RoboCook's platform: their cloud is cropped to x 0.35–0.50, y -0.15–0; the table top is
# at about 3 mm. The dough is beige to pink (hue 172–40, wrapping through red); the table
# is violet-grey (hue 150–170). S ≥ 20 drops greys whose hue is noise, V ≥ 60 deep shadow.
CROP = CropParams(platform={"center": (0.425, -0.075), "size": (0.15, 0.15)}, z_min=0.0, z_max=0.1)
BEIGE = HsvParams(low=(172, 20, 60), high=(40, 255, 255))


def chamfer_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float((cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()) / 2 * 1000)


def their_dense() -> np.ndarray:
    return h5py.File(CAPTURE / "000_dense.h5")["positions"][:]


def run_chain():
    cloud = pointcloud([str(CAPTURE / "000_raw.ply")], PARTITION, PointcloudParams())
    surface = outliers(hsv_mask(crop(cloud, CROP), BEIGE), OutlierParams())
    shell = fps_shell(surface, FpsParams())
    floored = floor(shell, FloorParams(platform={"top_z": 0.003}))
    surface_mesh = mesh(floored, MeshParams(), seed=11)
    dense = refine(inside_sample(surface_mesh, InsideParams(), seed=12), floored, RefineParams())
    return cloud, surface, shell, surface_mesh, dense, fps_volume(dense, FpsParams())


def test_robocook_capture_matches_their_dense_cloud():
    cloud, surface, shell, surface_mesh, dense, volume = run_chain()
    theirs = their_dense()
    ours = dense["points"].astype(np.float64)
    # The colour mask drops the table: what is left sits on or above the table top.
    assert len(cloud["points"]) == 4096 and 1500 < len(surface["points"]) < 2500
    assert shell["points"].shape == volume["points"].shape == (1024, 3)
    assert surface_mesh["attrs"]["method"] == "poisson" and surface_mesh["attrs"]["watertight"]
    # The sampling floor: the same Chamfer between two disjoint random parts of our own
    # dense cloud, one as large as theirs; no method could score below it.
    rng = np.random.default_rng(0)
    order = rng.permutation(len(ours))
    floor_mm = chamfer_mm(ours[order[: len(theirs)]], ours[order[len(theirs) :]])
    ours_to_theirs = chamfer_mm(ours, theirs)
    print(
        f"\nRoboCook alphabet_B_000/000: Chamfer(our dense {len(ours)} pts, their dense {len(theirs)} pts) "
        f"= {ours_to_theirs:.2f} mm (mean NN distance each way, averaged, non-squared); "
        f"sampling floor {floor_mm:.2f} mm; "
        f"our volume {surface_mesh['attrs']['volume_m3'] * 1e6:.1f} cm³; "
        f"1024-pt volumetric vs theirs {chamfer_mm(volume['points'].astype(np.float64), theirs):.2f} mm"
    )
    assert ours_to_theirs < 1.5
    assert ours_to_theirs < floor_mm + 0.6
    # Both clouds fill the same box to within a few millimetres.
    assert np.allclose(np.percentile(ours, [2, 98], axis=0), np.percentile(theirs, [2, 98], axis=0), atol=0.004)


def test_chain_is_deterministic():
    first, second = run_chain(), run_chain()
    for a, b in zip(first, second):
        assert all(a[k].tobytes() == b[k].tobytes() for k in a if k != "attrs")
        assert a["attrs"] == b["attrs"]


# --- the shipped pipeline file -------------------------------------------------------------

def shipped_copy(folder: Path) -> Path:
    """pipelines/pointcloud.yaml as shipped, moved into `folder` so its store lands there and
    not in the repository: only its source globs change, rebased to reach the same files."""
    spec = yaml.safe_load(PIPELINE.read_text())
    for source in spec["sources"].values():
        source["glob"] = os.path.relpath(os.path.normpath(PIPELINE.parent / source["glob"]), folder)
    path = folder / "pointcloud.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    moved = yaml.safe_load(path.read_text())
    assert moved["stages"] == yaml.safe_load(PIPELINE.read_text())["stages"]  # the shipped stages and params
    return path


def cli(pipeline: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args, "-p", str(pipeline)],
                          capture_output=True, text=True, timeout=300)


def test_pointcloud_pipeline_builds_and_publishes_the_capture(tmp_path):
    pipeline = shipped_copy(tmp_path)
    built = cli(pipeline, "build", "-j", "1", "--json")
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-2000:]
    result = json.loads(built.stdout)
    assert result["failed"] == result["skipped"] == 0 and result["built"] == 14  # 12 state, 2 episode, 1 dataset units
    status = json.loads(cli(pipeline, "status", "--json").stdout)
    assert all(counts == {"fresh": 1} for counts in status["stages"].values()), status["stages"]
    # fps_mesh took all 1,971 dough points (too_few: all) and says so; nothing else is flagged.
    assert [(f["stage"], f["kind"], f["target"]) for f in status["flags"]] == [("fps_mesh", "fps", "alphabet_B_000/000")]
    published = cli(pipeline, "publish", "--json")
    assert published.returncode == 0, published.stderr[-2000:]

    g = zarr.open_group(str(latest(tmp_path / "artifacts" / "published" / "dough")), mode="r")
    assert g["data/shell"].shape == g["data/volumetric"].shape == (1, 1024, 3)
    assert list(g["meta/episode_name"][:]) == ["alphabet_B_000"] and list(g["meta/state_index"][:]) == [0]
    assert not g["data/has_action"][:].any() and np.isnan(g["data/action"][:]).all()  # captures hold no actions
    assert g.attrs["platform_centre"] == [0.425, -0.075, 0.002] and g.attrs["qa_flags"] == []
    offsets = g["dense/offsets"][:]
    ours = g["dense/points"][offsets[0]:offsets[1]].astype(np.float64)
    theirs = their_dense()
    # As close to RoboCook's own dense cloud as the stage-by-stage chain above (0.91 mm there; this
    # build meshes all 1,971 dough points, not the 1024-point shell).
    chain_mm = chamfer_mm(run_chain()[4]["points"].astype(np.float64), theirs)
    built_mm = chamfer_mm(ours, theirs)
    print(f"\npipelines/pointcloud.yaml: Chamfer(published dense {len(ours)} pts, theirs) = {built_mm:.2f} mm; "
          f"stage-by-stage chain {chain_mm:.2f} mm")
    assert built_mm < 1.5 and abs(built_mm - chain_mm) < 0.15
    assert np.allclose(np.percentile(ours, [2, 98], axis=0), np.percentile(theirs, [2, 98], axis=0), atol=0.004)


def test_pointcloud_pipeline_fail_policy_fails_under_the_stage_name(tmp_path):
    pipeline = shipped_copy(tmp_path)
    built = cli(pipeline, "build", "-j", "1", "-q", "--set", "fps_mesh.too_few=fail")
    assert built.returncode == 1, built.stdout[-2000:] + built.stderr[-2000:]
    failed = [line.strip().split("  (doughbuild log")[0] for line in built.stdout.splitlines()
              if line.strip().startswith("FAILED")]
    assert "FAILED fps_mesh alphabet_B_000/000: 1971 points, need ≥ 4096 (n_points; too_few: all would keep them all)" \
        in failed, built.stdout
    assert not any("fps_shell" in line for line in failed)  # the message names no function
