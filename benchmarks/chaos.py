"""Chaos: kill -9 the build client at random moments, then rebuild, verify and check that
nothing already finished was recomputed.

    python benchmarks/chaos.py [--trials 20] [--episodes 20] [--seed 0]

Every trial changes a parameter (so there is work), starts `doughbuild build -j 2`, kills it
(SIGKILL, no cleanup) after a random delay, then reruns it to completion. It counts as an
inconsistency: a rerun that fails, `verify` finding a corrupt artifact, a staging leftover
after the rerun, or a unit recomputed although its artifact had been committed before the
kill. The total must be 0.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import doughbuild, json_output, make_project, start_doughbuild  # noqa: E402
from doughbuild.store import Store  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="doughbuild-chaos-"))
    p = make_project(work, args.episodes, 12, busy=0.02)
    store_dir = work / "artifacts" / "store.zarr"
    # Start from a completed build, so every trial has both finished and unfinished work.
    doughbuild("build", "-q", "-j", "2", "-p", p)
    bad = {"rerun_failed": 0, "corrupt": 0, "staging_left": 0, "recomputed": 0}
    for trial in range(args.trials):
        sets = ["--set", f"s05.step={trial + 1}"]
        proc = start_doughbuild("build", "-q", "-j", "2", *sets, "-p", p)
        delay = rng.uniform(0.5, 4.0)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        before = {k: r.key for k, r in Store(store_dir).refs.items() if r.status == "ok"}
        log = store_dir / "refs.log"
        offset = log.stat().st_size if log.exists() else 0  # a kill before the first commit
        out = doughbuild("build", "-q", "--json", "-j", "2", *sets, "-p", p, check=False)
        if out.returncode != 0:
            bad["rerun_failed"] += 1
            print(f"trial {trial + 1:2d}: RERUN FAILED (exit {out.returncode}): {out.stdout[-800:]} {out.stderr[-1500:]}")
            continue
        res = json_output(out)
        # A ref line the rerun appended for a (unit, key) already committed before the kill
        # means finished work was redone.
        with open(store_dir / "refs.log", "rb") as f:
            f.seek(offset)
            appended = [json.loads(x) for x in f.read().splitlines() if x.strip()]
        bad["recomputed"] += sum(1 for d in appended if before.get((d["stage"], d["partition"])) == d["key"])
        v = doughbuild("verify", "--json", "-p", p, check=False)
        bad["corrupt"] += len(json.loads(v.stdout)["corrupt"]) if v.stdout else 1
        bad["staging_left"] += sum(1 for _ in (store_dir / "staging").iterdir())
        print(f"trial {trial + 1:2d}: killed after {delay:.2f} s; rerun built {res['built']}, "
              f"restored {res['restored']}, fresh {res['fresh']}")
    total = sum(bad.values())
    print(f"trials: {args.trials}; inconsistencies: {total} {bad}")
    print(json.dumps({"trials": args.trials, "inconsistencies": total, **bad}))
    sys.exit(1 if total else 0)


if __name__ == "__main__":
    main()
