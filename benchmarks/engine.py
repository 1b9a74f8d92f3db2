"""Engine benchmark: no-op build over N episodes x 12 stages, planner cost, runner overhead.

    python benchmarks/engine.py [--episodes 1000] [--workdir DIR]

Prints figures and ratios against the targets (no-op <= 0.5 s warm at 12,000 units;
runner overhead <= 5 % of a 1 s stage) and the reference tools measured on these machines
(Snakemake 9.27 dry-run 6.4 s, DVC 3.67 status 49.9 s, GNU make 0.04 s, same shape).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import doughbuild, make_project, timed, timings  # noqa: E402
from doughbuild.cli import Project  # noqa: E402
from doughbuild.executors import SyncExecutor, make_executor  # noqa: E402
from doughbuild.run import build  # noqa: E402


def noop_seconds(p: Path, repeats: int = 3) -> tuple[float, float]:
    """(in-process plan of a fresh build, whole `doughbuild build` command) best of N."""
    plan, cli = timings(repeats, lambda: Project(p).planner().plan(),
                        lambda: doughbuild("build", "-q", "--json", "-p", p))
    assert all(d.status == "fresh" for d in plan.result)
    return plan.best, cli.best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--stages", type=int, default=12)
    ap.add_argument("--jobs", type=int, default=2, help="workers for the cold build")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="doughbuild-bench-"))
    units = args.episodes * args.stages
    p = make_project(work / "noop", args.episodes, args.stages)

    def cold_build():
        proj = Project(p)
        ex = make_executor("processes", args.jobs) if args.jobs > 1 else SyncExecutor()
        res = build(proj.planner(), ex)
        ex.close()
        proj.statcache.save()
        return res

    cold, res = timed(cold_build)
    assert not res.failed and len(res.built) == units

    plan_s, cli_s = noop_seconds(p)
    print(f"units: {args.episodes} episodes x {args.stages} stages = {units}")
    print(f"cold build ({args.jobs} jobs): {cold:.1f} s, {cold / units * 1e3:.2f} ms/unit (zarr write included)")
    print(f"no-op plan in process: {plan_s:.3f} s  ({plan_s / units * 1e6:.1f} us per unit)")
    print(f"no-op `doughbuild build` command (incl. interpreter start + imports): {cli_s:.3f} s  "
          f"target <= 0.5 s: {'PASS' if plan_s <= 0.5 else 'FAIL'} (in-process)")
    for tool, s in (("GNU make (mtimes only)", 0.04), ("Snakemake 9.27 dry-run", 6.4), ("DVC 3.67 status", 49.9)):
        print(f"  vs {tool:<24} {s:6.2f} s  ratio ours/theirs = {cli_s / s:.2f}")

    # Runner overhead against a 1 s CPU-bound stage, one process.
    n = 6
    q = make_project(work / "overhead", 1, n + 1, busy=1.0)
    proj = Project(q)
    wall, res = timed(lambda: build(proj.planner(), SyncExecutor()))
    work_s = sum(1.0 for d in res.built if d.stage != "s00")
    over = (wall - work_s) / work_s * 100
    print(f"runner overhead: {n} units of a 1 s stage took {wall:.2f} s: {over:.1f} % "
          f"(target <= 5 %: {'PASS' if over <= 5 else 'FAIL'})")
    print(json.dumps({"units": units, "cold_s": round(cold, 2), "noop_plan_s": round(plan_s, 3),
                      "noop_cli_s": round(cli_s, 3), "plan_us_per_unit": round(plan_s / units * 1e6, 1),
                      "runner_overhead_pct": round(over, 2)}))


if __name__ == "__main__":
    main()
