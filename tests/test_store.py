"""The store: atomic artifacts, digests, verify, gc."""

import json
import os
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from doughbuild.store import Store, StoreError
from tests.support.build import built, run


def doughbuild(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args], capture_output=True, text=True, cwd=cwd)


def test_artifact_roundtrip_and_provenance(tmp_path):
    s = Store(tmp_path / "s.zarr")
    res = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "cams/c1/depth": np.ones((2, 2)),
           "names": np.array(["x", "yz"]), "attrs": {"points_in": 6}}
    d = s.write_artifact("st", "k1", res, {"stage": "st", "partition": "p"})
    back = s.read_artifact("st", "k1")
    assert np.array_equal(back["a"], res["a"]) and back["cams/c1/depth"].shape == (2, 2)
    assert list(back["names"]) == ["x", "yz"] and back["attrs"] == {"points_in": 6}
    assert s.rehash("st", "k1") == d
    prov = s.provenance("st", "k1")["doughbuild"]
    assert prov["output_digest"] == d and "host" in prov and "doughbuild_version" in prov
    assert not list((tmp_path / "s.zarr" / "staging").iterdir())


def test_store_format_mismatch_is_a_clear_error(tmp_path):
    Store(tmp_path / "s.zarr")
    meta = tmp_path / "s.zarr" / "zarr.json"
    m = json.loads(meta.read_text())
    m["attributes"]["doughbuild_store_format"] = 99
    meta.write_text(json.dumps(m))
    with pytest.raises(StoreError, match="format 99"):
        Store(tmp_path / "s.zarr")


def test_torn_ref_line_is_ignored(engine_project):
    run(engine_project)
    refs = engine_project.parent / "artifacts" / "store.zarr" / "refs.log"
    with open(refs, "a") as f:
        f.write('{"stage": "read", "partit')  # a writer killed mid-line
    res, _ = run(engine_project)
    assert built(res) == set()
    for line in refs.read_text().splitlines()[-2:]:
        if line.startswith('{"stage": "read", "partit'):
            continue
        json.loads(line)


def test_verify_finds_flipped_bytes_and_build_repairs(engine_project):
    run(engine_project)
    store = engine_project.parent / "artifacts" / "store.zarr"
    chunks = sorted(p for p in (store / "objects" / "per_state").rglob("c/*") if p.is_file())
    victim = chunks[0]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 0xFF
    victim.write_bytes(bytes(data))
    out = doughbuild("verify", "--json", "-p", str(engine_project))
    assert out.returncode == 4, out.stderr
    report = json.loads(out.stdout)
    assert len(report["corrupt"]) == 1 and report["corrupt"][0]["stage"] == "per_state"
    bad = (report["corrupt"][0]["stage"], report["corrupt"][0]["partition"])
    # A second verify before any rebuild still reports it: the bad bytes are still there.
    again = doughbuild("verify", "--json", "-p", str(engine_project))
    assert again.returncode == 4 and [(c["stage"], c["partition"]) for c in json.loads(again.stdout)["corrupt"]] == [bad]
    # the corrupt artifact must be rebuilt, not reused from the run cache
    res, _ = run(engine_project)
    assert bad in built(res)
    out = doughbuild("verify", "--json", "-p", str(engine_project))
    assert out.returncode == 0 and json.loads(out.stdout)["corrupt"] == []


def test_gc_removes_unreferenced_only(engine_project):
    run(engine_project)
    run(engine_project, ["per_state.factor=2"])
    out = doughbuild("gc", "--dry-run", "--json", "-p", str(engine_project))
    assert json.loads(out.stdout)["would_remove"] >= 9
    out = doughbuild("gc", "--json", "-p", str(engine_project))
    assert json.loads(out.stdout)["removed"] >= 9
    res, _ = run(engine_project, ["per_state.factor=2"])
    assert built(res) == set()  # the live artifacts survived
    assert doughbuild("verify", "-p", str(engine_project)).returncode == 0


