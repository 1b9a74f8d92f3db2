"""Scale: every figure of the runner's targets (issue 15), measured in one run, each printed
with its target, its aim, what bounds it, and the machine's load when it was measured.

    python benchmarks/scale.py [--demo DIR] [--skip-demo] [--pairs 5] [--engine-episodes 1000]
                               [--scale-episodes 10000] [--scale-dir DIR] [--workdir DIR]

1. Speedup: the demo recordings (simulated into DIR if it has none) built from an empty
   store with `-j 1` twice and with `-j 2` (spawned processes) --pairs times (in the order j1
   j2 lc lc j2 j2 lc ... j1; the fastest of each counts), divided by this machine's ceiling for that work:
   the build's own units run again with no engine (each as a worker runs it: inputs read,
   stage called, artifact written) in one single-threaded process, then split between two
   such processes at once, balanced by their seconds and free of the DAG. Every build and
   probe runs one OpenMP/BLAS thread per process (as each `-j 2` worker gets), so `-j 1` is
   one single-threaded process too. The mesh kernel alone (two copies side by side against
   one after the other) is printed beside it; it is not the ceiling: it leaves out what
   every worker pays once (importing Open3D, SciPy, OpenCV: seconds of each worker's first
   units) and the stages whose memory traffic makes a pair slower than mesh's does, so it
   reads about 1.6 where the demo's units give about 1.4. The kernel probe runs before and
   after the builds (the machine is shared: its load moves); when the two differ by more
   than 15 % the row is marked "?" (noise). Also printed: how full `-j 2` kept its two slots,
   and the bound the unit DAG puts on the speedup (its longest chain of unit seconds).
   Target >= 0.90 (aim 0.95).
2. Distributed overhead: the same build with `--scheduler local-cluster:2`, against `-j 2`:
   the whole command (the cluster's start-up and shut-down included, the target's figure):
   the median over the --pairs pairs of builds
   that ran next to each other, each pair's difference (a drift of the machine's speed falls
   on both builds of a pair alike; one fast or slow build moved the fastest-of-three figure
   by up to 6 points), with a distribution-free interval for that median (the sign test's:
   a throttled host moves one build by 10-20 %, so five pairs pin the median down to no
   better than their spread; more pairs narrow it). The fastest of each is printed beside
   it. Target <= +5 % (aim +2 %). Printed beside it, not a target: the same for the JSON's
   `seconds`, which start when the plan ends, so that `-j 2`'s spawned workers start inside
   them (0.7-1.1 s to its first commit) and the cluster's before them, beside the plan.
3. Runner overhead on a 1 s CPU-bound stage, in process (benchmarks/engine.py): the process's
   second such build (the first's, with the process's one-off imports, beside it). Target <= 2 %.
4. Cold build of N x 12 cheap units (benchmarks/engine_stages.py), the whole `doughbuild
   build -j 2` command, per unit. Target <= 3 ms at N = 1,000 (aim 1 ms).
5. Whole no-op `doughbuild build` of that project, best of 5 (interpreter start-up included;
   the packages' bytecode compiled first, as an installed doughbuild has it), both ways
   (common.noop_timings, alternated): answered by the no-op stamp (doughbuild/noop.py: any
   no-op build after a no-op build), and planned in full with the stamp file removed first
   (the first no-op after a build). Target <= 0.25 s (aim 0.15 s, Bazel's no-op).
6. The same at 10,000 episodes (120,000 units; built once, --scale-dir keeps and reuses it),
   with `status --json` and the status grid beside it. Target <= 1.2 s (aim 1.0 s).

--engine-episodes 0 skips 4 and 5, --scale-episodes 0 skips 6.

    python benchmarks/scale.py --pool LOG [LOG ...]

pools the cluster's pairs of earlier runs (their printed output, saved): one run's pairs
cover one recording and one stretch of the machine's load; the median and its interval
over several fresh seeds' pairs is the figure that holds beyond any one of them.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from math import comb
from pathlib import Path
from statistics import median

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (ONE_THREAD, REPO, doughbuild, json_output, make_project, noop_timings,  # noqa: E402
                               simulate_unless_recorded, timed)
from benchmarks.engine import fresh_bytecode, runner_overhead  # noqa: E402



def load() -> float:
    """The machine's 1-minute load average now (shared machine: read each figure with it)."""
    return os.getloadavg()[0]


