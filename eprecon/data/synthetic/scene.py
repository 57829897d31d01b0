"""Scene description of the generator: a prism room plus furniture parts, exact SDF, mesh.

A scene is a room (a simple polygon in the floor plane, extruded from z = 0 to
`height`) and a list of parts (boxes and z-aligned cylinders, rotated about +z only).
Everything ground truth needs is derived from this description, exactly:

- `scene_sdf`: signed distance, metres, positive in free space (inside the room and
  outside every part), the minimum of the room's and the parts' distances.
- `scene_labels_at`: NYU40 id and instance id of the surface that gives that minimum.
- `scene_mesh`: a triangle mesh with edges of at most `max_edge_m`, one surface id per
  face, so per-vertex labels are dense enough for mesh-based evaluation.

Instance convention (the generator's, documented for ground truth): every thing object
(furniture, door, window, picture, curtain) has a unique `instance` >= 1 and
`object_id = instance - 1`, as ScanNet's instance images hold `objectId + 1`. Wall,
floor and ceiling are stuff: their surfaces carry `instance = 0` everywhere (instance
images, `scene_labels_at`), while the aggregation file still lists them as objects
(one per wall segment, one floor, one ceiling) with object ids after the things, as
ScanNet's aggregation does.

World frame: z up, metres, the floor at z = 0 (as ScanNet meshes).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from eprecon.data.labels import CEILING_ID

BOX = "box"
CYLINDER = "cylinder"
WALL_ID = 1
FLOOR_ID = 2
GENERATOR_VERSION = "1"


@dataclass(frozen=True)
class Part:
    """One solid primitive of an object.

    Attributes:
        kind: "box" or "cylinder" (z-aligned; `size[0]` is the diameter, `size[1]` equal).
        center: (3,) world position of the part's centre, metres.
        size: (3,) full extents along the part's own x, y, z axes, metres.
        yaw: rotation about +z of the part's axes, radians.
        label: NYU40 id.
        instance: instance id of its object (>= 1).
        object_id: aggregation object id (= instance - 1).
        material: index into `Scene.materials`.
    """

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    label: int
    instance: int
    object_id: int
    material: int

    def corners_2d(self) -> np.ndarray:
        """(4, 2) float64 footprint corners, metres (cylinders: their bounding square)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        hx, hy = self.size[0] / 2, self.size[1] / 2
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array(self.center[:2])

    @property
    def z_range(self) -> tuple[float, float]:
        return (self.center[2] - self.size[2] / 2, self.center[2] + self.size[2] / 2)


@dataclass(frozen=True)
class SceneObject:
    """One thing object: a name (what the builder made) and its class and ids."""

    name: str
    label: int
    instance: int
    object_id: int


@dataclass(frozen=True)
class Room:
    """A prism room.

    Attributes:
        polygon: (K, 2) float64 floor polygon, counter-clockwise, metres.
        height: floor-to-ceiling, metres.
        wall_material, floor_material, ceiling_material: indices into `Scene.materials`.
    """

    polygon: np.ndarray
    height: float
    wall_material: int = 0
    floor_material: int = 0
    ceiling_material: int = 0


@dataclass(frozen=True)
class Scene:
    """The generator's exact description of a scene (what `scene.json` stores)."""

    room: Room
    parts: tuple[Part, ...]
    objects: tuple[SceneObject, ...]
    materials: tuple = ()
    lights: tuple = ()
    seed: int = 0
    scene_index: int = 0
    preset: str = ""
    version: str = GENERATOR_VERSION
    extras: dict = field(default_factory=dict, compare=False)


# ---------------------------------------------------------------------------------------
# 2D polygon helpers
# ---------------------------------------------------------------------------------------

