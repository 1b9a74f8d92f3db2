"""Training loops: autoencoder pre-training, the thesis dynamics strategies A, B, C, and the
displacement model.

Determinism: the initial weights come from torch.manual_seed(seed); the batch, the noise
and the augmentation of step t come from a generator seeded with (seed, t). A resumed run
therefore repeats exactly what an uninterrupted run would have done (on CPU).

Model selection: a validation split of the training episodes (TrainConfig.val_fraction,
drawn by episode name, data.validation_episodes) is scored every eval_every steps;
checkpoints/best.pt is the step with the lowest validation loss. The test split is never
looked at during training; `doughtrain evaluate` reads it.

Losses:
  cd      Chamfer distance, sum of both directions' mean squared distances (ops.py),
          between the prediction and the (augmented) target cloud.
  latent  the thesis' "MLE" loss: with a Gaussian of fixed variance the likelihood of
          the target latent is maximised by the mean squared error between the predicted
          latent z_Gl and the frozen encoder's latent of P_t+1. Only with strategy B: if
          the encoder trains too, both latents can collapse to a constant.
  displacement model: Chamfer + emd_weight x EMD (exact matching on random subsets of
          emd_points points) + repulsion_weight x crowding (points nearer to each other
          than the published FPS clouds ever are: the Chamfer tolerates such piles, and
          they read as lost volume), unrolled over `horizon` consecutive grasps, feeding the
          prediction back, with Gaussian input noise on the first state.
"""

from __future__ import annotations

import json
import math
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import torch
from tqdm.auto import tqdm

from . import ops
from .checkpoint import load_checkpoint, save_checkpoint, write_json, read_json
from .data import (Normaliser, TrainingData, fit_normaliser, load_dataset, random_transforms,
                   transform_action, transform_points)
from .errors import RunError
from .models import (DYNAMICS_MODELS, STRATEGIES, AutoEncoder, AutoEncoderConfig, DisplacementConfig,
                     DisplacementModel, DynamicsModel, DynamicsModelConfig, count_parameters)

LOSSES = ("cd", "latent")


def _opt(default, help: str):
    return field(default=default, metadata={"help": help})


@dataclass
class TrainConfig:
    """Every training setting. The CLI makes one option per field (cli.train_options);
    MODEL_DEFAULTS holds the settings that differ per model."""

    steps: int = _opt(2000, "Adam steps in total (a resumed run continues to this)")
    batch_size: int = _opt(32, "samples per step (the thesis used 1024 / 128 on a GPU)")
    lr: float = _opt(1e-4, "Adam learning rate (thesis A.2: 1e-4, no schedule)")
    lr_schedule: str = _opt("constant", "constant, or cosine (to 5 % of lr at the last step)")
    eval_every: int = _opt(100, "validation loss, history and checkpoints at this cadence, in steps")
    seed: int = _opt(0, "seed of the initial weights, batches, noise and augmentation")
    augment: bool = _opt(True, "random 6-degree z-rotations and YZ mirroring of cloud and action")
    rotation_steps: int = _opt(60, "augmentation rotations per turn (60: 6-degree steps)")
    mirror: bool = _opt(True, "augmentation mirrors in the YZ plane")
    val_fraction: float = _opt(0.2, "share of the training episodes held out to select checkpoints")
    val_seed: int = _opt(0, "seed of the validation episodes' draw (by episode name)")
    max_eval: int = _opt(256, "validation samples per evaluation")
    eval_batch: int = _opt(32, "batch size of the validation passes")
    device: str = _opt("auto", "auto, cpu, cuda")
    chamfer: str = _opt("auto", "nearest neighbours: kdtree (CPU), brute, auto")
    ae_states: str = _opt("inputs", "states the autoencoder learns: inputs (before a grasp, the thesis) or all")
    horizon: int = _opt(1, "displacement: grasps unrolled per training sample, predictions fed back")
    input_noise_m: float = _opt(0.0, "displacement: Gaussian noise (std, metres) on the first input state")
    emd_weight: float = _opt(0.0, "displacement: weight of the EMD term beside the Chamfer")
    emd_points: int = _opt(512, "displacement: points per cloud in the EMD term's matching")
    repulsion_weight: float = _opt(0.0, "displacement: weight of the spacing term, mean (1 - d/h)^2 over predicted points "
                                        "nearer than h (0.9 x the clouds' median spacing) to another")
    clip_grad: float = _opt(0.0, "clip the gradient's norm to this (0: off); steps with a non-finite loss or "
                                 "gradient are skipped either way (counted in history.json)")
    threads: int = _opt(0, "torch CPU threads while training (0: torch's default, one per core); small "
                           "models run faster on one thread, most of all on a busy machine")


