"""doughtrain benchmark.

Speed (always): per encoder, with the thesis sizes (1024 points, latent 256, MLP decoder;
the folding decoder with the first encoder), and the displacement model's step (both
backbones, one thread and all):
  - neighbourhood precompute per cloud (FPS + ball query / kNN), done once per state
  - autoencoder training step (forward, Chamfer, backward, Adam) at --batch-size (32)
  - evaluation throughput (clouds/s, no grad) with cached and with on-the-fly neighbourhoods
  - Chamfer forward+backward at the batch size: KD-tree index trick vs dense distances

Learning (with --dataset PATH, a published dataset):
  - decoder comparison: autoencoders with the mlp and folding decoders, same steps, test CD
    beside the resampling floor
  - dynamics vs baselines: strategy B (and A) from each autoencoder and the displacement
    model, in doughtrain's evaluation table (no change, push prior, splice oracle,
    resampling floor, AE caps) and rollouts
  Checkpoints are doughtrain's best.pt, selected on the validation episodes (never on
  test). benchmarks/learn.py runs the whole simulate -> publish -> train comparison.

    python benchmarks/train.py                        # speed only
    python benchmarks/train.py --dataset published/sim40 --ae-steps 3000 --dyn-steps 2000
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from doughtrain import ops
from doughtrain.models import AutoEncoder, autoencoder_config, count_parameters
from doughtrain.train import resolve_device

ENCODERS = ("pointnet", "pointnet2", "point-transformer")


def blobs(batch: int, n: int, seed: int = 0) -> torch.Tensor:
    """Random squashed ellipsoid volumes in the unit sphere (dough-like test clouds)."""
    g = torch.Generator().manual_seed(seed)
    p = torch.randn(batch, n, 3, generator=g)
    p = p / p.norm(dim=-1, keepdim=True) * torch.rand(batch, n, 1, generator=g) ** (1 / 3)
    axes = 0.5 + 0.4 * torch.rand(batch, 1, 3, generator=g)
    return p * axes


def _time(fn, repeats: int, device) -> float:
    fn()  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / repeats


def speed(encoder: str, decoder: str, batch: int, n_points: int, repeats: int, device) -> dict:
    torch.manual_seed(0)
    model = AutoEncoder(autoencoder_config(encoder, decoder, 256, n_points)).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    pts = blobs(batch, n_points).to(device)
    nbrs = model.neighbourhoods(pts)

    def step():
        loss = ops.chamfer_distance(model(pts, nbrs), pts).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    def evaluate(cached):
        with torch.no_grad():
            model(pts, nbrs if cached else None)

    pre = _time(lambda: model.neighbourhoods(pts), 1, device) / batch
    t_step = _time(step, repeats, device)
    t_eval = _time(lambda: evaluate(True), repeats, device)
    t_eval_fly = _time(lambda: evaluate(False), repeats, device)
    return {"encoder": encoder, "decoder": decoder, "parameters": count_parameters(model), "batch": batch, "points": n_points,
            "neighbourhoods_ms_per_cloud": pre * 1000, "train_step_s": t_step,
            "eval_clouds_per_s_cached": batch / t_eval, "eval_clouds_per_s_on_the_fly": batch / t_eval_fly}


def chamfer_speed(batch: int, n_points: int, device) -> dict:
    a = blobs(batch, n_points, 1).to(device).requires_grad_()
    b = blobs(batch, n_points, 2).to(device)
    out = {}
    for method in ("kdtree", "brute"):
        out[f"{method}_fwd_bwd_s"] = _time(lambda: ops.chamfer_distance(a, b, method).sum().backward(), 3, device)
    return out


def displacement_speed(backbone: str, batch: int, n_points: int, repeats: int, threads: int) -> dict:
    """One training step of the displacement model (forward, Chamfer, backward, Adam) on
    dough-like clouds around a grasp, with `threads` torch threads."""
    from doughtrain.displacement import DisplacementConfig, DisplacementModel
    from doughtrain.train import torch_threads
    torch.manual_seed(0)
    model = DisplacementModel(DisplacementConfig(backbone=backbone, scale=0.06))
    with torch.no_grad():
        model.head[-1].weight.normal_(0, 0.01)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    pts = blobs(batch, n_points) * torch.tensor([0.8, 0.8, 0.4]) + torch.tensor([0.0, 0.0, 0.2])
    target = blobs(batch, n_points, 1) * torch.tensor([0.8, 0.8, 0.4]) + torch.tensor([0.0, 0.0, 0.2])
    a = torch.zeros(batch, 11)
    a[:, 3], a[:, 7], a[:, 2], a[:, 9], a[:, 10] = 1.0, 1.0, 0.5, 0.9, 0.3   # TCP above the dough, closing along y

    def step():
        loss = ops.chamfer_distance(model(pts, a), target).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch_threads(threads):
        t = _time(step, repeats, torch.device("cpu"))
    return {"backbone": backbone, "batch": batch, "points": n_points, "threads": threads, "train_step_s": t,
            "parameters": count_parameters(model)}


def learning(dataset: str, out: Path, encoder: str, ae_steps: int, dyn_steps: int, batch: int,
             cloud: str, device: str, strategies: list[str]) -> dict:
    """Autoencoders with both decoders and the latent strategies on them, and the displacement
    model with its defaults, all in one evaluation table (validation-selected checkpoints)."""
    from doughtrain.data import load_dataset
    from doughtrain.displacement import DisplacementConfig
    from doughtrain.evaluate import evaluate, evaluate_autoencoder, format_table, rollout
    from doughtrain.models import DynamicsModelConfig
    from doughtrain.train import fit_autoencoder, fit_displacement, fit_dynamics, train_config

    ds = load_dataset(dataset)
    result = {"dataset": ds.summary(), "decoders": {}}
    runs = []
    for decoder in ("mlp", "folding"):
        run = out / f"ae-{encoder}-{decoder}"
        cfg = train_config("latent", steps=ae_steps, batch_size=batch, eval_every=max(ae_steps // 10, 1), device=device)
        t = time.perf_counter()
        fit_autoencoder(ds.path, run, autoencoder_config(encoder, decoder, 256, ds.n_points, cloud), cfg, cloud,
                        resume=(run / "checkpoints" / "last.pt").exists())
        m = evaluate_autoencoder(run, ds.path, device=device)
        result["decoders"][decoder] = {"train_s": time.perf_counter() - t, "reconstruction": m["reconstruction"],
                                       "resampling_floor": m["resampling_floor"]}
        runs.append(run)
        for strategy in strategies:
            drun = out / f"dyn-{strategy}-{encoder}-{decoder}"
            dcfg = train_config("latent", steps=dyn_steps, batch_size=batch, eval_every=max(dyn_steps // 10, 1),
                                device=device)
            scratch = DynamicsModelConfig(autoencoder_config(encoder, decoder, 256, ds.n_points, cloud))
            fit_dynamics(ds.path, drun, strategy, "cd", autoencoder=None if strategy == "A" else run,
                         model_cfg=scratch, cloud=cloud if strategy == "A" else None, cfg=dcfg,
                         resume=(drun / "checkpoints" / "last.pt").exists())
            runs.append(drun)
    disp = out / "disp-mlp"
    fit_displacement(ds.path, disp, DisplacementConfig(), train_config("displacement", device=device),
                     cloud, resume=(disp / "checkpoints" / "last.pt").exists())
    runs.insert(0, disp)
    table = evaluate(runs, ds.path, device=device, out=out / "evaluation.json")
    print(format_table(table), flush=True)
    dyn = [r for r in runs if "ae-" not in r.name]
    roll = rollout(dyn, ds.path, device=device, out=out / "rollout.json")
    result["evaluation"] = {k: v for k, v in table.items() if k != "per_transition"}
    result["rollout"] = roll["per_step"]
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--encoders", nargs="+", default=list(ENCODERS), choices=ENCODERS)
    ap.add_argument("--decoders", nargs="+", default=["mlp", "folding"], choices=("mlp", "folding"),
                    help="decoders other than mlp are timed with the first encoder")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--dataset", help="published dataset: also run the decoder and dynamics comparison")
    ap.add_argument("--encoder", default="pointnet", choices=ENCODERS, help="encoder for the learning part")
    ap.add_argument("--cloud", default="volumetric", choices=("volumetric", "shell"))
    ap.add_argument("--strategies", nargs="+", default=["B", "C"], choices=("A", "B", "C"))
    ap.add_argument("--ae-steps", type=int, default=2000)
    ap.add_argument("--dyn-steps", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=Path("runs/benchmark"))
    ap.add_argument("--skip-speed", action="store_true")
    args = ap.parse_args()
    device = resolve_device(args.device)
    report = {"device": str(device), "torch": torch.__version__, "threads": torch.get_num_threads(),
              "machine": platform.processor() or platform.machine()}
    if torch.cuda.is_available() and device.type == "cuda":
        report["gpu"] = torch.cuda.get_device_name()
    if not args.skip_speed:
        report["speed"] = []
        pairs = [(e, "mlp") for e in args.encoders] + [(args.encoders[0], d) for d in args.decoders if d != "mlp"]
        for enc, dec in pairs:
            r = speed(enc, dec, args.batch_size, args.points, args.repeats, device)
            report["speed"].append(r)
            print(f"{enc + '+' + dec:>22}: step {r['train_step_s']:.3f} s at batch {r['batch']}, eval "
                  f"{r['eval_clouds_per_s_cached']:.0f} clouds/s cached / {r['eval_clouds_per_s_on_the_fly']:.0f} "
                  f"on the fly, neighbourhoods {r['neighbourhoods_ms_per_cloud']:.1f} ms/cloud, "
                  f"{r['parameters'] / 1e6:.2f} M params", flush=True)
        report["chamfer"] = chamfer_speed(args.batch_size, args.points, device)
        print(f"chamfer fwd+bwd at batch {args.batch_size}: {report['chamfer']}", flush=True)
        report["displacement"] = []
        for backbone in ("mlp", "graph"):
            for threads in (1, torch.get_num_threads()):
                r = displacement_speed(backbone, 8, args.points, args.repeats, threads)
                report["displacement"].append(r)
                print(f"displacement {backbone}: step {r['train_step_s']:.3f} s at batch 8 with {threads} thread(s), "
                      f"{r['parameters'] / 1e3:.1f} k params", flush=True)
    if args.dataset:
        report["learning"] = learning(args.dataset, args.out, args.encoder, args.ae_steps, args.dyn_steps,
                                      args.batch_size, args.cloud, str(device), args.strategies)
        for name, r in report["learning"]["decoders"].items():
            print(f"AE {args.encoder}+{name}: test CD {r['reconstruction']['cd']:.5g} "
                  f"({r['reconstruction']['cd_mm2']:.4g} mm²), floor {r['resampling_floor'].get('cd', 'n/a')}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "benchmark.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"written: {args.out / 'benchmark.json'}")


if __name__ == "__main__":
    main()
