"""The S3 backend on a real S3 server (SeaweedFS, started once per session by tests/support/s3.py):
what the store contract cannot show from one process: the lease raced by two processes, a
PUT cut mid-way by the network, a flipped byte found by re-hashing, gc's grace period, log
segments raced by several writers, snapshots, workers that open the store by its URL."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from doughbuild import store_s3
from doughbuild.store import MissingArtifact, Ref, Store, StoreError, split_result, write_group
from doughbuild.store_s3 import (LeaseLost, S3Client, S3Lease, acquire_lease, aws_settings, gc, read_lease,
                                 release_lease, renew_lease)
from tests.support.s3 import CuttingProxy, s3_server  # noqa: F401  (the session's SeaweedFS)
from tests.support.artifacts import GOLDEN, result, same_array

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def url(s3_server):  # noqa: F811
    return s3_server.url()


def python(script: str, *args, env=None, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(script), *map(str, args)], cwd=REPO,
                            env={**os.environ, **(env or {})}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


# --- the same store as the local one ----------------------------------------------------------

def test_s3_returns_the_arrays_provenance_and_digests_of_a_local_store(tmp_path, url):
    local, s3 = Store(tmp_path / "s.zarr"), Store(url)
    prov = {"stage": "a", "partition": "e1"}
    assert local.write_artifact("a", "k1", result(), prov) == s3.write_artifact("a", "k1", result(), prov) == GOLDEN
    a, b = local.read_artifact("a", "k1"), s3.read_artifact("a", "k1")
    assert set(a) == set(b)
    for name in a:
        assert type(a[name]) is type(b[name]), name
        if name != "attrs":
            assert same_array(a[name], b[name]), name
    assert a["attrs"] == b["attrs"]
    dump = lambda p: json.dumps(p, sort_keys=True)  # noqa: E731
    assert dump(local.provenance("a", "k1")) == dump(s3.provenance("a", "k1"))
    assert s3.rehash("a", "k1") == GOLDEN
    assert s3.root == url and Store(url + "/", create=False).root == url  # str(root) reopens it


def test_a_missing_store_is_an_error_naming_it_and_nothing_is_created(s3_server, url):  # noqa: F811
    with pytest.raises(StoreError, match=url):
        Store(url, create=False)
    assert S3Client(url).list("") == []
    with pytest.raises(StoreError, match="no-such-bucket-here"):
        Store("s3://no-such-bucket-here/x")
    with pytest.raises(StoreError, match="no bucket"):
        Store("s3:///x")
    c = S3Client(url)
    c.put("zarr.json", json.dumps({"zarr_format": 3, "node_type": "group",
                                   "attributes": {"doughbuild_store_format": 99}}).encode())
    with pytest.raises(StoreError, match="store format 99"):
        Store(url)


def test_credentials_region_and_endpoint_come_from_aws_profiles(tmp_path):
    creds, conf = tmp_path / "credentials", tmp_path / "config"
    creds.write_text("[default]\naws_access_key_id = DEF\naws_secret_access_key = defsecret\n"
                     "[dev]\naws_access_key_id = DEV\naws_secret_access_key = devsecret\naws_session_token = tok\n")
    conf.write_text("[default]\nregion = eu-west-1\n[profile dev]\nregion = eu-central-1\nservices = lab\n"
                    "[services lab]\ns3 =\n  endpoint_url = http://minio.lab:9000\n")
    files = {"AWS_SHARED_CREDENTIALS_FILE": str(creds), "AWS_CONFIG_FILE": str(conf)}
    cfg, client = aws_settings({**files, "AWS_PROFILE": "dev"})
    assert cfg == {"access_key_id": "DEV", "secret_access_key": "devsecret", "session_token": "tok",
                   "region": "eu-central-1", "endpoint": "http://minio.lab:9000"} and client["allow_http"]
    cfg, client = aws_settings(files)
    assert cfg == {"access_key_id": "DEF", "secret_access_key": "defsecret", "region": "eu-west-1"}
    assert "allow_http" not in client
    # the environment wins over the files, as in every AWS tool (obstore reads it itself)
    cfg, client = aws_settings({**files, "AWS_PROFILE": "dev", "AWS_ACCESS_KEY_ID": "ENV", "AWS_REGION": "us-west-2",
                                "AWS_ENDPOINT_URL": "http://127.0.0.1:9"})
    assert cfg == {} and client["allow_http"]
    with pytest.raises(StoreError, match="'nope'"):
        aws_settings({**files, "AWS_PROFILE": "nope"})


def test_a_worker_process_opens_the_store_by_its_url_and_writes_directly(url):
    s = Store(url)
    p = python("""
        import sys, numpy as np
        from doughbuild.store import Store
        w = Store(sys.argv[1], create=False, load_logs=False)   # as run.py's workers reopen str(store.root)
        print(w.write_artifact("a", "k1", {"x": np.arange(5), "attrs": {"n": 5}}, {"stage": "a"}))
        print(w.read_artifact("a", "k0")["y"].tolist())
    """, url)
    s.write_artifact("a", "k0", {"y": np.arange(3)}, {})
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    digest, back = out.splitlines()
    assert s.has_artifact("a", "k1") and s.read_artifact("a", "k1")["x"].tolist() == [0, 1, 2, 3, 4]
    assert s.rehash("a", "k1") == digest and back == "[0, 1, 2]"


# --- the lease ---------------------------------------------------------------------------------

RACER = """
    import json, os, sys, time
    from pathlib import Path
    from doughbuild.lock import LockBusy
    from doughbuild.store_s3 import S3Lease, acquire_lease
    url, t1, i, sync, racers = sys.argv[1], float(sys.argv[2]), sys.argv[3], Path(sys.argv[4]), int(sys.argv[5])

    def wait_for(cond, what):
        deadline = time.time() + 60
        while not cond():
            assert time.time() < deadline, f"racer {i}: gave up waiting for {what}"
            time.sleep(0.05)

    lease = S3Lease(url, "build", ttl=1.0)
    time.sleep(max(0.0, t1 - time.time()))
    try:
        lease.acquire(wait=False)
    except LockBusy:
        print(json.dumps({"round": 1, "won": False}), flush=True)
        (sync / f"tried-{i}").touch()
    else:
        print(json.dumps({"round": 1, "won": True}), flush=True)
        (sync / f"tried-{i}").touch()
        # Alive (heartbeating) until every racer has tried, however slowly a loaded machine imports:
        # a dead holder on this host is taken over at once, which is not what round 1 tests.
        wait_for(lambda: len(list(sync.glob("tried-*"))) == racers, "the other racers")
        (sync / "died").write_text(repr(time.time()))
        os._exit(0)   # a build killed while it held the lease: never released, no more heartbeats
    wait_for(lambda: (sync / "died").exists() and (sync / "died").read_text(), "the holder to die")
    # the 1 s lease is expired by the server's clock at Last-Modified + ttl + 1 s (whole seconds)
    t2 = float((sync / "died").read_text()) + 3.5
    time.sleep(max(0.0, t2 - time.time()))
    # another machine each (so no pid check): only the expiry, by the server's clock, frees it
    got = acquire_lease(url, {"host": f"machine-{i}", "pid": os.getpid()}, ttl=30)
    print(json.dumps({"round": 2, "won": got is not None}), flush=True)
