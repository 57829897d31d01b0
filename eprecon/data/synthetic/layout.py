"""Random rooms and furniture: builders of multi-part objects and a collision-free placer.

Objects are built in a local frame (x: width, y: depth with the front facing +y, z up
from the floor) from boxes and cylinders, then placed with a position and a yaw: against
a wall facing the room, around a table, on a counter, on a wall (pictures, doors,
windows, curtains) or free-standing. A placement is accepted only if no part of the new
object overlaps a part of an earlier one in 3D (oriented footprints, rotation about z,
and height ranges) and every part stays inside the room (doors and windows are embedded
in the wall by design).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from eprecon.data.synthetic.materials import random_material
from eprecon.data.synthetic.scene import (
    BOX,
    CYLINDER,
    Part,
    Room,
    Scene,
    SceneObject,
    points_in_polygon,
)

# NYU40 ids of the classes the generator places.
CABINET, BED, CHAIR, SOFA, TABLE, DOOR, WINDOW, BOOKSHELF, PICTURE, COUNTER = (
    3, 4, 5, 6, 7, 8, 9, 10, 11, 12)
DESK, CURTAIN, REFRIGERATOR, SHOWER_CURTAIN, TOILET, SINK, BATHTUB, OTHER = (
    14, 16, 24, 28, 33, 34, 36, 39)
# Classes whose parts sit in the wall plane by design (exempt from the inside test).
WALL_EMBEDDED = (DOOR, WINDOW)
_TOL = 1e-6


@dataclass(frozen=True)
class LayoutConfig:
    """How rooms are drawn.

    Attributes:
        side_m: range (low, high) of the room's bounding-box sides, metres.
        height_m: range (low, high) of the ceiling height, metres.
        l_shape_prob: probability of an L-shaped room, 0..1.
        objects: range (low, high) of the number of thing objects (doors and windows
            included).
        max_attempts: placement tries per object before giving up on it.
    """

    side_m: tuple[float, float] = (3.0, 8.0)
    height_m: tuple[float, float] = (2.4, 3.2)
    l_shape_prob: float = 0.35
    objects: tuple[int, int] = (5, 25)
    max_attempts: int = 30


@dataclass
class Template:
    """An object in its local frame: parts as (kind, center, size, yaw, material slot)."""

    name: str
    label: int
    parts: list[tuple[str, tuple, tuple, float, int]] = field(default_factory=list)
    n_materials: int = 1

    def box(self, cx, cy, cz, sx, sy, sz, mat=0, yaw=0.0) -> None:
        self.parts.append((BOX, (cx, cy, cz), (sx, sy, sz), yaw, mat))

    def box_z(self, cx, cy, z0, sx, sy, sz, mat=0) -> None:
        """A box standing on height z0."""
        self.box(cx, cy, z0 + sz / 2, sx, sy, sz, mat)

    def cyl_z(self, cx, cy, z0, diameter, sz, mat=0) -> None:
        self.parts.append((CYLINDER, (cx, cy, z0 + sz / 2), (diameter, diameter, sz), 0.0, mat))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Local (3,) min and max corners of all parts, metres."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for _, c, s, yaw, _ in self.parts:
            ca, sa = abs(math.cos(yaw)), abs(math.sin(yaw))
            h = np.array([ca * s[0] / 2 + sa * s[1] / 2, sa * s[0] / 2 + ca * s[1] / 2, s[2] / 2])
            lo = np.minimum(lo, np.asarray(c) - h)
            hi = np.maximum(hi, np.asarray(c) + h)
        return lo, hi


U = np.random.Generator


# ---------------------------------------------------------------------------------------
# Object builders (local frame: front = +y, back at y = -depth/2, floor at z = 0)
# ---------------------------------------------------------------------------------------

def _legs(t: Template, rng: U, w: float, d: float, h: float, inset: float, mat: int,
          z0: float = 0.0) -> None:
    thick = rng.uniform(0.03, 0.06)
    round_legs = rng.random() < 0.4
    for sx in (-1, 1):
        for sy in (-1, 1):
            x = sx * (w / 2 - inset - thick / 2)
            y = sy * (d / 2 - inset - thick / 2)
            if round_legs:
                t.cyl_z(x, y, z0, thick, h, mat)
            else:
                t.box_z(x, y, z0, thick, thick, h, mat)


def build_chair(rng: U) -> Template:
    t = Template("chair", CHAIR, n_materials=2)
    w, d = rng.uniform(0.4, 0.55), rng.uniform(0.4, 0.52)
    sh, st = rng.uniform(0.42, 0.48), rng.uniform(0.03, 0.08)
    _legs(t, rng, w, d, sh - st, 0.0, 1)
    t.box_z(0, 0, sh - st, w, d, st, 0)
    bt, bh = rng.uniform(0.03, 0.07), rng.uniform(0.3, 0.5)
    if rng.random() < 0.5:
        t.box_z(0, -d / 2 + bt / 2, sh, w, bt, bh, 0)
    else:
        for sx in (-1, 1):
            t.box_z(sx * (w / 2 - 0.02), -d / 2 + bt / 2, sh, 0.04, bt, bh, 1)
        t.box_z(0, -d / 2 + bt / 2, sh + bh * 0.45, w - 0.08, bt * 0.8, bh * 0.5, 0)
    if rng.random() < 0.25:
        for sx in (-1, 1):
            t.box_z(sx * (w / 2 - 0.025), 0, sh + 0.18, 0.05, d * 0.8, 0.04, 1)
    return t


def build_table(rng: U, coffee: bool | None = None) -> Template:
    t = Template("table", TABLE, n_materials=2)
    coffee = rng.random() < 0.25 if coffee is None else coffee
    h = rng.uniform(0.38, 0.5) if coffee else rng.uniform(0.71, 0.78)
    top = rng.uniform(0.025, 0.05)
    if rng.random() < 0.25 and not coffee:
        dia = rng.uniform(0.7, 1.2)
        t.cyl_z(0, 0, h - top, dia, top, 0)
        t.cyl_z(0, 0, 0.03, rng.uniform(0.06, 0.12), h - top - 0.03, 1)
        t.cyl_z(0, 0, 0, rng.uniform(0.4, 0.6), 0.03, 1)
        return t
    w = rng.uniform(0.8, 1.2) if coffee else rng.uniform(0.8, 2.0)
    d = rng.uniform(0.45, 0.7) if coffee else rng.uniform(0.6, 1.0)
    t.box_z(0, 0, h - top, w, d, top, 0)
    _legs(t, rng, w, d, h - top, rng.uniform(0.0, 0.08), 1)
    if rng.random() < 0.5:
        t.box_z(0, 0, h - top - 0.08, w - 0.2, d - 0.2, 0.08, 1)
    return t


def build_desk(rng: U) -> Template:
    t = Template("desk", DESK, n_materials=2)
    w, d, h = rng.uniform(1.0, 1.7), rng.uniform(0.55, 0.8), rng.uniform(0.72, 0.77)
    top = rng.uniform(0.025, 0.04)
    t.box_z(0, 0, h - top, w, d, top, 0)
    if rng.random() < 0.5:
        for sx in (-1, 1):
            t.box_z(sx * (w / 2 - 0.015), 0, 0, 0.03, d - 0.02, h - top, 1)
    else:
        _legs(t, rng, w, d, h - top, 0.02, 1)
    if rng.random() < 0.6:
        dw = rng.uniform(0.35, 0.45)
        x = (w / 2 - dw / 2 - 0.04) * rng.choice([-1, 1])
        t.box_z(x, 0, 0.05, dw, d - 0.1, h - top - 0.07, 0)
        for k in range(3):
            z = 0.1 + k * (h - 0.25) / 3
            t.box_z(x, (d - 0.1) / 2 + 0.005, z, dw - 0.04, 0.01, (h - 0.25) / 3 - 0.02, 1)
    if rng.random() < 0.5:
        t.box_z(0, -d / 2 + 0.03, h * 0.35, w - 0.1, 0.02, h * 0.6 - top, 1)
    return t


def build_bed(rng: U) -> Template:
    t = Template("bed", BED, n_materials=3)
    w = rng.choice([rng.uniform(0.9, 1.1), rng.uniform(1.35, 1.9)])
    ln = rng.uniform(1.95, 2.2)
    fh = rng.uniform(0.2, 0.4)
    t.box_z(0, 0, 0.0, w, ln, fh, 0)
    mt = rng.uniform(0.15, 0.25)
    t.box_z(0, 0.02, fh, w - 0.04, ln - 0.08, mt, 1)
    hb_h, hb_t = rng.uniform(0.8, 1.3), rng.uniform(0.05, 0.1)
    t.box_z(0, -ln / 2 - hb_t / 2, 0.0, w + 0.04, hb_t, hb_h, 0)
    n_p = 1 if w < 1.2 else 2
    pw = (w - 0.1) / n_p - 0.05
    for k in range(n_p):
        x = -w / 2 + 0.05 + (k + 0.5) * (w - 0.1) / n_p
        t.box_z(x, -ln / 2 + 0.25, fh + mt, pw, rng.uniform(0.3, 0.42), rng.uniform(0.1, 0.16), 2)
    if rng.random() < 0.7:
        bl = ln * rng.uniform(0.5, 0.75)
        t.box_z(0, ln / 2 - bl / 2 + 0.01, fh + mt - 0.1, w + 0.02, bl, 0.12, 2)
    return t


def build_sofa(rng: U) -> Template:
    t = Template("sofa", SOFA, n_materials=2)
    w, d = rng.uniform(1.3, 2.4), rng.uniform(0.8, 1.0)
    legs = rng.uniform(0.0, 0.12) if rng.random() < 0.5 else 0.0
    base = rng.uniform(0.2, 0.3)
    if legs > 0:
        _legs(t, rng, w - 0.1, d - 0.1, legs, 0.0, 1)
    t.box_z(0, 0, legs, w, d, base, 0)
    bt, bh = rng.uniform(0.15, 0.25), rng.uniform(0.7, 0.95)
    t.box_z(0, -d / 2 + bt / 2, legs + base, w, bt, bh - legs - base, 0)
    aw, ah = rng.uniform(0.1, 0.25), rng.uniform(0.55, 0.7)
    for sx in (-1, 1):
        t.box_z(sx * (w / 2 - aw / 2), bt / 2, legs + base, aw, d - bt, ah - legs - base, 0)
    n = int(rng.integers(1, 4))
    cw = (w - 2 * aw) / n
    for k in range(n):
        x = -w / 2 + aw + (k + 0.5) * cw
        t.box_z(x, bt / 2, legs + base, cw - 0.01, d - bt - 0.01, rng.uniform(0.1, 0.16), 0)
    return t


def build_bookshelf(rng: U) -> Template:
    t = Template("bookshelf", BOOKSHELF, n_materials=4)
    w, d, h = rng.uniform(0.6, 1.3), rng.uniform(0.25, 0.4), rng.uniform(0.9, 2.1)
    th = rng.uniform(0.018, 0.03)
    for sx in (-1, 1):
        t.box_z(sx * (w / 2 - th / 2), 0, 0, th, d, h, 0)
    t.box_z(0, -d / 2 + 0.005, 0, w - 2 * th, 0.01, h, 0)
    n = max(2, int(h / rng.uniform(0.28, 0.4)))
    gap = (h - th) / n
    for k in range(n + 1):
        t.box_z(0, 0.005, k * gap if k < n else h - th, w - 2 * th, d - 0.01, th, 0)
    for k in range(n):
        x = -w / 2 + th
        z0 = k * gap + th
        while rng.random() < 0.92:
            bw = rng.uniform(0.015, 0.05)
            if x + bw > w / 2 - th - 0.002:
                break
            bh = min(gap - th - 0.01, rng.uniform(0.15, 0.3))
            bd = rng.uniform(0.6, 0.9) * (d - 0.02)
            if rng.random() < 0.85:
                t.box_z(x + bw / 2, 0.01, z0, bw * 0.98, bd, bh, int(rng.integers(1, 4)))
            x += bw
    return t


def build_cabinet(rng: U) -> Template:
    t = Template("cabinet", CABINET, n_materials=2)
    kind = rng.choice(["low", "tall", "wide"])
    w = {"low": rng.uniform(0.4, 0.9), "tall": rng.uniform(0.6, 1.2),
         "wide": rng.uniform(1.0, 1.8)}[kind]
    h = {"low": rng.uniform(0.45, 0.8), "tall": rng.uniform(1.6, 2.1),
         "wide": rng.uniform(0.6, 1.0)}[kind]
    d = rng.uniform(0.35, 0.6)
    plinth = rng.uniform(0.0, 0.1)
    if plinth > 0.03:
        t.box_z(0, -0.03, 0, w - 0.04, d - 0.06, plinth, 1)
    else:
        plinth = 0.0
    t.box_z(0, -0.01, plinth, w, d - 0.02, h - plinth, 0)
    n = int(rng.integers(1, 4))
    dw = w / n
    drawers = rng.random() < 0.4
    for k in range(n):
        x = -w / 2 + (k + 0.5) * dw
        if drawers:
            m = int(rng.integers(2, 5))
            dh = (h - plinth) / m
            for j in range(m):
                z = plinth + j * dh
                t.box_z(x, d / 2 - 0.005, z + 0.005, dw - 0.01, 0.012, dh - 0.01, 0)
                t.box_z(x, d / 2 + 0.01, z + dh / 2, min(0.12, dw * 0.4), 0.02, 0.02, 1)
        else:
            t.box_z(x, d / 2 - 0.005, plinth + 0.005, dw - 0.01, 0.012, h - plinth - 0.01, 0)
            hx = x + (dw / 2 - 0.05) * (1 if k % 2 else -1)
            t.box_z(hx, d / 2 + 0.01, plinth + (h - plinth) * 0.45, 0.02, 0.02, 0.12, 1)
    return t


def build_counter(rng: U) -> Template:
    t = Template("counter", COUNTER, n_materials=3)
    w, d, h = rng.uniform(1.2, 3.0), rng.uniform(0.55, 0.65), rng.uniform(0.86, 0.92)
    top = rng.uniform(0.025, 0.045)
    t.box_z(0, -0.05, 0, w - 0.02, d - 0.12, 0.1, 2)
    t.box_z(0, -0.02, 0.1, w - 0.02, d - 0.06, h - top - 0.1, 1)
    t.box_z(0, 0, h - top, w, d, top, 0)
    n = max(1, int(w / rng.uniform(0.4, 0.6)))
    dw = (w - 0.02) / n
    for k in range(n):
        x = -w / 2 + 0.01 + (k + 0.5) * dw
        t.box_z(x, d / 2 - 0.045, 0.11, dw - 0.01, 0.012, h - top - 0.13, 1)
    return t


def build_sink(rng: U, on_counter: bool) -> Template:
    t = Template("sink", SINK, n_materials=2)
    w, d = rng.uniform(0.4, 0.7), rng.uniform(0.35, 0.48)
    if on_counter:
        z0 = 0.0
    else:
        z0 = rng.uniform(0.7, 0.8)
        t.cyl_z(0, -d / 2 + 0.12, 0, rng.uniform(0.12, 0.2), z0 - 0.1, 0)
    base = rng.uniform(0.1, 0.18) if not on_counter else 0.015
    rim, rh = 0.04, rng.uniform(0.04, 0.08)
    zb = z0 - 0.1 if not on_counter else z0
    t.box_z(0, 0, zb, w, d, base if not on_counter else 0.015, 0)
    zr = zb + (base if not on_counter else 0.015)
    for sy in (-1, 1):
        t.box_z(0, sy * (d / 2 - rim / 2), zr, w, rim, rh, 0)
    for sx in (-1, 1):
        t.box_z(sx * (w / 2 - rim / 2), 0, zr, rim, d - 2 * rim, rh, 0)
    t.cyl_z(0, -d / 2 + rim / 2, zr + rh, 0.03, rng.uniform(0.12, 0.25), 1)
    return t


def build_refrigerator(rng: U) -> Template:
    t = Template("refrigerator", REFRIGERATOR, n_materials=2)
    w, d, h = rng.uniform(0.6, 0.9), rng.uniform(0.6, 0.75), rng.uniform(1.5, 1.95)
    t.box_z(0, -0.02, 0, w, d - 0.04, h, 0)
    split = h * rng.uniform(0.3, 0.4)
    t.box_z(0, d / 2 - 0.025, 0.02, w - 0.01, 0.04, split - 0.03, 0)
    t.box_z(0, d / 2 - 0.025, split + 0.01, w - 0.01, 0.04, h - split - 0.02, 0)
    x = w / 2 - 0.06
    t.box_z(x, d / 2 + 0.02, split - 0.35, 0.025, 0.03, 0.3, 1)
    t.box_z(x, d / 2 + 0.02, split + 0.08, 0.025, 0.03, 0.35, 1)
    return t


def build_toilet(rng: U) -> Template:
    t = Template("toilet", TOILET, n_materials=2)
    tw, td = rng.uniform(0.36, 0.48), rng.uniform(0.15, 0.22)
    t.box_z(0, -0.3 + td / 2, 0.38, tw, td, rng.uniform(0.3, 0.42), 0)
    bd = rng.uniform(0.34, 0.42)
    t.box_z(0, -0.3 + td + 0.1, 0, 0.22, 0.2, 0.3, 0)
    t.cyl_z(0, -0.3 + td + 0.04 + bd / 2, 0.2, bd, 0.2, 0)
    t.cyl_z(0, -0.3 + td + 0.04 + bd / 2, 0.4, bd + 0.02, 0.025, 1)
    return t


def build_bathtub(rng: U) -> Template:
    t = Template("bathtub", BATHTUB, n_materials=2)
    w, d, h = rng.uniform(1.5, 1.8), rng.uniform(0.7, 0.85), rng.uniform(0.5, 0.6)
    wall = rng.uniform(0.06, 0.1)
    t.box_z(0, 0, 0, w, d, 0.12, 0)
    for sy in (-1, 1):
        t.box_z(0, sy * (d / 2 - wall / 2), 0.12, w, wall, h - 0.12, 0)
    for sx in (-1, 1):
        t.box_z(sx * (w / 2 - wall / 2), 0, 0.12, wall, d - 2 * wall, h - 0.12, 0)
    t.cyl_z(-w / 2 + wall + 0.05, -d / 2 + wall / 2, h, 0.04, 0.15, 1)
    return t


def build_other(rng: U) -> Template:
    t = Template("otherfurniture", OTHER, n_materials=2)
    kind = rng.choice(["ottoman", "bin", "stool", "crate"])
    if kind == "ottoman":
        s, h = rng.uniform(0.4, 0.7), rng.uniform(0.35, 0.45)
        if rng.random() < 0.5:
            t.cyl_z(0, 0, 0, s, h, 0)
        else:
            t.box_z(0, 0, 0, s, s * rng.uniform(0.7, 1.0), h, 0)
    elif kind == "bin":
        dia, h = rng.uniform(0.25, 0.4), rng.uniform(0.35, 0.7)
        t.cyl_z(0, 0, 0, dia, h, 0)
        t.cyl_z(0, 0, h, dia + 0.02, 0.03, 1)
    elif kind == "stool":
        dia, h = rng.uniform(0.3, 0.4), rng.uniform(0.45, 0.75)
        _legs(t, rng, dia * 0.8, dia * 0.8, h - 0.04, 0.0, 1)
        t.cyl_z(0, 0, h - 0.04, dia, 0.04, 0)
    else:
        w, d, h = rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.9)
        t.box_z(0, 0, 0, w, d, h, 0)
        t.box_z(0, d / 2, h * 0.7, w * 0.5, 0.02, 0.05, 1)
    return t


def build_picture(rng: U) -> Template:
    t = Template("picture", PICTURE, n_materials=2)
    w, h, th = rng.uniform(0.25, 1.2), rng.uniform(0.25, 0.9), rng.uniform(0.015, 0.04)
    fr = rng.uniform(0.01, 0.06)
    t.box(0, 0, 0, w, th, h, 0)
    t.box(0, th / 2 + 0.003, 0, w - 2 * fr, 0.006, h - 2 * fr, 1)
    return t


def build_door(rng: U) -> Template:
    t = Template("door", DOOR, n_materials=2)
    w, h = rng.uniform(0.78, 0.95), rng.uniform(1.98, 2.12)
    th = 0.04
    t.box_z(0, 0.0, 0, w, th, h, 0)
    tw = rng.uniform(0.04, 0.09)
    for sx in (-1, 1):
        t.box_z(sx * (w / 2 + tw / 2), 0.0, 0, tw, th + 0.02, h + tw, 1)
    t.box_z(0, 0.0, h, w, th + 0.02, tw, 1)
    hx = (w / 2 - 0.07) * rng.choice([-1, 1])
    t.box_z(hx, th / 2 + 0.03, 0.95, 0.12, 0.02, 0.025, 1)
    t.box_z(hx, th / 2 + 0.01, 0.93, 0.05, 0.02, 0.07, 1)
    return t


def build_window(rng: U, sill_z: float, w: float, h: float) -> Template:
    t = Template("window", WINDOW, n_materials=2)
    fr = rng.uniform(0.04, 0.08)
    t.box_z(0, -0.01, sill_z, w, 0.04, h, 1)
    for sx in (-1, 1):
        t.box_z(sx * (w / 2 - fr / 2), 0.0, sill_z, fr, 0.06, h, 0)
    for z in (sill_z, sill_z + h - fr):
        t.box_z(0, 0.0, z, w - 2 * fr, 0.06, fr, 0)
    if rng.random() < 0.6:
        t.box_z(0, 0.0, sill_z, 0.03, 0.055, h, 0)
    sd = rng.uniform(0.1, 0.2)
    t.box_z(0, sd / 2 - 0.03, sill_z - 0.03, w + 0.1, sd + 0.06, 0.03, 0)
    return t


def build_curtain(rng: U, w: float, top: float, bottom: float, label: int = CURTAIN
                  ) -> Template:
    t = Template("curtain" if label == CURTAIN else "shower curtain", label, n_materials=2)
    pleat = rng.uniform(0.08, 0.15)
    n = max(2, int(w / pleat))
    pw = w / n
    th = rng.uniform(0.015, 0.03)
    for k in range(n):
        y = (0.03 if k % 2 else 0.0) - 0.015
        t.box_z(-w / 2 + (k + 0.5) * pw, y, bottom, pw * 1.02, th, top - bottom - 0.04, 0)
    t.box_z(0, -0.015, top - 0.04, w + 0.1, 0.025, 0.025, 1)
    return t


_FREE_BUILDERS = {
    CABINET: build_cabinet, BED: build_bed, CHAIR: build_chair, SOFA: build_sofa,
    TABLE: build_table, BOOKSHELF: build_bookshelf, DESK: build_desk,
    REFRIGERATOR: build_refrigerator, TOILET: build_toilet, BATHTUB: build_bathtub,
    OTHER: build_other, COUNTER: build_counter,
}

# Room archetypes: (weight, side range, class weights). Mixed rooms draw from everything.
_ARCHETYPES: dict[str, tuple[float, tuple[float, float], dict[int, float]]] = {
    "bedroom": (1.0, (3.0, 6.0), {BED: 3, CABINET: 2, DESK: 1, CHAIR: 1, BOOKSHELF: 1,
                                  OTHER: 1, SOFA: 0.3, TABLE: 0.5}),
    "living": (1.0, (3.5, 8.0), {SOFA: 3, TABLE: 2, CHAIR: 1.5, BOOKSHELF: 1.5, CABINET: 1.5,
                                 OTHER: 1.5, DESK: 0.5}),
    "kitchen": (0.8, (3.0, 6.5), {COUNTER: 3, REFRIGERATOR: 2, TABLE: 2, CABINET: 2,
                                  CHAIR: 1, OTHER: 1}),
    "bathroom": (0.8, (3.0, 4.5), {TOILET: 3, SINK: 3, BATHTUB: 2, CABINET: 1.5, OTHER: 1,
                                   COUNTER: 0.5}),
    "office": (0.8, (3.0, 8.0), {DESK: 3, CHAIR: 2, BOOKSHELF: 2, CABINET: 2, TABLE: 1,
                                 OTHER: 1, SOFA: 0.5, REFRIGERATOR: 0.2}),
    "mixed": (1.2, (3.0, 8.0), {c: 1.0 for c in (CABINET, BED, CHAIR, SOFA, TABLE, BOOKSHELF,
                                                 DESK, REFRIGERATOR, TOILET, SINK, BATHTUB,
                                                 OTHER, COUNTER)}),
}


# ---------------------------------------------------------------------------------------
# Geometry of placement
# ---------------------------------------------------------------------------------------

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
        from eprecon.data.synthetic.scene import polygon_edge_distance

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


def _table_chairs(pl: _Placer, table_parts: list[Part], rng: U, n_max: int) -> int:
    """Chairs around a table (or in front of a desk), each facing its centre."""
    top = max(table_parts, key=lambda p: p.z_range[1] * 10 + p.size[0] * p.size[1])
    cx, cy = top.center[0], top.center[1]
    yaw = top.yaw
    hx, hy = top.size[0] / 2, top.size[1] / 2
    slots = []
    for side in range(4):
        ang = yaw + side * math.pi / 2
        extent = hy if side % 2 == 0 else hx
        along = hx if side % 2 == 0 else hy
        n = 1 if along < 0.6 else 2
        for k in range(n):
            off = 0.0 if n == 1 else (k - 0.5) * along
            slots.append((ang, extent, off))
    order = rng.permutation(len(slots))
    placed = 0
    chair = build_chair(rng)
    _clo, chi = chair.bounds()
    mats = pl.new_materials(chair.n_materials)
    for i in order:
        if placed >= n_max:
            break
        ang, extent, off = slots[i]
        # The chair's front (+y) must face the table: chair yaw = ang + pi (outward normal
        # of this side is at angle ang - pi/2 from +x... expressed via direction vectors).
        out_dir = np.array([-math.sin(ang), math.cos(ang)])  # side normal, away from centre
        tangent = np.array([math.cos(ang), math.sin(ang)])
        for tuck in (rng.uniform(-0.12, 0.05), 0.08, 0.2):
            dist = extent + chi[1] + tuck
            p = np.array([cx, cy]) - out_dir * -dist + tangent * off
            chair_yaw = math.atan2(-out_dir[1], -out_dir[0]) - math.pi / 2
            parts = place_template(chair, p[0], p[1], 0.0, chair_yaw + rng.normal(0, 0.08),
                                   len(pl.objects) + 1, mats)
            if pl.fits(parts, False):
                pl.commit(chair, parts)
                placed += 1
                chair = build_chair(rng) if rng.random() < 0.2 else chair
                break
    return placed


def random_layout(rng: U, cfg: LayoutConfig, object_budget: int | None = None
                  ) -> tuple[Room, list[Part], list[SceneObject], list, list[Part], str]:
    """Draw a room and furnish it.

    Returns:
        room, parts, objects, materials, blockers (reserved door-swing boxes), archetype.
    """
    names = list(_ARCHETYPES)
    weights = np.array([_ARCHETYPES[n][0] for n in names])
    arch = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    _, side, class_w = _ARCHETYPES[arch]
    side = (max(side[0], cfg.side_m[0]), min(side[1], cfg.side_m[1]))
    if side[0] > side[1]:
        side = cfg.side_m
    polygon = random_room_polygon(rng, side, cfg.l_shape_prob)
    height = float(rng.uniform(*cfg.height_m))
    materials: list = [random_material(rng) for _ in range(3)]
    room = Room(polygon, height, 0, 1, 2)
    pl = _Placer(room, rng, materials)
    area = float(np.prod(polygon.max(0) - polygon.min(0)))
    lo_n, hi_n = cfg.objects
    budget = object_budget if object_budget is not None else int(
        np.clip(rng.integers(lo_n, hi_n + 1) * min(1.0, 0.35 + area / 40.0), lo_n, hi_n))

    # Doors first (with a reserved swing area), then windows and their curtains.
    for _ in range(int(rng.integers(1, 3))):
        t = build_door(rng)
        parts = pl.try_wall(t, embedded=True)
        if parts is not None:
            pl.commit(t, parts)
            leaf = parts[0]
            c, s = math.cos(leaf.yaw), math.sin(leaf.yaw)
            fwd = np.array([-s, c]) * 0.5
            pl.blockers.append(Part(BOX, (leaf.center[0] + fwd[0], leaf.center[1] + fwd[1],
                                          1.0), (leaf.size[0] + 0.1, 0.95, 2.0), leaf.yaw,
                                    0, 0, -1, 0))
    n_win = int(rng.integers(0, 4))
    for _ in range(n_win):
        if len(pl.objects) >= budget:
            break
        sill = float(rng.uniform(0.6, 1.1))
        top = float(min(height - 0.15, sill + rng.uniform(0.8, 1.6)))
        t = build_window(rng, sill, float(rng.uniform(0.6, 2.0)), top - sill)
        parts = pl.try_wall(t, embedded=True)
        if parts is None:
            continue
        pl.commit(t, parts)
        if rng.random() < 0.65 and len(pl.objects) < budget:
            frame = parts[1]
            wall_yaw = frame.yaw
            wlen = max(p.size[0] for p in parts)
            if rng.random() < 0.5:
                panels = [(wlen + 0.3, 0.0)]
            else:
                pw = float(rng.uniform(0.3, 0.5))
                panels = [(pw, -(wlen / 2 + pw / 2 - 0.1)), (pw, wlen / 2 + pw / 2 - 0.1)]
            ct = build_curtain(rng, panels[0][0], height - 0.05,
                               float(rng.choice([0.02, sill - 0.1])))
            if len(panels) == 2:
                extra = build_curtain(rng, panels[1][0], height - 0.05, ct.parts[0][1][2] -
                                      ct.parts[0][2][2] / 2)
                shifted = Template(ct.name, ct.label, n_materials=2)
                for kind, c0, sz, y0, m in ct.parts:
                    shifted.parts.append((kind, (c0[0] + panels[0][1], *c0[1:]), sz, y0, m))
                for kind, c0, sz, y0, m in extra.parts:
                    shifted.parts.append((kind, (c0[0] + panels[1][1], *c0[1:]), sz, y0, m))
                ct = shifted
            cc, ss = math.cos(wall_yaw), math.sin(wall_yaw)
            normal = np.array([-ss, cc])
            # In front of the sill (the window's most protruding part), on the wall line.
            on_wall = np.asarray(parts[0].center[:2]) + normal * 0.01
            pos = on_wall + normal * (t.bounds()[1][1] + 0.05 + float(rng.uniform(0, 0.04)))
            cparts = place_template(ct, pos[0], pos[1], 0.0, wall_yaw, len(pl.objects) + 1,
                                    pl.new_materials(2))
            if pl.fits(cparts, False):
                pl.commit(ct, cparts)

    classes = list(class_w)
    cw = np.array([class_w[c] for c in classes], dtype=np.float64)
    counts: dict[int, int] = {}
    max_per = {BED: 2, SOFA: 2, REFRIGERATOR: 1, TOILET: 2, BATHTUB: 1, COUNTER: 2, SINK: 2}
    n_pictures = int(rng.integers(0, 4))
    tries = 0
    while len(pl.objects) < budget - min(n_pictures, budget // 4) and tries < budget * 3:
        tries += 1
        cls = classes[int(rng.choice(len(classes), p=cw / cw.sum()))]
        if counts.get(cls, 0) >= max_per.get(cls, 4):
            continue
        if cls == SINK:
            counters = [o for o in pl.objects if o.label == COUNTER]
            if counters and rng.random() < 0.7:
                top = [p for p in pl.parts if p.instance == counters[-1].instance][2]
                t = build_sink(rng, on_counter=True)
                c, s = math.cos(top.yaw), math.sin(top.yaw)
                off = rng.uniform(-0.3, 0.3) * max(0.0, top.size[0] - 0.8)
                x = top.center[0] + c * off
                y = top.center[1] + s * off
                parts = place_template(t, x, y, top.z_range[1], top.yaw, len(pl.objects) + 1,
                                       pl.new_materials(2))
                if not pl.fits(parts, False):
                    continue
            else:
                t = build_sink(rng, on_counter=False)
                parts = pl.try_wall(t, gap=(0.0, 0.02))
        elif cls in (CHAIR, OTHER) and rng.random() < 0.5:
            t = _FREE_BUILDERS[cls](rng)
            parts = pl.try_free(t)
        elif cls == TABLE:
            t = build_table(rng)
            center = np.mean(room.polygon, axis=0)
            parts = pl.try_free(t, near=center if rng.random() < 0.6 else None)
            if parts is not None:
                pl.commit(t, parts)
                counts[cls] = counts.get(cls, 0) + 1
                if t.parts[0][2][2] < 0.06 and t.parts[0][1][2] > 0.6:  # dining height
                    _table_chairs(pl, parts, rng, min(int(rng.integers(0, 5)),
                                                      budget - len(pl.objects)))
                continue
        elif cls == DESK:
            t = build_desk(rng)
            parts = pl.try_wall(t, gap=(0.0, 0.05))
            if parts is not None:
                pl.commit(t, parts)
                counts[cls] = counts.get(cls, 0) + 1
                if rng.random() < 0.8 and len(pl.objects) < budget:
                    _desk_chair(pl, parts, rng)
                continue
        else:
            t = _FREE_BUILDERS[cls](rng)
            parts = pl.try_wall(t, gap=(0.0, 0.06))
            if parts is None and cls in (TABLE, OTHER, SOFA, BED):
                parts = pl.try_free(t)
        if parts is None:
            continue
        pl.commit(t, parts)
        counts[cls] = counts.get(cls, 0) + 1
        if cls == BATHTUB and rng.random() < 0.5 and len(pl.objects) < budget:
            _shower_curtain(pl, parts, rng, height)

    for _ in range(n_pictures * 3):
        if len(pl.objects) >= budget or n_pictures <= 0:
            break
        t = build_picture(rng)
        z = float(rng.uniform(1.2, min(1.9, height - 0.6)))
        parts = pl.try_wall(t, z=z, gap=(0.0, 0.005))
        if parts is not None:
            pl.commit(t, parts)
            n_pictures -= 1
    return room, pl.parts, pl.objects, pl.materials, pl.blockers, arch


def _desk_chair(pl: _Placer, desk_parts: list[Part], rng: U) -> None:
    top = desk_parts[0]
    chair = build_chair(rng)
    _, chi = chair.bounds()
    c, s = math.cos(top.yaw), math.sin(top.yaw)
    front = np.array([-s, c])
    mats = pl.new_materials(chair.n_materials)
    for tuck in (rng.uniform(-0.15, 0.05), 0.1, 0.25):
        p = np.array(top.center[:2]) + front * (top.size[1] / 2 + chi[1] + tuck)
        parts = place_template(chair, p[0], p[1], 0.0, top.yaw + math.pi + rng.normal(0, 0.15),
                               len(pl.objects) + 1, mats)
        if pl.fits(parts, False):
            pl.commit(chair, parts)
            return


def _shower_curtain(pl: _Placer, tub_parts: list[Part], rng: U, height: float) -> None:
    base = tub_parts[0]
    t = build_curtain(rng, base.size[0] * 0.95, min(2.05, height - 0.1),
                      tub_parts[1].z_range[1] + 0.15, label=SHOWER_CURTAIN)
    c, s = math.cos(base.yaw), math.sin(base.yaw)
    front = np.array([-s, c])
    p = np.array(base.center[:2]) + front * (base.size[1] / 2 - 0.06)
    parts = place_template(t, p[0], p[1], 0.0, base.yaw, len(pl.objects) + 1,
                           pl.new_materials(2))
    if pl.fits(parts, False):
        pl.commit(t, parts)


def build_scene(rng: U, cfg: LayoutConfig, seed: int = 0, scene_index: int = 0,
                preset: str = "", object_budget: int | None = None) -> Scene:
    """A furnished random room as a `Scene` (lights are added by the renderer's setup)."""
    room, parts, objects, materials, blockers, arch = random_layout(rng, cfg, object_budget)
    return Scene(room=room, parts=tuple(parts), objects=tuple(objects),
                 materials=tuple(materials), seed=seed, scene_index=scene_index, preset=preset,
                 extras={"archetype": arch, "blockers": blockers})


def drop_object(scene: Scene, instance: int) -> Scene:
    """The scene without one object; instances and object ids are renumbered densely."""
    keep = [o for o in scene.objects if o.instance != instance]
    remap = {o.instance: i + 1 for i, o in enumerate(keep)}
    objects = tuple(SceneObject(o.name, o.label, remap[o.instance], remap[o.instance] - 1)
                    for o in keep)
    parts = tuple(Part(p.kind, p.center, p.size, p.yaw, p.label, remap[p.instance],
                       remap[p.instance] - 1, p.material)
                  for p in scene.parts if p.instance != instance)
    return Scene(scene.room, parts, objects, scene.materials, scene.lights, scene.seed,
                 scene.scene_index, scene.preset, scene.version, dict(scene.extras))
