"""doughtrain command line: fit-ae, fit-dynamics, evaluate, rollout, info.

Every command takes --dataset (a published vN.zarr, its NAME folder or NAME/latest, local or s3://)
and writes into a run folder (see checkpoint.py). Problems with inputs are reported as
one line, "doughtrain: error: ...", exit status 2, without a traceback.

The choices (encoders, decoders, dynamics models, backbones, strategies) come from the
registries in doughtrain.models; the training options (one per TrainConfig field) and
their defaults from doughtrain.train (TrainConfig, MODEL_DEFAULTS).
"""

from __future__ import annotations

import functools
import inspect
import json
import sys
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from .errors import DoughtrainError
from .models import BACKBONES, DECODERS, DYNAMICS_MODELS, ENCODERS, STRATEGIES
from .train import LOSSES, MODEL_DEFAULTS, config_fields

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Train and evaluate dough autoencoders and dynamics models on a published doughbuild dataset.")


def _choices(name: str, keys) -> type[Enum]:
    return Enum(name, {k: k for k in keys}, type=str)


Encoder = _choices("Encoder", ENCODERS)
Decoder = _choices("Decoder", DECODERS)
Model = _choices("Model", DYNAMICS_MODELS)
Backbone = _choices("Backbone", BACKBONES)
Strategy = _choices("Strategy", STRATEGIES)
Loss = _choices("Loss", LOSSES)
Cloud = _choices("Cloud", ("volumetric", "shell"))
Which = _choices("Which", ("best", "last"))

DATASET = typer.Option(..., "--dataset", "-d", help="published dataset: vN.zarr, its NAME folder, or NAME/latest; locally or at s3://BUCKET/PREFIX/NAME")
OUT = typer.Option(None, "--out", "-o", help="run folder (default: runs/<derived name>)")
_TYPES = {"int": int, "float": float, "str": str, "bool": bool}


def train_options(fn):
    """Add one option per TrainConfig field to a command; the command receives the
    given ones (not None) as `train_overrides`. Help texts show each model's default."""
    sig = inspect.signature(fn)
    own = [p for p in sig.parameters.values() if p.name != "train_overrides"]
    extra = []
    for name, typ, default, help_text in config_fields():
        defaults = {m: d.get(name, default) for m, d in MODEL_DEFAULTS.items()}
        shown = (f"{default}" if len(set(map(str, defaults.values()))) == 1
                 else ", ".join(f"{v} ({m})" for m, v in defaults.items()))
        py = _TYPES[typ if isinstance(typ, str) else typ.__name__]
        flag = f"--{name.replace('_', '-')}"
        decl = [f"{flag}/--no-{name.replace('_', '-')}"] if py is bool else [flag]
        extra.append(inspect.Parameter(
            name, inspect.Parameter.KEYWORD_ONLY, annotation=Optional[py],
            default=typer.Option(None, *decl, help=f"{help_text}; default: {shown}", show_default=False,
                                 rich_help_panel="Training")))

    @functools.wraps(fn)
    def wrapper(**kwargs):
        overrides = {f[0]: kwargs.pop(f[0]) for f in config_fields() if f[0] in kwargs}
        return fn(**kwargs, train_overrides=overrides)
    wrapper.__signature__ = sig.replace(parameters=own + extra)
    return wrapper


def _report_ae(result: dict) -> None:
    def line(name, s):
        if s.get("available", True):
            typer.echo(f"  {name:<18} CD {s['cd']:.5g}  ({s['cd_mm2']:.4g} mm², rms {s['cd_rms_mm']:.3g} mm, n={s['n']})")
        else:
            typer.echo(f"  {name:<18} n/a: {s['reason']}")
    typer.echo(f"autoencoder on {result['split']} split ({result['cloud']}), step {result['step']}:")
    line("reconstruction", result["reconstruction"])
    line("resampling floor", result["resampling_floor"])
    if "warning" in result:
        typer.echo(f"  warning: {result['warning']}")


