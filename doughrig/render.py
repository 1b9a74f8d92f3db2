"""Ray-cast RGB-D frames with Open3D's ``RaycastingScene``.

A frame is cast into two scenes: the world (table, platform, rod, floor and the
dough or the calibration block; rebuilt only when the dough changes) and the
robot at that instant (hand, fingers, arm; a few hundred triangles, cast only
inside its projected bounding box).  The nearer hit wins.  Ray casting is the
expensive part, so callers cache ``Hits`` where nothing moved (see recording).

Colour is Lambert shading of per-material albedo under one directional light
plus ambient; the dough gets a faint procedural texture.  Depth is the hit's z in
the optical frame (rays are scaled to z = 1), so it is aligned to colour by
construction.  ``noise`` then makes both look like a RealSense."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .cameras import Camera
from .noise import CameraNoise, NoiseModel, noisy_colour, noisy_depth
from .scene import MATERIALS, Mesh, merge

MATERIAL_NAMES = tuple(MATERIALS)
LIGHT = (np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])).astype(np.float32)
AMBIENT, DIFFUSE = 0.45, 0.55
BACKGROUND = np.array([0.15, 0.15, 0.17])  # rays that hit nothing
# Albedo per material index; the last row serves misses (material -1, normal 0,
# so shade = AMBIENT) and is scaled to come out as BACKGROUND.
ALBEDO = np.array([MATERIALS[m] for m in MATERIAL_NAMES] + [BACKGROUND / AMBIENT], np.float32)
DOUGH = MATERIAL_NAMES.index("dough")


@dataclass(frozen=True)
class Hits:
    """Per-pixel first hits, row-major: ray parameter (= depth), material index, normal."""

    t: np.ndarray  # (N,) float32, inf on a miss
    material: np.ndarray  # (N,) int, -1 on a miss
    normal: np.ndarray  # (N, 3) float32

    @staticmethod
    def misses(n: int) -> "Hits":
        return Hits(np.full(n, np.inf, np.float32), np.full(n, -1), np.zeros((n, 3), np.float32))

    def nearest(self, other: "Hits") -> "Hits":
        near = other.t < self.t
        return Hits(np.where(near, other.t, self.t), np.where(near, other.material, self.material),
                    np.where(near[:, None], other.normal, self.normal))


class Scene:
    """Triangle meshes with one material each, ready for ray casting.  A material
    may come as several pieces; ``pieces`` keeps their vertices for screen bounds."""

    def __init__(self, meshes: dict[str, Mesh | list[Mesh]]):
        self._scene = o3d.t.geometry.RaycastingScene()
        self._material = {}
        self.pieces = []
        for material, parts in meshes.items():
            parts = parts if isinstance(parts, list) else [parts]
            mesh = merge(parts)
            gid = self._scene.add_triangles(
                o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
            )
            self._material[gid] = MATERIAL_NAMES.index(material)
            self.pieces += [p.vertices for p in parts]
        self._lookup = np.full(max(self._material) + 2, -1)  # the last slot catches INVALID_ID
        for gid, m in self._material.items():
            self._lookup[gid] = m

    def cast(self, rays: np.ndarray) -> Hits:
        hit = self._scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))
        gid = np.minimum(hit["geometry_ids"].numpy().astype(np.int64), len(self._lookup) - 1)
        return Hits(hit["t_hit"].numpy(), self._lookup[gid], hit["primitive_normals"].numpy())


def camera_rays(camera: Camera, T_base_cam: np.ndarray) -> np.ndarray:
    """(H*W, 6) float32 rays (origin, direction with camera-frame z = 1) in panda_link0."""
    R, origin = T_base_cam[:3, :3].astype(np.float32), T_base_cam[:3, 3].astype(np.float32)
    # einsum, not @: OpenBLAS threading makes (N, 3) @ (3, 3) slow on busy machines.
    dirs = np.einsum("ij,kj->ik", camera.ray_directions, R)
    return np.hstack([np.broadcast_to(origin, dirs.shape), dirs])


def cast_in_view(scene: Scene, camera: Camera, T_base_cam: np.ndarray, rays: np.ndarray) -> Hits:
    """Cast only the rays inside the image bounding boxes of ``scene``'s pieces
    (a piece reaching behind the camera takes the whole image)."""
    T_cam_base = np.linalg.inv(T_base_cam)
    mask = np.zeros((camera.height, camera.width), bool)
    for vertices in scene.pieces:
        p = np.einsum("ij,kj->ik", vertices, T_cam_base[:3, :3]) + T_cam_base[:3, 3]
        if (p[:, 2] <= 1e-3).any():
            mask[:] = True
            break
        u = camera.K[0, 0] * p[:, 0] / p[:, 2] + camera.K[0, 2]
        v = camera.K[1, 1] * p[:, 1] / p[:, 2] + camera.K[1, 2]
        u0, u1 = np.clip([int(np.floor(u.min())), int(np.ceil(u.max())) + 1], 0, camera.width)
        v0, v1 = np.clip([int(np.floor(v.min())), int(np.ceil(v.max())) + 1], 0, camera.height)
        mask[v0:v1, u0:u1] = True
    hits = Hits.misses(len(rays))
    index = np.flatnonzero(mask)
    if len(index):
        part = scene.cast(rays[index])
        hits.t[index], hits.material[index], hits.normal[index] = part.t, part.material, part.normal
    return hits


def image(camera: Camera, rays: np.ndarray, hits: Hits, model: NoiseModel, cam_noise: CameraNoise, rng):
    """Shade and add sensor noise: (rgb8 (H, W, 3), depth 16UC1 mm (H, W))."""
    dirs = rays[:, 3:]
    hit = hits.material >= 0
    cos_view = np.abs(np.einsum("ij,ij->i", hits.normal, dirs)) / camera.ray_lengths
    shade = AMBIENT + DIFFUSE * np.abs(np.einsum("ij,j->i", hits.normal, LIGHT))
    colour = ALBEDO[hits.material] * shade[:, None]
    dough = np.flatnonzero(hits.material == DOUGH)
    colour[dough] *= _dough_texture(rays[dough, :3] + hits.t[dough, None] * dirs[dough])[:, None]

    shape = (camera.height, camera.width)
    z = np.where(hit, hits.t, 0.0).reshape(shape)
    depth = noisy_depth(model, camera.kind, camera.depth_range, z, cos_view.reshape(shape), rng)
    rgb = noisy_colour(model, cam_noise, colour.reshape(*shape, 3), rng)
    return rgb, depth


def _dough_texture(points: np.ndarray) -> np.ndarray:
    """Brightness factor ~1 +- 6 %: fixed in space, streaky like kneaded Play-Doh."""
    p = points * 1000  # mm
    a = np.einsum("ij,j->i", p, np.array([0.9, 0.5, 0.7], np.float32))
    b = np.einsum("ij,j->i", p, np.array([-0.4, 1.3, 0.6], np.float32))
    return 1 + 0.03 * np.sin(a) + 0.03 * np.sin(b + 1.0)
