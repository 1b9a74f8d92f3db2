"""The store contract: every backend (local directory, memory, S3) must pass all of it.

Each test runs once per backend through the `backend` fixture, which also knows the few
things only a backend can do to itself (tear its log, alter a stored array, count lines)."""

import errno
import json
import re
import socket
import uuid

import numpy as np
import pytest
import zarr
from zarr.core.group import Group

from doughbuild import __version__
from doughbuild.store import Ref, Store, StoreError
from doughbuild.store_memory import forget
from tests.support.s3 import s3_server  # noqa: F401  (the SeaweedFS fixture the S3 backend asks for)
from tests.support.artifacts import ATTRS_BACK, GOLDEN, result, same_array


class Local:
    def __init__(self, tmp_path):
        self.root = tmp_path / "s.zarr"

    def open(self, **kw) -> Store:
        return Store(self.root, **kw)

    def tear(self, s):  # a writer killed mid-line
        with open(s.refs_path, "ab") as f:
            f.write(TORN)

    def zarr_store(self, s, stage, key):
        return zarr.storage.LocalStore(str(s.artifact_path(stage, key)))

    def ref_lines(self, s):
        return s.refs_path.read_bytes().count(b"\n")

    def table_lines(self, s):
        return s.tables_path.read_bytes().count(b"\n")

    def staged(self, s):
        return sorted(p.name for p in s.staging.iterdir())


class Memory:
    def __init__(self):
        self.url = f"memory://contract-{uuid.uuid4().hex}"

    def open(self, **kw) -> Store:
        return Store(self.url, **kw)

    def tear(self, s):  # the buffer is what refs.log would hold: the same torn bytes
        s.log.refs_log += TORN

    def zarr_store(self, s, stage, key):
        return zarr.storage.MemoryStore(s.artifacts.groups[stage][key])

    def ref_lines(self, s):
        return s.log.refs_log.count(b"\n")

    def table_lines(self, s):
        return s.log.tables_log.count(b"\n")

    def staged(self, s):
        return []  # nothing outlives put(): checked by the same assertions as local's staging/


class S3:
    """A fresh prefix in the test bucket of a real S3 server (SeaweedFS, tests/support/s3.py)."""

    def __init__(self, server):
        self.url = server.url()

    def open(self, **kw) -> Store:
        return Store(self.url, **kw)

    def tear(self, s):  # a segment can only be whole: the same torn bytes as a segment of their own
        from doughbuild.store_s3 import _seg

        s.log.c.put(_seg(s.log.stamp() + 1), TORN, mode="create")

    def zarr_store(self, s, stage, key):
        from doughbuild.store_s3 import S3Client

        return zarr.storage.ObjectStore(S3Client(s.artifacts.object_url(stage, key)).store)

    def ref_lines(self, s):  # what a reader reads: the newest snapshot and the segments after it
        return sum(not ln.startswith(b'{"d":') for ln in s.log.lines())

    def table_lines(self, s):
        return sum(ln.startswith(b'{"d":') for ln in s.log.lines())

    def staged(self, s):
        return [m["path"] for m in s.artifacts.c.list("staging")]


TORN = b'{"stage":"a","partition":"e1","key":"TORN","sta'


@pytest.fixture(params=["local", "memory", "s3"])
def backend(request, tmp_path):
    if request.param == "local":
        yield Local(tmp_path)
    elif request.param == "s3":
        yield S3(request.getfixturevalue("s3_server"))
    else:
        b = Memory()
        yield b
        forget(b.url)


def refs_json(s):
    return {k: r.to_json() for k, r in s.refs.items()}


# --- artifacts ------------------------------------------------------------------------------

def test_write_read_round_trip_bit_for_bit(backend):
    s = backend.open()
    res = result()
    d = s.write_artifact("a", "k1", res, {})
    back = backend.open().read_artifact("a", "k1")
    assert set(back) == set(res)
    for name, want in res.items():
        if name != "attrs":
            assert same_array(back[name], want), name
    assert back["attrs"] == ATTRS_BACK
    assert d == GOLDEN


def test_backends_return_the_same_arrays_provenance_and_digests(tmp_path):
    local, memory = Store(tmp_path / "s.zarr"), Store.memory()
    try:
        prov = {"stage": "a", "partition": "e1"}
        assert local.write_artifact("a", "k1", result(), prov) == memory.write_artifact("a", "k1", result(), prov)
        a, b = local.read_artifact("a", "k1"), memory.read_artifact("a", "k1")
        assert set(a) == set(b)
        for name in a:
            assert type(a[name]) is type(b[name]), name  # e.g. a 0-d array reads back as a numpy scalar
            if name != "attrs":
                assert same_array(a[name], b[name]), name
        assert a["attrs"] == b["attrs"]
        dump = lambda p: json.dumps(p, sort_keys=True)  # noqa: E731  (NaN-safe comparison)
        assert dump(local.provenance("a", "k1")) == dump(memory.provenance("a", "k1"))
        assert local.rehash("a", "k1") == memory.rehash("a", "k1") == GOLDEN
    finally:
        forget(memory.root)


