"""A static HTML build report that works offline (no CDN): one index.html, a small data.js
(the index of states and stages), one clouds/<state>.js per state that the viewer loads
when that state is picked, PNG thumbnails, and a dependency-free canvas viewer.

It reads the planner's decisions, the store and the review decisions; it builds nothing.
"""

from __future__ import annotations

import base64
import html
import json
from collections import defaultdict
from pathlib import Path
from typing import Callable

import numpy as np

from .inspect import render_cloud, render_width
from .partitions import state_sort_key
from .plan import status_word
from .store import Store

VIEW_POINTS = 4000  # per cloud in the 3-D viewer; enough to judge a shape, small enough to load fast
WORDS = ("failed", "blocked", "missing", "stale", "fresh")  # worst first


def _esc(x) -> str:
    return html.escape(str(x))


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _sample(points: np.ndarray, colors: np.ndarray | None) -> dict:
    """A cloud for the viewer: up to VIEW_POINTS points, quantised to uint16 within their
    bounding box (1 m spans 15 µm steps) and base64-coded; colours as base64 RGB bytes."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(pts)
    idx = np.linspace(0, n - 1, min(n, VIEW_POINTS)).astype(int) if n else np.zeros(0, int)
    p = pts[idx] * 1000  # millimetres
    lo = p.min(axis=0) if len(p) else np.zeros(3)
    span = np.maximum((p.max(axis=0) - lo) if len(p) else np.ones(3), 1e-6)
    q = np.round((p - lo) / span * 65535).astype("<u2")
    out = {"n": int(len(p)), "of": int(n), "lo": np.round(lo, 3).tolist(), "span": np.round(span, 6).tolist(),
           "q": _b64(q)}
    if colors is not None and len(colors) == n:
        out["c"] = _b64(np.asarray(colors)[idx].astype(np.uint8))
    return out


def count_states(decisions) -> int:
    """How many state partitions the report goes through (for a progress bar)."""
    return len({d.scope.name for d in decisions if d.scope.episode and d.scope.state not in (None, "*")})


def review_of(part: str, standing: dict[str, dict]) -> tuple[str, str]:
    """(decision, detail) in force for a state, from its own decision and its episode's: a
    rejection of either wins (publish leaves the state out), then an acceptance; '' if none."""
    ep = part.split("/")[0]
    mine = [(standing.get(t) or {}, whose) for t, whose in ((part, ""), (ep, " (episode)"))]
    for want in ("reject", "accept"):
        for r, whose in mine:
            if r.get("decision") == want:
                return want, ((r.get("reason") or "") + whose).strip()
    return "", ""


def write_report(store: Store, decisions, order: list[str], views: dict, flags: list[dict], out: Path,
                 thumbnails: bool = True, reviews: list[dict] | None = None,
                 progress: Callable[[str], None] | None = None) -> dict:
    """views: stage -> its declared ViewSpec (pipeline.yaml); stages without one are listed
    in the grid and timings only. reviews: review.standing() rows. Returns {page, states,
    data_js_bytes, cloud_bytes}."""
    tick = progress or (lambda _: None)
    kinds = {st: v.kind for st, v in views.items()}
    cloud_stages = [st for st in order if kinds.get(st) in ("cloud", "cameras")]
    standing = {r["target"]: r for r in reviews or []}
    out.mkdir(parents=True, exist_ok=True)
    (out / "img").mkdir(exist_ok=True)
    (out / "clouds").mkdir(exist_ok=True)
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
            worst = next(w for w in WORDS if w in words)
            tip = "; ".join(f"{d.partition}: {d.reason}" for d in ds if d.reason)[:600]
            if len(ds) == 1:
                label = worst
            else:
                label = f"{words.count('fresh')} of {len(ds)} fresh"
                label += "".join(f", {words.count(w)} {w}" for w in WORDS[:-1] if w in words)
            cells.append(f"<td class='{worst}' title='{_esc(tip)}'>{_esc(label)}</td>")
            for d in ds:
                ref = store.refs.get((d.stage, d.partition))
                if ref is not None and ref.status == "failed":
                    errors.append((d.stage, d.partition, ref.error))
        grid.append(f"<tr><th>{_esc(row)}</th>{''.join(cells)}</tr>")
    grid.append("</tbody></table>")

    # --- timings: every current unit; one restored from the run cache counts its original run ---
    secs: dict[str, list[float]] = defaultdict(list)
    restored: dict[str, int] = defaultdict(int)
    for (stage, _), ref in store.refs.items():
        if ref.status != "ok":
            continue
        if ref.seconds:
            secs[stage].append(ref.seconds)
            continue
        try:
            t = store.provenance(stage, ref.key).get("doughbuild", {}).get("seconds")
        except Exception:  # an artifact gone missing: no time to show
            t = None
        if isinstance(t, (int, float)):
            secs[stage].append(float(t))
            restored[stage] += 1
    timing = ["<table id='timings'><tr><th>stage</th><th>units</th><th>restored from cache</th>"
              "<th>mean (s)</th><th>max (s)</th><th>total (s)</th></tr>"]
    for s in order:
        v = secs.get(s)
        if v:
            timing.append(f"<tr><td>{_esc(s)}</td><td>{len(v)}</td><td>{restored.get(s, 0)}</td>"
                          f"<td>{np.mean(v):.2f}</td><td>{max(v):.2f}</td><td>{sum(v):.1f}</td></tr>")
    timing.append("</table><p class='note'>A unit restored from the run cache (a parameter switched back) "
                  "counts the time of the run that made it.</p>")

    # --- calibration residuals -----------------------------------------------------------
    calib = ["<table id='calibration'><tr><th>session</th><th>camera</th><th>correction (mm)</th>"
             "<th>correction (°)</th><th>fitness</th><th>RMSE (mm)</th></tr>"]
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

    # --- per state: review decisions, thumbnails, viewer clouds ------------------------------
    index: dict[str, dict] = {}
    thumbs, review_rows = [], []
    cloud_bytes = 0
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
            verdict, detail = review_of(part, standing)
            patch = (standing.get(part) or {}).get("set") or {}
            sets = ", ".join(f"{k}={json.dumps(v)}" for k, v in patch.items())
            review_rows.append(f"<tr class='{verdict or 'none'}'><td>{_esc(part)}</td><td>{_esc(verdict or '—')}</td>"
                               f"<td>{_esc(detail)}</td><td>{_esc(sets)}</td></tr>")
            caption = _esc(part) + (f" — <b>{_esc(verdict)}</b>" if verdict else "")
            clouds = {}
            for stage in cloud_stages:
                art = store.read_current(stage, part)
                if art is None or "points" not in art:
                    continue
                clouds[stage] = _sample(art["points"], art.get("colors"))
                if thumbnails and views[stage].thumbnail:
                    name = f"{part.replace('/', '_')}_{stage}.png"
                    render_cloud(art, f"{part} {stage}", out / "img" / name)
                    thumbs.append(f"<figure><img src='img/{name}' alt='{_esc(part)}'><figcaption>{caption}"
                                  f"</figcaption></figure>")
            if clouds:
                file = f"clouds/{part.replace('/', '_')}.js"
                text = f"window.DOUGH_LOADED({json.dumps(part)}, {json.dumps(clouds, separators=(',', ':'))});\n"
                (out / file).write_text(text)
                cloud_bytes += len(text)
                index[part] = {"file": file, "stages": list(clouds), "review": verdict,
                               "reason": detail, "set": sets}
            tick(part)
    data_js = "window.DOUGH_INDEX = " + json.dumps(index, separators=(",", ":")) + ";\n"
    (out / "data.js").write_text(data_js)
    (out / "viewer.js").write_text(VIEWER_JS)
    others = [r for r in reviews or [] if "/" not in r["target"]]
    review_html = ("<table id='reviews'><tr><th>state</th><th>decision</th><th>reason</th><th>overrides</th></tr>" +
                   "".join(review_rows) + "</table>")
    if others:
        review_html += ("<p>Episode decisions: " + "; ".join(
            f"{_esc(r['target'])}: {_esc(r['decision'] or '—')}" + (f" ({_esc(r['reason'])})" if r["reason"] else "")
            for r in others) + "</p>")
    page = PAGE.format(grid="".join(grid), timings="".join(timing), calib="".join(calib),
                       flags="".join(flag_html), errors=err_html, thumbs="".join(thumbs), reviews=review_html,
                       n_flags=len(flags), n_errors=len(errors), n_reviews=sum(1 for r in reviews or []))
    (out / "index.html").write_text(page)
    return {"page": out / "index.html", "states": len(index), "data_js_bytes": len(data_js),
            "cloud_bytes": cloud_bytes}


def _fmt(v):
    if v is None:
        return "—"
    return f"{v:.3f}" if isinstance(v, float) else v


PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>doughbuild report</title>
<style>
body {{ font: 13px system-ui, sans-serif; margin: 1.5em; color: #222; }}
table {{ border-collapse: collapse; margin: .5em 0 1.5em; }}
td, th {{ border: 1px solid #ccc; padding: 2px 6px; text-align: left; white-space: nowrap; }}
td.fresh {{ background: #d9f2d9; }} td.stale {{ background: #fff3c4; }} td.missing {{ background: #eadcf5; }}
td.failed, td.blocked {{ background: #f8d0d0; }}
tr.reject td {{ background: #f8d0d0; }} tr.accept td {{ background: #d9f2d9; }}
p.note {{ color: #666; margin-top: -1em; }}
figure {{ display: inline-block; margin: 4px; }} figure img {{ width: 360px; }}
#view {{ border: 1px solid #999; background: #fff; cursor: grab; }}
</style></head><body>
<h1>doughbuild report</h1>
<h2>Build grid</h2>{grid}
<h2>Errors ({n_errors})</h2><ul id="errors">{errors}</ul>
<h2>Quality flags ({n_flags})</h2>{flags}
<h2>Review decisions ({n_reviews} in force)</h2>{reviews}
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
// data.js lists the states; each state's clouds are in clouds/<state>.js, loaded when picked
// (a script tag, which works from file:// where fetch does not).
(function () {
  const index = window.DOUGH_INDEX || {}, loaded = {};
  const canvas = document.getElementById("view"), ctx = canvas.getContext("2d");
  const stateSel = document.getElementById("state"), stageSel = document.getElementById("stage");
  const info = document.getElementById("info");
  let yaw = 0.6, pitch = 0.5, zoom = 1.0, drag = null;
  function options(sel, names) {
    sel.innerHTML = "";
    for (const n of names) { const o = document.createElement("option"); o.value = o.textContent = n; sel.appendChild(o); }
  }
  function bytes(b64) { const s = atob(b64), a = new Uint8Array(s.length); for (let i = 0; i < s.length; i++) a[i] = s.charCodeAt(i); return a; }
  function decode(c) {  // uint16 within the bounding box (mm) -> Float32Array of xyz
    const q = new Uint16Array(bytes(c.q).buffer), p = new Float32Array(q.length);
    for (let i = 0; i < q.length; i++) p[i] = c.lo[i % 3] + q[i] / 65535 * c.span[i % 3];
    return { p: p, c: c.c ? bytes(c.c) : null, of: c.of };
  }
  window.DOUGH_LOADED = function (state, clouds) {
    loaded[state] = {};
    for (const k in clouds) loaded[state][k] = decode(clouds[k]);
    if (state === stateSel.value) draw();
  };
  function load(state) {
    if (loaded[state] || !index[state]) return;
    const s = document.createElement("script");
    s.src = index[state].file;
    s.onerror = () => { info.textContent = "could not load " + index[state].file; };
    document.head.appendChild(s);
  }
  function current() { return (loaded[stateSel.value] || {})[stageSel.value]; }
  function draw() {
    const c = current(), meta = index[stateSel.value] || {};
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    if (!c) { info.textContent = loaded[stateSel.value] ? "no cloud" : "loading…"; canvas.dataset.rendered = "0"; return; }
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
    const review = meta.review ? ` — ${meta.review}${meta.reason ? ": " + meta.reason : ""}` : "";
    info.textContent = `${stateSel.value} ${stageSel.value}: ${n} of ${c.of} points shown${review}`;
  }
  function pickStage() { draw(); }
  function pickState() {
    const keep = stageSel.value;
    options(stageSel, (index[stateSel.value] || {}).stages || []);
    if (keep && [...stageSel.options].some(o => o.value === keep)) stageSel.value = keep;
    load(stateSel.value); draw();
  }
  options(stateSel, Object.keys(index));
  stateSel.onchange = pickState; stageSel.onchange = pickStage;
  canvas.onmousedown = e => { drag = [e.clientX, e.clientY]; };
  window.onmouseup = () => { drag = null; };
  canvas.onmousemove = e => {
    if (!drag) return;
    yaw += (e.clientX - drag[0]) * 0.01; pitch += (e.clientY - drag[1]) * 0.01; drag = [e.clientX, e.clientY]; draw();
  };
  canvas.onwheel = e => { e.preventDefault(); zoom *= e.deltaY < 0 ? 1.1 : 0.9; draw(); };
  pickState();
})();
"""
