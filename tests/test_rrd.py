"""`doughbuild inspect EPISODE --rerun FILE.rrd`: the episode as a Rerun recording, read back
with the package's own tools (no viewer, no network: its usage analytics are turned off)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from doughbuild.config import load
from doughbuild.rrd import finger_geometry, vertex_normals
from doughbuild.store import Store

EPISODE = "s00_e000"


def rerun_cli() -> str:
    exe = Path(sys.executable).with_name("rerun")
    found = str(exe) if exe.exists() else shutil.which("rerun")
    if not found:
        pytest.fail("the Rerun test needs the rerun-sdk package (pyproject's review extra; setup.sh installs it)")
    return found


@pytest.fixture(scope="module")
def rerun_env(tmp_path_factory):
    """An environment whose Rerun config says analytics are off (and no home of the user's)."""
    home = tmp_path_factory.mktemp("rerun-home")
    env = dict(os.environ, HOME=str(home), XDG_CONFIG_HOME=str(home / "config"), XDG_DATA_HOME=str(home / "data"))
    env.pop("FORCE_RERUN_ANALYTICS", None)
    out = subprocess.run([rerun_cli(), "analytics", "disable"], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return env


@pytest.fixture(scope="module")
def recording(demo_dir, rerun_env, tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / f"{EPISODE}.rrd"
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "inspect", EPISODE, "--rerun", str(path), "--json",
                          "-p", str(demo_dir / "pipeline.yaml")], capture_output=True, text=True, env=rerun_env,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    assert "━" not in out.stderr  # --json: no progress bar
    return path, json.loads(out.stdout)["rerun"]


def chunks(path: Path):
    """(entity path, record batch) of every chunk in the recording."""
    from rerun.chunk import RrdReader

    return [(c.entity_path, c.to_record_batch()) for c in RrdReader(str(path)).stream()]


def test_recording_loads_and_lists_every_stage(demo_dir, recording, rerun_env):
    path, info = recording
    verify = subprocess.run([rerun_cli(), "rrd", "verify", str(path)], capture_output=True, text=True,
                            env=rerun_env, timeout=120)
    assert verify.returncode == 0, verify.stderr + verify.stdout
    printed = subprocess.run([rerun_cli(), "rrd", "print", str(path)], capture_output=True, text=True,
                             env=rerun_env, timeout=120)
    assert printed.returncode == 0, printed.stderr
    entities = {line.split(" - ")[1].strip() for line in printed.stdout.splitlines()
                if line.startswith("Chunk(") and " - " in line}
    pipeline = load(demo_dir / "pipeline.yaml")
    views = {s: pipeline.spec.stages[s].view for s in pipeline.order if pipeline.spec.stages[s].view}
    strip = [s for s, v in views.items() if v.kind in ("cloud", "cameras", "mesh")]
    assert len(strip) >= 10
    for stage in strip:
        assert f"/states/{stage}" in entities, (stage, sorted(entities))
    cams_stage = next(s for s, v in views.items() if v.kind == "cameras")
    calib = views[cams_stage].without[0]
    assert f"/states/{cams_stage}_without_{calib}" in entities
    width = next(s for s, v in views.items() if v.kind == "width")
    assert f"/{width}/width_mm" in entities
    assert {"/gripper", "/gripper/open", "/gripper/closed"} <= entities
    store = Store(demo_dir / "artifacts" / "store.zarr")
    ingest = store.read_current("ingest", f"{EPISODE}/0")
    cams = {k.split("/")[1] for k in ingest if k.endswith("/pose")}
    assert len(cams) == 6
    for cam in cams:
        assert {f"/cameras/before_{calib}/{cam}", f"/cameras/after_{calib}/{cam}"} <= entities
    assert info["notes"] == []


def test_point_counts_poses_and_fingers_match_the_store(demo_dir, recording):
    path, info = recording
    store = Store(demo_dir / "artifacts" / "store.zarr")
    pipeline = load(demo_dir / "pipeline.yaml")
    specs = pipeline.spec.stages
    by_entity: dict[str, list] = {}
    for entity, rb in chunks(path):
        by_entity.setdefault(entity, []).append(rb)

    def rows(entity, column):
        out = {}
        for rb in by_entity[entity]:
            if column in rb.schema.names:
                for seq, v in zip(rb.column("state").to_pylist(), rb.column(column).to_pylist()):
                    out[seq] = v
        return out

    states = info["states"]
    assert states == ["0", "1", "2", "3"]
    checked = 0
    for stage in (s for s in pipeline.order if specs[s].view and specs[s].view.kind in ("cloud", "cameras")):
        got = rows(f"/states/{stage}", "Points3D:positions")
        for st in states:
            art = store.read_current(stage, f"{EPISODE}/{st}")
            assert len(got[int(st)]) == len(art["points"]), (stage, st)
            checked += 1
        if stage == "fps_volume":
            assert all(len(got[int(st)]) == 1024 for st in states)
    assert checked >= 9 * len(states)
    mesh = next(s for s in pipeline.order if specs[s].view and specs[s].view.kind == "mesh")
    verts = rows(f"/states/{mesh}", "Mesh3D:vertex_positions")
    faces = rows(f"/states/{mesh}", "Mesh3D:triangle_indices")
    for st in states:
        art = store.read_current(mesh, f"{EPISODE}/{st}")
        assert len(verts[int(st)]) == len(art["vertices"]) and len(faces[int(st)]) == len(art["faces"])
    # the width trace, all of it, in mm
    width = next(s for s in pipeline.order if specs[s].view and specs[s].view.kind == "width")
    kf = store.read_current(width, EPISODE)
    series = [v for rb in by_entity[f"/{width}/width_mm"] if "Scalars:scalars" in rb.schema.names
              for v in rb.column("Scalars:scalars").to_pylist()]
    assert len(series) == len(kf["width"])
    assert np.allclose(np.ravel(series), kf["width"] * 1000, atol=1e-3)
    # camera poses: after = before @ the calibration's correction of that camera
    cal = store.read_current("calibrate", "s00")
    cam = cal["attrs"]["cameras"][0]
    before = rows(f"/cameras/before_calibrate/{cam}", "Transform3D:translation")
    after = rows(f"/cameras/after_calibrate/{cam}", "Transform3D:translation")
    pose = store.read_current("ingest", f"{EPISODE}/1")[f"cams/{cam}/pose"]
    assert np.allclose(before[1][0], pose[:3, 3], atol=1e-5)
    assert np.allclose(after[1][0], (pose @ cal["corrections_cam"][0])[:3, 3], atol=1e-5)
    # the fingers of grasp 0 at state 0, closed at the action's minimum width
    closed = rows("/gripper/closed", "Cylinders3D:centers")
    gap = abs(closed[0][0][1] - closed[0][1][1])
    r = specs["publish"].params["gripper"]["finger_radius"]
    assert gap == pytest.approx(float(kf["actions"][0][10]) + 2 * r, abs=1e-5)


def test_finger_geometry_and_normals():
    action = np.array([0.5, 0.0, 0.05, 1, 0, 0, 0, 1, 0, 0.06, 0.02])
    g = finger_geometry(action, {"finger_radius": 0.009, "finger_z_range": [-0.045, 0.010]})
    assert np.allclose(g["rotation"], np.eye(3)) and np.allclose(g["translation"], [0.5, 0, 0.05])
    assert np.allclose(g["open"][:, 1], [0.039, -0.039]) and np.allclose(g["closed"][:, 1], [0.019, -0.019])
    assert g["length"] == pytest.approx(0.055) and np.allclose(g["closed"][:, 2], -0.0175)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    assert np.allclose(vertex_normals(v, np.array([[0, 1, 2]])), [[0, 0, 1]] * 3)


def test_spawn_without_a_display_is_a_clear_error(demo_dir):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "inspect", EPISODE, "--rerun-spawn",
                          "-p", str(demo_dir / "pipeline.yaml")], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 2 and "needs a display" in out.stderr and "--rerun FILE.rrd" in out.stderr
