"""Training loops: autoencoder pre-training and the dynamics strategies A, B, C.

Determinism: the initial weights come from torch.manual_seed(seed); the batch and the
augmentation of step t come from a generator seeded with (seed, t). A resumed run
therefore repeats exactly what an uninterrupted run would have done (on CPU).

Losses:
  cd      Chamfer distance, sum of both directions' mean squared distances (ops.py),
          between the decoded prediction and the (augmented) target cloud.
  latent  the thesis' "MLE" loss: with a Gaussian of fixed variance the likelihood of
          the target latent is maximised by the mean squared error between the predicted
          latent z_Gl and the frozen encoder's latent of P_t+1. Only with strategy B: if
          the encoder trains too, both latents can collapse to a constant.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm.auto import tqdm

from . import ops
from .checkpoint import load_checkpoint, save_checkpoint, write_json, read_json
from .data import (Normaliser, TrainingData, fit_normaliser, load_dataset, random_transforms,
                   transform_action, transform_points)
from .errors import RunError
from .models import (AutoEncoder, AutoEncoderConfig, DynamicsModel, DynamicsModelConfig,
                     count_parameters)

STRATEGIES = {
    "A": "encoder, decoder and dynamics MLPs trained from scratch",
    "B": "pre-trained autoencoder frozen; only Action-MLP and Global-MLP train",
    "C": "pre-trained autoencoder fine-tuned together with the dynamics MLPs",
}
LOSSES = ("cd", "latent")


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 32          # the thesis used 1024 (PointNet) and 128 (PointNet++, PT) on a GPU
    lr: float = 1e-4              # Adam, no schedule (A.2)
    eval_every: int = 100         # test loss, history and checkpoints at this cadence
    seed: int = 0
    augment: bool = True
    rotation_steps: int = 60      # 6 degree steps
    mirror: bool = True
    max_eval: int = 256           # test samples per evaluation
    eval_batch: int = 64
    device: str = "auto"
    chamfer: str = "auto"         # kdtree (CPU), brute, auto
    ae_states: str = "inputs"     # AE pre-training on states before a grasp (thesis) or "all"


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RunError(f"device {name!r} requested but CUDA is not available; use --device cpu")
    return torch.device(name)


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


def sample_rows(pool: torch.Tensor, n: int, g: torch.Generator) -> torch.Tensor:
    if len(pool) == 0:
        raise RunError("no training samples in the 'train' split")
    pick = torch.randperm(len(pool), generator=g)[:n] if n <= len(pool) else torch.randint(len(pool), (n,), generator=g)
    return pool[pick.to(pool.device)]


def augmentation(n: int, g: torch.Generator, cfg: TrainConfig, device):
    if not cfg.augment:
        return None
    T, m = random_transforms(n, g, cfg.rotation_steps, cfg.mirror)
    return T.to(device), m.to(device)


# ------------------------------------------------------------------------------ objectives


class AutoEncoderObjective:
    """Reconstruct an (augmented) training state."""

    def __init__(self, model: AutoEncoder, data: TrainingData, cfg: TrainConfig):
        self.model, self.data, self.cfg = model, data, cfg

    def train_loss(self, g: torch.Generator) -> torch.Tensor:
        rows = sample_rows(self.data.states["train"], self.cfg.batch_size, g)
        pts = self.data.points[rows]
        aug = augmentation(len(rows), g, self.cfg, pts.device)
        if aug is not None:
            pts = transform_points(pts, aug[0])
        pred = self.model(pts, self.data.neighbourhoods_of(rows))
        return ops.chamfer_distance(pred, pts, self.cfg.chamfer).mean()

    @torch.no_grad()
    def test_loss(self) -> float:
        split = self.data.eval_split("states")
        rows = self.data.states[split][: self.cfg.max_eval]
        total = 0.0
        for a in range(0, len(rows), self.cfg.eval_batch):
            r = rows[a:a + self.cfg.eval_batch]
            pred = self.model(self.data.points[r], self.data.neighbourhoods_of(r))
            total += ops.chamfer_distance(pred, self.data.points[r], self.cfg.chamfer).sum().item()
        return total / max(len(rows), 1)


class DynamicsObjective:
    """Predict the (augmented) next state from the (augmented) state and action."""

    def __init__(self, model: DynamicsModel, data: TrainingData, cfg: TrainConfig, strategy: str, loss: str):
        self.model, self.data, self.cfg, self.strategy, self.loss = model, data, cfg, strategy, loss

    def _latents(self, rows, T=None, mirrored=None):
        d = self.data
        p0, p1, a = d.points[rows], d.points[rows + 1], d.actions[rows]
        if T is not None:
            p0, p1, a = transform_points(p0, T), transform_points(p1, T), transform_action(a, T, mirrored)
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.strategy != "B"):
            z0 = self.model.encoder(p0, d.neighbourhoods_of(rows))
        return self.model.latent_step(z0, a), p1

    def _loss(self, z1, p1, rows) -> torch.Tensor:
        if self.loss == "cd":
            return ops.chamfer_distance(self.model.decoder(z1), p1, self.cfg.chamfer)
        with torch.no_grad():
            target = self.model.encoder(p1, self.data.neighbourhoods_of(rows + 1))
        return (z1 - target).pow(2).mean(-1)

    def train_loss(self, g: torch.Generator) -> torch.Tensor:
        rows = sample_rows(self.data.transitions["train"], self.cfg.batch_size, g)
        aug = augmentation(len(rows), g, self.cfg, self.data.points.device)
        z1, p1 = self._latents(rows, *(aug or ()))
        return self._loss(z1, p1, rows).mean()

    @torch.no_grad()
    def test_loss(self) -> float:
        split = self.data.eval_split("transitions")
        rows = self.data.transitions[split][: self.cfg.max_eval]
        total = 0.0
        for a in range(0, len(rows), self.cfg.eval_batch):
            r = rows[a:a + self.cfg.eval_batch]
            z1, p1 = self._latents(r)
            total += self._loss(z1, p1, r).sum().item()
        return total / max(len(rows), 1)


# ------------------------------------------------------------------------------ the loop


def run_loop(run_dir: Path, model: torch.nn.Module, objective, cfg: TrainConfig, meta: dict,
             resume: bool, progress: bool = True) -> dict:
    """Adam on the parameters that require grad, with periodic test loss and checkpoints.

    meta (kind, model_config, normaliser, cloud, ...) is stored in every checkpoint."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    history = {"train": [], "test": []}
    start, best = 0, float("inf")
    last = run_dir / "checkpoints" / "last.pt"
    if resume:
        ckpt = load_checkpoint(last, "last")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start, history, best = int(ckpt["step"]), ckpt["history"], float(ckpt["best_test"])
        if start >= cfg.steps:
            return history
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, disable=not progress,
               desc=meta["kind"], dynamic_ncols=True, leave=False)
    t0 = time.perf_counter()
    for step in bar:
        model.train()
        loss = objective.train_loss(step_generator(cfg.seed, step))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        history["train"].append([step + 1, loss.item()])
        bar.set_postfix(loss=f"{loss.item():.4g}")
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            model.eval()
            test = objective.test_loss()
            history["test"].append([step + 1, test, time.perf_counter() - t0])
            state = {**meta, "model": model.state_dict(), "optimizer": opt.state_dict(), "step": step + 1,
                     "history": history, "best_test": min(best, test), "test_loss": test}
            if test < best:
                best = test
                save_checkpoint(run_dir / "checkpoints" / "best.pt", state)
            save_checkpoint(last, state)
            write_json(run_dir / "history.json", history)
            if progress:
                bar.write(f"step {step + 1}: train {loss.item():.5g}  test {test:.5g}")
    return history


