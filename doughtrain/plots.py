"""PNG figures: example predictions (top-down and side), rollout strips, training curves.

All clouds are in metres (robot base frame) and drawn in millimetres."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.lines  # noqa: E402
import matplotlib.ticker  # noqa: E402
import numpy as np  # noqa: E402

from .data import gripper_points  # noqa: E402
from .gripper import Gripper  # noqa: E402

COLOURS = {"truth": "tab:blue", "initial P_t": "tab:gray", "truth P_t+1": "tab:blue",
           "prediction": "tab:red", "reconstruction": "tab:red"}
VIEWS = (("top", 0, 1), ("side", 0, 2))


def _limits(clouds):
    pts = np.concatenate([c for c in clouds]) * 1000
    centre = (pts.max(0) + pts.min(0)) / 2
    half = (pts.max(0) - pts.min(0)).max() / 2 * 1.15 + 1e-6
    return centre, half


def _draw(ax, cloud, colour, view, centre, half, title=None):
    _, i, j = view
    p = cloud * 1000
    order = np.argsort(p[:, 3 - i - j])  # draw far points first
    ax.scatter(p[order, i], p[order, j], s=2, c=colour, alpha=0.6, linewidths=0)
    ax.set_xlim(centre[i] - half, centre[i] + half)
    ax.set_ylim(centre[j] - half, centre[j] + half)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    if title:
        ax.set_title(title, fontsize=7)


def plot_examples(path: Path, samples: list[dict], gripper: Gripper | None = None, title: str = "") -> None:
    """One row per sample; for each labelled cloud a top-down (x-y) and a side (x-z) view.
    A sample's "_action" (metres) draws the closed fingers on every panel (with a gripper);
    its "_name" labels the row. A legend names the colours."""
    labels = [k for k in samples[0] if not k.startswith("_")]
    fig, axes = plt.subplots(len(samples), 2 * len(labels), figsize=(2.0 * 2 * len(labels), 2.1 * len(samples)),
                             squeeze=False)
    for r, s in enumerate(samples):
        centre, half = _limits([s[k] for k in labels])
        for c, label in enumerate(labels):
            for v, view in enumerate(VIEWS):
                ax = axes[r, 2 * c + v]
                _draw(ax, s[label], COLOURS.get(label, "tab:green"), view, centre, half,
                      f"{label} ({view[0]}, mm)" if r == 0 else None)
                if "_action" in s and gripper is not None:
                    _fingers(ax, s["_action"], view, gripper)
        if "_name" in s:
            axes[r, 0].set_ylabel(s["_name"], fontsize=7)
    handles = [matplotlib.lines.Line2D([], [], ls="", marker="o", ms=4, color=COLOURS.get(k, "tab:green"), label=k)
               for k in labels]
    if gripper is not None and any("_action" in s for s in samples):
        handles.append(matplotlib.lines.Line2D([], [], color="k", marker="o", ms=2, lw=1.5, label="closed fingers"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    _save(fig, path)


def _fingers(ax, action, view, gripper: Gripper):
    f = gripper_points(action, gripper)
    n = len(f) // 4
    closed = f[2 * n:] * 1000
    for finger in (closed[:n], closed[n:]):
        ax.plot(finger[:, view[1]], finger[:, view[2]], "k-o", lw=1.5, ms=2)


def plot_rollout(path: Path, truth: list[np.ndarray], pred: list[np.ndarray], cd_mm2: list[float], name: str,
                 actions: list[np.ndarray] | None = None, gripper: Gripper | None = None) -> None:
    """Top-down strip: truth (top row) and fed-back prediction (bottom row) per step; the
    closed fingers of the action applied next are drawn on the truth panels."""
    n = len(truth)
    fig, axes = plt.subplots(2, n, figsize=(2.0 * n, 4.2), squeeze=False)
    centre, half = _limits(truth + pred)
    for k in range(n):
        _draw(axes[0, k], truth[k], "tab:blue", VIEWS[0], centre, half, f"truth step {k}")
        if actions is not None and k < len(actions) and gripper is not None:
            _fingers(axes[0, k], actions[k], VIEWS[0], gripper)
        title = "start (given)" if k == 0 else f"pred step {k}: CD {cd_mm2[k - 1]:.3g} mm²"
        _draw(axes[1, k], pred[k], "tab:red", VIEWS[0], centre, half, title)
    fig.suptitle(f"rollout {name} (top-down, mm)", fontsize=8)
    fig.tight_layout()
    _save(fig, path)


STYLES = {"model": ("r-o", "model (predictions fed back)"), "push_prior": ("g--s", "push prior (fed back)"),
          "no_change": ("k:^", "no change CD(P_0, P_k)")}


def plot_rollout_curve(path: Path, per_step: dict, title: str = "") -> None:
    """CD (mm²) per horizon k for each curve in per_step {name: [summary per k]}."""
    fig, ax = plt.subplots(figsize=(4.8, 3.4))
    for name, steps in per_step.items():
        style, label = STYLES.get(name, ("b-.d", name))
        ys = [s["cd_mm2"] for s in steps]
        ax.plot(range(1, len(ys) + 1), ys, style, ms=4, label=label)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("grasps k")
    ax.set_ylabel("Chamfer (sum convention), mm²")
    if title:
        ax.set_title(title, fontsize=8)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def plot_history(path: Path, history: dict) -> None:
    fig, ax = plt.subplots(figsize=(5, 3.2))
    if history.get("train"):
        s, y = np.array(history["train"]).T
        ax.plot(s, y, color="tab:blue", alpha=0.25, lw=0.8)
        w = max(1, len(y) // 50)
        if len(y) >= w:
            ax.plot(s[w - 1:], np.convolve(y, np.ones(w) / w, "valid"), color="tab:blue", label="train")
    if history.get("val"):
        t = np.array(history["val"])
        ax.plot(t[:, 0], t[:, 1], "o-", color="tab:red", ms=3, label=history.get("val_split", "val"))
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    _save(fig, path)


def _save(fig, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
