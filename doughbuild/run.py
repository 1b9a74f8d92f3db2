"""The runner: executes a plan wave by wave on a dask scheduler.

Each (stage, partition) unit is one task. Workers load their inputs from the store, call
the stage function, and write the artifact themselves (staging + rename); only a small
result record comes back, and the client appends the ref. One unit's failure is recorded
with its message; units downstream of it are skipped; everything else builds.
"""

from __future__ import annotations

import os
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable, Protocol

from .config import UsageError
from .keys import seed_from
from .plan import Decision, Planner
from .stageapi import add_pythonpath, describe
from .store import Ref, Store


# --- the task, as a worker sees it --------------------------------------------------------

def make_task(planner: Planner, d: Decision) -> dict:
    info = planner.stages[d.stage]
    return {"stage": d.stage, "partition": d.partition, "key": d.key, "function": info.fn_ref,
            "params": d.params, "loads": d.loads, "scope": d.scope.as_dict(), "store": str(planner.store.root),
            "seed": seed_from(d.partition, d.inputs),
            "pythonpath": [p for p in sys.path if p and os.path.isdir(p)][:16],
            "provenance": {"stage": d.stage, "partition": d.partition, "key": d.key, "params": d.params,
                           "code_digest": d.code, "input_digests": d.inputs,
                           "input_keys": {a: v.keys() for a, v in d.loads.items()},
                           "overrides": d.overrides}}


def execute(task: dict) -> dict:
    """Run one unit. Never raises for a stage failure: the failure is the result."""
    t0 = time.time()
    out = {"stage": task["stage"], "partition": task["partition"], "key": task["key"]}
    try:
        add_pythonpath(reversed(task["pythonpath"]))
        store = Store(task["store"], create=False, load_logs=False)
        desc = describe(task["function"])
        kwargs, excluded = {}, {}
        for arg, load in task["loads"].items():
            if load.kind == "files":
                kwargs[arg] = list(load.files)
            elif load.kind == "artifact":
                (stage, key), = load.artifacts.values()
                kwargs[arg] = _read(store, stage, key, load.view)
            else:
                kwargs[arg] = {n: _read(store, s, k, load.view) for n, (s, k) in load.artifacts.items()}
                excluded[arg] = dict(load.excluded)
        if desc.params_model is not None:
            kwargs["params"] = desc.params_model.model_validate(task["params"])
        if desc.wants_partition:
            kwargs["partition"] = dict(task["scope"])
        if desc.wants_seed:
            kwargs["seed"] = task["seed"]
        if desc.wants_excluded:
            kwargs["excluded"] = excluded
        result = desc.func(**kwargs)
        t1 = time.time()
        attrs = result.get("attrs", {}) if isinstance(result, dict) else {}
        parts = attrs.get("partitions") if isinstance(attrs, dict) else None
        prov = dict(task["provenance"], started=t0, ended=t1, seconds=round(t1 - t0, 6))
        digest, views = store.write(task["stage"], task["key"], result, prov)
        flags = attrs.get("flags") if isinstance(attrs, dict) else None
        out.update(status="ok", digest=digest, views=views, seconds=time.time() - t0,
                   partitions=[str(p) for p in parts] if parts is not None else None,
                   flags=len(flags) if isinstance(flags, list) else None)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # a stage may fail in any way; the build goes on
        out.update(status="failed", error=format_error(e), seconds=time.time() - t0)
    return out


def _read(store: Store, stage: str, key: str, view: str) -> dict:
    """One input as the stage sees it: the whole artifact, its attrs only, or its arrays only
    (with empty attrs, so a stage may still ask for them)."""
    if view == "attrs":
        return {"attrs": dict(store.provenance(stage, key).get("metrics", {}))}
    art = store.read_artifact(stage, key)
    if view == "arrays":
        art["attrs"] = {}
    return art


def format_error(e: BaseException) -> str:
    from .stage import StageError
    from .store import StoreError

    if isinstance(e, StageError):
        return str(e)
    if isinstance(e, StoreError):
        return f"store: {e}"
    tb = traceback.extract_tb(e.__traceback__)
    where = f" (at {os.path.basename(tb[-1].filename)}:{tb[-1].lineno} in {tb[-1].name})" if tb else ""
    return f"{type(e).__name__}: {e}{where}"


# --- executors ----------------------------------------------------------------------------

class Executor(Protocol):
    def run(self, tasks: list[dict], on_done: Callable[[dict, dict], None]) -> None: ...
    def close(self) -> None: ...


class SyncExecutor:
    """In-process, one at a time (--jobs 1, and unit tests)."""

    def run(self, tasks, on_done):
        for t in tasks:
            on_done(t, execute(t))

    def close(self):
        pass


class DaskLocalExecutor:
    """dask's threaded or multiprocessing scheduler. Process pools use spawn: Open3D's
    OpenMP deadlocks in forked children once the parent has used it."""

    def __init__(self, kind: str, jobs: int):
        self.kind, self.jobs = kind, jobs
        self.pool = None
        if kind == "processes":
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            from .workerenv import limit_threads, threads_per_worker

            self.pool = ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=limit_threads, initargs=(threads_per_worker(jobs),))

    def run(self, tasks, on_done):
        from dask.callbacks import Callback

        if not tasks:
            return
        by_key = {f"unit-{i}": t for i, t in enumerate(tasks)}

        class _Commit(Callback):
            def _posttask(self, key, result, dsk, state, worker_id):
                if key in by_key:
                    on_done(by_key[key], result)

        graph = {k: (execute, t) for k, t in by_key.items()}
        kw = {"num_workers": self.jobs}
        if self.pool is not None:
            kw["pool"] = self.pool
        with _Commit():
            if self.kind == "threads":
                from dask.threaded import get
            else:
                from dask.multiprocessing import get
            get(graph, list(by_key), **kw)

    def close(self):
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


