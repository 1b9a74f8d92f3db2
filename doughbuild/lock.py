"""The store lease: one writer at a time, across processes and machines.

The lease is STORE/lock.json, created with O_EXCL (atomic on local and NFS v3+ filesystems),
holding the holder's host, pid and an expiry that a heartbeat thread renews. A lease is
stale when it has expired, or when its holder is on this host and the pid is gone; a stale
lease is reported and taken over.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from pathlib import Path
from typing import Callable


class StoreNotWritable(Exception):
    """The store's folder cannot be written (read-only, full, or not ours): exit 2."""


class LockBusy(Exception):
    pass


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Lease:
    def __init__(self, store_root: Path, command: str = "build", ttl: float = 60.0):
        self.path = Path(store_root) / "lock.json"
        self.command = command
        self.ttl = ttl
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _body(self) -> dict:
        now = time.time()
        return {"host": self.host, "pid": self.pid, "command": self.command,
                "acquired": now, "expires": now + self.ttl}

    def holder(self) -> dict | None:
        try:
            return json.loads(self.path.read_text())
        except FileNotFoundError:
            return None
        except ValueError:
            return {"host": "?", "pid": -1, "expires": 0}  # torn write: treat as stale

    def is_stale(self, h: dict) -> str | None:
        if h.get("expires", 0) < time.time():
            return f"expired at {time.strftime('%H:%M:%S', time.localtime(h.get('expires', 0)))}"
        if h.get("host") == self.host and not _pid_alive(int(h.get("pid", -1))):
            return f"holder pid {h.get('pid')} is no longer running"
        return None

    def acquire(self, wait: bool = True, say: Callable[[str], None] = lambda m: None,
                timeout: float | None = None) -> None:
        t0 = time.time()
        told = False
        while True:
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                fd = None
            except OSError as e:  # the first write of every writing command: say so once, by path
                raise StoreNotWritable(f"store {self.path.parent} is not writable: {e.strerror} "
                                       f"(it needs to create {self.path.name})") from None
            if fd is None:
                h = self.holder()
                if h is None:
                    continue
                why = self.is_stale(h)
                if why:
                    say(f"store lock: taking over a stale lease from {h.get('host')}:{h.get('pid')} ({why})")
                    try:
                        os.unlink(self.path)
                    except FileNotFoundError:
                        pass
                    continue
                msg = (f"store is locked by {h.get('command', '?')} on {h.get('host')} pid {h.get('pid')} "
                       f"(lease {self.path})")
                if not wait:
                    raise LockBusy(msg) from None
                if timeout is not None and time.time() - t0 > timeout:
                    raise LockBusy(msg + f"; gave up after {timeout:.0f} s") from None
                if not told:
                    say(msg + "; waiting for it (use --no-wait to fail at once)")
                    told = True
                time.sleep(0.2)
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(self._body(), f)
            break
        self._thread = threading.Thread(target=self._heartbeat, daemon=True)
        self._thread.start()

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.ttl / 3):
            h = self.holder()
            if not h or h.get("pid") != self.pid or h.get("host") != self.host:
                return  # someone took it over; do not overwrite theirs
            tmp = self.path.with_suffix(f".hb{self.pid}")
            tmp.write_text(json.dumps(self._body()))
            os.replace(tmp, self.path)

    def release(self) -> None:
        self._stop.set()
        h = self.holder()
        if h and h.get("pid") == self.pid and h.get("host") == self.host:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass

