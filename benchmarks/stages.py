"""Per-state cost of each geometry stage against the bare library calls it wraps.

    python benchmarks/stages.py [--repeat 5]

The state: a synthetic six-camera RGB-D frame (four static 640x480 cameras and two wrist
cameras around a green dough on a white platform, ray cast), run through merge ... fps_volume
as the pipeline chains them. Each stage is timed against the same work done by bare
library calls (numpy / OpenCV / Open3D / fpsample / point_cloud_utils) on the same
input; the ratio target is ≤ 1.15. Where a stage does more than its library call by
design (mesh validates the mesh against the cloud), the extra work is named. Times are
the fastest of --repeat runs, stage and bare alternating, on this machine."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import fpsample
import numpy as np
import open3d as o3d
import point_cloud_utils as pcu
import trimesh
from scipy import ndimage

# first: this file's own name would otherwise shadow the stages package
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import timings  # noqa: E402
from stages.lib.camera import deproject  # noqa: E402
from stages.lib.cloud import disk, grid_cells, surface_spacing  # noqa: E402
from stages.crop import CropParams, crop  # noqa: E402
from stages.floor import FloorParams, floor  # noqa: E402
from stages.fps import FpsParams, fps_shell, fps_volume  # noqa: E402
from stages.hsv_mask import HsvParams, hsv_mask  # noqa: E402
from stages.inside_sample import InsideParams, inside_sample  # noqa: E402
from stages.merge import MergeParams, merge  # noqa: E402
from stages.mesh import MeshParams, mesh  # noqa: E402
from stages.outliers import OutlierParams, outliers  # noqa: E402
from stages.refine import RefineParams, refine  # noqa: E402

CENTER = np.array([0.5, 0.0, 0.003])
SHAPE = (480, 640)
K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])


def look_at(eye, target) -> np.ndarray:
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0, 0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0, 0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    pose[:3, 3] = eye
    return pose


def synthetic_state(rng) -> dict:
    """An ingest artifact: a dome of dough (8 x 6 x 2.5 cm) on the platform, six cameras."""
    dough = trimesh.creation.icosphere(4, radius=1.0)
    dough.vertices[:, 2] = np.maximum(dough.vertices[:, 2], 0.0)  # flat bottom, as dough sits
    dough.apply_scale([0.04, 0.03, 0.025])
    dough.apply_translation(CENTER)
    platform = trimesh.creation.box((0.15, 0.15, 0.003))
    platform.apply_translation(CENTER - [0, 0, 0.0015])
    scene = o3d.t.geometry.RaycastingScene()
    for m in (dough, platform):
        scene.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
    elevation = np.radians(35)
    eyes = [CENTER + 0.4 * np.array([np.cos(a) * np.cos(elevation), np.sin(a) * np.cos(elevation), np.sin(elevation)])
            for a in np.radians([45, 135, 225, 315])]
    eyes += [CENTER + [0.03, 0.05, 0.25], CENTER + [-0.03, -0.05, 0.25]]
    cameras = [f"cam{i + 1}" for i in range(6)]
    art = {"attrs": {"cameras": cameras, "kinds": ["static"] * 4 + ["wrist"] * 2}}
    v, u = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1).reshape(-1, 3)
    for camera, eye in zip(cameras, eyes):
        pose = look_at(eye, CENTER)
        rays = np.hstack([np.broadcast_to(eye, rays_cam.shape), rays_cam @ pose[:3, :3].T]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t, geometry = hit["t_hit"].numpy().reshape(SHAPE), hit["geometry_ids"].numpy().reshape(SHAPE)
        depth = np.where(np.isfinite(t), t + rng.normal(0, 0.0005, SHAPE), 0).astype(np.float32)
        color = np.where((geometry == 0)[..., None], [40, 170, 60], [235, 235, 230]).astype(np.uint8)
        art.update({f"cams/{camera}/depth": depth, f"cams/{camera}/color": color,
                    f"cams/{camera}/K": K, f"cams/{camera}/pose": pose})
    return art


def timed(stage, bare, repeat: int) -> tuple[float, float, object]:
    """Fastest seconds of stage and of bare, run alternately: on a shared machine the
    fastest run is the one least disturbed by other work, and alternating gives both
    the same chances."""
    stage_run, bare_run = timings(repeat, stage, bare)
    return stage_run.best, bare_run.best, stage_run.result


# The bare library calls each stage wraps, on the stage's own input.

def bare_merge(art):
    parts = []
    for camera, kind in zip(art["attrs"]["cameras"], art["attrs"]["kinds"]):
        low, high = MergeParams().depth_range[kind]
        depth = art[f"cams/{camera}/depth"]
        depth = np.where((depth >= low) & (depth <= high), depth, 0)
        points, colors = deproject(depth, art[f"cams/{camera}/K"], art[f"cams/{camera}/color"])
        pose = art[f"cams/{camera}/pose"]
        parts.append((points @ pose[:3, :3].T + pose[:3, 3], colors))
    return np.concatenate([p for p, _ in parts]).astype(np.float32), np.concatenate([c for _, c in parts])


def bare_crop(cloud, box: CropParams):
    keep = box.platform.box(box.z_min, box.z_max).contains(cloud["points"])
    return cloud["points"][keep], cloud["colors"][keep], cloud["camera"][keep]


def bare_hsv(cloud, p: HsvParams):
    hsv = cv2.cvtColor(cloud["colors"][None], cv2.COLOR_RGB2HSV)
    keep = cv2.inRange(hsv, np.array(p.low), np.array(p.high))[0] > 0
    return cloud["points"][keep], cloud["colors"][keep], cloud["camera"][keep]


def bare_outliers(cloud, p: OutlierParams):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud["points"].astype(np.float64)))
    _, kept = pcd.remove_statistical_outlier(nb_neighbors=p.nb_neighbors, std_ratio=p.std_ratio)
    return cloud["points"][kept]


def bare_fps(cloud, n=1024):
    return cloud["points"][fpsample.bucket_fps_kdline_sampling(cloud["points"], n, h=7, start_idx=0)]


def bare_floor(cloud, p: FloorParams):
    xy = cloud["points"][:, :2].astype(np.float64)
    step = surface_spacing(cloud["points"].astype(np.float64))
    pad = (np.ceil(step / p.resolution) + 2) * p.resolution
    origin = xy.min(axis=0) - pad
    grid = np.zeros(tuple(np.ceil((xy.max(axis=0) + pad - origin) / p.resolution).astype(int)), bool)
    ij = grid_cells(xy, origin, p.resolution)
    grid[ij[:, 0], ij[:, 1]] = True
    return ndimage.binary_closing(grid, structure=disk(step / p.resolution))


def bare_mesh(cloud, p: MeshParams):
    """Normals turned towards each point's camera (floor points down), then Poisson."""
    points = cloud["points"].astype(np.float64)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(p.normal_neighbors))
    camera = cloud["camera"].astype(np.int64)
    view = np.where((camera >= 0)[:, None], cloud["viewpoints"][np.maximum(camera, 0)] - points, [0.0, 0.0, -1.0])
    normals = np.asarray(pcd.normals)
    pcd.normals = o3d.utility.Vector3dVector(normals * np.sign(np.einsum("ij,ij->i", normals, view))[:, None])
    return o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=p.poisson_depth, n_threads=1)


