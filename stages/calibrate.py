"""Fine-tune every camera's extrinsic by ICP on the session's block recording (thesis
4.1.1 "Calibration fine-tuning", fig. 4.1b). Hand-eye calibration leaves 5–8 mm errors;
the ICP corrections close the layered surfaces they cause.

Methods:
- reference_camera (the thesis): the static camera that agrees best with the others stays
  fixed and defines where the block is; each other camera is registered to it, then all
  are refined jointly, each against the merged cloud of all the others.
- block_mesh: the block's known mesh (z up, bottom face at z = 0: it stands on the
  platform as modelled) is placed by a yaw search and every camera is registered to the
  placed mesh; rounds of (re-place the mesh on the merged cloud, re-register every
  camera) refine jointly. The block's true shape replaces a camera's partial view as the
  target. What fixes the frame is the anchor:
  - platform (default): the platform, a raised square of known place and size (`platform`)
    whose top is the plane z = platform.top_z. On the simulated rig every camera, the wrist
    cameras too, sees all of it, and a camera's view of it alone fixes its pose: the
    top's plane gives height and tilt, the outline (where the top gives way to the table
    platform.height below) gives x, y and yaw. Each camera is first fitted to the
    platform, then to block and platform together, so no camera's error is shared out
    to the others, and the frame is the robot's own. On the demo rig this leaves about
    0.1 mm and 0.1° (at most 0.4 mm: a side seen parallel to a pixel row gives only its
    whole-pixel position).
  - reference or mean: the reference camera, or the cameras' mean, keeps its hand-eye
    pose; their average hand-eye error (about 3–5 mm at the platform) then remains.

ICP (`stages.lib.icp`) is a point-to-plane Gauss-Newton in numpy, for bit-identical
outputs; the platform datum is `stages.lib.datum`."""

import itertools
from typing import Literal, NamedTuple

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from doughbuild.stage import StageError, StageParams
from stages.lib.cloud import surface_spacing
from stages.lib.datum import SELECTIONS, PlatformView, fit_platform, platform_equations, platform_stats
from stages.lib.depth import DEPTH_RANGE, DEPTH_RANGE_HELP, camera_kinds, camera_points, check_kinds, first_per_voxel, transform
from stages.lib.icp import SCREEN_ITERATIONS, Registration, icp, normals, rotation, score
from stages.lib.platform import Platform


class CalibrateParams(StageParams):
    method: Literal["reference_camera", "block_mesh"] = Field(
        "reference_camera", description="reference_camera: the thesis method; block_mesh: register to the block's mesh"
    )
    reference: str | None = Field(
        None,
        description="reference camera for reference_camera; None: the static camera that agrees best with the others",
    )
    platform: Platform = Field(Platform(), description="the platform (pipeline.yaml shared.platform)")
    region_z: tuple[float, float] = Field(
        (-0.02, 0.1),
        description="where the block stands, over the platform square: from below the platform top (a "
        "miscalibrated camera sees it off its true height) to above the block but below the hovering gripper, m",
    )
    platform_weight: float = Field(
        1.0, gt=0, description="anchor platform: weight of a platform residual against a block residual"
    )
    min_outline_points: int = Field(
        100, ge=3, description="anchor platform: fail when a camera sees fewer samples of the platform's outline"
    )
    platform_margin: float = Field(
        0.004, gt=0, description="drop points within this height of each camera's fitted platform plane, or below it, m"
    )
    depth_range: dict[str, tuple[float, float]] = Field(DEPTH_RANGE, description=DEPTH_RANGE_HELP)
    stride: int = Field(1, ge=1, description="use every stride-th pixel in each image direction")
    voxel: float = Field(0.002, gt=0, description="ICP works on one point per voxel of this size, m")
    max_distances: list[float] = Field(
        [0.02, 0.01, 0.005], min_length=1, description="coarse-to-fine ICP correspondence cut-offs, m"
    )
    iterations: int = Field(30, ge=1, description="ICP iterations per cut-off")
    start_offset: float = Field(
        0.01, ge=0,
        description="first registration (but for anchor platform, which starts where the platform puts each "
        "camera): also start ICP shifted by ± this in x, y, z, m (27 starts); 0: one start",
    )
    joint_rounds: int = Field(3, ge=0, description="rounds of joint refinement at the finest cut-off")
    anchor: Literal["platform", "reference", "mean"] = Field(
        "platform",
        description="block_mesh: what fixes the frame: the platform's known top and outline, each camera's "
        "view of them; or the hand-eye pose of the reference camera, or of the cameras on average",
    )
    coarse_voxel: float = Field(0.005, gt=0, description="block_mesh: mesh sampling for placing the block, m")
    yaw_step_deg: float = Field(15.0, gt=0, le=90, description="block_mesh: yaw grid for placing the block, degrees")
    mesh_points: int = Field(5000, ge=100, description="block_mesh: points sampled on the block mesh")
    skip: list[str] = Field([], description="cameras left at their hand-eye pose (identity correction)")
    max_correction_mm: float = Field(
        30.0, gt=0, description="fail when a correction moves the platform centre further, mm"
    )
    max_correction_deg: float = Field(5.0, gt=0, description="fail when a correction turns a camera further, degrees")
    min_points: int = Field(
        200, ge=3, description="fail when a calibrated camera sees fewer block points (anchor platform: or points of "
        "the platform top)"
    )