@app.command("fit-ae")
@train_options
def fit_ae(
    dataset: str = DATASET,
    encoder: Encoder = typer.Option("pointnet", help="encoder architecture (thesis A.2 sizes)"),
    decoder: Decoder = typer.Option("mlp", help="mlp: the thesis decoder; folding: FoldingNet-style"),
    cloud: Cloud = typer.Option("volumetric", help="which published cloud to learn"),
    latent_size: int = typer.Option(256, help="latent vector size"),
    out: Optional[Path] = OUT,
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from checkpoints/last.pt"),
    train_overrides: dict = None,
):
    """Pre-train an autoencoder (encoder + decoder) with the Chamfer loss."""
    from .data import load_dataset
    from .evaluate import evaluate_autoencoder
    from .models import autoencoder_config
    from .train import fit_autoencoder, train_config

    cfg = train_config("latent", **train_overrides)
    ds = load_dataset(dataset)
    encoder, decoder, cloud = Encoder(encoder).value, Decoder(decoder).value, Cloud(cloud).value
    out = out or Path("runs") / f"ae-{encoder}-{decoder}-{cloud}"
    model_cfg = autoencoder_config(encoder, decoder, latent_size, ds.n_points, cloud)
    fit_autoencoder(ds.path, out, model_cfg, cfg, cloud, resume)
    _report_ae(evaluate_autoencoder(out, ds.path, device=cfg.device))
    typer.echo(f"run folder: {out}")


@app.command("fit-dynamics")
@train_options
def fit_dynamics_cmd(
    dataset: str = DATASET,
    model: Model = typer.Option("latent", help="latent: the thesis (decode P_t+1 from a latent, --strategy); "
                                "displacement: P_t + Δ(P_t, gripper)"),
    strategy: Strategy = typer.Option("B", help="latent: A from scratch; B frozen pre-trained AE; C fine-tuned AE"),
    loss: Loss = typer.Option("cd", help="latent: cd on the decoded prediction; latent: 'MLE' latent MSE (B only)"),
    ae: Optional[Path] = typer.Option(None, "--ae", help="latent B, C: fit-ae run folder or checkpoint"),
    encoder: Encoder = typer.Option("pointnet", help="latent A only (B/C take the AE's)"),
    decoder: Decoder = typer.Option("mlp", help="latent A only"),
    latent_size: int = typer.Option(256, help="latent A only"),
    residual: bool = typer.Option(False, help="latent: z_t+1 = z_t + Global-MLP(z_t, z_A) (beyond the thesis)"),
    backbone: Backbone = typer.Option("mlp", help="displacement: mlp (per point + global pooling) or graph "
                                      "(kNN EdgeConv + dough<-finger edges)"),
    action_input: bool = typer.Option(True, "--action/--no-action",
                                      help="displacement: --no-action is the control that never sees the grasp"),
    hidden: int = typer.Option(64, help="displacement: layer width"),
    cloud: Optional[Cloud] = typer.Option(None, help="default volumetric (latent B/C: the AE's)"),
    out: Optional[Path] = OUT,
    resume: bool = typer.Option(False, "--resume", help="continue the run in --out from checkpoints/last.pt"),
    train_overrides: dict = None,
):
    """Train a dynamics model: the thesis latent model (strategy A, B or C) or the displacement model."""
    from .data import load_dataset
    from .evaluate import evaluate, format_table
    from .models import DisplacementConfig, DynamicsConfig, DynamicsModelConfig, autoencoder_config
    from .train import fit_dynamics, train_config

    model = Model(model).value
    cfg = train_config(model, **train_overrides)
    ds = load_dataset(dataset)
    cloud_v = Cloud(cloud).value if cloud else None
    if model == "displacement":
        mcfg = DisplacementConfig(backbone=Backbone(backbone).value, action_input=action_input, hidden=hidden)
        out = out or Path("runs") / f"disp-{mcfg.backbone}{'' if action_input else '-noaction'}"
        fit_dynamics(ds.path, out, model_cfg=mcfg, cfg=cfg, cloud=cloud_v, resume=resume, model=model,
                     autoencoder=ae, loss=Loss(loss).value)
    else:
        strategy = Strategy(strategy).value
        if strategy == "A":
            ae_cfg = autoencoder_config(Encoder(encoder).value, Decoder(decoder).value, latent_size, ds.n_points,
                                        cloud_v or "volumetric")
            tag = f"{Encoder(encoder).value}-{Decoder(decoder).value}"
        else:
            ae_cfg = autoencoder_config(n_points=ds.n_points)   # replaced by the AE's own config
            tag = Path(ae).name if ae else "ae"
        mcfg = DynamicsModelConfig(ae_cfg, DynamicsConfig(residual=residual))
        out = out or Path("runs") / f"dyn-{strategy}-{Loss(loss).value}-{tag}"
        fit_dynamics(ds.path, out, strategy, Loss(loss).value, ae, mcfg, cfg, cloud_v, resume, model=model)
    typer.echo(format_table(evaluate([out], ds.path, device=cfg.device)))
    typer.echo(f"run folder: {out}")