# Per-model defaults, applied before the user's settings ("latent" is the thesis setting).
MODEL_DEFAULTS: dict[str, dict] = {
    "latent": {},
    # the CPU quick setting: 2000 steps of 8 single grasps, 2-5 min on 2 cores (torch on one
    # thread, the KD-trees and matchings on a second). Single grasps: unrolling two
    # (horizon 2) gave the same single-step CD and 5-grasp rollouts on the validation
    # episodes at 1.8x the cost of a step, so the time goes into more steps instead.
    "displacement": {"steps": 2000, "batch_size": 8, "lr": 2e-3, "lr_schedule": "cosine", "eval_every": 100,
                     "horizon": 1, "input_noise_m": 0.0005, "emd_weight": 0.1, "emd_points": 256,
                     "repulsion_weight": 0.01, "clip_grad": 1.0, "threads": 1},
}


def train_config(model: str = "latent", **overrides) -> TrainConfig:
    """TrainConfig with `model`'s defaults, then every override that is not None."""
    if model not in MODEL_DEFAULTS:
        raise RunError(f"unknown model {model!r}; choose one of {', '.join(MODEL_DEFAULTS)}")
    names = {f.name for f in fields(TrainConfig)}
    bad = sorted(set(overrides) - names)
    if bad:
        raise RunError(f"unknown training settings {bad}")
    cfg = replace(TrainConfig(), **MODEL_DEFAULTS[model])
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


@contextmanager
def torch_threads(n: int):
    """Run a block with n torch intra-op threads (0: leave torch's setting)."""
    before = torch.get_num_threads()
    if n > 0:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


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


def _val_rows(data: TrainingData, kind: str, cfg: TrainConfig) -> tuple[str, torch.Tensor]:
    split = data.eval_split(kind, prefer="val")
    return split, (data.transitions if kind == "transitions" else data.states)[split][: cfg.max_eval]


# ------------------------------------------------------------------------------ objectives


class AutoEncoderObjective:
    """Reconstruct an (augmented) training state."""

    def __init__(self, model: AutoEncoder, data: TrainingData, cfg: TrainConfig):
        self.model, self.data, self.cfg = model, data, cfg
        self.val_split, self.val_rows = _val_rows(data, "states", cfg)

    def train_loss(self, g: torch.Generator) -> torch.Tensor:
        rows = sample_rows(self.data.states["train"], self.cfg.batch_size, g)
        pts = self.data.points[rows]
        aug = augmentation(len(rows), g, self.cfg, pts.device)
        if aug is not None:
            pts = transform_points(pts, aug[0])
        pred = self.model(pts, self.data.neighbourhoods_of(rows))
        return ops.chamfer_distance(pred, pts, self.cfg.chamfer).mean()

    @torch.no_grad()
    def val_loss(self) -> float:
        total = 0.0
        for r in self.val_rows.split(self.cfg.eval_batch):
            pred = self.model(self.data.points[r], self.data.neighbourhoods_of(r))
            total += ops.chamfer_distance(pred, self.data.points[r], self.cfg.chamfer).sum().item()
        return total / max(len(self.val_rows), 1)


class DynamicsObjective:
    """Thesis model: predict the (augmented) next state from the (augmented) state and action."""

    def __init__(self, model: DynamicsModel, data: TrainingData, cfg: TrainConfig, strategy: str, loss: str):
        self.model, self.data, self.cfg, self.strategy, self.loss = model, data, cfg, strategy, loss
        self.val_split, self.val_rows = _val_rows(data, "transitions", cfg)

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
    def val_loss(self) -> float:
        total = 0.0
        for r in self.val_rows.split(self.cfg.eval_batch):
            z1, p1 = self._latents(r)
            total += self._loss(z1, p1, r).sum().item()
        return total / max(len(self.val_rows), 1)


