"""Recordings on object storage (doughbuild/sources_s3.py), on the session's SeaweedFS: s3://
source globs discovered like local ones, digested by their listing, fetched once per worker
into a bounded cache, and errors that name the URL."""

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from doughbuild.config import SpecError, load
from doughbuild.partitions import discover
from doughbuild.sources_s3 import ObjectCache, ObjectInfo, cache_bound, run_with_local_sources
from doughbuild.store import Store, StoreError
from doughbuild.store_s3 import S3Client
from tests.conftest import write_engine_project
from tests.support.s3 import s3_server  # noqa: F401  (the session's SeaweedFS)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "source-cache"
    monkeypatch.setenv("DOUGHBUILD_SOURCE_CACHE", str(d))
    monkeypatch.delenv("DOUGHBUILD_SOURCE_CACHE_GB", raising=False)
    return d


def upload(folder: Path, url: str) -> None:
    """Every file under folder to url/<its relative path>."""
    c = S3Client(url)
    c.put_many({str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()})


def s3_project(tmp_path: Path, s3_server, name: str = "proj") -> tuple[Path, Path, str]:  # noqa: F811
    """The engine project twice: local recordings (local/), and the same recordings on S3 with a
    pipeline whose glob is the s3:// URL (remote/, no rec/ folder)."""
    local = write_engine_project(tmp_path / f"{name}-local")
    url = s3_server.url()
    upload(tmp_path / f"{name}-local" / "rec", url + "/rec")
    remote = tmp_path / f"{name}-remote"
    remote.mkdir()
    text = local.read_text().replace('"rec/{session}/{episode}/*.bin"', f'"{url}/rec/{{session}}/{{episode}}/*.bin"')
    assert url in text
    (remote / "pipeline.yaml").write_text(text)
    return local, remote / "pipeline.yaml", url


def _cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *map(str, args)], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, cwd=REPO, timeout=300)


# --- discovery -----------------------------------------------------------------------------------

def test_an_s3_glob_finds_what_the_same_local_glob_finds(tmp_path, s3_server):  # noqa: F811
    tree = {"rec/s1/e1/pc1.bag": b"a", "rec/s1/e1/pc2.bag": b"bb", "rec/s1/e2/pc1.bag": b"c",
            "rec/s2/e3/pc1.bag": b"d", "rec/s2/e3/notes.txt": b"x",    # not *.bag
            "rec/s1/.hidden/pc1.bag": b"h", "rec/s1/e1/.pc3.bag": b"h",  # glob's * skips dot names
            "rec/s1/e4/deep/pc1.bag": b"z",                              # one segment too deep
            "cal/s1/cam.yaml": b"c1", "cal/s2/cam.yaml": b"c2", "cal/s2/sub/extra.yaml": b"e"}
    root = tmp_path / "local"
    for rel, data in tree.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)
    url = s3_server.url()
    upload(root, url)
    S3Client(url).put("rec/s1/e5/", b"")  # a console's folder marker is not a file
    yaml = ("sources:\n  rec: {{glob: \"{p}rec/{{session}}/{{episode}}/*.bag\"}}\n"
            "sessions:\n  inputs: {{cal: \"{p}cal/{{session}}/**/*.yaml\"}}\n"
            "stages:\n  read: {{function: \"tests.engine_stages:read\", partition: episode, inputs: {{files: source.rec}}}}\n"
            "pythonpath: [{repo}]\n")
    (root / "pipeline.yaml").write_text(yaml.format(p="", repo=REPO))
    (tmp_path / "remote.yaml").write_text(yaml.format(p=url + "/", repo=REPO))
    a, b = discover(load(root / "pipeline.yaml")), discover(load(tmp_path / "remote.yaml"))
    rel = lambda files, base: [f[len(base):] for f in files]  # noqa: E731
    assert {e: (ep.session, rel(ep.files["rec"], str(root) + "/")) for e, ep in a.episodes.items()} == \
        {e: (ep.session, rel(ep.files["rec"], url + "/")) for e, ep in b.episodes.items()} == \
        {"e1": ("s1", ["rec/s1/e1/pc1.bag", "rec/s1/e1/pc2.bag"]), "e2": ("s1", ["rec/s1/e2/pc1.bag"]),
         "e3": ("s2", ["rec/s2/e3/pc1.bag"])}
    assert {s: rel(v["cal"], str(root) + "/") for s, v in a.sessions.items()} == \
        {s: rel(v["cal"], url + "/") for s, v in b.sessions.items()} == \
        {"s1": ["cal/s1/cam.yaml"], "s2": ["cal/s2/cam.yaml", "cal/s2/sub/extra.yaml"]}
    assert a.objects == {} and sorted(b.objects) == sorted([f for ep in b.episodes.values() for f in ep.files["rec"]] +
                                                           [f for v in b.sessions.values() for f in v["cal"]])
    info = b.objects[url + "/rec/s1/e1/pc2.bag"]
    assert info.size == 2 and len(info.etag) == 32 and info.modified  # the listing's facts: its digest