def test_the_digest_is_of_the_content(backend):
    s = backend.open()
    d1 = s.write_artifact("a", "k1", result(), {})
    other = result()
    other["xyz"] = other["xyz"].copy()
    other["xyz"][0, 0] = 2.5
    d2 = s.write_artifact("a", "k2", other, {})
    d3 = s.write_artifact("a", "k3", {**result(), "attrs": {**result()["attrs"], "points_in": 7}}, {})
    assert len({d1, d2, d3}) == 3
    assert [s.rehash("a", k) for k in ("k1", "k2", "k3")] == [d1, d2, d3]


def test_provenance_round_trip(backend):
    s = backend.open()
    prov = {"stage": "a", "partition": "e1/0", "key": "k1",
            "params": {"voxel": 0.005, "names": ["x"], "deep": {"n": None, "t": True}},
            "code_digest": "c0de", "input_digests": {"read": "d1"},
            "input_keys": {"read": "read/k0", "fan": {"e1": "s/k"}}, "overrides": {"voxel": "--set"},
            "started": 1.5, "ended": 2.25, "seconds": 0.75}
    d, views = s.write("a", "k1", result(), prov)
    p = backend.open().provenance("a", "k1")
    assert set(p) == {"metrics", "doughbuild"} and set(views) == {"arrays", "attrs"}
    assert p["doughbuild"] == {**prov, "output_digest": d, "output_views": views, "doughbuild_version": __version__,
                               "host": socket.gethostname()}
    assert p["metrics"] == ATTRS_BACK


def test_has_keys_and_iter_objects(backend):
    s = backend.open()
    assert not s.has_artifact("a", "k1") and s.object_keys("a") == set() and list(s.iter_objects()) == []
    for stage, key in [("b", "k2"), ("a", "k2"), ("a", "k1")]:
        s.write_artifact(stage, key, {"x": np.arange(3)}, {})
    for t in (s, backend.open(load_logs=False)):
        assert t.has_artifact("a", "k1") and t.has_artifact("b", "k2")
        assert not t.has_artifact("a", "k3") and not t.has_artifact("b", "k1") and not t.has_artifact("c", "k1")
        assert t.object_keys("a") == {"k1", "k2"} and t.object_keys("b") == {"k2"} and t.object_keys("c") == set()
        assert list(t.iter_objects()) == [("a", "k1"), ("a", "k2"), ("b", "k2")]


def test_a_missing_artifact_is_a_store_error(backend):
    s = backend.open()
    s.write_artifact("a", "k1", {"x": np.arange(3)}, {})
    for call in (s.read_artifact, s.provenance, s.rehash, s.remove_artifact):
        with pytest.raises(StoreError, match="a/k2"):
            call("a", "k2")
        with pytest.raises(FileNotFoundError):  # what the run cache's restore catches
            call("b", "k1")


def test_a_second_write_under_the_same_key_keeps_the_first(backend):
    s = backend.open()
    d1 = s.write_artifact("a", "k1", {"x": np.arange(3), "attrs": {"n": 1}}, {"run": 1})
    d2 = s.write_artifact("a", "k1", {"x": np.arange(4), "attrs": {"n": 2}}, {"run": 2})
    assert d1 != d2
    s.artifacts.put("a", "k1", {"x": np.arange(5)}, {"metrics": {"n": 3}})  # a racing writer's rename loses
    back = backend.open().read_artifact("a", "k1")
    assert back["x"].tolist() == [0, 1, 2] and back["attrs"] == {"n": 1}
    assert s.provenance("a", "k1")["doughbuild"]["run"] == 1 and s.rehash("a", "k1") == d1
    assert backend.staged(s) == []


def test_remove(backend):
    s = backend.open()
    s.write_artifact("a", "k1", {"x": np.arange(3)}, {})
    d2 = s.write_artifact("a", "k2", {"x": np.arange(4)}, {})
    s.remove_artifact("a", "k1")
    for t in (s, backend.open()):
        assert not t.has_artifact("a", "k1") and t.object_keys("a") == {"k2"}
        assert list(t.iter_objects()) == [("a", "k2")]
        with pytest.raises(StoreError):
            t.read_artifact("a", "k1")
        assert t.read_artifact("a", "k2")["x"].tolist() == [0, 1, 2, 3] and t.rehash("a", "k2") == d2
    assert backend.staged(s) == []
    s.write_artifact("a", "k1", {"x": np.arange(3)}, {})  # a removed key can be built again
    assert s.read_artifact("a", "k1")["x"].tolist() == [0, 1, 2]


