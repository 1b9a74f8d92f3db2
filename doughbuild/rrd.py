"""An episode as a Rerun recording (`doughbuild inspect EPISODE --rerun FILE.rrd`), written
with the `rerun-sdk` package (imported only here, and only when called).

Like `inspect`, it knows array conventions and declared views, never a stage by name; the
entity paths carry the pipeline's stage names:

- `states/{stage}`: per state, every `cloud` and `cameras` view stage's `points` as
  `Points3D` (with its `colors`), a `mesh` view's `vertices`/`faces` as a shaded `Mesh3D`;
  a `cameras` view with `without: [S]` also gives `states/{stage}_without_{S}` (the stage
  re-run without S, e.g. the hand-eye merge). A state a stage has no artifact for is
  cleared, so the viewer never shows another state's cloud in its place.
- `cameras/before_{S}/{camera}` and `cameras/after_{S}/{camera}`: per state, each camera's
  pose (`Transform3D`) and frustum (`Pinhole`, from `K` and the image size), before and
  after the calibration stage S that the `cameras` view leaves out. The poses are the
  `cams/<camera>/pose` arrays (base <- optical frame) of the `cameras` stage's other
  inputs; S's artifact gives `corrections_cam` (C, 4, 4), in the order of its attrs
  `cameras`, applied in the camera frame (pose @ correction).
- `gripper` (the TCP frame) with `gripper/open` and `gripper/closed` (`Cylinders3D`): at
  state k the fingers of grasp k (the one that turns state k into k+1), from the `width`
  view's `actions` (TCP xyz, TCP x axis, TCP y axis = closing axis, width before, min
  width) and a gripper description (`finger_radius`, `finger_z_range`), at
  y = ±(width/2 + radius). Without a gripper description the fingers are left out.
- `{stage}/width_mm`: the `width` view's finger-width trace as a scalar series.
- `{stage}/skew_ms/{camera}`: a `skew` view's per-camera frame skew, per state.

Timelines: `state` (a sequence: the state number) and `time` (seconds since the
episode's first robot state; each state is placed at its key-frame time)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from .inspect import STATE_VIEWS, _without, state_names
from .partitions import state_sort_key
from .store import Store

APPLICATION = "doughbuild"


def _rr():
    import rerun as rr

    return rr


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals of a triangle mesh (unit length; zero where undefined)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = np.zeros_like(v)
    if len(f):
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        for j in range(3):
            np.add.at(n, f[:, j], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(length > 0, length, 1)).astype(np.float32)


def finger_geometry(action: np.ndarray, gripper: dict) -> dict:
    """The TCP frame (translation, rotation) and both fingers' cylinders, in the TCP frame,
    at the action's width before the grasp (open) and its minimum (closed)."""
    a = np.asarray(action, dtype=np.float64)
    x, y = a[3:6], a[6:9]
    z = np.cross(x, y)
    rot = np.stack([x, y, z], axis=1)
    r = float(gripper.get("finger_radius", 0.009))
    z0, z1 = (float(v) for v in gripper.get("finger_z_range", (-0.045, 0.010)))
    out = {"translation": a[:3], "rotation": rot, "radius": r, "length": abs(z1 - z0)}
    for name, w in (("open", a[9]), ("closed", a[10])):
        off = float(w) / 2 + r
        out[name] = np.array([[0.0, off, (z0 + z1) / 2], [0.0, -off, (z0 + z1) / 2]])
    return out


