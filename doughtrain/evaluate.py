"""The evaluation table, and rollouts over several grasps.

Every figure is per test transition (P_t, a_t, P_t+1), on the same rows for every method,
paired against no change. Chamfer convention everywhere: CD = mean_a min_b |a-b|^2 +
mean_b min_a |a-b|^2 (sum of both directions' mean squared distances), reported as
    cd         in normalised units (the unit sphere of the dataset's normaliser: the
               platform centre, scaled by the largest distance of a training point)
    cd_mm2     the same in mm^2 (= cd * (scale * 1000)^2)
    cd_rms_mm  sqrt(cd_mm2 / 2): the root mean square nearest-neighbour distance in mm
Columns of the table (doughtrain.metrics has the definitions):
    ratio      mean CD / mean CD of no change
    G          share of the gap closed: (CD_nochange - CD) / (CD_nochange - CD_floor)
    improved   share of transitions with CD < CD(P_t, P_t+1)
    CI         95 % bootstrap interval of the mean paired difference CD - CD_nochange
               (mm^2), resampling whole test episodes
    EMD        exact matching, mean squared distance (mm^2)
    local      Chamfer of the points within 10 mm of the swept finger volume (mm^2)
    volume, IoU  with --ground-truth on simulated data: the BallShape volume (metrics.py) of the
               predicted cloud (scaled by the factor that maps the measured training
               clouds onto their true volumes) against the true volume of state t+1, and
               the IoU of that shape with the true mesh
Reference rows beside the models:
    no change         P̂_t+1 = P_t
    push prior        points in the swept volume carried to the closed fingers (gripper.py)
    splice oracle     P_t outside 10 mm of the swept volume, the true P_t+1 inside: what a
                      perfect local model reaches (an upper bound; it reads the answer)
    resampling floor  two FPS samplings (random starts) of the dense cloud of P_t+1: no
                      model can match an independently sampled target better
    AE cap            an autoencoder run's reconstruction of P_t+1: a latent model decoding
                      through that autoencoder cannot do much better
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from . import metrics as M
from . import ops, plots
from .checkpoint import TrainedModel, load_model, read_json, write_json
from .data import PublishedDataset, TrainingData, fit_normaliser, load_dataset, row_splits
from .errors import RunError
from .gripper import push_prior, swept_distance, tcp_frame, to_tcp, widths
from .train import chain_lengths, resolve_device

CONVENTION = ("Chamfer = mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2 (sum of both directions' mean "
              "squared distances); cd in normalised units, cd_mm2 after de-normalisation, "
              "cd_rms_mm = sqrt(cd_mm2 / 2)")
LOCAL_RADIUS_M = 0.010
VOXEL_M = 0.0015               # grid of the volume and IoU figures


def summarise(cd_norm: np.ndarray, normaliser) -> dict:
    cd = np.asarray(cd_norm, np.float64)
    mean = float(cd.mean()) if len(cd) else float("nan")
    mm2 = float(normaliser.chamfer_to_mm2(mean))
    return {"cd": mean, "cd_median": float(np.median(cd)) if len(cd) else float("nan"),
            "cd_mm2": mm2, "cd_rms_mm": float(np.sqrt(mm2 / 2)), "n": int(len(cd))}


@torch.no_grad()
def resampling_floor(ds: PublishedDataset, rows: np.ndarray, cloud: str, seed: int = 0,
                     progress: bool = False) -> np.ndarray:
    """(len(rows),) CD in m² of two FPS samplings (random starts) of each state's dense
    cloud; NaN where unavailable (a shell, no dense clouds, too few dense points)."""
    out = np.full(len(rows), np.nan)
    if cloud != "volumetric" or ds.dense_offsets is None:
        return out
    rng = np.random.default_rng(seed)
    n = ds.n_points
    for j, i in enumerate(tqdm(rows, desc="floor", disable=not progress, leave=False)):
        dense = torch.from_numpy(ds.dense(int(i)).astype(np.float64))
        if len(dense) < 2 * n:
            continue
        starts = torch.from_numpy(rng.choice(len(dense), 2, replace=False))
        both = dense[None].expand(2, -1, -1)
        a, b = ops.gather(both, ops.farthest_point_sample(both, n, starts)).numpy()
        out[j] = M.chamfer(a, b)
    return out


def floor_reason(ds: PublishedDataset, cloud: str) -> str | None:
    if cloud != "volumetric":
        return "the published format has dense clouds of the volumetric representation only"
    if ds.dense_offsets is None:
        return f"{ds.path} has no dense/points"
    return None


# --------------------------------------------------------------------------- predictions


def _label(tm: TrainedModel, run: Path) -> str:
    c = tm.config
    if tm.kind == "autoencoder":
        return f"AE cap ({run.name})"
    if tm.kind == "displacement":
        mc = c["model_config"]
        return f"displacement {mc['backbone']}" + ("" if mc.get("action_input", True) else " no-action") + f" ({run.name})"
    return f"latent {c.get('strategy')}" + (" residual" if c["model_config"]["dynamics"].get("residual") else "") + f" ({run.name})"


@torch.no_grad()
def predict(tm: TrainedModel, p0_m: np.ndarray, a_m: np.ndarray, p1_m: np.ndarray, batch: int = 32) -> np.ndarray:
    """A run's prediction of P_t+1 (metres): a dynamics model's step, or an autoencoder's
    reconstruction of the true P_t+1 (the AE cap)."""
    out = []
    for s in range(0, len(p0_m), batch):
        if tm.kind == "autoencoder":
            out.append(tm.reconstruct(p1_m[s:s + batch]))
        else:
            out.append(tm.predict(p0_m[s:s + batch], a_m[s:s + batch]))
    return np.concatenate(out).reshape(len(p0_m), -1, 3) if out else np.zeros((0, p0_m.shape[1], 3))


def _swept_m(points: np.ndarray, action: np.ndarray, gripper) -> np.ndarray:
    p, a = torch.from_numpy(np.asarray(points, np.float64)[None]), torch.from_numpy(np.asarray(action, np.float64)[None])
    R, t = tcp_frame(a)
    return swept_distance(to_tcp(p, R, t), *widths(a), gripper)[0].numpy()


def _push_m(points: np.ndarray, actions: np.ndarray, gripper) -> np.ndarray:
    return push_prior(torch.from_numpy(points.astype(np.float64)), torch.from_numpy(actions.astype(np.float64)),
                      gripper).numpy()


# ----------------------------------------------------------------------------- the table


class ShapeScorer:
    """Volume and IoU against the simulator's ground truth, for one dataset and cloud
    (metrics.BallShape on a VOXEL_M grid per transition)."""

    def __init__(self, ds: PublishedDataset, cloud: str, folder, max_calibration: int = 48):
        self.ds, self.gt = ds, M.GroundTruth(folder)
        clouds = ds.clouds(cloud).astype(np.float64)
        train = ds.states("train")
        pick = train[np.linspace(0, len(train) - 1, min(max_calibration, len(train))).round().astype(int)]
        self.spacing = M.median_spacing(clouds[pick[:16]])
        self.radius = 0.5 * self.spacing
        ratios = []
        for i in pick:
            grid = self._grid([clouds[i]])
            ratios.append(self.true_volume(i) / (M.ball_shape(clouds[i], self.spacing, grid).sum() * VOXEL_M ** 3))
        self.factor = float(np.median(ratios))
        self.calibration = {"ball_radius_m": self.radius, "spacing_m": self.spacing, "voxel_m": VOXEL_M, "volume_factor": self.factor,
                            "states": len(pick), "factor_iqr": [float(np.quantile(ratios, 0.25)),
                                                                float(np.quantile(ratios, 0.75))],
                            "rule": "balls of radius 0.5 x the median nearest-neighbour spacing of training "
                                    f"clouds, closed and hole-filled on a {VOXEL_M * 1000:g} mm grid; volume = "
                                    "factor x voxel volume, factor = median over training states of the true volume "
                                    "over that of the measured cloud"}

    def state_key(self, i: int) -> tuple[str, int]:
        """(episode name, state index) of published state i: how the ground truth names it."""
        return str(self.ds.episode_name[self.ds.episode_of_state[i]]), int(self.ds.state_index[i])

    def true_volume(self, i: int) -> float:
        return self.gt.volume(*self.state_key(i))

    def _grid(self, clouds: list[np.ndarray], extra=None) -> M.Grid:
        allp = np.concatenate(clouds + ([extra] if extra is not None else []))
        pad = self.radius + 3 * VOXEL_M
        return M.Grid(allp.min(0) - pad, allp.max(0) + pad, VOXEL_M)

    def truth(self, i: int, clouds: list[np.ndarray]):
        """The grid over the true mesh and the clouds, and the true mesh's occupancy on it."""
        v, f = self.gt.mesh(*self.state_key(i))
        grid = self._grid(clouds, v)
        return grid, M.mesh_contains(v, f, grid.centres()).reshape(grid.shape)

    def score(self, cloud: np.ndarray, true_volume: float, grid, inside) -> tuple[float, float]:
        occ = M.ball_shape(cloud, self.spacing, grid)
        return self.factor * occ.sum() * VOXEL_M ** 3 / true_volume - 1.0, M.voxel_iou(occ, inside)