"""


def test_two_builds_racing_for_the_lease_from_processes_only_one_wins(url, tmp_path):
    Store(url)
    t1 = time.time() + 2.5  # after every racer has imported doughbuild, on a quiet machine
    racers = 4
    procs = [python(RACER, url, t1, i, tmp_path, racers) for i in range(racers)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        results += [json.loads(ln) for ln in out.splitlines()]
    first = [r["won"] for r in results if r["round"] == 1]
    second = [r["won"] for r in results if r["round"] == 2]
    assert sorted(first) == [False, False, False, True]
    assert sorted(second) == [False, False, True]  # the expired lease was taken over by exactly one
    assert read_lease(url).body["host"].startswith("machine-")


def test_renew_release_take_over_and_a_lost_lease(url):
    Store(url)
    a = acquire_lease(url, {"host": "a", "pid": 1}, ttl=0.5)
    assert a is not None and acquire_lease(url, {"host": "b", "pid": 2}, ttl=30) is None
    a2 = renew_lease(url, a)
    assert a2.etag != a.etag
    with pytest.raises(LeaseLost):
        renew_lease(url, a)  # an old version is not the lease any more
    assert release_lease(url, a2) and read_lease(url).free
    b = acquire_lease(url, {"host": "b", "pid": 2}, ttl=0.5)  # a released lease is free at once
    assert b is not None and not release_lease(url, a2)        # and the old holder cannot touch it
    time.sleep(2.2)  # b's lease expires by the server's clock
    c = acquire_lease(url, {"host": "c", "pid": 3}, ttl=30)
    assert c is not None and read_lease(url).body["host"] == "c"
    with pytest.raises(LeaseLost, match="taken over by c:3"):
        renew_lease(url, b)


def test_s3_lease_waits_reports_and_gives_up_like_the_local_one(url):
    from doughbuild.lock import LockBusy

    Store(url)
    first = S3Lease(url, "build", ttl=30)
    first.acquire()
    assert first.holder()["command"] == "build" and not first.is_stale(first.holder())
    said = []
    second = S3Lease(url, "gc", ttl=30)
    second.POLL_S = 0.2
    with pytest.raises(LockBusy, match="locked by build"):
        second.acquire(wait=False)
    with pytest.raises(LockBusy, match="gave up"):
        second.acquire(wait=True, say=said.append, timeout=0.5)
    assert len(said) == 1 and "waiting" in said[0]
    first.release()
    assert first.holder() is None
    second.acquire(wait=False)
    assert second.holder()["command"] == "gc"
    second.release()


def test_a_lease_whose_holder_died_on_this_host_is_taken_over_at_once(url):
    Store(url)
    p = python("""
        import os, sys
        from doughbuild.store_s3 import S3Lease
        S3Lease(sys.argv[1], "build", ttl=600).acquire()
        os._exit(0)   # killed while holding it
    """, url)
    assert p.wait(60) == 0, p.stderr.read()
    said = []
    lease = S3Lease(url, "build", ttl=600)
    lease.acquire(wait=False, say=said.append)  # not expired for 10 minutes, but its pid is gone
    assert len(said) == 1 and "no longer running" in said[0] and lease.holder()["pid"] == os.getpid()
    lease.release()


# --- a torn upload -----------------------------------------------------------------------------

WRITER = """
    import sys, numpy as np
    from doughbuild.store import Ref, Store
    s = Store(sys.argv[1], create=False)
    big = np.random.default_rng(0).random(6_000_000, dtype=np.float32)   # 24 MB: 6 chunks of 4 MB
    print("writing", flush=True)
    d = s.write_artifact("big", "k1", {"big": big, "small": np.arange(3)}, {})
    s.commit_ref(Ref(stage="big", partition="e1", key="k1", status="ok", digest=d))
    print("committed", flush=True)
