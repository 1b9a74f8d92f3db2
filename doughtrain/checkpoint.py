"""Run folders and checkpoints (versioned), and loading a trained model for prediction.

A run folder:
    config.json            what was trained, on which dataset, with which settings
    checkpoints/last.pt    the latest state (model, optimiser, step, history)
    checkpoints/best.pt    the state with the lowest validation loss so far (never the test split)
    history.json           training/validation loss curves
    metrics.json           evaluate's results;  rollout.json  rollout's results
                           (metrics-last.json, metrics-val.json: another checkpoint or split)
    plots/*.png
A checkpoint holds the model config and the normaliser, so predictions come back in
metres without the dataset.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .data import Normaliser
from .errors import RunError
from .models import (AutoEncoder, AutoEncoderConfig, DisplacementConfig, DisplacementModel, DynamicsModel,
                     DynamicsModelConfig)

FORMAT = "doughtrain-checkpoint"
VERSION = 1
# the model kinds a checkpoint may hold, and how each is rebuilt from its stored config
KINDS = {
    "autoencoder": lambda cfg: AutoEncoder(AutoEncoderConfig(**cfg)),
    "dynamics": lambda cfg: DynamicsModel(DynamicsModelConfig.from_dict(cfg)),
    "displacement": lambda cfg: DisplacementModel(DisplacementConfig(**cfg)),
}


def save_checkpoint(path: Path, state: dict) -> None:
    """Write atomically (temp file, then rename): a killed run never leaves half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"format": FORMAT, "version": VERSION, **state}, tmp)
    os.replace(tmp, path)


def checkpoint_path(run_or_file: str | Path, which: str = "best") -> Path:
    p = Path(run_or_file)
    if p.is_file():
        return p
    if not p.is_dir():
        raise RunError(f"{p} is neither a run folder nor a checkpoint file")
    for name in ([which] if which != "best" else ["best", "last"]):
        f = p / "checkpoints" / f"{name}.pt"
        if f.is_file():
            return f
    raise RunError(f"run folder {p} has no checkpoints/{which}.pt; train it first (doughtrain fit-ae / fit-dynamics)")


def load_checkpoint(path: str | Path, which: str = "best") -> dict:
    f = checkpoint_path(path, which)
    try:
        ckpt = torch.load(f, map_location="cpu", weights_only=True)
    except Exception as e:
        raise RunError(f"cannot read checkpoint {f}: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise RunError(f"{f} is not a doughtrain checkpoint")
    if ckpt.get("version") != VERSION:
        raise RunError(f"{f} has checkpoint version {ckpt.get('version')}, this doughtrain reads "
                       f"version {VERSION}; retrain or use the matching doughtrain")
    ckpt["path"] = str(f)
    return ckpt


def build_model(kind: str, model_config: dict):
    if kind not in KINDS:
        raise RunError(f"unknown model kind {kind!r}; a checkpoint holds one of {', '.join(KINDS)}")
    return KINDS[kind](model_config)


@dataclass
class TrainedModel:
    """A trained model with its normaliser; predict_* take and return metres."""

    kind: str
    model: torch.nn.Module
    normaliser: Normaliser
    cloud: str
    config: dict
    step: int

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    def _points(self, points_m) -> torch.Tensor:
        p = torch.as_tensor(np.asarray(points_m, np.float32), device=self.device)
        return self.normaliser.points(p[None] if p.ndim == 2 else p)

    @torch.no_grad()
    def reconstruct(self, points_m) -> np.ndarray:
        """(N,3) or (B,N,3) metres -> reconstruction in metres."""
        model = self.model if self.kind == "autoencoder" else self.model.autoencoder
        p = self._points(points_m)
        out = self.normaliser.points_to_metres(model(p)).cpu().numpy()
        return out[0] if np.ndim(points_m) == 2 else out

    @property
    def is_dynamics(self) -> bool:
        return self.kind in ("dynamics", "displacement")

    @torch.no_grad()
    def advance(self, points: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """One grasp in the model's normalised units: (B,N,3), (B,11) -> P̂_t+1 (B,N,3)."""
        if self.kind == "displacement":
            return self.model(points, action)
        if self.kind == "dynamics":
            return self.model(points, action)[1]
        raise RunError("this is an autoencoder checkpoint; a prediction needs a dynamics run")

    @torch.no_grad()
    def predict(self, points_m, action_m) -> np.ndarray:
        """Next state from state (N,3) and action (11,) in metres (or batched)."""
        if not self.is_dynamics:
            raise RunError("predict needs a dynamics checkpoint; this one is an autoencoder")
        p = self._points(points_m)
        a = torch.as_tensor(np.asarray(action_m, np.float32), device=self.device)
        a = self.normaliser.action(a[None] if a.ndim == 1 else a)
        nxt = self.advance(p, a)
        if self.kind == "displacement":   # P_t + Δ in metres: points the model leaves are returned unchanged
            x = np.asarray(points_m, np.float64)
            out = (x[None] if x.ndim == 2 else x) + (nxt - p).double().cpu().numpy() * self.normaliser.scale
        else:
            out = self.normaliser.points_to_metres(nxt).cpu().numpy()
        return out[0] if np.ndim(points_m) == 2 else out


def load_model(run_or_file: str | Path, which: str = "best", device: str | torch.device = "cpu") -> TrainedModel:
    ckpt = load_checkpoint(run_or_file, which)
    model = build_model(ckpt["kind"], ckpt["model_config"])
    model.load_state_dict(ckpt["model"])
    model.to(device).eval()
    return TrainedModel(ckpt["kind"], model, Normaliser.from_dict(ckpt["normaliser"]), ckpt["cloud"],
                        ckpt, int(ckpt["step"]))


def write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_jsonable) + "\n")
    os.replace(tmp, path)


def read_json(path: Path):
    return json.loads(Path(path).read_text())


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")
