"""Handheld-like camera trajectories through a furnished room, collision-free.

The walkable area is the room's floor at least `clearance_m` from walls and from every
object's footprint (a 5 cm grid). A closed loop through a few spread-out waypoints of
its largest connected part is found by shortest paths on the grid, smoothed, and walked
at a varying speed with pauses; the view direction wanders around the walking direction
(look-arounds), with pitch, roll and height noise and a little step bob.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from eprecon.data.keyframes import select_keyframes
from eprecon.data.synthetic.scene import Scene, points_in_polygon


class TrajectoryError(RuntimeError):
    """No walkable loop exists in the room (too cluttered)."""


@dataclass(frozen=True)
class TrajectoryConfig:
    """Camera motion.

    Attributes:
        clearance_m: minimum distance of the camera's footprint from walls and objects,
            metres.
        step_m: mean distance walked per frame, metres.
        height_m: range (low, high) the scene's mean camera height is drawn from, metres.
        height_jitter_m: amplitude of slow height changes, metres.
        pitch_deg: (low, high, amplitude), degrees: the scene's mean pitch is drawn from
            [low, high], and the amplitude scales its slow variation around that mean;
            negative looks down.
        roll_deg: amplitude of slow roll, degrees.
        look_around_deg: amplitude of the view's wander around the walking direction,
            degrees.
        pause_prob: fraction of time spent standing (looking around), 0..1.
        grid_m: walkable-grid cell size, metres.
        min_area_m2: smallest walkable area accepted (else furniture is removed), so
            the camera walks rather than staring at the nearest wall.
    """

    clearance_m: float = 0.35
    step_m: float = 0.035
    height_m: tuple[float, float] = (1.2, 1.8)
    height_jitter_m: float = 0.1
    pitch_deg: tuple[float, float, float] = (-30.0, -5.0, 10.0)
    roll_deg: float = 3.0
    look_around_deg: float = 45.0
    pause_prob: float = 0.15
    grid_m: float = 0.05
    min_area_m2: float = 2.0


def walkable_grid(scene: Scene, clearance_m: float, grid_m: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cells where a camera may stand.

    Returns:
        free: (H, W) bool, row = y index, column = x index.
        origin: (2,) float64 world xy of cell (0, 0)'s centre, metres.
        clearance: (H, W) float64 distance to the nearest wall or footprint, metres
            (0 on blocked cells).
    """
    poly = scene.room.polygon
    lo = poly.min(0)
    shape = np.ceil((poly.max(0) - lo) / grid_m).astype(int)
    origin = lo + grid_m / 2
    ys, xs = np.meshgrid(np.arange(shape[1]), np.arange(shape[0]), indexing="ij")
    pts = np.stack([xs.ravel(), ys.ravel()], 1) * grid_m + origin
    inside = points_in_polygon(pts, poly)
    blocked = ~inside
    for p in scene.parts:
        c, s = math.cos(p.yaw), math.sin(p.yaw)
        d = pts - np.asarray(p.center[:2])
        lx = np.abs(c * d[:, 0] + s * d[:, 1])
        ly = np.abs(-s * d[:, 0] + c * d[:, 1])
        blocked |= (lx <= p.size[0] / 2 + grid_m) & (ly <= p.size[1] / 2 + grid_m)
    blocked = blocked.reshape(shape[1], shape[0])
    # Pad with blocked cells: the grid's border is the room's wall in rectangular rooms.
    padded = np.pad(blocked, 1, constant_values=True)
    dist = ndimage.distance_transform_edt(~padded)[1:-1, 1:-1] * grid_m
    return dist >= clearance_m + grid_m, origin, dist


