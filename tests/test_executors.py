"""Executors: the local cluster's workers are set up as the process pool's are."""

import os

from doughbuild.executors import make_executor


def _worker_settings(_):
    import dask

    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), dask.config.get("distributed.worker.profile.enabled")


def test_local_cluster_workers_run_without_dasks_profiler_and_malloc_trim():
    ex = make_executor("local-cluster:2", 2)
    try:
        assert ex.slots == 3
        fut = ex.submit(_worker_settings, {"stage": "probe", "key": "k"}, 0)
        assert ex.wait({fut}) == {fut}
        assert ex.result(fut) == (None, False)
    finally:
        ex.close()
