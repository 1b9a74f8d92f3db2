"""The S3 store backend (s3://BUCKET/PREFIX): the store's contract on an object store, where
nothing can be renamed or appended to, but every PUT is whole or absent and a PUT can be
conditional (If-None-Match: * creates only; If-Match: ETAG replaces only that version).

Client: obstore (object_store in Rust), measured against s3fs on SeaweedFS (README). It reads
the standard AWS variables itself (AWS_ENDPOINT_URL[_S3], AWS_ACCESS_KEY_ID,
AWS_SECRET_ACCESS_KEY, AWS_SESSION_TOKEN, AWS_REGION, web identity, container and instance
credentials); this module adds the profile files (AWS_PROFILE, ~/.aws/credentials and
~/.aws/config, static keys, region, endpoint_url) for what the environment leaves unset, and
allows plain http for an http:// endpoint.

Layout under PREFIX (STORE):
  STORE/zarr.json                    root group; attrs carry the store format version (as local)
  STORE/objects/<stage>/<key>/...    one artifact: the zarr v3 group, laid out as the local store's
  STORE/present/<stage>/<key>        its manifest (objects and sizes): the artifact exists iff this does
  STORE/staging/<stage>/<key>.<id>   a writer's intent, from before its first object until its manifest
  STORE/log/<seq>                    ref-log segments, seq 1, 2, 3 ... (20 digits): JSON lines of refs
                                     and table entries, each segment created once, never changed
  STORE/snap/<seq>                   a snapshot: refs and tables as of segment seq; the newest wins
  STORE/logs/<stage>/<key>.log       a unit's log (its output, a failure's traceback)
  STORE/lock.json                    the build lease
  STORE/clock                        a probe whose Last-Modified is the server's time (gc, lease)

Commit protocol:
  artifact  put() uploads every object of the group (single PUTs, never multipart: a PUT cut
            mid-way stores nothing), then creates present/<stage>/<key> with If-None-Match: *.
            That one create is the commit: has, keys, iter_objects and read see manifests only,
            so a half-uploaded artifact is never visible, and its key is a digest of everything
            that made it, so what is present never changes. A killed writer leaves objects no
            manifest names and its intent in staging/; clear_staging() removes them once older
            than the grace period. remove() deletes the manifest first (gone at once), then the rest.
  refs      a ref (or table entry) becomes visible only as a new segment log/<n+1>, created with
            If-None-Match: * where n is the newest segment the writer knows. Of two writers racing
            for n+1 one gets PreconditionFailed, lists what is newer and takes the next number:
            segments are never overwritten, and seq order is log order (last ref wins). A writer
            whose knowledge is older than REFRESH_AFTER_S lists the log again before appending.
  loading   the newest snapshot, then the segments after it (one LIST from its number, GETs in
            parallel). stamp() is one LIST after the newest segment known. A handle that read
            or appended SNAPSHOT_EVERY segments past the newest snapshot writes a new one.
  compact   writes a snapshot at the last segment this handle read, holding just the given refs
            and tables (segments after it still apply: no append is lost), drops older
            snapshots, and deletes covered segments older than LOG_GRACE_S. A writer with stale
            knowledge relists within REFRESH_AFTER_S < LOG_GRACE_S, so it always meets an
            existing segment number and is pushed past the snapshot, never into a deleted gap.
  lease     lock.json: created with If-None-Match: *; renewed, released (a "released" body) and
            taken over with If-Match: <the ETag the writer read>, so of two builds on two
            machines exactly one holds it. It expires at its Last-Modified + ttl, both in the
            server's clock (no trust in the machines' clocks). See S3Lease / acquire_lease.
  gc        (gc() here) deletes an artifact no ref names only when its manifest is older than the
            grace period (GC_GRACE_S, default 1 h): a build that holds no lease any more (paused
            past its TTL, on another machine) or a worker orphaned by a killed build may have
            just written it and be about to name it. gc holds the lease, so no live build
            restores from the run cache while it runs; it re-reads the refs before deleting.
            A build whose lease was taken over learns it at its next heartbeat (S3Lease.lost)
            and commits nothing after that (fence_commits: every ref append checks the lease,
            and one not renewed for a whole ttl is renewed first or counts as lost); the build
            stops at once with LeaseLost (LeaseWatch). The grace covers what is left: a
            process paused between its check and its PUT, and writers outside the lease.

Limits: two writers of one key at once (only outside the lease: an orphaned worker and a new
build) upload to the same object names; each object is replaced whole, and one key means the
same inputs and code, so the same bytes for a deterministic stage; the first manifest wins, and
verify finds a mix from a stage that is not deterministic. Each ref is one conditional PUT (one
round trip). Objects are single PUTs, so at most 5 GB each (chunks are about 4 MB).
"""

from __future__ import annotations

import configparser
import json
import os
import socket
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from . import __version__
from .lock import LockBusy
from .store import (STORE_FORMAT, MissingArtifact, Ref, StoreError, parse_refs, parse_tables, read_group, table_line,
                    write_group)

GC_GRACE_S = 3600.0          # gc and clear_staging keep what is younger than this
LOG_GRACE_S = 600.0          # compact deletes superseded log segments only once this old
REFRESH_AFTER_S = 60.0       # a writer relists the log before appending if it knows nothing newer
SNAPSHOT_EVERY = 1000        # segments past the newest snapshot before a reader or writer writes one
SEQ_DIGITS = 20
LEASE_PATH = "lock.json"
_TABLE_PREFIX = b'{"d":'     # table_line() lines; every other line is a ref (or torn)


