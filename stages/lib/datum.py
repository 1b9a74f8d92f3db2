"""The platform datum: one camera's pose from its view of the platform alone (its top's
plane gives height and tilt; its outline, where the top gives way to the table, gives x, y
and yaw). Used by `calibrate`'s anchor platform. `params` is the calibrate stage's
parameter model (platform, depth_range, stride, min_points, min_outline_points,
max_correction_mm)."""

from typing import NamedTuple

import numpy as np

from doughbuild.stage import StageError
from stages.lib.depth import camera_kinds, transform
from stages.lib.icp import damped, normal_equations, rotation, step_transform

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


def outline_residuals(view: PlatformView, pose: np.ndarray, params):
    """Per outline sample: the midpoint of the pair's crossings, the outward normal of its side
    made to move with the crossing (a camera motion slides the crossing along its ray), and
    its signed distance from the side, corrected for the side wall, m."""
    crossing_top, direction = on_top(pose, view.ray_top, params.platform.top_z)
    crossing_table, direction_table = on_top(pose, view.ray_table, params.platform.top_z)
    mid, direction = (crossing_top + crossing_table) / 2, (direction + direction_table) / 2
    rows = np.arange(len(mid))
    normal = np.zeros_like(mid)
    normal[rows, view.axis] = view.sign
    across = direction[rows, view.axis] * view.sign  # < 0: the ray runs inwards, the wall is in view
    slope = across / np.abs(direction[:, 2])
    wall = np.where(across < 0, params.platform.height / 2 * slope, 0.0)
    center, half = np.asarray(params.platform.center), np.asarray(params.platform.size) / 2
    residual = (mid[rows, view.axis] - center[view.axis]) * view.sign - half[view.axis] + wall
    moving = normal.copy()
    moving[:, 2] -= across / direction[:, 2]
    return mid, moving, residual