def chain_lengths(data: TrainingData, split: str) -> torch.Tensor:
    """(S,) for each row the number of consecutive transitions of `split` starting there."""
    S = len(data.points)
    is_t = torch.zeros(S + 1, dtype=torch.long)
    is_t[data.transitions[split].cpu()] = 1
    out = torch.zeros(S + 1, dtype=torch.long)
    for i in range(S - 1, -1, -1):
        out[i] = (out[i + 1] + 1) * is_t[i]
    return out[:S].to(data.points.device)


class DisplacementObjective:
    """P̂ = P + Δ(P, a), unrolled over up to `horizon` consecutive training grasps.

    Loss per predicted state: CD(P̂_k, P_k) + emd_weight * EMD(P̂_k, P_k)
    + repulsion_weight * crowding(P̂_k, 0.9 x the clouds' median spacing); the mean over
    every (sample, step) pair. The first state gets N(0, input_noise) noise; the same
    augmentation moves every state and action of a sample."""

    def __init__(self, model: DisplacementModel, data: TrainingData, cfg: TrainConfig):
        self.model, self.data, self.cfg = model, data, cfg
        self.chains = chain_lengths(data, "train")
        self.noise = cfg.input_noise_m / data.normaliser.scale
        self.val_split, self.val_rows = _val_rows(data, "transitions", cfg)
        # the published clouds are FPS samples: no two points nearer than ~0.9 x their median spacing
        self.min_spacing = 0.9 * ops.median_spacing(data.points[data.transitions["train"][:32]])

    def step_loss(self, pred, target, g) -> torch.Tensor:
        loss = ops.chamfer_distance(pred, target, self.cfg.chamfer)
        if self.cfg.emd_weight > 0:
            loss = loss + self.cfg.emd_weight * ops.earth_movers_distance(pred, target, self.cfg.emd_points, g)
        if self.cfg.repulsion_weight > 0:
            loss = loss + self.cfg.repulsion_weight * ops.crowding(pred, self.min_spacing)
        return loss

    def train_loss(self, g: torch.Generator) -> torch.Tensor:
        d, cfg = self.data, self.cfg
        rows = sample_rows(d.transitions["train"], cfg.batch_size, g)
        steps = self.chains[rows].clamp(max=max(cfg.horizon, 1))
        aug = augmentation(len(rows), g, cfg, d.points.device)
        p = d.points[rows]
        if self.noise > 0:
            p = p + self.noise * torch.randn(p.shape, generator=g).to(p)
        if aug is not None:
            p = transform_points(p, aug[0])
        losses = []
        alive = torch.arange(len(rows), device=rows.device)
        for k in range(int(steps.max())):
            keep = steps[alive] > k
            alive, p = alive[keep], p[keep]
            r = rows[alive] + k
            a, target = d.actions[r], d.points[r + 1]
            if aug is not None:
                T, m = aug[0][alive], aug[1][alive]
                a, target = transform_action(a, T, m), transform_points(target, T)
            p = self.model(p, a)
            losses.append(self.step_loss(p, target, g))
        return torch.cat(losses).mean()

    @torch.no_grad()
    def val_loss(self) -> float:
        total = 0.0
        for r in self.val_rows.split(self.cfg.eval_batch):
            pred = self.model(self.data.points[r], self.data.actions[r])
            total += ops.chamfer_distance(pred, self.data.points[r + 1], self.cfg.chamfer).sum().item()
        return total / max(len(self.val_rows), 1)


# ------------------------------------------------------------------------------ the loop


def _lr_at(cfg: TrainConfig, step: int) -> float:
    if cfg.lr_schedule == "constant":
        return cfg.lr
    if cfg.lr_schedule == "cosine":
        frac = step / max(cfg.steps, 1)
        return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))
    raise RunError(f"unknown lr_schedule {cfg.lr_schedule!r}; choose constant or cosine")


