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
  - platform (default): the platform, a raised square of known place and size (region)
    whose top is the plane z = platform_z. On the simulated rig every camera, the wrist
    cameras too, sees all of it, and a camera's view of it alone fixes its pose: the
    top's plane gives height and tilt, the outline (where the top gives way to the table
    platform_height below) gives x, y and yaw. Each camera is first fitted to the
    platform, then to block and platform together, so no camera's error is shared out
    to the others, and the frame is the robot's own. On the demo rig this leaves about
    0.1 mm and 0.1° (at most 0.4 mm: a side seen parallel to a pixel row gives only its
    whole-pixel position).
  - reference or mean: the reference camera, or the cameras' mean, keeps its hand-eye
    pose; their average hand-eye error (about 3–5 mm at the platform) then remains.

ICP is a point-to-plane Gauss-Newton in numpy on scipy's kd-tree rather than Open3D's:
Open3D sums its normal equations across OpenMP threads in completion order, so its
results can differ in the last bits from run to run, and outputs must be bit-identical."""

import itertools
from typing import Literal, NamedTuple

import numpy as np
from pydantic import Field
from scipy.spatial import cKDTree

from stages.cloud import StageParams, o3d_cloud, open3d, surface_spacing
from stages.crop import Box
from stages.errors import StageError
from stages.merge import DEPTH_RANGE, DEPTH_RANGE_HELP, camera_kinds, camera_points, check_kinds, first_per_voxel
from stages.merge import transform


class CalibrateParams(StageParams):
    method: Literal["reference_camera", "block_mesh"] = Field(
        "reference_camera", description="reference_camera: the thesis method; block_mesh: register to the block's mesh"
    )
    reference: str | None = Field(
        None,
        description="reference camera for reference_camera; None: the static camera that agrees best with the others",
    )
    region: Box = Field(
        Box(z_min=-0.02, z_max=0.1),
        description="where the block stands: the platform square (anchor platform: its outline, exactly), from "
        "below the platform (a miscalibrated camera sees it off its true height) to above the block but below "
        "the hovering gripper",
    )
    platform_z: float = Field(
        0.003, description="height of the platform top, m, where each camera's platform plane is sought"
    )
    platform_height: float = Field(
        0.003, gt=0, description="anchor platform: how far the platform top stands above the table around it, m"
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


COMPATIBLE = np.cos(np.radians(30))  # |cos| of the largest angle between paired normals
MAX_TURN = np.radians(0.5)  # largest rotation of one ICP iteration
SCREEN_ITERATIONS = 10  # ICP iterations per cut-off when screening starts or placements


class Registration(NamedTuple):
    transform: np.ndarray
    fitness: float
    rmse: float


def rotation(omega: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation by |omega| radians about omega."""
    angle = np.linalg.norm(omega)
    if angle < 1e-15:
        return np.eye(3)
    k = omega / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def damped(jtj: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """Normal equations with a little Tikhonov damping, scaled per block (rotation, translation).

    Views that overlap only on a plane leave in-plane motion unconstrained; undamped,
    noise then drives huge steps along those directions instead of none."""
    out = jtj.copy()
    out[:3, :3] += damping * np.trace(jtj[:3, :3]) / 3 * np.eye(3)
    out[3:, 3:] += damping * np.trace(jtj[3:, 3:]) / 3 * np.eye(3)
    return out


def icp(source, source_normals, target, target_normals, init, distances, iterations, spacing,
        tree=None, prior=None) -> Registration:
    """Point-to-plane ICP of source onto target, coarse to fine over the distance cut-offs.

    The coarse cut-offs solve for translation only: at the block, a camera's small turn
    error shows as a shift, and letting wrong early pairs turn the view can lock it into
    a minimum degrees away; the finest cut-off solves for all six degrees of freedom.

    Views overlap only partly, and two kinds of pair bias the fit there, so both are
    dropped: pairs whose normals differ by more than 30° (a wall point matched to the
    other view's top face), and pairs whose offset along the surface exceeds the target's
    point spacing, or half the cut-off while that is larger (a point beyond the edge of
    the other view, pulled towards that edge). `tree`, the target's kd-tree, saves
    rebuilding it for repeated registrations to one target. `prior(current, center)`
    returns more normal equations (J'J, J'b about `center`) to add at every iteration:
    the platform's constraints on the same camera."""
    tree = cKDTree(target) if tree is None else tree
    current = init.copy()
    for cutoff in distances:
        for _ in range(iterations):
            moved = transform(current, source)
            dist, idx = tree.query(moved, distance_upper_bound=cutoff)
            hit = np.flatnonzero(np.isfinite(dist))
            turned = source_normals[hit] @ current[:3, :3].T
            hit = hit[np.abs(np.einsum("ij,ij->i", turned, target_normals[idx[hit]])) > COMPATIBLE]
            along = np.einsum("ij,ij->i", target[idx[hit]] - moved[hit], target_normals[idx[hit]])
            hit = hit[dist[hit] ** 2 - along**2 < max(spacing, cutoff / 2) ** 2]
            if len(hit) < 6:
                break
            p, q, n = moved[hit], target[idx[hit]], target_normals[idx[hit]]
            # Linearise about the source centroid: rotations about a far origin (the robot
            # base) would couple with translation and condition the 6x6 system badly.
            center = p.mean(axis=0)
            jtj, jtb = normal_equations(p, n, np.einsum("ij,ij->i", q - p, n), center)
            if prior is not None:
                more = prior(current, center)
                jtj, jtb = jtj + more[0], jtb + more[1]
            jtj = damped(jtj)
            x = np.zeros(6)
            if cutoff == distances[-1]:
                x = np.linalg.solve(jtj, jtb)
            else:
                x[3:] = np.linalg.solve(jtj[3:, 3:], jtb[3:])
            # A trust region: wrong pairs early on can ask for a big turn that no later
            # iteration undoes; small steps let the pairs improve first.
            turn, shift = np.linalg.norm(x[:3]), np.linalg.norm(x[3:])
            x *= min(1.0, MAX_TURN / max(turn, 1e-15), cutoff / 2 / max(shift, 1e-15))
            current = step_transform(x, center) @ current
            if np.linalg.norm(x) < 1e-7:  # 0.1 µm, 0.1 µrad
                break
    return score(tree, source, current, distances[-1])


def normal_equations(points, normals, b, center) -> tuple[np.ndarray, np.ndarray]:
    """J'J and J'b of point-to-plane residuals: moving `points` by a small turn omega about
    `center` and a shift t changes their distance along `normals` by (p - c) x n . omega +
    n . t, which should equal b."""
    a = np.hstack([np.cross(points - center, normals), normals])
    return np.einsum("ni,nj->ij", a, a), np.einsum("ni,n->i", a, b)


def step_transform(x: np.ndarray, center: np.ndarray) -> np.ndarray:
    """The rigid transform of a Gauss-Newton step: turn x[:3] about `center`, shift x[3:]."""
    step = np.eye(4)
    step[:3, :3] = rotation(x[:3])
    step[:3, 3] = center + x[3:] - step[:3, :3] @ center
    return step


def score(tree: cKDTree, source: np.ndarray, t: np.ndarray, cutoff: float) -> Registration:
    """Fitness (share of source points with a target point within cutoff) and their RMSE."""
    dist, _ = tree.query(transform(t, source), distance_upper_bound=cutoff)
    hit = np.isfinite(dist)
    rmse = float(np.sqrt(np.mean(dist[hit] ** 2))) if hit.any() else None
    return Registration(t, float(hit.mean()), rmse)


def normals(points: np.ndarray, radius: float) -> np.ndarray:
    pcd = o3d_cloud(points)
    pcd.estimate_normals(open3d().geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=30))
    return np.asarray(pcd.normals)


