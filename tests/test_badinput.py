"""Bad recordings: each gives a clear per-episode error naming the file and what is wrong;
the other episodes build and publish."""

import json
import os
import shutil
import subprocess
import sys

import yaml

from tests.conftest import REAL


def link_tree(src, dst):
    shutil.copytree(src, dst, copy_function=os.link)  # hard links: no bytes copied


def test_bad_recordings_fail_alone(demo_dir, tmp_path):
    d = tmp_path / "bad"
    rec = demo_dir / "recordings" / "s00"
    good = "s00_e000"
    link_tree(rec / good, d / "recordings" / "s00" / good)
    link_tree(demo_dir / "calibration" / "s00", d / "calibration" / "s00")
    donor = rec / "s00_e001"

    # a truncated bag: the first 40 % of pc1.bag
    t = d / "recordings" / "s00" / "s00_trunc"
    t.mkdir(parents=True)
    data = (donor / "pc1.bag").read_bytes()
    (t / "pc1.bag").write_bytes(data[: len(data) * 2 // 5])
    os.link(donor / "pc2.bag", t / "pc2.bag")
    # missing topics: the robot-state bag only, so cam4..cam6 are absent
    m = d / "recordings" / "s00" / "s00_missing"
    m.mkdir()
    os.link(donor / "pc1.bag", m / "pc1.bag")
    # a bag with zero messages
    z = d / "recordings" / "s00" / "s00_empty"
    z.mkdir()
    shutil.copyfile(REAL / "bags" / "rosbagjs_no-messages.bag", z / "pc1.bag")
    # dough entirely outside the crop box (an episode override moves the box off the platform)
    link_tree(donor, d / "recordings" / "s00" / "s00_offcrop")
    # a session whose calibration YAML lacks a field
    link_tree(donor, d / "recordings" / "s01" / "s01_e000")
    link_tree(demo_dir / "calibration" / "s00", d / "calibration" / "s01")
    cam3 = d / "calibration" / "s01" / "cam3.yaml"
    doc = yaml.safe_load(cam3.read_text())
    del doc["transformation"]["qw"]
    cam3.unlink()  # it is a hard link into the demo: replace it, do not edit through it
    cam3.write_text(yaml.safe_dump(doc))

    p = d / "pipeline.yaml"
    text = (demo_dir / "pipeline.yaml").read_text().replace(
        "overrides: []", 'overrides:\n  - {match: "s00_offcrop", set: {crop.platform.center: [0.2, 0.3]}}')
    p.write_text(text)
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "publish", "--json", "-q", "-j", "2", "-p", str(p)],
                         capture_output=True, text=True, timeout=900)
    assert "Traceback" not in out.stderr
    res = json.loads(out.stdout)
    # Failed units the dataset depends on: nothing is published, `latest` does not move.
    assert out.returncode == 1 and res["path"] is None and res["outcome"] == "withheld"
    assert not (d / "artifacts" / "published" / "dough" / "latest").exists()
    # s01: its calibrate failed (a session); s01_e000: its ingest read the same broken calibration file
    assert set(res["left_out"]) == {"s00_trunc", "s00_missing", "s00_empty", "s00_offcrop", "s01", "s01_e000"}
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "publish", "--json", "-q", "--allow-partial",
                          "-p", str(p)], capture_output=True, text=True, timeout=900)
    partial = json.loads(out.stdout)
    assert out.returncode == 1 and partial["outcome"] == "created" and partial["left_out"] == res["left_out"]
    errors = {(f["stage"], f["partition"]): f["error"] for f in res["build"]["failures"]}
    by_part = {p: e for (_, p), e in errors.items()}

    assert "s00_trunc" in by_part and "pc1.bag" in by_part["s00_trunc"]
    assert "s00_missing" in str(errors) and "/cam4/" in str(errors)
    assert "s00_empty" in by_part and "pc1.bag" in by_part["s00_empty"]
    off = [e for (s, p), e in errors.items() if p.startswith("s00_offcrop/")]
    assert off and all("points kept" in e for e in off)  # crop or the mask after it: nothing of the dough left
    cal = [e for (s, p), e in errors.items() if p == "s01"]
    assert cal and "cam3.yaml" in cal[0] and "qw" in cal[0]
    assert not [k for k in errors if k[1].startswith(good)]

    import zarr

    g = zarr.open_group(partial["path"], mode="r")
    assert list(g["meta/episode_name"][:]) == [good]
    why = g.attrs["excluded"]["why"]
    assert "s01_e000" in " ".join(why) and "s00_trunc" in " ".join(why)
