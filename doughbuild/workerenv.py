"""What a spawned worker process sets before it imports anything numeric.

N worker processes on C cores each get C // N threads for OpenMP (Open3D), BLAS and
numexpr. Left alone, every worker starts one thread per core: 2 workers on 2 cores ran 4
busy threads, and every unit took ~1.5x longer than alone (mesh 10.2 s of unit time for
the demo's 14 states against 6.8 s in one process), which ate most of -j 2's gain.
dask.distributed's nanny does the same for its workers (OMP_NUM_THREADS=1). Variables the
user has set are left as they are.

This module imports nothing heavy: a spawned child unpickles `start_worker` (importing
this module) before any task, so the variables are in place when numpy and Open3D load."""

import os

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS")


def threads_per_worker(workers: int) -> int:
    return max(1, (os.cpu_count() or 1) // max(1, workers))


def start_worker(threads: int, pythonpath: list[str], modules: list[str]) -> None:
    """The pool's initializer, run in the child before its first task: set the thread
    counts, then import the pipeline's stage modules (Open3D, rosbags, trimesh... about
    1.5 s) now, while the client is still planning, rather than inside the first units."""
    import importlib
    import sys

    for name in THREAD_VARIABLES:
        os.environ.setdefault(name, str(threads))
    for path in reversed(pythonpath):
        if path not in sys.path:
            sys.path.insert(0, path)
    for module in modules:
        try:
            importlib.import_module(module)
        except Exception:  # noqa: BLE001 - the unit that needs it reports the error properly
            pass


def warm_up() -> None:
    """A no-op task: submitting one per worker starts the pool's processes at once."""