def write_rrd(store: Store, episode: str, views: dict, inputs: dict[str, dict[str, str]],
              levels: dict[str, str], session: str | None, path: Path | None = None, spawn: bool = False,
              states: list[str] | None = None, functions: dict | None = None, gripper: dict | None = None,
              progress: Callable[[str], None] | None = None) -> dict:
    """Write one episode's recording to `path` (and/or a spawned viewer). views: stage -> its
    ViewSpec, in pipeline order; inputs: stage -> its wired inputs; levels: stage -> its
    partition level; functions: StageFunction of each `without` stage; gripper: the finger
    description or None. Returns {entity path: points (or vertices) logged, summed}, plus
    "notes": what was left out and why."""
    rr = _rr()
    functions = functions or {}
    tick = progress or (lambda _: None)
    counts: dict[str, int] = {}
    notes: list[str] = []

    def part_of(stage: str, state: str | None) -> str | None:
        level = levels.get(stage)
        return {"state": f"{episode}/{state}" if state is not None else None, "episode": episode,
                "session": session, "dataset": "all"}.get(level)

    def count(entity: str, n: int) -> None:
        counts[entity] = counts.get(entity, 0) + int(n)

    rec = rr.RecordingStream(APPLICATION, recording_id=f"{episode}")
    sinks = []
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(path)))
    if spawn:
        rr.spawn(connect=False, recording=rec)
        sinks.append(rr.GrpcSink())
    rec.set_sinks(*sinks)
    rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # --- the episode: the finger-width trace and the key frames ---------------------------
    width_stage = next((st for st, v in views.items() if v.kind == "width"), None)
    kf = store.read_current(width_stage, part_of(width_stage, None)) if width_stage else None
    t0, state_times, actions = 0.0, None, None
    if kf is not None:
        wt = np.asarray(kf["width_t"], dtype=np.float64)
        t0 = float(wt[0]) if len(wt) else 0.0
        state_times = np.asarray(kf.get("times", []), dtype=np.float64)
        actions = np.asarray(kf["actions"]) if "actions" in kf else None
        entity = f"{width_stage}/width_mm"
        rec.log(entity, rr.SeriesLines(names="finger width (mm)"), static=True)
        rec.send_columns(entity, indexes=[rr.TimeColumn("time", duration=wt - t0)],
                         columns=rr.Scalars.columns(scalars=np.asarray(kf["width"], dtype=np.float64) * 1000))
        count(entity, len(wt))
    elif width_stage:
        notes.append(f"no {width_stage} artifact: no width trace, key-frame times or fingers")

    # --- per state --------------------------------------------------------------------------
    all_states = state_names({p.split("/", 1)[1] for (_, p) in store.refs if p.startswith(episode + "/")})
    shown_states = states or all_states
    panels = [st for st, v in views.items() if v.kind in STATE_VIEWS]
    camera_stage = next((st for st in panels if views[st].kind == "cameras"), None)
    calib_stage = None
    if camera_stage and views[camera_stage].without:
        calib_stage = next((s for s in views[camera_stage].without if s in views and views[s].kind == "calibration"),
                           views[camera_stage].without[0])
    corrections, calib_cams = None, []
    if calib_stage:
        cal = store.read_current(calib_stage, part_of(calib_stage, None))
        if cal is not None and "corrections_cam" in cal:
            corrections = np.asarray(cal["corrections_cam"], dtype=np.float64)
            calib_cams = list((cal.get("attrs") or {}).get("cameras", []))
        else:
            notes.append(f"no {calib_stage} artifact with corrections_cam: camera poses after it left out")
    rig_inputs = [up.split("#")[0] for arg, up in (inputs.get(camera_stage, {}) if camera_stage else {}).items()
                  if "." not in up and up.split("#")[0] not in (views[camera_stage].without if camera_stage else [])]
    skew_stages = [st for st, v in views.items() if v.kind == "skew"]
    if gripper is None and actions is not None:
        notes.append("no gripper description (a dataset stage's params.gripper): fingers left out")
    cleared: set[str] = set()

    def log(entity: str, archetype) -> None:
        rec.log(entity, archetype)
        cleared.discard(entity)

    def clear(entity: str) -> None:
        if entity not in cleared:  # one Clear per gap, not one per state
            rec.log(entity, rr.Clear(recursive=True))
            cleared.add(entity)

    for i, st in enumerate(shown_states):
        seq = int(st) if st.isdigit() else i
        rec.set_time("state", sequence=seq)
        k = int(st) if st.isdigit() else None
        if state_times is not None and k is not None and k < len(state_times):
            rec.set_time("time", duration=float(state_times[k] - t0))
        part = f"{episode}/{st}"
        for stage in panels:
            view = views[stage]
            if view.without:
                ref = store.refs.get((stage, part))
                params = store.tables.get(ref.params) if ref else None
                try:
                    art = _without(store, stage, part, functions.get(stage), inputs.get(stage, {}), params,
                                   view.without)
                except Exception as e:  # a re-run for review only: say so and go on
                    art = None
                    notes.append(f"{part} {stage} without {', '.join(view.without)}: {type(e).__name__}: {e}")
                entity = f"states/{stage}_without_{'_'.join(view.without)}"
                if art is not None and "points" in art:
                    log(entity, _points(rr, art))
                    count(entity, len(art["points"]))
                else:
                    clear(entity)
            art = store.read_current(stage, part)
            entity = f"states/{stage}"
            if art is not None and "vertices" in art and "faces" in art:
                v = np.asarray(art["vertices"], dtype=np.float32)
                f = np.asarray(art["faces"], dtype=np.uint32).reshape(-1, 3)
                log(entity, rr.Mesh3D(vertex_positions=v, triangle_indices=f, vertex_normals=vertex_normals(v, f),
                                      albedo_factor=[0.35, 0.65, 0.35, 1.0]))
                count(entity, len(v))
            elif art is not None and "points" in art:
                log(entity, _points(rr, art))
                count(entity, len(art["points"]))
            else:
                clear(entity)
        _log_cameras(rr, store, rig_inputs, part_of, st, calib_stage, corrections, calib_cams, log, clear, count)
        for stage in skew_stages:
            ref = store.refs.get((stage, part))
            if ref is None or ref.status != "ok":
                continue
            for cam, v in sorted(store.provenance(stage, ref.key).get("metrics", {}).get("skew", {}).items()):
                rec.log(f"{stage}/skew_ms/{cam}", rr.Scalars(float(v) * 1000))
                count(f"{stage}/skew_ms/{cam}", 1)
        if gripper is not None and actions is not None:
            if k is not None and k < len(actions):
                g = finger_geometry(actions[k], gripper)
                log("gripper", rr.Transform3D(translation=g["translation"], mat3x3=g["rotation"]))
                for name, color in (("open", [200, 200, 200, 160]), ("closed", [90, 90, 220, 255])):
                    log(f"gripper/{name}", rr.Cylinders3D(centers=g[name], lengths=[g["length"]] * 2,
                                                          radii=[g["radius"]] * 2, colors=[color] * 2))
                    count(f"gripper/{name}", 2)
            else:
                clear("gripper")
        tick(st)
    rec.flush()
    rec.disconnect()  # closes the file sink: the footer is written, the file is complete
    return {"entities": counts, "notes": notes, "states": shown_states}


