"""Export a dataset-level artifact as a versioned, immutable zarr v2 dataset.

    artifacts/published/NAME/vN.zarr   one complete version; never modified after the rename
    artifacts/published/NAME/latest    text file "vN", replaced atomically after vN is complete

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


def versions(dest: Path) -> list[int]:
    if not dest.exists():
        return []
    return sorted(int(p.name[1:-5]) for p in dest.glob("v*.zarr") if p.name[1:-5].isdigit())


def latest(dest: Path) -> Path | None:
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


def export(store: Store, stage: str, key: str, dest: Path, lineage: dict, digest: str) -> tuple[Path, str]:
    """Publish the artifact (stage, key) whose content digest is `digest` under dest.
    Returns (path, what): "created" a new version; "unchanged" (latest holds this dataset);
    "reverted" (an older version holds it: latest points back at it, no duplicate)."""
    import numcodecs
    import zarr
    from zarr.storage import LocalStore

    dest.mkdir(parents=True, exist_ok=True)
    cur = latest(dest)
    if cur is not None and cur.exists() and _digest_of(cur) == digest:
        return cur, "unchanged"
    for n in reversed(versions(dest)):
        if _digest_of(dest / f"v{n}.zarr") == digest:
            _point_latest(dest, n)
            return dest / f"v{n}.zarr", "reverted"
    art = store.read_artifact(stage, key)
    attrs = dict(art.pop("attrs"))
    dims = attrs.pop("dims", {})
    n = (versions(dest) or [0])[-1] + 1
    tmp = dest / f".v{n}.zarr.tmp-{uuid.uuid4().hex[:8]}"
    root = zarr.open_group(store=LocalStore(str(tmp)), mode="w", zarr_format=2)
    blosc = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)  # lz4: fast to load
    for name in sorted(art):
        a = np.ascontiguousarray(art[name])
        rows = max(1, CHUNK_BYTES // max(1, a[0].nbytes if a.ndim and len(a) else 1)) if a.ndim else None
        chunks = (min(rows, max(1, a.shape[0])),) + a.shape[1:] if a.ndim else ()
        # No fill value: every chunk is written, and a fill value of False/0 makes xarray's
        # default decoding mask real zeros as NaN (bool flags turn to object, ints to float).
        arr = root.create_array(name, shape=a.shape, dtype=a.dtype, chunks=chunks, compressors=blosc,
                                fill_value=None)
        arr[...] = a
        arr.attrs["_ARRAY_DIMENSIONS"] = dims.get(name, [f"{name.replace('/', '_')}_{i}" for i in range(a.ndim)])
    root.attrs.update({**attrs, "source_stage": stage, "source_key": key, "dataset_digest": digest, "version": n,
                       "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                       "doughbuild_version": __version__, "lineage": lineage})
    zarr.consolidate_metadata(LocalStore(str(tmp)), zarr_format=2)
    final = dest / f"v{n}.zarr"
    os.rename(tmp, final)
    _point_latest(dest, n)
    return final, "created"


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
    return {"pipeline_digest": digest_text(canonical(pipeline.spec.model_dump(mode="json"))),
            "stage_keys": keys, "source_digests": sources}