"""


def test_a_put_cut_mid_way_never_becomes_visible(s3_server, url):  # noqa: F811
    s = Store(url)
    host, port = s3_server.endpoint.rsplit(":", 1)
    proxy = CuttingProxy(("127.0.0.1", int(port)), cut_after=8_000_000)  # mid-way through the chunks' PUTs
    try:
        p = python(WRITER, url, env={"AWS_ENDPOINT_URL": proxy.endpoint})
        assert proxy.cut.wait(60), p.stderr.read() if p.poll() is not None else "no cut"
        time.sleep(0.2)
        p.send_signal(signal.SIGKILL)  # and the writer dies with its retries
        out, _ = p.communicate(timeout=30)
    finally:
        proxy.close()
    assert "writing" in out and "committed" not in out
    for t in (s, Store(url, create=False)):
        assert not t.has_artifact("big", "k1") and t.object_keys("big") == set() and list(t.iter_objects()) == []
        assert t.refs == {}
        with pytest.raises(MissingArtifact):
            t.read_artifact("big", "k1")
    # what did arrive is whole objects only: each the size a complete write gives it
    big = np.random.default_rng(0).random(6_000_000, dtype=np.float32)
    from zarr.storage import MemoryStore

    arrays, _ = split_result({"big": big, "small": np.arange(3)})
    complete: dict = {}
    write_group(MemoryStore(complete), arrays, {})
    sizes = {n: len(b.to_bytes()) for n, b in complete.items() if n != "zarr.json"}
    arrived = {m["path"].split("objects/big/k1/", 1)[1]: m["size"] for m in s.artifacts.c.list("objects/big/k1")}
    assert arrived and all(sizes[n] == size for n, size in arrived.items() if n != "zarr.json"), (arrived, sizes)
    assert len([n for n in arrived if n.startswith("big/c/")]) < 6  # the cut stopped the upload
    # the killed writer's intent is there; clearing (past the grace) removes its leftovers
    assert len(s.artifacts.c.list("staging")) == 1
    assert s.clear_staging() == 0  # younger than the grace period: maybe a live writer
    assert s.artifacts.clear_staging(grace=0) == 1
    assert s.artifacts.c.list("staging") == [] and s.artifacts.c.list("objects/big/k1") == []
    d = s.write_artifact("big", "k1", {"big": big, "small": np.arange(3)}, {})  # the next build writes it whole
    assert s.has_artifact("big", "k1") and s.provenance("big", "k1")["doughbuild"]["output_digest"] == d


# --- verify -------------------------------------------------------------------------------------

def test_rehash_finds_a_flipped_byte_in_an_object_and_verify_marks_it_corrupt(url):
    s = Store(url)
    d = s.write_artifact("a", "k1", result(), {})
    d2 = s.write_artifact("a", "k2", {"x": np.arange(3)}, {})
    s.commit_ref(Ref(stage="a", partition="e1", key="k1", status="ok", digest=d))
    s.commit_ref(Ref(stage="a", partition="e2", key="k2", status="ok", digest=d2))
    c = s.artifacts.c
    chunk = "objects/a/k1/count/c/0"
    data = bytearray(c.get(chunk))
    data[len(data) // 2] ^= 0xFF
    c.put(chunk, bytes(data))
    t = Store(url)
    bad = []
    for (stage, part), ref in sorted(t.refs.items()):  # what `doughbuild verify` does
        try:
            problem = None if t.rehash(stage, ref.key) == ref.digest else "digest changed"
        except Exception as e:  # a damaged compressed chunk may not decode at all
            problem = f"unreadable: {e}"
        if problem:
            bad.append(part)
            t.commit_ref(ref.as_corrupt(problem))
    assert bad == ["e1"]
    back = Store(url).refs
    assert back[("a", "e1")].status == "corrupt" and back[("a", "e2")].status == "ok"


# --- gc ------------------------------------------------------------------------------------------

def test_gc_keeps_what_a_ref_names_and_what_is_younger_than_the_grace(url):
    s = Store(url)
    s.write_artifact("a", "old_dead", {"x": np.arange(1000)}, {})
    s.write_artifact("a", "live", {"x": np.arange(4)}, {})
    s.commit_ref(Ref(stage="a", partition="e1", key="live", status="ok"))
    c = s.artifacts.c
    c.put("staging/a/torn.0001", b"{}")  # a writer killed mid-upload, long ago
    c.put("objects/a/torn/x/c/0", b"partial")
    time.sleep(2.2)
    s.write_artifact("a", "young_dead", {"x": np.arange(5)}, {})  # a concurrent build may name it soon
    c.put("staging/a/busy.0002", b"{}")  # a live writer's
    c.put("objects/a/busy/x/c/0", b"partial")
    size = s.artifacts.size("a", "old_dead")

    assert gc(s, grace=1.5, dry_run=True) == {"would_remove": 1, "bytes": size, "kept_young": 1, "staging": 0}
    assert s.has_artifact("a", "old_dead")
    assert gc(s, grace=3600) == {"removed": 0, "bytes": 0, "kept_young": 2, "staging": 0}
    assert gc(s, grace=1.5) == {"removed": 1, "bytes": size, "kept_young": 1, "staging": 1}
    t = Store(url)
    assert sorted(t.iter_objects()) == [("a", "live"), ("a", "young_dead")]
    assert t.read_current("a", "e1")["x"].tolist() == [0, 1, 2, 3]
    assert [m["path"] for m in c.list("staging")] == ["staging/a/busy.0002"]
    assert c.list("objects/a/torn") == [] and len(c.list("objects/a/busy")) == 1
    assert gc(s, grace=1.5, select=lambda st, dead: []) == {"removed": 0, "bytes": 0, "kept_young": 1,
                                                             "staging": 0}


# --- the ref log: racing writers, snapshots, compaction ---------------------------------------

def test_racing_writers_never_overwrite_each_others_refs(url):
    Store(url)
    handles = [Store(url) for _ in range(4)]
    go = threading.Barrier(len(handles))

    def write(i, h):
        go.wait()
        for j in range(15):
            h.commit_ref(Ref(stage="a", partition=f"w{i}-{j}", key=f"k{i}-{j}", status="ok"))

    threads = [threading.Thread(target=write, args=(i, h)) for i, h in enumerate(handles)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    back = Store(url).refs
    assert len(back) == 60 and all(back[("a", f"w{i}-{j}")].key == f"k{i}-{j}" for i in range(4) for j in range(15))
    segs = [int(m["path"].rsplit("/", 1)[1]) for m in handles[0].log.c.list("log")]
    assert segs == list(range(1, len(segs) + 1)) and len(segs) >= 60  # one sequence, no gaps
    for h in handles:  # each handle notices the others' appends
        before = h.refs
        h.reload_if_changed()
        assert h.refs is not before and len(h.refs) == 60


def test_snapshots_bound_what_a_reader_reads(url, monkeypatch):
    monkeypatch.setattr(store_s3, "SNAPSHOT_EVERY", 5)
    s = Store(url)
    for i in range(12):
        s.commit_ref(Ref(stage="a", partition=f"e{i % 7}", key=f"k{i}", status="ok"))
    s.remember("p", {"v": 1})
    c = s.log.c
    assert [m["path"] for m in c.list("snap")] == ["snap/" + "10".zfill(20)]  # the older one was replaced
    t = Store(url)
    assert {k: r.key for k, r in t.refs.items()} == {k: r.key for k, r in s.refs.items()} and t.tables == {"p": {"v": 1}}
    assert len(t.log.lines()) == 7 + 3  # snapshot (7 refs) + 3 segments after it


def test_compaction_and_pruning_lose_no_append_of_a_writer_that_knew_an_older_log(url, monkeypatch):
    monkeypatch.setattr(store_s3, "REFRESH_AFTER_S", 0.5)
    a, b = Store(url), Store(url)
    a.commit_ref(Ref(stage="a", partition="e0", key="k0", status="ok"))
    b.reload()
    for i in range(1, 4):
        a.commit_ref(Ref(stage="a", partition=f"e{i}", key=f"k{i}", status="ok"))
    a.compact()
    time.sleep(1.1)
    assert a.log.prune(min_age=1.0) == 4  # every segment the snapshot covers, now old enough
    assert a.log.c.list("log") == []
    b.commit_ref(Ref(stage="a", partition="late", key="k9", status="ok"))  # b's knowledge is stale: it relists
    back = Store(url).refs
    assert {k[1] for k in back} == {"e0", "e1", "e2", "e3", "late"}


def test_unit_logs_round_trip(url):
    s = Store(url)
    assert s.get_log("a", "k1") is None
    s.put_log("a", "k1", "line 1\nline ✓\n")
    assert Store(url).get_log("a", "k1") == "line 1\nline ✓\n"


def test_compaction_keeps_what_another_writer_appended_meanwhile(url):
    a, b = Store(url), Store(url)
    a.commit_ref(Ref(stage="a", partition="e0", key="k0", status="ok"))
    a.remember("p-old", {"v": 0})
    b.reload()
    b.commit_ref(Ref(stage="a", partition="from-b", key="kb", status="ok"))  # a does not know this one
    a.commit_ref(Ref(stage="a", partition="e0", key="k1", status="ok"))
    a.compact()  # a snapshot of a's refs, as of the last segment a read
    back = Store(url)
    assert {k[1]: r.key for k, r in back.refs.items()} == {"e0": "k1", "from-b": "kb"}
    assert back.tables == {}  # p-old is named by no ref: compacted away


def test_the_engine_builds_on_s3_from_worker_processes_with_the_digests_of_a_local_build(engine_project, url):
    from doughbuild.executors import PoolExecutor, SyncExecutor
    from doughbuild.project import Project
    from doughbuild.run import build

    local = Project(engine_project)
    assert not build(local.planner(), SyncExecutor()).failed
    remote = Project(engine_project)
    remote.store = Store(url)  # as `store: s3://...` will open it (Project's statcache and lease stay local here)
    pool = PoolExecutor("processes", 2)  # spawned workers open str(store.root) and write to S3 themselves
    try:
        res = build(remote.planner(), pool)
    finally:
        pool.close()
    assert not res.failed and len(res.built) == len(local.store.refs)
    again = Store(url)
    assert {k: (r.key, r.digest) for k, r in again.refs.items()} == \
        {k: (r.key, r.digest) for k, r in local.store.refs.items()}
    remote.store = again
    assert all(d.status == "fresh" for d in remote.planner().plan())


# --- the engine on an S3 store, through the CLI ------------------------------------------------

def _cli(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, **kw)


def test_the_engine_builds_verifies_and_collects_on_an_s3_store(s3_server, tmp_path):  # noqa: F811
    from tests.conftest import write_engine_project

    p = write_engine_project(tmp_path / "proj")
    url = s3_server.url()
    local = write_engine_project(tmp_path / "local")
    ref = _cli("build", "-q", "--json", "-p", str(local))
    assert ref.returncode == 0, ref.stderr
    out = _cli("build", "-q", "--json", "-j", "2", "--scheduler", "processes", "--store", url, "-p", str(p))
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["built"] == 22
    assert not (tmp_path / "proj" / "artifacts" / "store.zarr").exists()  # nothing went to the local default
    s3 = Store(url, create=False)
    want = {k: r.digest for k, r in Store(tmp_path / "local" / "artifacts" / "store.zarr").refs.items()}
    assert {k: r.digest for k, r in s3.refs.items()} == want  # workers wrote to S3: bit-identical to local
    again = _cli("build", "-q", "--json", "--store", url, "-p", str(p))
    assert json.loads(again.stdout)["built"] == 0
    v = _cli("verify", "--json", "--store", url, "-p", str(p))
    assert v.returncode == 0 and json.loads(v.stdout)["corrupt"] == []
    _cli("build", "-q", "--store", url, "--set", "per_state.factor=2", "-p", str(p))
    g = _cli("gc", "--dry-run", "--json", "--store", url, "-p", str(p))
    assert g.returncode == 0, g.stderr
    assert json.loads(g.stdout)["would_remove"] == 0 and json.loads(g.stdout)["kept_young"] >= 9  # the grace period


# --- a lost lease stops the build ----------------------------------------------------------------

PAUSED_HOLDER = """
    import sys, time
    from doughbuild.store import Ref, Store
    from doughbuild.store_s3 import LeaseLost, S3Lease, fence_commits
    s = Store(sys.argv[1])
    lease = S3Lease(sys.argv[1], "build", ttl=3.0)
    fence_commits(s, lease)
    lease.acquire(wait=False)
    for i in range(400):
        print("start", i, time.time(), flush=True)
        try:
            s.commit_ref(Ref(stage="a", partition=f"e{i}", key=f"k{i}", status="ok"))
        except LeaseLost as e:
            print("lost", i, e, flush=True)
            sys.exit(3)
        print("committed", i, time.time(), flush=True)
        time.sleep(0.2)