def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test.

    Args:
        points: (N, 2) float64. polygon: (K, 2) float64.
    Returns:
        (N,) bool.
    """
    x, y = points[:, 0:1], points[:, 1:2]
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    dy = np.where(b[:, 1] == a[:, 1], 1e-300, b[:, 1] - a[:, 1])
    x_at = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / dy
    return (np.count_nonzero(crosses & (x < x_at), axis=1) % 2) == 1


def polygon_edge_distance(points: np.ndarray, polygon: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Unsigned distance to the polygon's boundary and the nearest edge's index.

    Args:
        points: (N, 2) float64 metres. polygon: (K, 2).
    Returns:
        distance (N,) float64 metres; edge (N,) int64 in [0, K), edge k joins
        vertex k to vertex k + 1.
    """
    a = polygon[None, :, :]
    ab = np.roll(polygon, -1, axis=0)[None] - a
    ap = points[:, None, :] - a
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    d2 = ((ap - t[..., None] * ab) ** 2).sum(-1)
    edge = np.argmin(d2, axis=1)
    return np.sqrt(d2[np.arange(len(points)), edge]), edge


# ---------------------------------------------------------------------------------------
# Exact signed distances
# ---------------------------------------------------------------------------------------

def _part_arrays(parts: tuple[Part, ...] | list[Part]) -> dict[str, np.ndarray]:
    return {
        "center": np.array([p.center for p in parts], dtype=np.float64).reshape(-1, 3),
        "half": np.array([p.size for p in parts], dtype=np.float64).reshape(-1, 3) / 2,
        "yaw": np.array([p.yaw for p in parts], dtype=np.float64),
        "cyl": np.array([p.kind == CYLINDER for p in parts], dtype=bool),
    }


def part_sdf(part: Part, points: np.ndarray) -> np.ndarray:
    """Exact signed distance to one part, positive outside.

    Args:
        points: (N, 3) float64 world points, metres.
    Returns:
        (N,) float64 metres.
    """
    c, s = math.cos(part.yaw), math.sin(part.yaw)
    d = points - np.asarray(part.center)
    x = c * d[:, 0] + s * d[:, 1]
    y = -s * d[:, 0] + c * d[:, 1]
    z = d[:, 2]
    hx, hy, hz = (v / 2 for v in part.size)
    if part.kind == CYLINDER:
        q0 = np.hypot(x, y) - hx
        q1 = np.abs(z) - hz
        return np.hypot(np.maximum(q0, 0), np.maximum(q1, 0)) + np.minimum(np.maximum(q0, q1), 0)
    q0, q1, q2 = np.abs(x) - hx, np.abs(y) - hy, np.abs(z) - hz
    outside = np.sqrt(np.maximum(q0, 0) ** 2 + np.maximum(q1, 0) ** 2 + np.maximum(q2, 0) ** 2)
    return outside + np.minimum(np.maximum(np.maximum(q0, q1), q2), 0)


