"""Compatibility: open a published dataset with zarr-python 2.18 in its own virtual env.

    python benchmarks/compat.py [DATASET]   (default: a small synthetic publish)

diffusion_policy pins zarr 2, so its ReplayBuffer readers must open our datasets. This
makes a venv with zarr==2.18.*, reads every array, and checks shapes, the episode index
and the split; it exits non-zero on any mismatch.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import textwrap
import venv
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import publish_inputs  # noqa: E402

READER = textwrap.dedent("""
    import sys, zarr, numpy as np
    assert zarr.__version__.startswith("2.18"), zarr.__version__
    g = zarr.open_group(sys.argv[1], mode="r")
    S = g["data/shell"].shape[0]
    for k in ("shell", "volumetric", "action", "has_action"):
        assert g["data"][k].shape[0] == S, k
    ends = g["meta/episode_ends"][:]
    assert ends[-1] == S and (np.diff(ends) > 0).all()
    split = g["meta/split"][:]
    assert set(split) <= {"train", "test", "mixed"} and len(split) == len(ends)
    assert g["dense/offsets"][-1] == g["dense/points"].shape[0]
    print("zarr", zarr.__version__, "read", S, "states,", len(ends), "episodes; split", dict(zip(*np.unique(split, return_counts=True))))
""")


def synthetic(work: Path) -> Path:
    from doughbuild.publish import export
    from doughbuild.store import Store
    from stages.publish import PublishParams, publish

    out = publish(*publish_inputs(50, dense=500), {}, PublishParams())
    store = Store(work / "store.zarr")
    store.write_artifact("publish", "k", out, {"stage": "publish"})
    return export(store, "publish", "k", work / "published" / "dough", {})[0]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dataset", nargs="?", type=Path, help="a published dataset (default: a small synthetic publish)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="doughbuild-compat-"))
    dataset = args.dataset or synthetic(work)
    env = work / "zarr2"
    venv.create(env, with_pip=True)
    py = env / "bin" / "python"
    subprocess.run([py, "-m", "pip", "install", "-q", "zarr==2.18.*", "numpy"], check=True)
    r = subprocess.run([py, "-c", READER, str(dataset)], capture_output=True, text=True)
    print(r.stdout.strip() or r.stderr.strip())
    print("zarr 2.18 compatibility:", "PASS" if r.returncode == 0 else "FAIL")
    sys.exit(r.returncode)


if __name__ == "__main__":
    main()
