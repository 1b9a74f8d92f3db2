"""Learning benchmark: simulate a dataset big enough to learn from, build and publish it,
then train on it and print the test figures, all in one run against a time budget.

    python benchmarks/learn.py [--workdir /tmp/doughbuild-learn] [--episodes 55] [--budget-min 60]

Phases (each one's wall time is printed, and the total against --budget-min):
  simulate  `doughrig.simulate(DIR, episodes=N, seed=S)` at the rig's default 320x240,
            3 Hz (or --resolution / --fps); skipped when DIR/recordings exists
  publish   copy pipeline.yaml into DIR and `doughbuild publish -p DIR/pipeline.yaml -j J -q
            --json`: builds every stage; states that fail a stage are excluded (counted)
  ae        two autoencoders, same PointNet encoder, same steps, batch and seed: the thesis
            MLP decoder and the folding decoder; test Chamfer on the test episodes'
            (meta/split) input states, beside the resampling floor
  dynamics  strategy B (the better autoencoder frozen; Action-MLP + Global-MLP train) with
            the thesis' plain Global-MLP; test CD(prediction, P_t+1) beside the no-change
            baseline CD(P_t, P_t+1), the resampling floor, and the autoencoder's own
            reconstruction of P_t+1 (a frozen-autoencoder model must get near it, and it
            below CD(P_t, P_t+1), to beat the no-change baseline)
  extras    while the budget allows: B with a residual Global-MLP (z_t+1 = z_t + f(z_t, a)),
            strategy C (fine-tuned), strategy A (scratch) -- each is started only when its
            estimated time (from the measured step times) fits in what is left

Figures are on the volumetric clouds, evaluated at the last checkpoint (not `best.pt`,
which doughtrain picks by the test loss). Chamfer convention (doughtrain.evaluate):
CD = mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2, in normalised units (the unit sphere of
the dataset's normaliser) and in mm^2; cd_rms_mm = sqrt(cd_mm2 / 2). The last line of
output is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import torch  # noqa: E402

from doughtrain import ops  # noqa: E402
from doughtrain.checkpoint import load_model  # noqa: E402
from doughtrain.data import TrainingData, load_dataset  # noqa: E402
from doughtrain.evaluate import CONVENTION, evaluate_run, summarise  # noqa: E402
from doughtrain.models import DynamicsConfig, DynamicsModelConfig, autoencoder_config  # noqa: E402
from doughtrain.train import TrainConfig, fit_autoencoder, fit_dynamics, resolve_device  # noqa: E402

T0 = time.perf_counter()
PHASES: dict[str, float] = {}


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


def fmt(s: dict) -> str:
    return f"{s['cd']:.5f} ({s['cd_mm2']:.3f} mm², rms {s['cd_rms_mm']:.3f} mm, n={s['n']})"


# ------------------------------------------------------------------------- dataset


def simulate(workdir: Path, episodes: int, seed: int, resolution: str | None, fps: float | None) -> dict:
    rec = workdir / "recordings"
    if rec.exists():
        n = sum(1 for p in rec.glob("*/*") if p.is_dir())
        say(f"{rec} exists ({n} episodes): simulation skipped")
        return {"skipped": True, "episodes": n}
    from doughrig import DEFAULT_FPS, DEFAULT_RESOLUTION
    from doughrig import simulate as rig_simulate
    kw = {}
    if resolution:
        kw["resolution"] = tuple(int(x) for x in resolution.lower().split("x"))
    if fps:
        kw["fps"] = fps
    res, rate = kw.get("resolution", DEFAULT_RESOLUTION), kw.get("fps", DEFAULT_FPS)
    say(f"simulating {episodes} episodes, seed {seed}, {res[0]}x{res[1]} px at {rate:g} Hz into {workdir}")
    s = rig_simulate(workdir, episodes=episodes, seed=seed, progress=lambda m: say("  " + m), **kw)
    eps = s["episodes"]
    return {"skipped": False, "episodes": len(eps), "resolution": list(res), "fps": float(rate),
            "grasps": int(sum(e["n_grasps"] for e in eps)), "seconds": s["seconds"],
            "bytes": s["sizes"]["total_bytes"]}


def publish(workdir: Path, jobs: int) -> dict:
    shutil.copyfile(REPO / "pipeline.yaml", workdir / "pipeline.yaml")
    exe = Path(sys.executable).with_name("doughbuild")
    cmd = [str(exe if exe.exists() else "doughbuild"), "publish", "-p", str(workdir / "pipeline.yaml"),
           "-j", str(jobs), "-q", "--json"]
    say(" ".join(cmd))
    p = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        raise SystemExit(f"publish printed no JSON (exit {p.returncode}):\n{p.stdout}")
    info = json.loads(lines[-1])
    b = info["build"]
    say(f"publish exit {p.returncode}: built {b['built']}, restored {b['restored']}, fresh {b['fresh']}, "
        f"failed {b['failed']}, skipped {b['skipped']} units in {b['seconds']:.0f} s -> {info['path']}")
    by_stage: dict[str, int] = {}
    for f in b["failures"]:
        by_stage[f["stage"]] = by_stage.get(f["stage"], 0) + 1
    if by_stage:
        say(f"failed units by stage: {by_stage}")
        for f in b["failures"][:10]:
            say(f"  {f['stage']} {f['partition']}: {str(f['error']).splitlines()[0][:160]}")
    return {"exit": p.returncode, "path": info["path"], "created": info["created"],
            **{k: b[k] for k in ("built", "restored", "failed", "skipped", "fresh", "seconds")},
            "failed_by_stage": by_stage}


def describe(ds) -> dict:
    excl = ds.attrs.get("excluded", {}) or {}
    why = excl.get("why", {}) if isinstance(excl, dict) else {}
    s = ds.summary()
    return {"episodes": s["episodes"], "states": s["states"], "transitions": int(ds.has_action.sum()),
            "train_episodes": s["train_episodes"], "test_episodes": s["test_episodes"],
            "train_transitions": s["train_transitions"], "test_transitions": s["test_transitions"],
            "train_input_states": len(ds.states("train", True)), "test_input_states": len(ds.states("test", True)),
            "excluded": int(excl.get("count", len(why))) if isinstance(excl, dict) else None,
            "excluded_episodes": sorted(k for k in why if "/" not in k), "points": s["points"],
            "split_mode": s["split_mode"], "test_fraction": ds.attrs.get("test_fraction")}


# ------------------------------------------------------------------------ training


def _cfg(args, steps: int) -> TrainConfig:
    return TrainConfig(steps=steps, batch_size=args.batch_size, lr=args.lr, eval_every=max(steps // 5, 1),
                       seed=args.train_seed, device=args.device)


def _resume(run: Path) -> bool:
    return (run / "checkpoints" / "last.pt").exists()


def _train_seconds(run: Path) -> float:
    h = json.loads((run / "history.json").read_text())
    return float(h["test"][-1][2]) if h["test"] else float("nan")


def train_ae(args, ds_path, runs: Path, decoder: str) -> dict:
    run = runs / f"ae-{args.encoder}-{decoder}"
    t = time.perf_counter()
    fit_autoencoder(ds_path, run, autoencoder_config(args.encoder, decoder, 256, args.points, "volumetric"),
                    _cfg(args, args.ae_steps), "volumetric", resume=_resume(run), progress=False)
    fit_s = time.perf_counter() - t
    m = evaluate_run(run, ds_path, which="last", device=args.device)
    return {"run": str(run), "steps": args.ae_steps, "wall_s": time.perf_counter() - t, "fit_s": fit_s,
            "loop_s": _train_seconds(run), "s_per_step": _train_seconds(run) / args.ae_steps,
            "test": m["reconstruction"], "split": m["split"], "resampling_floor": m["resampling_floor"]}


@torch.no_grad()
def ae_references(ae_run: Path, ds, device) -> dict:
    """On the test transitions: the autoencoder's reconstruction of P_t+1 (no latent model
    on this autoencoder can beat it on average by much) and decode(encode(P_t)) vs P_t+1
    (the no-change prediction made through the autoencoder)."""
    tm = load_model(ae_run, "last", device)
    data = TrainingData.build(ds, tm.cloud, tm.normaliser, tm.device)
    data.cache_neighbourhoods(tm.model.encoder)
    split = data.eval_split("transitions")
    rows = data.transitions[split]
    rec1, rec0 = [], []
    for a in range(0, len(rows), 64):
        r = rows[a:a + 64]
        p1 = data.points[r + 1]
        rec1.append(ops.chamfer_distance(tm.model(p1, data.neighbourhoods_of(r + 1)), p1).cpu())
        rec0.append(ops.chamfer_distance(tm.model(data.points[r], data.neighbourhoods_of(r)), p1).cpu())
    return {"ae_reconstruction_of_next": summarise(torch.cat(rec1).numpy(), tm.normaliser),
            "ae_no_change": summarise(torch.cat(rec0).numpy(), tm.normaliser)}


def train_dyn(args, ds_path, runs: Path, name: str, strategy: str, ae_run: Path | None, decoder: str,
              residual: bool) -> dict:
    run = runs / f"dyn-{name}"
    mcfg = DynamicsModelConfig(autoencoder_config(args.encoder, decoder, 256, args.points, "volumetric"),
                               DynamicsConfig(residual=residual))
    t = time.perf_counter()
    fit_dynamics(ds_path, run, strategy, "cd", autoencoder=ae_run if strategy != "A" else None,
                 model_cfg=mcfg, cfg=_cfg(args, args.dyn_steps),
                 cloud="volumetric" if strategy == "A" else None, resume=_resume(run), progress=False)
    fit_s = time.perf_counter() - t
    m = evaluate_run(run, ds_path, which="last", device=args.device)
    return {"run": str(run), "strategy": strategy, "residual": residual, "decoder": decoder,
            "autoencoder": str(ae_run) if ae_run else None, "steps": args.dyn_steps,
            "wall_s": time.perf_counter() - t, "fit_s": fit_s, "s_per_step": _train_seconds(run) / args.dyn_steps,
            "test": m["model"], "no_change": m["no_change"], "resampling_floor": m["resampling_floor"],
            "beats_no_change": m["beats_no_change"], "ratio_to_no_change": m["model"]["cd"] / m["no_change"]["cd"],
            "verdict": m["verdict"], "split": m["split"]}


# ---------------------------------------------------------------------------- main


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/doughbuild-learn"))
    ap.add_argument("--episodes", type=int, default=55,
                    help="40 episodes give ~150 transitions (3.7 per episode); 55 give ~200")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed")
    ap.add_argument("--resolution", help="WxH for the simulated cameras (default: the rig's 320x240)")
    ap.add_argument("--fps", type=float, help="image rate (default: the rig's 3 Hz)")
    ap.add_argument("--jobs", "-j", type=int, default=2)
    ap.add_argument("--budget-min", type=float, default=60.0, help="stated wall-time budget of the whole run")
    ap.add_argument("--encoder", default="pointnet", choices=("pointnet", "pointnet2", "point-transformer"))
    ap.add_argument("--ae-steps", type=int, default=800)
    ap.add_argument("--dyn-steps", type=int, default=800)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--lr", type=float, default=5e-4, help="Adam learning rate (thesis: 1e-4 over many more steps)")
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--extras", nargs="*", default=["B-residual", "C", "A"],
                    choices=("B-residual", "C", "A"), help="further dynamics runs, in order, while the budget allows")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    args.device = str(resolve_device(args.device))
    args.workdir = args.workdir.resolve()
    args.workdir.mkdir(parents=True, exist_ok=True)
    budget_s = args.budget_min * 60
    report: dict = {"workdir": str(args.workdir), "budget_min": args.budget_min, "torch": torch.__version__,
                    "threads": torch.get_num_threads(), "device": args.device, "convention": CONVENTION,
                    "train": {"encoder": args.encoder, "ae_steps": args.ae_steps, "dyn_steps": args.dyn_steps,
                              "batch_size": args.batch_size, "lr": args.lr, "seed": args.train_seed,
                              "cloud": "volumetric", "evaluated_at": "last checkpoint"}}
    say(f"learning benchmark in {args.workdir}; budget {args.budget_min:g} min; torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {args.device}")

    with phase("simulate"):
        report["simulate"] = simulate(args.workdir, args.episodes, args.seed, args.resolution, args.fps)
    with phase("publish"):
        report["publish"] = publish(args.workdir, args.jobs)
    ds = load_dataset(report["publish"]["path"])
    ds_path = ds.path
    args.points = ds.n_points
    report["dataset"] = describe(ds)
    d = report["dataset"]
    say(f"dataset {ds_path}: {d['episodes']} episodes ({d['train_episodes']} train / {d['test_episodes']} test), "
        f"{d['states']} states, {d['transitions']} transitions ({d['train_transitions']} train / "
        f"{d['test_transitions']} test), {d['excluded']} excluded (whole episodes: {d['excluded_episodes'] or 'none'})")

    runs = args.workdir / "runs" / ds_path.stem   # one folder per published version; reruns resume
    with phase("ae"):
        report["autoencoders"] = {}
        for decoder in ("mlp", "folding"):
            r = train_ae(args, ds_path, runs, decoder)
            report["autoencoders"][decoder] = r
            say(f"AE {args.encoder}+{decoder}: {r['steps']} steps in {r['fit_s']:.0f} s ({r['s_per_step']:.2f} s/step); "
                f"test CD {fmt(r['test'])}")
        floor = report["autoencoders"]["mlp"]["resampling_floor"]
        if floor.get("available"):
            say(f"resampling floor (test input states): {fmt(floor)}")
    aes = report["autoencoders"]
    better = min(aes, key=lambda k: aes[k]["test"]["cd"])
    report["better_decoder"] = better
    ae_run = Path(aes[better]["run"])

    report["dynamics"] = {}
    with phase("dynamics"):
        r = train_dyn(args, ds_path, runs, f"B-{better}", "B", ae_run, better, False)
        r.update(ae_references(ae_run, ds, args.device))
        report["dynamics"][f"B-{better}"] = r
        say(f"dynamics B ({better} AE frozen, thesis Global-MLP): {r['steps']} steps in {r['fit_s']:.0f} s; "
            f"test CD {fmt(r['test'])}")
        say(f"  no-change CD(P_t, P_t+1) {fmt(r['no_change'])}")
        if r["resampling_floor"].get("available"):
            say(f"  resampling floor (P_t+1)  {fmt(r['resampling_floor'])}")
        say(f"  AE reconstruction of P_t+1 {fmt(r['ae_reconstruction_of_next'])}; "
            f"decode(encode(P_t)) vs P_t+1 {fmt(r['ae_no_change'])}")
        say(f"  {r['verdict']}")

    with phase("extras"):
        for extra in args.extras:
            strategy, residual = extra[0], extra.endswith("residual")
            # measured (55 episodes, 2 cores): C and A steps cost ~1.5x the AE step
            per_step = {"B": r["s_per_step"], "C": aes[better]["s_per_step"] * 1.5,
                        "A": aes[better]["s_per_step"] * 1.5}[strategy]
            estimate = per_step * args.dyn_steps + 60
            left = budget_s - (time.perf_counter() - T0)
            if estimate > left:
                say(f"{extra}: skipped, needs ~{estimate:.0f} s, {left:.0f} s left in the budget")
                report["dynamics"][extra] = {"skipped": f"needs ~{estimate:.0f} s, {left:.0f} s left"}
                continue
            name = f"{extra}-{better}" if strategy != "A" else f"A-{better}"
            e = train_dyn(args, ds_path, runs, name, strategy, ae_run if strategy != "A" else None, better, residual)
            report["dynamics"][name] = e
            say(f"dynamics {name}: {e['steps']} steps in {e['fit_s']:.0f} s; test CD {fmt(e['test'])}; {e['verdict']}")

    total = time.perf_counter() - T0
    report["phases_s"] = {k: round(v, 1) for k, v in PHASES.items()}
    report["total_s"] = round(total, 1)
    report["within_budget"] = total <= budget_s

    print("\n=== summary ===")
    print(f"dataset: {d['episodes']} episodes, {d['states']} states, {d['transitions']} transitions "
          f"({d['test_episodes']} test episodes, {d['test_transitions']} test transitions, "
          f"{d['test_input_states']} test input states); {d['excluded']} states excluded")
    print(f"Chamfer: {CONVENTION}")
    for k, a in aes.items():
        print(f"  AE {args.encoder}+{k:8s} test CD {fmt(a['test'])}   [{a['steps']} steps, {a['fit_s']:.0f} s]")
    if floor.get("available"):
        print(f"  resampling floor          {fmt(floor)}")
    for k, v in report["dynamics"].items():
        if "skipped" in v:
            print(f"  dynamics {k:18s} skipped ({v['skipped']})")
            continue
        print(f"  dynamics {k:18s} test CD {fmt(v['test'])}  = {v['ratio_to_no_change']:.2f}x no-change"
              f"  ({'BEATS' if v['beats_no_change'] else 'does NOT beat'} no-change)")
    print(f"  no-change CD(P_t, P_t+1)  {fmt(r['no_change'])}")
    print(f"  {better} AE's own reconstruction of P_t+1 {fmt(r['ae_reconstruction_of_next'])} "
          "(decoding the encoder's own latent of P_t+1; B and C must get near it to beat no-change)")
    if r["resampling_floor"].get("available"):
        print(f"  resampling floor (P_t+1)  {fmt(r['resampling_floor'])}")
    print("phases: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in PHASES.items())
          + f"; total {total / 60:.1f} min against a budget of {args.budget_min:g} min "
          f"({'within' if total <= budget_s else 'OVER'})")
    (args.workdir / "learn.json").write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(json.dumps(report, default=str))


if __name__ == "__main__":
    main()