def test_disk_full_while_writing_is_a_clear_failure_and_the_store_stays_consistent(engine_project, monkeypatch):
    import builtins
    import errno

    from doughbuild import store as store_module

    calls = {"n": 0}

    def full(path, mode="r", *a, **k):  # the files of an artifact, which store.py writes itself
        if "w" in mode:
            calls["n"] += 1
            if calls["n"] == 5:  # one artifact's write fails mid-way
                raise OSError(errno.ENOSPC, "No space left on device")
        return builtins.open(path, mode, *a, **k)

    monkeypatch.setattr(store_module, "open", full, raising=False)
    res, _ = run(engine_project)
    assert len(res.failed) == 1
    d, msg = res.failed[0]
    assert "No space left on device" in msg and "errno 28" in msg and d.stage in msg
    store = engine_project.parent / "artifacts" / "store.zarr"
    assert not any((store / "staging").iterdir())
    monkeypatch.undo()
    res, _ = run(engine_project)  # space is back: the failed unit and what it blocked build
    assert not res.failed and (d.stage, d.partition) in built(res)
    assert doughbuild("verify", "-p", str(engine_project)).returncode == 0


def test_store_as_a_file_url(engine_project):
    text = engine_project.read_text()
    url = (engine_project.parent / "elsewhere.zarr").as_uri()
    engine_project.write_text(f"store: {url}\n" + text)
    res, proj = run(engine_project)
    assert not res.failed and proj.store.root == engine_project.parent / "elsewhere.zarr"
    assert (engine_project.parent / "elsewhere.zarr" / "refs.log").exists()


