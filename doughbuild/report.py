"""A static HTML build report that works offline (no CDN): one index.html, one data.js,
PNG thumbnails, and a dependency-free canvas viewer for any state's point clouds.

It reads the planner's decisions and the store; it builds nothing.
"""

from __future__ import annotations

import html
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from .inspect import render_cloud, render_width
from .partitions import state_sort_key
from .plan import status_word
from .store import Store

VIEW_POINTS = 4000  # per cloud in the 3-D viewer; enough to judge a shape, small enough to load fast


def _esc(x) -> str:
    return html.escape(str(x))


def _sample(points: np.ndarray, colors: np.ndarray | None) -> dict:
    n = len(points)
    idx = np.linspace(0, n - 1, min(n, VIEW_POINTS)).astype(int) if n else np.zeros(0, int)
    p = np.round(points[idx].astype(np.float64) * 1000, 1)  # millimetres, 0.1 mm: compact JSON
    out = {"p": p.reshape(-1).tolist()}
    if colors is not None:
        out["c"] = np.asarray(colors)[idx].reshape(-1).astype(int).tolist()
    return out


def write_report(store: Store, decisions, order: list[str], views: dict, flags: list[dict], out: Path,
                 thumbnails: bool = True) -> Path:
    """views: stage -> its declared ViewSpec (pipeline.yaml); stages without one are listed
    in the grid and timings only."""
    kinds = {st: v.kind for st, v in views.items()}
    cloud_stages = [st for st in order if kinds.get(st) in ("cloud", "cameras")]
    out.mkdir(parents=True, exist_ok=True)
    (out / "img").mkdir(exist_ok=True)
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for d in decisions:
        row = d.scope.episode or d.scope.session or d.partition
        rows[row][d.stage].append(d)
    episodes = sorted(r for r in rows if any(x.scope.episode for v in rows[r].values() for x in v))

    # --- grid: partitions x stages -----------------------------------------------------
    grid = ["<table id='grid'><thead><tr><th>partition</th>" +
            "".join(f"<th>{_esc(s)}</th>" for s in order) + "</tr></thead><tbody>"]
    errors = []
    for row in sorted(rows):
        cells = []
        for s in order:
            ds = rows[row].get(s, [])
            if not ds:
                cells.append("<td></td>")
                continue
            words = [status_word(d) for d in ds]
            worst = next(w for w in ("failed", "blocked", "missing", "stale", "fresh") if w in words)
            n_ok = words.count("fresh")
            tip = "; ".join(f"{d.partition}: {d.reason}" for d in ds if d.reason)[:600]
            label = worst + (f" {n_ok}/{len(ds)}" if len(ds) > 1 else "")
            cells.append(f"<td class='{worst}' title='{_esc(tip)}'>{_esc(label)}</td>")
            for d in ds:
                ref = store.refs.get((d.stage, d.partition))
                if ref is not None and ref.status == "failed":
                    errors.append((d.stage, d.partition, ref.error))
        grid.append(f"<tr><th>{_esc(row)}</th>{''.join(cells)}</tr>")
    grid.append("</tbody></table>")

    # --- timings -------------------------------------------------------------------------
    secs: dict[str, list[float]] = defaultdict(list)
    for (stage, _), ref in store.refs.items():
        if ref.status == "ok" and ref.seconds:
            secs[stage].append(ref.seconds)
    timing = ["<table id='timings'><tr><th>stage</th><th>units</th><th>mean s</th><th>max s</th><th>total s</th></tr>"]
    for s in order:
        v = secs.get(s)
        if v:
            timing.append(f"<tr><td>{_esc(s)}</td><td>{len(v)}</td><td>{np.mean(v):.2f}</td>"
                          f"<td>{max(v):.2f}</td><td>{sum(v):.1f}</td></tr>")
    timing.append("</table>")

    # --- calibration residuals -----------------------------------------------------------
    calib = ["<table id='calibration'><tr><th>session</th><th>camera</th><th>correction mm</th>"
             "<th>correction °</th><th>fitness</th><th>RMSE mm</th></tr>"]
    for (stage, part), ref in sorted(store.refs.items()):
        if kinds.get(stage) == "calibration" and ref.status == "ok":
            per = store.provenance(stage, ref.key).get("metrics", {}).get("per_camera", {})
            for cam, c in sorted(per.items()):
                vals = [part, cam] + [_fmt(c.get(k)) for k in ("correction_mm", "correction_deg", "fitness", "rmse_mm")]
                calib.append("<tr>" + "".join(f"<td>{_esc(v)}</td>" for v in vals) + "</tr>")
    calib.append("</table>")

    # --- flags, errors ---------------------------------------------------------------------
    flag_html = ["<table id='flags'><tr><th>kind</th><th>target</th><th>detail</th></tr>"] + [
        f"<tr><td>{_esc(f['kind'])}</td><td>{_esc(f['target'])}</td><td>{_esc(f['detail'])}</td></tr>"
        for f in flags] + ["</table>"]
    err_html = "".join(f"<li><b>{_esc(s)} {_esc(p)}</b>: {_esc(e)}</li>" for s, p, e in errors) or "<li>none</li>"

    # --- thumbnails and viewer data ----------------------------------------------------------
    clouds: dict[str, dict[str, dict]] = {}
    thumbs = []
    for ep in episodes:
        for stage in (st for st in order if thumbnails and kinds.get(st) == "width"):
            kf = store.read_current(stage, ep)
            if kf is not None:
                f = render_width(kf, f"{ep}: finger width", out / "img" / f"{ep}_width.png")
                thumbs.append(f"<figure><img src='img/{f.name}' alt='{_esc(ep)} width'><figcaption>"
                              f"{_esc(ep)}</figcaption></figure>")
        states = sorted({d.scope.name for v in rows[ep].values() for d in v if d.scope.state not in (None, "*")},
                        key=lambda p: state_sort_key(p.split("/", 1)[1]))
        for part in states:
            for stage in cloud_stages:
                art = store.read_current(stage, part)
                if art is None or "points" not in art:
                    continue
                clouds.setdefault(part, {})[stage] = _sample(art["points"], art.get("colors"))
                if thumbnails and views[stage].thumbnail:
                    name = f"{part.replace('/', '_')}_{stage}.png"
                    render_cloud(art, f"{part} {stage}", out / "img" / name)
                    thumbs.append(f"<figure><img src='img/{name}' alt='{_esc(part)}'><figcaption>{_esc(part)}"
                                  f"</figcaption></figure>")
    (out / "data.js").write_text("window.DOUGH_CLOUDS = " + json.dumps(clouds, separators=(",", ":")) + ";\n")
    (out / "viewer.js").write_text(VIEWER_JS)
    page = PAGE.format(grid="".join(grid), timings="".join(timing), calib="".join(calib),
                       flags="".join(flag_html), errors=err_html, thumbs="".join(thumbs),
                       n_flags=len(flags), n_errors=len(errors))
    (out / "index.html").write_text(page)
    return out / "index.html"


