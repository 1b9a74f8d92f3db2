"""Ray-cast RGB-D frames with Open3D's ``RaycastingScene``.

A frame is rendered from two scenes: the world (table, platform, rod, floor and
the dough or the calibration block; rebuilt only when the dough changes) and the
robot at that instant (hand, fingers, arm; a few hundred triangles).  The nearer
hit wins.  Colour is Lambert shading of per-material albedo under one directional
light plus ambient; the dough gets a faint procedural texture.  Depth is the hit's
z in the optical frame (rays are scaled to z = 1), so it is aligned to colour by
construction.  ``noise`` then makes both look like a RealSense."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from .cameras import Camera
from .noise import CameraNoise, NoiseModel, noisy_colour, noisy_depth
from .scene import MATERIALS, Mesh

MATERIAL_NAMES = tuple(MATERIALS)
ALBEDO = np.array([MATERIALS[m] for m in MATERIAL_NAMES], np.float32)
LIGHT = np.array([-0.3, 0.2, 1.0]) / np.linalg.norm([-0.3, 0.2, 1.0])
AMBIENT, DIFFUSE = 0.45, 0.55
BACKGROUND = np.array([0.15, 0.15, 0.17])  # rays that hit nothing


class Scene:
    """Triangle meshes with one material each, ready for ray casting."""

    def __init__(self, meshes: dict[str, Mesh]):
        self._scene = o3d.t.geometry.RaycastingScene()
        ids = []
        for material, mesh in meshes.items():
            gid = self._scene.add_triangles(
                o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
            )
            ids.append((gid, MATERIAL_NAMES.index(material)))
        self._material = np.full(max(g for g, _ in ids) + 1, -1)
        for gid, m in ids:
            self._material[gid] = m

    def cast(self, rays: np.ndarray):
        """-> (t (N,) inf on a miss, material index (N,) -1 on a miss, normals (N, 3))."""
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        material = np.where(np.isfinite(t), self._material[np.minimum(gid, len(self._material) - 1)], -1)
        return t, material, hit["primitive_normals"].numpy()


def render(
    camera: Camera, T_base_cam: np.ndarray, scenes: list[Scene], model: NoiseModel, cam_noise: CameraNoise, rng
) -> tuple[np.ndarray, np.ndarray]:
    """One noisy frame: (rgb8 (H, W, 3), depth 16UC1 mm (H, W))."""
    R, origin = T_base_cam[:3, :3].astype(np.float32), T_base_cam[:3, 3].astype(np.float32)
    # einsum, not @: OpenBLAS threading makes (N, 3) @ (3, 3) slow on busy machines.
    dirs = np.einsum("ij,kj->ik", camera.ray_directions, R)
    rays = np.hstack([np.broadcast_to(origin, dirs.shape), dirs])

    t, material, normal = scenes[0].cast(rays)
    for scene in scenes[1:]:
        t_s, m_s, n_s = scene.cast(rays)
        nearer = t_s < t
        t, material, normal = np.where(nearer, t_s, t), np.where(nearer, m_s, material), np.where(nearer[:, None], n_s, normal)

    hit = material >= 0
    cos_view = np.abs(np.einsum("ij,ij->i", normal, dirs)) / np.linalg.norm(dirs, axis=1)
    shade = AMBIENT + DIFFUSE * np.abs(normal @ LIGHT.astype(np.float32))
    colour = np.where(hit[:, None], ALBEDO[material] * shade[:, None], BACKGROUND)
    dough = np.flatnonzero(material == MATERIAL_NAMES.index("dough"))
    colour[dough] *= _dough_texture(origin + t[dough, None] * dirs[dough])[:, None]

    shape = (camera.height, camera.width)
    z = np.where(hit, t, 0.0).reshape(shape)
    depth = noisy_depth(model, camera.kind, camera.depth_range, z, cos_view.reshape(shape), rng)
    rgb = noisy_colour(model, cam_noise, colour.reshape(*shape, 3), rng)
    return rgb, depth


def _dough_texture(points: np.ndarray) -> np.ndarray:
    """Brightness factor ~1 +- 6 %: fixed in space, streaky like kneaded Play-Doh."""
    p = points * 1000  # mm
    return 1 + 0.03 * np.sin(p @ [0.9, 0.5, 0.7]) + 0.03 * np.sin(p @ [-0.4, 1.3, 0.6] + 1.0)