def test_missing_bucket_no_match_and_a_wild_bucket_are_errors_naming_the_url_and_field(tmp_path, s3_server):  # noqa: F811
    url = s3_server.url()
    S3Client(url).put("rec/s1/e1/a.bin", b"x")
    cases = {"s3://no-such-bucket-zz/rec/{session}/{episode}/*.bin": "no such bucket",
             f"{url}/rec/{{session}}/{{episode}}/*.bag": f"matches no file under {url}/rec",
             "s3://lab-*/rec/{episode}/*.bin": "bucket name must be literal"}
    for i, (glob, why) in enumerate(cases.items()):
        p = tmp_path / f"p{i}.yaml"
        p.write_text(f'sources:\n  rec: {{glob: "{glob}"}}\nstages: {{}}\n')
        with pytest.raises(SpecError) as e:
            discover(load(p))
        assert why in str(e.value) and f"{p}:2" in str(e.value) and "sources.rec.glob" in str(e.value), str(e.value)
    out = _cli("status", "-p", tmp_path / "p0.yaml")  # through the CLI: one line, no traceback
    assert out.returncode == 2 and "Traceback" not in out.stderr and "no-such-bucket-zz" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1, out.stderr


# --- building from objects -------------------------------------------------------------------------

def test_a_build_from_s3_sources_matches_a_local_build_and_fetches_each_object_once(tmp_path, s3_server, cache):  # noqa: F811
    from doughbuild.project import Project, build_locked

    local, remote, url = s3_project(tmp_path, s3_server)
    want = _cli("build", "-q", "--json", "-p", local)
    assert want.returncode == 0, want.stderr
    # spawned workers (-j 2) download into the cache named by the environment
    out = _cli("build", "-q", "--json", "-j", "2", "--scheduler", "processes", "-p", remote)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["built"] == json.loads(want.stdout)["built"] == 22
    digests = lambda p: {k: r.digest for k, r in Store(p.parent / "artifacts" / "store.zarr").refs.items()}  # noqa: E731
    assert digests(remote) == digests(local)  # the same bytes made the same outputs
    cached = sorted(p.name for p in (cache / "objects").rglob("*") if p.is_file())
    assert cached == ["a.bin"] * 3 and sum(p.stat().st_size for p in (cache / "objects").rglob("*.bin")) == 9000
    # Fresh without reading a byte: the listing is the digest (the cache can be gone).
    shutil.rmtree(cache)
    proj = Project(remote)
    assert all(d.status == "fresh" for d in proj.plan())
    # One object changes: only its episode's units rebuild, and only it is downloaded.
    S3Client(url).put("rec/s1/e2/a.bin", bytes(range(200)) * 15)
    proj = Project(remote)
    stale = sorted((d.stage, d.partition) for d in proj.plan() if d.status != "fresh")
    assert ("read", "e2") in stale and not any(p.startswith(("e1", "e3")) for _, p in stale)
    why = next(d for d in proj.plan() if (d.stage, d.partition) == ("read", "e2")).reason.detail
    assert f"{url}/rec/s1/e2/a.bin changed" in why
    res, _ = build_locked(proj, 1, "sync", show_plan=False, progress=False)
    assert not res.failed and {d.partition for d in res.built if d.stage == "read"} == {"e2"}
    assert [p.parent.parent.name for p in (cache / "objects").rglob("a.bin")] == ["objects"]
    assert sum(p.stat().st_size for p in (cache / "objects").rglob("a.bin")) == 3000
    # The same bytes uploaded again: a new Last-Modified reruns `read`, whose unchanged output
    # stops the rebuild there (early cutoff).
    time.sleep(1.1)  # Last-Modified has whole seconds
    S3Client(url).put("rec/s1/e2/a.bin", bytes(range(200)) * 15)
    proj = Project(remote)
    res, cutoff = build_locked(proj, 1, "sync", show_plan=False, progress=False)
    assert [(d.stage, d.partition) for d in res.built] == [("read", "e2")] and cutoff > 0