def run_loop(run_dir: Path, model: torch.nn.Module, objective, cfg: TrainConfig, meta: dict,
             resume: bool, progress: bool = True) -> dict:
    """Adam on the parameters that require grad, with periodic validation loss and checkpoints.

    checkpoints/best.pt is the lowest validation loss (selected_on "val"); a dataset too
    small for validation episodes selects on the training split's loss, and says so.
    meta (kind, model_config, normaliser, cloud, ...) is stored in every checkpoint."""
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    history = {"train": [], "val": [], "val_split": objective.val_split}
    start, best = 0, float("inf")
    last = run_dir / "checkpoints" / "last.pt"
    if resume:
        ckpt = load_checkpoint(last, "last")
        model.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start, history, best = int(ckpt["step"]), ckpt["history"], float(ckpt["best_val"])
        if start >= cfg.steps:
            return history
    meta = {**meta, "selected_on": objective.val_split}
    with torch_threads(cfg.threads):
        return _loop(run_dir, model, objective, cfg, meta, opt, history, start, best, last, progress)


def _loop(run_dir, model, objective, cfg, meta, opt, history, start, best, last, progress):
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, disable=not progress,
               desc=meta["kind"], dynamic_ncols=True, leave=False)
    t0 = time.perf_counter() - (history["val"][-1][2] if history["val"] else 0.0)
    for step in bar:
        model.train()
        for group in opt.param_groups:
            group["lr"] = _lr_at(cfg, step)
        loss = objective.train_loss(step_generator(cfg.seed, step))
        opt.zero_grad(set_to_none=True)
        if torch.isfinite(loss):
            loss.backward()
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        if grads and all(torch.isfinite(g).all() for g in grads):
            if cfg.clip_grad > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_grad)
            opt.step()
        else:
            history["skipped"] = history.get("skipped", []) + [step + 1]
        history["train"].append([step + 1, loss.item()])
        bar.set_postfix(loss=f"{loss.item():.4g}")
        if (step + 1) % cfg.eval_every == 0 or step + 1 == cfg.steps:
            model.eval()
            val = objective.val_loss()
            history["val"].append([step + 1, val, time.perf_counter() - t0])
            state = {**meta, "model": model.state_dict(), "optimizer": opt.state_dict(), "step": step + 1,
                     "history": history, "best_val": min(best, val), "val_loss": val}
            if val < best:
                best = val
                save_checkpoint(run_dir / "checkpoints" / "best.pt", state)
            save_checkpoint(last, state)
            write_json(run_dir / "history.json", history)
            if progress:
                bar.write(f"step {step + 1}: train {loss.item():.5g}  {objective.val_split} {val:.5g}")
    return history


def _prepare_run(out: Path, resume: bool, config: dict) -> None:
    cfg_file = out / "config.json"
    if resume:
        if not (out / "checkpoints" / "last.pt").is_file() or not cfg_file.is_file():
            raise RunError(f"--resume: {out} has no checkpoints/last.pt and config.json to resume from")
        old, new = read_json(cfg_file), json.loads(json.dumps(config))   # tuples -> lists, as stored
        changed = sorted(k for k in new if k not in ("train", "dataset") and old.get(k) != new[k])
        # a setting newer than the run is missing from its config.json: the run went without
        # it, which is the field's base default (a new field's default keeps the old behaviour)
        base = {f.name: f.default for f in fields(TrainConfig)}
        changed += sorted(f"train.{k}" for k in new["train"]
                          if k not in ("steps", "eval_every", "device", "threads")
                          and old["train"].get(k, base.get(k)) != new["train"][k])
        if changed:
            raise RunError(f"--resume: settings differ from the run in {out}: {', '.join(changed)}; "
                           "only --steps, --eval-every, --device and --threads may change")
    elif (out / "checkpoints").exists():
        raise RunError(f"run folder {out} already has checkpoints; pass --resume to continue it "
                       "or choose another --out")
    write_json(cfg_file, config)


def _data(ds, cloud, normaliser, device, cfg: TrainConfig) -> TrainingData:
    return TrainingData.build(ds, cloud, normaliser, device, cfg.ae_states, cfg.val_fraction, cfg.val_seed)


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
    data = _data(ds, cloud, normaliser, device, cfg)
    data.cache_neighbourhoods(model.encoder)
    meta = {"kind": "autoencoder", "model_config": model_cfg.to_dict(), "normaliser": normaliser.to_dict(),
            "cloud": cloud, "train_config": asdict(cfg), "dataset": ds.summary(),
            "parameters": count_parameters(model)}
    run_loop(out, model, AutoEncoderObjective(model, data, cfg), cfg, meta, resume, progress)
    return out


