"""Learning benchmark: simulate a dataset big enough to learn from, build and publish it,
train the dynamics models on it and print one evaluation table, all in one run.

    python benchmarks/learn.py [--workdir DIR] [--episodes 120] [--seed 0]
                               [--test-fraction 0.25] [--thesis | --no-thesis] [--dataset vN.zarr]

Phases (each one's wall time is printed):
  simulate  `doughrig.simulate(DIR, episodes=N, seed=S)` at the rig's defaults; skipped
            when DIR/recordings exists
  publish   copy pipeline.yaml into DIR with publish.test_fraction set, and
            `doughbuild publish -p DIR/pipeline.yaml -j J -q --json --allow-partial`: states
            that fail a stage are left out (counted)
  displacement  `fit_displacement` with the CPU quick setting (doughtrain's defaults for
            --model displacement): the per-point MLP, the graph backbone (--graph-steps),
            and the no-action control (the MLP without the action)
  thesis    (--thesis) the latent models with the fixes: autoencoders pre-trained on
            every state (ae_states=all) and on input states only (the thesis); strategy
            B on each, B with a residual Global-MLP, C and A; checkpoints selected on the
            validation episodes like every run here
  evaluate  one table on the test transitions (doughtrain.evaluate.evaluate) with the
            simulator's ground truth (volume, IoU), and rollouts over 1-5 grasps
  targets   issue 13's targets, each met or not, for each backbone trained (the wall-time
            target is the MLP's: the CPU quick setting)

Chamfer convention (doughtrain.evaluate): CD = mean_a min_b |a-b|^2 + mean_b min_a
|a-b|^2, in normalised units (the unit sphere of the dataset's normaliser) and in mm^2;
rms = sqrt(mm^2 / 2). Runs resume: a rerun with the same workdir only evaluates. The last
line of output is one JSON object with every figure; it is also written to
WORKDIR/learn-<dataset version>.json.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from doughtrain.data import load_dataset  # noqa: E402
from doughtrain.displacement import DisplacementConfig  # noqa: E402
from doughtrain.evaluate import CONVENTION, evaluate, format_rollout, format_table, rollout  # noqa: E402
from doughtrain.models import DynamicsConfig, DynamicsModelConfig, autoencoder_config  # noqa: E402
from doughtrain.train import fit_autoencoder, fit_displacement, fit_dynamics, train_config  # noqa: E402

T0 = time.perf_counter()
PHASES: dict[str, float] = {}

TARGETS = [  # (name, key, test, must, aim), checked for each displacement backbone trained
    ("single-step test CD / no change", "ratio", "<=", 0.85, 0.82),
    ("paired-difference CI upper end < 0", "ci_high", "<", 0.0, None),
    ("gap closed G", "gap", ">=", 0.70, 0.85),
    ("transitions improved", "improved", ">=", 0.90, 1.00),
    ("5-step rollout CD / no change", "rollout5", "<=", 0.60, 0.50),
    ("rollout below the push prior at every step", "below_push", "==", True, None),
    ("no-action control / no change", "control", ">=", 0.97, None),
    ("predicted volume vs ground truth (mean signed error)", "volume", "abs<=", 0.03, 0.02),
    ("training wall time, displacement MLP (s)", "train_s", "<=", 300.0, None),   # the quick setting's
]
BACKBONES = {"mlp": "disp-mlp", "graph": "disp-graph"}   # backbone -> its run's folder name


def say(msg: str) -> None:
    print(f"[{time.perf_counter() - T0:7.0f} s] {msg}", flush=True)


class phase:
    def __init__(self, name: str):
        self.name = name

    def __enter__(self):
        self.t = time.perf_counter()
        say(f"--- {self.name}")
        return self

    def __exit__(self, *exc):
        PHASES[self.name] = PHASES.get(self.name, 0.0) + time.perf_counter() - self.t
        say(f"--- {self.name}: {PHASES[self.name]:.0f} s")


# ------------------------------------------------------------------------- dataset


def simulate(workdir: Path, episodes: int, seed: int) -> dict:
    rec = workdir / "recordings"
    if rec.exists():
        n = sum(1 for p in rec.glob("*/*") if p.is_dir())
        say(f"{rec} exists ({n} episodes): simulation skipped")
        return {"skipped": True, "episodes": n}
    from doughrig import simulate as rig_simulate
    say(f"simulating {episodes} episodes, seed {seed}, into {workdir}")
    s = rig_simulate(workdir, episodes=episodes, seed=seed, progress=lambda m: say("  " + m))
    eps = s["episodes"]
    return {"skipped": False, "episodes": len(eps), "grasps": int(sum(e["n_grasps"] for e in eps)),
            "seconds": s["seconds"]}


def pipeline_with_test_fraction(workdir: Path, test_fraction: float) -> Path:
    """pipeline.yaml copied into the workdir, with publish.test_fraction set."""
    import yaml
    spec = yaml.safe_load((REPO / "pipeline.yaml").read_text())
    stage = spec.get("stages", {}).get("publish")
    if stage is None:
        raise SystemExit(f"{REPO / 'pipeline.yaml'} has no stages.publish to set test_fraction on")
    stage.setdefault("params", {})["test_fraction"] = test_fraction
    out = workdir / "pipeline.yaml"
    out.write_text(yaml.safe_dump(spec, sort_keys=False))
    return out


def publish(workdir: Path, jobs: int, test_fraction: float) -> dict:
    pipeline = pipeline_with_test_fraction(workdir, test_fraction)
    exe = Path(sys.executable).with_name("doughbuild")
    cmd = [str(exe if exe.exists() else "doughbuild"), "publish", "-p", str(pipeline), "-j", str(jobs), "-q",
           "--json", "--allow-partial"]
    say(" ".join(cmd))
    p = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise SystemExit(f"publish printed no JSON (exit {p.returncode}):\n{p.stdout}")
    info = json.loads(lines[-1])
    b = info.get("build", {})
    say(f"publish exit {p.returncode}: {info.get('path')}; build: " +
        ", ".join(f"{k} {b[k]}" for k in ("built", "restored", "fresh", "failed", "skipped") if k in b))
    return {"exit": p.returncode, "path": info["path"], **{k: b.get(k) for k in ("built", "failed", "seconds")}}


def describe(ds) -> dict:
    s = ds.summary()
    excl = ds.attrs.get("excluded", {}) or {}
    return {"episodes": s["episodes"], "states": s["states"], "transitions": int(ds.has_action.sum()),
            "train_episodes": s["train_episodes"], "test_episodes": s["test_episodes"],
            "test_episode_share": s["test_episodes"] / max(s["episodes"], 1),
            "train_transitions": s["train_transitions"], "test_transitions": s["test_transitions"],
            "excluded": excl.get("count") if isinstance(excl, dict) else None, "points": s["points"]}


# ------------------------------------------------------------------------ training


def _resume(run: Path) -> bool:
    return (run / "checkpoints" / "last.pt").exists()


def _seconds(run: Path) -> float:
    h = json.loads((run / "history.json").read_text())
    return float(h["val"][-1][2]) if h["val"] else float("nan")


def train_displacement(ds_path, runs: Path, name: str, seed: int, steps: int | None = None, **model) -> dict:
    run = runs / name
    cfg = train_config("displacement", seed=seed, device="cpu", steps=steps)
    t = time.perf_counter()
    fit_displacement(ds_path, run, DisplacementConfig(**model), cfg, resume=_resume(run), progress=False)
    wall = time.perf_counter() - t
    say(f"{name}: {cfg.steps} steps, loop {_seconds(run):.0f} s (this call {wall:.0f} s)")
    return {"run": str(run), "steps": cfg.steps, "train_s": _seconds(run), "call_s": wall}


def train_thesis(args, ds_path, runs: Path, n_points: int) -> tuple[list[Path], dict]:
    """Autoencoders (ae_states all / inputs), then B, B-residual, C, A (validation-selected)."""
    out, info = [], {}
    enc, dec = "pointnet", "folding"
    ae_runs = {}
    for states in ("all", "inputs"):
        run = runs / f"ae-{enc}-{dec}-{states}"
        cfg = train_config("latent", steps=args.ae_steps, batch_size=args.batch_size, lr=args.lr,
                           eval_every=max(args.ae_steps // 5, 1), ae_states=states, device="cpu", seed=args.train_seed)
        t = time.perf_counter()
        fit_autoencoder(ds_path, run, autoencoder_config(enc, dec, 256, n_points, "volumetric"), cfg, "volumetric",
                        resume=_resume(run), progress=False)
        info[run.name] = {"train_s": _seconds(run), "call_s": time.perf_counter() - t}
        say(f"{run.name}: {args.ae_steps} steps, {_seconds(run):.0f} s")
        ae_runs[states] = run
        out.append(run)
    plan = [("B-all", "B", "all", False), ("B-residual-all", "B", "all", True), ("C-all", "C", "all", False),
            ("B-inputs", "B", "inputs", False), ("A", "A", None, False)]
    for name, strategy, states, residual in plan:
        run = runs / f"dyn-{name}"
        cfg = train_config("latent", steps=args.dyn_steps, batch_size=args.batch_size, lr=args.lr,
                           eval_every=max(args.dyn_steps // 5, 1), device="cpu", seed=args.train_seed)
        mcfg = DynamicsModelConfig(autoencoder_config(enc, dec, 256, n_points, "volumetric"),
                                   DynamicsConfig(residual=residual))
        t = time.perf_counter()
        fit_dynamics(ds_path, run, strategy, "cd", autoencoder=ae_runs[states] if states else None, model_cfg=mcfg,
                     cfg=cfg, cloud="volumetric" if strategy == "A" else None, resume=_resume(run), progress=False)
        info[run.name] = {"train_s": _seconds(run), "call_s": time.perf_counter() - t}
        say(f"{run.name}: {args.dyn_steps} steps, {_seconds(run):.0f} s")
        out.append(run)
    return out, info


# ------------------------------------------------------------------------- targets


def targets(table: dict, roll: dict, backbone: str, train_s: float | None) -> list[dict]:
    """Issue 13's targets for one displacement backbone's run (train_s: the MLP's training
    seconds; the wall-time target is the quick setting's, None leaves it out)."""
    rows = table["table"]
    label = f"displacement {backbone} ("
    model = next(r for r in rows if r["label"].startswith(label))
    control = next((r for r in rows if "no-action" in r["label"]), None)
    per = roll["per_step"]
    key = next(k for k in per if k.startswith(label))
    last = per[key][-1] if per[key] else {}
    got = {"ratio": model["ratio_to_no_change"], "ci_high": model["diff_ci_mm2"][1], "gap": model["gap_closed"],
           "improved": model["improved"],
           "rollout5": last.get("ratio_to_no_change") if roll["horizon"] >= 5 else None,
           "below_push": all(s.get("below_push_prior", False) for s in per[key]),
           "control": control["ratio_to_no_change"] if control else None,
           "volume": model.get("volume_error"), "train_s": train_s}
    out = []
    for name, k, op, must, aim in (t for t in TARGETS if train_s is not None or t[1] != "train_s"):
        v = got[k]
        if v is None:
            out.append({"target": name, "value": None, "met": None, "aim_met": None})
            continue
        check = {"<=": lambda x, t: x <= t, "<": lambda x, t: x < t, ">=": lambda x, t: x >= t,
                 "==": lambda x, t: x == t, "abs<=": lambda x, t: abs(x) <= t}[op]
        out.append({"target": name, "value": v, "must": must, "met": bool(check(v, must)),
                    "aim": aim, "aim_met": None if aim is None else bool(check(v, aim))})
    return out


# ---------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", type=Path, default=Path(tempfile.gettempdir()) / "doughbuild-learn",
                    help="simulation, published dataset and runs (reused when it holds them)")
    ap.add_argument("--episodes", type=int, default=120, help="simulated episodes (>= 100 for the issue's targets)")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed")
    ap.add_argument("--test-fraction", type=float, default=0.25, help="publish.test_fraction (share of test episodes)")
    ap.add_argument("--jobs", "-j", type=int, default=2)
    ap.add_argument("--dataset", type=Path, help="an already published vN.zarr (skips simulate and publish; the "
                    "ground truth is read from WORKDIR/ground_truth)")
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--thesis", action=argparse.BooleanOptionalAction, default=True,
                    help="also train and evaluate the thesis latent models (the slow part)")
    ap.add_argument("--graph-steps", type=int, default=2000,
                    help="steps of the graph backbone (doughtrain's default; a step costs 4-6x the MLP's: 22-23 min "
                         "on 2 cores beside a second training; 0 leaves it out); the MLP runs doughtrain's defaults")
    ap.add_argument("--ae-steps", type=int, default=600)
    ap.add_argument("--dyn-steps", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=16, help="thesis models' batch")
    ap.add_argument("--lr", type=float, default=5e-4, help="thesis models' Adam learning rate")
    args = ap.parse_args()
    args.workdir = args.workdir.resolve()
    args.workdir.mkdir(parents=True, exist_ok=True)
    report: dict = {"workdir": str(args.workdir), "torch": torch.__version__, "threads": torch.get_num_threads(),
                    "convention": CONVENTION, "seeds": {"simulation": args.seed, "training": args.train_seed}}
    if args.dataset is None:
        with phase("simulate"):
            report["simulate"] = simulate(args.workdir, args.episodes, args.seed)
        with phase("publish"):
            report["publish"] = publish(args.workdir, args.jobs, args.test_fraction)
    else:
        report["publish"] = {"path": str(args.dataset), "given": True}
    ds = load_dataset(report["publish"]["path"])
    report["dataset"] = d = describe(ds)
    say(f"dataset {ds.path}: {d['episodes']} episodes ({d['test_episodes']} test, {d['test_episode_share']:.0%}), "
        f"{d['transitions']} transitions ({d['train_transitions']} train / {d['test_transitions']} test), "
        f"{d['excluded']} excluded")
    runs_dir = args.workdir / "runs" / ds.path.stem
    runs: list[Path] = []
    with phase("displacement"):
        report["training"] = {}
        for name, model in ((BACKBONES["mlp"], {}), (BACKBONES["graph"], {"backbone": "graph", "steps": args.graph_steps}),
                            ("disp-mlp-noaction", {"action_input": False})):
            if name == BACKBONES["graph"] and args.graph_steps <= 0:
                continue
            report["training"][name] = train_displacement(ds.path, runs_dir, name, args.train_seed, **model)
            runs.append(runs_dir / name)
    if args.thesis:
        with phase("thesis"):
            thesis_runs, info = train_thesis(args, ds.path, runs_dir, ds.n_points)
            report["training"].update(info)
            runs += thesis_runs
    with phase("evaluate"):
        gt = args.workdir / "ground_truth"
        table = evaluate(runs, ds.path, ground_truth=gt if gt.is_dir() else None,
                         out=args.workdir / f"evaluation-{ds.path.stem}.json", progress=False)
        roll = rollout([r for r in runs if r.name in BACKBONES.values()], ds.path, horizon=5, progress=False,
                       out=args.workdir / f"rollout-{ds.path.stem}.json")
    report["evaluation"] = {k: v for k, v in table.items() if k != "per_transition"}
    report["rollout"] = roll
    mlp = report["training"][BACKBONES["mlp"]]
    report["targets"] = {b: targets(table, roll, b, max(mlp["call_s"], mlp["train_s"]) if b == "mlp" else None)
                         for b, name in BACKBONES.items() if name in report["training"]}
    report["phases_s"] = {k: round(v, 1) for k, v in PHASES.items()}

    print("\n=== evaluation (test transitions) ===")
    print(format_table(table))
    print("\n=== rollouts ===")
    print(format_rollout(roll))
    for backbone, rows in report["targets"].items():
        steps = report["training"][BACKBONES[backbone]]["steps"]
        print(f"\n=== targets (issue 13): displacement {backbone}, {steps} steps ===")
        for t in rows:
            v = t["value"]
            shown = "n/a" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
            status = "n/a" if t["met"] is None else ("MET" if t["met"] else "NOT MET")
            aim = "" if t.get("aim") is None or t["met"] is None else f" (aim {t['aim']}: {'met' if t['aim_met'] else 'not met'})"
            print(f"  {t['target']:<58} {shown:>10}  must {t.get('must')}: {status}{aim}")
    print("phases: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in PHASES.items()))
    out = args.workdir / f"learn-{ds.path.stem}.json"
    out.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(json.dumps(report, default=str))


if __name__ == "__main__":
    main()
