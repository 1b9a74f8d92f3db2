"""End to end on the simulated rig: simulate -> build every stage -> publish -> readers,
inspect, qa, reviews, and the training package on the published data."""

import json
import subprocess
import sys

import numpy as np
import pytest
import zarr

from doughbuild.publish import latest, versions
from doughbuild.store import Store


def cli(demo_dir, *args, check=False):
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", *args, "-p", str(demo_dir / "pipeline.yaml")],
                         capture_output=True, text=True, timeout=900)
    if check:
        assert out.returncode == 0, out.stderr[-3000:]
    return out


def published(demo_dir):
    return latest(demo_dir / "artifacts" / "published" / "dough")


def test_published_dataset_opens_in_zarr_xarray_and_dask(demo_dir):
    path = published(demo_dir)
    g = zarr.open_group(str(path), mode="r")
    S = g["data/shell"].shape[0]
    assert S >= 6  # 2 episodes x 4 states, minus any state a stage rejected
    for k in g["data"].array_keys():
        assert g["data"][k].shape[0] == S, k
    assert g["data/shell"].shape[1:] == (1024, 3) and g["data/volumetric"].shape[1:] == (1024, 3)
    ends = g["meta/episode_ends"][:]
    assert ends[-1] == S and list(g["meta/episode_name"][:]) == ["s00_e000", "s00_e001"]
    assert sorted(set(g["meta/split"][:])) == ["test", "train"]
    for name in g["meta/episode_name"][:]:
        assert (demo_dir / "ground_truth" / f"{name}.npz").exists()
    has = g["data/has_action"][:]
    act = g["data/action"][:]
    assert np.isfinite(act[has]).all() and np.isnan(act[~has]).all()
    assert not has[ends - 1].any()  # no action leaves an episode's last state
    # the shell lies on the platform, in metres in the base frame
    pts = g["data/shell"][:]
    assert 0.40 < pts[..., 0].mean() < 0.60 and abs(pts[..., 1].mean()) < 0.06 and pts[..., 2].min() > -0.005
    assert g.attrs["lineage"]["stage_keys"]["s00_e000"]["keyframes"]
    import dask.array as da
    import xarray as xr

    assert xr.open_zarr(str(path), group="data", consolidated=False)["volumetric"].dims == ("state", "point", "xyz")
    assert da.from_zarr(str(path), component="dense/points").shape[0] == g["dense/offsets"][-1]


def test_detected_actions_match_ground_truth(demo_dir):
    g = zarr.open_group(str(published(demo_dir)), mode="r")
    act = g["data/action"][:]
    ends = g["meta/episode_ends"][:]
    start = 0
    for name, end in zip(g["meta/episode_name"][:], ends):
        truth = np.load(demo_dir / "ground_truth" / f"{name}.npz")["actions"]
        rows = act[start:end][g["data/has_action"][start:end]]
        idx = g["meta/state_index"][start:end][g["data/has_action"][start:end]]
        np.testing.assert_allclose(rows[:, :3], truth[idx, :3], atol=0.002)
        np.testing.assert_allclose(rows[:, 9:], truth[idx, 9:], atol=0.001)
        start = end


def test_rebuild_is_a_noop_and_republish_creates_no_version(demo_dir):
    out = cli(demo_dir, "build", "--json", "-q")
    j = json.loads(out.stdout)
    assert j["built"] == 0 or j["failed"] == j["built"]  # only retried failures may run again
    before = versions(demo_dir / "artifacts" / "published" / "dough")
    out = cli(demo_dir, "publish", "--json", "-q")
    assert json.loads(out.stdout)["created"] is False
    assert versions(demo_dir / "artifacts" / "published" / "dough") == before
    assert cli(demo_dir, "verify").returncode == 0


def test_inspect_writes_nonblank_pngs(demo_dir, tmp_path):
    out = cli(demo_dir, "inspect", "s00_e000", "--state", "1", "--out", str(tmp_path), "--json", check=True)
    files = json.loads(out.stdout)
    names = {p.split("/")[-1] for p in files}
    assert {"s00_e000_width.png", "s00_e000_skew.png", "s00_e000_1_a_merge_without_calibrate.png",
            "s00_e000_1_c_crop.png", "s00_e000_1_f_fps_shell.png"} <= names
    import matplotlib.image as mpimg

    for f in files:
        img = mpimg.imread(f)
        assert img.shape[0] > 100 and img[..., :3].std() > 0.02, f  # not blank


