"""Where units run: in this process, a local pool of threads or processes, or a dask.distributed
cluster. Each executor takes one unit at a time (`submit`) and says which finished (`wait`);
the runner decides what to submit next, so the order is the runner's (longest path first),
not a pool's FIFO, and every result is committed as it arrives.

Local pools are `concurrent.futures` pools: dask's local schedulers take only a static
graph, and a unit's key is known only once its inputs are committed. Process pools use
spawn (Open3D's OpenMP deadlocks in forked children once the parent has used it). Their
workers ignore SIGINT (the client handles Ctrl-C once, for everyone) and exit within a
second of the client's death (a watchdog on the parent pid), so `kill -9` of a build leaves
no worker behind. The workers of a `local-cluster:N` are forked from a forkserver
(`forkserver_context`), also leave Ctrl-C to the client (which ends them at once), and have a
short death timeout."""

from __future__ import annotations

import concurrent.futures as cf
import json
import os
import pickle
import signal
import sys
import threading
import time
import uuid
from typing import Any, Callable, Protocol, Sequence

from .config import UsageError

CONNECT_TIMEOUT_S = 5  # a tcp:// scheduler that does not answer within this is a usage error
WORKER_DEATH_TIMEOUT_S = 5

# dask's defaults for a long-lived cluster cost a build's units time when every core runs a
# unit: each wake-up of a worker's, the nanny's or the scheduler's event loop takes a core
# (and the GIL) from a unit. On the demo at 2 cores, units ran 7-12 % slower than in the
# process pool; with these, as fast (benchmarks/scale.py). Each entry is one such wake-up:
LOCAL_CLUSTER_CONFIG = {
    # a statistical profiler that samples each running task every 10 ms
    "distributed.worker.profile.enabled": False,
    # MALLOC_TRIM_THRESHOLD_=65536 hands memory back to the OS, but also turns off glibc's
    # adaptive mmap threshold, so every large numpy temporary is a fresh mmap
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    # the event-loop latency probe, 50 times a second in every process
    "distributed.admin.tick.interval": "1s",
    # a worker's memory (psutil) read 10 times a second by the nanny and the worker; a unit
    # that runs away with memory is still stopped, within a second
    "distributed.worker.memory.monitor-interval": "1s",
    # CPU, memory and network counters for the dashboard, which a build's cluster does not have
    "distributed.admin.system-monitor.interval": "5s",
    # the runner keeps at most one unit queued behind each worker's running one: little to steal
    "distributed.scheduler.work-stealing": False,
    # not a wake-up: workers end without the interpreter's shutdown (workerenv.exit_quickly);
    # the cluster's close took 0.6-1.0 s, 5 % of the demo's build
    "distributed.worker.preload": ["doughbuild.workerenv"],
}

# What the local cluster's forkserver imports once, so that each worker it forks starts with
# them: spawned, every worker imported distributed and the runner's modules itself (0.4 s of
# CPU each on the demo's 2 cores, while the client plans). "__main__" is the client's main
# module, which a spawned child would import again (the CLI: 40-50 ms). doughbuild.forkserver
# comes last: it imports the build's stage modules (STAGE_MODULES_VARIABLE) and makes the
# server itself end quickly.
FORKSERVER_PRELOAD = ["__main__", "distributed", "doughbuild.run", "doughbuild.store", "doughbuild.forkserver"]
STAGE_MODULES_VARIABLE = "DOUGHBUILD_FORKSERVER_IMPORTS"  # doughbuild.forkserver reads it


# What a nanny puts into the environment before it starts a worker (distributed.yaml's
# distributed.nanny.pre-spawn-environ under LOCAL_CLUSTER_CONFIG, and its PYTHONHASHSEED),
# which a forkserver started before distributed is imported gets from here instead: the
# cluster checks it against the nanny's own before it uses that server (forkserver_context).
SERVER_ENVIRON = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                  "PYTHONHASHSEED": "6640"}


