"""Chaos: kill -9 the build client at random moments, then rebuild, verify and check that
nothing already finished was recomputed.

    python benchmarks/chaos.py [--trials 20] [--episodes 20] [--seed 0] [--store s3://BUCKET/PREFIX]

Every trial changes a parameter (so there is work), starts `doughbuild build -j 2`, kills it
(SIGKILL, no cleanup) after a random delay, then reruns it to completion. It counts as an
inconsistency: a rerun that fails, `verify` finding a corrupt artifact, a staging leftover
after the rerun (local store), or a unit recomputed although its artifact had been committed
before the kill. The total must be 0. On an S3 store (`--store`, AWS variables as for any
command; benchmarks/s3.py runs it on a SeaweedFS of its own) a killed writer's staging intent
stays for gc's grace period by design: those are counted, not inconsistencies.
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
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import doughbuild, json_output, make_project, start_doughbuild  # noqa: E402
from doughbuild.store import Store  # noqa: E402


class RefLog:
    """The refs a store's log gained since a mark: refs.log's size on a local store, the newest
    log segment on S3."""

    def __init__(self, where: Path | str):
        self.where = where
        self.s3 = isinstance(where, str)

    def mark(self) -> int:
        if self.s3:
            segs = Store(self.where, create=False).log.c.list("log")
            return int(segs[-1]["path"].rsplit("/", 1)[1]) if segs else 0
        log = Path(self.where) / "refs.log"
        return log.stat().st_size if log.exists() else 0  # a kill before the first commit

    def since(self, mark: int) -> list[dict]:
        if self.s3:
            from doughbuild.store_s3 import _seg

            c = Store(self.where, create=False).log.c
            datas = c.get_many([m["path"] for m in c.list("log", offset=_seg(mark))])
            lines = [ln for d in datas if d for ln in d.splitlines()]
        else:
            with open(Path(self.where) / "refs.log", "rb") as f:
                f.seek(mark)
                lines = f.read().splitlines()
        return [json.loads(x) for x in lines if x.strip() and not x.startswith(b'{"d":')]

    def staging(self) -> int:
        if self.s3:
            return len(Store(self.where, create=False).artifacts.c.list("staging"))
        return sum(1 for _ in (Path(self.where) / "staging").iterdir())


def run_trials(p: Path, where: Path | str, trials: int, rng: random.Random, store_args: list[str],
               env: dict | None = None, say: Callable[[str], None] = print) -> dict:
    """`trials` kill -9 trials on the built project p whose store is `where` (a folder, or an
    s3:// URL passed as `--store`). Returns the counts; "inconsistencies" must be 0."""
    log = RefLog(where)
    bad = {"rerun_failed": 0, "corrupt": 0, "staging_left": 0, "recomputed": 0}
    kept = 0
    for trial in range(trials):
        sets = ["--set", f"s05.step={trial + 1}"]
        proc = start_doughbuild("build", "-q", "-j", "2", *sets, *store_args, "-p", p, env=env)
        delay = rng.uniform(0.5, 4.0)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        before = {k: r.key for k, r in Store(where).refs.items() if r.status == "ok"}
        mark = log.mark()
        out = doughbuild("build", "-q", "--json", "-j", "2", *sets, *store_args, "-p", p, check=False, env=env,
                         timeout=600)
        if out.returncode != 0:
            bad["rerun_failed"] += 1
            say(f"trial {trial + 1:2d}: RERUN FAILED (exit {out.returncode}): {out.stdout[-800:]} {out.stderr[-1500:]}")
            continue
        res = json_output(out)
        # A ref the rerun appended for a (unit, key) already committed before the kill means
        # finished work was redone.
        bad["recomputed"] += sum(1 for d in log.since(mark) if before.get((d["stage"], d["partition"])) == d["key"])
        v = doughbuild("verify", "--json", *store_args, "-p", p, check=False, env=env)
        bad["corrupt"] += len(json.loads(v.stdout)["corrupt"]) if v.stdout else 1
        left = log.staging()
        if log.s3:
            kept = left  # intents younger than gc's grace: kept on purpose
        else:
            bad["staging_left"] += left
        say(f"trial {trial + 1:2d}: killed after {delay:.2f} s; rerun built {res['built']}, "
            f"restored {res['restored']}, fresh {res['fresh']}")
    out = {"trials": trials, "inconsistencies": sum(bad.values()), **bad}
    if log.s3:
        out["staging_intents_within_grace"] = kept
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--store", default=None, help="an s3:// store URL (default: the project's local store)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="doughbuild-chaos-"))
    p = make_project(work, args.episodes, 12, busy=0.02)
    store_args = ["--store", args.store] if args.store else []
    # Start from a completed build, so every trial has both finished and unfinished work.
    doughbuild("build", "-q", "-j", "2", *store_args, "-p", p)
    res = run_trials(p, args.store or work / "artifacts" / "store.zarr", args.trials, rng, store_args)
    print(f"trials: {args.trials}; inconsistencies: {res['inconsistencies']} {res}")
    print(json.dumps(res))
    sys.exit(1 if res["inconsistencies"] else 0)


if __name__ == "__main__":
    main()