class DistributedExecutor:
    """dask.distributed: an existing scheduler (tcp://HOST:PORT) or local-cluster:N."""

    def __init__(self, address: str, jobs: int):
        from distributed import Client, LocalCluster

        self.cluster = None
        if address.startswith("local-cluster"):
            n = int(address.split(":", 1)[1]) if ":" in address else jobs
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                        dashboard_address=None)
            self.client = Client(self.cluster)
        else:
            self.client = Client(address, timeout="20s")

    def run(self, tasks, on_done):
        from distributed import as_completed

        if not tasks:
            return
        keys = [f"{t['stage']}-{t['key']}" for t in tasks]
        futs = self.client.map(execute, tasks, key=keys, pure=False, retries=2)
        by_key = dict(zip(keys, tasks))
        for fut, res in as_completed(futs, with_results=True):
            on_done(by_key[fut.key], res)

    def close(self):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def make_executor(scheduler: str, jobs: int) -> Executor:
    if scheduler in ("sync", "synchronous") or (scheduler in ("threads", "processes") and jobs <= 1):
        return SyncExecutor()  # one job: run in this process, no pool to start
    if scheduler in ("threads", "processes"):
        return DaskLocalExecutor(scheduler, jobs)
    if scheduler.startswith(("tcp://", "tls://", "local-cluster")):
        return DistributedExecutor(scheduler, jobs)
    raise UsageError(f"--scheduler '{scheduler}': expected threads, processes, local-cluster:N or tcp://HOST:PORT")


# --- the build loop -----------------------------------------------------------------------

@dataclass
class BuildResult:
    built: list[Decision] = field(default_factory=list)
    restored: list[Decision] = field(default_factory=list)
    failed: list[tuple[Decision, str]] = field(default_factory=list)
    skipped: list[Decision] = field(default_factory=list)
    fresh: int = 0
    seconds: float = 0.0

    def to_json(self) -> dict:
        return {"built": len(self.built), "restored": len(self.restored), "failed": len(self.failed),
                "skipped": len(self.skipped), "fresh": self.fresh, "seconds": round(self.seconds, 3),
                "failures": [{"stage": d.stage, "partition": d.partition, "error": err} for d, err in self.failed]}


class Reporter:
    """What the runner tells the outside world; the CLI renders it with rich."""

    def stage_started(self, stage: str, todo: int, total: int) -> None: ...
    def unit_done(self, d: Decision, result: dict) -> None: ...
    def close(self) -> None: ...


def build(planner: Planner, executor: Executor, reporter: Reporter | None = None) -> BuildResult:
    """Plan and run wave by wave (Pipeline.levels): a unit's key depends on its inputs'
    output digests, so a stage is planned once every stage it reads has finished."""
    reporter = reporter or Reporter()
    store = planner.store
    res = BuildResult()
    t0 = time.time()
    for wave in planner.p.levels():
        by_key: dict[str, Decision] = {}
        for stage in wave:
            by_key.update((d.key, d) for d in _plan_stage(planner, stage, store, res, reporter))
        if not by_key:
            continue

        def on_done(task: dict, result: dict) -> None:
            d = by_key[task["key"]]
            ok = result.get("status") == "ok"
            store.commit_ref(Ref.of(d, "ok" if ok else "failed", digest=result.get("digest"), views=result.get("views"),
                                    partitions=result.get("partitions"), flags=result.get("flags"),
                                    error=result.get("error"), seconds=result.get("seconds", 0.0)))
            d.status = "fresh" if ok else "failed"
            (res.built.append(d) if ok else res.failed.append((d, result.get("error", "?"))))
            reporter.unit_done(d, result)

        executor.run([make_task(planner, d) for d in by_key.values()], on_done)
    res.seconds = time.time() - t0
    return res


def _plan_stage(planner: Planner, stage: str, store: Store, res: BuildResult, reporter: Reporter) -> list[Decision]:
    """Decide a stage's units; count the fresh, skip the blocked, restore run-cache hits.
    Returns the units to run."""
    decisions = planner.plan_stage(stage)
    todo: list[Decision] = []
    for d in decisions:
        if d.status == "fresh":
            res.fresh += 1
            continue
        if d.status in ("blocked", "pending"):
            res.skipped.append(d)
            continue
        planner.remember(d)
        if d.reason is not None and d.reason.kind == "corrupt":
            store.remove_artifact(d.stage, d.key)  # never restore bytes that failed verify
            todo.append(d)
        elif _restore(store, d):
            res.restored.append(d)
        else:
            todo.append(d)
    reporter.stage_started(stage, len(todo), len(decisions))
    return todo


def _restore(store: Store, d: Decision) -> bool:
    """Run cache: an artifact with this exact key is already stored (e.g. a parameter switched back)."""
    if not store.has_artifact(d.stage, d.key):
        return False
    try:
        prov = store.provenance(d.stage, d.key)
        digest = prov["doughbuild"]["output_digest"]
    except (KeyError, ValueError, OSError):
        return False
    metrics = prov.get("metrics", {})
    parts, flags = metrics.get("partitions"), metrics.get("flags")
    store.commit_ref(Ref.of(d, "ok", digest=digest, views=prov["doughbuild"].get("output_views"), partitions=parts,
                            flags=flags))
    d.status = "fresh"
    return True