# The platform datum (anchor platform). A camera's pixels are labelled by their height
# above the platform top as the camera sees it: on the top, or down on the table (or the
# side wall between). A pair of neighbouring pixels, one on the top and one on the table,
# straddles the outline: where the two pixels' rays cross the top's plane, the outline lies
# between, so the midpoint of the crossings samples it without bias, whatever the depth
# noise (depth only labels the pixels). Where the camera faces a side of the platform it
# also sees the side wall, and the wall pixels higher than half the step are labelled top:
# that moves the observed outline towards the camera by half the step times the cotangent
# of the ray's slope across the side, which is taken off (on the demo rig's static cameras
# it would leave about 0.5 mm).
#
# (band, corner) per selection of the platform's pixels: samples this far off the outline,
# and this near a corner (which side?), are left out; wide while the hand-eye error may
# still put the outline far off, then tight. Each selection is followed by a few
# Gauss-Newton steps on it.
SELECTIONS = ((0.03, 0.03), (0.03, 0.03), (0.005, 0.004), (0.005, 0.004))
PLATFORM_STEPS = 3
PLANE_POINTS = 4000  # about this many points of the top, taken on a pixel grid, fit its plane
PLANE_MARGIN = 0.008  # m: top points used for the plane lie this far inside the outline
LEVEL_MARGIN = 0.02  # m: the first levelling uses points this far inside, whatever the xy error
TOP, TABLE = 1, 2  # pixel labels