"""


def test_a_build_paused_past_its_lease_commits_nothing_once_another_took_it(url):
    Store(url)
    p = python(PAUSED_HOLDER, url)
    while True:  # a few commits under the lease
        line = p.stdout.readline()
        assert line, p.stderr.read()
        if line.startswith("committed 2 "):
            break
    stopped = time.time()
    p.send_signal(signal.SIGSTOP)  # a laptop lid closed, a VM paused: no heartbeat either
    try:
        time.sleep(5.0)  # past ttl 3 s (+1 s of Last-Modified rounding) by the server's clock
        other = acquire_lease(url, {"host": "machine-x", "pid": 1}, ttl=600)
        assert other is not None  # expired: another machine takes it without asking
        taken = time.time()
    finally:
        p.send_signal(signal.SIGCONT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 3, err
    lost = [ln for ln in out.splitlines() if ln.startswith("lost")]
    assert len(lost) == 1 and "taken over by machine-x:1" in lost[0] and "stopped committing" in lost[0]
    # No commit starts once the lease is gone. One already past its lease check when the
    # process was paused may still land on resuming (the window README and store_s3 name).
    started = {int(ln.split()[1]): float(ln.split()[2]) for ln in out.splitlines() if ln.startswith("start")}
    late = [int(ln.split()[1]) for ln in out.splitlines() if ln.startswith("committed") and float(ln.split()[2]) > taken]
    assert len(late) <= 1 and all(started[i] < stopped for i in late), (late, started, stopped)
    n = int(lost[0].split()[1])
    assert sorted(k[1] for k in Store(url).refs) == sorted(f"e{i}" for i in range(n))  # every commit before, none after


def test_a_build_whose_lease_is_taken_over_stops_at_once_with_exit_3(s3_server, tmp_path):  # noqa: F811
    from tests.conftest import write_engine_project

    p = write_engine_project(tmp_path / "proj")
    url = s3_server.url()
    build = subprocess.Popen([sys.executable, "-m", "doughbuild.cli", "build", "-q", "-j", "2", "--scheduler",
                              "processes", "--set", "per_state.delay=20", "--store", url, "-p", str(p)], cwd=REPO,
                             env={**os.environ, "DOUGHBUILD_S3_LEASE_TTL": "3"}, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.time()
        while not (Store(url).refs if read_lease(url) else {}):  # the build holds the lease and committed a unit
            assert build.poll() is None and time.time() - t0 < 120, build.stderr.read() if build.poll() else "slow"
            time.sleep(0.2)
        # another host judges it dead (say, a pid namespace it cannot see) and takes it over; the
        # holder renews every second, so a renewal between our read and our take-over rightly beats
        # it (If-Match on a stale ETag): read again and retry
        for _ in range(20):
            held = read_lease(url)
            assert held.body["command"] == "build" and not held.free
            if acquire_lease(url, {"host": "machine-x", "pid": 7}, ttl=600, take_over=held) is not None:
                break
        else:
            raise AssertionError("the take-over lost to a renewal 20 times in a row")
        taken = time.time()
        out, err = build.communicate(timeout=60)
        stopped = time.time() - taken
    finally:
        if build.poll() is None:
            build.kill()
    assert build.returncode == 3, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "taken over by machine-x:7" in lines[0], err
    assert "stopped committing" in lines[0] and "Traceback" not in err
    assert stopped < 12, stopped  # the running units (20 s each) were not waited for
    refs = Store(url).refs
    assert not any(s == "per_state" for s, _ in refs) and read_lease(url).body["host"] == "machine-x"
