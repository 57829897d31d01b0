"""Geometry of placement: room polygons, 3D overlap and inside-the-room tests of parts, and
the placer that accepts an object only where it collides with nothing placed before."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from eprecon.data.synthetic.materials import random_material
from eprecon.data.synthetic.objects import Template, U
from eprecon.data.synthetic.scene import (
    Part,
    Room,
    SceneObject,
    points_in_polygon,
    polygon_edge_distance,
)

_TOL = 1e-6


def random_room_polygon(rng: U, side: tuple[float, float], l_prob: float) -> np.ndarray:
    """(K, 2) float64 counter-clockwise rectilinear polygon with its min corner at 0."""
    w, d = rng.uniform(*side), rng.uniform(*side)
    if rng.random() < l_prob and min(w, d) >= 3.5:
        cw = rng.uniform(1.2, w - 2.0)
        cd = rng.uniform(1.2, d - 2.0)
        # Cut the (w, d) corner: vertices CCW.
        return np.array([[0, 0], [w, 0], [w, d - cd], [w - cw, d - cd], [w - cw, d], [0, d]],
                        dtype=np.float64)
    return np.array([[0, 0], [w, 0], [w, d], [0, d]], dtype=np.float64)


def _obb_overlap(a: np.ndarray, b: np.ndarray, margin: float) -> np.ndarray:
    """Pairwise 2D overlap of convex quads by separating axes.

    Args:
        a: (M, 4, 2), b: (N, 4, 2) corners, metres.
    Returns:
        (M, N) bool: True where they overlap by more than `margin`.
    """
    def axes(q):
        e = np.roll(q, -1, axis=1)[:, :2] - q[:, :2]
        n = np.stack([-e[..., 1], e[..., 0]], -1)
        return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)

    ax = np.concatenate([axes(a)[:, None].repeat(len(b), 1),
                         axes(b)[None].repeat(len(a), 0)], axis=2)  # (M, N, 4, 2)
    pa = np.einsum("mnkd,mcd->mnkc", ax, a)
    pb = np.einsum("mnkd,ncd->mnkc", ax, b)
    sep = (pa.max(-1) < pb.min(-1) + margin) | (pb.max(-1) < pa.min(-1) + margin)
    return ~sep.any(-1)


def parts_overlap(pa: list[Part], pb: list[Part], margin: float = 0.0) -> bool:
    """True if any part of `pa` overlaps any part of `pb` in 3D (footprints and heights)."""
    if not pa or not pb:
        return False
    ca = np.stack([p.corners_2d() for p in pa])
    cb = np.stack([p.corners_2d() for p in pb])
    za = np.array([p.z_range for p in pa])
    zb = np.array([p.z_range for p in pb])
    z_ok = (za[:, None, 0] < zb[None, :, 1] - _TOL) & (zb[None, :, 0] < za[:, None, 1] - _TOL)
    if not z_ok.any():
        return False
    return bool((_obb_overlap(ca, cb, margin + _TOL) & z_ok).any())


def parts_inside_room(parts: list[Part], room: Room, margin: float = 0.0) -> bool:
    """True if every part's footprint (densely sampled edges) is inside the room."""
    for p in parts:
        if p.z_range[0] < -_TOL or p.z_range[1] > room.height + _TOL:
            return False
    c = np.stack([p.corners_2d() for p in parts])  # (P, 4, 2)
    t = np.linspace(0.0, 1.0, 9)[:-1]
    edges = c[:, :, None, :] + t[None, None, :, None] * (np.roll(c, -1, 1) - c)[:, :, None]
    pts = edges.reshape(-1, 2)
    if not points_in_polygon(pts, room.polygon).all():
        return False
    if margin > 0:
        if (polygon_edge_distance(pts, room.polygon)[0] < margin - _TOL).any():
            return False
    # No room corner may poke into a part (L-shaped rooms).
    for q in c:
        e = np.roll(q, -1, 0) - q
        rel = room.polygon[:, None, :] - q[None]
        cross = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
        if ((cross > 1e-6).all(1)).any():
            return False
    return True


