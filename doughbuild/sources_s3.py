"""Recordings on object storage: `sources:` globs (and `sessions.inputs` patterns) that are
s3://BUCKET/PREFIX/... patterns.

Discovery lists the bucket under the pattern's literal prefix (one LIST per 1,000 objects) and
matches each object's URL with the same named-field regex as a local glob (partitions.py):
`*` stays within one path segment, `**` crosses them, a key with a dot-named folder or file
is skipped (as glob skips them) unless the pattern itself has a "/." in it, and folder
markers (keys ending in "/") are not files. The listing gives each object's ETag, size and Last-Modified, and those are its
source digest for the planner (ObjectInfo.digest): nothing is read, so an unchanged 40 GB
bag is never hashed nor downloaded to decide that a unit is fresh. The ETag changes with the
content; a re-upload of the same bytes changes Last-Modified and rebuilds the first stage,
whose unchanged output then stops the rebuild there (early cutoff).

Stages get local paths. The worker that runs a unit downloads each object it reads once into
a local cache (ObjectCache), then passes the cached file's path; the cache is keyed by the
object's ETag, size and file name and bounded in size (least recently used files are removed
first; files a running unit holds are never removed):

    DOUGHBUILD_SOURCE_CACHE      the cache folder (default $XDG_CACHE_HOME/doughbuild/sources,
                                 i.e. ~/.cache/doughbuild/sources)
    DOUGHBUILD_SOURCE_CACHE_GB   its bound in GB (default 50; a unit whose inputs alone exceed
                                 it still runs, with everything else evicted)

Each worker machine has its own cache; several worker processes on one machine share it (a
download is one process's: the others wait for it). A download is a GET with If-Match on the
ETag the planner saw, written to a temporary file and renamed into place once its size (and,
for single-part uploads, whose ETag is the MD5, its MD5) is right: a changed object fails its
unit with a message, and a torn download is never used.

The engine calls nothing here unless a pattern is an s3:// URL: when discovery found objects,
Project wraps the executor (ObjectSourcesExecutor), the stat cache (ObjectStatCache), and
has the planner name objects by URL (object_planner).
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import functools
import hashlib
import os
import re
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .keys import StatCache, digest_text
from .store import StoreError

CACHE_ENV = "DOUGHBUILD_SOURCE_CACHE"
CACHE_SIZE_ENV = "DOUGHBUILD_SOURCE_CACHE_GB"
DEFAULT_CACHE_GB = 50.0
DIGEST_FORMAT = 1  # bump when ObjectInfo.digest's recipe changes
_WILD = re.compile(r"[*?\[{]")


def is_url(pattern: str) -> bool:
    return pattern.startswith("s3://")


# --- what discovery finds ------------------------------------------------------------------

@dataclass(frozen=True, slots=True)
class ObjectInfo:
    """One object as listed: its URL, ETag (quotes stripped), size and Last-Modified (ISO text)."""

    url: str
    etag: str
    size: int
    modified: str

    @property
    def digest(self) -> str:
        """The source digest the planner keys units with: the listing's facts, no bytes read."""
        return digest_text(f"s3-object/{DIGEST_FORMAT}\0{self.etag}\0{self.size}\0{self.modified}")

    @property
    def name(self) -> str:
        return self.url.rsplit("/", 1)[1]

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def split_url(url: str) -> tuple[str, str]:
    """s3://BUCKET/KEY -> (bucket, key)."""
    if not is_url(url):
        raise StoreError(f"not an s3:// URL: {url}")
    bucket, _, key = url[len("s3://"):].partition("/")
    if not bucket:
        raise StoreError(f"{url}: no bucket (use s3://BUCKET/PREFIX/...)")
    return bucket, key


def literal_prefix(pattern: str) -> tuple[str, str]:
    """(bucket, the key prefix before the first wildcard or field, cut back to a whole segment)."""
    bucket, rest = split_url(pattern)
    if _WILD.search(bucket):
        raise StoreError(f"{pattern}: the bucket name must be literal (no wildcard or field in '{bucket}')")
    m = _WILD.search(rest)
    head = rest if m is None else rest[:m.start()]
    return bucket, head.rsplit("/", 1)[0] if "/" in head else ""


