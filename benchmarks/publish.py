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
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import publish_inputs, timed, timings  # noqa: E402
from doughbuild.publish import export  # noqa: E402
from doughbuild.store import Store  # noqa: E402
from stages.publish import PublishParams, publish  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--states", type=int, default=2000)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="doughbuild-pub-"))
    kf, sh, vo, de = publish_inputs(args.states)
    t_stage, out = timed(lambda: publish(kf, sh, vo, de, {}, PublishParams()))
    store = Store(work / "store.zarr")
    t_store, _ = timed(lambda: store.write_artifact("publish", "k", out, {"stage": "publish"}))
    t_export, (path, _) = timed(lambda: export(store, "publish", "k", work / "published" / "dough", {}))
    S = out["data/shell"].shape[0]
    total = t_stage + t_store + t_export
    print(f"states: {S}; publish stage {t_stage:.2f} s, store write {t_store:.2f} s, export {t_export:.2f} s")
    print(f"publish time per 1k states: {total / S * 1000:.2f} s")

    import zarr

    arrays = {k: v for k, v in out.items() if k != "attrs"}
    npz = work / "same.npz"
    np.savez(npz, **{k.replace("/", "__"): v for k, v in arrays.items()})
    def load_zarr():
        g = zarr.open_group(str(path), mode="r")
        return {k: g[k][...] for k in arrays}

    def load_npz():
        with np.load(npz) as f:
            return {k: f[k] for k in f.files}

    zarr_runs, npz_runs = timings(3, load_zarr, load_npz)
    best_z, best_n, loaded, loaded_n = zarr_runs.best, npz_runs.best, zarr_runs.result, npz_runs.result
    nbytes = sum(v.nbytes for v in loaded.values())
    # The round trip is exact: every published array reads back bit for bit.
    bad = [k for k in arrays if loaded[k].dtype != arrays[k].dtype or loaded[k].tobytes() != arrays[k].tobytes()]
    assert not bad and len(loaded_n) == len(arrays), f"arrays that do not read back exactly: {bad}"
    print(f"load whole dataset into RAM ({nbytes / 1e6:.0f} MB): zarr {best_z:.3f} s, np.load {best_n:.3f} s, "
          f"ratio {best_z / best_n:.2f}")


if __name__ == "__main__":
    main()