@dataclass
class Row:
    figure: str
    value: float
    shown: str          # the value as printed
    must: float
    aim: float
    higher: bool        # higher is better (a speedup ratio) or lower (seconds, per cent)
    beside: str         # the ceiling or bound it is read against
    load: float
    steady: bool = True  # False: the machine's load moved while it was measured (read it as noise)

    @property
    def met(self) -> bool:
        return self.value >= self.must if self.higher else self.value <= self.must

    @property
    def aim_met(self) -> bool:
        return self.value >= self.aim if self.higher else self.value <= self.aim


def print_rows(rows: list[Row]) -> None:
    op = {True: ">=", False: "<="}
    print()
    print(f"{'figure':<58} {'measured':>12} {'must':>9} {'aim':>9}  {'met':<8} {'load':>5}  beside it"
          "   (met? : measured while the machine's load moved)")
    for r in rows:
        verdict = ("aim met" if r.aim_met else "met" if r.met else "NOT MET") + ("" if r.steady else "?")
        print(f"{r.figure:<58} {r.shown:>12} {op[r.higher]}{r.must:>7g} {op[r.higher]}{r.aim:>7g}  {verdict:<8} "
              f"{r.load:5.1f}  {r.beside}")


def timed_json(p: Path, *args, env: dict | None = None) -> tuple[float, dict]:
    """Seconds of `doughbuild *args -p p` (a failed unit does not stop it), and its JSON."""
    t, out = timed(lambda: doughbuild(*args, "-p", p, check=False, env=env))
    return t, json_output(out)


def fresh_build(demo: Path, *args) -> tuple[float, dict]:
    store = demo / "artifacts" / "store.zarr"
    shutil.rmtree(store, ignore_errors=True)
    return timed_json(demo / "pipeline.yaml", "build", "-q", "--json", *args, env=ONE_THREAD)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=Path(tempfile.gettempdir()) / "doughbuild-scale-demo")
    ap.add_argument("--episodes", type=int, default=3, help="demo episodes to simulate if DIR is empty")
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--pairs", type=int, default=5, help="side-by-side pairs of -j 2 and local-cluster:2 builds")
    ap.add_argument("--engine-episodes", type=int, default=1000)
    ap.add_argument("--scale-episodes", type=int, default=10000)
    ap.add_argument("--scale-dir", type=Path, default=None, help="keep the scale project here (reused if built)")
    ap.add_argument("--workdir", type=Path, default=None, help="where the engine projects go (default: a temp dir)")
    ap.add_argument("--pool", type=Path, nargs="+", metavar="LOG", help="pool the cluster pairs of these runs' output")
    args = ap.parse_args()
    if args.pool:
        return pool_pairs(args.pool)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="doughbuild-scale-"))
    fresh_bytecode()  # the commands' start-up as installed, not recompiling edited modules each time
    rows: list[Row] = []
    figures: dict = {}
    if not args.skip_demo:
        rows += demo_rows(args.demo, args.episodes, figures, max(1, args.pairs))
    (over, first), ld = runner_overhead(work / "overhead"), load()
    figures.update(runner_overhead_pct=round(over, 2), runner_overhead_first_pct=round(first, 2))
    rows.append(Row("runner overhead on a 1 s stage", over, f"{over:.2f} %", 2, 1, False,
                    f"6 units of a 1 s CPU-bound stage, in process; {first:.2f} % for the process's first build "
                    "(its one-off imports)", ld))
    if args.engine_episodes > 0:
        rows += engine_rows(work / "engine", args.engine_episodes, figures)
    if args.scale_episodes > 0:
        rows += scale_rows(args.scale_dir or work / "scale", args.scale_episodes, figures)
    print_rows(rows)
    figures["met"] = {r.figure: r.met if r.steady else None for r in rows}
    print(json.dumps(figures))


