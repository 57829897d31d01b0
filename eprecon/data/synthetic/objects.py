"""Builders of the multi-part objects a room is furnished with, in a local frame (x: width,
y: depth with the front facing +y, z up from the floor), from boxes and cylinders."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from eprecon.data.synthetic.scene import BOX, CYLINDER

# NYU40 ids of the classes the generator places.
CABINET, BED, CHAIR, SOFA, TABLE, DOOR, WINDOW, BOOKSHELF, PICTURE, COUNTER = (
    3, 4, 5, 6, 7, 8, 9, 10, 11, 12)
DESK, CURTAIN, REFRIGERATOR, SHOWER_CURTAIN, TOILET, SINK, BATHTUB, OTHER = (
    14, 16, 24, 28, 33, 34, 36, 39)
# Classes whose parts sit in the wall plane by design (exempt from the inside test).
WALL_EMBEDDED = (DOOR, WINDOW)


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


def build_wall_cabinet(rng: U, width: float, height: float) -> Template:
    """An upper kitchen cabinet `width` wide and `height` tall (metres), 30-36 cm deep,
    hung by its back; the local origin at the middle of its bottom, +y its front."""
    t = Template("cabinet", CABINET, n_materials=2)
    d = rng.uniform(0.30, 0.36)
    t.box_z(0, 0, 0, width, d, height, 0)
    n = max(1, int(width / rng.uniform(0.4, 0.6)))
    dw = width / n
    for k in range(n):
        x = -width / 2 + (k + 0.5) * dw
        t.box_z(x, d / 2 + 0.006, 0.005, dw - 0.01, 0.012, height - 0.01, 0)
        hx = x + (dw / 2 - 0.05) * (1 if k % 2 else -1)
        t.box_z(hx, d / 2 + 0.02, 0.06, 0.02, 0.02, 0.12, 1)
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