def register(view: "View", target, target_normals, params: "CalibrateParams", spacing: float) -> Registration:
    """First registration of a view, from its hand-eye pose: ICP from a grid of starts.

    A block built of centimetre steps has ICP minima a step apart, and hand-eye errors
    reach a step, so starts shifted by ±start_offset in x, y and z are screened with the
    coarse, translation-only cut-offs, and the one that pairs the most points at the
    finest cut-off is refined."""
    offsets = [0.0] if params.start_offset == 0 else [0.0, -params.start_offset, params.start_offset]
    coarse, fine = params.max_distances[:-1] or params.max_distances, params.max_distances[-1]
    tree = cKDTree(target)
    best, best_key = None, None
    for shift in itertools.product(offsets, repeat=3):
        init = np.eye(4)
        init[:3, 3] = shift
        moved = icp(
            view.points, view.normals, target, target_normals, init, coarse, SCREEN_ITERATIONS, spacing, tree
        ).transform
        fit = score(tree, view.points, moved, fine)
        key = (fit.fitness, -(fit.rmse or np.inf))
        if best_key is None or key > best_key:
            best, best_key = moved, key
    return icp(view.points, view.normals, target, target_normals, best, [fine], params.iterations, spacing, tree)


class View(NamedTuple):
    """One camera's block points in the base frame at its hand-eye pose."""

    points: np.ndarray
    normals: np.ndarray  # unit, facing the camera, as the mesh's outward normals do where seen
    pose: np.ndarray

    def moved(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return transform(t, self.points), self.normals @ t[:3, :3].T


def above_platform(points: np.ndarray, platform_z: float, margin: float) -> np.ndarray:
    """The points clear of the platform, judged against the platform as this camera sees it.

    The platform is the one big plane in view; left in, it would dominate ICP, and a fixed
    height cut cannot remove it because each camera's error tilts and lifts it by several
    millimetres. So each camera's platform plane z = a·x + b·y + c is fitted by trimmed
    least squares to its points near platform_z, and points near or below it are dropped."""
    near = np.abs(points[:, 2] - platform_z) < 4 * margin
    if near.sum() < 50:
        return points[points[:, 2] > platform_z + margin]
    design = np.column_stack([points[:, :2], np.ones(len(points))])
    fit = near
    for _ in range(3):
        plane = np.linalg.lstsq(design[fit], points[fit, 2], rcond=None)[0]
        height = points[:, 2] - design @ plane
        fit = near & (np.abs(height) < margin / 2)
    return points[height > margin]


def block_views(block: dict, params: CalibrateParams, starts: dict[str, np.ndarray]) -> dict[str, View]:
    """Per camera: its block points (at its hand-eye pose moved by its start correction,
    cropped to the region, voxelised)."""
    kinds = camera_kinds(block)
    check_kinds(kinds, params.depth_range)
    unknown = [c for c in params.skip if c not in kinds]
    if unknown:
        raise StageError(f"skip names unknown cameras {unknown} (cameras: {list(kinds)})")
    views = {}
    for camera, kind in kinds.items():
        points, _, _ = camera_points(block, camera, params.depth_range[kind], params.stride)
        pose = starts.get(camera, np.eye(4)) @ np.asarray(block[f"cams/{camera}/pose"], dtype=np.float64)
        base = transform(pose, points)
        base = base[params.platform.box(*params.region_z).contains(base)]
        base = above_platform(base, params.platform.top_z, params.platform_margin)
        base = base[first_per_voxel(base, params.voxel)]
        if camera not in params.skip and len(base) < params.min_points:
            raise StageError(
                f"camera {camera!r} sees {len(base)} block points in the region, "
                f"need ≥ {params.min_points}; "
                "check platform and region_z, or list the camera under skip"
            )
        facing = normals(base, 3 * params.voxel)
        facing[np.einsum("ij,ij->i", facing, pose[:3, 3] - base) < 0] *= -1
        views[camera] = View(base, facing, pose)
    return views


def pick_reference(views: dict[str, View], kinds: dict[str, str], active: list[str], params: CalibrateParams) -> str:
    """The static camera whose block points lie closest to the other cameras' points."""
    if params.reference is not None:
        if params.reference not in active:
            raise StageError(f"reference {params.reference!r} is not a calibrated camera ({active})")
        return params.reference
    candidates = [c for c in active if kinds[c] == "static"] or active
    agreement = {}
    for camera in candidates:
        others = np.concatenate([views[o].points for o in active if o != camera])
        dist, _ = cKDTree(others).query(views[camera].points, distance_upper_bound=params.max_distances[0])
        # Mean over the overlap only, so a camera is judged by alignment, not by view size.
        close = dist[np.isfinite(dist)]
        agreement[camera] = float(close.mean()) if len(close) else float("inf")
    return min(candidates, key=lambda c: agreement[c])


def register_to_reference(views: dict[str, View], active: list[str], reference: str, params: CalibrateParams) -> dict:
    corrections = {c: np.eye(4) for c in active}

    def model(cameras: list[str]) -> tuple[np.ndarray, np.ndarray]:
        parts = [views[c].moved(corrections[c]) for c in cameras]
        return np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts])

    # Grow the model from the reference, adding next the camera that overlaps it most:
    # a camera facing the reference from the opposite side shares little more than the
    # top face with it, which pins too few degrees of freedom.
    placed, pending = [reference], [c for c in active if c != reference]
    while pending:
        points, point_normals = model(placed)
        tree = cKDTree(points)
        overlap = [score(tree, views[c].points, np.eye(4), params.max_distances[0]).fitness for c in pending]
        camera = pending.pop(int(np.argmax(overlap)))
        view = views[camera]
        corrections[camera] = register(view, points, point_normals, params, params.voxel).transform
        placed.append(camera)
    moving = [c for c in active if c != reference]
    for _ in range(params.joint_rounds):
        for camera in moving:
            points, point_normals = model([o for o in active if o != camera])
            view = views[camera]
            corrections[camera] = icp(
                view.points, view.normals, points, point_normals, corrections[camera],
                params.max_distances[-1:], params.iterations, params.voxel,
            ).transform
    # Score every camera, the reference included, against all the others.
    cutoff = params.max_distances[-1]
    return {
        c: score(cKDTree(model([o for o in active if o != c])[0]), views[c].points, corrections[c], cutoff)
        for c in active
    }


