"""Export a dataset-level artifact as a versioned, immutable zarr v2 dataset.

    artifacts/published/NAME/vN.zarr   one complete version; never modified after the rename
    artifacts/published/NAME/latest    text file "vN", replaced atomically after vN is complete

or the same under s3://BUCKET/PREFIX/NAME (`publish --to`). An object store renames nothing,
so there a version is written in place, in an order that makes it appear whole or not at all:
the writer claims vN.zarr by creating vN.zarr/.zgroup with If-None-Match: * (of two writers
one gets N, the other N+1), uploads every array's objects, then the root .zattrs, then
.zmetadata (consolidated metadata) last: a version is complete iff its .zmetadata exists, and
only a complete version is ever named by `latest`, which is put after it. A killed writer
leaves a claimed, incomplete vN that nothing names; its number is never reused.

zarr_format=2 so zarr-python 2.18 readers (diffusion_policy pins zarr 2) open it too.
Chunks split the first axis only, at about 1.5 MB, Blosc-lz4 compressed (loads fast: training reads it all); every array carries
`_ARRAY_DIMENSIONS` so `xarray.open_zarr` works. Re-publishing an unchanged artifact
creates no version: each version records the content digest of the artifact it came from
(`dataset_digest`), and a dataset equal to an older version's (a parameter switched back)
points `latest` back at that version instead of writing a duplicate.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from pathlib import Path

import numpy as np

from . import __version__
from .keys import canonical, digest_text
from .store import Store

CHUNK_BYTES = 3 << 19  # 1.5 MB


def versions(dest: Path | str) -> list[int]:
    """The complete versions' numbers, oldest first."""
    if _is_url(dest):
        return sorted(_S3Dataset(str(dest)).complete())
    if not dest.exists():
        return []
    return sorted(int(p.name[1:-5]) for p in dest.glob("v*.zarr") if p.name[1:-5].isdigit())


def latest(dest: Path | str) -> Path | str | None:
    """The version `latest` names (a path, or a URL on S3); None when there is none."""
    if _is_url(dest):
        d = _S3Dataset(str(dest))
        name = d.latest_name()
        return None if name is None else f"{d.url}/{name}.zarr"
    f = dest / "latest"
    if not f.exists():
        return None
    return dest / (f.read_text().strip() + ".zarr")


def _digest_of(version: Path) -> str | None:
    try:
        return json.loads((version / ".zattrs").read_text()).get("dataset_digest")
    except (OSError, ValueError):
        return None


def _point_latest(dest: Path, version: int) -> None:
    pointer = dest / f".latest.tmp-{uuid.uuid4().hex[:6]}"
    pointer.write_text(f"v{version}\n")
    os.replace(pointer, dest / "latest")


def export(store: Store, stage: str, key: str, dest: Path | str, lineage: dict, digest: str,
           progress=None) -> tuple[Path | str, str]:
    """Publish the artifact (stage, key) whose content digest is `digest` under dest (a folder,
    or an s3:// URL). Returns (path or URL, what): "created" a new version; "unchanged" (latest
    holds this dataset); "reverted" (an older version holds it: latest points back at it, no
    duplicate). progress(done, total, item), if given, is called as arrays are written (and,
    on S3, as files are uploaded)."""
    progress = progress or (lambda done, total, item: None)
    if _is_url(dest):
        return _export_s3(store, stage, key, str(dest), lineage, digest, progress)
    dest.mkdir(parents=True, exist_ok=True)
    cur = latest(dest)
    if cur is not None and cur.exists() and _digest_of(cur) == digest:
        return cur, "unchanged"
    for n in reversed(versions(dest)):
        if _digest_of(dest / f"v{n}.zarr") == digest:
            _point_latest(dest, n)
            return dest / f"v{n}.zarr", "reverted"
    n = (versions(dest) or [0])[-1] + 1
    tmp = dest / f".v{n}.zarr.tmp-{uuid.uuid4().hex[:8]}"
    _write_version(store, stage, key, tmp, lineage, digest, n, progress)
    final = dest / f"v{n}.zarr"
    os.rename(tmp, final)
    _point_latest(dest, n)
    return final, "created"


