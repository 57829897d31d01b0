"""Procedural materials: albedo patterns evaluated at surface points, in object frames.

Textures are functions of a surface point's position in its surface's own frame (per-face
planar projection on the dominant axis of the local normal), so an object looks the same
from every view and multi-view matching works. Every surface of every class draws its
material from the same distribution (`random_material`): colour and pattern carry no
information about the class.
"""

from __future__ import annotations

import colorsys
import math
from dataclasses import dataclass

import numpy as np

PATTERNS: tuple[str, ...] = (
    "solid", "fbm", "wood", "tiles", "weave", "plaster", "stripes", "checker", "marble",
    "planks", "dots",
)
_MASK32 = np.uint64(0xFFFFFFFF)


@dataclass(frozen=True)
class Material:
    """A procedural albedo.

    Attributes:
        pattern: one of `PATTERNS`.
        color_a, color_b: linear RGB in [0, 1], the pattern's two colours.
        scale: metres per pattern period.
        angle: rotation of the pattern in its plane, radians.
        contrast: amount of fine noise modulation, 0..1.
        seed: hash seed of the pattern's noise (uint32).
    """

    pattern: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale: float
    angle: float
    contrast: float
    seed: int


def _random_color(rng: np.random.Generator) -> tuple[float, float, float]:
    # Mostly desaturated indoor colours with some saturated ones; lightness spread wide.
    h = rng.random()
    s = rng.choice([rng.uniform(0.0, 0.15), rng.uniform(0.15, 0.5), rng.uniform(0.5, 0.9)],
                   p=[0.45, 0.4, 0.15])
    v = rng.uniform(0.15, 0.95)
    r, g, b = colorsys.hsv_to_rgb(h, s, v)
    # sRGB-ish -> linear so that shading is done in linear light.
    return (r ** 2.2, g ** 2.2, b ** 2.2)


def random_material(rng: np.random.Generator) -> Material:
    """A material drawn from the one distribution all surfaces share."""
    pattern = str(rng.choice(PATTERNS))
    a = _random_color(rng)
    if rng.random() < 0.6:
        # A related second colour (darker/lighter, slightly shifted), as real materials.
        f = rng.uniform(0.45, 1.6)
        b = tuple(float(np.clip(c * f * rng.uniform(0.85, 1.15), 0.0, 1.0)) for c in a)
    else:
        b = _random_color(rng)
    scale = float(np.exp(rng.uniform(np.log(0.03), np.log(0.8))))
    return Material(pattern, a, b, scale, float(rng.uniform(0, math.pi)),
                    float(rng.uniform(0.05, 0.5)), int(rng.integers(0, 2**32)))


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) float64 per integer lattice point (a 32-bit integer hash)."""
    h = (ix.astype(np.int64).astype(np.uint64) * np.uint64(73856093)
         ^ iy.astype(np.int64).astype(np.uint64) * np.uint64(19349663)
         ^ np.uint64(seed) * np.uint64(83492791)) & _MASK32
    h = ((h ^ (h >> np.uint64(16))) * np.uint64(0x45D9F3B)) & _MASK32
    h = ((h ^ (h >> np.uint64(16))) * np.uint64(0x45D9F3B)) & _MASK32
    h = h ^ (h >> np.uint64(16))
    return h.astype(np.float64) / 4294967296.0


def value_noise(x: np.ndarray, y: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit lattice spacing. x, y: (N,) float64."""
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    fx = fx * fx * (3 - 2 * fx)
    fy = fy * fy * (3 - 2 * fy)
    a = _hash(x0, y0, seed)
    b = _hash(x0 + 1, y0, seed)
    c = _hash(x0, y0 + 1, seed)
    d = _hash(x0 + 1, y0 + 1, seed)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


def fbm(x: np.ndarray, y: np.ndarray, seed: int, octaves: int = 4) -> np.ndarray:
    """Fractal sum of value noise, roughly in [0, 1]."""
    out = np.zeros_like(x)
    amp, freq, total = 0.5, 1.0, 0.0
    for o in range(octaves):
        out += amp * value_noise(x * freq, y * freq, seed + 101 * o)
        total += amp
        amp *= 0.5
        freq *= 2.03
    return out / total