# --- the client: obstore, configured as AWS tools are ---------------------------------------

def parse_url(url: str) -> tuple[str, str]:
    """s3://BUCKET/PREFIX -> (bucket, prefix without slashes at either end)."""
    if not url.startswith("s3://"):
        raise StoreError(f"not an s3:// URL: {url}")
    bucket, _, prefix = url[len("s3://"):].partition("/")
    if not bucket:
        raise StoreError(f"{url}: no bucket (use s3://BUCKET/PREFIX)")
    return bucket, prefix.strip("/")


def _ini(path: str, section: str) -> dict[str, str]:
    p = configparser.RawConfigParser()
    try:
        p.read(os.path.expanduser(path))
    except configparser.Error as e:
        raise StoreError(f"cannot read AWS config {path}: {e}") from None
    return dict(p[section]) if p.has_section(section) else {}


def aws_settings(env=None) -> tuple[dict, dict]:
    """(S3Config, ClientConfig) for obstore from the AWS profile files, for what the environment
    (which obstore reads itself) leaves unset: env variables win over profiles, as in the AWS CLI."""
    env = os.environ if env is None else env
    named = env.get("AWS_PROFILE") or env.get("AWS_DEFAULT_PROFILE")
    profile = named or "default"
    cred_file = env.get("AWS_SHARED_CREDENTIALS_FILE", "~/.aws/credentials")
    conf_file = env.get("AWS_CONFIG_FILE", "~/.aws/config")
    creds = _ini(cred_file, profile)
    conf = _ini(conf_file, profile if profile == "default" else f"profile {profile}")
    if named and not creds and not conf:
        raise StoreError(f"AWS profile '{named}' is in neither {cred_file} nor {conf_file}")
    cfg: dict[str, Any] = {}
    if not env.get("AWS_ACCESS_KEY_ID"):
        key = creds.get("aws_access_key_id") or conf.get("aws_access_key_id")
        secret = creds.get("aws_secret_access_key") or conf.get("aws_secret_access_key")
        token = creds.get("aws_session_token") or conf.get("aws_session_token")
        if key and secret:
            cfg.update(access_key_id=key, secret_access_key=secret)
            if token:
                cfg["session_token"] = token
    if not (env.get("AWS_REGION") or env.get("AWS_DEFAULT_REGION")) and conf.get("region"):
        cfg["region"] = conf["region"]
    endpoint = env.get("AWS_ENDPOINT_URL_S3") or env.get("AWS_ENDPOINT_URL")
    if not endpoint:
        services = _ini(conf_file, f"services {conf['services']}") if conf.get("services") else {}
        endpoint = _nested(services.get("s3", ""), "endpoint_url") or _nested(conf.get("s3", ""), "endpoint_url") \
            or conf.get("endpoint_url")
        if endpoint:
            cfg["endpoint"] = endpoint
    client: dict[str, Any] = {"connect_timeout": timedelta(seconds=10), "timeout": timedelta(seconds=120)}
    if endpoint and endpoint.startswith("http://"):
        client["allow_http"] = True
    return cfg, client


def _nested(block: str, key: str) -> str | None:
    """A value from an AWS config sub-section ('s3 =\\n  endpoint_url = ...')."""
    for line in block.splitlines():
        k, sep, v = line.partition("=")
        if sep and k.strip() == key:
            return v.strip()
    return None


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(16, thread_name_prefix="doughbuild-s3")
        return _POOL


class S3Refused(StoreError):
    """The server refused the credentials or the access (403 and the like)."""


class Exists(Exception):
    """A conditional put found the object there (If-None-Match) or changed (If-Match)."""