def list_matching(pattern: str, rx: re.Pattern) -> list[tuple[ObjectInfo, re.Match]]:
    """Objects whose URL matches `rx` (the pattern's regex), with the match, sorted by URL.
    A StoreError naming the URL when the bucket is missing or the credentials are refused."""
    from .store_s3 import S3Client

    bucket, prefix = literal_prefix(pattern)
    c = S3Client(f"s3://{bucket}")
    try:
        metas = c.list(prefix) if prefix else c.list("")
    except StoreError as e:
        text = str(e)
        if "404" in text or "NoSuchBucket" in text:
            raise StoreError(f"s3://{bucket}: no such bucket (listing s3://{bucket}/{prefix} for '{pattern}'; "
                             "check the name and AWS_ENDPOINT_URL)") from None
        raise StoreError(f"listing s3://{bucket}/{prefix} for '{pattern}': {text}") from None
    dotted = "/." in pattern
    out = []
    for m in metas:
        key = m["path"]
        if key.endswith("/") or (not dotted and any(s.startswith(".") for s in key.split("/"))):
            continue
        url = f"s3://{bucket}/{key}"
        hit = rx.match(url)
        if hit:
            info = ObjectInfo(url, (m.get("e_tag") or "").strip('"'), int(m["size"]), m["last_modified"].isoformat())
            out.append((info, hit))
    out.sort(key=lambda t: t[0].url)
    return out


class ObjectStatCache(StatCache):
    """The stat cache with the listed objects: an object's digest is its listing's (ObjectInfo.digest);
    a local file's is hashed behind its stat as before."""

    def __init__(self, path: Path | None, objects: dict[str, ObjectInfo]):
        super().__init__(path)
        self.objects = objects

    def digest(self, path: str) -> str:
        info = self.objects.get(path)
        if info is not None:
            return info.digest
        if is_url(path):  # a URL discovery did not list: a bug, said plainly
            raise StoreError(f"{path}: not among the objects discovery listed")
        return super().digest(path)


@functools.cache
def object_planner(base: type) -> type:
    """A Planner subclass that names an object by its URL where a local file is named relative
    to the pipeline's folder (os.path.relpath would make a URL relative to the current folder)."""

    class ObjectPlanner(base):
        def _relative(self, path: str) -> str:
            return path if is_url(path) else super()._relative(path)

    return ObjectPlanner


# --- the worker's cache --------------------------------------------------------------------

def cache_bound(env=None) -> int:
    """DOUGHBUILD_SOURCE_CACHE_GB in bytes (default 50 GB); a StoreError naming the variable when bad."""
    env = os.environ if env is None else env
    raw = env.get(CACHE_SIZE_ENV, "").strip()
    if not raw:
        return int(DEFAULT_CACHE_GB * 1e9)
    try:
        gb = float(raw)
    except ValueError:
        gb = -1.0
    if not gb > 0 or gb != gb or gb == float("inf"):
        raise StoreError(f"{CACHE_SIZE_ENV}={raw!r}: expected a positive number of gigabytes, e.g. 50 or 0.5")
    return int(gb * 1e9)


def cache_folder(env=None) -> Path:
    env = os.environ if env is None else env
    if env.get(CACHE_ENV):
        return Path(env[CACHE_ENV]).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "doughbuild" / "sources"


