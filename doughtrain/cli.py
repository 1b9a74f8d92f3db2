"""doughtrain command line: fit-ae, fit-dynamics, evaluate, rollout, info.

Every command takes --dataset (a published vN.zarr, its NAME folder or NAME/latest)
and writes into a run folder (see checkpoint.py). Problems with inputs are reported as
one line, "doughtrain: error: ...", exit status 2, without a traceback.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from .errors import DoughtrainError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Train and evaluate dough autoencoders and dynamics models on a published doughbuild dataset.")


class Encoder(str, Enum):
    pointnet = "pointnet"
    pointnet2 = "pointnet2"
    point_transformer = "point-transformer"


class Decoder(str, Enum):
    mlp = "mlp"
    folding = "folding"


class Cloud(str, Enum):
    volumetric = "volumetric"
    shell = "shell"


class Strategy(str, Enum):
    A = "A"
    B = "B"
    C = "C"


class Loss(str, Enum):
    cd = "cd"
    latent = "latent"


class Which(str, Enum):
    best = "best"
    last = "last"


DATASET = typer.Option(..., "--dataset", "-d", help="published dataset: vN.zarr, its NAME folder, or NAME/latest")
OUT = typer.Option(None, "--out", "-o", help="run folder (default: runs/<derived name>)")


def _train_config(steps, batch_size, lr, eval_every, seed, device, augment, ae_states="inputs"):
    from .train import TrainConfig
    return TrainConfig(steps=steps, batch_size=batch_size, lr=lr, eval_every=eval_every, seed=seed,
                       device=device, augment=augment, ae_states=ae_states)


def _report(result: dict) -> None:
    def line(name, s):
        if s.get("available", True):
            typer.echo(f"  {name:<18} CD {s['cd']:.5g}  ({s['cd_mm2']:.4g} mm², rms {s['cd_rms_mm']:.3g} mm, n={s['n']})")
        else:
            typer.echo(f"  {name:<18} n/a: {s['reason']}")
    typer.echo(f"{result['kind']} on {result['split']} split ({result['cloud']}), step {result['step']}:")
    if result["kind"] == "autoencoder":
        line("reconstruction", result["reconstruction"])
    else:
        line("model", result["model"])
        line("no change", result["no_change"])
    line("resampling floor", result["resampling_floor"])
    if result["kind"] == "dynamics":
        typer.echo(f"  the model {result['verdict']}")
    if "warning" in result:
        typer.echo(f"  warning: {result['warning']}")


@app.command("fit-ae")
def fit_ae(
    dataset: Path = DATASET,
    encoder: Encoder = typer.Option(Encoder.pointnet, help="encoder architecture (thesis A.2 sizes)"),
    decoder: Decoder = typer.Option(Decoder.mlp, help="mlp: the thesis decoder; folding: FoldingNet-style"),
    cloud: Cloud = typer.Option(Cloud.volumetric, help="which published cloud to learn"),
    latent_size: int = typer.Option(256, help="latent vector size"),
    steps: int = typer.Option(2000, help="Adam steps in total (a resumed run continues to this)"),
    batch_size: int = typer.Option(32),
    lr: float = typer.Option(1e-4, help="Adam learning rate"),
    eval_every: int = typer.Option(100, help="test loss and checkpoint cadence, in steps"),
    seed: int = typer.Option(0),
    device: str = typer.Option("auto", help="auto, cpu, cuda"),
    augment: bool = typer.Option(True, help="random 6-degree z-rotations and YZ mirroring"),
    ae_states: str = typer.Option("inputs", help="inputs: states before a grasp (thesis); all: every state"),
    out: Optional[Path] = OUT,
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from checkpoints/last.pt"),
):
    """Pre-train an autoencoder (encoder + decoder) with the Chamfer loss."""
    from .evaluate import evaluate_run
    from .models import autoencoder_config
    from .data import load_dataset
    from .train import fit_autoencoder

    if ae_states not in ("inputs", "all"):
        raise DoughtrainError(f"--ae-states {ae_states!r}: choose inputs or all")
    ds = load_dataset(dataset)
    out = out or Path("runs") / f"ae-{encoder.value}-{decoder.value}-{cloud.value}"
    model_cfg = autoencoder_config(encoder.value, decoder.value, latent_size, ds.n_points, cloud.value)
    cfg = _train_config(steps, batch_size, lr, eval_every, seed, device, augment, ae_states)
    fit_autoencoder(ds.path, out, model_cfg, cfg, cloud.value, resume)
    _report(evaluate_run(out, ds.path, device=device))
    typer.echo(f"run folder: {out}")


@app.command("fit-dynamics")
def fit_dynamics_cmd(
    dataset: Path = DATASET,
    strategy: Strategy = typer.Option(Strategy.B, help="A: from scratch; B: frozen pre-trained AE; C: fine-tuned AE"),
    loss: Loss = typer.Option(Loss.cd, help="cd: Chamfer on the decoded prediction; latent: 'MLE' latent MSE (B only)"),
    ae: Optional[Path] = typer.Option(None, "--ae", help="fit-ae run folder or checkpoint (strategies B, C)"),
    encoder: Encoder = typer.Option(Encoder.pointnet, help="strategy A only (B/C take the AE's)"),
    decoder: Decoder = typer.Option(Decoder.mlp, help="strategy A only"),
    cloud: Optional[Cloud] = typer.Option(None, help="strategy A: default volumetric; B/C: the AE's"),
    latent_size: int = typer.Option(256, help="strategy A only"),
    residual: bool = typer.Option(False, help="predict z_t+1 = z_t + Global-MLP(z_t, z_A) (beyond the thesis)"),
    steps: int = typer.Option(2000, help="Adam steps in total (a resumed run continues to this)"),
    batch_size: int = typer.Option(32),
    lr: float = typer.Option(1e-4, help="Adam learning rate"),
    eval_every: int = typer.Option(100, help="test loss and checkpoint cadence, in steps"),
    seed: int = typer.Option(0),
    device: str = typer.Option("auto", help="auto, cpu, cuda"),
    augment: bool = typer.Option(True, help="random 6-degree z-rotations and YZ mirroring"),
    out: Optional[Path] = OUT,
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from checkpoints/last.pt"),
):
    """Train the dynamics model (Action-MLP, Global-MLP, decoder) with strategy A, B or C."""
    from .data import load_dataset
    from .evaluate import evaluate_run
    from .models import DynamicsConfig, DynamicsModelConfig, autoencoder_config
    from .train import fit_dynamics

    ds = load_dataset(dataset)
    if strategy == Strategy.A:
        ae_cfg = autoencoder_config(encoder.value, decoder.value, latent_size, ds.n_points,
                                    (cloud or Cloud.volumetric).value)
        tag = f"{encoder.value}-{decoder.value}"
    else:
        ae_cfg = autoencoder_config(n_points=ds.n_points)   # replaced by the AE's own config
        tag = Path(ae).name if ae else "ae"
    model_cfg = DynamicsModelConfig(ae_cfg, DynamicsConfig(residual=residual))
    out = out or Path("runs") / f"dyn-{strategy.value}-{loss.value}-{tag}"
    cfg = _train_config(steps, batch_size, lr, eval_every, seed, device, augment)
    fit_dynamics(ds.path, out, strategy.value, loss.value, ae, model_cfg, cfg,
                 cloud.value if cloud else None, resume)
    _report(evaluate_run(out, ds.path, device=device))
    typer.echo(f"run folder: {out}")


@app.command()
def evaluate(
    run: Path = typer.Argument(..., help="run folder (or a checkpoint file inside one)"),
    dataset: Optional[Path] = typer.Option(None, "--dataset", "-d", help="default: the run's dataset"),
    checkpoint: Which = typer.Option(Which.best),
    device: str = typer.Option("auto"),
    floor_states: int = typer.Option(32, help="states used for the resampling floor"),
):
    """Test Chamfer (normalised and mm²) beside the no-change baseline and resampling floor."""
    from .evaluate import evaluate_run
    _report(evaluate_run(run, dataset, checkpoint.value, device, floor_states))


@app.command()
def rollout(
    run: Path = typer.Argument(..., help="dynamics run folder"),
    dataset: Optional[Path] = typer.Option(None, "--dataset", "-d", help="default: the run's dataset"),
    checkpoint: Which = typer.Option(Which.best),
    split: str = typer.Option("test"),
    device: str = typer.Option("auto"),
):
    """Long-horizon rollout over each episode, feeding predictions back; per-step CD vs truth."""
    from .evaluate import rollout_run
    result = rollout_run(run, dataset, checkpoint.value, device, split)
    typer.echo(f"rollout over {len(result['episodes'])} {result['split']} episodes (CD mm², mean per step):")
    typer.echo("  step  re-encoded   latent  no-change")
    for k, (c, l, b) in enumerate(zip(*(result["per_step"][m] for m in ("cloud", "latent", "no_change"))), 1):
        typer.echo(f"  {k:>4}  {c['cd_mm2']:>10.4g} {l['cd_mm2']:>8.4g} {b['cd_mm2']:>10.4g}")
    if "warning" in result:
        typer.echo(f"  warning: {result['warning']}")
    typer.echo(f"written: {Path(result['run']) / 'rollout.json'}")


@app.command()
def info(dataset: Path = DATASET):
    """Check a published dataset and print its summary."""
    from .data import load_dataset
    typer.echo(json.dumps(load_dataset(dataset).summary(), indent=2))


def main(argv: list[str] | None = None) -> None:
    try:
        app(args=argv, prog_name="doughtrain")
    except DoughtrainError as e:
        print(f"doughtrain: error: {e}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("doughtrain: interrupted; continue with --resume", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
