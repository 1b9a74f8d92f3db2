"""Test metrics, the two reference numbers every result needs, and long-horizon rollouts.

Chamfer convention everywhere: CD = mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2 (sum of
both directions' mean squared distances), reported as
    cd         in normalised units (the training loss; the unit sphere of the normaliser)
    cd_mm2     the same after de-normalisation, in mm^2 (= cd * (scale * 1000)^2)
    cd_rms_mm  sqrt(cd_mm2 / 2): the root mean square nearest-neighbour distance in mm
Reference numbers beside every dynamics result:
    no_change         CD(P_t, P_t+1): predicting that the grasp changed nothing
    resampling_floor  CD of two independent FPS samplings (random start indices) of the
                      same state's dense cloud (dense/points): no model can match an
                      independently sampled target better than this
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from . import ops, plots
from .checkpoint import TrainedModel, load_model, read_json, write_json
from .data import Normaliser, PublishedDataset, TrainingData, load_dataset
from .errors import RunError
from .train import resolve_device

CONVENTION = ("Chamfer = mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2 (sum of both directions' mean "
              "squared distances); cd in normalised units, cd_mm2 after de-normalisation, "
              "cd_rms_mm = sqrt(cd_mm2 / 2)")


def summarise(cd: np.ndarray, normaliser: Normaliser) -> dict:
    cd = np.asarray(cd, np.float64)
    mean = float(cd.mean()) if len(cd) else float("nan")
    mm2 = float(normaliser.chamfer_to_mm2(mean))
    return {"cd": mean, "cd_median": float(np.median(cd)) if len(cd) else float("nan"),
            "cd_mm2": mm2, "cd_rms_mm": float(np.sqrt(mm2 / 2)), "n": int(len(cd))}


@torch.no_grad()
def resampling_floor(ds: PublishedDataset, rows: np.ndarray, normaliser: Normaliser, cloud: str,
                     max_states: int = 32, seed: int = 0) -> dict:
    """Two FPS samplings of the same dense cloud with different random start indices."""
    if cloud != "volumetric":
        return {"available": False, "reason": "the published format has dense clouds of the volumetric "
                "representation only (dense/points); a shell cannot be resampled independently"}
    if ds.dense_offsets is None:
        return {"available": False, "reason": f"{ds.path} has no dense/points"}
    rows = np.asarray(rows)
    if len(rows) > max_states:
        rows = rows[np.linspace(0, len(rows) - 1, max_states).round().astype(int)]
    rng = np.random.default_rng(seed)
    n, cds = ds.n_points, []
    for i in rows:
        dense = torch.from_numpy(normaliser.points(ds.dense(int(i))))
        if len(dense) < 2 * n:
            continue
        starts = torch.from_numpy(rng.choice(len(dense), 2, replace=False))
        both = dense[None].expand(2, -1, -1)
        idx = ops.farthest_point_sample(both, n, starts)
        a, b = ops.gather(both, idx).split(1)
        cds.append(ops.chamfer_distance(a, b).item())
    if not cds:
        return {"available": False, "reason": f"dense clouds have fewer than {2 * n} points"}
    return {"available": True, **summarise(np.array(cds), normaliser),
            "source": "two FPS samplings with random start indices of dense/points"}


def _batched(rows: torch.Tensor, size: int):
    for a in range(0, len(rows), size):
        yield rows[a:a + size]


@torch.no_grad()
def evaluate_autoencoder(tm: TrainedModel, data: TrainingData, split: str, batch: int = 64):
    rows = data.states[split]
    cds, preds = [], []
    for r in _batched(rows, batch):
        pred = tm.model(data.points[r], data.neighbourhoods_of(r))
        cds.append(ops.chamfer_distance(pred, data.points[r]).cpu())
        preds.append(pred.cpu())
    cd = torch.cat(cds).numpy() if cds else np.zeros(0)
    return {"reconstruction": summarise(cd, data.normaliser)}, rows.cpu().numpy(), torch.cat(preds).numpy() if preds else None


@torch.no_grad()
def evaluate_dynamics(tm: TrainedModel, data: TrainingData, split: str, batch: int = 64):
    m = tm.model
    rows = data.transitions[split]
    model_cd, base_cd, latent, preds = [], [], [], []
    for r in _batched(rows, batch):
        p0, p1 = data.points[r], data.points[r + 1]
        z1, pred = m(p0, data.actions[r], data.neighbourhoods_of(r))
        target = m.encoder(p1, data.neighbourhoods_of(r + 1))
        model_cd.append(ops.chamfer_distance(pred, p1).cpu())
        base_cd.append(ops.chamfer_distance(p0, p1).cpu())
        latent.append((z1 - target).pow(2).mean(-1).cpu())
        preds.append(pred.cpu())
    cat = lambda xs: torch.cat(xs).numpy() if xs else np.zeros(0)  # noqa: E731
    model_s, base_s = summarise(cat(model_cd), data.normaliser), summarise(cat(base_cd), data.normaliser)
    beats = bool(model_s["cd"] < base_s["cd"])
    if beats:
        verdict = (f"beats the no-change baseline: test CD {model_s['cd']:.4g} vs CD(P_t, P_t+1) "
                   f"{base_s['cd']:.4g} ({model_s['cd'] / base_s['cd']:.2f}x)")
    else:
        verdict = (f"does NOT beat the no-change baseline: test CD {model_s['cd']:.4g} vs CD(P_t, P_t+1) "
                   f"{base_s['cd']:.4g}; predicting the unchanged input would be better")
    out = {"model": model_s, "no_change": base_s, "beats_no_change": beats, "verdict": verdict,
           "latent_mse": float(cat(latent).mean()) if len(rows) else float("nan")}
    return out, rows.cpu().numpy(), cat(preds)


def _open(source: Path, run_dir: Path, dataset: str | Path | None, which: str, device: str):
    tm = load_model(source, which, resolve_device(device))
    if dataset is None:
        cfg_file = run_dir / "config.json"
        if not cfg_file.is_file():
            raise RunError(f"{run_dir} has no config.json naming its dataset; pass --dataset")
        dataset = read_json(cfg_file)["dataset"]
    ds = load_dataset(dataset)
    mc = tm.config["model_config"]
    n_points = mc.get("autoencoder", mc)["decoder_config"]["n_points"]
    if ds.n_points != n_points:
        raise RunError(f"{ds.path} has {ds.n_points} points per cloud; the model in {run_dir} makes {n_points}")
    data = TrainingData.build(ds, tm.cloud, tm.normaliser, tm.device,
                              tm.config.get("train_config", {}).get("ae_states", "inputs"))
    data.cache_neighbourhoods(tm.model.encoder)
    return tm, ds, data


def _run_folder(path: str | Path) -> Path:
    """A run folder, or the run folder of a checkpoint file (RUN/checkpoints/x.pt)."""
    p = Path(path)
    return p.parent.parent if p.is_file() else p


def evaluate_run(run_dir: str | Path, dataset: str | Path | None = None, which: str = "best",
                 device: str = "auto", floor_states: int = 32, n_plot: int = 4) -> dict:
    """Test metrics of a run (autoencoder or dynamics), written to RUN/metrics.json with plots."""
    source, run_dir = Path(run_dir), _run_folder(run_dir)
    tm, ds, data = _open(source, run_dir, dataset, which, device)
    kind = "transitions" if tm.kind == "dynamics" else "states"
    split = data.eval_split(kind)
    if tm.kind == "autoencoder":
        metrics, rows, preds = evaluate_autoencoder(tm, data, split)
        floor_rows = rows
    else:
        metrics, rows, preds = evaluate_dynamics(tm, data, split)
        floor_rows = rows + 1
    floor = resampling_floor(ds, floor_rows, tm.normaliser, tm.cloud, floor_states)
    result = {"kind": tm.kind, "run": str(run_dir), "checkpoint": tm.config["path"], "step": tm.step,
              "dataset": str(ds.path), "cloud": tm.cloud, "split": split, "convention": CONVENTION,
              **{k: tm.config[k] for k in ("strategy", "loss") if k in tm.config},
              **metrics, "resampling_floor": floor}
    if split != "test":
        result["warning"] = "the dataset has no test split; these numbers are on training data"
    write_json(run_dir / "metrics.json", result)
    _plots(run_dir, tm, ds, data, rows, preds, n_plot)
    return result


def _plots(run_dir, tm, ds, data, rows, preds, n_plot):
    norm = tm.normaliser
    to_m = lambda x: norm.points_to_metres(np.asarray(x))  # noqa: E731
    pick = np.linspace(0, len(rows) - 1, min(n_plot, len(rows))).round().astype(int) if len(rows) else []
    samples = []
    for j in pick:
        i = int(rows[j])
        if tm.kind == "autoencoder":
            samples.append({"truth": to_m(data.points[i].cpu()), "reconstruction": to_m(preds[j])})
        else:
            samples.append({"initial P_t": to_m(data.points[i].cpu()), "truth P_t+1": to_m(data.points[i + 1].cpu()),
                            "prediction": to_m(preds[j]), "_action": ds.action[i]})
    if samples:
        plots.plot_examples(run_dir / "plots" / "examples.png", samples)
    history = run_dir / "history.json"
    if history.exists():
        plots.plot_history(run_dir / "plots" / "training.png", read_json(history))


@torch.no_grad()
def rollout(tm: TrainedModel, ds: PublishedDataset, data: TrainingData, split: str) -> list[dict]:
    """For each episode of a split: start from its first state, apply its recorded actions
    one after another and feed the predictions back. Two modes:
      cloud   decode every step and re-encode the prediction (the honest closed loop)
      latent  stay in latent space, z_k+1 = f(z_k, a_k), decoding only for the metric
    Per step k: CD(prediction, truth P_k) and the no-change reference CD(P_0, P_k)."""
    if tm.kind != "dynamics":
        raise RunError("rollout needs a dynamics run (doughtrain fit-dynamics)")
    m, out = tm.model, []
    for name, a, b in ds.episode_ranges(split):
        p = data.points[a:a + 1]
        z = m.encoder(p)
        steps = {"cloud": [], "latent": [], "no_change": []}
        preds = [p[0].cpu().numpy()]
        for k in range(a, b - 1):
            if not ds.has_action[k]:
                break
            act = data.actions[k:k + 1]
            _, p = m(p, act)
            z = m.latent_step(z, act)
            truth = data.points[k + 1:k + 2]
            steps["cloud"].append(ops.chamfer_distance(p, truth).item())
            steps["latent"].append(ops.chamfer_distance(m.decoder(z), truth).item())
            steps["no_change"].append(ops.chamfer_distance(data.points[a:a + 1], truth).item())
            preds.append(p[0].cpu().numpy())
        out.append({"episode": name, "first_state": a, "steps": len(steps["cloud"]), "cd": steps,
                    "predictions": preds})
    return out


def rollout_run(run_dir: str | Path, dataset: str | Path | None = None, which: str = "best",
                device: str = "auto", split: str = "test", n_plot: int = 3) -> dict:
    source, run_dir = Path(run_dir), _run_folder(run_dir)
    tm, ds, data = _open(source, run_dir, dataset, which, device)
    warning = None
    if split == "test" and not ds.episode_ranges("test"):
        split = "mixed" if ds.split_mode == "sample" else "train"
        warning = ("per-sample split: every episode mixes train and test states, so these rollouts include "
                   "training transitions" if split == "mixed" else "no test episodes; rollouts are on training data")
    episodes = rollout(tm, ds, data, split)
    norm = tm.normaliser
    horizon = max((e["steps"] for e in episodes), default=0)
    per_step = {}
    for mode in ("cloud", "latent", "no_change"):
        per_step[mode] = [summarise(np.array([e["cd"][mode][k] for e in episodes if e["steps"] > k]), norm)
                          for k in range(horizon)]
    result = {"run": str(run_dir), "dataset": str(ds.path), "split": split, "convention": CONVENTION,
              "episodes": [{k: v for k, v in e.items() if k != "predictions"} for e in episodes],
              "per_step": per_step,
              "note": "step k compares the k-th fed-back prediction with the true state k; "
                      "no_change is CD(P_0, P_k)"}
    if warning:
        result["warning"] = warning
    write_json(run_dir / "rollout.json", result)
    for e in episodes[:n_plot]:
        a = e["first_state"]
        truth = [norm.points_to_metres(data.points[a + k].cpu().numpy()) for k in range(e["steps"] + 1)]
        pred = [norm.points_to_metres(p) for p in e["predictions"]]
        plots.plot_rollout(run_dir / "plots" / f"rollout_{e['episode']}.png", truth, pred,
                           [norm.chamfer_to_mm2(c) for c in e["cd"]["cloud"]], e["episode"],
                           [ds.action[a + k] for k in range(e["steps"])])
    if horizon:
        plots.plot_rollout_curve(run_dir / "plots" / "rollout_cd.png", per_step)
    return result
