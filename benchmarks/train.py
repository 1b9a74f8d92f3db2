"""doughtrain benchmark.

Speed (always): per encoder, with the thesis sizes (1024 points, latent 256, MLP decoder;
the folding decoder with the first encoder):
  - neighbourhood precompute per cloud (FPS + ball query / kNN), done once per state
  - autoencoder training step (forward, Chamfer, backward, Adam) at --batch-size (32)
  - evaluation throughput (clouds/s, no grad) with cached and with on-the-fly neighbourhoods
  - Chamfer forward+backward at the batch size: KD-tree index trick vs dense distances

Learning (with --dataset PATH, a published dataset):
  - decoder comparison: autoencoders with the mlp and folding decoders, same steps, test CD
    beside the resampling floor
  - dynamics vs baselines: strategy B (and A) from each autoencoder, test CD beside the
    no-change baseline CD(P_t, P_t+1) and the resampling floor
  Learning figures are of the last checkpoint: doughtrain's best.pt is chosen by the test
  loss, so reporting it would select on the test split. benchmarks/learn.py runs the whole
  simulate -> publish -> train comparison in one go.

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


def learning(dataset: str, out: Path, encoder: str, ae_steps: int, dyn_steps: int, batch: int,
             cloud: str, device: str, strategies: list[str]) -> dict:
    from doughtrain.evaluate import evaluate_run, rollout_run
    from doughtrain.train import TrainConfig, fit_autoencoder, fit_dynamics
    from doughtrain.data import load_dataset
    from doughtrain.models import DynamicsModelConfig

    ds = load_dataset(dataset)
    result = {"dataset": ds.summary(), "decoders": {}, "dynamics": {}}
    for decoder in ("mlp", "folding"):
        run = out / f"ae-{encoder}-{decoder}"
        cfg = TrainConfig(steps=ae_steps, batch_size=batch, eval_every=max(ae_steps // 10, 1), device=device)
        t = time.perf_counter()
        fit_autoencoder(ds.path, run, autoencoder_config(encoder, decoder, 256, ds.n_points, cloud), cfg, cloud,
                        resume=(run / "checkpoints" / "last.pt").exists())
        m = evaluate_run(run, ds.path, which="last", device=device)
        result["decoders"][decoder] = {"train_s": time.perf_counter() - t, "reconstruction": m["reconstruction"],
                                       "resampling_floor": m["resampling_floor"]}
        for strategy in strategies:
            drun = out / f"dyn-{strategy}-{encoder}-{decoder}"
            dcfg = TrainConfig(steps=dyn_steps, batch_size=batch, eval_every=max(dyn_steps // 10, 1), device=device)
            scratch = DynamicsModelConfig(autoencoder_config(encoder, decoder, 256, ds.n_points, cloud))
            fit_dynamics(ds.path, drun, strategy, "cd", autoencoder=None if strategy == "A" else run,
                         model_cfg=scratch, cloud=cloud if strategy == "A" else None, cfg=dcfg,
                         resume=(drun / "checkpoints" / "last.pt").exists())
            dm = evaluate_run(drun, ds.path, which="last", device=device)
            ro = rollout_run(drun, ds.path, which="last", device=device)
            result["dynamics"][f"{strategy}-{decoder}"] = {
                **{k: dm[k] for k in ("model", "no_change", "resampling_floor", "beats_no_change", "verdict")},
                "rollout_cd_mm2": {m: [s["cd_mm2"] for s in ro["per_step"][m]] for m in ro["per_step"]}}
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
    if args.dataset:
        report["learning"] = learning(args.dataset, args.out, args.encoder, args.ae_steps, args.dyn_steps,
                                      args.batch_size, args.cloud, str(device), args.strategies)
        for name, r in report["learning"]["decoders"].items():
            print(f"AE {args.encoder}+{name}: test CD {r['reconstruction']['cd']:.5g} "
                  f"({r['reconstruction']['cd_mm2']:.4g} mm²), floor {r['resampling_floor'].get('cd', 'n/a')}")
        for name, r in report["learning"]["dynamics"].items():
            print(f"dynamics {name}: {r['verdict']}; floor {r['resampling_floor'].get('cd', 'n/a')}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "benchmark.json").write_text(json.dumps(report, indent=2) + "\n")
    print(f"written: {args.out / 'benchmark.json'}")


if __name__ == "__main__":
    main()