def place_template(t: Template, x: float, y: float, z: float, yaw: float,
                   instance: int, materials: list[int]) -> list[Part]:
    """World parts of a template placed with its local origin at (x, y, z) and `yaw`."""
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for kind, ctr, size, pyaw, slot in t.parts:
        wx = x + c * ctr[0] - s * ctr[1]
        wy = y + s * ctr[0] + c * ctr[1]
        out.append(Part(kind, (float(wx), float(wy), float(z + ctr[2])),
                        tuple(float(v) for v in size), float(yaw + pyaw), t.label,
                        instance, instance - 1, materials[slot % len(materials)]))
    return out


@dataclass
class _Wall:
    a: np.ndarray
    direction: np.ndarray
    normal: np.ndarray  # into the room
    length: float
    yaw: float  # yaw that makes a template's +y face the room


def _walls(polygon: np.ndarray) -> list[_Wall]:
    out = []
    k = len(polygon)
    for i in range(k):
        a, b = polygon[i], polygon[(i + 1) % k]
        e = b - a
        length = float(np.linalg.norm(e))
        d = e / length
        n = np.array([-d[1], d[0]])
        out.append(_Wall(a, d, n, length, math.atan2(n[1], n[0]) - math.pi / 2))
    return out


class _Placer:
    """Keeps the placed parts and accepts or rejects candidate objects."""

    def __init__(self, room: Room, rng: U, materials: list) -> None:
        self.room = room
        self.rng = rng
        self.materials = materials
        self.parts: list[Part] = []
        self.blockers: list[Part] = []  # reserved space (door swing), never rendered
        self.objects: list[SceneObject] = []
        self.walls = _walls(room.polygon)

    def new_materials(self, n: int) -> list[int]:
        out = []
        for _ in range(n):
            self.materials.append(random_material(self.rng))
            out.append(len(self.materials) - 1)
        return out

    def fits(self, parts: list[Part], embedded: bool) -> bool:
        if not embedded and not parts_inside_room(parts, self.room):
            return False
        others = self.parts + self.blockers
        return not parts_overlap(parts, others)

    def commit(self, t: Template, parts: list[Part]) -> int:
        inst = len(self.objects) + 1
        self.objects.append(SceneObject(t.name, t.label, inst, inst - 1))
        self.parts.extend(parts)
        return inst

    def try_wall(self, t: Template, z: float = 0.0, gap: tuple[float, float] = (0.0, 0.05),
                 embedded: bool = False, wall: int | None = None, s: float | None = None
                 ) -> list[Part] | None:
        """Back of the template against a wall, facing the room."""
        lo, hi = t.bounds()
        width = hi[0] - lo[0]
        inst = len(self.objects) + 1
        mats = self.new_materials(t.n_materials)
        for _ in range(1 if s is not None else 12):
            wi = int(self.rng.integers(len(self.walls))) if wall is None else wall
            w = self.walls[wi]
            if w.length < width + 0.04:
                continue
            pos = (s if s is not None
                   else self.rng.uniform(width / 2 + 0.02, w.length - width / 2 - 0.02))
            g = 0.0 if embedded else self.rng.uniform(*gap)
            back = -lo[1] if not embedded else 0.0
            cx = (lo[0] + hi[0]) / 2
            p = w.a + w.direction * pos + w.normal * (back + g)
            px, py = p - w.direction * cx
            parts = place_template(t, px, py, z, w.yaw, inst, mats)
            if self.fits(parts, embedded):
                return parts
        return None

    def try_free(self, t: Template, near: np.ndarray | None = None) -> list[Part] | None:
        inst = len(self.objects) + 1
        mats = self.new_materials(t.n_materials)
        poly = self.room.polygon
        lo, hi = poly.min(0), poly.max(0)
        for _ in range(15):
            if near is not None:
                xy = near + self.rng.normal(0, 0.8, 2)
            else:
                xy = self.rng.uniform(lo + 0.5, hi - 0.5)
            yaw = (self.rng.integers(4) * math.pi / 2 + self.rng.normal(0, 0.1)
                   if self.rng.random() < 0.8 else self.rng.uniform(0, 2 * math.pi))
            parts = place_template(t, xy[0], xy[1], 0.0, float(yaw), inst, mats)
            if self.fits(parts, False):
                return parts
        return None