def start_forkserver(scheduler: str, jobs: int, stage_modules: Sequence[str] = ()) -> dict | None:
    """For a local cluster: start its forkserver now, before this process imports distributed
    (0.3-0.5 s): the server's own imports (distributed, the runner, the stage modules) then
    run beside the client's, on the other core, instead of after them. The demo's cluster
    was ready 0.37-0.60 s after the plan, the server started by the first worker's start.
    Returns the environment the server started with, for the cluster's check (make_executor's
    `forkserver`); None for other schedulers, or where there is no forkserver."""
    import multiprocessing

    if parse_scheduler(scheduler, jobs)[0] != "local-cluster" or \
            "forkserver" not in multiprocessing.get_all_start_methods():
        return None
    from multiprocessing import forkserver

    env = {name: os.environ.get(name, value) for name, value in SERVER_ENVIRON.items()}
    saved = {name: os.environ.get(name) for name in [*env, STAGE_MODULES_VARIABLE]}
    os.environ.update(env)
    try:
        _next_server(stage_modules)
        forkserver.ensure_running()  # spawns the server; its imports run while we go on
    finally:  # the server has its copy of the environment; ours is as it was
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
    return env


def _nanny_environ() -> dict | None:
    """The environment the nanny would start the forkserver with, under the config in force."""
    try:
        from distributed.nanny import _get_env_variables

        env = _get_env_variables("distributed.nanny.pre-spawn-environ")
    except (ImportError, AttributeError, TypeError):
        return None
    if env.get("PYTHONHASHSEED") in (None, "0"):  # as Nanny.__init__ sets it
        env["PYTHONHASHSEED"] = SERVER_ENVIRON["PYTHONHASHSEED"]
    return env


def _forkserver_running() -> bool:
    from multiprocessing import forkserver

    server = getattr(forkserver, "_forkserver", None)
    return server is not None and getattr(server, "_forkserver_pid", None) is not None


def forkserver_context(stage_modules: Sequence[str] = (), started: dict | None = None) -> bool:
    """Set up the forkserver for the local cluster's workers; False where it cannot be (they are
    spawned then). Unless start_forkserver started it (`started`, below), the server is
    started by the first worker's start, after the nanny has put its pre-spawn environment
    (OMP_NUM_THREADS=1, ...) into this process's own, so numpy loads in the server under the
    same thread limits as in a spawned worker.

    The server also imports `stage_modules` (the stages the build will run), beside the plan,
    on a core the plan leaves idle: each worker then starts its first unit at once, instead of
    first importing SciPy, OpenCV, rosbags, ... itself (0.5-0.8 s on the demo), and the
    imports are paid once instead of once per worker. Importing is safe before a fork where
    running is not: Open3D's OpenMP breaks in forked children once the parent has *used* it,
    and the server never calls a stage. The stage modules import Open3D itself only on use.

    Process-wide: multiprocessing keeps one forkserver a process. A running server holds the
    stage code of the build that started it, perhaps since edited: it is stopped first, and
    again when the cluster closes (stop_forkserver).

    `started`: the environment of a server start_forkserver started for this cluster, which
    is used if it still runs and the nanny would have started it with the same environment
    (call this under the cluster's dask config); else it is stopped and the nanny starts one."""
    import multiprocessing

    import distributed.utils

    if "forkserver" not in multiprocessing.get_all_start_methods() or \
            not hasattr(distributed.utils, "_forkserver_preload_set"):
        if started is not None:  # the workers are spawned: the early server is not needed
            stop_forkserver()
        return False
    # dask's own preload for a forkserver imports every optional package (pandas, ...) into
    # this process first; this one is set instead
    distributed.utils._forkserver_preload_set = True
    if started is not None and _forkserver_running() and started == _nanny_environ():
        return True
    _next_server(stage_modules)
    return True


def _next_server(stage_modules: Sequence[str]) -> None:
    """Stop a running forkserver and set up what the next one imports as it starts."""
    import multiprocessing

    stop_forkserver()
    # Read by the server as it starts, with this process's sys.path: Python 3.11's forkserver
    # is handed the path but does not apply it, so the stage packages would not be found
    os.environ[STAGE_MODULES_VARIABLE] = json.dumps({"path": sys.path, "modules": list(stage_modules)})
    multiprocessing.get_context("forkserver").set_forkserver_preload(FORKSERVER_PRELOAD)