def pool_pairs(logs: list[Path]) -> None:
    """The median and its interval over the cluster's pairs of several runs (each run's last
    JSON line, `distributed_pairs_pct`; or its printed "pair by pair" list, as runs before
    that key printed it)."""
    pooled: list[float] = []
    for log in logs:
        text = log.read_text() if log.is_file() else ""
        figures = next((json.loads(line) for line in reversed(text.splitlines()) if line.startswith("{")), {})
        pairs = figures.get("distributed_pairs_pct")
        if pairs is None and (m := re.search(r"pair by pair ([-+0-9., ]+) %", text)):
            pairs = [float(x) for x in m.group(1).split(", ")]
        if not pairs:
            raise SystemExit(f"{log}: no local-cluster:2 pairs in it (the output of scale.py with the demo rows?)")
        print(f"{log}: {_pairs_summary(pairs)}")
        pooled += pairs
    lo, hi, cover = median_interval(pooled)
    over = median(pooled)

    def verdict(limit: float, missed: str) -> str:
        return "met" if hi <= limit else "met by the median only" if over <= limit else missed

    print(f"pooled: {_pairs_summary(pooled)}; target <= +5 % ({verdict(5, 'NOT MET')}), "
          f"aim +2 % ({verdict(2, 'not met')})")
    print(json.dumps({"pairs": len(pooled), "median_pct": round(over, 1), "interval_pct": [round(lo, 1), round(hi, 1)],
                      "coverage": round(cover, 3)}))


def _pairs_summary(pairs: list[float]) -> str:
    lo, hi, cover = median_interval(pairs)
    return f"{len(pairs)} pairs, median {median(pairs):+.1f} % ({100 * cover:.0f} % interval [{lo:+.1f}, {hi:+.1f}] %)"


def occupancy(result: dict) -> float:
    """How full a -j 2 build kept its 2 slots: its units' own seconds over wall seconds x 2."""
    return result.get("unit_seconds", 0.0) / (2 * result["seconds"]) if result.get("seconds") else float("nan")


def median_interval(xs: list[float], level: float = 0.90) -> tuple[float, float, float]:
    """(low, high, coverage): the narrowest interval of order statistics that holds the
    median of what xs were drawn from with at least `level` (the sign test's interval: it
    assumes nothing of the distribution, only that the draws are independent)."""
    xs, n = sorted(xs), len(xs)
    tail = [comb(n, i) / 2 ** n for i in range(n + 1)]
    k = 1  # [x_k, x_{n-k+1}] misses the median when k-1 or fewer draws fall on one side
    while k + 1 <= (n + 1) // 2 and 1 - 2 * sum(tail[:k + 1]) >= level:
        k += 1
    return xs[k - 1], xs[n - k], 1 - 2 * sum(tail[:k])


