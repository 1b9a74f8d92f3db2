"""Reviewer pictures of stored artifacts, rendered offscreen with matplotlib (no display).

Knows the array conventions (`points`/`colors`/`camera` clouds, `vertices`/`faces` meshes,
a finger-width trace, a `skew` metric with its `max_skew` limit) but no stage by name: each
stage declares its `view` in pipeline.yaml, and the panels follow the pipeline's order. It
reads the store through its refs only; the one thing it runs is a `cameras` view's
`without` re-run of a stage function (the hand-eye merge), which it never stores.

Per panel: a `cloud` stage's output points in their colours, and the points of its input
(the upstream stage it reads) that it removed, in red underneath ("points in/out"); a
`cameras` stage's points per camera, zoomed onto the region the next `cloud` stage keeps
(the platform box), where a calibration error of a few millimetres shows as layers; a
`mesh` as a shaded surface.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from .partitions import state_sort_key
from .store import Store

# Views drawn once per state, as the thesis figure 4.1 strip (panels a, b, ...).
STATE_VIEWS = ("cameras", "cloud", "mesh")
CAMERA_COLORS = np.array([[0.89, 0.10, 0.11], [0.22, 0.49, 0.72], [0.30, 0.69, 0.29], [0.60, 0.31, 0.64],
                          [1.00, 0.50, 0.00], [0.65, 0.34, 0.16], [0.97, 0.51, 0.75], [0.5, 0.5, 0.5]])
REMOVED_COLOR = (0.85, 0.25, 0.25)
MESH_COLOR = np.array([0.45, 0.72, 0.45])
MAX_POINTS = 20000  # plotting more only slows the review down
ZOOM_MARGIN = (0.02, 0.02, 0.01)  # m around the kept region, x, y, z


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _every(n: int, most: int = MAX_POINTS) -> np.ndarray:
    return np.linspace(0, n - 1, min(n, most)).astype(int) if n else np.zeros(0, int)


def _in_box(pts: np.ndarray, box) -> np.ndarray:
    if box is None:
        return np.ones(len(pts), bool)
    lo, hi = box
    return np.all((pts >= lo) & (pts <= hi), axis=1)


def _cloud(art: dict, by_camera: bool, box=None):
    pts = np.asarray(art.get("points", art.get("vertices")), dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    keep = np.flatnonzero(_in_box(pts, box))  # zoomed: thin out only what is shown
    idx = keep[_every(len(keep))]
    pts = pts[idx]
    if by_camera and "camera" in art:
        col = CAMERA_COLORS[np.asarray(art["camera"])[idx] % len(CAMERA_COLORS)]
    elif "colors" in art:
        col = np.asarray(art["colors"])[idx] / 255.0
    else:
        col = np.tile([0.2, 0.5, 0.2], (len(pts), 1))
    return pts, col, n


def removed_points(inp: dict | None, art: dict) -> np.ndarray | None:
    """The input's points that the output does not hold (exact rows), or None where the output
    is not mostly a subset of the input (a stage that makes new points: samples, a mesh)."""
    if inp is None or "points" not in inp or "points" not in art:
        return None
    a = np.ascontiguousarray(np.asarray(inp["points"], dtype=np.float32).reshape(-1, 3))
    b = np.ascontiguousarray(np.asarray(art["points"], dtype=np.float32).reshape(-1, 3))
    if not len(a) or not len(b):
        return None
    rows = np.dtype((np.void, 12))
    av, bv = a.view(rows).ravel(), b.view(rows).ravel()
    if np.isin(bv, av).mean() < 0.5:
        return None
    return a[~np.isin(av, bv)]


def _mesh_panel(ax, v: np.ndarray, f: np.ndarray, i: int, j: int, depth: int, toward: float) -> None:
    """A shaded surface in an orthographic view: triangles far to near, lit from the viewer."""
    from matplotlib.collections import PolyCollection

    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    light = np.zeros(3)
    light[depth] = toward
    light = light + np.array([0.3, -0.3, 0.4])
    light /= np.linalg.norm(light)
    shade = 0.25 + 0.75 * np.abs(n @ light)
    order = np.argsort(tri[:, :, depth].mean(axis=1) * toward)  # far first (painter's)
    colors = np.clip(MESH_COLOR[None] * shade[order, None], 0, 1)
    ax.add_collection(PolyCollection(tri[order][:, :, [i, j]], facecolors=colors, edgecolors=colors, linewidths=0.1))
    ax.autoscale_view()


def render_cloud(art: dict, title: str, out: Path, points_in: int | None = None, by_camera: bool = False,
                 removed: np.ndarray | None = None, box=None, note: str = "") -> Path:
    """Top-down (x, y) and side (x, z) views of one cloud or mesh artifact; `removed` points
    (the input's that the stage dropped) in red beneath; `box` (lo, hi) zooms onto a region."""
    plt = _plt()
    is_mesh = "vertices" in art and "faces" in art and len(art["faces"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.2), dpi=90)
    if is_mesh:
        v = np.asarray(art["vertices"], dtype=np.float64).reshape(-1, 3)
        f = np.asarray(art["faces"], dtype=np.int64).reshape(-1, 3)
        n = len(v)
        _mesh_panel(axes[0], v, f, 0, 1, 2, 1.0)    # seen from above: low z first
        _mesh_panel(axes[1], v, f, 0, 2, 1, -1.0)   # seen from -y: far (large y) first
    else:
        pts, col, n = _cloud(art, by_camera, box)
        gone = None
        if removed is not None and len(removed):
            gone = removed[_in_box(removed, box)]
            gone = gone[_every(len(gone))]
        for ax, (i, j) in zip(axes, ((0, 1), (0, 2))):
            if gone is not None and len(gone):
                ax.scatter(gone[:, i], gone[:, j], c=[REMOVED_COLOR], s=1.2, linewidths=0, alpha=0.45,
                           label=f"removed ({len(removed)})")
            if len(pts):
                ax.scatter(pts[:, i], pts[:, j], c=col, s=1.5, linewidths=0)
        if gone is not None and len(gone):
            axes[0].legend(fontsize=7, loc="upper right", markerscale=6)
    for ax, (i, j, name) in zip(axes, ((0, 1, "top (x, y)"), (0, 2, "side (x, z)"))):
        if box is not None and not is_mesh:
            ax.set_xlim(box[0][i], box[1][i])
            ax.set_ylim(box[0][j], box[1][j])
            ax.set_aspect("equal", adjustable="box")
        else:
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(name + (", zoomed" if box is not None else ""), fontsize=9)
        ax.tick_params(labelsize=7)
    if points_in is not None:
        counts = f"{points_in} in → {n} out"
        if removed is not None and len(removed):
            counts += f" ({len(removed)} removed, red)"
    else:
        counts = f"{n} vertices" if is_mesh else f"{n} points"
    extra = ""
    m = art.get("attrs", {}) or {}
    if "watertight" in m and "volume_m3" in m:  # the mesh's attrs
        extra = f", volume {m['volume_m3'] * 1e6:.1f} cm³, watertight {m.get('watertight')}"
    fig.suptitle(f"{title}: {counts}{extra}" + (f"\n{note}" if note else ""), fontsize=10)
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


def render_skew(skews: dict[str, dict[str, float]], title: str, out: Path, limit: float | None = None) -> Path:
    """Camera frame skew (ms) per state, with the stage's limit (±max_skew) as dashed lines."""
    plt = _plt()
    states = state_names(skews)
    cams = sorted({c for s in states for c in skews[s]})
    fig, ax = plt.subplots(figsize=(9, 3), dpi=90)
    w = 0.8 / max(1, len(cams))
    for j, c in enumerate(cams):
        ax.bar(np.arange(len(states)) + j * w, [skews[s].get(c, 0) * 1000 for s in states], w, label=c,
               color=CAMERA_COLORS[j % len(CAMERA_COLORS)])
    if limit is not None:
        for sign in (1, -1):
            ax.axhline(sign * limit * 1000, color="tab:red", ls="--", lw=1,
                       label=f"limit ±{limit * 1000:g} ms" if sign == 1 else None)
    ax.axhline(0, color="k", lw=0.5)
    top = max([abs(v) * 1000 for s in states for v in skews[s].values()] + [(limit or 0) * 1000, 1.0])
    ax.set_ylim(-1.3 * top, 1.3 * top)  # room for the legend above the limit line
    ax.set_xticks(np.arange(len(states)) + 0.4 - w / 2, [f"P{s}" for s in states])
    ax.set_ylabel("skew (ms)")
    ax.legend(fontsize=7, ncol=len(cams) + 1)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def state_names(names) -> list[str]:
    return sorted(names, key=state_sort_key)


def episode_states(store: Store, episode: str) -> list[str]:
    """The states of an episode that any stage has a ref for, in order."""
    return state_names({p.split("/", 1)[1] for (_, p) in store.refs if p.startswith(episode + "/")})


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


def upstream_cloud(inputs: dict[str, str]) -> list[str]:
    """The stages an input wiring reads (STAGE or STAGE#view), in declared order; sources left out."""
    return [up.split("#")[0] for up in inputs.values() if "." not in up]


def skew_limit(store: Store, stage: str, ref) -> float | None:
    """The `max_skew` parameter a skew-view stage ran with (its provenance), if it has one."""
    params = store.provenance(stage, ref.key).get("doughbuild", {}).get("params", {}) or {}
    v = params.get("max_skew")
    return float(v) if isinstance(v, (int, float)) else None


def calibration_note(store: Store, stage: str, part: str | None) -> str:
    """'stage corrections a–b mm, c–d°' from a calibration artifact's per-camera metrics."""
    ref = store.refs.get((stage, part)) if part else None
    if ref is None or ref.status != "ok":
        return ""
    per = store.provenance(stage, ref.key).get("metrics", {}).get("per_camera", {})
    mm = [c["correction_mm"] for c in per.values() if isinstance(c.get("correction_mm"), (int, float))]
    deg = [c["correction_deg"] for c in per.values() if isinstance(c.get("correction_deg"), (int, float))]
    if not mm:
        return ""
    out = f"{stage} corrections {min(mm):.1f}–{max(mm):.1f} mm"
    return out + (f", {min(deg):.2f}–{max(deg):.2f}°" if deg else "")


def inspect(store: Store, episode: str, out: Path, views: dict, inputs: dict[str, dict[str, str]],
            states: list[str] | None = None, stages: list[str] | None = None, functions: dict | None = None,
            levels: dict[str, str] | None = None, session: str | None = None,
            progress: Callable[[str], None] | None = None) -> list[Path]:
    """Write the PNGs for one episode; returns their paths. views: stage -> its ViewSpec, in
    pipeline order; inputs: stage -> its wired inputs (every stage's: a panel's input is
    drawn as points removed); functions: stage -> StageFunction for the stages whose view
    re-runs them (`without`); levels: stage -> partition level (where a session-level
    calibration's metrics are); progress: called once per state drawn."""
    functions = functions or {}
    levels = levels or {}
    tick = progress or (lambda _: None)
    shown = [st for st in views if stages is None or st in stages]
    written: list[Path] = []
    for stage in shown:
        if views[stage].kind == "width":
            kf = store.read_current(stage, episode)
            if kf is not None:
                written.append(render_width(kf, f"{episode}: finger width and key frames", out / f"{episode}_width.png"))
    all_states = episode_states(store, episode)
    for stage in shown:
        if views[stage].kind != "skew":
            continue
        skews, limit = {}, None
        for st in all_states:
            ref = store.refs.get((stage, f"{episode}/{st}"))
            if ref is not None and ref.status == "ok":
                skews[st] = store.provenance(stage, ref.key).get("metrics", {}).get("skew", {})
                limit = limit if limit is not None else skew_limit(store, stage, ref)
        if skews:
            written.append(render_skew(skews, f"{episode}: camera skew per state", out / f"{episode}_skew.png", limit))
    panels = [st for st in shown if views[st].kind in STATE_VIEWS]
    # A cameras view is zoomed onto what the next cloud stage reading it keeps (the platform box).
    zoom_by = {}
    for st in views:
        if views[st].kind == "cameras":
            zoom_by[st] = next((c for c in views if views[c].kind == "cloud" and st in upstream_cloud(inputs.get(c, {}))),
                               None)
    part_of = {"session": session, "episode": episode, "dataset": "all"}
    for st in states or all_states:
        part = f"{episode}/{st}"
        prev_n = None
        letter = iter("abcdefghijklmnopqrstuvwxyz")
        for stage in panels:
            view = views[stage]
            box = None
            if view.kind == "cameras" and zoom_by.get(stage):
                box = _zoom_box(store.read_current(zoom_by[stage], part))
            if view.without:
                ref = store.refs.get((stage, part))
                art = _without(store, stage, part, functions.get(stage), inputs.get(stage, {}),
                               store.tables.get(ref.params) if ref else None, view.without)
                if art is not None:
                    name = f"{episode}_{st}_{next(letter)}_{stage}_without_{'_'.join(view.without)}.png"
                    written.append(render_cloud(art, f"{part} {stage} without {', '.join(view.without)} (per camera)",
                                                out / name, by_camera=True, box=box))
            art = store.read_current(stage, part)
            if art is None or ("points" not in art and "vertices" not in art):
                continue
            n_in = (art.get("attrs") or {}).get("points_in", prev_n)
            removed, note = None, ""
            if view.kind == "cloud":
                ups = upstream_cloud(inputs.get(stage, {}))
                if ups:
                    up = ups[0]
                    up_part = part if levels.get(up, "state") == "state" else part_of.get(levels.get(up))
                    up_art = store.read_current(up, up_part)
                    removed = removed_points(up_art, art)
                    if removed is not None:
                        n_in = len(up_art["points"])
            if view.kind == "cameras":
                for left in view.without:
                    note = calibration_note(store, left, part_of.get(levels.get(left)))
            path = out / f"{episode}_{st}_{next(letter)}_{stage}.png"
            written.append(render_cloud(art, f"{part} {stage}", path, n_in, by_camera=view.kind == "cameras",
                                        removed=removed, box=box, note=note))
            prev_n = len(art.get("points", art.get("vertices", [])))
        tick(st)
    return written


def _zoom_box(art: dict | None):
    """The region a cloud artifact covers (0.5–99.5 percentiles: a stray point does not widen
    it), with a margin: (lo, hi), or None."""
    if art is None or "points" not in art or not len(art["points"]):
        return None
    p = np.asarray(art["points"], dtype=np.float64).reshape(-1, 3)
    m = np.array(ZOOM_MARGIN)
    return np.percentile(p, 0.5, axis=0) - m, np.percentile(p, 99.5, axis=0) + m
