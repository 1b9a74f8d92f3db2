"""RealSense-like sensor noise, applied to ideal rendered depth and colour.

All randomness comes from the ``rng`` passed in, so a frame's noise is a pure
function of (seed, session, episode, camera, frame index).

| effect | model | default |
|---|---|---|
| depth noise | Gaussian, sigma(z) = subpixel * z^2 / (f_depth * baseline) (Intel's stereo RMS formula), half of it white, half spatially smooth (8 px blobs) | subpixel 0.08 px; f_depth 447 px (87 deg HFOV at 848 px); baseline 50 mm (D435i), 18 mm (D405): sigma = 0.52 mm at 0.38 m (D435i), 0.40 mm at 0.2 m (D405) |
| quantisation | depth rounded to 1 mm (16UC1, depth scale 0.001) | 1 mm |
| grazing holes | depth 0 where the surface is seen at a grazing angle: always when cos(angle) < 0.17 (> 80 deg), with a linearly falling probability up to cos = 0.34 (70 deg) | |
| flying pixels | at depth edges (neighbour depth differs by > 10 mm) a pixel takes a random depth between the two sides | probability 0.4 |
| dropout | isolated random zero pixels | 0.2 % |
| range | depth outside the camera's range is 0 | spec.DEPTH_RANGE_M |
| colour noise | Gaussian per channel and pixel | sigma 2.0 (0..255 scale) |
| white balance | per-camera channel gains | +-4 % |
| colour-depth misregistration | the colour image is shifted against depth by a per-camera offset, so object edges take the colour of their neighbour: green bleed on finger and hand edges next to the dough | 1 px, random direction |
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

DEPTH_FOCAL_PX = 447.0
BASELINE_M = {"d435i": 0.050, "d405": 0.018}


@dataclass(frozen=True)
class NoiseModel:
    subpixel: float = 0.08
    smooth_fraction: float = 0.5
    smooth_px: int = 8
    grazing_cos: tuple[float, float] = (0.17, 0.34)
    flying_edge_m: float = 0.010
    flying_prob: float = 0.4
    dropout: float = 0.002
    colour_sigma: float = 2.0
    white_balance: float = 0.04
    misregistration_px: int = 1

    def depth_sigma(self, kind: str, z: np.ndarray) -> np.ndarray:
        return self.subpixel * z**2 / (DEPTH_FOCAL_PX * BASELINE_M[kind])


@dataclass(frozen=True)
class CameraNoise:
    """The fixed, per-camera part of the noise (drawn once per session)."""

    gains: np.ndarray  # (3,) colour channel gains
    shift: tuple[int, int]  # (dx, dy) colour-vs-depth misregistration

    @staticmethod
    def draw(model: NoiseModel, rng: np.random.Generator) -> "CameraNoise":
        gains = 1 + rng.uniform(-model.white_balance, model.white_balance, 3)
        m = model.misregistration_px
        shifts = [(dx, dy) for dx in (-m, 0, m) for dy in (-m, 0, m) if (dx, dy) != (0, 0)] or [(0, 0)]
        return CameraNoise(gains, shifts[rng.integers(len(shifts))])


def noisy_depth(model: NoiseModel, kind: str, depth_range, z: np.ndarray, cos_view: np.ndarray, rng) -> np.ndarray:
    """Ideal z-depth (H, W) metres (0 = no hit) -> 16UC1 millimetres."""
    h, w = z.shape
    hit = z > 0
    z = _flying_pixels(model, z.astype(np.float32), hit, rng)
    white = rng.standard_normal((h, w), dtype=np.float32)
    coarse = rng.standard_normal((max(1, h // model.smooth_px), max(1, w // model.smooth_px)), dtype=np.float32)
    smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
    a = model.smooth_fraction
    z = z + model.depth_sigma(kind, z) * (np.float32(np.sqrt(1 - a * a)) * white + np.float32(a) * smooth)

    lo, hi = model.grazing_cos
    p_zero = np.clip((hi - cos_view) / (hi - lo), 0, 1)  # grazing holes
    keep = hit & (z >= depth_range[0]) & (z <= depth_range[1])
    maybe = np.flatnonzero(p_zero > 0)  # draw only where a hole is possible
    keep.flat[maybe] &= rng.random(len(maybe), dtype=np.float32) >= p_zero.flat[maybe]
    keep.flat[rng.integers(0, z.size, rng.binomial(z.size, model.dropout))] = False
    return np.where(keep, np.round(z * 1000), 0).astype(np.uint16)


def _flying_pixels(model: NoiseModel, z: np.ndarray, hit: np.ndarray, rng) -> np.ndarray:
    """Mix edge pixels with their most different valid 4-neighbour."""
    gap = np.zeros_like(z)
    other = z.copy()
    # (this pixel, its neighbour) slice pairs for the up, down, left and right neighbours
    for here, there in [((slice(1, None), slice(None)), (slice(None, -1), slice(None))),
                        ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
                        ((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                        ((slice(None), slice(None, -1)), (slice(None), slice(1, None)))]:
        d = np.where(hit[here] & hit[there], np.abs(z[here] - z[there]), 0)
        wider = d > gap[here]
        gap[here] = np.where(wider, d, gap[here])
        other[here] = np.where(wider, z[there], other[here])
    edge = np.flatnonzero(gap > model.flying_edge_m)
    edge = edge[rng.random(len(edge)) < model.flying_prob]
    out = z.copy()
    out.flat[edge] += rng.random(len(edge)).astype(np.float32) * (other.flat[edge] - z.flat[edge])
    return out


def noisy_colour(model: NoiseModel, cam: CameraNoise, rgb: np.ndarray, rng) -> np.ndarray:
    """Ideal linear colour (H, W, 3) in 0..1 -> rgb8."""
    dx, dy = cam.shift
    shifted = np.roll(rgb, (dy, dx), axis=(0, 1))
    value = shifted * (cam.gains * 255).astype(np.float32)
    value += np.float32(model.colour_sigma) * rng.standard_normal(rgb.shape, dtype=np.float32)
    return np.clip(value + 0.5, 0, 255).astype(np.uint8)