class S3Client:
    """One bucket and prefix; paths are relative to the prefix. Every error is a StoreError
    naming the URL, except a missing object (None) and a failed condition (Exists)."""

    def __init__(self, url: str, retry_timeout_s: float = 60.0):
        from obstore.store import S3Store

        self.bucket, self.prefix = parse_url(url)
        self.url = f"s3://{self.bucket}/{self.prefix}" if self.prefix else f"s3://{self.bucket}"
        cfg, client = aws_settings()
        retry = {"max_retries": 6, "retry_timeout": timedelta(seconds=retry_timeout_s),
                 "backoff": {"init_backoff": timedelta(milliseconds=50), "max_backoff": timedelta(seconds=4)}}
        try:
            self.store = S3Store(self.bucket, prefix=self.prefix or None, config=cfg, client_options=client,
                                 retry_config=retry)
        except Exception as e:  # a malformed setting: one line naming it
            raise StoreError(f"{self.url}: cannot configure the S3 client: {e}") from None

    def _err(self, e: Exception, what: str, path: str) -> StoreError:
        from obstore.exceptions import PermissionDeniedError, UnauthenticatedError

        msg = str(e).splitlines()[0][:300]
        if "169.254.169.254" in msg or "169.254.170.2" in msg:  # no keys anywhere: the instance metadata was asked
            return S3Refused(f"{self.url}: {what} {path}: no AWS credentials found (set AWS_ACCESS_KEY_ID and "
                             "AWS_SECRET_ACCESS_KEY, or AWS_PROFILE with ~/.aws/credentials)")
        if isinstance(e, (PermissionDeniedError, UnauthenticatedError, PermissionError)):
            return S3Refused(f"{self.url}: {what} {path} refused (does bucket '{self.bucket}' exist, and may these "
                             f"AWS credentials {'write' if what in ('PUT', 'DELETE') else 'read'} it?): {msg}")
        return StoreError(f"{self.url}: {what} {path} failed: {msg}")

    def get(self, path: str) -> bytes | None:
        import obstore
        from obstore.exceptions import NotFoundError

        try:
            return bytes(obstore.get(self.store, path).bytes())
        except (NotFoundError, FileNotFoundError):
            return None
        except Exception as e:
            raise self._err(e, "GET", path) from None

    def get_meta(self, path: str) -> tuple[bytes, dict] | None:
        """Bytes and ObjectMeta (e_tag, last_modified) of one version, in one request."""
        import obstore
        from obstore.exceptions import NotFoundError

        try:
            r = obstore.get(self.store, path)
            return bytes(r.bytes()), r.meta
        except (NotFoundError, FileNotFoundError):
            return None
        except Exception as e:
            raise self._err(e, "GET", path) from None

    def head(self, path: str) -> dict | None:
        import obstore
        from obstore.exceptions import NotFoundError

        try:
            return obstore.head(self.store, path)
        except (NotFoundError, FileNotFoundError):
            return None
        except Exception as e:
            raise self._err(e, "HEAD", path) from None

    def put(self, path: str, data: bytes, mode: str | dict | None = None) -> dict:
        """mode None: overwrite; "create": If-None-Match: *; {"e_tag": E}: If-Match: E.
        Exists when the condition fails."""
        import obstore
        from obstore.exceptions import AlreadyExistsError, PreconditionError

        try:
            return obstore.put(self.store, path, data, mode=mode, use_multipart=False)
        except (AlreadyExistsError, PreconditionError, FileExistsError):
            raise Exists(path) from None
        except Exception as e:
            raise self._err(e, "PUT", path) from None

    def put_many(self, items: dict[str, bytes]) -> None:
        if len(items) <= 1:
            for p, d in items.items():
                self.put(p, d)
            return
        for f in [_pool().submit(self.put, p, d) for p, d in items.items()]:
            f.result()

    def get_many(self, paths: list[str]) -> list[bytes | None]:
        if len(paths) <= 1:
            return [self.get(p) for p in paths]
        return list(_pool().map(self.get, paths))

    def list(self, prefix: str, offset: str | None = None) -> list[dict]:
        """Objects under prefix/ (whole path segments), sorted; after `offset` if given."""
        import obstore

        try:
            out = [m for chunk in obstore.list(self.store, prefix, offset=offset, chunk_size=1000) for m in chunk]
        except Exception as e:
            raise self._err(e, "LIST", prefix + "/") from None
        out.sort(key=lambda m: m["path"])
        return out

    def delete_many(self, paths: list[str]) -> None:
        import obstore

        for i in range(0, len(paths), 1000):
            try:
                obstore.delete(self.store, paths[i:i + 1000])
            except Exception as e:
                raise self._err(e, "DELETE", paths[i]) from None

    def server_now(self) -> float:
        """The server's clock (whole seconds, as Last-Modified): put a probe, read its date."""
        self.put("clock", uuid.uuid4().hex.encode())
        meta = self.head("clock")
        return meta["last_modified"].timestamp() if meta else time.time()


def open_s3(url: str, create: bool) -> tuple[str, S3Artifacts, S3RefLog]:
    c = S3Client(url)
    raw = c.get("zarr.json")
    if raw is None:
        if not create:
            raise StoreError(f"{c.url}: no store here (run 'doughbuild build' first)")
        root = _group_json({"doughbuild_store_format": STORE_FORMAT, "created_by": __version__})
        try:
            c.put("zarr.json", root, mode="create")
            c.put("objects/zarr.json", _group_json({}))
        except Exists:
            pass  # another process made it just now
        raw = c.get("zarr.json") or root
    try:
        fmt = json.loads(raw).get("attributes", {}).get("doughbuild_store_format")
    except ValueError:
        fmt = None
    if fmt != STORE_FORMAT:
        raise StoreError(f"{c.url}: store format {fmt}, this doughbuild reads format {STORE_FORMAT}. "
                         "Move the store aside (or delete it) and rebuild.")
    return c.url, S3Artifacts(c), S3RefLog(c)


def _group_json(attrs: dict) -> bytes:
    return json.dumps({"zarr_format": 3, "node_type": "group", "attributes": attrs}).encode()


def client_of(store) -> S3Client:
    """The S3Client of a Store on S3, or a new one for an s3:// URL."""
    arts = getattr(store, "artifacts", None)
    if isinstance(arts, S3Artifacts):
        return arts.c
    if isinstance(store, S3Client):
        return store
    return S3Client(str(store))


# --- artifacts: objects/<stage>/<key>/, committed by present/<stage>/<key> -------------------