def room_sdf(room: Room, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact signed distance to the room's shell, positive inside the room.

    Args:
        points: (N, 3) float64 metres.
    Returns:
        distance (N,) float64 metres; surface (N,) int64: 0..K-1 wall edge, K floor,
        K + 1 ceiling (the surface that is nearest).
    """
    k = len(room.polygon)
    edge_d, edge = polygon_edge_distance(points[:, :2], room.polygon)
    inside = points_in_polygon(points[:, :2], room.polygon)
    d_xy = np.where(inside, edge_d, -edge_d)
    d_floor = points[:, 2]
    d_ceil = room.height - points[:, 2]
    d_z = np.minimum(d_floor, d_ceil)
    # Intersection of the extruded polygon and the slab: exact inside (min of the two)
    # and outside (length of the violated components).
    both_in = (d_xy > 0) & (d_z > 0)
    out = -np.hypot(np.minimum(d_xy, 0), np.minimum(d_z, 0))
    dist = np.where(both_in, np.minimum(d_xy, d_z), out)
    z_surface = np.where(d_floor <= d_ceil, k, k + 1)
    use_z = np.where(both_in, d_z < d_xy, d_z < d_xy)
    surface = np.where(use_z, z_surface, edge)
    return dist, surface


def _sdf_and_argmin(scene: Scene, points: np.ndarray, chunk: int = 1 << 18
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    dist, room_surface = room_sdf(scene.room, points)
    best = np.full(len(points), -1, dtype=np.int64)
    # Object-level bounding boxes give a lower bound on every part's distance (the SDF
    # of a superset is never larger), so most parts are evaluated on few points.
    by_object: dict[int, list[int]] = {}
    for i, p in enumerate(scene.parts):
        by_object.setdefault(p.object_id, []).append(i)
    for idx in by_object.values():
        corners = np.concatenate([scene.parts[i].corners_2d() for i in idx])
        zr = np.array([scene.parts[i].z_range for i in idx])
        lo = np.array([*corners.min(0), zr[:, 0].min()])
        hi = np.array([*corners.max(0), zr[:, 1].max()])
        q = np.abs(points - (lo + hi) / 2) - (hi - lo) / 2
        bound = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        sel = np.nonzero(bound < dist)[0]
        if len(sel) == 0:
            continue
        for i in idx:
            d = part_sdf(scene.parts[i], points[sel])
            better = d < dist[sel]
            dist[sel[better]] = d[better]
            best[sel[better]] = i
    return dist, best, room_surface


def scene_sdf(scene: Scene, points: np.ndarray) -> np.ndarray:
    """Exact signed distance of the scene, positive in free space.

    Args:
        points: (N, 3) float64 world points, metres.
    Returns:
        (N,) float64 metres: min(room shell distance, every part's distance); exact
        outside all solids, a lower bound on the depth inside overlapping solids.
    """
    return _sdf_and_argmin(scene, points)[0]


def scene_labels_at(scene: Scene, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Semantic and instance id of the surface nearest to each point (the SDF's argmin).

    Args:
        points: (N, 3) float64 world points, metres.
    Returns:
        semantic (N,) uint16 NYU40 ids (wall 1, floor 2, ceiling 22, things);
        instance (N,) int32 (0 for wall, floor and ceiling: stuff).
    """
    _, best, surface = _sdf_and_argmin(scene, points)
    k = len(scene.room.polygon)
    room_labels = np.concatenate([np.full(k, WALL_ID), [FLOOR_ID, CEILING_ID]])
    part_labels = np.array([p.label for p in scene.parts] + [0], dtype=np.int64)
    part_inst = np.array([p.instance for p in scene.parts] + [0], dtype=np.int64)
    semantic = np.where(best >= 0, part_labels[best], room_labels[surface])
    instance = np.where(best >= 0, part_inst[best], 0)
    return semantic.astype(np.uint16), instance.astype(np.int32)


# ---------------------------------------------------------------------------------------
# Mesh
# ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Mesh:
    """Triangle mesh of a scene with per-face surface ids.

    Attributes:
        vertices: (V, 3) float64 metres.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside the solid.
        face_surface: (F,) int64 index into the surface table (see `surface_table`).
        vertex_surface: (V,) int64 surface of each vertex (vertices are not shared
            between surfaces).
        vertex_segment: (V,) int64 over-segmentation id (one per planar patch).
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_surface: np.ndarray
    vertex_surface: np.ndarray
    vertex_segment: np.ndarray


@dataclass(frozen=True)
class SurfaceTable:
    """Per-surface attributes; surfaces are the room's walls (K), floor, ceiling, parts.

    Attributes (S surfaces): label (S,) int64 NYU40; instance (S,) int64 (0 = stuff);
    object_id (S,) int64 aggregation ids; material (S,) int64; origin (S, 3) float64 and
    yaw (S,) float64: the frame textures are laid out in, so they stick to objects.
    """

    label: np.ndarray
    instance: np.ndarray
    object_id: np.ndarray
    material: np.ndarray
    origin: np.ndarray
    yaw: np.ndarray


def surface_table(scene: Scene) -> SurfaceTable:
    """Surfaces 0..K-1 are wall edges, K the floor, K+1 the ceiling, K+2+i part i."""
    room = scene.room
    k = len(room.polygon)
    n_things = len(scene.objects)
    label = [WALL_ID] * k + [FLOOR_ID, CEILING_ID] + [p.label for p in scene.parts]
    inst = [0] * (k + 2) + [p.instance for p in scene.parts]
    obj = ([n_things + i for i in range(k)] + [n_things + k, n_things + k + 1]
           + [p.object_id for p in scene.parts])
    mat = ([room.wall_material] * k + [room.floor_material, room.ceiling_material]
           + [p.material for p in scene.parts])
    origin = [[0.0, 0.0, 0.0]] * (k + 2) + [list(p.center) for p in scene.parts]
    poly = room.polygon
    wall_yaw = [math.atan2(*(poly[(i + 1) % k] - poly[i])[::-1]) for i in range(k)]
    yaw = wall_yaw + [0.0, 0.0] + [p.yaw for p in scene.parts]
    return SurfaceTable(np.array(label, np.int64), np.array(inst, np.int64),
                        np.array(obj, np.int64), np.array(mat, np.int64),
                        np.array(origin, np.float64), np.array(yaw, np.float64))


def _quad(origin: np.ndarray, a: np.ndarray, b: np.ndarray, max_edge: float
          ) -> tuple[np.ndarray, np.ndarray]:
    """A subdivided parallelogram origin + s a + t b; its normal is a x b."""
    na = max(1, math.ceil(np.linalg.norm(a) / max_edge - 1e-9))
    nb = max(1, math.ceil(np.linalg.norm(b) / max_edge - 1e-9))
    s = np.linspace(0.0, 1.0, na + 1)
    t = np.linspace(0.0, 1.0, nb + 1)
    ss, tt = np.meshgrid(s, t, indexing="ij")
    verts = origin + ss.reshape(-1, 1) * a + tt.reshape(-1, 1) * b
    i, j = np.meshgrid(np.arange(na), np.arange(nb), indexing="ij")
    v00 = (i * (nb + 1) + j).ravel()
    v10, v01, v11 = v00 + nb + 1, v00 + 1, v00 + nb + 2
    faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return verts, faces


def _disk(center: np.ndarray, radius: float, n_seg: int, up: bool, max_edge: float
          ) -> tuple[np.ndarray, np.ndarray]:
    n_ring = max(1, math.ceil(radius / max_edge - 1e-9))
    ang = np.arange(n_seg) * (2 * math.pi / n_seg)
    verts = [center[None]]
    for r in range(1, n_ring + 1):
        rr = radius * r / n_ring
        verts.append(center + np.stack([rr * np.cos(ang), rr * np.sin(ang), 0 * ang], 1))
    verts = np.concatenate(verts)
    j = np.arange(n_seg)
    jn = (j + 1) % n_seg
    faces = [np.stack([np.zeros(n_seg, np.int64), 1 + j, 1 + jn], 1)]
    for r in range(1, n_ring):
        a0, b0 = 1 + (r - 1) * n_seg, 1 + r * n_seg
        faces.append(np.stack([a0 + j, b0 + j, b0 + jn], 1))
        faces.append(np.stack([a0 + j, b0 + jn, a0 + jn], 1))
    faces = np.concatenate(faces)
    if not up:
        faces = faces[:, ::-1]
    return verts, faces


def _part_patches(part: Part, max_edge: float) -> list[tuple[np.ndarray, np.ndarray]]:
    c, s = math.cos(part.yaw), math.sin(part.yaw)
    ex, ey, ez = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    ctr = np.asarray(part.center, dtype=np.float64)
    sx, sy, sz = part.size
    # Faces lying on the floor can never be seen; leaving them out keeps mesh labels
    # (what evaluation samples) off hidden surfaces.
    on_floor = part.z_range[0] <= 1e-6
    patches = []
    if part.kind == CYLINDER:
        r = sx / 2
        n_seg = int(min(32, max(12, math.ceil(2 * math.pi * r / max_edge))))
        ang = np.arange(n_seg + 1) * (2 * math.pi / n_seg) + part.yaw
        bottom = ctr - ez * sz / 2
        for j in range(n_seg):
            p0 = bottom + r * np.array([math.cos(ang[j]), math.sin(ang[j]), 0.0])
            p1 = bottom + r * np.array([math.cos(ang[j + 1]), math.sin(ang[j + 1]), 0.0])
            patches.append(_quad(p0, p1 - p0, ez * sz, max_edge))
        patches.append(_disk(ctr + ez * sz / 2, r, n_seg, True, max_edge))
        if not on_floor:
            patches.append(_disk(bottom, r, n_seg, False, max_edge))
        return patches
    h = np.array([sx, sy, sz]) / 2
    corner = ctr - ex * h[0] - ey * h[1] - ez * h[2]
    ax, ay, az = ex * sx, ey * sy, ez * sz
    patches.append(_quad(corner + ax, ay, az, max_edge))  # +x
    patches.append(_quad(corner, az, ay, max_edge))  # -x
    patches.append(_quad(corner + ay, az, ax, max_edge))  # +y
    patches.append(_quad(corner, ax, az, max_edge))  # -y
    patches.append(_quad(corner + az, ax, ay, max_edge))  # +z
    if not on_floor:
        patches.append(_quad(corner, ay, ax, max_edge))  # -z
    return patches


def _rectilinear_cells(polygon: np.ndarray) -> list[tuple[float, float, float, float]]:
    """Axis-aligned rectangles (x0, y0, x1, y1) tiling a rectilinear polygon."""
    xs = np.unique(polygon[:, 0])
    ys = np.unique(polygon[:, 1])
    cells = []
    for x0, x1 in itertools.pairwise(xs):
        for y0, y1 in itertools.pairwise(ys):
            mid = np.array([[(x0 + x1) / 2, (y0 + y1) / 2]])
            if points_in_polygon(mid, polygon)[0]:
                cells.append((float(x0), float(y0), float(x1), float(y1)))
    return cells


def scene_mesh(scene: Scene, max_edge_m: float = 0.1) -> Mesh:
    """Triangle mesh of the room's inner shell and all parts, edges <= `max_edge_m`.

    The room polygon must be rectilinear (axis-aligned edges), as the layouts are.
    """
    room = scene.room
    poly = room.polygon
    k = len(poly)
    ez = np.array([0.0, 0.0, 1.0])
    surfaces: list[tuple[int, list[tuple[np.ndarray, np.ndarray]]]] = []
    for i in range(k):
        a = np.array([*poly[i], 0.0])
        b = np.array([*poly[(i + 1) % k], 0.0])
        # Normal (b - a) x z points to the right of the CCW edge, i.e. out of the room;
        # z x (b - a) points in, towards the viewer inside.
        surfaces.append((i, [_quad(a, ez * room.height, b - a, max_edge_m)]))
    floor, ceil = [], []
    for x0, y0, x1, y1 in _rectilinear_cells(poly):
        o = np.array([x0, y0, 0.0])
        ax, ay = np.array([x1 - x0, 0.0, 0.0]), np.array([0.0, y1 - y0, 0.0])
        floor.append(_quad(o, ax, ay, max_edge_m))
        ceil.append(_quad(o + ez * room.height, ay, ax, max_edge_m))
    surfaces.append((k, floor))
    surfaces.append((k + 1, ceil))
    for i, part in enumerate(scene.parts):
        surfaces.append((k + 2 + i, _part_patches(part, max_edge_m)))
    verts, faces, fsurf, vsurf, vseg = [], [], [], [], []
    n_v = 0
    seg = 0
    for sid, patches in surfaces:
        for v, f in patches:
            verts.append(v)
            faces.append(f + n_v)
            fsurf.append(np.full(len(f), sid, np.int64))
            vsurf.append(np.full(len(v), sid, np.int64))
            vseg.append(np.full(len(v), seg, np.int64))
            n_v += len(v)
            seg += 1
    return Mesh(np.concatenate(verts), np.concatenate(faces).astype(np.int64),
                np.concatenate(fsurf), np.concatenate(vsurf), np.concatenate(vseg))
