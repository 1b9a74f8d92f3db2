"""Imported by the local cluster's forkserver (executors.FORKSERVER_PRELOAD, last), and nowhere
else: the server imports the build's stage modules, and ends without the interpreter's
teardown once the client has gone.

Stage modules: named by the client in DOUGHBUILD_FORKSERVER_IMPORTS, with its sys.path (which
Python 3.11's forkserver is handed but does not apply), so that every worker forked from here
starts with them (executors.forkserver_context). One that fails to import is left out: the
worker that runs its unit imports it again and reports the error with that unit.
A module that starts threads as it is imported would make a forked worker inherit a copy of
their locks and not the threads: said on stderr, naming the modules, as the server starts.

Teardown: the server has distributed, the runner, the store and the stages loaded, and tearing
them down took it 0.2-0.3 s after the client had exited; it holds the client's stdout and
stderr (its workers write there) for that long, so whoever reads the command's output (a pipe,
`$(...)`, CI) waited for it. The workers it forks end by os._exit already (multiprocessing's
forkserver), so this hook runs in the server alone."""

import importlib
import json
import os
import sys

from doughbuild.workerenv import exit_quickly

exit_quickly()


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:  # no /proc: not counted
        return 1


def _import_stages() -> None:
    wanted = json.loads(os.environ.pop("DOUGHBUILD_FORKSERVER_IMPORTS", "{}"))
    if "path" in wanted:  # the client's: where its stage packages are found
        sys.path[:] = wanted["path"]
    started = []
    for name in wanted.get("modules", []):
        before = _threads()
        try:
            importlib.import_module(name)
        except Exception:  # reported by the unit that imports it in its worker
            continue
        if _threads() > before:
            started.append(name)
    if started:
        print(f"doughbuild: warning: importing {', '.join(started)} started threads in the local cluster's "
              f"forkserver; workers forked from it may hang (use --scheduler processes, or start those "
              f"threads on first use, not at import)", file=sys.stderr, flush=True)


_import_stages()