def bare_inside(m, p: InsideParams):
    v, f = m["vertices"].astype(np.float64), m["faces"].astype(np.int64)
    low, high = v.min(axis=0), v.max(axis=0)
    samples = low + np.random.default_rng(0).random((p.n_samples, 3)) * (high - low)
    return samples[pcu.triangle_soup_fast_winding_number(v, f, samples) > p.threshold]


def bare_refine(cloud, fl):
    xy = cloud["points"][:, :2].astype(np.float64)
    ij = grid_cells(xy, fl["footprint_origin"], float(fl["footprint_resolution"]))
    ok = np.all((ij >= 0) & (ij < fl["footprint"].shape), axis=1)
    keep = np.zeros(len(ij), bool)
    keep[ok] = fl["footprint"][ij[ok, 0], ij[ok, 1]]
    return cloud["points"][keep]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=5)
    r = parser.parse_args().repeat
    art = synthetic_state(np.random.default_rng(0))
    box, hsv, out_p = CropParams(), HsvParams(), OutlierParams()
    floor_p, mesh_p, inside_p = FloorParams(), MeshParams(), InsideParams()
    rows = []

    def row(name, stage, bare, note=""):
        t_stage, t_bare, result = timed(stage, bare, r)
        rows.append((name, t_stage, t_bare, note, result["attrs"]))
        return result

    merged = row("merge", lambda: merge(art, MergeParams()), lambda: bare_merge(art))
    cropped = row("crop", lambda: crop(merged, box), lambda: bare_crop(merged, box))
    masked = row("hsv_mask", lambda: hsv_mask(cropped, hsv), lambda: bare_hsv(cropped, hsv))
    clean = row("outliers", lambda: outliers(masked, out_p), lambda: bare_outliers(masked, out_p))
    row("fps_shell", lambda: fps_shell(clean, FpsParams()), lambda: bare_fps(clean))
    # As pipeline.yaml chains them: the floor and mesh work on the 4096-point fps_mesh.
    dense_shell = row("fps_mesh", lambda: fps_shell(clean, FpsParams(n_points=4096)), lambda: bare_fps(clean, 4096))
    floored = row("floor", lambda: floor(dense_shell, floor_p), lambda: bare_floor(dense_shell, floor_p),
                  "+ the floor lattice, the inset")
    surface = row("mesh", lambda: mesh(floored, mesh_p, seed=1), lambda: bare_mesh(floored, mesh_p),
                  "+ validation (cloud<->mesh distances, edges, volume), normals' neighbour vote")
    dense = row("inside_sample", lambda: inside_sample(surface, inside_p, seed=2),
                lambda: bare_inside(surface, inside_p))
    refined = row("refine", lambda: refine(dense, floored, RefineParams()), lambda: bare_refine(dense, floored))
    row("fps_volume", lambda: fps_volume(refined, FpsParams()), lambda: bare_fps(refined))

    print(f"one state, fastest of {r} runs; points in -> out")
    print(f"{'stage':14s} {'stage ms':>9s} {'bare ms':>9s} {'ratio':>6s}  {'points':>17s}")
    for name, t_stage, t_bare, note, attrs in rows:
        points = f"{attrs['points_in']} -> {attrs['points_out']}"
        print(f"{name:14s} {t_stage * 1000:9.1f} {t_bare * 1000:9.1f} {t_stage / t_bare:6.2f}  {points:>17s}  {note}")
    total_stage, total_bare = sum(x[1] for x in rows), sum(x[2] for x in rows)
    print(f"{'whole state':14s} {total_stage * 1000:9.1f} {total_bare * 1000:9.1f} {total_stage / total_bare:6.2f}")


if __name__ == "__main__":
    main()