def test_status_and_why_on_the_demo(demo_dir):
    st = json.loads(cli(demo_dir, "status", "--json", check=True).stdout)
    assert st["stages"]["keyframes"] == {"fresh": 2}
    assert all(f["stage"] == "qa" for f in st["flags"])
    why = json.loads(cli(demo_dir, "why", "s00_e001", "mesh", "--json", check=True).stdout)
    assert len(why) == 4 and all(r["stage"] == "mesh" for r in why)


def test_bag_command_on_a_simulated_bag(demo_dir):
    bag = demo_dir / "recordings" / "s00" / "s00_e000" / "pc1.bag"
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "bag", str(bag), "--json"], capture_output=True,
                         text=True, check=True)
    topics = {t["topic"]: t for t in json.loads(out.stdout)["topics"]}
    assert topics["/joint_states"]["messages"] > 1000 and "/cam1/color/image_raw" in topics


def test_bag_command_on_damaged_and_missing_files(demo_dir, tmp_path):
    cut = tmp_path / "cut.bag"
    data = (demo_dir / "recordings" / "s00" / "s00_e000" / "pc1.bag").read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    for path, code in ((cut, 5), (tmp_path / "nothing.bag", 2)):  # damaged input is not a usage error
        out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "bag", str(path)], capture_output=True, text=True)
        assert out.returncode == code and str(path.name) in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_demo_and_simulate_never_overwrite_unasked(demo_dir, tmp_path):
    def doughbuild(*args):
        return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args], capture_output=True, text=True,
                              timeout=300)

    out = doughbuild("simulate", str(demo_dir), "--episodes", "1")
    assert out.returncode == 2 and "already holds recordings" in out.stderr and "--force" in out.stderr
    edited = tmp_path / "mine"
    edited.mkdir()
    (edited / "pipeline.yaml").write_text("# my own pipeline\n")
    out = doughbuild("demo", str(edited))
    assert out.returncode == 2 and "differs from the demo's pipeline" in out.stderr
    assert (edited / "pipeline.yaml").read_text() == "# my own pipeline\n" and not (edited / "recordings").exists()
    small = tmp_path / "small"
    assert doughbuild("simulate", str(small), "--episodes", "1", "--resolution", "64x48", "--fps", "2").returncode == 0
    first = sorted(p.name for p in (small / "recordings").rglob("*.bag"))
    out = doughbuild("simulate", str(small), "--episodes", "1", "--resolution", "64x48", "--fps", "2", "--force")
    assert out.returncode == 0 and sorted(p.name for p in (small / "recordings").rglob("*.bag")) == first
    assert "simulate" in out.stderr and "2/2" in out.stderr   # the progress bar: block take + one episode
    assert "simulated 1 episodes in" in out.stderr


def test_a_code_edit_rebuilds_only_that_stage_and_publishes_nothing_new(demo_dir):
    """A new code version of crop and of the seeded mesh (what a comment edit does to their
    code digest): only their units run; their outputs are bit-identical (mesh's seed comes
    from its data, not its code), so every other unit is cut off and `latest` stays."""
    p = demo_dir / "pipeline.yaml"
    original = p.read_text()
    edited = original.replace("    function: stages.crop:crop\n", "    function: stages.crop:crop\n    version: edited\n")
    edited = edited.replace("    function: stages.mesh:mesh\n", "    function: stages.mesh:mesh\n    version: edited\n")
    assert edited.count("version: edited") == 2
    latest = (demo_dir / "artifacts" / "published" / "dough" / "latest").read_text()
    try:
        p.write_text(edited)
        out = json.loads(cli(demo_dir, "publish", "--json", "-q", check=True).stdout)
        assert out["outcome"] == "unchanged" and out["build"]["failed"] == 0
        states = sum(1 for (s, _) in Store(demo_dir / "artifacts" / "store.zarr").refs if s == "mesh")
        assert out["build"]["built"] == 2 * states, out["build"]  # crop and mesh of every state, nothing else
        assert (demo_dir / "artifacts" / "published" / "dough" / "latest").read_text() == latest
    finally:
        p.write_text(original)
    again = json.loads(cli(demo_dir, "build", "--json", "-q", check=True).stdout)
    assert again["built"] == 0  # back to the old code digests: the run cache holds every unit