def _prepare_run(out: Path, resume: bool, config: dict) -> None:
    cfg_file = out / "config.json"
    if resume:
        if not (out / "checkpoints" / "last.pt").is_file() or not cfg_file.is_file():
            raise RunError(f"--resume: {out} has no checkpoints/last.pt and config.json to resume from")
        old, new = read_json(cfg_file), json.loads(json.dumps(config))   # tuples -> lists, as stored
        changed = sorted(k for k in new if k not in ("train", "dataset") and old.get(k) != new[k])
        changed += sorted(f"train.{k}" for k in new["train"]
                          if k not in ("steps", "eval_every", "device") and old["train"].get(k) != new["train"][k])
        if changed:
            raise RunError(f"--resume: settings differ from the run in {out}: {', '.join(changed)}; "
                           "only --steps, --eval-every and --device may change")
    elif (out / "checkpoints").exists():
        raise RunError(f"run folder {out} already has checkpoints; pass --resume to continue it "
                       "or choose another --out")
    write_json(cfg_file, config)


def fit_autoencoder(dataset: str | Path, out: str | Path, model_cfg: AutoEncoderConfig | None = None,
                    cfg: TrainConfig | None = None, cloud: str = "volumetric", resume: bool = False,
                    progress: bool = True) -> Path:
    """Pre-train an autoencoder (thesis 4.2, 5.4). Returns the run folder."""
    cfg = cfg or TrainConfig()
    out = Path(out)
    ds = load_dataset(dataset)
    model_cfg = model_cfg or AutoEncoderConfig()
    if model_cfg.decoder_config.n_points != ds.n_points:
        raise RunError(f"decoder makes {model_cfg.decoder_config.n_points} points but {ds.path} has "
                       f"{ds.n_points} per cloud")
    device = resolve_device(cfg.device)
    normaliser = fit_normaliser(ds, cloud)
    config = {"kind": "autoencoder", "dataset": str(ds.path), "cloud": cloud,
              "model": model_cfg.to_dict(), "train": asdict(cfg), "normaliser": normaliser.to_dict()}
    _prepare_run(out, resume, config)
    torch.manual_seed(cfg.seed)
    model = AutoEncoder(model_cfg).to(device)
    data = TrainingData.build(ds, cloud, normaliser, device, cfg.ae_states)
    data.cache_neighbourhoods(model.encoder)
    meta = {"kind": "autoencoder", "model_config": model_cfg.to_dict(), "normaliser": normaliser.to_dict(),
            "cloud": cloud, "train_config": asdict(cfg), "dataset": ds.summary(),
            "parameters": count_parameters(model)}
    run_loop(out, model, AutoEncoderObjective(model, data, cfg), cfg, meta, resume, progress)
    return out


