"""Benchmark the simulated rig at its default settings.

    python benchmarks/rig.py [--episodes 3] [--keep DIR]

Prints the simulation time per episode, the bag sizes and whether the whole run
(``episodes`` episodes plus the session's calibration take) stays within the
1-minute budget; the target is 3 episodes <= 60 s and <= ~500 MB."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import timed  # noqa: E402
from doughrig import DEFAULT_FPS, DEFAULT_RESOLUTION, simulate  # noqa: E402

BUDGET_S = 60.0
BUDGET_BYTES = 500e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--keep", type=Path, help="write here instead of a temporary directory")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        outdir = args.keep or Path(tmp)
        seconds, summary = timed(lambda: simulate(outdir, episodes=args.episodes,
                                                  progress=lambda m: print("  " + m, flush=True)))

    print(f"settings: {DEFAULT_RESOLUTION[0]}x{DEFAULT_RESOLUTION[1]} px, {DEFAULT_FPS:g} Hz images, 200 Hz robot state")
    print(f"{'episode':10s} {'shape':7s} {'grasps':>6s} {'length s':>8s} {'sim s':>7s} {'bags MB':>8s}")
    for e in summary["episodes"]:
        print(f"{e['name']:10s} {e['shape']:7s} {e['n_grasps']:6d} {e['duration_s']:8.1f} {e['seconds']:7.1f} {e['bytes'] / 1e6:8.1f}")
    total = summary["sizes"]["total_bytes"]
    print(f"total: {seconds:.1f} s (calibration take included), {total / 1e6:.1f} MB "
          f"({summary['sizes']['bag_bytes'] / 1e6:.1f} MB of bags)")
    print(f"<= 1 min: {'yes' if seconds <= BUDGET_S else 'NO'}; <= 500 MB: {'yes' if total <= BUDGET_BYTES else 'NO'}")


if __name__ == "__main__":
    main()