def demo_rows(demo: Path, episodes: int, figures: dict, n_pairs: int = 5) -> list[Row]:
    simulate_unless_recorded(demo, episodes=episodes)
    shutil.copyfile(REPO / "pipeline.yaml", demo / "pipeline.yaml")
    store = demo / "artifacts" / "store.zarr"
    ceiling_before = parallel_ceiling(store) if store.exists() and any(store.glob("objects/floor/*")) else None
    # In the order j1 j2 lc lc j2 j2 lc ... j1 (a drift of the machine's load falls on each
    # alike); for the speedup the fastest of each counts. -j 2 and the cluster run `n_pairs`
    # times and are compared pair by pair: their difference is a few per cent, and one build's
    # time varies by 5-20 % on a shared machine.
    runs: dict[str, list[tuple[float, dict, float]]] = {"j1": [], "j2": [], "lc": []}
    args = {"j1": ("-j", "1"), "j2": ("-j", "2", "--scheduler", "processes"),
            "lc": ("-j", "2", "--scheduler", "local-cluster:2")}
    order = [name for i in range(n_pairs) for name in (("j2", "lc") if i % 2 == 0 else ("lc", "j2"))]
    for name in ["j1", *order, "j1"]:
        t, r = fresh_build(demo, *args[name])
        runs[name].append((t, r, load()))
        if ceiling_before is None:  # the first run on these recordings: the probe reads floor's artifacts
            ceiling_before = parallel_ceiling(store)
    replay, replay_alone = replay_ceiling(demo / "pipeline.yaml")  # the last build was -j 1: every unit is there
    ceiling_after = parallel_ceiling(store)
    (t1, r1, l1), (t2, r2, l2), (td, rd, ld) = (min(runs[k], key=lambda x: x[0]) for k in ("j1", "j2", "lc"))
    bd = min(r["seconds"] for _, r, _ in runs["lc"])
    b2 = min(r["seconds"] for _, r, _ in runs["j2"])
    kernel = (ceiling_before + ceiling_after) / 2
    # The probes and the builds share the machine with whatever else runs: when the two kernel
    # probes disagree, the machine's load moved during the run and the ratio says more about
    # it than about the engine.
    steady = abs(ceiling_before - ceiling_after) <= 0.15 * kernel and kernel >= 1.0
    ceiling = replay
    total, chain = dag_seconds(demo / "pipeline.yaml")
    dag_bound = total / max(total / 2, chain)
    speedup = t1 / t2
    eff = speedup / ceiling
    # How full the runner kept its 2 slots: the units' own seconds over wall x 2. Unlike the
    # speedup, it does not fall when other work on the machine slows every unit alike.
    busy = occupancy(r2)
    fastest_over = 100 * (td / t2 - 1)
    fastest_over_build = 100 * (bd / b2 - 1)
    # The i-th -j 2 and cluster builds ran next to each other (the order above)
    def pair_pct(seconds) -> list[float]:  # each pair's cluster over -j 2, per cent, sorted
        return sorted(100 * (seconds(c) / seconds(j) - 1) for j, c in zip(runs["j2"], runs["lc"]))

    pairs, pairs_build = pair_pct(lambda run: run[0]), pair_pct(lambda run: run[1]["seconds"])
    over, over_build = median(pairs), median(pairs_build)
    lo, hi, cover = median_interval(pairs)
    # How full each kept its 2 slots (median of its runs): unlike the times, this does not move
    # when the machine's speed changes between two builds (a throttled host's does, by 15 %).
    occ_j2, occ_lc = (median([occupancy(r) for _, r, _ in runs[k]]) for k in ("j2", "lc"))
    times = {k: " ".join(f"{t:.1f}" for t, _, _ in v) for k, v in runs.items()}
    print(f"demo ({r1['built']} units, one thread per process): -j 1 {times['j1']} s, -j 2 {times['j2']} s: "
          f"speedup {speedup:.2f}x of the fastest of each (load {l1:.1f}, {l2:.1f})")
    print(f"  ceiling, no engine: the build's own units again in 1 process ({replay_alone:.1f} s), then split "
          f"between 2 at once: x{replay:.2f}; the mesh kernel alone over the demo's states: throughput "
          f"x{ceiling_before:.2f} before the builds, x{ceiling_after:.2f} after (mean x{kernel:.2f}"
          f"{'' if steady else ': they disagree, the machine load moved'}; speedup over it {speedup / kernel:.2f})")
    print(f"  -j 2 slot occupancy (units' own seconds / (build seconds x 2)): {busy:.2f}; the unit DAG bounds "
          f"the speedup at x{dag_bound:.2f} (units {total:.1f} s, longest chain {chain:.1f} s)")
    print(f"local-cluster:2 {times['lc']} s (in the JSON's seconds {bd:.1f} s, -j 2's {b2:.1f} s): "
          f"pair by pair {', '.join(f'{x:+.1f}' for x in pairs)} % (median {over:+.1f} %, {100 * cover:.0f} % "
          f"interval [{lo:+.1f}, {hi:+.1f}] %) over -j 2 with the "
          f"cluster's start-up and shut-down; {', '.join(f'{x:+.1f}' for x in pairs_build)} % (median "
          f"{over_build:+.1f} %) in the JSON's seconds (from the plan's end: -j 2's workers start inside "
          f"them, the cluster's before them); the fastest of each {fastest_over:+.1f} % and {fastest_over_build:+.1f} %; "
          f"slots busy {occ_lc:.3f} against -j 2's {occ_j2:.3f} (medians)")
    figures.update(j1_s=round(t1, 2), j2_s=round(t2, 2), speedup=round(speedup, 2), ceiling=round(ceiling, 2),
                   kernel_ceiling=round(kernel, 2), efficiency_over_kernel=round(speedup / kernel, 3),
                   ceiling_before=round(ceiling_before, 2), ceiling_after=round(ceiling_after, 2),
                   ceiling_steady=steady, efficiency=round(eff, 3), occupancy_j2=round(busy, 3),
                   dag_bound=round(dag_bound, 2), distributed_s=round(td, 2), distributed_overhead_pct=round(over, 1),
                   distributed_build_overhead_pct=round(over_build, 1),
                   distributed_fastest_overhead_pct=round(fastest_over, 1),
                   distributed_fastest_build_overhead_pct=round(fastest_over_build, 1),
                   distributed_overhead_interval_pct=[round(lo, 1), round(hi, 1)],
                   distributed_overhead_interval_coverage=round(cover, 3), distributed_pairs=len(pairs),
                   distributed_pairs_pct=[round(x, 2) for x in pairs],
                   occupancy_lc=round(occ_lc, 3), occupancy_j2_median=round(occ_j2, 3))
    return [Row("demo -j 2 speedup over -j 1 / machine ceiling", eff, f"{eff:.2f}", 0.90, 0.95, True,
                f"speedup x{speedup:.2f}, ceiling x{ceiling:.2f} (its units, no engine); mesh kernel x{kernel:.2f} "
                f"({ceiling_before:.2f}/{ceiling_after:.2f}: {speedup / kernel:.2f}); DAG bound x{dag_bound:.2f}; "
                f"occupancy {busy:.2f}", l2, steady),
            Row("local-cluster:2 against -j 2, whole command", over, f"{over:+.1f} %", 5, 2, False,
                f"median of {len(pairs)} side-by-side pairs, start-up and shut-down included ({100 * cover:.0f} % "
                f"interval [{lo:+.1f}, {hi:+.1f}] %); fastest of each {td:.1f} s vs "
                f"{t2:.1f} s ({fastest_over:+.1f} %); slots busy {occ_lc:.3f} vs {occ_j2:.3f}", ld)]