class S3Artifacts:
    def __init__(self, c: S3Client):
        self.c = c
        self.url = c.url
        self._stages: set[str] = set()   # stages whose group zarr.json this handle has seen made

    def _obj(self, stage: str, key: str) -> str:
        return f"objects/{stage}/{key}"

    def _manifest_path(self, stage: str, key: str) -> str:
        return f"present/{stage}/{key}"

    def object_url(self, stage: str, key: str) -> str:
        """The artifact's zarr group, for zarr tools (zarr.open_group with an ObjectStore)."""
        return f"{self.url}/{self._obj(stage, key)}"

    def _missing(self, stage: str, key: str) -> MissingArtifact:
        return MissingArtifact(f"artifact {stage}/{key} is not in the store at {self.url}")

    def has(self, stage: str, key: str) -> bool:
        return self.c.head(self._manifest_path(stage, key)) is not None

    def manifest(self, stage: str, key: str) -> dict:
        raw = self.c.get(self._manifest_path(stage, key))
        if raw is None:
            raise self._missing(stage, key)
        return json.loads(raw)

    def keys(self, stage: str) -> set[str]:
        return {m["path"].rsplit("/", 1)[1] for m in self.c.list(f"present/{stage}")}

    def iter_objects(self) -> Iterator[tuple[str, str]]:
        rows = []
        for m in self.c.list("present"):
            parts = m["path"].split("/")
            if len(parts) == 3:
                rows.append((parts[1], parts[2]))
        yield from sorted(rows)

    def put(self, stage: str, key: str, arrays: dict[str, np.ndarray], attrs: dict) -> None:
        from zarr.storage import MemoryStore

        if self.has(stage, key):  # same key, same content: the first write stays
            return
        staged: dict = {}
        try:  # encoded in memory first: nothing is uploaded unless the whole group encodes
            write_group(MemoryStore(staged), arrays, attrs)
        except OSError as e:
            raise StoreError(f"cannot write artifact {stage}/{key[:12]} to {self.url}: "
                             f"{e.strerror or e} (errno {e.errno})") from None
        blobs = {f"{self._obj(stage, key)}/{name}": buf.to_bytes() for name, buf in staged.items()}
        intent = f"staging/{stage}/{key}.{uuid.uuid4().hex[:8]}"
        # The intent tells clear_staging what a killed writer left; it stays if this write fails.
        self.c.put(intent, json.dumps({"host": socket.gethostname(), "pid": os.getpid(),
                                       "started": time.time(), "objects": len(blobs)}).encode())
        if stage not in self._stages:
            try:
                self.c.put(f"objects/{stage}/zarr.json", _group_json({}), mode="create")
            except Exists:
                pass
            self._stages.add(stage)
        self.c.put_many(blobs)
        manifest = {"objects": {name: len(buf.to_bytes()) for name, buf in staged.items()},
                    "bytes": sum(len(b) for b in blobs.values()), "host": socket.gethostname(),
                    "pid": os.getpid(), "written": time.time()}
        try:
            self.c.put(self._manifest_path(stage, key), json.dumps(manifest).encode(), mode="create")
        except Exists:
            pass  # a racing write of the same key committed first; it stays
        self.c.delete_many([intent])

    def _read_objects(self, stage: str, key: str) -> dict:
        from zarr.core.buffer import default_buffer_prototype

        names = list(self.manifest(stage, key)["objects"])
        datas = self.c.get_many([f"{self._obj(stage, key)}/{n}" for n in names])
        proto = default_buffer_prototype().buffer
        out = {}
        for n, d in zip(names, datas):
            if d is None:  # removed under us, or damaged behind the store's back
                raise StoreError(f"artifact {stage}/{key} at {self.url} lost its object {n}")
            out[n] = proto.from_bytes(d)
        return out

    def read(self, stage: str, key: str) -> dict:
        from zarr.storage import MemoryStore

        return read_group(MemoryStore(self._read_objects(stage, key), read_only=True))

    def provenance(self, stage: str, key: str) -> dict:
        f = _pool().submit(self.has, stage, key)
        raw = self.c.get(f"{self._obj(stage, key)}/zarr.json")
        if not f.result() or raw is None:
            raise self._missing(stage, key)
        return json.loads(raw).get("attributes", {})

    def size(self, stage: str, key: str) -> int:
        return int(self.manifest(stage, key).get("bytes", 0))

    def remove(self, stage: str, key: str) -> None:
        man = self.manifest(stage, key)
        self.c.delete_many([self._manifest_path(stage, key)])  # gone for readers at once
        base = self._obj(stage, key)
        paths = {f"{base}/{n}" for n in man.get("objects", {})}
        paths |= {m["path"] for m in self.c.list(base)}  # and what an earlier torn write left
        self.c.delete_many(sorted(paths))

    def clear_staging(self, grace: float | None = None) -> int:
        """Remove what writers killed more than `grace` seconds ago left (intents, and the
        objects of artifacts they never committed); a younger intent may be a live writer's."""
        grace = GC_GRACE_S if grace is None else grace
        intents = self.c.list("staging")
        if not intents:
            return 0
        now = self.c.server_now()
        by_target: dict[tuple[str, str], list[dict]] = {}
        for m in intents:
            parts = m["path"].split("/")
            if len(parts) == 3:
                by_target.setdefault((parts[1], parts[2].rsplit(".", 1)[0]), []).append(m)
        n = 0
        for (stage, key), ms in by_target.items():
            if any(now - m["last_modified"].timestamp() < grace for m in ms):
                continue  # someone may be writing it now
            if not self.has(stage, key):
                cutoff = now - grace
                old = [m["path"] for m in self.c.list(self._obj(stage, key))
                       if m["last_modified"].timestamp() <= cutoff]
                self.c.delete_many(old)
            self.c.delete_many([m["path"] for m in ms])
            n += len(ms)
        return n

    # --- a unit's log ---------------------------------------------------------------------
    def put_log(self, stage: str, key: str, text: str) -> None:
        self.c.put(f"logs/{stage}/{key}.log", text.encode())

    def get_log(self, stage: str, key: str) -> str | None:
        raw = self.c.get(f"logs/{stage}/{key}.log")
        return None if raw is None else raw.decode(errors="replace")