def _write_version(store: Store, stage: str, key: str, folder: Path, lineage: dict, digest: str, n: int,
                   progress) -> None:
    """Version n of the dataset, as a zarr v2 group in a local folder."""
    import numcodecs
    import zarr
    from zarr.storage import LocalStore

    art = store.read_artifact(stage, key)
    attrs = dict(art.pop("attrs"))
    dims = attrs.pop("dims", {})
    root = zarr.open_group(store=LocalStore(str(folder)), mode="w", zarr_format=2)
    blosc = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)  # lz4: fast to load
    names = sorted(art)
    progress(0, len(names), "")
    for i, name in enumerate(names):
        a = np.ascontiguousarray(art[name])
        rows = max(1, CHUNK_BYTES // max(1, a[0].nbytes if a.ndim and len(a) else 1)) if a.ndim else None
        chunks = (min(rows, max(1, a.shape[0])),) + a.shape[1:] if a.ndim else ()
        # No fill value: every chunk is written, and a fill value of False/0 makes xarray's
        # default decoding mask real zeros as NaN (bool flags turn to object, ints to float).
        arr = root.create_array(name, shape=a.shape, dtype=a.dtype, chunks=chunks, compressors=blosc,
                                fill_value=None)
        arr[...] = a
        arr.attrs["_ARRAY_DIMENSIONS"] = dims.get(name, [f"{name.replace('/', '_')}_{d}" for d in range(a.ndim)])
        progress(i + 1, len(names), name)
    root.attrs.update({**attrs, "source_stage": stage, "source_key": key, "dataset_digest": digest, "version": n,
                       "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                       "doughbuild_version": __version__, "lineage": lineage})
    zarr.consolidate_metadata(LocalStore(str(folder)), zarr_format=2)


# --- on S3 ---------------------------------------------------------------------------------------

def _is_url(dest) -> bool:
    return isinstance(dest, str) and dest.startswith("s3://")


ROOT_LAST = (".zattrs", ".zmetadata")  # uploaded after everything else, in this order


class _S3Dataset:
    """s3://BUCKET/PREFIX/NAME: vN.zarr/ versions and the `latest` object."""

    def __init__(self, url: str):
        from .store_s3 import S3Client

        self.c = S3Client(url)
        self.url = self.c.url

    def claimed(self) -> list[int]:
        """Every version number a writer claimed (complete or not)."""
        import obstore

        try:
            listing = obstore.list_with_delimiter(self.c.store)
        except Exception as e:
            raise self.c._err(e, "LIST", "") from None
        names = [p.rstrip("/").rsplit("/", 1)[-1] for p in listing["common_prefixes"]]
        return sorted(int(n[1:-5]) for n in names if n.startswith("v") and n.endswith(".zarr") and n[1:-5].isdigit())

    def complete(self) -> dict[int, str | None]:
        """Complete versions (those with .zmetadata) -> their dataset_digest."""
        nums = self.claimed()
        metas = self.c.get_many([f"v{n}.zarr/.zmetadata" for n in nums])
        out = {}
        for n, raw in zip(nums, metas):
            if raw is None:
                continue  # claimed by a writer that did not finish: never named
            try:
                out[n] = json.loads(raw)["metadata"][".zattrs"].get("dataset_digest")
            except (ValueError, KeyError, TypeError, AttributeError):
                out[n] = None
        return out

    def latest_name(self) -> str | None:
        raw = self.c.get("latest")
        return None if raw is None else raw.decode(errors="replace").strip()

    def point_latest(self, n: int) -> None:
        self.c.put("latest", f"v{n}\n".encode())

    def claim(self, n: int) -> int:
        """The first free number from n on, claimed (vN.zarr/.zgroup created with If-None-Match: *)."""
        from .store_s3 import Exists

        while True:
            try:
                group = json.dumps({"zarr_format": 2}, indent=2).encode()  # as zarr writes it
                self.c.put(f"v{n}.zarr/.zgroup", group, mode="create")
                return n
            except Exists:
                n += 1

    def upload(self, n: int, folder: Path, progress) -> None:
        files = {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*")) if p.is_file()}
        first = [r for r in files if r not in ROOT_LAST and r != ".zgroup"]
        for i in range(0, len(first), 64):  # in parallel, a bounded batch in memory at a time
            self.c.put_many({f"v{n}.zarr/{r}": files[r].read_bytes() for r in first[i:i + 64]})
            progress(min(i + 64, len(first)), len(first), "upload")
        for r in ROOT_LAST:  # the attributes, then the consolidated metadata: now it is complete
            self.c.put(f"v{n}.zarr/{r}", files[r].read_bytes())


def check_destination(url: str) -> None:
    """Fail before any work when the destination URL is malformed or its bucket cannot be listed."""
    from .store import StoreError

    d = _S3Dataset(url)
    try:
        d.claimed()
    except StoreError as e:
        if "404" in str(e) or "NoSuchBucket" in str(e):
            raise StoreError(f"{d.url}: no such bucket '{d.c.bucket}' (check the name and AWS_ENDPOINT_URL)") from None
        raise


def _export_s3(store: Store, stage: str, key: str, url: str, lineage: dict, digest: str,
               progress) -> tuple[str, str]:
    import shutil
    import tempfile

    d = _S3Dataset(url)
    done = d.complete()
    cur = d.latest_name()
    if cur and cur.startswith("v") and cur[1:].isdigit() and done.get(int(cur[1:]), "") == digest:
        return f"{d.url}/{cur}.zarr", "unchanged"
    for n in sorted(done, reverse=True):
        if done[n] == digest:
            d.point_latest(n)
            return f"{d.url}/v{n}.zarr", "reverted"
    n = d.claim((d.claimed() or [0])[-1] + 1)
    tmp = Path(tempfile.mkdtemp(prefix=f"doughbuild-publish-v{n}-"))
    try:
        _write_version(store, stage, key, tmp / "v.zarr", lineage, digest, n, progress)
        d.upload(n, tmp / "v.zarr", progress)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    d.point_latest(n)
    return f"{d.url}/v{n}.zarr", "created"


def lineage(store: Store, pipeline, stage: str) -> dict:
    """Pipeline digest, each partition's stage keys, and the source digests they came from."""
    from .config import stage_inputs

    keys: dict[str, dict[str, str]] = {}
    sources: dict[str, dict[str, str]] = {}
    for (st, part), ref in sorted(store.refs.items()):
        if ref.status != "ok" or st == stage or st not in pipeline.spec.stages:
            continue
        keys.setdefault(part, {})[st] = ref.key
        for arg, (kind, name) in stage_inputs(pipeline.spec.stages[st]).items():
            if kind != "stage" and arg in ref.inputs:
                sources.setdefault(part, {})[f"{kind}.{name}"] = ref.inputs[arg]
    return {"pipeline_digest": digest_text(canonical(pipeline.spec_json)),
            "stage_keys": keys, "source_digests": sources}
