"""Executors: the local cluster's workers are set up as the process pool's are, and quiet."""

import os

from doughbuild.executors import LOCAL_CLUSTER_CONFIG, Starting, make_executor


def _worker_settings(_):
    import dask

    return (os.environ.get("MALLOC_TRIM_THRESHOLD_"), dask.config.get("distributed.worker.profile.enabled"),
            dask.config.get("distributed.admin.tick.interval"),
            dask.config.get("distributed.worker.memory.monitor-interval"))


def test_local_cluster_workers_run_without_dasks_profiler_malloc_trim_and_frequent_wakeups():
    ex = Starting(lambda: make_executor("local-cluster:2", 2)).get()
    try:
        assert ex.slots == 4   # one running and one queued per worker
        fut = ex.submit(_worker_settings, {"stage": "probe", "key": "k"}, 0)
        assert ex.wait({fut}) == {fut}
        assert ex.result(fut) == (None, False, "1s", "1s")
        assert ex.client.run_on_scheduler(lambda dask_scheduler: "stealing" in dask_scheduler.extensions) is False
    finally:
        ex.close()
    assert LOCAL_CLUSTER_CONFIG["distributed.scheduler.work-stealing"] is False


def _worker_process(_):
    import sys
    import threading

    native = len(os.listdir("/proc/self/task")) - threading.active_count()
    return os.getppid(), native, "doughbuild.store" in sys.modules


def _run_all(ex, fn, keys, **task) -> dict:
    """fn on the executor once per key, waited for as the runner waits: key -> its result, or
    the exception it raised."""
    futs = {ex.submit(fn, {"stage": "probe", "key": k, **task}, 0): k for k in keys}
    pending, out = set(futs), {}
    while pending:
        for fut in ex.wait(pending):
            pending.discard(fut)
            try:
                out[futs[fut]] = ex.result(fut)
            except Exception as e:
                out[futs[fut]] = e
    return out


def test_local_cluster_workers_are_forked_from_a_server_that_loaded_numpy_single_threaded():
    ex = Starting(lambda: make_executor("local-cluster:2", 2)).get()
    try:
        for parent, native, store in _run_all(ex, _worker_process, ("k0", "k1")).values():
            assert parent != os.getpid()   # a spawned worker's parent is this process (its nanny's)
            assert native == 0             # threads Python did not start: OpenBLAS's, had it 2 cores
            assert store                   # the runner's modules came with the fork
    finally:
        ex.close()


def _unit(task):
    if task["key"] == "bad":
        raise ValueError("a task's own error")
    return {"key": task["key"], "partitions": ["s1", "s2"]}


def test_local_cluster_results_arrive_as_events_without_a_gather(monkeypatch):
    from distributed import Client

    gathered = []
    real = Client._gather

    async def gather(self, futures, *args, **kwargs):  # every fetch of a result goes through it
        gathered.extend(f.key for f in futures)
        return await real(self, futures, *args, **kwargs)

    monkeypatch.setattr(Client, "_gather", gather)
    ex = Starting(lambda: make_executor("local-cluster:2", 2)).get()
    try:
        results = _run_all(ex, _unit, ("a", "b", "c", "bad"))
        error = results.pop("bad")
        assert isinstance(error, ValueError) and str(error) == "a task's own error"
        assert results == {"a": {"key": "a", "partitions": ["s1", "s2"]}, "b": {"key": "b", "partitions": ["s1", "s2"]},
                           "c": {"key": "c", "partitions": ["s1", "s2"]}}
        assert gathered == []   # a failed task's error comes with its end
        assert not ex._sent
    finally:
        ex.close()


def test_starting_hands_on_what_making_the_executor_raised():
    def fail():
        raise ValueError("no cluster")

    s = Starting(fail)
    try:
        s.get()
    except ValueError as e:
        assert str(e) == "no cluster"
    else:
        raise AssertionError("get() did not raise")
    s.discard()  # nothing was made: nothing to close


