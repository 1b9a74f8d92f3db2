"""Per-unit speed in each executor's workers: one stage's units of a built project run again,
two at a time, in a fresh process pool (`-j 2`) and a fresh `local-cluster:2`, alternated
round by round. Each unit's own seconds are the worker's (run.execute), so the figure leaves
out scheduling: when a cluster build is slower than a pool build and its slots were as
busy (benchmarks/scale.py), this says whether its workers run the units slower.

    python benchmarks/replay.py --demo DIR [--stage mesh] [--rounds 3]

DIR is a built demo (benchmarks/scale.py leaves one). Every replayed unit gets a key of its
own, so its artifact is written again as the build wrote it; `doughbuild gc` removes them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import ONE_THREAD, replay_task  # noqa: E402

os.environ.update(ONE_THREAD)  # one OpenMP/BLAS thread per worker, as the builds in scale.py

from doughbuild.executors import make_executor  # noqa: E402
from doughbuild.project import Project  # noqa: E402
from doughbuild.run import execute  # noqa: E402

SKIP = 2  # each worker's first unit imports the stage's libraries


def replay(planner, decisions, scheduler: str, tag: str) -> tuple[float, list[float]]:
    """(wall seconds, each unit's own seconds) for the units run two at a time on `scheduler`."""
    ex = make_executor(scheduler, 2)
    try:
        tasks = [replay_task(planner, d, tag) for d in decisions]
        t0 = time.perf_counter()
        pending = {ex.submit(execute, task, 0) for task in tasks}
        seconds = []
        while pending:
            for fut in ex.wait(pending):
                pending.discard(fut)
                r = ex.result(fut)
                if r["status"] != "ok":
                    raise SystemExit(f"{r['stage']} {r['partition']}: {r.get('error')}")
                seconds.append(r["seconds"])
        return time.perf_counter() - t0, seconds
    finally:
        ex.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a built demo folder (its pipeline.yaml)")
    ap.add_argument("--stage", default="mesh", help="the stage whose units are replayed")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of pool then cluster")
    args = ap.parse_args()
    try:
        planner = Project(args.demo / "pipeline.yaml").planner()
        decisions = [d for d in planner.plan() if d.stage == args.stage and d.status == "fresh"]
    except Exception as e:  # no pipeline, a bad one, no store: said in one line
        print(f"{args.demo}: {e}", file=sys.stderr)
        return 2
    if len(decisions) <= SKIP:
        print(f"{args.demo}: {len(decisions)} built '{args.stage}' units; build the demo first", file=sys.stderr)
        return 2
    medians: dict[str, list[float]] = {"processes": [], "local-cluster:2": []}
    for rnd in range(args.rounds):
        for scheduler in medians:
            wall, seconds = replay(planner, decisions, scheduler, f"{rnd}{scheduler[0]}")
            m = statistics.median(sorted(seconds)[SKIP:])
            medians[scheduler].append(m)
            print(f"round {rnd} {scheduler:16s} {len(seconds)} {args.stage} units, wall {wall:5.1f} s, "
                  f"median unit {m:.3f} s", flush=True)
    pool, cluster = (statistics.median(v) for v in medians.values())
    print(f"median unit over the rounds: pool {pool:.3f} s, cluster {cluster:.3f} s "
          f"(cluster / pool {cluster / pool:.3f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