def _loop_path(free: np.ndarray, rng: np.random.Generator, n_way: int, cell_area_m2: float,
               min_area_m2: float) -> np.ndarray:
    """(L, 2) int64 cell indices (row, col) of a closed loop through free cells."""
    lab, n = ndimage.label(free, structure=np.ones((3, 3)))
    if n == 0:
        raise TrajectoryError("no walkable space")
    sizes = ndimage.sum(free, lab, index=np.arange(1, n + 1))
    comp = lab == (1 + int(np.argmax(sizes)))
    cells = np.argwhere(comp)
    if len(cells) * cell_area_m2 < min_area_m2:
        raise TrajectoryError("walkable space too small")
    # Prefer cells well inside the walkable area so loops do not hug obstacles.
    depth = ndimage.distance_transform_edt(comp)[comp]
    first = int(rng.choice(len(cells), p=depth / depth.sum()))
    chosen = [first]
    dmin = np.linalg.norm(cells - cells[first], axis=1)
    for _ in range(n_way - 1):
        score = dmin * (0.5 + depth / depth.max())
        nxt = int(np.argmax(score))
        if dmin[nxt] < 6:
            break
        chosen.append(nxt)
        dmin = np.minimum(dmin, np.linalg.norm(cells - cells[nxt], axis=1))
    way = cells[chosen].astype(np.float64)
    ang = np.arctan2(way[:, 0] - cells[:, 0].mean(), way[:, 1] - cells[:, 1].mean())
    chosen = [chosen[i] for i in np.argsort(ang)]
    # Grid graph of the component (8-neighbours) for shortest paths between waypoints.
    index = -np.ones(free.shape, dtype=np.int64)
    index[comp] = np.arange(len(cells))
    rows, cols, w = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = cells
        b = cells + np.array([dr, dc])
        ok = ((b[:, 0] >= 0) & (b[:, 0] < free.shape[0]) & (b[:, 1] >= 0)
              & (b[:, 1] < free.shape[1]))
        a, b = a[ok], b[ok]
        ib = index[b[:, 0], b[:, 1]]
        ok = ib >= 0
        rows.append(index[a[ok, 0], a[ok, 1]])
        cols.append(ib[ok])
        w.append(np.full(int(ok.sum()), math.hypot(dr, dc)))
    r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    graph = coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, c]),
                        np.concatenate([c, r]))), shape=(len(cells), len(cells))).tocsr()
    if len(chosen) < 2:
        # A tiny space: walk back and forth to the farthest cell.
        dist = np.linalg.norm(cells - cells[chosen[0]], axis=1)
        chosen = [chosen[0], int(np.argmax(dist))]
    _, pred = dijkstra(graph, indices=chosen, return_predecessors=True)
    path: list[int] = []
    for i in range(len(chosen)):
        src, dst = i, chosen[(i + 1) % len(chosen)]
        seg = []
        node = dst
        while node != chosen[src] and node >= 0:
            seg.append(node)
            node = pred[src, node]
        path.extend([chosen[src], *seg[::-1][:-1]])
    return cells[np.array(path)]


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, periods: tuple[float, float],
                  n: int = 4) -> np.ndarray:
    """Sum of random sinusoids with periods (in frames) in a range, roughly in [-1, 1]."""
    out = np.zeros_like(t, dtype=np.float64)
    for _ in range(n):
        period = rng.uniform(*periods)
        out += math.sqrt(2.0 / n) * np.sin(2 * math.pi * t / period + rng.uniform(0, 2 * math.pi))
    return out


def _free_distance(clear: np.ndarray, origin: np.ndarray, grid_m: float, pos_xy: np.ndarray,
                   yaw: np.ndarray, max_m: float = 4.0) -> np.ndarray:
    """Free floor distance from each position along each yaw (F, C), metres (<= max_m)."""
    steps = np.arange(1, int(max_m / grid_m) + 1) * grid_m
    px = pos_xy[:, 0, None, None] + np.cos(yaw)[..., None] * steps
    py = pos_xy[:, 1, None, None] + np.sin(yaw)[..., None] * steps
    col = np.round((px - origin[0]) / grid_m).astype(int)
    row = np.round((py - origin[1]) / grid_m).astype(int)
    inside = (row >= 0) & (row < clear.shape[0]) & (col >= 0) & (col < clear.shape[1])
    blocked = ~inside
    blocked[inside] = clear[row[inside], col[inside]] <= 0
    first = np.where(blocked.any(-1), blocked.argmax(-1), len(steps))
    return first * grid_m


