"""Everything the cameras can see except the dough: table, floor, platform, mounting
rod, the calibration block and the robot's visible parts.

Meshes are plain numpy (``Mesh``); the renderer turns them into Open3D
raycasting geometry.  All sizes are metres, all poses are in ``panda_link0``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import make_T, transform_points
from .kinematics import FINGER_JOINT_Z
from .spec import PLATFORM, ROD

# Albedo (linear RGB 0..1) per material.  The dough green is chosen to sit in the
# middle of spec.DOUGH_HSV under every shading level the renderer produces.
MATERIALS = {
    "dough": (0.20, 0.60, 0.22),
    "platform": (0.90, 0.90, 0.88),  # white adhesive tape
    "rod": (0.80, 0.80, 0.78),
    "table": (0.45, 0.45, 0.46),
    "floor": (0.30, 0.28, 0.26),
    "block": (0.85, 0.38, 0.10),  # orange, far from the green hue band
    "gripper": (0.10, 0.10, 0.11),  # hand and 3D-printed black fingers
    "arm": (0.82, 0.82, 0.83),  # the Panda's white links
}

FINGER_RADIUS = 0.009  # 18 mm diameter cylinders, as in the thesis
FINGER_LENGTH = 0.055  # from the finger mount (hand z = 0.0584) down to the tip
FINGER_TIP_Z = FINGER_JOINT_Z + FINGER_LENGTH  # hand frame; 10 mm beyond panda_hand_tcp
MAX_FINGER_WIDTH = 0.08
ARM_LINK_RADIUS = 0.055
TABLE = {"x": (0.0, 0.9), "y": (-0.4, 0.4), "thickness": 0.03}  # 90 x 80 cm, robot at one edge
FLOOR_Z = -0.75


@dataclass(frozen=True)
class Mesh:
    vertices: np.ndarray  # (V, 3) float
    faces: np.ndarray  # (F, 3) int32, counter-clockwise seen from outside

    def transformed(self, T: np.ndarray) -> "Mesh":
        return Mesh(transform_points(T, self.vertices), self.faces)

    def write_ply(self, path) -> None:
        """ASCII PLY (byte-stable, readable by Open3D and trimesh)."""
        header = (f"ply\nformat ascii 1.0\nelement vertex {len(self.vertices)}\nproperty float x\nproperty float y\n"
                  f"property float z\nelement face {len(self.faces)}\nproperty list uchar int vertex_indices\nend_header\n")
        verts = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in self.vertices)
        faces = "".join(f"3 {a} {b} {c}\n" for a, b, c in self.faces)
        path.write_text(header + verts + faces)


def box(lo, hi) -> Mesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    vertices = lo + corners * (hi - lo)
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        np.int32,
    )
    return Mesh(vertices, faces)


def cylinder(radius: float, length: float, segments: int = 24) -> Mesh:
    """Closed cylinder along +z from z=0 to z=length."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    vertices = np.vstack(
        [np.column_stack([ring, np.zeros(segments)]), np.column_stack([ring, np.full(segments, length)]),
         [[0, 0, 0], [0, 0, length]]]
    )
    i = np.arange(segments)
    j = (i + 1) % segments
    bottom, top = 2 * segments, 2 * segments + 1
    faces = np.vstack(
        [np.column_stack([i, j, j + segments]), np.column_stack([i, j + segments, i + segments]),
         np.column_stack([np.full(segments, bottom), j, i]),
         np.column_stack([np.full(segments, top), i + segments, j + segments])]
    )
    return Mesh(vertices, faces.astype(np.int32))


def cylinder_between(p0, p1, radius: float) -> Mesh:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    z = axis / length
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return cylinder(radius, length).transformed(make_T(np.column_stack([x, np.cross(z, x), z]), p0))


def polycube(cells: np.ndarray, cell: float) -> Mesh:
    """Watertight surface of a union of axis-aligned cubes (``cells`` is a boolean
    (nx, ny, nz) array): one quad per face between a filled and an empty cell."""
    padded = np.pad(cells, 1)
    quads = []
    for axis in range(3):
        for sign in (-1, 1):
            neighbour = np.roll(padded, -sign, axis=axis)
            for c in np.argwhere(padded & ~neighbour):
                quads.append(_cube_face(c - 1, axis, sign))
    corners = np.concatenate(quads).reshape(-1, 3)
    unique, inverse = np.unique(corners, axis=0, return_inverse=True)
    q = inverse.reshape(-1, 4)
    faces = np.vstack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]).astype(np.int32)
    return Mesh(unique * cell, faces)