def _fmt(v):
    if v is None:
        return "—"
    return f"{v:.3f}" if isinstance(v, float) else v


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>doughbuild report</title>
<style>
body {{ font: 13px system-ui, sans-serif; margin: 1.5em; color: #222; }}
table {{ border-collapse: collapse; margin: .5em 0 1.5em; }}
td, th {{ border: 1px solid #ccc; padding: 2px 6px; text-align: left; }}
td.fresh {{ background: #d9f2d9; }} td.stale {{ background: #fff3c4; }} td.missing {{ background: #eadcf5; }}
td.failed, td.blocked {{ background: #f8d0d0; }}
figure {{ display: inline-block; margin: 4px; }} figure img {{ width: 360px; }}
#view {{ border: 1px solid #999; background: #fff; cursor: grab; }}
</style></head><body>
<h1>doughbuild report</h1>
<h2>Build grid</h2>{grid}
<h2>Errors ({n_errors})</h2><ul id="errors">{errors}</ul>
<h2>Quality flags ({n_flags})</h2>{flags}
<h2>Calibration residuals per camera</h2>{calib}
<h2>Timings</h2>{timings}
<h2>3-D view</h2>
<p><label>state <select id="state"></select></label> <label>stage <select id="stage"></select></label>
drag to rotate, wheel to zoom. <span id="info"></span></p>
<canvas id="view" width="640" height="480"></canvas>
<h2>Thumbnails</h2><div id="thumbs">{thumbs}</div>
<script src="data.js"></script><script src="viewer.js"></script>
</body></html>
"""

VIEWER_JS = r"""// A dependency-free orbit viewer on a 2-D canvas: no CDN, no WebGL (works headless).
(function () {
  const clouds = window.DOUGH_CLOUDS || {};
  const canvas = document.getElementById("view"), ctx = canvas.getContext("2d");
  const stateSel = document.getElementById("state"), stageSel = document.getElementById("stage");
  const info = document.getElementById("info");
  let yaw = 0.6, pitch = 0.5, zoom = 1.0, drag = null;
  function options(sel, names) {
    sel.innerHTML = "";
    for (const n of names) { const o = document.createElement("option"); o.value = o.textContent = n; sel.appendChild(o); }
  }
  function current() { return (clouds[stateSel.value] || {})[stageSel.value]; }
  function draw() {
    const c = current();
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (!c) { info.textContent = "no cloud"; canvas.dataset.rendered = "0"; return; }
    const p = c.p, n = p.length / 3;
    let cx = 0, cy = 0, cz = 0;
    for (let i = 0; i < n; i++) { cx += p[3 * i]; cy += p[3 * i + 1]; cz += p[3 * i + 2]; }
    cx /= n; cy /= n; cz /= n;
    let r = 1e-9;
    for (let i = 0; i < n; i++) r = Math.max(r, Math.hypot(p[3 * i] - cx, p[3 * i + 1] - cy, p[3 * i + 2] - cz));
    const s = zoom * 0.45 * Math.min(canvas.width, canvas.height) / r;
    const cyw = Math.cos(yaw), syw = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
    const pts = [];
    for (let i = 0; i < n; i++) {
      const x = p[3 * i] - cx, y = p[3 * i + 1] - cy, z = p[3 * i + 2] - cz;
      const x1 = cyw * x - syw * y, y1 = syw * x + cyw * y;         // yaw about z
      const y2 = cp * y1 - sp * z, z2 = sp * y1 + cp * z;           // pitch about x
      pts.push([x1, z2, y2, i]);
    }
    pts.sort((a, b) => b[2] - a[2]);                                // far first
    let drawn = 0;
    for (const [x, z, , i] of pts) {
      ctx.fillStyle = c.c ? `rgb(${c.c[3 * i]},${c.c[3 * i + 1]},${c.c[3 * i + 2]})` : "#2a7d2a";
      ctx.fillRect(canvas.width / 2 + x * s - 1, canvas.height / 2 - z * s - 1, 2.5, 2.5);
      drawn++;
    }
    canvas.dataset.rendered = String(drawn);
    info.textContent = `${stateSel.value} ${stageSel.value}: ${n} points shown`;
  }
  function pickStages() { options(stageSel, Object.keys(clouds[stateSel.value] || {})); draw(); }
  options(stateSel, Object.keys(clouds));
  stateSel.onchange = pickStages; stageSel.onchange = draw;
  canvas.onmousedown = e => { drag = [e.clientX, e.clientY]; };
  window.onmouseup = () => { drag = null; };
  canvas.onmousemove = e => {
    if (!drag) return;
    yaw += (e.clientX - drag[0]) * 0.01; pitch += (e.clientY - drag[1]) * 0.01; drag = [e.clientX, e.clientY]; draw();
  };
  canvas.onwheel = e => { e.preventDefault(); zoom *= e.deltaY < 0 ? 1.1 : 0.9; draw(); };
  pickStages();
})();
"""