def _open_view_offset(clear: np.ndarray, origin: np.ndarray, grid_m: float,
                      pos_xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(F,) yaw corrections (radians, smooth) that turn views facing a nearby wall or
    object towards open space, as a person scanning a room does."""
    offs = np.radians(np.arange(-120, 121, 20, dtype=np.float64))
    free = _free_distance(clear, origin, grid_m, pos_xy, yaw[:, None] + offs[None])
    score = np.minimum(free, 2.5) - 0.3 * np.abs(offs)[None]
    best = offs[np.argmax(score, axis=1)]
    return ndimage.gaussian_filter1d(best, 8.0, mode="nearest")


def camera_pose(position: np.ndarray, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """(4, 4) float64 world_from_cam, OpenCV axes, looking along yaw (from +x, about +z)
    and pitch (positive up), rolled about the optical axis."""
    f = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw),
                  math.sin(pitch)])
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    cr, sr = math.cos(roll), math.sin(roll)
    x, y = cr * x + sr * y, -sr * x + cr * y
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, y, f, position
    return out


def make_trajectory(scene: Scene, frames: int, rng: np.random.Generator,
                    cfg: TrajectoryConfig) -> np.ndarray:
    """Camera poses of a handheld walk.

    Returns:
        (frames, 4, 4) float64 world_from_cam, metres, OpenCV axes.
    Raises:
        TrajectoryError: the room has no walkable loop.
    """
    free, origin, clear = walkable_grid(scene, cfg.clearance_m, cfg.grid_m)
    cells = _loop_path(free, rng, int(rng.integers(4, 8)), cfg.grid_m ** 2, cfg.min_area_m2)
    xy = cells[:, ::-1].astype(np.float64) * cfg.grid_m + origin
    # Resample at 5 cm, smooth (circularly), and keep the raw path where smoothing would
    # cut a corner into blocked space.
    seg = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(s[-1])
    if total < 0.2:
        raise TrajectoryError("walkable loop too short")
    closed = np.vstack([xy, xy[:1]])
    ss = np.arange(0.0, total, 0.05)
    raw = np.stack([np.interp(ss, s, closed[:, 0]), np.interp(ss, s, closed[:, 1])], 1)
    smooth = ndimage.gaussian_filter1d(raw, sigma=6.0, axis=0, mode="wrap")
    cell = np.round((smooth - origin) / cfg.grid_m).astype(int)
    ok = ((cell[:, 1] >= 0) & (cell[:, 1] < free.shape[0]) & (cell[:, 0] >= 0)
          & (cell[:, 0] < free.shape[1]))
    ok[ok] = free[cell[ok, 1], cell[ok, 0]]
    path = np.where(ok[:, None], smooth, raw)
    n = len(path)

    t = np.arange(frames, dtype=np.float64)
    speed = cfg.step_m * (1.0 + 0.5 * _smooth_noise(rng, t, (40, 200)))
    pause = _smooth_noise(rng, t, (60, 300), 3) > 2.0 * (0.5 - cfg.pause_prob) * 1.4
    speed = np.where(pause, 0.1 * cfg.step_m, np.clip(speed, 0.2 * cfg.step_m, None))
    dist = np.concatenate([[0.0], np.cumsum(speed[:-1])]) + rng.uniform(0, total)
    direction = 1.0 if rng.random() < 0.5 else -1.0
    idx = (direction * dist / 0.05) % n
    i0 = np.floor(idx).astype(int) % n
    i1 = (i0 + 1) % n
    f = (idx - np.floor(idx))[:, None]
    pos_xy = path[i0] * (1 - f) + path[i1] * f
    # Walking direction from a window of the path ahead, so corners turn smoothly.
    ahead = path[(i0 + int(direction * 8)) % n] - path[(i0 - int(direction * 8)) % n]
    heading = np.unwrap(np.arctan2(ahead[:, 1], ahead[:, 0]))
    heading = ndimage.gaussian_filter1d(heading, 5.0, mode="nearest")
    # Look across the room: towards a target that wanders around the room's middle,
    # blended with the walking direction where the target is close, plus look-arounds.
    poly = scene.room.polygon
    mid = poly.mean(0)
    span = poly.max(0) - poly.min(0)
    target = mid + 0.35 * span * np.stack([_smooth_noise(rng, t, (100, 400), 3),
                                           _smooth_noise(rng, t, (100, 400), 3)], 1) / 1.5
    to_t = target - pos_xy
    dist_t = np.linalg.norm(to_t, axis=1, keepdims=True)
    blend = np.clip(dist_t / 1.0, 0.0, 1.0)
    head_v = np.stack([np.cos(heading), np.sin(heading)], 1)
    base = blend * to_t / np.maximum(dist_t, 1e-9) + (1 - blend) * head_v
    base_yaw = np.unwrap(np.arctan2(base[:, 1], base[:, 0]))
    look = math.radians(cfg.look_around_deg) * _smooth_noise(rng, t, (50, 250)) * 0.8
    yaw = ndimage.gaussian_filter1d(base_yaw, 3.0, mode="nearest") + look
    yaw = yaw + _open_view_offset(clear, origin, cfg.grid_m, pos_xy, yaw)
    pitch_mean = rng.uniform(cfg.pitch_deg[0], cfg.pitch_deg[1])
    pitch = np.radians(pitch_mean + cfg.pitch_deg[2] * _smooth_noise(rng, t, (40, 200)))
    roll = np.radians(cfg.roll_deg * _smooth_noise(rng, t, (30, 150)))
    h0 = rng.uniform(*cfg.height_m)
    height = (h0 + cfg.height_jitter_m * _smooth_noise(rng, t, (80, 300))
              + 0.01 * np.sin(2 * math.pi * np.cumsum(speed) / 0.7))
    height = np.clip(height, 0.9, scene.room.height - 0.3)
    # Hand shake: small high-frequency jitter of position and rotation.
    shake = rng.normal(0, 1, (frames, 5)) * np.array([0.002, 0.002, 0.002, 0.003, 0.003])
    poses = np.empty((frames, 4, 4))
    for i in range(frames):
        p = np.array([pos_xy[i, 0] + shake[i, 0], pos_xy[i, 1] + shake[i, 1],
                      height[i] + shake[i, 2]])
        poses[i] = camera_pose(p, float(yaw[i] + shake[i, 3]), float(pitch[i] + shake[i, 4]),
                               float(roll[i]))
    return poses


def keyframes(world_from_cam: np.ndarray, max_deg: float = 15.0, max_m: float = 0.1
              ) -> np.ndarray:
    """Indices of frames the paper's rule keeps: moved max_m or turned max_deg since
    the last keyframe (frame 0 is one). world_from_cam: (F, 4, 4). Returns (K,) int64.

    The one rule of the code base: `eprecon.data.keyframes.select_keyframes` ("or")."""
    return select_keyframes(world_from_cam, max_deg, max_m, rule="or")
