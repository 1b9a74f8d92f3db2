"""dask.distributed: a real `dask scheduler` and two `dask worker` processes on 127.0.0.1."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from doughbuild.store import Store
from tests.conftest import write_engine_project

DASK = Path(sys.executable).parent / "dask"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cluster(tmp_path):
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              env=env)]
    time.sleep(1.5)
    for i in range(2):
        procs.append(subprocess.Popen([str(DASK), "worker", addr, "--nthreads", "1", "--nworkers", "1",
                                       "--no-dashboard", "--local-directory", str(tmp_path / f"w{i}")],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                                      start_new_session=True))
    from distributed import Client

    with Client(addr, timeout="30s") as c:
        c.wait_for_workers(2, timeout=60)
    yield addr, procs
    for p in procs:
        try:
            os.killpg(p.pid, signal.SIGKILL) if p is not procs[0] else p.kill()
        except (ProcessLookupError, PermissionError):
            pass
        p.wait()


def build(p, *args):
    return subprocess.run([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", *args, "-p", str(p)],
                          capture_output=True, text=True, timeout=600)


def test_demo_through_a_dask_cluster_matches_the_local_build(cluster, demo_dir, tmp_path):
    addr, _ = cluster
    copy = tmp_path / "copy"
    for sub in ("recordings", "calibration"):
        shutil.copytree(demo_dir / sub, copy / sub, copy_function=os.link)
    shutil.copyfile(demo_dir / "pipeline.yaml", copy / "pipeline.yaml")
    out = build(copy / "pipeline.yaml", "--scheduler", addr)
    assert out.returncode in (0, 1), out.stderr
    a = Store(demo_dir / "artifacts" / "store.zarr").refs
    b = Store(copy / "artifacts" / "store.zarr").refs
    ok = [k for k in b if b[k].status == "ok"]
    differ = [k for k in ok if k not in a or (a[k].key, a[k].digest) != (b[k].key, b[k].digest)]
    assert len(ok) >= 40 and differ == []
    import numpy as np
    pub_a = Store(demo_dir / "artifacts" / "store.zarr")
    pub_b = Store(copy / "artifacts" / "store.zarr")
    x = pub_a.read_artifact("publish", a[("publish", "all")].key)
    y = pub_b.read_artifact("publish", b[("publish", "all")].key)
    for k in x:
        if k != "attrs":
            same = np.array_equal(x[k], y[k], equal_nan=x[k].dtype.kind == "f")
            assert same and x[k].dtype == y[k].dtype, k


def test_killed_worker_task_is_retried_elsewhere(cluster, tmp_path):
    addr, procs = cluster
    p = write_engine_project(tmp_path)
    p.write_text(p.read_text().replace("inputs: {read: read}", "inputs: {read: read}\n    params: {delay: 0.6}"))
    proc = subprocess.Popen([sys.executable, "-m", "doughbuild.cli", "build", "-q", "--json", "--scheduler", addr,
                             "-p", str(p)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)  # per_state units (0.6 s each) are running on both workers
    os.killpg(procs[1].pid, signal.SIGKILL)
    out, errs = proc.communicate(timeout=300)
    assert proc.returncode == 0, errs
    assert json.loads(out)["failed"] == 0
    v = subprocess.run([sys.executable, "-m", "doughbuild.cli", "verify", "--json", "-p", str(p)],
                       capture_output=True, text=True)
    assert v.returncode == 0 and json.loads(v.stdout)["corrupt"] == []
    assert not any((tmp_path / "artifacts" / "store.zarr" / "staging").iterdir())