def test_rehash_matches_the_write_and_detects_an_altered_array(backend):
    s = backend.open()
    d = s.write_artifact("a", "k1", result(), {})
    d_other = s.write_artifact("a", "k2", {"x": np.arange(3)}, {})
    assert s.rehash("a", "k1") == d
    arr = zarr.open_group(store=backend.zarr_store(s, "a", "k1"), mode="r+")["cams/c1/depth"]
    arr[0, 0] = 99  # what bit rot or a stray writer does behind the store's back
    assert s.rehash("a", "k1") != d
    assert s.rehash("a", "k2") == d_other


def test_rehash_detects_a_flipped_byte_on_disk(tmp_path):
    s = Store(tmp_path / "s.zarr")
    d = s.write_artifact("a", "k1", result(), {})
    chunk = s.artifact_path("a", "k1") / "count" / "c" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    try:
        changed = s.rehash("a", "k1") != d
    except Exception:  # a damaged compressed chunk may not decode at all: verify counts that as corrupt
        changed = True
    assert changed


# --- commit protocol ------------------------------------------------------------------------

def test_a_ref_names_an_artifact_only_after_it_is_complete(backend, monkeypatch):
    s = backend.open()
    real = Group.create_array
    seen = []

    def watched(self, *a, **k):  # runs inside the write, between two arrays
        seen.append((s.has_artifact("a", "k1"), s.object_keys("a"), list(s.iter_objects())))
        if len(seen) == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *a, **k)

    monkeypatch.setattr(Group, "create_array", watched)
    with pytest.raises(StoreError, match="No space left on device"):
        s.write_artifact("a", "k1", result(), {})
    assert len(seen) == 2 and all(v == (False, set(), []) for v in seen)  # never visible half-written
    assert not s.has_artifact("a", "k1") and backend.open().object_keys("a") == set()
    assert backend.staged(s) == []
    monkeypatch.setattr(Group, "create_array", real)

    d = s.write_artifact("a", "k1", result(), {})
    assert s.has_artifact("a", "k1")
    assert s.read_current("a", "e1") is None and backend.open().refs == {}  # complete, but not named yet
    s.commit_ref(Ref(stage="a", partition="e1", key="k1", status="ok", digest=d))
    cur = backend.open().read_current("a", "e1")
    assert cur is not None and same_array(cur["count"], result()["count"])
    s.commit_ref(Ref(stage="a", partition="e1", key="k1", status="failed", error="boom"))
    assert backend.open().read_current("a", "e1") is None  # a failed ref names no artifact


def test_refs_last_wins_per_stage_and_partition(backend):
    s = backend.open()
    full = Ref(stage="a", partition="e2", key="k2", status="ok", digest="d2", code="c", params="p",
               inputs={"read": "x"}, overrides={"v": "--set"}, partitions=["0", "1"], flags=2, seconds=0.5)
    s.commit_ref(Ref(stage="a", partition="e1", key="k1", status="ok", digest="d1"))
    s.commit_ref(full)
    s.commit_ref(Ref(stage="b", partition="e1", key="k3", status="ok"))
    s.commit_ref(Ref(stage="a", partition="e1", key="k4", status="failed", error="boom"))
    t = backend.open()
    assert {k: (r.key, r.status) for k, r in t.refs.items()} == {
        ("a", "e1"): ("k4", "failed"), ("a", "e2"): ("k2", "ok"), ("b", "e1"): ("k3", "ok")}
    assert refs_json(t) == refs_json(s) and t.refs[("a", "e2")] == full and full.time > 0


def test_a_torn_last_line_is_ignored_and_the_next_append_ends_it(backend):
    s = backend.open()
    s.commit_ref(Ref(stage="a", partition="e1", key="k1", status="ok"))
    s.commit_ref(Ref(stage="a", partition="e2", key="k2", status="ok"))
    before = refs_json(s)
    backend.tear(s)
    assert refs_json(backend.open()) == before
    s.commit_ref(Ref(stage="a", partition="e3", key="k3", status="ok"))
    after = backend.open()
    assert {k: r.key for k, r in after.refs.items()} == {("a", "e1"): "k1", ("a", "e2"): "k2", ("a", "e3"): "k3"}