def sample_block_mesh(path: str, count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    import trimesh  # 0.5 s to import; see stages.lib.cloud.open3d

    try:
        mesh = trimesh.load(path, force="mesh")
    except (OSError, ValueError) as error:
        raise StageError(f"cannot read block mesh {path}: {error}") from error
    if len(mesh.faces) == 0:
        raise StageError(f"block mesh {path} has no faces")
    points, faces = trimesh.sample.sample_surface(mesh, count, seed=rng)
    return np.asarray(points, dtype=np.float64), np.asarray(mesh.face_normals[faces], dtype=np.float64)


def mean_transform(transforms: list[np.ndarray], center: np.ndarray) -> np.ndarray:
    """The rigid transform closest on average to `transforms` near `center`: the chordal
    mean rotation, and the mean of where they move the centre."""
    u, _, vt = np.linalg.svd(np.mean([t[:3, :3] for t in transforms], axis=0))
    turn = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    out = np.eye(4)
    out[:3, :3] = turn
    out[:3, 3] = np.mean([transform(t, center[None])[0] for t in transforms], axis=0) - turn @ center
    return out


def place_block(views: dict[str, View], active: list[str], mesh_points, mesh_normals, params: CalibrateParams,
                together: bool = False):
    """The block's pose (block frame -> base) from no prior but that it stands upright on
    the platform, as its mesh is modelled (z up, bottom face at z = 0).

    Each yaw on a grid is judged by how well every camera, free to move a little, fits
    the mesh placed so: the merged cloud is too blurred by the calibration errors to tell
    a small block's near-symmetric placements apart, but each single view is sharp.
    `together`: the views agree already (the platform has placed them), so the merged
    cloud is as sharp, and it is fitted as one, which is several times faster."""
    keep = first_per_voxel(mesh_points, params.coarse_voxel)
    coarse_points, coarse_normals = mesh_points[keep], mesh_normals[keep]
    coarse_spacing = surface_spacing(coarse_points)
    merged = np.concatenate([views[c].points for c in active])
    # The bottom face is hidden, so the cloud's centre sits above the block's origin.
    origin = np.array([*np.median(merged[:, :2], axis=0), params.platform.top_z])
    tree = cKDTree(coarse_points)
    # Screen with the views thinned to the mesh's coarse sampling: a placement is judged as
    # well, several times faster.
    thinned = {}
    for c in active:
        keep = first_per_voxel(views[c].points, params.coarse_voxel)
        thinned[c] = View(views[c].points[keep], views[c].normals[keep], views[c].pose)
    best, best_score = None, -1.0
    for yaw in np.radians(np.arange(0.0, 360.0, params.yaw_step_deg)):
        pose = np.eye(4)
        pose[:3, :3] = rotation(np.array([0.0, 0.0, yaw]))
        pose[:3, 3] = origin
        # Fit each view in the block's frame, so the mesh's kd-tree is built once.
        into_block = np.linalg.inv(pose)
        moved = [thinned[c].moved(into_block) for c in active]
        if together:
            moved = [(np.concatenate([p for p, _ in moved]), np.concatenate([n for _, n in moved]))]
        total = sum(
            icp(points, point_normals, coarse_points, coarse_normals, np.eye(4), params.max_distances,
                SCREEN_ITERATIONS, coarse_spacing, tree).fitness
            for points, point_normals in moved
        )
        if total > best_score:
            best, best_score = pose, total
    return best


def register_to_mesh(views: dict[str, View], active: list[str], reference: str, mesh_path: str,
                     params: CalibrateParams, rng, platform: dict[str, PlatformView]) -> tuple[dict, np.ndarray]:
    """Per-camera fits against the placed block mesh, and the block's pose (block frame -> base).

    Every camera is registered to the placed mesh on its own: against the complete shape
    each observed point has a counterpart, which pins a small block far better than
    another camera's partial view does. Each round re-places the mesh on the now sharper
    merged cloud, then re-registers the cameras. With anchor platform the views start where
    the platform puts each camera, and each camera is fitted to block and platform
    together (`platform`: its view of the platform); otherwise block and cameras are moved
    together so that the anchor (the reference camera, or the cameras on average) keeps
    its hand-eye pose."""
    mesh_points, mesh_normals = sample_block_mesh(mesh_path, params.mesh_points, rng)
    mesh_spacing = surface_spacing(mesh_points)
    center = np.array([*params.platform.center, params.platform.top_z])
    corrections = {c: np.eye(4) for c in active}

    def merged() -> tuple[np.ndarray, np.ndarray]:
        parts = [views[c].moved(corrections[c]) for c in active]
        return np.concatenate([p for p, _ in parts]), np.concatenate([n for _, n in parts])

    def prior(camera: str):
        if camera not in platform:
            return None
        band = max(SELECTIONS[-1][0], params.max_distances[-1])
        return lambda current, about: tuple(
            params.platform_weight * m
            for m in platform_equations(platform[camera], current @ views[camera].pose, about, params, band)[:2]
        )

    block_pose = place_block(views, active, mesh_points, mesh_normals, params, together=params.anchor == "platform")
    fits = {}
    for round_index in range(params.joint_rounds + 1):
        distances = params.max_distances if round_index == 0 else params.max_distances[-1:]
        if round_index > 0 or params.anchor == "platform":
            to_mesh = icp(*merged(), mesh_points, mesh_normals, np.linalg.inv(block_pose), distances,
                          params.iterations, mesh_spacing).transform
            block_pose = np.linalg.inv(to_mesh)
        placed = transform(block_pose, mesh_points), mesh_normals @ block_pose[:3, :3].T
        for camera in active:
            view = views[camera]
            if params.anchor == "platform":
                fits[camera] = icp(view.points, view.normals, *placed, corrections[camera], params.max_distances[-1:],
                                   params.iterations, mesh_spacing, prior=prior(camera))
            elif round_index == 0:
                fits[camera] = register(view, *placed, params, mesh_spacing)
            else:
                fits[camera] = icp(view.points, view.normals, *placed, corrections[camera], distances,
                                   params.iterations, mesh_spacing)
        if params.anchor != "platform":
            anchor = fits[reference].transform if params.anchor == "reference" else mean_transform(
                [fits[c].transform for c in active], center)
            shift = np.linalg.inv(anchor)
            block_pose = shift @ block_pose
            fits = {c: fit._replace(transform=shift @ fit.transform) for c, fit in fits.items()}
        corrections = {c: fits[c].transform for c in active}
    return fits, block_pose


def angle_deg(t: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(t[:3, :3]) - 1) / 2, -1.0, 1.0))))


