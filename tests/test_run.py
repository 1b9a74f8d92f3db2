"""The runner under faults: kill -9 at random points, two concurrent builds, schedulers."""

import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from doughbuild.store import Store
from tests.conftest import write_engine_project
from tests.support.build import run


def cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "doughbuild.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_kill9_at_random_points_then_rebuild_is_clean(tmp_path):
    p = write_engine_project(tmp_path, episodes=("e1", "e2"),
                             extra="")
    p.write_text(p.read_text().replace("inputs: {read: read}", "inputs: {read: read}\n    params: {delay: 0.15}"))
    rng = random.Random(0)
    for trial in range(4):
        proc = cli("build", "-q", "-p", str(p), "--set", f"per_state.factor={trial + 2}")
        time.sleep(rng.uniform(0.8, 2.5))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        done = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-p", str(p),
                               "--set", f"per_state.factor={trial + 2}"], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        v = subprocess.run([sys.executable, "-m", "doughbuild.cli", "verify", "--json", "-p", str(p)],
                           capture_output=True, text=True)
        assert v.returncode == 0 and json.loads(v.stdout)["corrupt"] == [], v.stdout + v.stderr
        staging = tmp_path / "artifacts" / "store.zarr" / "staging"
        assert not any(staging.iterdir())


def test_second_build_waits_or_fails_with_no_wait(tmp_path):
    p = write_engine_project(tmp_path, episodes=("e1",))
    p.write_text(p.read_text().replace("inputs: {read: read}", "inputs: {read: read}\n    params: {delay: 0.7}"))
    first = cli("build", "-q", "-p", str(p))
    lock = tmp_path / "artifacts" / "store.zarr" / "lock.json"
    for _ in range(100):
        if lock.exists():
            break
        time.sleep(0.05)
    second = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--no-wait", "-p", str(p)],
                            capture_output=True, text=True)
    assert second.returncode == 3 and "locked by build" in second.stderr
    waiting = cli("build", "-q", "--json", "-p", str(p))
    out, errs = waiting.communicate(timeout=60)
    assert first.wait(timeout=60) == 0
    assert waiting.returncode == 0 and "waiting for it" in errs
    assert json.loads(out)["built"] == 0  # everything was built by the first; the second found it fresh


def test_stale_lease_of_a_dead_process_is_taken_over(engine_project):
    run(engine_project)
    lock = engine_project.parent / "artifacts" / "store.zarr" / "lock.json"
    lock.write_text(json.dumps({"host": os.uname().nodename, "pid": 999999, "expires": time.time() + 600}))
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--no-wait", "-p",
                          str(engine_project)], capture_output=True, text=True)
    assert out.returncode == 0 and "stale lease" in out.stderr


def _published(path):
    s = Store(path.parent / "artifacts" / "store.zarr")
    ref = s.refs[("gather", "all")]
    return s.read_artifact("gather", ref.key)


def test_threads_and_processes_give_identical_artifacts(tmp_path):
    a = write_engine_project(tmp_path / "a")
    b = write_engine_project(tmp_path / "b")
    run(a)
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-j", "2",
                          "--scheduler", "processes", "-p", str(b)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["built"] == 22
    x, y = _published(a), _published(b)
    assert np.array_equal(x["totals"], y["totals"]) and list(x["names"]) == list(y["names"])
    sa = Store(tmp_path / "a" / "artifacts" / "store.zarr")
    sb = Store(tmp_path / "b" / "artifacts" / "store.zarr")
    assert {k: r.digest for k, r in sa.refs.items()} == {k: r.digest for k, r in sb.refs.items()}


@pytest.mark.parametrize("scheduler, says", [("processes", "worker lost (3 times, the last time alone): "),
                                             ("local-cluster:2", "worker lost (2 times, the last time alone): ")])