def fit_dynamics(dataset: str | Path, out: str | Path, strategy: str = "B", loss: str = "cd",
                 autoencoder: str | Path | None = None, model_cfg: DynamicsModelConfig | None = None,
                 cfg: TrainConfig | None = None, cloud: str | None = None, resume: bool = False,
                 progress: bool = True) -> Path:
    """Train the dynamics model with strategy A (scratch), B (frozen pre-trained AE) or
    C (fine-tuned pre-trained AE). B and C take `autoencoder`, a fit-ae run or checkpoint,
    whose architecture, normaliser and cloud kind are reused."""
    cfg = cfg or TrainConfig()
    out = Path(out)
    if strategy not in STRATEGIES:
        raise RunError(f"unknown strategy {strategy!r}; choose A, B or C")
    if loss not in LOSSES:
        raise RunError(f"unknown loss {loss!r}; choose cd or latent")
    if loss == "latent" and strategy != "B":
        raise RunError(f"--loss latent needs --strategy B (a frozen pre-trained encoder): with strategy "
                       f"{strategy} the encoder trains too and both latents can collapse to a constant")
    ds = load_dataset(dataset)
    device = resolve_device(cfg.device)
    model_cfg = model_cfg or DynamicsModelConfig()
    ae_state, ae_ref = None, None
    if strategy == "A":
        if autoencoder is not None:
            raise RunError("strategy A trains from scratch; drop --ae (or use strategy B or C)")
        cloud = cloud or "volumetric"
        normaliser = fit_normaliser(ds, cloud)
    else:
        if autoencoder is None:
            raise RunError(f"strategy {strategy} needs a pre-trained autoencoder: pass --ae RUN_FOLDER "
                           "(from doughtrain fit-ae)")
        ae = load_checkpoint(autoencoder)
        if ae["kind"] != "autoencoder":
            raise RunError(f"--ae {autoencoder}: {ae['path']} is a {ae['kind']} checkpoint, not an autoencoder")
        if cloud is not None and cloud != ae["cloud"]:
            raise RunError(f"--cloud {cloud} differs from the autoencoder's cloud {ae['cloud']!r}")
        cloud = ae["cloud"]
        normaliser = Normaliser.from_dict(ae["normaliser"])
        model_cfg = DynamicsModelConfig(AutoEncoderConfig(**ae["model_config"]), model_cfg.dynamics)
        ae_state, ae_ref = ae["model"], ae["path"]
    if model_cfg.autoencoder.decoder_config.n_points != ds.n_points:
        raise RunError(f"decoder makes {model_cfg.autoencoder.decoder_config.n_points} points but "
                       f"{ds.path} has {ds.n_points} per cloud")
    config = {"kind": "dynamics", "dataset": str(ds.path), "cloud": cloud, "strategy": strategy, "loss": loss,
              "autoencoder": ae_ref, "model": model_cfg.to_dict(), "train": asdict(cfg),
              "normaliser": normaliser.to_dict()}
    _prepare_run(out, resume, config)
    torch.manual_seed(cfg.seed)
    model = DynamicsModel(model_cfg)
    if ae_state is not None:
        model.autoencoder.load_state_dict(ae_state)
    if strategy == "B":
        model.autoencoder.requires_grad_(False)
    model.to(device)
    data = TrainingData.build(ds, cloud, normaliser, device)
    data.cache_neighbourhoods(model.encoder)
    meta = {"kind": "dynamics", "model_config": model_cfg.to_dict(), "normaliser": normaliser.to_dict(),
            "cloud": cloud, "strategy": strategy, "loss": loss, "train_config": asdict(cfg),
            "dataset": ds.summary(), "autoencoder": ae_ref,
            "parameters": count_parameters(model),
            "trainable_parameters": sum(p.numel() for p in model.parameters() if p.requires_grad)}
    run_loop(out, model, DynamicsObjective(model, data, cfg, strategy, loss), cfg, meta, resume, progress)
    return out