def stop_forkserver() -> None:
    """Stop this process's forkserver if one runs (its workers, forked already, are not touched):
    the next one starts afresh, with the stage code then on disk."""
    from multiprocessing import forkserver

    server = getattr(forkserver, "_forkserver", None)
    if _forkserver_running() and hasattr(server, "_stop"):
        server._stop()


class Executor(Protocol):
    slots: int                                  # units worth keeping in flight
    # Optional: `batches = True` says submit(run.execute_batch, ...) is welcome: several short
    # units in one call (an executor that inspects each task, or wraps one that does, leaves it out).

    def submit(self, fn: Callable, task: dict, priority: int) -> Any: ...
    def wait(self, pending: set) -> set: ...    # blocks until at least one is done; returns the done
    def result(self, fut) -> dict: ...
    def close(self, now: bool = False) -> None: ...   # now: do not wait for running units


def parse_scheduler(scheduler: str, jobs: int) -> tuple[str, int]:
    """(kind, workers), checked before any work: `-j 0` or an unknown scheduler is a usage error."""
    if jobs < 1:
        raise UsageError(f"--jobs {jobs}: expected 1 or more")
    if scheduler in ("sync", "synchronous") or (scheduler in ("threads", "processes") and jobs == 1):
        return "sync", 1
    if scheduler in ("threads", "processes"):
        return scheduler, jobs
    if scheduler.startswith("local-cluster"):
        n = scheduler.partition(":")[2]
        if n and not (n.isdigit() and int(n) >= 1):
            raise UsageError(f"--scheduler '{scheduler}': expected local-cluster:N with N ≥ 1")
        return "local-cluster", int(n) if n else jobs
    if scheduler.startswith(("tcp://", "tls://")) and scheduler.split("://", 1)[1]:
        return "address", jobs
    raise UsageError(f"--scheduler '{scheduler}': expected threads, processes, local-cluster:N or tcp://HOST:PORT")


def starts_slowly(scheduler: str, jobs: int) -> bool:
    """A dask.distributed executor: importing distributed and starting (or reaching) a cluster
    takes 1-3 s, worth doing beside the plan's own imports (Starting)."""
    return parse_scheduler(scheduler, jobs)[0] in ("local-cluster", "address")


class Starting:
    """An executor being made in a background thread, so that the cluster's workers start
    while the client imports and plans; `get` waits for it (and raises what making it raised).

    distributed is imported first, in the calling thread: two threads importing the same
    packages (numpy, yaml, ...) for the first time at once can deadlock in importlib, and
    imports hold the GIL anyway, so only the workers' start-up runs beside the plan."""

    def __init__(self, make: Callable[[], Executor]):
        from distributed import LocalCluster  # noqa: F401  (imports distributed and its deploy module)

        self._executor: Executor | None = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._make, args=(make,), daemon=True, name="doughbuild-executor")
        self._thread.start()

    def _make(self, make) -> None:
        try:
            self._executor = make()
        except BaseException as e:  # handed to the caller of get()
            self._error = e

    def get(self) -> Executor:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._executor

    def discard(self) -> None:
        """Not needed after all (nothing to build, or planning failed): close it if it started."""
        self._thread.join()
        if self._executor is not None:
            self._executor.close()


def make_executor(scheduler: str, jobs: int, stage_modules: Sequence[str] = (),
                  forkserver: dict | None = None) -> Executor:
    """stage_modules: the modules of the stages the build will run (most likely), which a local
    cluster's workers start with (forkserver_context); the other executors import on use.
    forkserver: what start_forkserver returned for this cluster, if it was called."""
    kind, n = parse_scheduler(scheduler, jobs)
    if kind == "sync":
        return SyncExecutor()
    if kind in ("threads", "processes"):
        return PoolExecutor(kind, n)
    return DistributedExecutor(scheduler, kind, n, stage_modules, forkserver)