def engine_rows(work: Path, episodes: int, figures: dict) -> list[Row]:
    units = episodes * 12
    shutil.rmtree(work, ignore_errors=True)
    p = make_project(work, episodes, 12)
    t, r = timed_json(p, "build", "-q", "--json", "-j", "2")
    lc = load()
    assert r["built"] == units and not r["failed"], r
    per_unit = 1000 * t / units
    noop, planned = noop_timings(p, 5)
    ln = load()
    print(f"{units} cheap units: cold `build -j 2` {t:.1f} s ({per_unit:.2f} ms/unit, load {lc:.1f}); "
          f"warm no-op build best {noop.best:.3f} s, worst {noop.worst:.3f} s of 5; planned in full "
          f"{planned.best:.3f} s, worst {planned.worst:.3f} s (load {ln:.1f})")
    figures.update(engine_units=units, engine_cold_s=round(t, 1), engine_ms_per_unit=round(per_unit, 2),
                   engine_noop_s=round(noop.best, 3), engine_noop_worst_s=round(noop.worst, 3),
                   engine_noop_planned_s=round(planned.best, 3), engine_noop_planned_worst_s=round(planned.worst, 3))
    return [Row(f"cold build, {units:,} cheap units, per unit", per_unit, f"{per_unit:.2f} ms", 3, 1, False,
                f"whole `build -j 2` {t:.1f} s, 2 processes", lc),
            Row(f"whole no-op `build`, {episodes:,} episodes x 12 stages", noop.best, f"{noop.best:.3f} s", 0.25,
                0.15, False, f"best of 5 (worst {noop.worst:.3f} s), interpreter start-up included; the no-op "
                "stamp answers", ln),
            Row(f"whole no-op `build` planned in full, {episodes:,} episodes x 12 stages", planned.best,
                f"{planned.best:.3f} s", 0.25, 0.15, False, f"best of 5 (worst {planned.worst:.3f} s)", ln)]