def test_clear_staging_spares_a_live_writer(tmp_path):
    import fcntl

    s = Store(tmp_path / "s.zarr")
    live, dead = s.staging / "st-live", s.staging / "st-dead"
    live.mkdir()
    dead.mkdir()
    (s.staging / "st-dead.lock").write_text("")  # its writer died: nobody holds it
    with open(s.staging / "st-live.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # a writer orphaned by a killed build, still working
        assert s.clear_staging() == 1
        assert live.exists() and not dead.exists()
    assert s.clear_staging() == 1 and not live.exists()


def _refs(store):
    return {k: r.to_json() for k, r in store.refs.items()}


def test_refs_snapshot_covers_a_prefix_of_the_log_and_the_tail_is_still_read(tmp_path, monkeypatch):
    import doughbuild.store_local as store_module
    from doughbuild.store import Ref

    monkeypatch.setattr(store_module, "SNAPSHOT_AFTER_LINES", 10)
    s = Store(tmp_path / "s.zarr")
    for i in range(30):
        s.commit_ref(Ref(stage="a", partition=f"e{i % 20}", key=f"k{i}", status="ok", digest=f"d{i}",
                         inputs={"x": "y"}, partitions=["0", "1"] if i % 3 else None))
    first = _refs(Store(tmp_path / "s.zarr"))  # parses 30 lines, so it writes the snapshot
    assert s.snapshot_path.exists() and first == _refs(s)
    s.commit_ref(Ref(stage="a", partition="e3", key="newer", status="failed", error="boom"))
    second = Store(tmp_path / "s.zarr")  # snapshot plus one line of tail
    assert second.refs[("a", "e3")].key == "newer" and _refs(second) == _refs(s)
    # A rewritten log (compaction, or a log replaced by hand) no longer matches the snapshot.
    old_snapshot = s.snapshot_path.read_bytes()
    s.compact()
    assert not s.snapshot_path.exists()
    (tmp_path / "s.zarr" / "refs.log").write_text(Ref(stage="b", partition="p", key="k", status="ok").to_json() + "\n")
    s.snapshot_path.write_bytes(old_snapshot)  # the 31-line log's snapshot, beside the one-line log
    assert list(Store(tmp_path / "s.zarr").refs) == [("b", "p")]


def test_a_damaged_refs_snapshot_is_ignored(tmp_path, monkeypatch):
    import doughbuild.store_local as store_module
    from doughbuild.store import Ref

    monkeypatch.setattr(store_module, "SNAPSHOT_AFTER_LINES", 1)
    s = Store(tmp_path / "s.zarr")
    for i in range(5):
        s.commit_ref(Ref(stage="a", partition=f"e{i}", key=f"k{i}", status="ok"))
    Store(tmp_path / "s.zarr").refs  # written when the logs are first read
    s.snapshot_path.write_bytes(b"\x00garbage")
    assert _refs(Store(tmp_path / "s.zarr")) == _refs(s)


def _unit(**kw):
    from types import SimpleNamespace

    return SimpleNamespace(**{"stage": "st", "partition": "e1/0", "key": "k", "code": "c", "params_digest": "p",
                              "inputs": {"read": "d"}, "overrides": {"v": "--set"}, **kw})


def test_ref_of_a_unit_keeps_partition_names_and_counts_flags():
    from doughbuild.store import Ref

    r = Ref.of(_unit(), "ok", digest="dg", partitions=[0, "1"], flags=[{"kind": "dark"}, {"kind": "blur"}],
               seconds=1.234567)
    assert r == Ref(stage="st", partition="e1/0", key="k", status="ok", digest="dg", code="c", params="p",
                    inputs={"read": "d"}, overrides={"v": "--set"}, partitions=["0", "1"], flags=2, seconds=1.2346)
    assert Ref.of(_unit(), "ok", flags=3).flags == 3  # a count, as a worker reports it
    bare = Ref.of(_unit(), "failed", partitions=[], flags=[], error="boom")
    assert (bare.partitions, bare.flags, bare.seconds, bare.digest, bare.error) == ([], None, None, None, "boom")
    assert Ref.of(_unit(), "ok", flags=0).flags is None and Ref.of(_unit(), "ok").partitions is None


def test_a_ref_marked_corrupt_keeps_what_it_names_and_is_stamped_again(tmp_path):
    from doughbuild.store import Ref

    s = Store(tmp_path / "s.zarr")
    ok = Ref.of(_unit(), "ok", digest="dg")
    s.commit_ref(ok)
    bad = ok.as_corrupt("digest 1 != recorded 2")
    assert (bad.status, bad.error, bad.time, bad.key, bad.digest) == ("corrupt", "digest 1 != recorded 2", 0.0, "k", "dg")
    assert ok.status == "ok" and ok.time > 0  # the original is untouched
    s.commit_ref(bad)
    assert Store(tmp_path / "s.zarr").refs[("st", "e1/0")].status == "corrupt" and bad.time > 0


def test_a_read_only_store_is_one_clear_line_and_exit_2(tmp_path_factory):
    """Root ignores permission bits, so as root the commands run as nobody (setpriv)."""
    import shutil
    import stat
    import tempfile

    from tests.conftest import write_engine_project

    as_user: list[str] = []
    if os.geteuid() == 0:
        if not shutil.which("setpriv"):
            pytest.skip("running as root without setpriv: cannot make a store read-only")
        as_user = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups"]
    root = Path(tempfile.mkdtemp(prefix="doughbuild-ro-"))
    try:
        root.chmod(0o755)
        p = write_engine_project(root)
        run(p)
        store = root / "artifacts" / "store.zarr"
        for d in [store, *(x for x in store.rglob("*") if x.is_dir())]:
            d.chmod(stat.S_IRUSR | stat.S_IXUSR | stat.S_IRGRP | stat.S_IXGRP | stat.S_IROTH | stat.S_IXOTH)
        env = {**os.environ, "HOME": str(root)}
        for cmd in (["build", "--set", "per_state.factor=2"], ["publish", "--stage", "gather"], ["verify"], ["gc"]):
            out = subprocess.run([*as_user, sys.executable, "-m", "doughbuild.cli", *cmd, "-p", str(p)],
                                 capture_output=True, text=True, env=env)
            assert out.returncode == 2, (cmd, out.stderr)
            assert out.stderr.strip().count("\n") == 0 and "Traceback" not in out.stderr, (cmd, out.stderr)
            assert f"store {store} is not writable" in out.stderr, (cmd, out.stderr)
    finally:
        for d in [root, *(x for x in root.rglob("*") if x.is_dir())]:
            d.chmod(0o755)
        shutil.rmtree(root, ignore_errors=True)


def _cases():
    rng = np.random.default_rng(0)
    return {
        "i64_0d": np.array(5), "zero_0d": np.array(0), "negzero_0d": np.array(-0.0, np.float32), "bool_0d": np.array(True),
        "b": np.array([True, False]), "bool_zeros": np.zeros(4, bool), "i8": np.arange(-3, 3, dtype=np.int8),
        "u8": np.arange(7, dtype=np.uint8), "i16": np.arange(5, dtype=np.int16), "u16": np.arange(5, dtype=np.uint16),
        "i32": np.arange(5, dtype=np.int32), "u32": np.arange(5, dtype=np.uint32),
        "u64": np.arange(5, dtype=np.uint64) * (1 << 62), "f16": np.linspace(0, 1, 5, dtype=np.float16),
        "f32": rng.normal(size=(100, 3)).astype(np.float32), "f64": rng.normal(size=(7, 2, 3)), "zeros": np.zeros(10),
        "negzero": np.array([-0.0, 0.0]), "nan": np.array([np.nan, np.inf, -np.inf]), "empty": np.zeros((0, 3), np.float32),
        "empty_cols": np.zeros((3, 0)), "big": np.arange(1_100_000, dtype=np.float32),  # over 4 MB: two chunks
        "big_zero_tail": np.concatenate([np.ones(10, np.float32), np.zeros(2_100_000, np.float32)]),  # a chunk left out
        "big_endian": np.arange(5, dtype=">i4"), "strided": np.arange(20.).reshape(4, 5)[:, ::2],
        "fortran": np.asfortranarray(np.arange(12.).reshape(3, 4)), "nested/a/b": np.arange(3), "nested/c": np.array(1),
    }


def test_numeric_artifacts_are_written_and_read_as_zarr_python_does_without_it():
    """store.py encodes numeric arrays itself: the same objects as zarr-python's, byte for byte
    (the group's own zarr.json is the same JSON, compact), and reads back what zarr reads."""
    from zarr.core.buffer import default_buffer_prototype
    from zarr.storage import MemoryStore

    from doughbuild.store import _read_group_zarr, _write_group_zarr, decode_group, encode_group

    attrs = {"metrics": {"a": 1.5, "nan": float("nan"), "s": "héllo ✓", "l": [1, None, True]}, "doughbuild": {"k": "x"}}
    cases = _cases()
    for arrays in [{n: a} for n, a in cases.items()] + [cases]:
        ours = encode_group(arrays, attrs)
        theirs: dict = {}
        _write_group_zarr(MemoryStore(theirs), arrays, attrs)
        theirs = {k: v.to_bytes() for k, v in theirs.items()}
        assert set(ours) == set(theirs), sorted(set(ours) ^ set(theirs))
        assert [k for k in ours if k != "zarr.json" and ours[k] != theirs[k]] == []
        assert json.dumps(json.loads(ours["zarr.json"])) == json.dumps(json.loads(theirs["zarr.json"]))
        buf = default_buffer_prototype().buffer
        want = _read_group_zarr(MemoryStore({k: buf.from_bytes(v) for k, v in ours.items()}))  # zarr reads ours
        got = decode_group(ours)
        assert set(got) == set(want)
        for name, w in want.items():
            if name == "attrs":
                assert json.dumps(got[name]) == json.dumps(w)
                continue
            g = got[name]
            assert type(g) is type(w) and np.asarray(g).dtype.str == np.asarray(w).dtype.str, name
            assert np.asarray(g).shape == np.asarray(w).shape and np.asarray(g).tobytes() == np.asarray(w).tobytes(), name
            if isinstance(w, np.ndarray):
                assert g.flags.writeable and g.flags.c_contiguous, name
    # what it leaves to zarr-python: strings (no v3 specification yet), a name that is also a group
    assert encode_group({"s": np.array(["a"])}, {}) is None
    assert encode_group({"a": np.arange(2), "a/b": np.arange(2)}, {}) is None
    assert encode_group({"z": np.arange(3) + 0j}, {}) is None


def test_a_local_artifact_written_without_zarr_python_opens_in_zarr(tmp_path):
    import zarr

    s = Store(tmp_path / "s.zarr")
    s.write_artifact("a", "k1", {"x": np.arange(6.0).reshape(2, 3), "n": np.array(4), "attrs": {"m": 1}}, {"p": 2})
    g = zarr.open_group(str(s.artifact_path("a", "k1")), mode="r")
    assert g["x"][:].tolist() == [[0, 1, 2], [3, 4, 5]] and int(g["n"][...]) == 4
    assert g.attrs["metrics"] == {"m": 1} and g.attrs["doughbuild"]["p"] == 2


def test_the_logs_are_read_on_first_use_and_then_as_they_were(tmp_path):
    from doughbuild.store import Ref

    s = Store(tmp_path / "s.zarr")
    s.commit_ref(Ref(stage="a", partition="e1", key="k1", status="ok"))
    lazy = Store(tmp_path / "s.zarr")
    assert not lazy.logs_loaded
    lazy.reload_if_changed()  # nothing read yet: nothing to re-read
    s.commit_ref(Ref(stage="a", partition="e2", key="k2", status="ok"))
    assert sorted(lazy.refs) == [("a", "e1"), ("a", "e2")] and lazy.logs_loaded  # read now, as they are now
    s.commit_ref(Ref(stage="a", partition="e3", key="k3", status="ok"))
    assert len(lazy.refs) == 2  # read once; reload_if_changed brings it up to date
    lazy.reload_if_changed()
    assert len(lazy.refs) == 3
    worker = Store(tmp_path / "s.zarr", load_logs=False)
    assert worker.refs == {} and worker.tables == {}
