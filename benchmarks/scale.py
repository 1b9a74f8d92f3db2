"""Scale: --jobs 2 against --jobs 1 on the demo, the distributed scheduler's overhead, and
the planner and status over many episodes of recorded artifacts.

    python benchmarks/scale.py [--demo DIR] [--skip-demo] [--scale-episodes 10000] [--scale-dir DIR]

1. Speedup: the demo recordings (simulated into DIR if it has none) built from an empty
   store with `-j 1` and with `-j 2` (spawned processes), divided by this machine's ceiling
   measured in the same run (two single-threaded copies of the mesh kernel side by side
   against one after the other). Target: speedup / ceiling >= 0.90 (aim 0.95).
2. Distributed overhead: the same build with `--scheduler local-cluster:2`, against `-j 2`.
   Target <= +5 % (aim +2 %).
3. Scale: N episodes x 12 cheap stand-in stages (benchmarks/engine_stages.py), built once
   for real (about 17 min at N = 10,000 on 2 cores; --scale-dir keeps and reuses it), then a
   warm no-op build, `status --json` and the status grid. Targets: <= 2 s each at N = 10,000.
   --scale-episodes 0 skips it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import (REPO, doughbuild, json_output, make_project, simulate_unless_recorded,  # noqa: E402
                               timed, timings)


def timed_json(p: Path, *args) -> tuple[float, dict]:
    """Seconds of `doughbuild *args -p p` (a failed unit does not stop it), and its JSON."""
    t, out = timed(lambda: doughbuild(*args, "-p", p, check=False))
    return t, json_output(out)


def fresh_build(demo: Path, *args) -> tuple[float, dict]:
    store = demo / "artifacts" / "store.zarr"
    shutil.rmtree(store, ignore_errors=True)
    return timed_json(demo / "pipeline.yaml", "build", "-q", "--json", *args)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=Path(tempfile.gettempdir()) / "doughbuild-scale-demo")
    ap.add_argument("--episodes", type=int, default=3, help="demo episodes to simulate if DIR is empty")
    ap.add_argument("--scale-episodes", type=int, default=10000)
    ap.add_argument("--skip-demo", action="store_true")
    ap.add_argument("--scale-dir", type=Path, default=None, help="keep the scale project here (reused if built)")
    args = ap.parse_args()
    figures = {}
    if not args.skip_demo:
        simulate_unless_recorded(args.demo, episodes=args.episodes)
        shutil.copyfile(REPO / "pipeline.yaml", args.demo / "pipeline.yaml")
        t1, r1 = fresh_build(args.demo, "-j", "1")
        t2, r2 = fresh_build(args.demo, "-j", "2", "--scheduler", "processes")
        td, rd = fresh_build(args.demo, "-j", "2", "--scheduler", "local-cluster:2")
        ceiling = parallel_ceiling(args.demo / "artifacts" / "store.zarr")
        eff = t1 / t2 / ceiling
        over = 100 * (td / t2 - 1)
        # How full the runner kept its 2 slots: the units' own seconds over wall x 2. Unlike the
        # speedup, it does not fall when other work on the machine slows every unit alike.
        busy = r2.get("unit_seconds", 0.0) / (2 * r2["seconds"]) if r2.get("seconds") else float("nan")
        print(f"demo ({r1['built']} units): -j 1 {t1:.1f} s, -j 2 {t2:.1f} s: speedup {t1 / t2:.2f}x")
        print(f"  ceiling, no engine: the mesh stage over the demo's states in 1 process, then in 2 at once: "
              f"throughput x{ceiling:.2f}; speedup / ceiling {eff:.2f} (target >= 0.90: {'PASS' if eff >= 0.9 else 'FAIL'})")
        print(f"  -j 2 slot occupancy: the units' own seconds / (build seconds x 2) = {busy:.2f}")
        print(f"distributed local-cluster:2 {td:.1f} s: {over:+.1f} % over -j 2 processes "
              f"(target <= +5 %: {'PASS' if over <= 5 else 'FAIL'})")
        figures.update(j1_s=round(t1, 2), j2_s=round(t2, 2), speedup=round(t1 / t2, 2), ceiling=round(ceiling, 2),
                       efficiency=round(eff, 3), occupancy_j2=round(busy, 3), distributed_s=round(td, 2), distributed_overhead_pct=round(over, 1))

    if args.scale_episodes > 0:
        figures.update(scale(args.scale_episodes, args.scale_dir))
    print(json.dumps(figures))


def scale(episodes: int, workdir: Path | None) -> dict:
    work = workdir or Path(tempfile.mkdtemp(prefix="doughbuild-scale-"))
    units = episodes * 12
    p = work / "pipeline.yaml"
    reuse = p.exists() and len(list((work / "rec" / "s0").iterdir())) == episodes
    if not reuse:
        p = make_project(work, episodes, 12)
    t, r = timed_json(p, "build", "-q", "--json", "-j", "2")
    what = "checked (reused)" if reuse and r["built"] == 0 else "built cold"
    print(f"scale: {units} units {what} in {t:.0f} s ({1000 * t / units:.1f} ms/unit with 2 processes)")
    assert r["fresh"] + r["built"] == units, r
    (noop,) = timings(3, lambda: doughbuild("build", "-q", "--json", "-p", p))
    (status,) = timings(3, lambda: doughbuild("status", "--json", "-p", p))
    (grid,) = timings(3, lambda: doughbuild("status", "-p", p))
    print(f"{units} units: warm no-op build {noop.best:.2f} s (worst of 3 {noop.worst:.2f}); status --json "
          f"{status.best:.2f} s ({status.worst:.2f}); status grid {grid.best:.2f} s ({grid.worst:.2f}); "
          "targets <= 2 s; all include interpreter start-up")
    return {"scale_units": units, "cold_s": round(t, 1) if what == "built cold" else None,
            "noop_s": round(noop.best, 2), "status_s": round(status.best, 2), "status_grid_s": round(grid.best, 2)}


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


def parallel_ceiling(store: Path) -> float:
    """Throughput of two processes running the same stage kernel at once over one alone.

    Two cores do not give 2x on this kind of work when their caches and memory bandwidth are
    shared: the engine's speedup is bounded by this, whatever its scheduling."""
    code = MESH_WORKER.format(repo=str(REPO), store=str(store))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = [sys.executable, "-c", code]
    alone = float(subprocess.run(run, capture_output=True, text=True, check=True, env=env).stdout)
    pair = [subprocess.Popen(run, stdout=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    together = max(float(p.communicate()[0]) for p in pair)
    return 2 * alone / together


if __name__ == "__main__":
    main()
