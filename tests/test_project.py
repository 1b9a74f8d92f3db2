"""project.build_locked: a slow executor (a dask cluster) starts beside the plan's imports,
and only when the plan imports stage code new to the store."""

import threading

import doughbuild.project as project
from doughbuild.executors import SyncExecutor
from doughbuild.project import Project, build_locked

from tests.conftest import write_engine_project


def test_a_slow_executor_starts_during_a_cold_plan_and_not_for_a_no_op(tmp_path, monkeypatch):
    made, closed = [], []

    class Counting(SyncExecutor):
        def close(self, now=False):
            closed.append(threading.current_thread().name)

    def executor(self, scheduler, jobs, stages=(), forkserver=None):
        made.append((threading.current_thread().name, list(stages)))
        return Counting()

    monkeypatch.setattr(project, "starts_slowly", lambda scheduler, jobs: True)
    monkeypatch.setattr(Project, "executor", executor)
    path = write_engine_project(tmp_path)
    res, _ = build_locked(Project(path), 2, "local-cluster:2", show_plan=False, progress=False)
    assert res.built and not res.failed
    # made in the background thread while the plan imported the stages (all of them new to this
    # store: the modules its workers start with), and closed after the build
    assert made == [("doughbuild-executor", ["read", "per_state", "quantize", "gather"])] and len(closed) == 1
    res, _ = build_locked(Project(path), 2, "local-cluster:2", show_plan=False, progress=False)
    assert not res.built and res.fresh  # a no-op: its plan imported nothing, so nothing started
    assert len(made) == 1
    # known code, a changed parameter: made after the plan, for the stages it found stale
    res, _ = build_locked(Project(path, None, ["quantize.factor=3"]), 2, "local-cluster:2", show_plan=False,
                          progress=False)
    assert res.built and made[1] == ("MainThread", ["quantize", "gather"])


def test_an_executor_started_for_nothing_is_closed(tmp_path, monkeypatch):
    """The stage code is new to this store, but every unit is fresh (another machine's stat cache)."""
    closed = []

    class Counting(SyncExecutor):
        def close(self, now=False):
            closed.append(now)

    path = write_engine_project(tmp_path)
    build_locked(Project(path), 1, "sync", show_plan=False, progress=False)
    (path.parent / "artifacts" / "store.zarr" / "statcache.json").unlink()
    monkeypatch.setattr(project, "starts_slowly", lambda scheduler, jobs: True)
    monkeypatch.setattr(Project, "executor", lambda self, scheduler, jobs, stages=(), forkserver=None: Counting())
    res, _ = build_locked(Project(path), 2, "local-cluster:2", show_plan=False, progress=False)
    assert not res.built and closed == [False]