def test_a_worker_that_dies_fails_only_its_unit(engine_project, scheduler, says):
    """A process-pool worker that dies breaks the pool and every unit it held: the build
    goes on in a fresh pool, runs the lost units again each alone, and fails only the unit
    that kills its worker, with a message, not a traceback. On a cluster, dask retries the
    task on other workers, and the units that died with it run once more alone."""
    env = dict(os.environ, ENGINE_DIE_ON="e1/1")
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-j", "2",
                          "--scheduler", scheduler, "-p", str(engine_project)], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 1, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    j = json.loads(out.stdout)
    assert [(f["stage"], f["partition"]) for f in j["failures"]] == [("per_state", "e1/1")]
    assert "its process died while running this unit" in j["failures"][0]["error"]
    assert says in j["failures"][0]["error"]
    s = Store(engine_project.parent / "artifacts" / "store.zarr")
    states = {p: r.status for (stage, p), r in s.refs.items() if stage == "per_state"}
    assert states.pop("e1/1") == "failed" and states and set(states.values()) == {"ok"}
    again = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-p",
                            str(engine_project)], capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and json.loads(again.stdout)["failed"] == 0, again.stderr


def test_workers_that_always_die_fail_the_units_left_without_a_pool_each(engine_project):
    """Every unit of a stage kills its worker (as a broken environment would): after
    run.LOST_IN_A_ROW deaths in a row the units left fail at once, each saying why."""
    from doughbuild.run import LOST_IN_A_ROW

    env = dict(os.environ, ENGINE_DIE_ON="*")
    t = time.time()
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-j", "2",
                          "--scheduler", "processes", "-p", str(engine_project)], capture_output=True, text=True,
                         env=env, timeout=300)
    assert out.returncode == 1 and "Traceback" not in out.stderr, out.stderr
    j = json.loads(out.stdout)
    errors = [f["error"] for f in j["failures"]]
    states = [f for f in j["failures"] if f["stage"] == "per_state"]
    assert len(states) == 9 and {f["stage"] for f in j["failures"]} <= {"per_state", "gather"}
    assert all(f"the workers died {LOST_IN_A_ROW} times in a row" in e for e in errors[-2:])
    assert j["built"] == 3  # the reads
    assert time.time() - t < 120


def test_build_exit_code_and_json_on_failure(engine_project):
    out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-p", str(engine_project),
                          "--set", "read.fail_on=e1"], capture_output=True, text=True)
    assert out.returncode == 1
    j = json.loads(out.stdout)
    assert j["failed"] == 1 and j["failures"][0] == {"stage": "read", "partition": "e1",
                                                     "error": "episode e1: injected failure"}
    assert "Traceback" not in out.stderr


def test_local_cluster_and_threads_match_the_one_process_build(tmp_path):
    ref = write_engine_project(tmp_path / "ref")
    run(ref)
    want = {k: r.digest for k, r in Store(tmp_path / "ref" / "artifacts" / "store.zarr").refs.items()}
    for name, sched in (("lc", "local-cluster:2"), ("th", "threads")):
        p = write_engine_project(tmp_path / name)
        out = subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "-j", "2",
                              "--scheduler", sched, "-p", str(p)], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        got = {k: r.digest for k, r in Store(tmp_path / name / "artifacts" / "store.zarr").refs.items()}
        assert got == want, sched


def doughbuild(*args, **kw):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", *args], capture_output=True, text=True, **kw)


def test_bad_scheduler_or_jobs_fail_before_any_work(engine_project):
    for args, msg in ((["--scheduler", "foo"], "--scheduler 'foo': expected threads, processes"),
                      (["-j", "0"], "--jobs 0: expected 1 or more"), (["-j", "-3"], "--jobs -3: expected 1 or more"),
                      (["--scheduler", "local-cluster:x"], "expected local-cluster:N")):
        out = doughbuild("build", *args, "-p", str(engine_project))
        assert out.returncode == 2 and msg in out.stderr and "Traceback" not in out.stderr, (args, out.stderr)
    assert not (engine_project.parent / "artifacts").exists()  # nothing was planned, let alone built