def test_an_object_changed_after_planning_fails_its_unit_with_a_message(tmp_path, s3_server, cache):  # noqa: F811
    from doughbuild.project import Project
    from doughbuild.run import execute, make_task

    _, remote, url = s3_project(tmp_path, s3_server)
    proj = Project(remote)
    planner = proj.planner()
    d = next(d for d in planner.plan() if (d.stage, d.partition) == ("read", "e1"))
    task = make_task(planner, d)
    task["objects"] = {f: proj.parts.objects[f].as_dict() for f in d.loads["files"].files}
    S3Client(url).put("rec/s1/e1/a.bin", b"changed")  # after the plan named its ETag
    out = run_with_local_sources(execute, task)
    assert out["status"] == "failed" and "changed since the build planned" in out["error"]
    assert f"{url}/rec/s1/e1/a.bin" in out["error"] and not list((cache / "objects").rglob("a.bin"))


# --- the cache -------------------------------------------------------------------------------------

def _info(name: str, size: int = 100) -> ObjectInfo:
    return ObjectInfo(f"s3://b/x/{name}", f"{hash(name) & (2 ** 64 - 1):032x}", size, "2026-01-01T00:00:00+00:00")


def _fetch(log: list):
    def fetch(info, dest):
        log.append(info.name)
        Path(dest).write_bytes(b"x" * info.size)
    return fetch


def test_the_cache_evicts_least_recently_used_entries_but_never_a_pinned_one(tmp_path):
    c = ObjectCache(tmp_path / "c", bound=250)
    got: list = []
    a, b, d, e = (_info(n) for n in "abde")
    for info in (a, b):
        c.open([info], _fetch(got)).close()
    c.open([a], _fetch(got)).close()        # a used again: b is now the least recently used
    c.open([d], _fetch(got)).close()        # 300 > 250: b goes
    assert got == ["a", "b", "d"] and c.hits == 1
    assert sorted(p.name for p in c.objects.rglob("*") if p.is_file()) == ["a", "d"] and c.size() == 200
    with c.open([a], _fetch(got)) as pinned:  # a unit reads a ...
        assert Path(pinned.paths[a.url]).read_bytes() == b"x" * 100
        c.open([e], _fetch(got)).close()     # ... so d goes, not a
        c.open([b], _fetch(got)).close()     # and e, still not a
        assert sorted(p.name for p in c.objects.rglob("*") if p.is_file()) == ["a", "b"]
    assert got == ["a", "b", "d", "e", "b"]
    big = _info("big", 400)                  # bigger than the bound: everything unpinned goes
    with c.open([big], _fetch(got)):
        assert [p.name for p in c.objects.rglob("*") if p.is_file()] == ["big"]


def test_two_workers_wanting_one_object_download_it_once(tmp_path):
    got, started = [], threading.Event()

    def slow(info, dest):
        started.set()
        time.sleep(0.3)
        _fetch(got)(info, dest)

    a = _info("a")
    paths = []
    t = threading.Thread(target=lambda: paths.append(ObjectCache(tmp_path / "c", 10 ** 6).open([a], slow).paths))
    t.start()
    started.wait(5)
    paths.append(ObjectCache(tmp_path / "c", 10 ** 6).open([a], slow).paths)  # waits for the first, then finds it
    t.join()
    assert got == ["a"] and paths[0] == paths[1]


def test_a_failed_download_leaves_nothing_behind(tmp_path):
    c = ObjectCache(tmp_path / "c", 10 ** 6)

    def torn(info, dest):
        Path(dest).write_bytes(b"half")
        raise StoreError(f"{info.url}: download failed: connection reset")

    with pytest.raises(StoreError, match="connection reset"):
        c.open([_info("a")], torn)
    assert [p for p in c.objects.rglob("*") if p.is_file()] == []
    with c.open([_info("a")], _fetch([])) as p:  # and the next try makes it whole
        assert Path(p.paths[_info("a").url]).stat().st_size == 100


def test_the_cache_bound_comes_from_the_environment_and_bad_values_name_the_variable():
    assert cache_bound({}) == 50 * 10 ** 9 and cache_bound({"DOUGHBUILD_SOURCE_CACHE_GB": "0.5"}) == 5 * 10 ** 8
    for bad in ("-1", "0", "lots", "nan"):
        with pytest.raises(StoreError, match="DOUGHBUILD_SOURCE_CACHE_GB"):
            cache_bound({"DOUGHBUILD_SOURCE_CACHE_GB": bad})