# --- the ref log: segments log/<seq>, snapshots snap/<seq> ------------------------------------

def _seg(seq: int) -> str:
    return f"log/{seq:0{SEQ_DIGITS}d}"


def _snap(seq: int) -> str:
    return f"snap/{seq:0{SEQ_DIGITS}d}"


def _seq(path: str) -> int:
    return int(path.rsplit("/", 1)[1])


@dataclass
class _State:
    """The log as of segment `upto`, kept while this handle's appends follow on directly."""
    refs: dict
    tables: dict
    upto: int
    snap: int        # the newest snapshot's seq when this was read


class S3RefLog:
    def __init__(self, c: S3Client):
        self.c = c
        self._known = 0              # newest segment (or snapshot) this handle knows exists
        self._known_at = -1e18       # when it learnt that (wall clock: suspend counts)
        self._state: _State | None = None
        self._read_upto: int | None = None   # the segment the refs this handle last loaded reflect
        self._tables_loaded: dict | None = None
        self._lock = threading.Lock()
        self.fence: S3Lease | None = None    # fence_commits: appends stop once this lease is lost

    # --- what is there -------------------------------------------------------------------
    def _newest_snapshot(self) -> int:
        snaps = self.c.list("snap")
        return _seq(snaps[-1]["path"]) if snaps else 0

    def _refresh(self) -> None:
        s0 = self._newest_snapshot()
        segs = self.c.list("log", offset=_seg(max(s0, self._known)))
        self._learn(max([s0] + [_seq(m["path"]) for m in segs]))

    def _learn(self, seq: int) -> None:
        self._known = max(self._known, seq)
        self._known_at = time.time()

    def stamp(self) -> int:
        if self._known == 0:
            self._refresh()
        else:
            newer = self.c.list("log", offset=_seg(self._known))
            if newer:
                self._learn(_seq(newer[-1]["path"]))
        return self._known

    # --- reading ---------------------------------------------------------------------------
    def _load(self) -> _State:
        for _attempt in range(10):
            s0 = self._newest_snapshot()
            base = b""
            if s0:
                base = self.c.get(_snap(s0))
                if base is None:
                    continue  # replaced by a newer one while we looked
            segs = self.c.list("log", offset=_seg(s0))
            datas = self.c.get_many([m["path"] for m in segs])
            if any(d is None for d in datas):
                continue  # pruned under us: a newer snapshot covers them now
            refs_b, tables_b = _split(base, datas)
            refs: dict[tuple[str, str], Ref] = {}
            parse_refs(refs_b, refs)
            upto = _seq(segs[-1]["path"]) if segs else s0
            st = _State(refs, parse_tables(tables_b), upto, s0)
            with self._lock:
                self._learn(upto)
                self._state = st
                self._read_upto = upto
            if len(segs) >= SNAPSHOT_EVERY:
                self._write_snapshot(st)
            return st
        raise StoreError(f"{self.c.url}: the ref log kept changing under the reader (10 tries)")

    def load_refs(self) -> dict[tuple[str, str], Ref]:
        st = self._load()
        self._tables_loaded = dict(st.tables)
        return dict(st.refs)

    def load_tables(self) -> dict[str, Any]:
        t, self._tables_loaded = self._tables_loaded, None  # load_refs just read them
        return t if t is not None else dict(self._load().tables)

    # --- appending ---------------------------------------------------------------------------
    def _append(self, line: str, apply: Callable[[_State], None]) -> None:
        data = line.encode() + b"\n"
        if self.fence is not None:
            self.fence.check()
        with self._lock:
            if time.time() - self._known_at > REFRESH_AFTER_S:
                self._refresh()
            seq = self._known + 1
            while True:
                try:
                    self.c.put(_seg(seq), data, mode="create")
                    break
                except Exists:  # another writer has seq: go past what is there now
                    newer = self.c.list("log", offset=_seg(seq))
                    seq = (_seq(newer[-1]["path"]) if newer else seq) + 1
            self._learn(seq)
            st = self._state
            if st is not None and seq == st.upto + 1:
                apply(st)
                st.upto = seq
                self._read_upto = seq
            else:
                self._state = None  # someone else appended in between: reload to know the log
        if st is not None and self._state is st and st.upto - st.snap >= SNAPSHOT_EVERY:
            self._write_snapshot(st)

    def append(self, ref: Ref) -> None:
        line = ref.to_json()
        self._append(line, lambda st: parse_refs(line.encode(), st.refs))

    def remember(self, digest: str, value: Any) -> None:
        self._append(table_line(digest, value), lambda st: st.tables.__setitem__(digest, value))

    # --- snapshots and compaction --------------------------------------------------------------
    def _write_snapshot(self, st: _State, refs: Iterable[Ref] | None = None, tables: dict | None = None) -> None:
        if st.upto == 0:
            return
        refs = list(st.refs.values()) if refs is None else list(refs)
        tables = st.tables if tables is None else tables
        body = "".join([json.dumps({"snapshot": st.upto, "format": 1}) + "\n"] +
                       [r.to_json() + "\n" for r in refs] +
                       [table_line(d, v) + "\n" for d, v in tables.items()])
        self.c.put(_snap(st.upto), body.encode())
        older = [m["path"] for m in self.c.list("snap") if _seq(m["path"]) < st.upto]
        self.c.delete_many(older)  # a reader that picked one of these retries with ours
        st.snap = max(st.snap, st.upto)

    def compact(self, refs: Iterable[Ref], tables: dict[str, Any]) -> None:
        """A snapshot of just these, at the last segment this handle read (what the caller's refs
        reflect: appends by others after it are not in them, and still apply after it)."""
        if self.fence is not None:
            self.fence.check()
        upto = self._read_upto if self._read_upto is not None else self._load().upto
        if upto == 0:
            return  # nothing was ever appended: nothing to replace
        refs = list(refs)
        st = self._state
        new = _State({(r.stage, r.partition): r for r in refs}, dict(tables), upto, st.snap if st else 0)
        self._write_snapshot(new, refs, tables)
        with self._lock:
            if self._state is st and st is not None and st.upto == upto:
                self._state = new
        self.prune(LOG_GRACE_S)

    def prune(self, min_age: float = LOG_GRACE_S) -> int:
        """Delete segments the newest snapshot covers, once older than min_age; returns how many."""
        s0 = self._newest_snapshot()
        if not s0:
            return 0
        now = self.c.server_now()
        old = [m["path"] for m in self.c.list("log") if _seq(m["path"]) <= s0
               and now - m["last_modified"].timestamp() >= min_age]
        self.c.delete_many(old)
        return len(old)

    # --- for tests and tools: what a reader reads --------------------------------------------
    def lines(self) -> list[bytes]:
        s0 = self._newest_snapshot()
        base = (self.c.get(_snap(s0)) or b"") if s0 else b""
        datas = self.c.get_many([m["path"] for m in self.c.list("log", offset=_seg(s0))])
        refs_b, tables_b = _split(base, [d or b"" for d in datas])
        return [ln for ln in (refs_b + tables_b).splitlines() if ln.strip() and not ln.startswith(b'{"snapshot"')]