def platform_equations(view: PlatformView, pose: np.ndarray, center: np.ndarray, params,
                       band: float) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Normal equations of the platform residuals at `pose` about `center` (the top's points
    off z = platform_z, the outline samples off their sides), samples off by more than half
    the step or `band` left out; and how many of each were used."""
    plane = transform(pose, view.plane)
    height = plane[:, 2] - params.platform.top_z
    on = np.abs(height) < params.platform.height / 2
    up = np.broadcast_to([0.0, 0.0, 1.0], plane[on].shape)
    jtj, jtb = normal_equations(plane[on], up, -height[on], center)
    mid, moving, residual = outline_residuals(view, pose, params)
    near = np.abs(residual) < band
    more = normal_equations(mid[near], moving[near], -residual[near], center)
    return jtj + more[0], jtb + more[1], int(on.sum()), int(near.sum())


def level(points: np.ndarray, params) -> np.ndarray:
    """The correction that lays the camera's view of the platform top (base frame, hand-eye
    pose) flat onto z = platform_z: a turn about the platform centre and a lift.

    The top is the commonest height well inside the outline (the block covers less of it);
    its plane is then fitted by trimmed least squares."""
    center, half = np.asarray(params.platform.center), np.asarray(params.platform.size) / 2
    window = params.max_correction_mm / 1000
    inner = np.all(np.abs(points[:, :2] - center) < half - LEVEL_MARGIN, axis=1)
    points = points[inner & (np.abs(points[:, 2] - params.platform.top_z) < window)]
    if len(points) < 50:
        return np.eye(4)
    counts, edges = np.histogram(points[:, 2], bins=max(1, int(np.ceil(2 * window / 0.001))),
                                 range=(params.platform.top_z - window, params.platform.top_z + window))
    mode = edges[np.argmax(counts)] + 0.0005
    design = np.column_stack([points[:, :2] - center, np.ones(len(points))])
    fit = np.abs(points[:, 2] - mode) < params.platform.height
    for _ in range(3):  # normal equations by einsum: no threaded BLAS sums, so bit-identical runs
        plane = np.linalg.solve(np.einsum("ni,nj->ij", design[fit], design[fit]),
                                np.einsum("ni,n->i", design[fit], points[fit, 2]))
        fit = np.abs(points[:, 2] - design @ plane) < params.platform.height / 2
    up = np.array([-plane[0], -plane[1], 1.0]) / np.hypot(np.hypot(plane[0], plane[1]), 1.0)
    axis = np.cross(up, [0.0, 0.0, 1.0])
    out = np.eye(4)
    out[:3, :3] = rotation(axis / max(np.linalg.norm(axis), 1e-15) * np.arcsin(min(np.linalg.norm(axis), 1.0)))
    pivot = np.array([*center, plane[2]])
    out[:3, 3] = np.array([*center, params.platform.top_z]) - out[:3, :3] @ pivot
    return out


def select_platform(depth: np.ndarray, rays: np.ndarray, points: np.ndarray, pose: np.ndarray,
                    params, band: float, corner: float) -> PlatformView:
    """The top's points and the outline's pixel pairs as the camera sees them at `pose`
    (`points`: the pixels' camera-frame points, 0 where `depth` is).

    A pair counts only where each pixel has the same label as its other neighbour along the
    pair's direction too, so a single pixel of depth noise makes no outline."""
    base = transform(pose, points)
    height = base[..., 2] - params.platform.top_z
    split = params.platform.height / 2
    label = np.zeros(depth.shape, np.int8)
    label[(depth > 0) & (np.abs(height) < split)] = TOP
    label[(depth > 0) & (height <= -split) & (height > -params.platform.height - split)] = TABLE
    center, half = np.asarray(params.platform.center), np.asarray(params.platform.size) / 2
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
    crossing_top, _ = on_top(pose, ray_top, params.platform.top_z)
    crossing_table, _ = on_top(pose, ray_table, params.platform.top_z)
    offset = (crossing_top + crossing_table)[:, :2] / 2 - center
    outside = np.abs(offset) - half
    axis = np.argmax(outside, axis=1)
    rows = np.arange(len(axis))
    spacing = float(np.median(np.linalg.norm(crossing_top - crossing_table, axis=1))) if len(axis) else 0.0
    keep = (np.abs(outside[rows, axis]) < max(band, 2 * spacing)) & (outside[rows, 1 - axis] < -corner)
    return PlatformView(points[plane & grid], ray_top[keep], ray_table[keep], axis[keep],
                        np.sign(offset[rows, axis])[keep])


def fit_platform(block: dict, camera: str, params) -> tuple[np.ndarray, PlatformView]:
    """The correction (base frame) that puts the camera's view of the platform where the
    platform is, from its view alone: levelled, then Gauss-Newton on the top's points and
    the outline's samples, selected afresh a few times as the pose improves."""
    prefix = f"cams/{camera}/"
    if prefix + "depth" not in block:
        raise StageError(
            f"calibrate: anchor platform needs depth images, and camera {camera!r} has none "
            f"(only {prefix}points); use anchor: mean, or list the camera under skip"
        )
    low, high = params.depth_range[camera_kinds(block)[camera]]
    depth = np.asarray(block[prefix + "depth"], dtype=np.float64)[:: params.stride, :: params.stride]
    depth = np.where((depth >= low) & (depth <= high), depth, 0.0)
    K = np.diag([1 / params.stride, 1 / params.stride, 1.0]) @ np.asarray(block[prefix + "K"], dtype=np.float64)
    rays = image_rays(depth.shape, K)
    points = rays * depth[..., None]
    pose = np.asarray(block[prefix + "pose"], dtype=np.float64)
    correction = level(transform(pose, points[depth > 0]), params)
    # Only the pixels whose rays cross the top near the platform can matter: crop to them.
    crossing, _ = on_top(correction @ pose, rays, params.platform.top_z)
    reach = np.asarray(params.platform.size) / 2 + SELECTIONS[0][0] + 0.01
    with np.errstate(invalid="ignore"):
        near = (depth > 0) & np.all(np.abs(crossing[..., :2] - np.asarray(params.platform.center)) < reach, axis=-1)
    if near.any():
        rows, cols = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
        window = slice(max(rows[0] - 2, 0), rows[-1] + 3), slice(max(cols[0] - 2, 0), cols[-1] + 3)
        depth, rays, points = depth[window], rays[window], points[window]
    center = np.array([*params.platform.center, params.platform.top_z])
    for band, corner in SELECTIONS:  # the selection keeps the samples near the outline
        view = select_platform(depth, rays, points, correction @ pose, params, band, corner)
        for _ in range(PLATFORM_STEPS):
            jtj, jtb, on_plane, on_outline = platform_equations(view, correction @ pose, center, params, np.inf)
            if on_plane < params.min_points or on_outline < params.min_outline_points:
                raise StageError(
                    f"calibrate: camera {camera!r} sees {on_plane} points of the platform top and {on_outline} of "
                    f"its outline, need ≥ {params.min_points} and ≥ {params.min_outline_points}; check platform "
                    "(top_z, height, center, size) against the block recording, use anchor: mean, "
                    "or list the camera under skip"
                )
            correction = step_transform(np.linalg.solve(damped(jtj), jtb), center) @ correction
    return correction, view


def platform_stats(view: PlatformView, pose: np.ndarray, params) -> dict:
    plane = transform(pose, view.plane)[:, 2] - params.platform.top_z
    _, _, outline = outline_residuals(view, pose, params)
    return {
        "platform_points": len(plane),
        "platform_rmse_mm": float(np.sqrt(np.mean(plane**2)) * 1000),
        "outline_points": len(outline),
        "outline_rmse_mm": float(np.sqrt(np.mean(outline**2)) * 1000),
    }