def test_review_set_reject_and_injected_defect(demo_dir):
    """A per-state review --set rebuilds only that state's downstream (and, through the
    episode's volume prior, at most the other states' mesh choice and below); an injected volume
    defect (a crop that cuts the dough in half) is flagged by qa; a rejection drops the state."""
    reviews = demo_dir / "reviews.yaml"
    assert not reviews.exists()
    def planned():
        plan = json.loads(cli(demo_dir, "build", "--dry-run", "--json").stdout)
        return {(t["stage"], t["partition"]) for t in plan["tasks"]}

    try:
        before = planned()  # states that already failed are retried anyway; they are not this change
        cli(demo_dir, "review", "s00_e001/2", "--set", "crop.platform.size=[0.15,0.03]", "--reason", "inject defect",
            check=True)
        stale = planned() - before
        downstream = ["crop", "hsv_mask", "outliers", "fps_shell", "floor", "mesh", "inside_sample", "refine",
                      "fps_volume"]
        assert {(s, "s00_e001/2") for s in downstream} <= stale
        # The episode's volume prior reads every state's mesh: the other states' choice of mesh
        # (and what reads it) may change, nothing of theirs before it; no other episode.
        others = {(s, p) for s, p in stale if p.startswith("s00_e001/") and p != "s00_e001/2"}
        assert {s for s, _ in others} <= {"mesh_choice", "inside_sample", "refine", "fps_volume"}
        assert {p for _, p in stale} - {p for _, p in others} <= {"s00_e001/2", "s00_e001", "all"}
        assert {s for s, p in stale if p == "s00_e001"} <= {"qa", "volume_prior"}
        cli(demo_dir, "build", "-q", "-j", "2")
        st = json.loads(cli(demo_dir, "status", "--json").stdout)
        hits = [f for f in st["flags"] if f["target"] == "s00_e001/2"]
        assert any(f["kind"] in ("volume", "failed", "retention") for f in hits), st["flags"]
        cli(demo_dir, "review", "s00_e001/2", "reject", "--reason", "dough cut in half", check=True)
        out = json.loads(cli(demo_dir, "publish", "--json", "-q").stdout)
        assert out["created"] is True
        g = zarr.open_group(out["path"], mode="r")
        rows = zip(np.repeat(g["meta/episode_name"][:], np.diff(np.r_[0, g["meta/episode_ends"][:]])),
                   g["meta/state_index"][:])
        assert ("s00_e001", 2) not in set(rows)
        assert "rejected: dough cut in half" in g.attrs["excluded"]["why"]["s00_e001/2"]
    finally:
        reviews.unlink(missing_ok=True)
        cli(demo_dir, "build", "-q")


def test_doughtrain_reads_the_published_demo(demo_dir):
    pytest.importorskip("torch")
    from doughtrain.data import load_dataset

    ds = load_dataset(demo_dir / "artifacts" / "published" / "dough")
    tr = ds.transitions("train")
    assert len(tr) >= 1


def test_one_process_rebuild_is_bit_identical(demo_dir, tmp_path):
    """Same recordings, a fresh store, --jobs 1 instead of 2 processes: identical artifacts."""
    import os
    import shutil

    from doughbuild.store import Store

    copy = tmp_path / "copy"
    for sub in ("recordings", "calibration"):
        shutil.copytree(demo_dir / sub, copy / sub, copy_function=os.link)  # hard links: no bytes copied
    shutil.copyfile(demo_dir / "pipeline.yaml", copy / "pipeline.yaml")
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-j", "1",
                          "--episodes", "s00_e000", "-p", str(copy / "pipeline.yaml")],
                         capture_output=True, text=True, timeout=900)
    assert json.loads(out.stdout)["built"] > 0, out.stderr
    a = Store(demo_dir / "artifacts" / "store.zarr").refs
    b = Store(copy / "artifacts" / "store.zarr").refs
    common = [k for k in b if b[k].status == "ok" and k in a and a[k].status == "ok"]
    assert len(common) >= 40
    assert all(a[k].key == b[k].key and a[k].digest == b[k].digest for k in common)