def test_a_second_handle_sees_the_same_refs_and_notices_appends(backend):
    a = backend.open()
    a.commit_ref(Ref(stage="a", partition="e1", key="k1", status="ok"))
    a.write_artifact("a", "k1", {"x": np.arange(3)}, {})
    b = backend.open()
    assert refs_json(b) == refs_json(a)
    unchanged = b.refs
    b.reload_if_changed()
    assert b.refs is unchanged  # nothing appended: no re-read
    a.commit_ref(Ref(stage="a", partition="e2", key="k2", status="ok"))
    assert ("a", "e2") not in b.refs
    b.reload_if_changed()
    assert refs_json(b) == refs_json(a)
    worker = Store(str(a.root), create=False, load_logs=False)  # how a worker reopens the store
    assert worker.refs == {} and worker.read_artifact("a", "k1")["x"].tolist() == [0, 1, 2]


# --- tables and compaction ------------------------------------------------------------------

def test_remember_round_trips_once_per_digest(backend):
    s = backend.open()
    s.remember("p1", {"factor": 2, "names": ["a"], "none": None})
    s.remember("c1", [["stages/x.py", "abc"]])
    s.remember("p1", {"factor": 3})
    t = backend.open()
    assert t.tables == {"p1": {"factor": 2, "names": ["a"], "none": None}, "c1": [["stages/x.py", "abc"]]}
    t.remember("c1", [["other"]])
    assert backend.table_lines(t) == 2


def test_compact_keeps_current_refs_and_their_tables(backend):
    s = backend.open()
    for i in range(5):
        s.commit_ref(Ref(stage="a", partition=f"e{i % 2}", key=f"k{i}", status="ok", params=f"p{i}", code="c"))
        s.remember(f"p{i}", {"i": i})
    s.remember("c", [["m.py", "x"]])
    before = refs_json(s)
    assert backend.ref_lines(s) == 5
    s.compact()
    t = backend.open()
    assert refs_json(t) == before and backend.ref_lines(t) == 2
    assert t.tables == {"p3": {"i": 3}, "p4": {"i": 4}, "c": [["m.py", "x"]]}
    t.commit_ref(Ref(stage="a", partition="e0", key="k9", status="ok"))  # the new log takes appends
    assert backend.open().refs[("a", "e0")].key == "k9" and ("a", "e1") in backend.open().refs


# --- opening --------------------------------------------------------------------------------

def test_a_missing_local_store_is_an_error_naming_it_and_is_not_created(tmp_path):
    p = tmp_path / "nowhere" / "s.zarr"
    for root in (p, str(p), p.as_uri()):
        with pytest.raises(StoreError, match=re.escape(str(p))):
            Store(root, create=False)
    assert not (tmp_path / "nowhere").exists()
    p.mkdir(parents=True)  # a directory, but no store in it
    with pytest.raises(StoreError, match=re.escape(str(p))):
        Store(p, create=False, load_logs=False)
    assert list(p.iterdir()) == []


def test_memory_stores_are_named_and_a_missing_one_is_an_error():
    url = f"memory://m-{uuid.uuid4().hex}"
    with pytest.raises(StoreError, match=re.escape(url)):
        Store(url, create=False)
    with pytest.raises(StoreError, match=re.escape(url)):
        Store(url, create=False)  # the failed open did not make it
    a = Store(url)
    try:
        a.write_artifact("a", "k1", {"x": np.arange(3)}, {})
        assert Store(url, create=False).has_artifact("a", "k1")
        assert Store.memory(url[len("memory://"):]).root == url
        fresh = Store.memory()
        assert fresh.root != url and not fresh.has_artifact("a", "k1")
        forget(fresh.root)
    finally:
        forget(url)
    with pytest.raises(StoreError):
        Store(url, create=False)


def test_an_unknown_url_scheme_is_an_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(StoreError, match="gs://bucket/store"):
        Store("gs://bucket/store")
    assert list(tmp_path.iterdir()) == []


# --- the engine on a memory store -----------------------------------------------------------

def test_the_engine_builds_on_a_memory_store_with_the_digests_of_a_local_build(engine_project):
    from doughbuild.cli import Project
    from doughbuild.executors import SyncExecutor
    from doughbuild.run import build

    local = Project(engine_project)
    res = build(local.planner(), SyncExecutor())
    assert not res.failed and res.built
    mem = Project(engine_project)
    mem.store = Store.memory()
    try:
        res = build(mem.planner(), SyncExecutor())
        assert not res.failed and len(res.built) == len(local.store.refs)
        assert {k: r.digest for k, r in mem.store.refs.items()} == {k: r.digest for k, r in local.store.refs.items()}
        assert {k: r.key for k, r in mem.store.refs.items()} == {k: r.key for k, r in local.store.refs.items()}
        assert all(d.status == "fresh" for d in mem.planner().plan())  # and it plans as built
    finally:
        forget(mem.store.root)