def _open_runs(runs, which: str, device: str):
    tms = []
    for r in runs:
        source = Path(r)
        run_dir = source.parent.parent if source.is_file() else source
        tms.append((run_dir, load_model(source, which, resolve_device(device))))
    return tms


def _dataset_of(run_dir: Path, dataset):
    if dataset is not None:
        return load_dataset(dataset)
    cfg_file = run_dir / "config.json"
    if not cfg_file.is_file():
        raise RunError(f"{run_dir} has no config.json naming its dataset; pass --dataset")
    return load_dataset(read_json(cfg_file)["dataset"])


def _selection_warning(tm: TrainedModel, run_dir: Path, which: str) -> str | None:
    if which == "last":
        return None
    sel = tm.config.get("selected_on")
    if sel == "val":
        return None
    if sel is None or sel == "test":
        return (f"{run_dir}: checkpoint {Path(tm.config['path']).name} was selected on the TEST loss (a run "
                "from an older doughtrain); its test figures are optimistic. Retrain, or pass --checkpoint last")
    return (f"{run_dir}: no validation episodes; checkpoint {Path(tm.config['path']).name} was selected on "
            f"the {sel} split's loss")


def _split_rows(ds: PublishedDataset, split: str, tm: TrainedModel) -> np.ndarray:
    """Transition rows of 'test', or of 'val' / 'train' as the (first) run drew its
    validation episodes (for model development without looking at the test split)."""
    if split == "test":
        return ds.transitions("test")
    if split not in ("val", "train"):
        raise RunError(f"unknown split {split!r}; choose test, val or train")
    rows = row_splits(ds, *_val_draw(tm))
    return np.flatnonzero(ds.has_action & (rows == split))