def _cube_face(c: np.ndarray, axis: int, sign: int) -> np.ndarray:
    """The 4 corners (integer grid coordinates) of one cube face, counter-clockwise
    seen from outside."""
    u, v = (axis + 1) % 3, (axis + 2) % 3
    base = c.astype(float).copy()
    base[axis] += 1 if sign > 0 else 0
    du, dv = np.zeros(3), np.zeros(3)
    du[u], dv[v] = 1, 1
    corners = [base, base + du, base + du + dv, base + dv]
    return np.array(corners if sign > 0 else corners[::-1])


def block_mesh() -> Mesh:
    """The asymmetric calibration block (like the thesis's SL-block), in its own
    frame: origin at the centre of the bottom face, z up.  50 x 40 mm L-shaped
    footprint, one arm stepped up to 20 mm, one corner tower 30 mm high."""
    cells = np.zeros((5, 4, 3), bool)
    x, y = np.meshgrid(np.arange(5), np.arange(4), indexing="ij")
    cells[:, :, 0] = (x < 2) | (y < 2)
    cells[:, :, 1] = x < 2
    cells[:, :, 2] = (x < 2) & (y < 2)
    mesh = polycube(cells, 0.01)
    return Mesh(mesh.vertices - [0.025, 0.02, 0.0], mesh.faces)


def static_meshes() -> dict[str, Mesh]:
    """Fixed world geometry, keyed by material."""
    cx, cy = PLATFORM["center_xy"]
    half = PLATFORM["size_xy"][0] / 2
    top = PLATFORM["top_z"]
    arm, thick, height = ROD["arm_length"] / 2, ROD["thickness"] / 2, ROD["height"]
    rod = [box((cx - arm, cy - thick, top), (cx + arm, cy + thick, top + height)),
           box((cx - thick, cy - arm, top), (cx + thick, cy + arm, top + height))]
    return {
        "floor": box((-1.0, -1.5, FLOOR_Z - 0.01), (2.0, 1.5, FLOOR_Z)),
        "table": box((TABLE["x"][0], TABLE["y"][0], -TABLE["thickness"]), (TABLE["x"][1], TABLE["y"][1], 0.0)),
        "platform": box((cx - half, cy - half, PLATFORM["table_z"]), (cx + half, cy + half, top)),
        "rod": merge(rod),
    }


def merge(meshes: list[Mesh]) -> Mesh:
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(np.vstack([m.vertices for m in meshes]),
                np.vstack([m.faces + o for m, o in zip(meshes, offsets)]).astype(np.int32))


def finger_axes_y(width: float) -> tuple[float, float]:
    """Hand-frame y of the two finger axes for finger width ``width`` (the gap
    between the fingers' inner surfaces = panda_finger_joint1 + panda_finger_joint2)."""
    offset = width / 2 + FINGER_RADIUS
    return offset, -offset


def robot_meshes(links: np.ndarray, T_base_hand: np.ndarray, width: float) -> dict[str, list[Mesh]]:
    """Visible robot parts for one configuration, as separate pieces per material
    (the renderer bounds each piece on screen); ``links`` are the panda_link1..7
    poses (7, 4, 4); the arm is drawn as cylinders between joint origins."""
    gripper = [box((-0.03, -0.1, 0.0), (0.03, 0.1, FINGER_JOINT_Z))]
    for y in finger_axes_y(width):
        gripper.append(cylinder(FINGER_RADIUS, FINGER_LENGTH).transformed(make_T(np.eye(3), (0, y, FINGER_JOINT_Z))))
    points = [np.zeros(3), *links[:, :3, 3], T_base_hand[:3, 3]]
    arm = [cylinder_between(a, b, ARM_LINK_RADIUS) for a, b in zip(points[:-1], points[1:]) if np.linalg.norm(b - a) > 0.01]
    return {"gripper": [m.transformed(T_base_hand) for m in gripper], "arm": arm}