def _split(base: bytes, segments: list[bytes]) -> tuple[bytes, bytes]:
    """The ref lines and the table lines of a snapshot and the segments after it, in order."""
    refs, tables = [], []
    for chunk in [base, *segments]:
        for ln in chunk.splitlines():
            (tables if ln.startswith(_TABLE_PREFIX) else refs).append(ln)
    return b"\n".join(refs) + b"\n", b"\n".join(tables) + b"\n"


# --- the lease: lock.json with conditional puts ----------------------------------------------

class LeaseLost(LockBusy):
    """The lease was taken over (it had expired) or removed: stop committing. A LockBusy (exit 3:
    another holder has the store now), not a StoreError: nothing is wrong with the store."""


@dataclass(frozen=True)
class LeaseInfo:
    """One version of lock.json: its body, its ETag (the If-Match token) and its Last-Modified
    (server clock; for a version this process wrote, the local time of the write)."""
    body: dict
    etag: str
    modified: float

    @property
    def free(self) -> bool:
        return bool(self.body.get("released"))

    @property
    def expires(self) -> float:
        return self.modified + float(self.body.get("ttl", 0)) + 1.0  # Last-Modified has whole seconds


def read_lease(store) -> LeaseInfo | None:
    """The lease as stored now; None if there never was one. A torn or foreign body reads as
    expired."""
    c = client_of(store)
    got = c.get_meta(LEASE_PATH)
    if got is None:
        return None
    raw, meta = got
    try:
        body = json.loads(raw)
        if not isinstance(body, dict):
            raise ValueError
    except ValueError:
        body = {"host": "?", "pid": -1, "ttl": 0}
    return LeaseInfo(body, meta["e_tag"], meta["last_modified"].timestamp())


def lease_expired(store, info: LeaseInfo) -> bool:
    """Whether info has expired by the server's clock."""
    return info.free or info.expires < client_of(store).server_now()


def acquire_lease(store, body: dict, ttl: float, *, take_over: LeaseInfo | None = None) -> LeaseInfo | None:
    """Take the lease: create lock.json (If-None-Match: *), or replace a released or expired one,
    or the version `take_over` (one the caller judged stale, e.g. its holder's pid is gone on
    this host), with If-Match on that version's ETag. Returns the version now held, or None when
    another holder's unexpired lease is there or another taker won the race."""
    c = client_of(store)
    mine = {**body, "ttl": float(ttl), "nonce": uuid.uuid4().hex, "acquired": time.time()}
    data = json.dumps(mine).encode()
    for _ in range(5):
        try:
            r = c.put(LEASE_PATH, data, mode="create")
            return LeaseInfo(mine, r["e_tag"], time.time())
        except Exists:
            pass
        cur = read_lease(c)
        if cur is None:
            continue  # removed between our put and our read
        if cur.body.get("nonce") == mine["nonce"]:
            return cur  # our own create, retried by the client after a lost response
        stale = cur.free or (take_over is not None and take_over.etag == cur.etag) or lease_expired(c, cur)
        if not stale:
            return None
        try:
            r = c.put(LEASE_PATH, data, mode={"e_tag": cur.etag})
            return LeaseInfo(mine, r["e_tag"], time.time())
        except Exists:
            now = read_lease(c)
            return now if now is not None and now.body.get("nonce") == mine["nonce"] else None
    return None


