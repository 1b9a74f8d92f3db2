"""The gripper as geometry: points in the TCP frame, the volume the fingers sweep, finger
particles, and the analytic push prior.

The published root attribute `gripper` (doughtrain.format) describes two cylindrical
fingers in the TCP frame of each action: TCP y (action columns r01, r11, r21) is the
closing axis, TCP z = x × y runs along the fingers towards their tips, each finger's axis
sits at x = 0, y = ±(w/2 + r) for a finger width w (the gap between the inner surfaces)
and spans z in [z_top, z_tip]. A grasp closes the width from `width_before` to
`width_min`; the fingers sweep the prism {(x, y): dist((x, y), segment x = 0,
|y| in [w_min/2 + r, w_before/2 + r]) <= r} × [z_top, z_tip] on each side.

Every function takes torch tensors batched over a leading B and works in any length unit
(metres, or the normaliser's units after `Gripper.scaled`), as long as points, action
positions, widths and the gripper agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import format as fmt
from .errors import DatasetError

POS, COL1, COL2 = slice(0, 3), slice(3, 6), slice(6, 9)
WIDTH_BEFORE, WIDTH_MIN = fmt.ACTION_LAYOUT.index("width_before"), fmt.ACTION_LAYOUT.index("width_min")


@dataclass(frozen=True)
class Gripper:
    finger_radius: float
    z_top: float    # TCP z of the fingers' upper end
    z_tip: float    # TCP z of the fingertips (z_tip > z_top: z runs towards the tips)

    @classmethod
    def from_attrs(cls, attrs: dict, where: str) -> "Gripper":
        """Read and check the `gripper` root attribute of the dataset at `where`."""
        g = attrs.get("gripper")
        if g is None:
            raise DatasetError(f"{where}: root attribute 'gripper' is missing (the fingers' geometry, schema "
                               "1 since the publisher added it); republish the dataset with a current "
                               "`doughbuild publish`")
        if not isinstance(g, dict):
            raise DatasetError(f"{where}: root attribute 'gripper' should be a dict, not {type(g).__name__}")
        missing = [k for k in fmt.GRIPPER_KEYS if k not in g]
        if missing:
            raise DatasetError(f"{where}: root attribute 'gripper' lacks {', '.join(missing)}")
        for key, want in fmt.GRIPPER_FRAME.items():
            if g[key] != want:
                raise DatasetError(f"{where}: gripper.{key} is {g[key]!r}; doughtrain reads {want!r} only")
        if g["finger_shape"] not in fmt.FINGER_SHAPES:
            raise DatasetError(f"{where}: gripper.finger_shape {g['finger_shape']!r} is not one of "
                               f"{', '.join(fmt.FINGER_SHAPES)}")
        try:
            r = float(g["finger_radius"])
            top, tip = (float(v) for v in g["finger_z_range"])
        except (TypeError, ValueError):
            raise DatasetError(f"{where}: gripper.finger_radius must be a number and gripper.finger_z_range "
                               f"two numbers, got {g['finger_radius']!r}, {g['finger_z_range']!r}") from None
        if not (r > 0 and tip > top and math.isfinite(r + top + tip)):
            raise DatasetError(f"{where}: gripper needs finger_radius > 0 and finger_z_range [top, tip] with "
                               f"top < tip, got {r}, [{top}, {tip}]")
        return cls(r, top, tip)

    def scaled(self, factor: float) -> "Gripper":
        return Gripper(self.finger_radius * factor, self.z_top * factor, self.z_tip * factor)

    def to_dict(self) -> dict:
        return {"finger_radius": self.finger_radius, "z_top": self.z_top, "z_tip": self.z_tip}

    @classmethod
    def from_dict(cls, d: dict) -> "Gripper":
        return cls(float(d["finger_radius"]), float(d["z_top"]), float(d["z_tip"]))


# ------------------------------------------------------------------------------- frames


def _sqrt(x: torch.Tensor) -> torch.Tensor:
    """sqrt with a finite gradient at 0 (the distances below are exactly 0 inside)."""
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x))


def tcp_frame(action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,11) -> R (B,3,3) with columns TCP x, y, z in the base frame, and t (B,3).

    The two published columns are re-orthonormalised (Gram-Schmidt; equivariant under
    any rotation or reflection of both) and z = x × y."""
    x = action[:, COL1]
    x = x / x.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    y = action[:, COL2] - (action[:, COL2] * x).sum(-1, keepdim=True) * x
    y = y / y.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.stack([x, y, torch.linalg.cross(x, y)], -1), action[:, POS]


