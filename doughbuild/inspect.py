"""Reviewer pictures of stored artifacts, rendered offscreen with matplotlib (no display).

Knows the array conventions (`points`/`colors`/`camera` clouds, `vertices`/`faces` meshes,
a finger-width trace, a `skew` metric) but no stage by name: each stage declares its `view`
in pipeline.yaml, and the panels follow the pipeline's order. It reads the store through
its refs only; the one thing it runs is a `cameras` view's `without` re-run of a stage
function (the hand-eye merge), which it never stores.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .partitions import state_sort_key
from .store import Store

# Views drawn once per state, as the thesis figure 4.1 strip (panels a, b, ...).
STATE_VIEWS = ("cameras", "cloud", "mesh")
CAMERA_COLORS = np.array([[0.89, 0.10, 0.11], [0.22, 0.49, 0.72], [0.30, 0.69, 0.29], [0.60, 0.31, 0.64],
                          [1.00, 0.50, 0.00], [0.65, 0.34, 0.16], [0.97, 0.51, 0.75], [0.5, 0.5, 0.5]])
MAX_POINTS = 20000  # plotting more only slows the review down


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _cloud(art: dict, by_camera: bool):
    pts = np.asarray(art.get("points", art.get("vertices")), dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    idx = np.linspace(0, n - 1, min(n, MAX_POINTS)).astype(int) if n else np.zeros(0, int)
    pts = pts[idx]
    if by_camera and "camera" in art:
        col = CAMERA_COLORS[np.asarray(art["camera"])[idx] % len(CAMERA_COLORS)]
    elif "colors" in art:
        col = np.asarray(art["colors"])[idx] / 255.0
    else:
        col = np.tile([0.2, 0.5, 0.2], (len(pts), 1))
    return pts, col, n


def render_cloud(art: dict, title: str, out: Path, points_in: int | None = None, by_camera: bool = False) -> Path:
    """Top-down (x, y) and side (x, z) views of one cloud or mesh artifact."""
    plt = _plt()
    pts, col, n = _cloud(art, by_camera)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.2), dpi=90)
    for ax, (i, j, name) in zip(axes, ((0, 1, "top (x, y)"), (0, 2, "side (x, z)"))):
        if len(pts):
            ax.scatter(pts[:, i], pts[:, j], c=col, s=1.5, linewidths=0)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    counts = f"{points_in} in → {n} out" if points_in is not None else f"{n} points"
    extra = ""
    m = art.get("attrs", {})
    if "watertight" in m:  # the mesh's attrs
        extra = f", volume {m['volume_m3'] * 1e6:.1f} cm³, watertight {m.get('watertight')}"
    fig.suptitle(f"{title}: {counts}{extra}", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def render_width(kf: dict, title: str, out: Path) -> Path:
    """Finger width against time, with grasp starts/ends and the chosen state frames."""
    plt = _plt()
    t0 = float(kf["width_t"][0])
    fig, ax = plt.subplots(figsize=(9, 3.2), dpi=90)
    ax.plot(kf["width_t"] - t0, kf["width"] * 1000, lw=0.8, color="k", label="finger width")
    for i, (a, b) in enumerate(zip(kf["grasp_start"], kf["grasp_end"])):
        ax.axvline(a - t0, color="tab:green", lw=1, label="grasp start" if i == 0 else None)
        ax.axvline(b - t0, color="tab:red", lw=1, label="grasp end" if i == 0 else None)
    for i, s in enumerate(kf["times"]):
        ax.axvline(s - t0, color="tab:blue", lw=1.5, ls="--", label="state frame" if i == 0 else None)
        ax.text(s - t0, ax.get_ylim()[1], f"P{i}", fontsize=8, color="tab:blue", va="top")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("width (mm)")
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def render_skew(skews: dict[str, dict[str, float]], title: str, out: Path) -> Path:
    """Camera frame skew (ms) per state."""
    plt = _plt()
    states = state_names(skews)
    cams = sorted({c for s in states for c in skews[s]})
    fig, ax = plt.subplots(figsize=(9, 3), dpi=90)
    w = 0.8 / max(1, len(cams))
    for j, c in enumerate(cams):
        ax.bar(np.arange(len(states)) + j * w, [skews[s].get(c, 0) * 1000 for s in states], w, label=c,
               color=CAMERA_COLORS[j % len(CAMERA_COLORS)])
    ax.set_xticks(np.arange(len(states)) + 0.4 - w / 2, [f"P{s}" for s in states])
    ax.set_ylabel("skew (ms)")
    ax.legend(fontsize=7, ncol=len(cams))
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def state_names(names) -> list[str]:
    return sorted(names, key=state_sort_key)


def _without(store: Store, stage: str, part: str, fn, inputs: dict[str, str], params: dict | None,
             left_out: list[str]) -> dict | None:
    """The stage re-run with the optional inputs in `left_out` missing (e.g. merge without
    calibrate: the hand-eye poses); its other inputs are read from their current artifacts."""
    if fn is None:
        return None
    kwargs = {"params": fn.params_model.model_validate(params or {})} if fn.params_model else {}
    for arg in fn.inputs:
        if arg in left_out or inputs.get(arg, "").split("#")[0] in left_out:
            if arg not in fn.optional:
                return None
            continue
        up = inputs.get(arg)
        if up is None or "." in up:
            return None
        art = store.read_current(up.split("#")[0], part)
        if art is None:
            return None
        kwargs[arg] = art
    return fn.func(**kwargs)


def inspect(store: Store, episode: str, out: Path, views: dict, inputs: dict[str, dict[str, str]],
            states: list[str] | None = None, stages: list[str] | None = None, functions: dict | None = None) -> list[Path]:
    """Write the PNGs for one episode; returns their paths. views: stage -> its ViewSpec, in
    pipeline order; inputs: stage -> its wired inputs; functions: stage -> StageFunction for
    the stages whose view re-runs them (`without`)."""
    functions = functions or {}
    shown = [st for st in views if stages is None or st in stages]
    written: list[Path] = []
    for stage in shown:
        if views[stage].kind == "width":
            kf = store.read_current(stage, episode)
            if kf is not None:
                written.append(render_width(kf, f"{episode}: finger width and key frames", out / f"{episode}_width.png"))
    all_states = state_names({p.split("/", 1)[1] for (s, p) in store.refs if p.startswith(episode + "/")})
    for stage in shown:
        if views[stage].kind != "skew":
            continue
        skews = {}
        for st in all_states:
            ref = store.refs.get((stage, f"{episode}/{st}"))
            if ref is not None and ref.status == "ok":
                skews[st] = store.provenance(stage, ref.key).get("metrics", {}).get("skew", {})
        if skews:
            written.append(render_skew(skews, f"{episode}: camera skew per state", out / f"{episode}_skew.png"))
    panels = [st for st in shown if views[st].kind in STATE_VIEWS]
    for st in states or all_states:
        part = f"{episode}/{st}"
        prev_n = None
        letter = iter("abcdefghijklmnopqrstuvwxyz")
        for stage in panels:
            view = views[stage]
            if view.without:
                ref = store.refs.get((stage, part))
                art = _without(store, stage, part, functions.get(stage), inputs.get(stage, {}),
                               store.tables.get(ref.params) if ref else None, view.without)
                if art is not None:
                    name = f"{episode}_{st}_{next(letter)}_{stage}_without_{'_'.join(view.without)}.png"
                    written.append(render_cloud(art, f"{part} {stage} without {', '.join(view.without)} (per camera)",
                                                out / name, by_camera=True))
            art = store.read_current(stage, part)
            if art is None or ("points" not in art and "vertices" not in art):
                continue
            n_in = art.get("attrs", {}).get("points_in", prev_n)
            path = out / f"{episode}_{st}_{next(letter)}_{stage}.png"
            written.append(render_cloud(art, f"{part} {stage}", path, n_in, by_camera=view.kind == "cameras"))
            prev_n = len(art.get("points", art.get("vertices", [])))
    return written