class PlatformView(NamedTuple):
    """One camera's view of the platform, in its optical frame: points on the top clear of
    its edges, and the rays (z = 1) of pixel pairs straddling the outline, `ray_top` seeing
    the top and `ray_table` the table; each pair's outline side is x (axis 0) or y (axis 1)
    = centre + sign * half size."""

    plane: np.ndarray
    ray_top: np.ndarray
    ray_table: np.ndarray
    axis: np.ndarray
    sign: np.ndarray


def image_rays(shape: tuple[int, int], K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame rays through the pixel centres, scaled to z = 1."""
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]]
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(shape)], axis=-1)


def on_top(pose: np.ndarray, rays: np.ndarray, top: float) -> tuple[np.ndarray, np.ndarray]:
    """Where camera-frame rays cross the plane z = top (base frame), and their base-frame directions."""
    directions = rays @ pose[:3, :3].T
    with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to the plane never cross it
        reach = (top - pose[2, 3]) / directions[..., 2]
    reach[~(reach > 0)] = np.nan  # nor do rays that point away from it
    return pose[:3, 3] + directions * reach[..., None], directions


def outline_residuals(view: PlatformView, pose: np.ndarray, params: "CalibrateParams"):
    """Per outline sample: the midpoint of the pair's crossings, the outward normal of its side
    made to move with the crossing (a camera motion slides the crossing along its ray), and
    its signed distance from the side, corrected for the side wall, m."""
    crossing_top, direction = on_top(pose, view.ray_top, params.platform_z)
    crossing_table, direction_table = on_top(pose, view.ray_table, params.platform_z)
    mid, direction = (crossing_top + crossing_table) / 2, (direction + direction_table) / 2
    rows = np.arange(len(mid))
    normal = np.zeros_like(mid)
    normal[rows, view.axis] = view.sign
    across = direction[rows, view.axis] * view.sign  # < 0: the ray runs inwards, the wall is in view
    slope = across / np.abs(direction[:, 2])
    wall = np.where(across < 0, params.platform_height / 2 * slope, 0.0)
    center, half = np.asarray(params.region.center), np.asarray(params.region.size) / 2
    residual = (mid[rows, view.axis] - center[view.axis]) * view.sign - half[view.axis] + wall
    moving = normal.copy()
    moving[:, 2] -= across / direction[:, 2]
    return mid, moving, residual


def platform_equations(view: PlatformView, pose: np.ndarray, center: np.ndarray, params: "CalibrateParams",
                       band: float) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Normal equations of the platform residuals at `pose` about `center` (the top's points
    off z = platform_z, the outline samples off their sides), samples off by more than half
    the step or `band` left out; and how many of each were used."""
    plane = transform(pose, view.plane)
    height = plane[:, 2] - params.platform_z
    on = np.abs(height) < params.platform_height / 2
    up = np.broadcast_to([0.0, 0.0, 1.0], plane[on].shape)
    jtj, jtb = normal_equations(plane[on], up, -height[on], center)
    mid, moving, residual = outline_residuals(view, pose, params)
    near = np.abs(residual) < band
    more = normal_equations(mid[near], moving[near], -residual[near], center)
    return jtj + more[0], jtb + more[1], int(on.sum()), int(near.sum())


def level(points: np.ndarray, params: "CalibrateParams") -> np.ndarray:
    """The correction that lays the camera's view of the platform top (base frame, hand-eye
    pose) flat onto z = platform_z: a turn about the platform centre and a lift.

    The top is the commonest height well inside the outline (the block covers less of it);
    its plane is then fitted by trimmed least squares."""
    center, half = np.asarray(params.region.center), np.asarray(params.region.size) / 2
    window = params.max_correction_mm / 1000
    inner = np.all(np.abs(points[:, :2] - center) < half - LEVEL_MARGIN, axis=1)
    points = points[inner & (np.abs(points[:, 2] - params.platform_z) < window)]
    if len(points) < 50:
        return np.eye(4)
    counts, edges = np.histogram(points[:, 2], bins=max(1, int(np.ceil(2 * window / 0.001))),
                                 range=(params.platform_z - window, params.platform_z + window))
    mode = edges[np.argmax(counts)] + 0.0005
    design = np.column_stack([points[:, :2] - center, np.ones(len(points))])
    fit = np.abs(points[:, 2] - mode) < params.platform_height
    for _ in range(3):  # normal equations by einsum: no threaded BLAS sums, so bit-identical runs
        plane = np.linalg.solve(np.einsum("ni,nj->ij", design[fit], design[fit]),
                                np.einsum("ni,n->i", design[fit], points[fit, 2]))
        fit = np.abs(points[:, 2] - design @ plane) < params.platform_height / 2
    up = np.array([-plane[0], -plane[1], 1.0]) / np.hypot(np.hypot(plane[0], plane[1]), 1.0)
    axis = np.cross(up, [0.0, 0.0, 1.0])
    out = np.eye(4)
    out[:3, :3] = rotation(axis / max(np.linalg.norm(axis), 1e-15) * np.arcsin(min(np.linalg.norm(axis), 1.0)))
    pivot = np.array([*center, plane[2]])
    out[:3, 3] = np.array([*center, params.platform_z]) - out[:3, :3] @ pivot
    return out


def select_platform(depth: np.ndarray, rays: np.ndarray, points: np.ndarray, pose: np.ndarray,
                    params: "CalibrateParams", band: float, corner: float) -> PlatformView:
    """The top's points and the outline's pixel pairs as the camera sees them at `pose`
    (`points`: the pixels' camera-frame points, 0 where `depth` is).

    A pair counts only where each pixel has the same label as its other neighbour along the
    pair's direction too, so a single pixel of depth noise makes no outline."""
    base = transform(pose, points)
    height = base[..., 2] - params.platform_z
    split = params.platform_height / 2
    label = np.zeros(depth.shape, np.int8)
    label[(depth > 0) & (np.abs(height) < split)] = TOP
    label[(depth > 0) & (height <= -split) & (height > -params.platform_height - split)] = TABLE
    center, half = np.asarray(params.region.center), np.asarray(params.region.size) / 2
    plane = (label == TOP) & np.all(np.abs(base[..., :2] - center) < half - PLANE_MARGIN, axis=-1)
    grid = np.zeros(depth.shape, bool)
    stride = max(1, int(np.sqrt(plane.sum() / PLANE_POINTS)))
    grid[::stride, ::stride] = True
    tops, tables = [], []
    # Pixel i (a), its neighbour i + 1 (b), and their other neighbours i - 1 and i + 2, along
    # rows, then along columns.
    runs = [slice(1, -2), slice(2, -1), slice(0, -3), slice(3, None)]
    for a, b, before, after in ([(slice(None), run) for run in runs], [(run, slice(None)) for run in runs]):
        steady = (label[before] == label[a]) & (label[after] == label[b])
        for up, down in ((a, b), (b, a)):
            pair = steady & (label[up] == TOP) & (label[down] == TABLE)
            tops.append(rays[up][pair])
            tables.append(rays[down][pair])
    ray_top, ray_table = np.concatenate(tops), np.concatenate(tables)
    crossing_top, _ = on_top(pose, ray_top, params.platform_z)
    crossing_table, _ = on_top(pose, ray_table, params.platform_z)
    offset = (crossing_top + crossing_table)[:, :2] / 2 - center
    outside = np.abs(offset) - half
    axis = np.argmax(outside, axis=1)
    rows = np.arange(len(axis))
    spacing = float(np.median(np.linalg.norm(crossing_top - crossing_table, axis=1))) if len(axis) else 0.0
    keep = (np.abs(outside[rows, axis]) < max(band, 2 * spacing)) & (outside[rows, 1 - axis] < -corner)
    return PlatformView(points[plane & grid], ray_top[keep], ray_table[keep], axis[keep],
                        np.sign(offset[rows, axis])[keep])


def fit_platform(block: dict, camera: str, params: "CalibrateParams") -> tuple[np.ndarray, PlatformView]:
    """The correction (base frame) that puts the camera's view of the platform where the
    platform is, from its view alone: levelled, then Gauss-Newton on the top's points and
    the outline's samples, selected afresh a few times as the pose improves."""
    prefix = f"cams/{camera}/"
    if prefix + "depth" not in block:
        raise StageError(
            f"calibrate: anchor platform needs depth images, and camera {camera!r} has none "
            f"(only {prefix}points); use anchor: mean, or list the camera under skip"
        )
    low, high = params.depth_range[camera_kinds(block, "calibrate")[camera]]
    depth = np.asarray(block[prefix + "depth"], dtype=np.float64)[:: params.stride, :: params.stride]
    depth = np.where((depth >= low) & (depth <= high), depth, 0.0)
    K = np.diag([1 / params.stride, 1 / params.stride, 1.0]) @ np.asarray(block[prefix + "K"], dtype=np.float64)
    rays = image_rays(depth.shape, K)
    points = rays * depth[..., None]
    pose = np.asarray(block[prefix + "pose"], dtype=np.float64)
    correction = level(transform(pose, points[depth > 0]), params)
    # Only the pixels whose rays cross the top near the platform can matter: crop to them.
    crossing, _ = on_top(correction @ pose, rays, params.platform_z)
    reach = np.asarray(params.region.size) / 2 + SELECTIONS[0][0] + 0.01
    with np.errstate(invalid="ignore"):
        near = (depth > 0) & np.all(np.abs(crossing[..., :2] - np.asarray(params.region.center)) < reach, axis=-1)
    if near.any():
        rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
        window = slice(max(rows[0] - 2, 0), rows[-1] + 3), slice(max(cols[0] - 2, 0), cols[-1] + 3)
        depth, rays, points = depth[window], rays[window], points[window]
    center = np.array([*params.region.center, params.platform_z])
    for band, corner in SELECTIONS:  # the selection keeps the samples near the outline
        view = select_platform(depth, rays, points, correction @ pose, params, band, corner)
        for _ in range(PLATFORM_STEPS):
            jtj, jtb, on_plane, on_outline = platform_equations(view, correction @ pose, center, params, np.inf)
            if on_plane < params.min_points or on_outline < params.min_outline_points:
                raise StageError(
                    f"calibrate: camera {camera!r} sees {on_plane} points of the platform top and {on_outline} of "
                    f"its outline, need ≥ {params.min_points} and ≥ {params.min_outline_points}; check platform_z, "
                    "platform_height and region (centre, size) against the block recording, use anchor: mean, "
                    "or list the camera under skip"
                )
            correction = step_transform(np.linalg.solve(damped(jtj), jtb), center) @ correction
    return correction, view


def platform_stats(view: PlatformView, pose: np.ndarray, params: "CalibrateParams") -> dict:
    plane = transform(pose, view.plane)[:, 2] - params.platform_z
    _, _, outline = outline_residuals(view, pose, params)
    return {
        "platform_points": len(plane),
        "platform_rmse_mm": float(np.sqrt(np.mean(plane**2)) * 1000),
        "outline_points": len(outline),
        "outline_rmse_mm": float(np.sqrt(np.mean(outline**2)) * 1000),
    }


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
    kinds = camera_kinds(block, "calibrate")
    check_kinds(kinds, params.depth_range, "calibrate")
    unknown = [c for c in params.skip if c not in kinds]
    if unknown:
        raise StageError(f"calibrate: skip names unknown cameras {unknown} (cameras: {list(kinds)})")
    views = {}
    for camera, kind in kinds.items():
        points, _, _ = camera_points(block, camera, params.depth_range[kind], params.stride, "calibrate")
        pose = starts.get(camera, np.eye(4)) @ np.asarray(block[f"cams/{camera}/pose"], dtype=np.float64)
        base = transform(pose, points)
        base = base[params.region.contains(base)]
        base = above_platform(base, params.platform_z, params.platform_margin)
        base = base[first_per_voxel(base, params.voxel)]
        if camera not in params.skip and len(base) < params.min_points:
            raise StageError(
                f"calibrate: camera {camera!r} sees {len(base)} block points in the region, "
                f"need ≥ {params.min_points}; "
                "check region, or list the camera under skip"
            )
        facing = normals(base, 3 * params.voxel)
        facing[np.einsum("ij,ij->i", facing, pose[:3, 3] - base) < 0] *= -1
        views[camera] = View(base, facing, pose)
    return views


def pick_reference(views: dict[str, View], kinds: dict[str, str], active: list[str], params: CalibrateParams) -> str:
    """The static camera whose block points lie closest to the other cameras' points."""
    if params.reference is not None:
        if params.reference not in active:
            raise StageError(f"calibrate: reference {params.reference!r} is not a calibrated camera ({active})")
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
    import trimesh  # 0.5 s to import; see stages.cloud.open3d

    try:
        mesh = trimesh.load(path, force="mesh")
    except (OSError, ValueError) as error:
        raise StageError(f"calibrate: cannot read block mesh {path}: {error}") from error
    if len(mesh.faces) == 0:
        raise StageError(f"calibrate: block mesh {path} has no faces")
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
    origin = np.array([*np.median(merged[:, :2], axis=0), params.platform_z])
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
    center = np.array([*params.region.center, params.platform_z])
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
    kinds = camera_kinds(block, "calibrate")
    attrs = {"method": params.method, "cameras": list(kinds)}
    if params.method == "block_mesh" and not block_mesh:
        raise StageError("calibrate: method block_mesh needs the block's mesh as source block_mesh[0]")
    check_kinds(kinds, params.depth_range, "calibrate")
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
    center = np.array([*params.region.center, (params.region.z_min + params.region.z_max) / 2])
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
            f"calibrate: implausible corrections (mm, degrees) {implausible}, limits {params.max_correction_mm:g} mm, "
            f"{params.max_correction_deg:g}°; check region and platform_z against the block recording, "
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
