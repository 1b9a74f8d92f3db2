"""publish --to s3://... and doughtrain --dataset s3://..., on the session's SeaweedFS: versions,
`latest`, reverts, a publisher killed mid-way, and readers (doughtrain, xarray) on S3."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from doughbuild.publish import ROOT_LAST, export, latest, versions
from doughbuild.store import Store
from doughbuild.store_s3 import S3Client
from stages.publish import PublishParams, publish
from tests.support.publish import fake_inputs
from tests.support.s3 import s3_server  # noqa: F401  (the session's SeaweedFS)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def published(tmp_path):
    """A local store holding two different publish artifacts (k1, k2)."""
    store = Store(tmp_path / "store.zarr")
    out = {}
    for key, eps in (("k1", ("s00_e000", "s00_e001", "s00_e002")), ("k2", ("s00_e000", "s00_e001"))):
        out[key] = publish(*fake_inputs(episodes=eps), PublishParams())
        store.write_artifact("publish", key, out[key], {"stage": "publish"})
    return store, out


def test_publish_to_s3_versions_latest_and_reverts_like_a_local_folder(published, s3_server, tmp_path):  # noqa: F811
    store, _ = published
    url = s3_server.url() + "/datasets/dough"
    local = tmp_path / "published" / "dough"
    steps = [("k1", "d1", "created", 1), ("k1", "d1", "unchanged", 1), ("k2", "d2", "created", 2),
             ("k1", "d1", "reverted", 1), ("k2", "d2", "reverted", 2)]
    for key, digest, want, v in steps:
        for dest in (url, local):
            path, outcome = export(store, "publish", key, dest, {"pipeline_digest": "x"}, digest)
            assert (outcome, str(path)) == (want, f"{dest}/v{v}.zarr") and str(latest(dest)) == str(path)
    assert versions(url) == versions(local) == [1, 2]
    c = S3Client(url)
    assert c.get("latest") == b"v2\n"
    # The same objects as the local folder's files, byte for byte, but the time stamp
    files = sorted(p.relative_to(local).as_posix() for p in local.rglob("*") if p.is_file() and p.name != "latest")
    assert sorted(m["path"] for m in c.list("") if m["path"] != "latest") == files
    for rel in files:
        if not rel.endswith((".zattrs", ".zmetadata")):
            assert c.get(rel) == (local / rel).read_bytes(), rel


def test_a_publisher_killed_mid_way_leaves_latest_alone_and_its_number_unused(published, s3_server):  # noqa: F811
    store, _ = published
    url = s3_server.url() + "/datasets/dough"
    export(store, "publish", "k1", url, {}, "d1")
    c = S3Client(url)
    # What a publisher killed during its upload leaves: v2 claimed, some arrays, no root
    # attributes, no consolidated metadata (ROOT_LAST come after everything else).
    assert ROOT_LAST == (".zattrs", ".zmetadata")
    c.put("v2.zarr/.zgroup", b'{"zarr_format": 2}')
    c.put("v2.zarr/data/shell/0.0.0", c.get("v1.zarr/data/shell/0.0.0"))
    assert versions(url) == [1] and latest(url) == f"{url}/v1.zarr"
    path, outcome = export(store, "publish", "k2", url, {}, "d2")
    assert (outcome, path) == ("created", f"{url}/v3.zarr") and versions(url) == [1, 3]
    assert c.get("latest") == b"v3\n"


def test_doughtrain_and_xarray_read_the_published_dataset_on_s3(published, s3_server, tmp_path):  # noqa: F811
    import xarray as xr
    import zarr
    from obstore.store import S3Store
    from zarr.storage import ObjectStore

    from doughtrain.data import load_dataset
    from doughtrain.errors import DatasetError

    store, arts = published
    url = s3_server.url() + "/datasets/dough"
    export(store, "publish", "k1", url, {}, "d1")
    export(store, "publish", "k2", url, {}, "d2")
    local, _ = export(store, "publish", "k2", tmp_path / "dough", {}, "d2")
    want = load_dataset(local)
    for where in (url, url + "/", url + "/latest", url + "/v2.zarr", Path(url)):  # Path(...) is what a CLI option makes
        ds = load_dataset(where)
        assert ds.path == url + "/v2.zarr" and ds.summary() == {**want.summary(), "path": url + "/v2.zarr"}
        assert np.array_equal(ds.shell, want.shell) and np.array_equal(ds.dense(3), want.dense(3))
    assert load_dataset(url + "/v1.zarr").n_states == len(arts["k1"]["data/has_action"])
    for bad, why in ((url + "/v9.zarr", "no .zgroup"), (s3_server.url() + "/datasets/none", "no s3://"),
                     ("s3://no-such-bucket-zz/d", "cannot read s3://no-such-bucket-zz/d/latest")):
        with pytest.raises(DatasetError, match=why):
            load_dataset(bad)
    # xarray reads it on S3 through zarr's ObjectStore, with the same values as from the folder
    bucket, _, prefix = (url + "/v2.zarr")[len("s3://"):].partition("/")
    zs = ObjectStore(S3Store(bucket, prefix=prefix, client_options={"allow_http": True}), read_only=True)
    for group in ("data", "meta"):
        remote = xr.open_zarr(zs, group=group, zarr_format=2)
        here = xr.open_zarr(str(local), group=group, consolidated=False)
        for name in here.data_vars:
            assert remote[name].dims == here[name].dims
            a, b = remote[name].values, here[name].values
            assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name
    assert zarr.open_group(store=zs, mode="r", zarr_format=2).attrs["dataset_digest"] == "d2"
    # and the doughtrain command, whose --dataset option is a path
    out = subprocess.run([sys.executable, "-m", "doughtrain", "info", "--dataset", url], capture_output=True, text=True,
                         cwd=REPO, env=os.environ, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["path"] == url + "/v2.zarr"


def test_publish_to_s3_through_the_cli(s3_server, tmp_path):  # noqa: F811
    from tests.conftest import write_engine_project

    p = write_engine_project(tmp_path / "proj")
    url = s3_server.url() + "/datasets/engine"

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "doughbuild.cli", "publish", "-q", "--json", "--stage", "gather",
                               "-p", str(p), *args], capture_output=True, text=True, cwd=REPO, timeout=300)

    first = cli("--to", url)
    assert first.returncode == 0, first.stderr
    info = json.loads(first.stdout)
    assert (info["outcome"], info["path"]) == ("created", url + "/v1.zarr")
    assert not (tmp_path / "proj" / "artifacts" / "published").exists()  # nothing went to the local default
    again = cli("--to", url + "/")
    assert json.loads(again.stdout)["outcome"] == "unchanged" and S3Client(url).get("latest") == b"v1\n"
    bad = cli("--to", "s3://no-such-bucket-zz/datasets/x")
    assert bad.returncode == 2 and "no such bucket 'no-such-bucket-zz'" in bad.stderr and "Traceback" not in bad.stderr
    both = cli("--to", url, "--out", str(tmp_path / "o"))
    assert both.returncode == 2 and "give one" in both.stderr
