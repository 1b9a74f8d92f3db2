"""What a spawned worker process sets before it imports anything numeric.

N worker processes on C cores each get C // N threads for OpenMP (Open3D), BLAS and
numexpr, as dask.distributed's nanny does for its workers (OMP_NUM_THREADS=1): left alone,
each of 2 workers on 2 cores may start a thread per core, and 4 busy threads contend for 2.
(On the demo this measured no faster or slower: the stages are mostly single-threaded, and
what slows -j 2 is shared cache and memory bandwidth; see benchmarks/scale.py.) Variables
the user has set are left as they are.

This module imports nothing heavy: a spawned child unpickles `limit_threads` (importing
this module) before any task, so the variables are in place when numpy and Open3D load."""

import os

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS")


def threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def limit_threads(threads: int) -> None:
    """The pool's initializer: runs in the child before its first task."""
    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, str(threads))


def exit_quickly() -> None:
    """End this worker process (or the local cluster's forkserver, doughbuild.forkserver),
    when it exits, without the interpreter's shutdown: with
    Open3D, SciPy and OpenCV loaded, that shutdown kept every build's close waiting 0.6-0.9 s
    (benchmarks/scale.py). Exit hooks run last-registered first: hooks the stage libraries
    register later still run, the ones registered before this (multiprocessing's, dask's)
    and the module teardown are skipped. By then a worker has sent its last result (the
    pool's result queue writes synchronously; a dask worker has closed its connections)."""
    import atexit

    atexit.register(os._exit, 0)


def dask_setup(worker) -> None:
    """dask.distributed's preload hook, for local-cluster:N's workers only (the build's own;
    executors.LOCAL_CLUSTER_CONFIG): a tcp:// cluster's workers are the user's. Ctrl-C is
    left to the client, as in the pool's workers: it ends them at once (executors.close)."""
    import signal
    import threading

    exit_quickly()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)
