"""Random rooms and furniture: builders of multi-part objects and a collision-free placer.

Objects are built in a local frame (x: width, y: depth with the front facing +y, z up
from the floor) from boxes and cylinders, then placed with a position and a yaw: against
a wall facing the room, around a table, on a counter, on a wall (pictures, doors,
windows, curtains) or free-standing. A placement is accepted only if no part of the new
object overlaps a part of an earlier one in 3D (oriented footprints, rotation about z,
and height ranges) and every part stays inside the room (doors and windows are embedded
in the wall by design).

The object builders are in `objects`, the placement geometry and the placer in
`placement`; this module draws the room and the furnishing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from eprecon.data.synthetic.materials import random_material
from eprecon.data.synthetic.objects import (
    _FREE_BUILDERS,
    BATHTUB,
    BED,
    BOOKSHELF,
    CABINET,
    CHAIR,
    COUNTER,
    DESK,
    OTHER,
    REFRIGERATOR,
    SHOWER_CURTAIN,
    SINK,
    SOFA,
    TABLE,
    TOILET,
    WALL_EMBEDDED,
    Template,
    U,
    build_chair,
    build_curtain,
    build_desk,
    build_door,
    build_picture,
    build_sink,
    build_table,
    build_wall_cabinet,
    build_window,
)
from eprecon.data.synthetic.placement import (
    _Placer,
    parts_inside_room,
    parts_overlap,
    place_template,
    random_room_polygon,
)
from eprecon.data.synthetic.scene import BOX, Part, Room, Scene, SceneObject

__all__ = [
    "WALL_EMBEDDED",
    "LayoutConfig",
    "build_scene",
    "drop_object",
    "parts_inside_room",
    "parts_overlap",
    "random_layout",
]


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
        wall_cabinet_prob: the probability that a counter against a wall gets upper
            cabinets over it along its whole width, 45-60 cm above its top, as kitchens
            have (0: never; then no random number is drawn for it, so the rooms of
            configs without it stay as they were).
    """

    side_m: tuple[float, float] = (3.0, 8.0)
    height_m: tuple[float, float] = (2.4, 3.2)
    l_shape_prob: float = 0.35
    objects: tuple[int, int] = (5, 25)
    max_attempts: int = 30
    wall_cabinet_prob: float = 0.0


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
        if (cls == COUNTER and cfg.wall_cabinet_prob > 0 and len(pl.objects) < budget
                and rng.random() < cfg.wall_cabinet_prob):
            _wall_cabinets(pl, parts, rng, height)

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


def _wall_cabinets(pl: _Placer, counter_parts: list[Part], rng: U, height: float) -> None:
    """Upper cabinets over a counter placed against a wall: as wide as its top, their
    backs on the wall the counter's back is on."""
    top = counter_parts[2]
    bottom = top.z_range[1] + float(rng.uniform(0.45, 0.6))
    tall = min(float(rng.uniform(0.6, 0.8)), height - bottom - 0.05)
    if tall < 0.35:
        return
    t = build_wall_cabinet(rng, top.size[0], tall)
    lo, _ = t.bounds()
    c, s = math.cos(top.yaw), math.sin(top.yaw)
    back = -top.size[1] / 2 - lo[1]  # the cabinet's back on the counter top's back
    x = top.center[0] - s * back
    y = top.center[1] + c * back
    parts = place_template(t, x, y, bottom, top.yaw, len(pl.objects) + 1,
                           pl.new_materials(t.n_materials))
    if pl.fits(parts, False):
        pl.commit(t, parts)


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