def scale_rows(work: Path, episodes: int, figures: dict) -> list[Row]:
    units = episodes * 12
    p = work / "pipeline.yaml"
    reuse = p.exists() and (work / "rec" / "s0").exists() and len(list((work / "rec" / "s0").iterdir())) == episodes
    if not reuse:
        shutil.rmtree(work, ignore_errors=True)
        p = make_project(work, episodes, 12)
    t, r = timed_json(p, "build", "-q", "--json", "-j", "2")
    what = "checked (reused)" if reuse and r["built"] == 0 else "built cold"
    print(f"scale: {units} units {what} in {t:.0f} s ({1000 * t / units:.1f} ms/unit with 2 processes)")
    assert r["fresh"] + r["built"] == units, r
    noop, planned, status, grid = noop_timings(p, 3, lambda: doughbuild("status", "--json", "-p", p),
                                               lambda: doughbuild("status", "-p", p))
    ld = load()
    print(f"{units} units: warm no-op build {noop.best:.2f} s (worst of 3 {noop.worst:.2f}); planned in full "
          f"{planned.best:.2f} s ({planned.worst:.2f}); status --json {status.best:.2f} s ({status.worst:.2f}); "
          f"status grid {grid.best:.2f} s ({grid.worst:.2f}); all include interpreter start-up (load {ld:.1f})")
    figures.update(scale_units=units, scale_cold_s=round(t, 1) if what == "built cold" else None,
                   noop_s=round(noop.best, 2), noop_planned_s=round(planned.best, 2), status_s=round(status.best, 2),
                   status_grid_s=round(grid.best, 2))
    return [Row(f"whole no-op `build`, {episodes:,} episodes x 12 stages", noop.best, f"{noop.best:.2f} s", 1.2, 1.0,
                False, f"best of 3 (worst {noop.worst:.2f} s); the no-op stamp answers", ld),
            Row(f"whole no-op `build` planned in full, {episodes:,} episodes x 12 stages", planned.best,
                f"{planned.best:.2f} s", 1.2, 1.0, False, f"best of 3 (worst {planned.worst:.2f} s); status --json {status.best:.2f} s, grid "
                f"{grid.best:.2f} s", ld)]


def dag_seconds(pipeline: Path) -> tuple[float, float]:
    """(the demo's unit seconds summed, its longest chain of unit seconds) as last built: no
    schedule on any number of workers finishes before the chain does."""
    from doughbuild.project import Project

    proj = Project(pipeline)
    planner = proj.planner()
    planner.plan()
    finish: dict[tuple[str, str], float] = {}
    total = 0.0
    for stage in proj.pipeline.order:
        sf = proj.pipeline.spec.stages[stage].states_from
        for sc in planner.scopes(stage)[0]:
            ref = proj.store.refs.get((stage, sc.name))
            own = (ref.seconds or 0.0) if ref is not None else 0.0
            start = finish.get((sf, sc.episode), 0.0) if sc.level == "state" and sf else 0.0
            for kind, up, name in planner.unit_deps(stage, sc):
                ups = [name] if kind == "u" else [s.name for s in planner.episode_states(up, name)[0]]
                start = max([start] + [finish.get((up, u), 0.0) for u in ups])
            finish[(stage, sc.name)] = start + own
            total += own
    return total, max(finish.values(), default=0.0)