def test_an_unreachable_scheduler_fails_fast_naming_it(engine_project):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = time.time()
    out = doughbuild("build", "-q", "--scheduler", f"tcp://127.0.0.1:{port}", "-p", str(engine_project), timeout=60)
    assert out.returncode == 2 and f"tcp://127.0.0.1:{port}" in out.stderr and "Traceback" not in out.stderr
    assert time.time() - t < 10 + 5  # 10 s, plus the interpreter's start on a loaded machine


def _children(pid: int) -> set[int]:
    """Every live descendant of pid (from /proc)."""
    parent = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    parent[int(d)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except OSError:
                pass
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out.update(kids)
        todo += kids
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


# The pool's 2 spawned workers and its resource tracker; the cluster's 2 workers, the forkserver
# they are forked from, and the tracker.
@pytest.mark.parametrize("scheduler, processes", [("processes", 2), ("local-cluster:2", 4)])
def test_kill9_of_the_client_leaves_no_worker_behind(engine_project, scheduler, processes):
    engine_project.write_text(engine_project.read_text().replace(
        "inputs: {read: read}", "inputs: {read: read}\n    params: {delay: 2.0}"))
    proc = cli("build", "-q", "-j", "2", "--scheduler", scheduler, "-p", str(engine_project))
    workers: set[int] = set()
    for _ in range(300):
        workers = _children(proc.pid)
        if len(workers) >= processes:
            break
        time.sleep(0.1)
    assert len(workers) >= processes, "the build started no workers"
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)], "workers outlived the killed client"


@pytest.mark.parametrize("scheduler", ["processes", "local-cluster:2"])
def test_ctrl_c_prints_one_line_and_a_rerun_continues(engine_project, scheduler):
    engine_project.write_text(engine_project.read_text().replace(
        "inputs: {read: read}", "inputs: {read: read}\n    params: {delay: 1.0}"))
    # its own process group, as a terminal's foreground job; and SIGINT at its default, as in a
    # terminal (a shell's background job, e.g. `.ci/run &`, hands its children SIGINT ignored)
    proc = cli("build", "-q", "-j", "2", "--scheduler", scheduler, "-p", str(engine_project),
               start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    log = engine_project.parent / "artifacts" / "store.zarr" / "refs.log"
    for _ in range(600):  # until a few units are committed (the three reads, then states)
        if log.exists() and log.read_text().count("\n") >= 4:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the build ended before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the client and its workers
    t = time.time()
    out, errs = proc.communicate(timeout=60)
    assert proc.returncode == 130, errs
    assert time.time() - t < 3, "a worker running a unit held the exit up"  # units take 1 s
    lines = [l for l in errs.splitlines() if l.strip()]
    assert len(lines) == 1 and "Traceback" not in errs, errs
    committed = int(lines[0].split("interrupted: ")[1].split()[0])
    assert committed >= 1 and "run the command again to continue" in lines[0]
    again = doughbuild("build", "-q", "--json", "-p", str(engine_project))
    j = json.loads(again.stdout)
    assert again.returncode == 0 and j["built"] + j["restored"] == 22 - committed, (committed, j)


def test_short_units_go_to_the_workers_in_batches_and_build_the_same(tmp_path, monkeypatch):
    import doughbuild.run as runner
    from doughbuild.executors import PoolExecutor, SyncExecutor
    from doughbuild.project import Project

    episodes = tuple(f"e{i}" for i in range(8))
    sizes: list[int] = []
    real = runner.execute_batch
    monkeypatch.setattr(runner, "execute_batch", lambda task: sizes.append(len(task["batch"])) or real(task))
    results = []
    for name, ex in (("pool", PoolExecutor("threads", 2)), ("one", SyncExecutor())):
        proj = Project(write_engine_project(tmp_path / name, episodes=episodes))
        try:
            res = runner.build(proj.planner(), ex)
        finally:
            ex.close()
        assert not res.failed and len(res.built) == 8 + 24 + 24 + 1
        results.append({k: (r.key, r.digest) for k, r in proj.store.refs.items()})
    assert max(sizes) > 1  # milliseconds units: after the first of a stage, they travel together
    assert results[0] == results[1]  # and each one is committed as it was built alone
