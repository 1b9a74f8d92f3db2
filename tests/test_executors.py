"""Executors: the local cluster's workers are set up as the process pool's are."""

import os

import dask
import distributed  # noqa: F401  (its config defaults)

from doughbuild.executors import make_executor


def _worker_settings(_):
    import dask

    return os.environ.get("MALLOC_TRIM_THRESHOLD_"), dask.config.get("distributed.worker.profile.enabled")


def test_local_cluster_workers_and_scheduler_settings():
    before = dask.config.get("distributed.scheduler.worker-saturation")
    ex = make_executor("local-cluster:2", 2)
    try:
        assert ex.slots == 3
        fut = ex.submit(_worker_settings, {"stage": "probe", "key": "k"}, 0)
        assert ex.wait({fut}) == {fut}
        assert ex.result(fut) == (None, False)
        # one unit per worker: the queued one goes to whichever worker frees first
        assert ex.client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.WORKER_SATURATION) == 1.0
    finally:
        ex.close()
    assert dask.config.get("distributed.scheduler.worker-saturation") == before  # the settings end with it