MESH_WORKER = """
import sys, time
sys.path.insert(0, {repo!r})
from doughbuild.store import Store
from stages.mesh import MeshParams, mesh
store = Store({store!r}, create=False)
clouds = [store.read_artifact("floor", r.key) for (st, _), r in sorted(store.refs.items()) if st == "floor" and r.status == "ok"]
t = time.perf_counter()
for c in clouds:
    mesh(c, MeshParams(), seed=1)
print(time.perf_counter() - t)
"""


REPLAY_WORKER = """
import json, sys, time
sys.path.insert(0, {repo!r})
from pathlib import Path
from doughbuild.project import Project
from doughbuild.run import execute
from benchmarks.common import replay_task
proj = Project(Path({pipeline!r}))
planner = proj.planner()
decisions = {{(d.stage, d.partition): d for d in planner.plan()}}
tasks = [replay_task(planner, decisions[(stage, part)], {tag!r}) for stage, part in json.loads(sys.stdin.read())]
t = time.perf_counter()
failed = sum(execute(task)["status"] != "ok" for task in tasks)
print(time.perf_counter() - t, failed)
"""


def replay_ceiling(pipeline: Path) -> tuple[float, float]:
    """The speedup two processes get on the demo's own units, with no engine and no DAG: every
    unit of the last build run again (inputs read, stage called, artifact written, as a worker
    does) in one process, then split between two processes at once (balanced by the units'
    seconds, longest first). (speedup, seconds alone). The fair ceiling for `-j 2` over `-j 1`:
    the same work mix, the same worker imports and reads, only the scheduling left out."""
    from doughbuild.store import Store

    refs = Store(pipeline.parent / "artifacts" / "store.zarr", create=False).refs
    order = {k: r.time for k, r in refs.items()}
    units = sorted(((r.seconds or 0.0, k) for k, r in refs.items() if r.status == "ok"), reverse=True)
    halves: list[list] = [[], []]
    load_s = [0.0, 0.0]
    for sec, k in units:  # longest processing time first, to the lighter half
        i = 0 if load_s[0] <= load_s[1] else 1
        halves[i].append(k)
        load_s[i] += sec
    units = sorted(units, key=lambda u: order[u[1]])  # each process runs its units in the build's order
    halves = [sorted(h, key=order.get) for h in halves]
    env = {**os.environ, **ONE_THREAD}

    def start(keys, tag):
        code = REPLAY_WORKER.format(repo=str(REPO), pipeline=str(pipeline), tag=tag)
        p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             env=env)
        p.stdin.write(json.dumps(keys))
        p.stdin.close()
        return p

    def seconds(p) -> float:
        out = p.stdout.read()
        p.wait()
        t, failed = out.split()
        assert int(failed) == 0, f"{failed} units failed in the replay"
        return float(t)

    alone = seconds(start([k for _, k in units], "a"))
    pair = [start(h, f"p{i}") for i, h in enumerate(halves)]
    together = max(seconds(p) for p in pair)
    return alone / together, alone


def parallel_ceiling(store: Path) -> float:
    """Throughput of two processes running the same single-threaded stage kernel at once over
    one alone.

    Two cores do not give 2x on this kind of work when their caches and memory bandwidth are
    shared: the engine's speedup is bounded by this, whatever its scheduling."""
    code = MESH_WORKER.format(repo=str(REPO), store=str(store))
    env = {**os.environ, **ONE_THREAD}
    run = [sys.executable, "-c", code]
    alone = float(subprocess.run(run, capture_output=True, text=True, check=True, env=env).stdout)
    pair = [subprocess.Popen(run, stdout=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    together = max(float(p.communicate()[0]) for p in pair)
    return 2 * alone / together


if __name__ == "__main__":
    main()