def _val_draw(tm: TrainedModel) -> tuple[float, int]:
    """(val_fraction, val_seed) with which the run drew its validation episodes."""
    tc = tm.config.get("train_config", {})
    return tc.get("val_fraction", 0.0), tc.get("val_seed", 0)


def evaluate(runs, dataset=None, which: str = "best", device: str = "auto", ground_truth=None,
             floor_states: int = 256, with_emd: bool = True, save_predictions=None, out=None,
             n_plot: int = 4, progress: bool = True, split: str = "test") -> dict:
    """The evaluation table of one or more runs on the test transitions of one dataset
    (split="val" or "train": the first run's validation or training transitions instead).

    Writes the result to `out` (default: the first run's result_name("metrics", which, split)), example plots to
    the first run's plots/, and with save_predictions (one run only) an .npz with `rows`
    (each test P_t's index in the published data/ arrays), `next_rows` (its P_t+1) and
    `predicted` (T, N, 3) float32, metres, published frame."""
    runs = [Path(r) for r in ([runs] if isinstance(runs, (str, Path)) else runs)]
    if not runs:
        raise RunError("evaluate needs at least one run folder")
    if save_predictions is not None and len(runs) != 1:
        raise RunError("--save-predictions writes one run's predictions; pass a single RUN")
    opened = _open_runs(runs, which, device)
    ds = _dataset_of(opened[0][0], dataset)
    gripper = ds.gripper
    clouds = {tm.cloud for _, tm in opened}
    if len(clouds) != 1:
        raise RunError(f"the runs use different clouds ({', '.join(sorted(clouds))}); evaluate them separately")
    cloud = clouds.pop()
    warnings = []
    default_out = opened[0][0] / result_name("metrics", which, split)   # the asked split, before any fallback
    rows = _split_rows(ds, split, opened[0][1])
    if len(rows) == 0 and split == "test":
        split, rows = "train", _split_rows(ds, "train", opened[0][1])
        warnings.append(f"{ds.path} has no test transitions; these numbers are on TRAINING data")
    if len(rows) == 0:
        raise RunError(f"{ds.path}: no {split} transitions to evaluate")
    if ds.split_mode == "sample":
        warnings.append(f"{ds.path} has a PER-SAMPLE split (meta/split 'mixed'): test transitions share episodes "
                        "with training ones, so these scores leak and flatter every model; publish with "
                        "split: episode for honest numbers")
    for run_dir, tm in opened:
        w = _selection_warning(tm, run_dir, which)
        if w:
            warnings.append(w)
    for w in warnings:
        print(f"doughtrain: WARNING: {w}", file=sys.stderr)

    norm = fit_normaliser(ds, cloud)
    P = ds.clouds(cloud).astype(np.float64)
    p0, p1, act = P[rows], P[rows + 1], ds.action[rows].astype(np.float64)
    groups = ds.episode_of_state[rows]
    T = len(rows)
    methods: list[dict] = [
        {"label": "no change", "kind": "reference", "pred": p0},
        {"label": "push prior", "kind": "reference", "pred": _push_m(p0, act, gripper)},
    ]
    near0 = [_swept_m(p0[j], act[j], gripper) > LOCAL_RADIUS_M for j in range(T)]
    near1 = [_swept_m(p1[j], act[j], gripper) <= LOCAL_RADIUS_M for j in range(T)]
    methods.append({"label": "splice oracle (10 mm)", "kind": "oracle",
                    "pred": [np.concatenate([p0[j][near0[j]], p1[j][near1[j]]]) for j in range(T)]})
    model_preds = {}
    for run_dir, tm in tqdm(opened, desc="models", disable=not progress, leave=False):
        pred = predict(tm, p0, act, p1).astype(np.float64)
        label = _label(tm, run_dir)
        while label in model_preds:                          # two runs of one folder name
            label += "'"
        model_preds[label] = pred
        methods.append({"label": label, "kind": "cap" if tm.kind == "autoencoder" else "model", "pred": pred,
                        "run": str(run_dir), "checkpoint": tm.config["path"], "step": tm.step,
                        "selected_on": tm.config.get("selected_on", "test (old run)")})

    shapes = ShapeScorer(ds, cloud, ground_truth) if ground_truth is not None else None
    per = {m["label"]: {"cd": np.zeros(T), "emd": np.full(T, np.nan), "local": np.zeros(T),
                        "volume_error": np.full(T, np.nan), "iou": np.full(T, np.nan)} for m in methods}
    if shapes is not None:
        per["measured P_t+1"] = {"volume_error": np.full(T, np.nan), "iou": np.full(T, np.nan)}
    for j in tqdm(range(T), desc="transitions", disable=not progress, leave=False):
        truth = p1[j]
        grid = inside = v_true = None
        if shapes is not None:
            v_true = shapes.true_volume(int(rows[j]) + 1)
            grid, inside = shapes.truth(int(rows[j]) + 1, [truth] + [m["pred"][j] for m in methods])
            per["measured P_t+1"]["volume_error"][j], per["measured P_t+1"]["iou"][j] = shapes.score(truth, v_true, grid, inside)
        for m in methods:
            pred = m["pred"][j]
            r = per[m["label"]]
            r["cd"][j] = M.chamfer(pred, truth)
            near_pred = _swept_m(pred, act[j], gripper) <= LOCAL_RADIUS_M
            r["local"][j] = M.local_chamfer(pred, truth, near_pred, near1[j])
            if with_emd and m["kind"] != "oracle":
                r["emd"][j] = M.emd(pred, truth)
            if shapes is not None and len(pred) >= 8:
                r["volume_error"][j], r["iou"][j] = shapes.score(pred, v_true, grid, inside)

    floor_rows = rows if T <= floor_states else rows[np.linspace(0, T - 1, floor_states).round().astype(int)]
    floor = resampling_floor(ds, floor_rows + 1, cloud, progress=progress)
    floor_ok = floor[np.isfinite(floor)]
    to_mm2 = 1e6
    nc = per["no change"]["cd"]
    floor_mean = float(floor_ok.mean()) if len(floor_ok) else float("nan")
    table = []
    for m in methods:
        r = per[m["label"]]
        cd = r["cd"]
        diff = cd - nc
        lo, hi = M.paired_bootstrap(diff, groups)
        row = {"label": m["label"], "kind": m["kind"], "n": T,
               "cd": float(cd.mean() / norm.scale ** 2), "cd_mm2": float(cd.mean() * to_mm2),
               "cd_rms_mm": float(np.sqrt(cd.mean() * to_mm2 / 2)),
               "ratio_to_no_change": float(cd.mean() / nc.mean()),
               "gap_closed": float((nc.mean() - cd.mean()) / (nc.mean() - floor_mean)) if len(floor_ok) else None,
               "improved": float((cd < nc).mean()),
               "diff_mm2": float(diff.mean() * to_mm2), "diff_ci_mm2": [lo * to_mm2, hi * to_mm2],
               "ci_below_zero": bool(hi < 0),
               "emd_mm2": float(np.nanmean(r["emd"]) * to_mm2) if np.isfinite(r["emd"]).any() else None,
               "local_cd_mm2": float(r["local"].mean() * to_mm2)}
        if shapes is not None:
            row.update(_shape_summary(r))
        row.update({k: m[k] for k in ("run", "checkpoint", "step", "selected_on") if k in m})
        table.append(row)
    floor_row = {"label": "resampling floor", "kind": "reference", "n": int(len(floor_ok)),
                 "cd": floor_mean / norm.scale ** 2 if len(floor_ok) else None,
                 "cd_mm2": floor_mean * to_mm2 if len(floor_ok) else None,
                 "cd_rms_mm": float(np.sqrt(floor_mean * to_mm2 / 2)) if len(floor_ok) else None,
                 "ratio_to_no_change": floor_mean / nc.mean() if len(floor_ok) else None, "gap_closed": 1.0 if len(floor_ok) else None}
    if not len(floor_ok):
        floor_row["reason"] = floor_reason(ds, cloud) or "dense clouds too small"
    table.insert(3, floor_row)
    result = {"dataset": str(ds.path), "split": split, "split_mode": ds.split_mode, "cloud": cloud,
              "checkpoint": which, "transitions": T, "episodes": int(len(np.unique(groups))),
              "convention": CONVENTION, "normaliser": norm.to_dict(), "local_radius_mm": LOCAL_RADIUS_M * 1000,
              "bootstrap": "2000 resamples of whole test episodes, percentile 95 % interval",
              "table": table, "warnings": warnings,
              "rows": rows.tolist(), "next_rows": (rows + 1).tolist(),
              "per_transition": {k: {kk: vv.tolist() for kk, vv in v.items()} for k, v in per.items()}}
    if shapes is not None:
        result["ground_truth"] = {"folder": str(ground_truth), **shapes.calibration,
                                  "measured_P_t+1": _shape_summary(per["measured P_t+1"])}
    target = Path(out) if out is not None else default_out
    write_json(target, result)
    result["written"] = str(target)
    if save_predictions is not None:
        label = next(iter(model_preds))
        pred = model_preds[label]
        Path(save_predictions).parent.mkdir(parents=True, exist_ok=True)
        np.savez(save_predictions, rows=rows.astype(np.int64), next_rows=(rows + 1).astype(np.int64),
                 predicted=pred.astype(np.float32))
        result["predictions"] = str(save_predictions)
    _plots(opened[0][0], ds, rows, p0, p1, act, model_preds, gripper, n_plot)
    return result