def to_tcp(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B,N,3) base-frame points -> TCP-frame coordinates q = R^T (p - t)."""
    return (points - t[:, None]) @ R


def vectors_to_base(v: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """(B,N,3) TCP-frame vectors -> base frame (R v)."""
    return v @ R.transpose(1, 2)


def widths(action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return action[:, WIDTH_BEFORE], action[:, WIDTH_MIN]


# -------------------------------------------------------------------- swept volume


def _axis_range(w_open, w_min, g: Gripper):
    lo = torch.minimum(w_open, w_min) / 2 + g.finger_radius
    hi = torch.maximum(w_open, w_min) / 2 + g.finger_radius
    return lo[:, None], hi[:, None]


def swept_distance(q: torch.Tensor, w_open: torch.Tensor, w_min: torch.Tensor, g: Gripper) -> torch.Tensor:
    """(B,N,3) TCP-frame points, (B,) widths -> (B,N) Euclidean distance to the volume both
    fingers sweep while closing from w_open to w_min (0 inside). Exact for the prism:
    distance in the XY plane to the stadium (segment ⊕ disc), combined with the distance
    along z to the slab [z_top, z_tip]."""
    lo, hi = _axis_range(w_open, w_min, g)
    x, ay, z = q[..., 0], q[..., 1].abs(), q[..., 2]
    d_xy = (_sqrt(x * x + (ay - ay.clamp(lo, hi)) ** 2) - g.finger_radius).clamp_min(0)
    d_z = torch.maximum(z - g.z_tip, g.z_top - z).clamp_min(0)
    return _sqrt(d_xy * d_xy + d_z * d_z)


def in_swept(q, w_open, w_min, g: Gripper) -> torch.Tensor:
    return swept_distance(q, w_open, w_min, g) <= 0


def finger_signed_distance(q: torch.Tensor, w: torch.Tensor, g: Gripper) -> torch.Tensor:
    """(B,N) signed distance to the nearer of the two fingers at width w (negative inside)."""
    axis = (w / 2 + g.finger_radius)[:, None]
    radial = _sqrt(q[..., 0] ** 2 + (q[..., 1].abs() - axis) ** 2) - g.finger_radius
    along = torch.maximum(q[..., 2] - g.z_tip, g.z_top - q[..., 2])
    out = torch.stack([radial, along], -1)
    outside = _sqrt(out.clamp_min(0).pow(2).sum(-1))
    return torch.where((out <= 0).all(-1), out.max(-1).values, outside)


def push_prior_tcp(q: torch.Tensor, w_open: torch.Tensor, w_min: torch.Tensor, g: Gripper) -> torch.Tensor:
    """The analytic push prior in the TCP frame: a point in the swept volume is carried by
    the finger that swept it to that finger's inner surface at the closed width (same x
    and z); every other point stays. Returns the moved (B,N,3) points."""
    r = g.finger_radius
    lo, _ = _axis_range(w_open, w_min, g)
    inside = in_swept(q, w_open, w_min, g)
    x = q[..., 0].clamp(-r, r)
    surface = lo - _sqrt(r * r - x * x)                             # |y| of the closed finger's inner face
    y = torch.where(inside, torch.sign(q[..., 1]) * surface, q[..., 1])
    return torch.stack([q[..., 0], y, q[..., 2]], -1)


def push_prior(points: torch.Tensor, action: torch.Tensor, g: Gripper) -> torch.Tensor:
    """(B,N,3) base-frame points, (B,11) actions -> the points after the push prior."""
    R, t = tcp_frame(action)
    q = to_tcp(points, R, t)
    moved = push_prior_tcp(q, *widths(action), g)
    return points + vectors_to_base(moved - q, R)


# ------------------------------------------------------------------------- particles


def finger_particles_tcp(g: Gripper, width: float | torch.Tensor, n_around: int = 8, n_along: int = 6) -> torch.Tensor:
    """(2 * n_around * n_along, 3) points on both fingers' surfaces at one width, TCP frame.

    Angles are spread symmetrically about the closing axis, so the set maps onto itself
    under x -> -x, y -> -y (the finger swap and the mirror)."""
    w = torch.as_tensor(width, dtype=torch.float32)
    theta = (torch.arange(n_around, dtype=torch.float32) + 0.5) * (2 * math.pi / n_around)
    z = torch.linspace(g.z_top, g.z_tip, n_along)
    ring = torch.stack([g.finger_radius * torch.sin(theta), g.finger_radius * torch.cos(theta)], -1)
    out = []
    for side in (1.0, -1.0):
        xy = ring * torch.tensor([1.0, side]) + torch.stack([torch.tensor(0.0), side * (w / 2 + g.finger_radius)])
        out.append(torch.cat([xy[:, None].expand(-1, n_along, -1), z[None, :, None].expand(n_around, -1, -1)],
                             -1).reshape(-1, 3))
    return torch.cat(out)


def finger_particles(action: torch.Tensor, g: Gripper, fractions=(0.0, 0.5, 1.0), n_around: int = 8,
                     n_along: int = 6) -> torch.Tensor:
    """(B,11) -> (B, M, 3) base-frame finger particles at several widths between the open
    (fraction 0) and the closed (fraction 1) width: the fingers' path during the grasp."""
    R, t = tcp_frame(action)
    w_open, w_min = widths(action)
    out = []
    for b in range(len(action)):
        parts = [finger_particles_tcp(g, w_open[b] + f * (w_min[b] - w_open[b]), n_around, n_along)
                 for f in fractions]
        out.append(torch.cat(parts).to(action))
    q = torch.stack(out)
    return q @ R.transpose(1, 2) + t[:, None]


def finger_lines(action, g: Gripper, n: int = 8):
    """Points on both fingers' inner contact lines (y = ±w/2, x = 0) from the upper end to
    the tip, at the width before and the closed width: (4n, 3) base frame, numpy or torch
    in, the same out. Used by the plots and the equivariance tests."""
    import numpy as np
    is_np = not isinstance(action, torch.Tensor)
    a = torch.as_tensor(np.asarray(action, np.float64) if is_np else action)[None]
    R, t = tcp_frame(a)
    z = torch.linspace(g.z_top, g.z_tip, n, dtype=a.dtype)
    out = []
    for w in widths(a):
        for side in (-1.0, 1.0):
            q = torch.stack([torch.zeros_like(z), torch.full_like(z, side) * w[0] / 2, z], -1)
            out.append(q @ R[0].T + t[0])
    res = torch.cat(out)
    return res.numpy() if is_np else res