@app.command()
def evaluate(
    runs: List[Path] = typer.Argument(..., help="run folders (or checkpoint files); all on one dataset and cloud"),
    dataset: Optional[str] = typer.Option(None, "--dataset", "-d", help="default: the first run's dataset"),
    checkpoint: Which = typer.Option("best", help="best: the step with the lowest VALIDATION loss; last"),
    ground_truth: Optional[Path] = typer.Option(None, "--ground-truth", help="simulated data: the simulator's "
                                                "ground_truth/ folder; adds volume and IoU against the true meshes"),
    save_predictions: Optional[Path] = typer.Option(None, "--save-predictions", help="FILE.npz: rows, next_rows, "
                                                    "predicted (T,N,3) float32 metres (one RUN)"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="result JSON (default: RUN/metrics.json of the first run; metrics-last.json with --checkpoint last)"),
    emd: bool = typer.Option(True, "--emd/--no-emd", help="exact EMD per transition (~30 ms each)"),
    floor_states: int = typer.Option(256, help="at most this many P_t+1 states for the resampling floor"),
    split: str = typer.Option("test", help="test; or val / train (the first run's validation or training "
                              "episodes: for model development without looking at test)"),
    json_out: bool = typer.Option(False, "--json", help="print the result as JSON"),
    device: str = typer.Option("auto"),
):
    """The evaluation table on the test transitions, every run beside the baselines.

    Beside no change, the push prior, the splice oracle and the resampling floor: CD, G (the
    share of the gap to the floor closed), share improved, bootstrap CIs, EMD, local CD."""
    from .evaluate import evaluate as run_evaluate
    from .evaluate import format_table
    result = run_evaluate(runs, dataset, Which(checkpoint).value, device, ground_truth, floor_states, emd,
                          save_predictions, out, progress=not json_out, split=split)
    if json_out:
        typer.echo(json.dumps({k: v for k, v in result.items() if k != "per_transition"}))
    else:
        typer.echo(format_table(result))
        typer.echo(f"written: {result['written']}" + (f", {result['predictions']}" if "predictions" in result else ""))


@app.command()
def rollout(
    runs: List[Path] = typer.Argument(..., help="dynamics run folders"),
    dataset: Optional[str] = typer.Option(None, "--dataset", "-d", help="default: the first run's dataset"),
    checkpoint: Which = typer.Option("best"),
    horizon: int = typer.Option(5, help="longest window, in grasps"),
    split: str = typer.Option("test"),
    out: Optional[Path] = typer.Option(None, "--out", "-o", help="result JSON (default: RUN/rollout.json; rollout-last.json with --checkpoint last)"),
    json_out: bool = typer.Option(False, "--json", help="print the result as JSON"),
    device: str = typer.Option("auto"),
):
    """Rollouts over 1..horizon grasps, feeding predictions back.

    Against no change CD(P_0, P_k) and the push prior applied k times; a plot per horizon in RUN/plots."""
    from .evaluate import format_rollout
    from .evaluate import rollout as run_rollout
    result = run_rollout(runs, dataset, Which(checkpoint).value, device, horizon, split, progress=not json_out, out=out)
    if json_out:
        typer.echo(json.dumps(result))
    else:
        typer.echo(format_rollout(result))
        typer.echo(f"written: {result['written']}")


@app.command()
def info(dataset: str = DATASET):
    """Check a published dataset and print its summary (JSON)."""
    from .data import load_dataset
    typer.echo(json.dumps(load_dataset(dataset).summary(), indent=2))


def main(argv: list[str] | None = None) -> None:
    import os

    if "COLUMNS" not in os.environ and not sys.stdout.isatty():  # a pipe or CI: help at a readable width
        os.environ["COLUMNS"] = "100"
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