def _stage_module(root, name: str, answer: str, extra: str = "") -> None:
    """A stage module that notes the pid of every process that imports it."""
    (root / f"{name}.py").write_text(
        "import os\n"
        f"with open({str(root / (name + '.imports'))!r}, 'a') as f:\n"
        "    f.write(f'{os.getpid()}\\n')\n"
        f"{extra}\n"
        "def unit(task):\n"
        f"    return os.getpid(), os.getppid(), {answer!r}\n")


def _in_module(task):
    import importlib

    return importlib.import_module(task["module"]).unit(task)


def test_local_cluster_workers_start_with_the_builds_stage_modules_and_never_a_stale_copy(tmp_path, monkeypatch):
    import sys

    monkeypatch.syspath_prepend(str(tmp_path))
    _stage_module(tmp_path, "fs_stage_a", "first")
    ex = Starting(lambda: make_executor("local-cluster:2", 2, ["fs_stage_a"])).get()
    try:
        results = _run_all(ex, _in_module, ("k0", "k1"), module="fs_stage_a")
    finally:
        ex.close()
    imported = (tmp_path / "fs_stage_a.imports").read_text().split()
    assert len(imported) == 1               # once, by the server: not by each worker
    for pid, parent, answer in results.values():
        assert answer == "first" and str(parent) == imported[0] and str(pid) not in imported
    # The module is edited: the next cluster's workers run the new code, not the server's copy
    _stage_module(tmp_path, "fs_stage_a", "second")
    ex = Starting(lambda: make_executor("local-cluster:2", 2, ["fs_stage_a"])).get()
    try:
        answers = {answer for _, _, answer in _run_all(ex, _in_module, ("k0", "k1"), module="fs_stage_a").values()}
    finally:
        ex.close()
    assert answers == {"second"}
    assert "fs_stage_a" not in sys.modules   # this process (the client) never imported it


def test_a_stage_module_that_cannot_import_is_left_to_its_unit(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(tmp_path))
    _stage_module(tmp_path, "fs_stage_bad", "never", extra="raise RuntimeError('broken at import')")
    ex = Starting(lambda: make_executor("local-cluster:2", 2, ["fs_stage_bad", "no_such_module_here"])).get()
    try:
        error = _run_all(ex, _in_module, ("k0",), module="fs_stage_bad")["k0"]
    finally:
        ex.close()
    assert isinstance(error, RuntimeError) and str(error) == "broken at import"   # the unit's own error


def _server_pid():
    from multiprocessing import forkserver

    return getattr(forkserver._forkserver, "_forkserver_pid", None)


def test_a_forkserver_started_before_the_cluster_is_the_one_its_workers_fork_from(tmp_path, monkeypatch):
    from doughbuild.executors import start_forkserver

    monkeypatch.syspath_prepend(str(tmp_path))
    _stage_module(tmp_path, "fs_stage_early", "early")
    assert start_forkserver("processes", 2, ["fs_stage_early"]) is None  # only a local cluster has one
    started = start_forkserver("local-cluster:2", 2, ["fs_stage_early"])
    early = _server_pid()
    assert started is not None and early is not None
    assert "DOUGHBUILD_FORKSERVER_IMPORTS" not in os.environ  # handed to the server only
    ex = Starting(lambda: make_executor("local-cluster:2", 2, ["fs_stage_early"], started)).get()
    try:
        results = _run_all(ex, _in_module, ("k0", "k1"), module="fs_stage_early")
        parents = {parent for parent, _, _ in _run_all(ex, _worker_process, ("k2", "k3")).values()}
    finally:
        ex.close()
    assert parents == {early} and {answer for _, _, answer in results.values()} == {"early"}
    assert (tmp_path / "fs_stage_early.imports").read_text().split() == [str(early)]  # once, by that server
    assert _server_pid() is None  # stopped with the cluster


def test_a_forkserver_started_with_another_environment_is_replaced():
    from doughbuild.executors import start_forkserver

    started = start_forkserver("local-cluster:2", 2)
    early = _server_pid()
    ex = Starting(lambda: make_executor("local-cluster:2", 2, (), {**started, "OMP_NUM_THREADS": "7"})).get()
    try:
        parents = {parent for parent, _, _ in _run_all(ex, _worker_process, ("k0", "k1")).values()}
    finally:
        ex.close()
    assert early not in parents and len(parents) == 1
