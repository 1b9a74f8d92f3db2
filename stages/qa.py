"""qa: automatic quality flags for one episode. Flags never stop the build; they show in
`doughbuild status`, the HTML report and the published attributes.

Checks (thesis 7.1.3: a human had to look at every mesh; these point at the ones to look at):
  volume     Play-Doh is incompressible: every state's mesh volume should match the
             episode's other states within `volume_tolerance`: the deviation from its
             prior where the mesh stage reports one (`prior_deviation`, from the
             `volume_prior` the mesh choice used), else from the episode's median.
             The attrs carry the episode's drift, max/min - 1 of its volumes
  retention  a step kept fewer than `min_points` points
  calibration  a camera's ICP RMSE or correction above a limit (the session's calibrate)
  skew       a camera frame further than `max_skew` from its key-frame time
  mesh       the mesh disagrees with its input cloud (95th-percentile distance), or failed
  failed     a state that failed at some stage (with the stage's message)
All inputs are read as attrs only (`STAGE#attrs` in pipeline.yaml): no arrays are loaded.
`mesh` and `retention` are required; `calibrate` and `ingest` are optional: a rig without a
calibration stage (or without per-camera frames, like a merged-cloud `pointcloud` source)
leaves them unwired, and those checks are simply not run.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from doughbuild.stage import StageParams


class QaParams(StageParams):
    volume_tolerance: float = Field(
        0.03, gt=0, description="Allowed |V / prior - 1| per state (prior: the mesh's, else the episode median).")
    min_points: int = Field(500, ge=0, description="Flag a step that keeps fewer points than this.")
    max_calibration_rmse_mm: float = Field(2.0, gt=0, description="Flag a camera whose ICP RMSE is above this.")
    max_correction_mm: float = Field(20.0, gt=0, description="Flag a camera whose calibrate correction exceeds this.")
    max_skew: float = Field(0.17, gt=0, description="Flag a camera frame further than this from its key frame (s).")
    max_mesh_distance_mm: float = Field(3.0, gt=0, description="Flag a mesh whose cloud-to-mesh p95 exceeds this.")


def _state(part: str) -> str:
    return part.split("/", 1)[1]


def qa(mesh: dict, retention: dict, excluded: dict, params: QaParams, partition: dict,
       ingest: dict | None = None, calibrate: dict | None = None) -> dict:
    flags: list[dict] = []

    def flag(target, kind, detail):
        flags.append({"target": target, "kind": kind, "detail": detail})

    vols = {p: a["attrs"]["volume_m3"] for p, a in mesh.items() if "volume_m3" in a["attrs"]}
    if vols:
        med = float(np.median(list(vols.values())))
        for p, v in sorted(vols.items()):
            prior = mesh[p]["attrs"].get("prior_m3")
            if prior:
                dev, against = v / prior - 1, f"the median of the episode's other states, {prior * 1e6:.1f} cm³"
            else:
                dev, against = (v / med - 1 if med > 0 else 0.0), f"the episode median {med * 1e6:.1f} cm³"
            if abs(dev) > params.volume_tolerance:
                flag(p, "volume", f"mesh volume {v * 1e6:.1f} cm³ is {dev * 100:+.1f} % from {against} "
                                  f"(tolerance ±{params.volume_tolerance * 100:g} %)")
    for p, a in sorted(mesh.items()):
        d = a["attrs"].get("cloud_to_mesh_p95_mm")
        if d is not None and d > params.max_mesh_distance_mm:
            flag(p, "mesh", f"cloud-to-mesh p95 {d:.2f} mm > {params.max_mesh_distance_mm} mm")
    for p, a in sorted(retention.items()):
        n = a["attrs"].get("points_out")
        if n is not None and n < params.min_points:
            flag(p, "retention", f"kept {n} of {a['attrs'].get('points_in', '?')} points (< {params.min_points})")
    for p, a in sorted((ingest or {}).items()):
        for cam, s in sorted(a["attrs"].get("skew", {}).items()):
            if abs(s) > params.max_skew:
                flag(p, "skew", f"{cam} frame {s * 1000:+.0f} ms from the key frame (> {params.max_skew * 1000:.0f} ms)")
    if calibrate is not None:
        for cam, c in sorted(calibrate["attrs"].get("per_camera", {}).items()):
            if c.get("rmse_mm") is not None and c["rmse_mm"] > params.max_calibration_rmse_mm:
                flag(partition["session"], "calibration", f"{cam} ICP RMSE {c['rmse_mm']:.2f} mm "
                                                          f"> {params.max_calibration_rmse_mm} mm")
            if c.get("correction_mm", 0) > params.max_correction_mm:
                flag(partition["session"], "calibration", f"{cam} correction {c['correction_mm']:.1f} mm "
                                                          f"> {params.max_correction_mm} mm")
    failed: dict[str, str] = {}
    for parts in excluded.values():  # a failed state is missing from every input: flag it once
        for p, why in parts.items():
            failed.setdefault(p, why)
    for p, why in sorted(failed.items()):
        flag(p, "failed", why)
    states = sorted(vols, key=lambda p: int(_state(p)) if _state(p).isdigit() else 0)
    # Which checks ran: no calibration flag without a calibrate input means "not checked".
    checks = ["volume", "mesh", "retention", "failed"] + ["skew"] * (ingest is not None) + \
        ["calibration"] * (calibrate is not None)
    return {"volume_m3": np.array([vols[p] for p in states], dtype=np.float64),
            "volume_states": np.array(states, dtype="U64"),
            "attrs": {"flags": flags, "n_flags": len(flags),
                      "volume_drift": float(max(vols.values()) / min(vols.values()) - 1) if vols else None,
                      "kinds": sorted({f["kind"] for f in flags}), "checks": sorted(checks)}}