def _shape_summary(r: dict) -> dict:
    v, i = r["volume_error"], r["iou"]
    ok = np.isfinite(v)
    return {"volume_error": float(v[ok].mean()) if ok.any() else None,
            "volume_abs_error": float(np.abs(v[ok]).mean()) if ok.any() else None,
            "iou": float(np.nanmean(i)) if np.isfinite(i).any() else None}


def _plots(run_dir, ds, rows, p0, p1, act, preds, gripper, n_plot):
    if not preds or not len(rows):
        return
    label, pred = next(iter(preds.items()))
    pick = np.linspace(0, len(rows) - 1, min(n_plot, len(rows))).round().astype(int)
    samples = [{"initial P_t": p0[j], "truth P_t+1": p1[j], "prediction": pred[j], "_action": act[j],
                "_name": f"{ds.episode_name[ds.episode_of_state[rows[j]]]} state {int(ds.state_index[rows[j]])}"}
               for j in pick]
    plots.plot_examples(run_dir / "plots" / "examples.png", samples, gripper,
                        title=f"{label}: P_t, true P_t+1 and the prediction for grasp t (mm)")
    history = run_dir / "history.json"
    if history.exists():
        plots.plot_history(run_dir / "plots" / "training.png", read_json(history))


def format_table(result: dict) -> str:
    """The table as text, one line per method."""
    has_shape = "ground_truth" in result
    head = (f"{'method':<34} {'CD mm²':>8} {'rms mm':>6} {'×NC':>6} {'G':>6} {'impr.':>6} "
            f"{'95% CI ΔCD mm²':>18} {'EMD mm²':>8} {'local':>7}" + (f" {'vol err':>8} {'IoU':>5}" if has_shape else ""))
    lines = [f"{result['split']} split: {result['transitions']} transitions in {result['episodes']} episodes "
             f"({result['cloud']}, checkpoint {result['checkpoint']}); CD = sum of both directions' mean squared "
             "NN distances", head]

    def f(x, spec):
        return format(x, spec) if isinstance(x, (int, float)) and x is not None and np.isfinite(x) else "-"
    for r in result["table"]:
        ci = r.get("diff_ci_mm2")
        ci_s = f"[{ci[0]:+.3f}, {ci[1]:+.3f}]" if ci and r["label"] != "no change" else "-"
        line = (f"{r['label'][:34]:<34} {f(r.get('cd_mm2'), '8.3f')} {f(r.get('cd_rms_mm'), '6.3f')} "
                f"{f(r.get('ratio_to_no_change'), '6.3f')} {f(r.get('gap_closed'), '6.2f')} "
                f"{f(r.get('improved'), '6.0%') if r['label'] != 'no change' and 'improved' in r else '     -'} {ci_s:>18} "
                f"{f(r.get('emd_mm2'), '8.3f')} {f(r.get('local_cd_mm2'), '7.3f')}")
        if has_shape:
            line += f" {f(r.get('volume_error'), '+8.1%')} {f(r.get('iou'), '5.3f')}"
        lines.append(line)
    if has_shape:
        g = result["ground_truth"]
        m = g["measured_P_t+1"]
        lines.append(f"  measured P_t+1 against the truth: volume error {m['volume_error']:+.1%} (mean |error| "
                     f"{m['volume_abs_error']:.1%}), IoU {m['iou']:.3f} (balls {g['ball_radius_m'] * 1000:.1f} mm, "
                     f"volume factor {g['volume_factor']:.3f})")
    for w in result["warnings"]:
        lines.append(f"  WARNING: {w}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- autoencoder


@torch.no_grad()
def evaluate_autoencoder(run, dataset=None, which: str = "best", device: str = "auto",
                         floor_states: int = 32) -> dict:
    """Reconstruction CD of an autoencoder run on the test split's states, beside the floor."""
    run_dir, tm = _open_runs([run], which, device)[0]
    if tm.kind != "autoencoder":
        raise RunError(f"{run_dir} is a {tm.kind} run; use evaluate")
    ds = _dataset_of(run_dir, dataset)
    data = TrainingData.build(ds, tm.cloud, tm.normaliser, tm.device, tm.config["train_config"].get("ae_states", "inputs"))
    data.cache_neighbourhoods(tm.model.encoder)
    split = data.eval_split("states")
    rows = data.states[split]
    cds = []
    for r in rows.split(32):
        cds.append(ops.chamfer_distance(tm.model(data.points[r], data.neighbourhoods_of(r)), data.points[r]).cpu())
    cd = torch.cat(cds).numpy() if cds else np.zeros(0)
    r = rows.cpu().numpy()
    fl_rows = r if len(r) <= floor_states else r[np.linspace(0, len(r) - 1, floor_states).round().astype(int)]
    floor = resampling_floor(ds, fl_rows, tm.cloud)
    ok = floor[np.isfinite(floor)]
    result = {"kind": "autoencoder", "run": str(run_dir), "checkpoint": tm.config["path"], "step": tm.step,
              "dataset": str(ds.path), "cloud": tm.cloud, "split": split, "convention": CONVENTION,
              "reconstruction": summarise(cd, tm.normaliser),
              "resampling_floor": ({"available": True, **summarise(ok / tm.normaliser.scale ** 2, tm.normaliser)}
                                   if len(ok) else {"available": False, "reason": floor_reason(ds, tm.cloud)})}
    if split != "test":
        result["warning"] = "the dataset has no test split; these numbers are on training data"
    write_json(run_dir / result_name("metrics", which), result)
    return result


# ------------------------------------------------------------------------------ rollouts


def result_name(kind: str, which: str, split: str = "test") -> str:
    """metrics.json / rollout.json: the best checkpoint on the test split (what fit writes);
    otherwise metrics-last.json, metrics-val.json, metrics-last-val.json, so evaluating
    another checkpoint or split never overwrites fit's result."""
    tags = [t for t, default in ((which, "best"), (split, "test")) if t != default]
    return "-".join([kind, *tags]) + ".json"


def rollout(runs, dataset=None, which: str = "best", device: str = "auto", horizon: int = 5,
            split: str = "test", n_plot: int = 3, progress: bool = True, out=None) -> dict:
    """Closed-loop rollouts over 1..horizon grasps, feeding predictions back.

    Every test state s that starts k consecutive transitions gives a window of length k;
    per horizon k the table averages over those windows: CD(P̂_s+k, P_s+k) of each model,
    of the push prior applied k times, and of no change CD(P_s, P_s+k). A latent model
    decodes each prediction and encodes it again for the next grasp."""
    runs = [Path(r) for r in ([runs] if isinstance(runs, (str, Path)) else runs)]
    opened = _open_runs(runs, which, device)
    for run_dir, tm in opened:
        if not tm.is_dynamics:
            raise RunError(f"rollout needs dynamics runs; {run_dir} is an autoencoder")
    ds = _dataset_of(opened[0][0], dataset)
    gripper = ds.gripper
    cloud = opened[0][1].cloud
    warnings = []
    default_out = opened[0][0] / result_name("rollout", which, split)   # the asked split, before any fallback
    if split not in ("test", "val", "train"):
        raise RunError(f"unknown split {split!r}; choose test, val or train")
    val_fraction, val_seed = _val_draw(opened[0][1])   # val / train: as the first run drew its validation episodes
    rows_split = row_splits(ds, val_fraction, val_seed)
    if split == "test" and not len(ds.transitions("test")):
        split = "train"
        warnings.append("no test transitions; rollouts are on training data")
    if ds.split_mode == "sample":
        warnings.append("PER-SAMPLE split: test windows are single test transitions between training states of "
                        "the same episodes; these rollouts leak")
    for w in warnings:
        print(f"doughtrain: WARNING: {w}", file=sys.stderr)
    norm = fit_normaliser(ds, cloud)
    P = ds.clouds(cloud).astype(np.float64)
    probe = TrainingData.build(ds, cloud, norm, torch.device("cpu"), val_fraction=val_fraction, val_seed=val_seed)
    chains = chain_lengths(probe, split).numpy()
    starts = np.flatnonzero((chains > 0) & (rows_split == split))
    H = int(min(horizon, chains.max() if len(chains) else 0))
    names = ["no_change", "push_prior"] + [_label(tm, d) for d, tm in opened]
    cd = {n: [[] for _ in range(H)] for n in names}
    length = np.minimum(chains[starts], H)
    cur = {n: P[starts] for n in names[1:]}
    for k in tqdm(range(H), desc="rollouts", disable=not progress, leave=False):
        idx = starts[length > k]                                  # windows still running at step k
        a, truth = ds.action[idx + k].astype(np.float64), P[idx + k + 1]
        cur = {n: v[length[length > k - 1] > k] for n, v in cur.items()}   # cur held the windows of step k-1
        cur["push_prior"] = _push_m(cur["push_prior"], a, gripper)
        for (d, tm), n in zip(opened, names[2:]):
            cur[n] = predict(tm, cur[n], a, truth).astype(np.float64)
        for j in range(len(idx)):
            cd["no_change"][k].append(M.chamfer(P[idx[j]], truth[j]))
            for n in names[1:]:
                cd[n][k].append(M.chamfer(cur[n][j], truth[j]))
    full = [int(s) for s, L in zip(starts, length) if L == H][:n_plot]
    strips = {s: _strip(opened[0][1], P, ds, s, H) for s in full}
    per_step = {n: [{"cd": float(np.mean(v) / norm.scale ** 2) if v else None,
                     "cd_mm2": float(np.mean(v) * 1e6) if v else None, "n": len(v)} for v in cd[n]] for n in names}
    for n in names[2:] + ["push_prior"]:
        for k in range(H):
            if cd[n][k]:
                per_step[n][k]["ratio_to_no_change"] = float(np.mean(cd[n][k]) / np.mean(cd["no_change"][k]))
                per_step[n][k]["improved"] = float(np.mean(np.array(cd[n][k]) < np.array(cd["no_change"][k])))
        if n != "push_prior":
            for k in range(H):
                if cd[n][k]:
                    per_step[n][k]["below_push_prior"] = bool(np.mean(cd[n][k]) < np.mean(cd["push_prior"][k]))
    run_dir = opened[0][0]
    result = {"runs": [str(d) for d, _ in opened], "dataset": str(ds.path), "split": split, "horizon": H,
              "convention": CONVENTION, "checkpoint": which,
              "windows": {"starts": int(len(starts)), "per_step": [len(v) for v in cd["no_change"]],
                          "list": [{"episode": ds.episode_name[ds.episode_of_state[s]], "state": int(ds.state_index[s]),
                                    "grasps": int(L)} for s, L in zip(starts, length)]},
              "per_step": per_step, "warnings": warnings,
              "note": "step k: CD of the k-th fed-back prediction against the true state k grasps after the "
                      "window's start; no_change is CD(P_s, P_s+k); windows start at every test state"}
    target = Path(out) if out is not None else default_out
    write_json(target, result)
    result["written"] = str(target)
    if H:
        plots.plot_rollout_curve(run_dir / "plots" / "rollout_cd.png",
                                 {("model" if n == names[2] else n): per_step[n] for n in names if n in
                                  ("no_change", "push_prior", names[2])}, title=names[2])
    for s, (truth, pred, cds, acts) in strips.items():
        name = f"{ds.episode_name[ds.episode_of_state[s]]}_s{int(ds.state_index[s])}"
        plots.plot_rollout(run_dir / "plots" / f"rollout_{name}.png", truth, pred, cds, name, acts, gripper)
    return result


def _strip(tm, P, ds, s, L):
    truth, pred, cds, acts = [P[s]], [P[s]], [], []
    p = P[s]
    for k in range(L):
        a = ds.action[s + k].astype(np.float64)
        p = predict(tm, p[None], a[None], P[s + k + 1][None])[0].astype(np.float64)
        truth.append(P[s + k + 1])
        pred.append(p)
        cds.append(M.chamfer(p, P[s + k + 1]) * 1e6)
        acts.append(a)
    return truth, pred, cds, acts


def format_rollout(result: dict) -> str:
    names = list(result["per_step"])
    lines = [f"rollouts on the {result['split']} split, windows of 1..{result['horizon']} grasps (CD mm², mean "
             "over windows; ×NC = ratio to no change)",
             "  k     n " + " ".join(f"{n[:26]:>26}" for n in names)]
    for k in range(result["horizon"]):
        cells = []
        for n in names:
            s = result["per_step"][n][k]
            c = s["cd_mm2"]
            cells.append(f"{c:>12.4f}" + (f" ({s['ratio_to_no_change']:.3f}x)" if "ratio_to_no_change" in s else " " * 9)
                         if c is not None else f"{'-':>21}")
        lines.append(f"  {k + 1:<3} {result['windows']['per_step'][k]:>3} " + " ".join(f"{c:>26}" for c in cells))
    for w in result["warnings"]:
        lines.append(f"  WARNING: {w}")
    return "\n".join(lines)
