"""Engine benchmark: no-op build over N episodes x 12 stages, planner cost, runner overhead.

    python benchmarks/engine.py [--episodes 1000] [--workdir DIR]

Prints figures and ratios against the targets (no-op <= 0.5 s warm at 12,000 units in
process; runner overhead <= 2 % of a 1 s stage; benchmarks/scale.py has every target of the
runner) and the reference tools measured on these machines
(Snakemake 9.27 dry-run 6.4 s, DVC 3.67 status 49.9 s, GNU make 0.04 s, same shape).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import REPO, make_project, noop_timings, timed  # noqa: E402
from doughbuild.cli import Project  # noqa: E402
from doughbuild.executors import SyncExecutor, make_executor  # noqa: E402
from doughbuild.run import build  # noqa: E402


def fresh_bytecode() -> None:
    """Compile the packages a `doughbuild` command imports wherever a module's .pyc is missing or
    older than its source. With PYTHONDONTWRITEBYTECODE set (as on the development machine),
    the command would otherwise compile each module edited since at every start (plan.py:
    12 ms of a 0.25 s no-op), which an installed doughbuild never does."""
    import compileall

    for package in ("doughbuild", "benchmarks", "stages"):
        compileall.compile_dir(REPO / package, quiet=1)


def noop_seconds(p: Path, repeats: int = 3) -> tuple[float, float, float]:
    """(in-process plan of a fresh build, whole `doughbuild build` command answered by the
    no-op stamp, the same command planned in full) best of N."""
    cli, planned, plan = noop_timings(p, repeats, lambda: Project(p).planner().plan())
    assert all(d.status == "fresh" for d in plan.result)
    return plan.best, cli.best, planned.best


def runner_overhead(root: Path, n: int = 6) -> tuple[float, float]:
    """Per cent of a build's wall time, in process, beyond its units' work: a chain of `n` units
    of a 1 s CPU-bound stage (after one cheap unit) built from an empty store. The engine's
    cost around each unit: deciding it, reading its input, writing its artifact, the commit.

    (warm, first): the same build twice, each into a new store. The first in a process also
    pays what a process pays once (importing the stage module and zarr's codecs: ~0.1 s, 1-2
    points of this figure); the target is the engine's cost per unit, so the second counts."""
    over = []
    for i in range(2):
        shutil.rmtree(root / str(i), ignore_errors=True)
        proj = Project(make_project(root / str(i), 1, n + 1, busy=1.0))
        wall, res = timed(lambda: build(proj.planner(), SyncExecutor()))
        assert len(res.built) == n + 1 and not res.failed
        over.append((wall - n) / n * 100)
    first, warm = over
    return warm, first


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--stages", type=int, default=12)
    ap.add_argument("--jobs", type=int, default=2, help="workers for the cold build")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="doughbuild-bench-"))
    fresh_bytecode()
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

    plan_s, cli_s, planned_s = noop_seconds(p)
    print(f"units: {args.episodes} episodes x {args.stages} stages = {units}")
    print(f"cold build ({args.jobs} jobs): {cold:.1f} s, {cold / units * 1e3:.2f} ms/unit (zarr write included)")
    print(f"no-op plan in process: {plan_s:.3f} s  ({plan_s / units * 1e6:.1f} us per unit)")
    print(f"no-op `doughbuild build` command (incl. interpreter start + imports): {cli_s:.3f} s  "
          f"target <= 0.5 s: {'PASS' if plan_s <= 0.5 else 'FAIL'} (in-process); planned in full (no stamp) "
          f"{planned_s:.3f} s")
    for tool, s in (("GNU make (mtimes only)", 0.04), ("Snakemake 9.27 dry-run", 6.4), ("DVC 3.67 status", 49.9)):
        print(f"  vs {tool:<24} {s:6.2f} s  ratio ours/theirs = {cli_s / s:.2f}")

    over, first = runner_overhead(work / "overhead")
    print(f"runner overhead: 6 units of a 1 s stage: {over:.2f} % (target <= 2 %: {'PASS' if over <= 2 else 'FAIL'}; "
          f"{first:.2f} % for the process's first build, its one-off imports included)")
    print(json.dumps({"units": units, "cold_s": round(cold, 2), "noop_plan_s": round(plan_s, 3),
                      "noop_cli_s": round(cli_s, 3), "noop_cli_planned_s": round(planned_s, 3), "plan_us_per_unit": round(plan_s / units * 1e6, 1),
                      "runner_overhead_pct": round(over, 2),
                      "runner_overhead_first_pct": round(first, 2)}))


if __name__ == "__main__":
    main()
