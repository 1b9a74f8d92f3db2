"""The local cluster's forkserver: a stage module that starts threads as it is imported is named."""

from doughbuild.executors import Starting, make_executor


def _answer(task):
    import importlib

    return importlib.import_module(task["module"]).ANSWER


def test_a_stage_module_that_starts_threads_at_import_is_named_on_stderr(tmp_path, monkeypatch, capfd):
    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "fs_threaded.py").write_text(
        "import threading, time\nthreading.Thread(target=time.sleep, args=(60,), daemon=True).start()\nANSWER = 42\n")
    (tmp_path / "fs_quiet.py").write_text("ANSWER = 7\n")
    ex = Starting(lambda: make_executor("local-cluster:1", 1, ["fs_quiet", "fs_threaded"])).get()
    try:
        fut = ex.submit(_answer, {"stage": "probe", "key": "k", "module": "fs_threaded"}, 0)
        ex.wait({fut})
        assert ex.result(fut) == 42
    finally:
        ex.close()
    err = capfd.readouterr().err
    assert "importing fs_threaded started threads in the local cluster's forkserver" in err
    assert "fs_quiet" not in err