class SyncExecutor:
    """In this process, one unit at a time (--jobs 1, and unit tests)."""

    slots = 1

    def submit(self, fn, task, priority):
        fut: cf.Future = cf.Future()
        fut.set_result(fn(task))
        return fut

    def wait(self, pending):
        return set(pending)

    def result(self, fut):
        return fut.result()

    def close(self, now=False):
        pass


class PoolExecutor:
    """A local pool of threads or spawned processes."""

    batches = True

    def __init__(self, kind: str, jobs: int):
        self.slots = jobs + 1  # one queued behind the running ones hides the round trip
        self.kind, self.jobs = kind, jobs
        # A dead worker process breaks the whole pool: the runner runs its units again, each
        # alone, this many times.
        self.lost_retries = 2 if kind == "processes" else 0
        self.pool = self._new_pool()

    def _new_pool(self) -> cf.Executor:
        if self.kind == "threads":
            return cf.ThreadPoolExecutor(max_workers=self.jobs)
        import multiprocessing

        from .workerenv import threads_per_worker

        return cf.ProcessPoolExecutor(max_workers=self.jobs, mp_context=multiprocessing.get_context("spawn"),
                                      initializer=init_worker, initargs=(threads_per_worker(self.jobs), os.getpid()))

    def submit(self, fn, task, priority):
        try:
            return self.pool.submit(fn, task)
        except cf.BrokenExecutor:  # a worker died: its futures have failed; later units get a fresh pool
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.pool = self._new_pool()
            return self.pool.submit(fn, task)

    def wait(self, pending):
        return cf.wait(pending, return_when=cf.FIRST_COMPLETED).done

    def result(self, fut):
        return fut.result()

    def close(self, now=False):
        manager = getattr(self.pool, "_executor_manager_thread", None)
        if now:  # Ctrl-C: a running unit's artifact may be half-staged; the next build clears it
            for proc in list((getattr(self.pool, "_processes", None) or {}).values()):
                proc.terminate()
        self.pool.shutdown(wait=not now, cancel_futures=True)
        if now and manager is not None:
            # CPython 3.11's exit hook wakes the pool's manager thread without its lock, while
            # that thread may be closing the wake-up pipe: 'Bad file descriptor' printed at exit
            # (fixed in 3.12). Once the thread has ended, the hook skips the closed pipe.
            manager.join(timeout=5)