def calibrate(block: dict, block_mesh: list[str], params: CalibrateParams, seed: int = 0) -> dict:
    kinds = camera_kinds(block)
    attrs = {"method": params.method, "cameras": list(kinds)}
    if params.method == "block_mesh" and not block_mesh:
        raise StageError("method block_mesh needs the block's mesh as source block_mesh[0]")
    check_kinds(kinds, params.depth_range)
    platform, starts = {}, {}
    if params.method == "block_mesh" and params.anchor == "platform":
        for camera in kinds:
            if camera not in params.skip:
                starts[camera], platform[camera] = fit_platform(block, camera, params)
    views = block_views(block, params, starts)
    active = [c for c in views if c not in params.skip]
    attrs["reference"] = pick_reference(views, kinds, active, params)
    if params.method == "reference_camera":
        fits = register_to_reference(views, active, attrs["reference"], params)
    else:
        fits, block_pose = register_to_mesh(
            views, active, attrs["reference"], block_mesh[0], params, np.random.default_rng(seed), platform
        )
        attrs["block_pose"] = block_pose.tolist()
    fits = {c: fit._replace(transform=fit.transform @ starts.get(c, np.eye(4))) for c, fit in fits.items()}
    # Corrections are reported at the platform centre: a rotation about the far-away base
    # origin would otherwise read as a large translation.
    center = np.array([*params.platform.center, sum(params.region_z) / 2])
    corrections, corrections_cam, refined, per_camera = [], [], [], {}
    for camera, (points, _, _) in views.items():
        pose = np.asarray(block[f"cams/{camera}/pose"], dtype=np.float64)
        fit = fits.get(camera, Registration(np.eye(4), None, None))
        corrections.append(fit.transform)
        corrections_cam.append(np.linalg.inv(pose) @ fit.transform @ pose)
        refined.append(fit.transform @ pose)
        per_camera[camera] = {
            "correction_mm": float(np.linalg.norm(transform(fit.transform, center[None])[0] - center) * 1000),
            "correction_deg": angle_deg(fit.transform),
            "fitness": fit.fitness,
            "rmse_mm": None if fit.rmse is None else fit.rmse * 1000,
            "points": len(points),
            "skipped": camera in params.skip,
        }
        if camera in platform:
            per_camera[camera].update(platform_stats(platform[camera], fit.transform @ pose, params))
    # Hand-eye calibration is off by millimetres; a far larger correction is ICP locked
    # onto something else, and merging with it would layer every state's cloud.
    implausible = {
        c: (round(v["correction_mm"], 1), round(v["correction_deg"], 2))
        for c, v in per_camera.items()
        if v["correction_mm"] > params.max_correction_mm or v["correction_deg"] > params.max_correction_deg
    }
    if implausible:
        raise StageError(
            f"implausible corrections (mm, degrees) {implausible}, limits {params.max_correction_mm:g} mm, "
            f"{params.max_correction_deg:g}°; check platform and region_z against the block recording, "
            "or list the camera under skip"
        )
    attrs.update(per_camera=per_camera, points_in=sum(len(v.points) for v in views.values()),
                 points_out=sum(len(views[c].points) for c in active))
    return {
        "corrections": np.stack(corrections),
        "corrections_cam": np.stack(corrections_cam),
        "refined_poses": np.stack(refined),
        "attrs": attrs,
    }
