"""Scale: --jobs 2 against --jobs 1 on the demo, the distributed scheduler's overhead, and
the planner and status over many episodes of recorded artifacts.

    python benchmarks/scale.py [--demo DIR] [--scale-episodes 10000]

1. Speedup: the demo recordings (simulated into DIR if it has none) built from an empty
   store with `-j 1` and with `-j 2` (spawned processes). Target >= 1.7x on 2 cores.
2. Distributed overhead: the same build with `--scheduler local-cluster:2`.
3. Scale: N episodes x 12 cheap stand-in stages (benchmarks/engine_stages.py), built once
   for real, then a warm no-op build and `status`. Targets: <= 2 s each at N = 10,000.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.engine import make_project  # noqa: E402


def timed(cmd: list[str]) -> tuple[float, dict]:
    t = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t
    try:
        return dt, json.loads(out.stdout)
    except ValueError:
        raise SystemExit(f"{' '.join(cmd)} failed: {out.stderr[-2000:]}")


def db(p: Path, *args) -> list[str]:
    return [sys.executable, "-m", "doughbuild.cli", *args, "-p", str(p)]


def fresh_build(demo: Path, name: str, *args) -> tuple[float, dict]:
    store = demo / "artifacts" / "store.zarr"
    shutil.rmtree(store, ignore_errors=True)
    return timed(db(demo / "pipeline.yaml", "build", "-q", "--json", *args))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=Path(tempfile.gettempdir()) / "doughbuild-scale-demo")
    ap.add_argument("--episodes", type=int, default=3, help="demo episodes to simulate if DIR is empty")
    ap.add_argument("--scale-episodes", type=int, default=10000)
    ap.add_argument("--skip-demo", action="store_true")
    args = ap.parse_args()
    figures = {}
    if not args.skip_demo:
        if not (args.demo / "recordings").exists():
            from doughbuild import rig

            rig.simulate(args.demo, episodes=args.episodes)
        shutil.copyfile(REPO / "pipeline.yaml", args.demo / "pipeline.yaml")
        t1, r1 = fresh_build(args.demo, "j1", "-j", "1")
        t2, r2 = fresh_build(args.demo, "j2", "-j", "2", "--scheduler", "processes")
        td, rd = fresh_build(args.demo, "lc", "-j", "2", "--scheduler", "local-cluster:2")
        print(f"demo ({r1['built']} units): -j 1 {t1:.1f} s, -j 2 {t2:.1f} s: speedup {t1 / t2:.2f}x (target >= 1.7x)")
        print(f"distributed local-cluster:2 {td:.1f} s: overhead over processes {100 * (td / t2 - 1):+.0f} %")
        figures.update(j1_s=round(t1, 2), j2_s=round(t2, 2), speedup=round(t1 / t2, 2), distributed_s=round(td, 2))

    work = Path(tempfile.mkdtemp(prefix="doughbuild-scale-"))
    p = make_project(work, args.scale_episodes, 12)
    t, r = timed(db(p, "build", "-q", "--json", "-j", "2"))
    units = args.scale_episodes * 12
    print(f"scale: {units} units built cold in {t:.0f} s ({1000 * t / units:.1f} ms/unit with 2 processes)")
    noop = min(timed(db(p, "build", "-q", "--json"))[0] for _ in range(3))
    status = min(timed(db(p, "status", "--json"))[0] for _ in range(3))
    print(f"warm no-op build {noop:.2f} s (target <= 2 s); status {status:.2f} s (target <= 2 s); "
          f"both include interpreter start-up")
    figures.update(scale_units=units, cold_s=round(t, 1), noop_s=round(noop, 2), status_s=round(status, 2))
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