def _points(rr, art: dict):
    pts = np.asarray(art["points"], dtype=np.float32).reshape(-1, 3)
    colors = art.get("colors")
    if colors is not None and len(colors) == len(pts):
        return rr.Points3D(pts, colors=np.asarray(colors, dtype=np.uint8), radii=0.0008)
    return rr.Points3D(pts, colors=[40, 125, 40], radii=0.0008)


def _log_cameras(rr, store: Store, rig_inputs: list[str], part_of, st: str, calib_stage: str | None,
                 corrections, calib_cams: list[str], log, clear, count) -> None:
    """Each camera's pose and frustum before and after the calibration stage, at this state."""
    rig = None
    for up in rig_inputs:
        art = store.read_current(up, part_of(up, st))
        if art is not None and any(k.startswith("cams/") and k.endswith("/pose") for k in art):
            rig = art
            break
    before = f"cameras/before_{calib_stage}" if calib_stage else "cameras/poses"
    after = f"cameras/after_{calib_stage}" if calib_stage else None
    if rig is None:
        clear("cameras")
        return
    cams = sorted({k.split("/")[1] for k in rig if k.startswith("cams/") and k.endswith("/pose")}, key=state_sort_key)
    for cam in cams:
        pose = np.asarray(rig[f"cams/{cam}/pose"], dtype=np.float64)
        poses = [(before, pose, [230, 120, 30])]
        if after and corrections is not None and cam in calib_cams:
            poses.append((after, pose @ corrections[calib_cams.index(cam)], [30, 120, 230]))
        K = rig.get(f"cams/{cam}/K")
        image = rig.get(f"cams/{cam}/color", rig.get(f"cams/{cam}/depth"))
        for root, p, color in poses:
            entity = f"{root}/{cam}"
            log(entity, rr.Transform3D(translation=p[:3, 3], mat3x3=p[:3, :3]))
            if K is not None and image is not None:
                h, w = np.asarray(image).shape[:2]
                log(entity, rr.Pinhole(image_from_camera=np.asarray(K, dtype=np.float64), resolution=[w, h],
                                       camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.05, color=color))
            count(entity, 1)
