"""publish: the ReplayBuffer-style layout, exclusions, split, versioning, readers."""

import os

import numpy as np
import pytest
import zarr

from doughbuild.publish import export, latest, versions
from doughbuild.store import Store
from stages.publish import PublishParams, publish
from tests.support.publish import fake_inputs


def test_layout_actions_and_gaps():
    kf, sh, vo, de, ex = fake_inputs(drop=("s00_e001/2",))
    out = publish(kf, sh, vo, de, ex, PublishParams())
    S = 11
    for k in ("data/shell", "data/volumetric", "data/action", "data/has_action"):
        assert out[k].shape[0] == S
    assert list(out["meta/episode_ends"]) == [4, 7, 11]
    assert list(out["meta/state_index"][4:7]) == [0, 1, 3]  # the excluded state leaves a gap
    # has_action only where the next row is the same episode's next state
    assert list(out["data/has_action"][:4]) == [True, True, True, False]
    assert list(out["data/has_action"][4:7]) == [True, False, False]
    assert np.isnan(out["data/action"][3]).all() and np.isnan(out["data/action"][5]).all()
    np.testing.assert_array_equal(out["data/action"][0], kf["s00_e000"]["actions"][0])
    assert out["dense/offsets"][-1] == len(out["dense/points"])
    assert out["attrs"]["excluded"]["count"] == 1 and out["attrs"]["excluded"]["episodes"] == 1
    assert "outliers" in out["attrs"]["excluded"]["why"]["s00_e001/2"]


def test_split_by_episode_is_stable_when_episodes_are_added():
    kf, sh, vo, de, ex = fake_inputs(episodes=tuple(f"s00_e{i:03d}" for i in range(30)), states=2)
    a = publish(kf, sh, vo, de, ex, PublishParams())
    split_a = dict(zip(a["meta/episode_name"], a["meta/split"]))
    assert 0 < list(split_a.values()).count("test") < 10
    kf2, sh2, vo2, de2, ex2 = fake_inputs(episodes=tuple(f"s00_e{i:03d}" for i in range(40)), states=2)
    b = publish(kf2, sh2, vo2, de2, ex2, PublishParams())
    split_b = dict(zip(b["meta/episode_name"], b["meta/split"]))
    assert all(split_b[e] == s for e, s in split_a.items())
    # every state of an episode is on the episode's side
    ends = a["meta/episode_ends"]
    starts = np.r_[0, ends[:-1]]
    for i, (s0, s1) in enumerate(zip(starts, ends)):
        assert set(a["meta/state_split"][s0:s1]) == {a["meta/split"][i]}


def test_export_versions_readers_and_no_new_version_when_unchanged(tmp_path):
    kf, sh, vo, de, ex = fake_inputs()
    out = publish(kf, sh, vo, de, ex, PublishParams())
    store = Store(tmp_path / "store.zarr")
    store.write_artifact("publish", "k1", out, {"stage": "publish"})
    dest = tmp_path / "published" / "dough"
    seen = []
    p1, outcome = export(store, "publish", "k1", dest, {"pipeline_digest": "x"}, "d1",
                         progress=lambda done, total, item: seen.append((done, total, item)))
    assert outcome == "created" and p1.name == "v1.zarr" and latest(dest) == p1
    n = len([k for k in out if k != "attrs"])   # progress: one call per array written, then done
    assert seen[0] == (0, n, "") and seen[-1][:2] == (n, n) and len(seen) == n + 1
    p2, outcome = export(store, "publish", "k1", dest, {}, "d1")
    assert outcome == "unchanged" and p2 == p1 and versions(dest) == [1]

    g = zarr.open_group(str(p1), mode="r")
    assert g.metadata.zarr_format == 2
    assert g["data/shell"].shape == (12, 1024, 3) and g["data/shell"].dtype == np.float32
    assert g.attrs["action_layout"][0] == "tcp_x" and g.attrs["frame"] == "panda_link0"
    chunk_bytes = np.prod(g["data/shell"].chunks) * 4
    assert chunk_bytes <= 2 << 20

    import dask.array as da
    import xarray as xr

    ds = xr.open_zarr(str(p1), group="data", consolidated=False)
    assert ds["shell"].dims == ("state", "point", "xyz")
    assert da.from_zarr(str(p1), component="data/volumetric").shape == (12, 1024, 3)
    # Every published array reads back identically, dtype and values, through zarr, xarray with
    # its default decoding, and dask: a fill value of False/0 once made xarray turn has_action
    # into NaN-holding objects and state_index into floats.
    for group in ("data", "dense", "meta"):
        xds = xr.open_zarr(str(p1), group=group, consolidated=False)
        for name in xds.data_vars:
            want = out[f"{group}/{name}"]
            for got in (xds[name].values, g[f"{group}/{name}"][...], da.from_zarr(str(p1), component=f"{group}/{name}").compute()):
                assert got.dtype == want.dtype, (group, name, got.dtype)
                assert np.array_equal(got, want, equal_nan=want.dtype.kind == "f"), (group, name)

    # a killed publish leaves `latest` on the previous complete version
    store.write_artifact("publish", "k2", {**out, "attrs": {**out["attrs"], "n_states": 99}}, {"stage": "publish"})
    real_rename = os.rename

    def boom(a, b):
        if str(b).endswith("v2.zarr"):
            raise OSError("killed")
        return real_rename(a, b)

    os.rename = boom
    try:
        with pytest.raises(OSError):
            export(store, "publish", "k2", dest, {}, "d2")
    finally:
        os.rename = real_rename
    assert latest(dest) == p1
    p3, outcome = export(store, "publish", "k2", dest, {}, "d2")
    assert outcome == "created" and p3.name == "v2.zarr" and latest(dest) == p3
    # A dataset equal to an older version (a parameter switched back) is not written again:
    # latest points back at that version.
    p4, outcome = export(store, "publish", "k1", dest, {}, "d1")
    assert outcome == "reverted" and p4 == p1 and latest(dest) == p1 and versions(dest) == [1, 2]


def test_an_episode_left_out_whole_counts_once():
    kf, sh, vo, de, ex = fake_inputs(drop=("s00_e001/0", "s00_e001/1", "s00_e001/2", "s00_e001/3"))
    ex["shell"].update({"s00_e002/1": "floor: no points"})
    out = publish(kf, sh, vo, de, ex, PublishParams(rejected={"s00_e002": "torn"}))
    excl = out["attrs"]["excluded"]
    # s00_e001 lost all its states (min_states), s00_e002 was rejected: two episodes, each once.
    assert set(excl["why"]) == {"s00_e001", "s00_e002"} and excl["count"] == 2 and excl["episodes"] == 2