class DistributedExecutor:
    """dask.distributed: an existing scheduler (tcp://HOST:PORT) or a local-cluster:N."""

    batches = True

    def __init__(self, address: str, kind: str, workers: int, stage_modules: Sequence[str] = (),
                 forkserver: dict | None = None):
        from distributed import Client, LocalCluster

        self.cluster = None
        self._forkserver = False
        if kind == "local-cluster":
            import dask

            # The cluster's workers are the build's own, short-lived ones: they get what the
            # process pool's workers get (LOCAL_CLUSTER_CONFIG).
            try:
                with dask.config.set(LOCAL_CLUSTER_CONFIG):
                    self._forkserver = forkserver_context(stage_modules, forkserver)
                    method = {"distributed.worker.multiprocessing-method": "forkserver"} if self._forkserver else {}
                    with dask.config.set(method):
                        self.cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                                    dashboard_address=None, death_timeout=WORKER_DEATH_TIMEOUT_S)
            finally:  # the server has read it (the workers' start started it)
                os.environ.pop(STAGE_MODULES_VARIABLE, None)
            self.client = Client(self.cluster)
        else:
            try:
                self.client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s")
            except (OSError, TimeoutError) as e:
                raise UsageError(f"--scheduler {address}: no dask scheduler answered within {CONNECT_TIMEOUT_S} s "
                                 f"({type(e).__name__})") from None
        # One queued behind each worker's running unit: a worker that finishes starts its next
        # at once instead of idling for the client <-> scheduler round trip (with one spare for
        # all, as the process pool has, the demo's build ran 5 % slower than the pool's; with
        # one per worker, 2.6 %, five alternated runs each; benchmarks/scale.py).
        self.slots = 2 * max(1, sum(self.client.nthreads().values()))
        # dask retries a task whose worker died on other workers, but the units queued behind
        # it on that worker die with it, and a batch's units with their batch: the runner runs
        # each once more, alone (a unit that kills its worker again then fails by itself).
        self.lost_retries = 1
        # A unit's result comes back ahead of its task's end. On the build's own cluster, the
        # worker sends it as an event (`_sending`), on the streams that carry the task's end
        # and in order with it: no gather (the client asking the scheduler who holds it, then
        # fetching it: client CPU 2.0-3.0 ms a task against 2.9-3.9, workers' 1.7-2.6 against
        # 2.5-3.4, no-op tasks alternated). A tcp:// cluster is shared, and its scheduler keeps
        # every event: there the client's event loop gathers each result as its unit ends.
        # Either way, waiting and reading a result cost the build's thread no round trip to
        # the loop (distributed.wait and Future.result took two a unit).
        from distributed import as_completed

        self._topic = f"doughbuild-results-{uuid.uuid4().hex}" if self.cluster is not None else None
        self._sent: dict = {}      # the dask key -> the pickled result, as events arrive
        if self._topic:
            self.client.subscribe_topic(self._topic, self._arrived)
        self._ended = as_completed(with_results=self._topic is None, raise_errors=False)
        self._results: dict = {}

    def _arrived(self, event) -> None:
        """On the client's event loop, inline, before the task's end is handled (one stream, in order)."""
        msg = event[1]
        self._sent[msg["key"]] = msg["result"]

    def submit(self, fn, task, priority):
        key = f"{task['stage']}-{task['key']}"
        if self._topic:
            fut = self.client.submit(_sending, fn, task, self._topic, key, key=key, pure=False, retries=2,
                                     priority=priority)
        else:
            fut = self.client.submit(fn, task, key=key, pure=False, retries=2, priority=priority)
        self._ended.add(fut)
        return fut

    def wait(self, pending):
        while not (done := {f for f in pending if f in self._results}):
            for item in self._ended.next_batch(block=True):
                fut, result = (item, _UNSENT) if self._topic else item
                self._results[fut] = result
        return done

    def result(self, fut):
        result = self._results.pop(fut)
        if result is _UNSENT:
            sent = self._sent.pop(fut.key, None)
            # no event: the task failed (result() raises its error) or its worker died after it
            return pickle.loads(sent) if sent is not None and fut.status == "finished" else fut.result()
        if fut.status == "error":  # (type, exception, traceback), as the worker raised it
            raise result[1].with_traceback(result[2])
        if isinstance(result, BaseException):  # cancelled
            raise result
        return result

    def close(self, now=False):
        import logging

        quiet = logging.getLogger("distributed")
        level = quiet.level
        if now and self.cluster is not None:
            # Ctrl-C: the build's own workers end now, as the pool's do (a unit's half-staged
            # artifact is cleared by the next build). Closed politely, a worker that runs a
            # unit was killed by its nanny only after 4 s, and dask logged each death.
            quiet.setLevel(logging.CRITICAL)
            for nanny in list(self.cluster.workers.values()):
                nanny.close_gracefully()  # not restarted
                if nanny.pid:
                    try:
                        os.kill(nanny.pid, signal.SIGKILL)
                    except OSError:
                        pass
        try:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()
            if self._forkserver:
                stop_forkserver()
        finally:
            quiet.setLevel(level)


_UNSENT = object()


def _sending(fn: Callable, task: dict, topic: str, key: str):
    """On a worker of the build's own cluster: fn(task), its result also sent to the client as
    an event on `topic` before the task ends (DistributedExecutor). Pickled: an event is
    msgpack, which would hand lists back as tuples."""
    from distributed import get_worker

    result = fn(task)
    get_worker().log_event(topic, {"key": key, "result": pickle.dumps(result, protocol=pickle.HIGHEST_PROTOCOL)})
    return result


def init_worker(threads: int, parent: int) -> None:
    """A process worker's initializer: thread limits, Ctrl-C left to the client, and a
    watchdog that ends the worker when the client is gone (reparented: the pid changes)."""
    from .workerenv import exit_quickly, limit_threads

    limit_threads(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_quickly()

    def watch():
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="doughbuild-watchdog").start()
