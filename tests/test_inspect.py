"""`doughbuild inspect`: the figure 4.1 strip with points in/out, calibration panels zoomed so
a few millimetres show, the mesh as a shaded surface, the skew limit, clear errors, progress."""

import json
import subprocess
import sys

import numpy as np
import pytest

from doughbuild.config import load
from doughbuild.inspect import _zoom_box, render_cloud, render_skew, skew_limit
from doughbuild.store import Store

EPISODE = "s00_e000"


def cli(demo_dir, *args, **kw):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args, "-p", str(demo_dir / "pipeline.yaml")],
                          capture_output=True, text=True, timeout=600, **kw)


def image(path):
    import matplotlib.image as mpimg

    return mpimg.imread(path)[..., :3]


def reddish(img) -> int:
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(((r - g > 0.15) & (r - b > 0.15)).sum())


@pytest.fixture(scope="module")
def strip(demo_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("inspect")
    r = cli(demo_dir, "inspect", f"{EPISODE}/1", "--out", str(out), "--json")  # EPISODE/STATE, as `why` takes it
    assert r.returncode == 0, r.stderr
    assert "━" not in r.stderr  # --json: no progress bar
    return {p.split("/")[-1]: p for p in json.loads(r.stdout)}


def test_strip_has_a_panel_per_view_in_pipeline_order(demo_dir, strip):
    pipeline = load(demo_dir / "pipeline.yaml")
    views = {s: pipeline.spec.stages[s].view for s in pipeline.order if pipeline.spec.stages[s].view}
    panels = [s for s, v in views.items() if v.kind in ("cloud", "cameras", "mesh")]
    names = sorted(n for n in strip if n.startswith(f"{EPISODE}_1_"))
    cams = next(s for s in panels if views[s].kind == "cameras")
    expected = [f"{cams}_without_{'_'.join(views[cams].without)}"] + panels
    assert [n.split("_", 4)[-1][:-4] for n in names] == expected
    assert f"{EPISODE}_width.png" in strip and f"{EPISODE}_skew.png" in strip


def test_removed_points_in_a_second_colour(strip):
    crop = next(p for n, p in strip.items() if n.endswith("_crop.png"))
    mesh = next(p for n, p in strip.items() if n.endswith("_mesh.png"))
    assert reddish(image(crop)) > 2000  # the input points crop removed, in red
    assert reddish(image(mesh)) < 50


def test_mesh_is_a_shaded_surface(strip):
    img = image(next(p for n, p in strip.items() if n.endswith("_mesh.png")))
    green = (img[..., 1] > img[..., 0] + 0.05) & (img[..., 1] > img[..., 2] + 0.05)
    assert green.mean() > 0.15  # filled faces, not a sprinkle of vertices
    shades = np.unique(np.round(img[green][:, 1] * 255))
    assert len(shades) > 40  # lit: the shade follows the face's normal


def test_calibration_panels_zoom_so_millimetres_show(tmp_path):
    """Two cameras seeing the platform top 8 mm apart, inside a 2 m scene: zoomed onto the
    platform (the next cloud stage's region), the two layers are rows of pixels apart."""
    rng = np.random.default_rng(0)
    plat = np.c_[rng.uniform(0.425, 0.575, (4000, 2)) - [0, 0.5], np.zeros(4000)]
    table = np.c_[rng.uniform(-0.5, 1.5, (20000, 1)), rng.uniform(-1, 1, (20000, 1)), np.full(20000, -0.05)]
    cam0, cam1 = plat + [0, 0, 0.003], plat + [0, 0, 0.011]
    art = {"points": np.r_[cam0, cam1, table].astype(np.float32),
           "camera": np.r_[np.zeros(4000), np.ones(4000), np.arange(20000) % 2].astype(np.int16)}
    box = _zoom_box({"points": np.r_[cam0, cam1].astype(np.float32)})

    def gap(path):
        side = image(path)[:, image(path).shape[1] // 2:]
        rows = []
        for color in ((0.89, 0.10, 0.11), (0.22, 0.49, 0.72)):
            near = np.abs(side - color).sum(axis=2) < 0.15
            rows.append(np.median(np.nonzero(near)[0]))
        return abs(rows[0] - rows[1])

    zoomed = gap(render_cloud(art, "zoomed", tmp_path / "z.png", by_camera=True, box=box))
    whole = gap(render_cloud(art, "whole", tmp_path / "w.png", by_camera=True))
    assert zoomed >= 10 > whole  # 8 mm: >= 10 px apart zoomed; a pixel or two in the whole scene


def test_skew_limit_line(demo_dir, tmp_path):
    store = Store(demo_dir / "artifacts" / "store.zarr")
    assert skew_limit(store, "ingest", store.refs[("ingest", f"{EPISODE}/0")]) == pytest.approx(0.17)
    skews = {"0": {"camB": 0.01}, "1": {"camB": -0.02}}
    img = image(render_skew(skews, "t", tmp_path / "s.png", limit=0.05))
    red = np.abs(img - np.array([214, 39, 40]) / 255).sum(axis=2) < 0.12
    lines = np.nonzero(red.sum(axis=1) > 0.3 * img.shape[1])[0]  # dashed: many red pixels along a row
    assert len(lines) >= 2 and lines.max() - lines.min() > 50  # +limit and -limit


def test_errors_and_progress(demo_dir, tmp_path):
    r = cli(demo_dir, "inspect", EPISODE, "--state", "9")
    assert r.returncode == 2 and "no state '9' in s00_e000" in r.stderr and "0, 1, 2, 3" in r.stderr
    r = cli(demo_dir, "inspect", f"{EPISODE}/1", "--state", "2")
    assert r.returncode == 2 and "--state" in r.stderr
    r = cli(demo_dir, "inspect", f"{EPISODE}/9")
    assert r.returncode == 2 and "no state '9'" in r.stderr
    r = cli(demo_dir, "inspect", "s00_e00")
    assert r.returncode == 2 and "no episode 's00_e00'" in r.stderr and "did you mean" in r.stderr
    r = cli(demo_dir, "inspect", EPISODE, "--stage", "fps_mesh")
    assert r.returncode == 2 and "declares no view" in r.stderr
    r = cli(demo_dir, "inspect", EPISODE, "--stage", "fps_volume", "--out", str(tmp_path / "a"))
    assert r.returncode == 0 and "inspect" in r.stderr and "4/4" in r.stderr  # one bar step per state
    assert "wrote 4 images" in r.stdout
    r = cli(demo_dir, "inspect", EPISODE, "--stage", "fps_volume", "-q", "--out", str(tmp_path / "b"))
    assert r.returncode == 0 and r.stderr == ""
