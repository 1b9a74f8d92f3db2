"""Publish benchmark: time to publish per 1k states, and load of the whole dataset into RAM.

    python benchmarks/publish.py [--states 2000]

The publish stage and the zarr v2 export run on synthetic states of the real shapes
(1024 x 3 shell and volumetric clouds, ~8k-point dense clouds, 11-D actions). The load is
what a training job does (every array into numpy), against np.load of the same arrays.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from doughbuild.publish import export  # noqa: E402
from doughbuild.store import Store  # noqa: E402
from stages.publish import PublishParams, publish  # noqa: E402


def inputs(states: int, per_episode: int = 5, dense: int = 8000):
    rng = np.random.default_rng(0)
    kf, sh, vo, de = {}, {}, {}, {}
    for e in range(states // per_episode):
        ep = f"s00_e{e:04d}"
        kf[ep] = {"actions": rng.normal(size=(per_episode - 1, 11)).astype(np.float32),
                  "attrs": {"partitions": [str(k) for k in range(per_episode)], "session": "s00"}}
        for k in range(per_episode):
            p = f"{ep}/{k}"
            sh[p] = {"points": rng.normal(size=(1024, 3)).astype(np.float32)}
            vo[p] = {"points": rng.normal(size=(1024, 3)).astype(np.float32)}
            de[p] = {"points": rng.normal(size=(dense, 3)).astype(np.float32)}
    return kf, sh, vo, de


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--states", type=int, default=2000)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="doughbuild-pub-"))
    kf, sh, vo, de = inputs(args.states)
    t = time.perf_counter()
    out = publish(kf, sh, vo, de, {}, PublishParams())
    t_stage = time.perf_counter() - t
    store = Store(work / "store.zarr")
    t = time.perf_counter()
    store.write_artifact("publish", "k", out, {"stage": "publish"})
    t_store = time.perf_counter() - t
    t = time.perf_counter()
    path, _ = export(store, "publish", "k", work / "published" / "dough", {})
    t_export = time.perf_counter() - t
    S = out["data/shell"].shape[0]
    total = t_stage + t_store + t_export
    print(f"states: {S}; publish stage {t_stage:.2f} s, store write {t_store:.2f} s, export {t_export:.2f} s")
    print(f"publish time per 1k states: {total / S * 1000:.2f} s")

    import zarr

    arrays = {k: v for k, v in out.items() if k != "attrs"}
    npz = work / "same.npz"
    np.savez(npz, **{k.replace("/", "__"): v for k, v in arrays.items()})
    best_z, best_n = 1e9, 1e9
    for _ in range(3):
        t = time.perf_counter()
        g = zarr.open_group(str(path), mode="r")
        loaded = {k: g[k][...] for k in arrays}
        best_z = min(best_z, time.perf_counter() - t)
        t = time.perf_counter()
        with np.load(npz) as f:
            loaded_n = {k: f[k] for k in f.files}
        best_n = min(best_n, time.perf_counter() - t)
    nbytes = sum(v.nbytes for v in loaded.values())
    # The round trip is exact: every published array reads back bit for bit.
    bad = [k for k in arrays if loaded[k].dtype != arrays[k].dtype or loaded[k].tobytes() != arrays[k].tobytes()]
    assert not bad and len(loaded_n) == len(arrays), f"arrays that do not read back exactly: {bad}"
    print(f"load whole dataset into RAM ({nbytes / 1e6:.0f} MB): zarr {best_z:.3f} s, np.load {best_n:.3f} s, "
          f"ratio {best_z / best_n:.2f}")


if __name__ == "__main__":
    main()