def renew_lease(store, held: LeaseInfo, ttl: float | None = None) -> LeaseInfo:
    """Extend the lease held (If-Match: its ETag). LeaseLost if it is no longer ours."""
    c = client_of(store)
    body = {**held.body, "ttl": float(ttl if ttl is not None else held.body.get("ttl", 60.0)),
            "renewed": time.time(), "beat": int(held.body.get("beat", 0)) + 1}
    try:
        r = c.put(LEASE_PATH, json.dumps(body).encode(), mode={"e_tag": held.etag})
        return LeaseInfo(body, r["e_tag"], time.time())
    except Exists:
        cur = read_lease(c)
        if cur is not None and cur.body == body:
            return cur  # our renewal, retried after a lost response
        who = "removed" if cur is None else ("released" if cur.free else
                                             f"taken over by {cur.body.get('host')}:{cur.body.get('pid')}")
        raise LeaseLost(f"{c.url}: the store lease was {who}") from None


def release_lease(store, held: LeaseInfo) -> bool:
    """Mark the lease released (If-Match: its ETag); False if it was no longer ours."""
    c = client_of(store)
    tomb = {"released": True, "host": held.body.get("host"), "pid": held.body.get("pid"), "ttl": 0,
            "nonce": uuid.uuid4().hex, "at": time.time()}
    try:
        c.put(LEASE_PATH, json.dumps(tomb).encode(), mode={"e_tag": held.etag})
        return True
    except Exists:
        return False


LEASE_TTL_ENV = "DOUGHBUILD_S3_LEASE_TTL"
DEFAULT_LEASE_TTL_S = 60.0


def lease_ttl(env=None) -> float:
    """DOUGHBUILD_S3_LEASE_TTL (seconds, at least 3; default 60): how long a build's lease lasts
    unrenewed. Shorter: a killed build's lease frees sooner; longer: rides out longer outages."""
    env = os.environ if env is None else env
    raw = env.get(LEASE_TTL_ENV, "").strip()
    if not raw:
        return DEFAULT_LEASE_TTL_S
    try:
        ttl = float(raw)
    except ValueError:
        ttl = 0.0
    if not 3.0 <= ttl < 1e7:
        raise StoreError(f"{LEASE_TTL_ENV}={raw!r}: expected seconds, at least 3 (default {DEFAULT_LEASE_TTL_S:.0f})")
    return ttl