def fit_dynamics(dataset: str | Path, out: str | Path, strategy: str = "B", loss: str = "cd",
                 autoencoder: str | Path | None = None, model_cfg=None,
                 cfg: TrainConfig | None = None, cloud: str | None = None, resume: bool = False,
                 progress: bool = True, model: str = "latent") -> Path:
    """Train a dynamics model. model="latent" (the thesis): strategy A (scratch), B (frozen
    pre-trained AE) or C (fine-tuned pre-trained AE); B and C take `autoencoder`, a fit-ae
    run or checkpoint, whose architecture, normaliser and cloud kind are reused.
    model="displacement": P_t + Δ(P_t, gripper), model_cfg a DisplacementConfig."""
    if model not in DYNAMICS_MODELS:
        raise RunError(f"unknown dynamics model {model!r}; choose one of {', '.join(DYNAMICS_MODELS)}")
    if model == "displacement":
        if autoencoder is not None or loss != "cd":
            raise RunError("--model displacement takes no --ae and no --loss latent (it keeps the points of P_t)")
        return fit_displacement(dataset, out, model_cfg, cfg or train_config("displacement"), cloud, resume, progress)
    cfg = cfg or TrainConfig()
    out = Path(out)
    if strategy not in STRATEGIES:
        raise RunError(f"unknown strategy {strategy!r}; choose one of {', '.join(STRATEGIES)}")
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
    net = DynamicsModel(model_cfg)
    if ae_state is not None:
        net.autoencoder.load_state_dict(ae_state)
    if strategy == "B":
        net.autoencoder.requires_grad_(False)
    net.to(device)
    data = _data(ds, cloud, normaliser, device, cfg)
    data.cache_neighbourhoods(net.encoder)
    meta = {"kind": "dynamics", "model_config": model_cfg.to_dict(), "normaliser": normaliser.to_dict(),
            "cloud": cloud, "strategy": strategy, "loss": loss, "train_config": asdict(cfg),
            "dataset": ds.summary(), "autoencoder": ae_ref,
            "parameters": count_parameters(net),
            "trainable_parameters": sum(p.numel() for p in net.parameters() if p.requires_grad)}
    run_loop(out, net, DynamicsObjective(net, data, cfg, strategy, loss), cfg, meta, resume, progress)
    return out


def fit_displacement(dataset: str | Path, out: str | Path, model_cfg: DisplacementConfig | None = None,
                     cfg: TrainConfig | None = None, cloud: str | None = None, resume: bool = False,
                     progress: bool = True) -> Path:
    """Train the displacement model P̂_t+1 = P_t + Δ(P_t, gripper). Needs the dataset's
    `gripper` attribute (the finger geometry). Returns the run folder."""
    cfg = cfg or train_config("displacement")
    out = Path(out)
    ds = load_dataset(dataset)
    gripper = ds.gripper
    device = resolve_device(cfg.device)
    cloud = cloud or "volumetric"
    normaliser = fit_normaliser(ds, cloud)
    model_cfg = replace(model_cfg or DisplacementConfig(), gripper_m=gripper.to_dict(), scale=normaliser.scale)
    config = {"kind": "displacement", "dataset": str(ds.path), "cloud": cloud, "model": model_cfg.to_dict(),
              "train": asdict(cfg), "normaliser": normaliser.to_dict()}
    _prepare_run(out, resume, config)
    torch.manual_seed(cfg.seed)
    net = DisplacementModel(model_cfg).to(device)
    data = _data(ds, cloud, normaliser, device, cfg)
    if len(data.transitions["train"]) == 0:
        raise RunError(f"{ds.path}: no training transitions (after holding out the validation episodes)")
    meta = {"kind": "displacement", "model_config": model_cfg.to_dict(), "normaliser": normaliser.to_dict(),
            "cloud": cloud, "train_config": asdict(cfg), "dataset": ds.summary(),
            "parameters": count_parameters(net)}
    run_loop(out, net, DisplacementObjective(net, data, cfg), cfg, meta, resume, progress)
    return out


def config_fields() -> list:
    """TrainConfig's fields with their help texts (for the CLI)."""
    return [(f.name, f.type, f.default, f.metadata.get("help", "")) for f in fields(TrainConfig)]


__all__ = ["TrainConfig", "MODEL_DEFAULTS", "train_config", "fit_autoencoder", "fit_dynamics", "fit_displacement",
           "STRATEGIES", "LOSSES", "resolve_device"]