class ObjectCache:
    """Downloaded objects under ROOT/objects/<key>/<file name>, key = digest of (ETag, size, name).

    An entry folder's mtime is its last use (the LRU order); locks are described at open()."""

    def __init__(self, root: Path | None = None, bound: int | None = None):
        self.root = Path(root) if root is not None else cache_folder()
        self.bound = cache_bound() if bound is None else int(bound)
        self.objects = self.root / "objects"
        self.locks = self.root / "locks"
        try:
            self.objects.mkdir(parents=True, exist_ok=True)
            self.locks.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise StoreError(f"source cache {self.root} cannot be created ({e.strerror}); set {CACHE_ENV} "
                             "to a writable folder") from None
        self.downloaded = 0   # bytes this handle downloaded
        self.hits = 0

    @staticmethod
    def key(info: ObjectInfo) -> str:
        return digest_text(f"{info.etag}\0{info.size}\0{info.name}")[:32]

    def path(self, info: ObjectInfo) -> Path:
        return self.objects / self.key(info) / info.name

    def _lock(self, key: str, what: str, kind: int, wait: bool = True) -> int | None:
        """An fcntl lock on ROOT/locks/<key>.<what>: its fd, or None when `wait` is off and it is taken.
        Lock files are never removed (one removed while another process waits on it would let
        two processes hold "the" lock)."""
        fd = os.open(self.locks / f"{key}.{what}", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, kind | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        return fd

    def _present(self, info: ObjectInfo) -> bool:
        try:
            return self.path(info).stat().st_size == info.size
        except FileNotFoundError:
            return False

    def open(self, infos: list[ObjectInfo], fetch: Callable[[ObjectInfo, Path], None] | None = None) -> "Pinned":
        """Local paths of these objects, downloaded where missing; they stay until the returned
        Pinned is closed (use it as a context manager).

        Two locks per entry: `pin`, held shared by every unit that reads it (eviction takes it
        exclusively, without waiting, so it never removes what a unit reads), and `make`,
        held exclusively by the one process that downloads it (the others wait, then find it)."""
        fetch = fetch or download
        pinned = Pinned([], {})
        try:
            for info in infos:
                if info.url in pinned.paths:
                    continue
                key = self.key(info)
                pinned.entries.append((key, self._lock(key, "pin", fcntl.LOCK_SH)))
                final = self.path(info)
                if self._present(info):
                    self.hits += 1
                else:
                    make = self._lock(key, "make", fcntl.LOCK_EX)
                    try:
                        if self._present(info):  # another process made it while we waited
                            self.hits += 1
                        else:
                            self.make_room(info.size)
                            final.parent.mkdir(parents=True, exist_ok=True)
                            tmp = final.parent / f".{final.name}.part-{uuid.uuid4().hex[:8]}"
                            try:
                                fetch(info, tmp)
                                os.replace(tmp, final)
                            finally:
                                tmp.unlink(missing_ok=True)
                            self.downloaded += info.size
                    finally:
                        os.close(make)
                self._touch(final.parent)
                pinned.paths[info.url] = str(final)
        except BaseException:
            pinned.close()
            raise
        return pinned

    _last_touch = 0

    def _touch(self, folder: Path) -> None:
        """Mark an entry used now (its folder's mtime: the LRU order), strictly after the last one
        this handle marked, however coarse the clock."""
        t = max(time.time_ns(), ObjectCache._last_touch + 1)
        ObjectCache._last_touch = t
        os.utime(folder, ns=(t, t))

    def entries(self) -> list[tuple[int, int, Path]]:
        """(last use, bytes, entry folder) of every cached entry, oldest first."""
        out = []
        with os.scandir(self.objects) as it:
            for d in it:
                if not d.is_dir(follow_symlinks=False):
                    continue
                size = 0
                try:
                    with os.scandir(d.path) as files:
                        size = sum(f.stat(follow_symlinks=False).st_size for f in files if f.is_file())
                    out.append((d.stat(follow_symlinks=False).st_mtime_ns, size, Path(d.path)))
                except FileNotFoundError:
                    continue  # evicted meanwhile
        out.sort()
        return out

    def size(self) -> int:
        return sum(s for _, s, _ in self.entries())

    def make_room(self, incoming: int) -> int:
        """Evict least recently used entries until `incoming` more bytes fit under the bound;
        entries a unit has pinned (this process's included) stay. Returns the bytes evicted."""
        entries = self.entries()
        total = sum(s for _, s, _ in entries)
        freed = 0
        for _, size, folder in entries:
            if total + incoming <= self.bound:
                break
            fd = self._lock(folder.name, "pin", fcntl.LOCK_EX, wait=False)
            if fd is None:
                continue  # a unit is reading it (or a download is making it)
            try:
                for f in folder.iterdir():
                    f.unlink(missing_ok=True)
                folder.rmdir()
                total -= size
                freed += size
            except OSError as e:
                if e.errno not in (errno.ENOENT, errno.ENOTEMPTY):
                    raise
            finally:
                os.close(fd)
        return freed


@dataclass
class Pinned:
    """Cache entries a unit reads, held (shared locks) until close()."""

    entries: list[tuple[str, int]]
    paths: dict[str, str]

    def close(self) -> None:
        for _, fd in self.entries:
            os.close(fd)
        self.entries.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def download(info: ObjectInfo, dest: Path, chunk: int = 8 << 20) -> None:
    """GET the object with If-Match on the listed ETag into dest; checks its size and, for a
    single-part upload (an ETag of 32 hex digits is its MD5), its MD5."""
    import obstore
    from obstore.exceptions import NotFoundError, PreconditionError

    from .store_s3 import S3Client

    bucket, key = split_url(info.url)
    c = S3Client(f"s3://{bucket}")
    md5 = hashlib.md5() if re.fullmatch(r"[0-9a-f]{32}", info.etag) else None
    got = 0
    try:
        r = obstore.get(c.store, key, options={"if_match": f'"{info.etag}"'} if info.etag else None)
        with open(dest, "wb") as f:
            for buf in r.stream(min_chunk_size=chunk):
                b = bytes(buf)
                f.write(b)
                got += len(b)
                if md5 is not None:
                    md5.update(b)
    except PreconditionError:
        raise StoreError(f"{info.url} changed since the build planned (ETag {info.etag} is gone); "
                         "run the build again to plan with the new object") from None
    except (NotFoundError, FileNotFoundError):
        raise StoreError(f"{info.url} was removed since the build planned") from None
    except OSError as e:
        if isinstance(e, FileNotFoundError) or e.errno is None:
            raise StoreError(f"{info.url}: download failed: {str(e).splitlines()[0][:300]}") from None
        raise StoreError(f"{info.url}: cannot write {dest}: {e.strerror}") from None
    except Exception as e:
        raise StoreError(f"{info.url}: download failed: {str(e).splitlines()[0][:300]}") from None
    if got != info.size:
        raise StoreError(f"{info.url}: downloaded {got} bytes, the listing said {info.size}")
    if md5 is not None and md5.hexdigest() != info.etag:
        raise StoreError(f"{info.url}: the downloaded bytes' MD5 {md5.hexdigest()} is not its ETag {info.etag}")


# --- the worker side: a task's object inputs as local paths ----------------------------------

_CACHE: ObjectCache | None = None


def worker_cache() -> ObjectCache:
    """This process's cache handle, for the folder and bound the environment names now."""
    global _CACHE
    folder, bound = cache_folder(), cache_bound()
    if _CACHE is None or _CACHE.root != folder or _CACHE.bound != bound:
        _CACHE = ObjectCache(folder, bound)
    return _CACHE


def run_with_local_sources(fn: Callable[[dict], dict], task: dict) -> dict:
    """fn(task) with every object a files input names replaced by its cached local path. A
    download that fails is the unit's failure (fn's result shape), never an exception."""
    objects = {u: ObjectInfo(**d) for u, d in task.get("objects", {}).items()}
    try:
        pinned = worker_cache().open(list(objects.values()))
    except (StoreError, OSError) as e:
        return {"stage": task["stage"], "partition": task["partition"], "key": task["key"], "status": "failed",
                "error": f"source download: {e}", "seconds": 0.0}
    with pinned:
        loads = {arg: (dataclasses.replace(load, files=tuple(pinned.paths.get(f, f) for f in load.files))
                       if load.kind == "files" else load) for arg, load in task["loads"].items()}
        return fn({**task, "loads": loads})


class ObjectSourcesExecutor:
    """An executor that hands units whose files inputs are objects to run_with_local_sources,
    with the listing facts of those objects (so the worker fetches exactly what was planned)."""

    def __init__(self, inner, objects: dict[str, ObjectInfo]):
        self.inner = inner
        self.objects = objects
        self.slots = inner.slots
        self.lost_retries = getattr(inner, "lost_retries", 0)  # the runner's, for a pool's dead worker

    def submit(self, fn, task, priority):
        used = {f: self.objects[f].as_dict() for load in task["loads"].values() if load.kind == "files"
                for f in load.files if f in self.objects}
        if not used:
            return self.inner.submit(fn, task, priority)
        return self.inner.submit(functools.partial(run_with_local_sources, fn), {**task, "objects": used}, priority)

    def wait(self, pending):
        return self.inner.wait(pending)

    def result(self, fut) -> dict:
        return self.inner.result(fut)

    def close(self, now: bool = False) -> None:
        self.inner.close(now)