def albedo(material: Material, uv: np.ndarray) -> np.ndarray:
    """Linear RGB albedo of surface points.

    Args:
        uv: (N, 2) float64 planar surface coordinates, metres.
    Returns:
        (N, 3) float64 in [0, 1].
    """
    m = material
    c, s = math.cos(m.angle), math.sin(m.angle)
    u = (c * uv[:, 0] + s * uv[:, 1]) / m.scale
    v = (-s * uv[:, 0] + c * uv[:, 1]) / m.scale
    seed = m.seed
    p = m.pattern
    if p == "solid":
        t = np.zeros_like(u)
    elif p == "fbm":
        t = fbm(u, v, seed)
        t = np.clip((t - 0.5) * 2.5 + 0.5, 0, 1)
    elif p == "wood":
        # Rings around an axis along u, distorted by noise: grain lines.
        r = np.abs(v * 4.0 + 1.5 * fbm(u * 0.3, v * 2.0, seed, 3))
        t = np.abs(np.sin(r * math.pi)) ** 3
        t = 0.7 * t + 0.3 * fbm(u * 0.2, v * 10.0, seed + 7, 2)
    elif p == "tiles":
        iu, iv = np.floor(u), np.floor(v)
        fu, fv = u - iu, v - iv
        grout = (np.minimum(fu, 1 - fu) < 0.04) | (np.minimum(fv, 1 - fv) < 0.04)
        t = 0.15 + 0.35 * _hash(iu, iv, seed)
        t = np.where(grout, 1.0, t)
    elif p == "weave":
        f = 12.0
        w1 = np.sin(u * f * math.pi) * np.sin(v * f * math.pi)
        t = 0.5 + 0.35 * np.sign(w1) * np.abs(w1) ** 0.5
        t = 0.6 * t + 0.4 * fbm(u * 3, v * 3, seed, 2)
    elif p == "plaster":
        t = fbm(u * 4, v * 4, seed, 5)
        t = np.clip((t - 0.5) * 1.5 + 0.5, 0, 1) * 0.5
    elif p == "stripes":
        t = (np.mod(u, 1.0) < 0.5).astype(np.float64)
    elif p == "checker":
        t = (np.mod(np.floor(u) + np.floor(v), 2.0)).astype(np.float64)
    elif p == "marble":
        t = 0.5 + 0.5 * np.sin(u * 2 * math.pi + 6.0 * fbm(u, v, seed, 4))
        t = t ** 3
    elif p == "planks":
        row = np.floor(v * 4.0)
        off = _hash(row, row * 0 + 3, seed) * 4.0
        col = np.floor(u + off)
        t = 0.25 + 0.5 * _hash(col, row, seed + 1)
        t = t + 0.25 * fbm(u * 0.5, v * 40.0, seed + 2, 2)
        seam = (np.mod(v * 4.0, 1.0) < 0.04) | (np.mod(u + off, 1.0) < 0.01)
        t = np.where(seam, 0.0, np.clip(t, 0, 1))
    elif p == "dots":
        fu, fv = np.mod(u, 1.0) - 0.5, np.mod(v, 1.0) - 0.5
        t = (fu * fu + fv * fv < 0.09).astype(np.float64)
    else:
        raise ValueError(f"unknown pattern {p!r}")
    ca = np.asarray(m.color_a)
    cb = np.asarray(m.color_b)
    out = ca + t[:, None] * (cb - ca)
    # Fine noise everywhere (no real surface is flat colour), independent of the pattern.
    n = fbm(uv[:, 0] * 40.0, uv[:, 1] * 40.0, seed + 13, 2)
    out = out * (1.0 + m.contrast * 0.6 * (n[:, None] - 0.5))
    return np.clip(out, 0.0, 1.0)


def surface_uv(points: np.ndarray, normals: np.ndarray, origin: np.ndarray, yaw: np.ndarray
               ) -> np.ndarray:
    """Planar texture coordinates in each point's surface frame.

    Args:
        points: (N, 3) float64 world points, metres. normals: (N, 3) (any length).
        origin: (N, 3) surface frame origins. yaw: (N,) surface frame yaw, radians.
    Returns:
        (N, 2) float64 metres: the two local axes orthogonal to the dominant local
        normal axis (z kept vertical on side faces, so grain runs sensibly).
    """
    c, s = np.cos(yaw), np.sin(yaw)
    d = points - origin
    lx = c * d[:, 0] + s * d[:, 1]
    ly = -s * d[:, 0] + c * d[:, 1]
    nx = np.abs(c * normals[:, 0] + s * normals[:, 1])
    ny = np.abs(-s * normals[:, 0] + c * normals[:, 1])
    nz = np.abs(normals[:, 2])
    axis = np.argmax(np.stack([nx, ny, nz], 1), axis=1)
    u = np.where(axis == 0, ly, lx)
    v = np.where(axis == 2, ly, d[:, 2])
    return np.stack([u, v], 1)
