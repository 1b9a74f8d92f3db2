"""Ingest benchmark: keyframes + ingest per episode against the raw I/O they need.

    python benchmarks/ingest.py [--episodes 2] [--resolution 320x240] [--fps 3] [--seed 0] [--workdir DIR]

Simulates episodes with the rig (or reuses those an earlier run left in DIR), then per episode times
  - ingest: the `keyframes` stage and the `ingest` stage for every state, as the engine
    runs them (each opens the bags itself);
  - raw: rosbags iterating, without decoding, the raw bytes of the same messages, each bag
    opened once: all of the robot-state topics in one pass, and per state every camera
    topic over the window ingest reads (key-frame time -max_skew .. +max_skew+stamp_latency)
    plus /tf around it.
The target is ingest / raw <= 2. Also printed: bytes read raw against the bytes of the
frames ingest keeps, i.e. how much the window reads beyond the nearest frames.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rosbags.highlevel import AnyReader  # noqa: E402

from benchmarks.common import (SIMULATION_SUMMARY, best_of, rig_episode, rig_recording_spec,  # noqa: E402
                               simulate_unless_recorded)
from stages.ingest import TF_READ_MARGIN_S, IngestParams, ingest  # noqa: E402
from stages.keyframes import KeyframeParams, keyframes  # noqa: E402

TARGET_RATIO = 2.0


def raw_pass(bags: list[str], spec, params: IngestParams, times) -> int:
    """Iterate the raw bytes ingest needs, one rosbags pass per window; returns how many."""
    robot = spec.robot
    cameras = tuple(t for c in spec.cameras for t in (c.color, c.depth, c.camera_info))
    windows = [((robot.joint_states, robot.tf, robot.tf_static), None, None)]
    for t_k in times:
        lo, hi = t_k - params.max_skew, t_k + params.max_skew + params.stamp_latency
        windows += [(cameras, lo, hi), ((robot.tf,), lo - TF_READ_MARGIN_S, hi + TF_READ_MARGIN_S)]
    total = 0
    for bag in bags:
        offset = spec.clock_offset(bag)
        ns = lambda t: None if t is None else int((t - offset) * 1e9)  # noqa: E731
        with AnyReader([Path(bag)]) as reader:
            for topics, lo, hi in windows:
                conns = [c for c in reader.connections if c.topic in topics]
                if conns:
                    for _, _, raw in reader.messages(conns, start=ns(lo), stop=ns(hi)):
                        total += len(raw)
    return total


def run_ingest(name, bags, calibration, kf_params, params) -> tuple[dict, int]:
    kf = keyframes(bags, kf_params, {"episode": name})
    kept = 0
    for k in kf["attrs"]["partitions"]:
        out = ingest(bags, calibration, kf, {"episode": name, "state": k}, params)
        kept += sum(v.nbytes for key, v in out.items() if key.endswith(("/color", "/depth")))
    return kf, kept


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--resolution", default="320x240")
    ap.add_argument("--fps", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()

    root = args.workdir or Path(tempfile.mkdtemp(prefix="ingest-bench-"))
    w, h = (int(x) for x in args.resolution.split("x"))
    wanted = {"seed": args.seed, "resolution": [w, h], "fps": args.fps}
    rec = simulate_unless_recorded(root, episodes=args.episodes, seed=args.seed, resolution=(w, h), fps=args.fps)
    summary = rec.summary
    if summary is None or ({k: summary[k] for k in wanted} != wanted or len(summary["episodes"]) != args.episodes):
        sys.exit(f"{root} holds another simulation ({root / SIMULATION_SUMMARY}); choose another --workdir")
    if rec.simulated:
        print(f"simulated {args.episodes} episodes at {w}x{h}, {args.fps:g} fps in {rec.seconds:.1f} s")
    print(f"recordings in {root}")

    spec = rig_recording_spec()
    kf_params = KeyframeParams(recording=spec)
    params = IngestParams(recording=spec, max_skew=0.5 / args.fps + 0.01)   # nearest frame is within half a period
    print(f"{'episode':<10} {'states':>6} {'bags MB':>8} {'ingest s':>9} {'raw s':>7} {'ratio':>6} "
          f"{'raw MB':>7} {'kept MB':>8}")
    totals = [0.0, 0.0]
    for i in range(args.episodes):
        name, bags, calibration, _ = rig_episode(root, summary, i)
        size = sum(Path(b).stat().st_size for b in bags) / 1e6
        raw_pass(bags, spec, params, [])      # warm the page cache for both sides
        t_ingest, (kf, kept) = best_of(args.repeats, lambda: run_ingest(name, bags, calibration, kf_params, params))
        t_raw, nbytes = best_of(args.repeats, lambda: raw_pass(bags, spec, params, kf["times"]))
        totals[0] += t_ingest
        totals[1] += t_raw
        print(f"{name:<10} {len(kf['times']):>6} {size:>8.1f} {t_ingest:>9.3f} {t_raw:>7.3f} {t_ingest / t_raw:>6.2f} "
              f"{nbytes / 1e6:>7.1f} {kept / 1e6:>8.1f}")
    ratio = totals[0] / totals[1]
    print(f"total: ingest {totals[0]:.3f} s, raw {totals[1]:.3f} s, ratio {ratio:.2f} "
          f"(target <= {TARGET_RATIO:g}: {'met' if ratio <= TARGET_RATIO else 'NOT met'})")


if __name__ == "__main__":
    main()