class S3Lease:
    """lock.Lease's interface on S3 (acquire(wait, say, timeout), release(), holder(),
    is_stale()), with a heartbeat that renews every ttl/3; `lost` is set if a renewal finds
    the lease taken over, and the build must then stop committing: check() raises LeaseLost
    from then on (fence_commits makes every ref append call it), and also when no renewal has
    succeeded for a whole ttl (a paused process, a long outage: another build may hold it now)
    and one more renewal, tried then, fails."""

    POLL_S = 1.0

    def __init__(self, store_root, command: str = "build", ttl: float | None = None):
        self.c = client_of(store_root)
        self.path = f"{self.c.url}/{LEASE_PATH}"
        self.command = command
        self.ttl = lease_ttl() if ttl is None else ttl
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self.held: LeaseInfo | None = None
        self.lost = threading.Event()
        self.lost_why = ""
        self.lost_at: float | None = None
        self._valid_until = 0.0      # monotonic: the held version cannot have expired before this
        self._renew_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _body(self) -> dict:
        return {"host": self.host, "pid": self.pid, "command": self.command}

    def holder(self) -> dict | None:
        info = read_lease(self.c)
        return None if info is None or info.free else {**info.body, "expires": info.expires}

    def is_stale(self, h: dict) -> str | None:
        from .lock import _pid_alive

        if h.get("expires", 0) < self.c.server_now():
            return f"expired at {time.strftime('%H:%M:%S', time.localtime(h.get('expires', 0)))}"
        if h.get("host") == self.host and not _pid_alive(int(h.get("pid", -1))):
            return f"holder pid {h.get('pid')} is no longer running"
        return None

    def acquire(self, wait: bool = True, say: Callable[[str], None] = lambda m: None,
                timeout: float | None = None) -> None:
        from .lock import StoreNotWritable

        t0 = time.time()
        told = False
        while True:
            sent = time.monotonic()
            try:
                self.held = acquire_lease(self.c, self._body(), self.ttl)
                if self.held is None:
                    cur = read_lease(self.c)
                    if cur is not None and not cur.free and cur.body.get("host") == self.host:
                        why = self.is_stale({**cur.body, "expires": cur.expires})
                        if why:
                            say(f"store lock: taking over a stale lease from {cur.body.get('host')}:"
                                f"{cur.body.get('pid')} ({why})")
                            sent = time.monotonic()
                            self.held = acquire_lease(self.c, self._body(), self.ttl, take_over=cur)
            except S3Refused as e:
                raise StoreNotWritable(f"store {self.c.url} is not writable: {e}") from None
            if self.held is not None:
                break
            h = self.holder() or {}
            msg = (f"store is locked by {h.get('command', '?')} on {h.get('host')} pid {h.get('pid')} "
                   f"(lease {self.path})")
            if not wait:
                raise LockBusy(msg)
            if timeout is not None and time.time() - t0 > timeout:
                raise LockBusy(msg + f"; gave up after {timeout:.0f} s")
            if not told:
                say(msg + "; waiting for it (use --no-wait to fail at once)")
                told = True
            time.sleep(self.POLL_S)
        self._valid_until = sent + self.ttl
        self.lost.clear()
        self.lost_why, self.lost_at = "", None
        self._stop.clear()
        self._thread = threading.Thread(target=self._heartbeat, daemon=True, name="doughbuild-s3-lease")
        self._thread.start()

    def _renew(self) -> None:
        """One renewal; LeaseLost (and `lost` set) if the lease is no longer ours."""
        with self._renew_lock:
            if self.held is None:
                return
            if self.lost.is_set():  # lost by another caller (the heartbeat, or a check) a moment before
                raise LeaseLost(self.lost_why)
            sent = time.monotonic()
            try:
                self.held = renew_lease(self.c, self.held, self.ttl)
            except LeaseLost as e:
                self._lose(str(e))
                raise
            self._valid_until = sent + self.ttl

    def _lose(self, why: str) -> None:
        self.lost_why, self.lost_at = why, time.time()
        self.lost.set()

    def _heartbeat(self) -> None:
        while not self._stop.wait(self.ttl / 3):
            try:
                self._renew()
            except LeaseLost:
                return
            except StoreError:
                continue  # a network blip: try again at the next beat (the ttl allows two misses)

    def check(self) -> None:
        """LeaseLost unless this lease is held and cannot have been taken over; a no-op when it
        is not held (before acquire, after release)."""
        if not self.lost.is_set():
            if self.held is None or time.monotonic() < self._valid_until:
                return
            try:  # no renewal for a whole ttl: it may have expired; renew now or stop
                self._renew()
                return
            except LeaseLost:
                pass
            except StoreError as e:
                self._lose(f"{self.path}: the store lease was not renewed for {self.ttl:.0f} s and cannot be now ({e})")
        raise LeaseLost(f"{self.lost_why} while this {self.command} held it; it stopped committing (what it "
                        f"committed stands); run it again once the other holder is done")

    def release(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._renew_lock:
            if self.held is not None and not self.lost.is_set():
                release_lease(self.c, self.held)
            self.held = None


def fence_commits(store, lease: S3Lease) -> None:
    """Make every ref (and table) append of this store call lease.check() first: once the lease
    is lost no commit starts (gc's grace bounds what an unfenced writer could name). An object
    store has no fencing token, so one append already past its check when the process was
    paused can still land as it resumes; the next one stops."""
    log = getattr(store, "log", None)
    if isinstance(log, S3RefLog):
        log.fence = lease


class LeaseWatch:
    """An executor that stops the build as soon as the lease is lost: wait() raises LeaseLost
    (checked every POLL_S while units run), and so does a commit (fence_commits)."""

    POLL_S = 0.5

    def __init__(self, inner, lease: S3Lease):
        self.inner = inner
        self.lease = lease
        self.slots = inner.slots
        self.lost_retries = getattr(inner, "lost_retries", 0)  # the runner's, for a pool's dead worker

    def submit(self, fn, task, priority):
        self.lease.check()
        return self.inner.submit(fn, task, priority)

    def wait(self, pending):
        import concurrent.futures as cf

        if not all(isinstance(f, cf.Future) for f in pending):  # dask futures: the commit fence stops it
            done = self.inner.wait(pending)
            self.lease.check()
            return done
        while True:
            self.lease.check()
            done = cf.wait(pending, timeout=self.POLL_S, return_when=cf.FIRST_COMPLETED).done
            if done:
                self.lease.check()
                return done

    def result(self, fut) -> dict:
        return self.inner.result(fut)

    def close(self, now: bool = False) -> None:
        self.inner.close(now)


# --- gc on S3 ----------------------------------------------------------------------------------

def gc(store, *, grace: float = GC_GRACE_S, dry_run: bool = False,
       select: Callable[[Any, list], list] | None = None) -> dict:
    """Delete artifacts no ref names whose manifest is older than `grace` seconds (server clock),
    then what killed writers left (clear_staging with the same grace), then compact the log.
    `select(store, dead)` may keep part of the run cache (cli's --keep-last / --older-than).
    The caller holds the lease. Returns {"removed" or "would_remove": n, "bytes": b,
    "kept_young": unnamed artifacts spared by the grace, "staging": intents cleared}."""
    arts: S3Artifacts = store.artifacts
    store.reload()
    live = {(s, r.key) for (s, _), r in store.refs.items()}
    now = arts.c.server_now()
    dead, young = [], 0
    for m in arts.c.list("present"):
        parts = m["path"].split("/")
        if len(parts) != 3 or (parts[1], parts[2]) in live:
            continue
        if now - m["last_modified"].timestamp() < grace:
            young += 1
        else:
            dead.append((parts[1], parts[2]))
    if select is not None:
        dead = list(select(store, dead))
    manifests = arts.c.get_many([arts._manifest_path(s, k) for s, k in dead])
    size = sum(json.loads(raw).get("bytes", 0) for raw in manifests if raw)
    staged = 0
    if not dry_run:
        store.reload_if_changed()  # a ref committed since we looked keeps what it names
        live = {(s, r.key) for (s, _), r in store.refs.items()}
        dead = [d for d in dead if d not in live]
        with ThreadPoolExecutor(8) as ex:  # not the shared pool: remove() may use it
            for f in [ex.submit(_remove_quietly, arts, s, k) for s, k in dead]:
                f.result()
        staged = arts.clear_staging(grace)
        store.compact()
    return {"would_remove" if dry_run else "removed": len(dead), "bytes": size, "kept_young": young,
            "staging": staged}


def _remove_quietly(arts: S3Artifacts, stage: str, key: str) -> None:
    try:
        arts.remove(stage, key)
    except MissingArtifact:
        pass  # removed by someone else meanwhile


def is_s3(root) -> bool:
    """Whether a store root (Store.root, or a pipeline's `store:`) is on S3."""
    return str(root).startswith("s3://")
