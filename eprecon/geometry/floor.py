"""Gravity and the floor of a map (points and cameras in an unknown similarity frame,
as structure from motion leaves them).

    up = camera_up_estimate(world_from_cam)         # the cameras' mean up direction
    level = level_camera_up(world_from_cam)         # up from cameras held without roll
    planes = detect_planes(points, threshold)       # sequential RANSAC
    fit = fit_floor(points, world_from_cam)         # up, the floor's offset, walls

Up is where cameras held with little roll, walls (vertical planes) and floors and tables
(horizontal planes) agree; the floor is the lowest horizontal plane with nothing under
it (see `fit_floor`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def camera_up_estimate(world_from_cam: np.ndarray) -> np.ndarray:
    """(3,) float64 unit vector: the mean "up" of cameras held upright, in world axes.

    People and robots mostly keep cameras level, so the image's up direction (camera -y
    in OpenCV axes) averaged over a sequence approximates gravity's up.

    Args:
        world_from_cam: (N, 4, 4) poses.
    """
    ups = -np.asarray(world_from_cam, dtype=np.float64)[:, :3, 1]
    mean = ups.mean(axis=0)
    norm = np.linalg.norm(mean)
    return mean / norm if norm > 0 else mean


@dataclass(frozen=True)
class LevelUp:
    """Up from cameras held without roll (`level_camera_up`).

    Attributes:
        up: (3,) unit vector, world axes.
        spread: the middle over the largest eigenvalue of the cameras' x-axis scatter:
            near 0 when the cameras all faced one way (the x axes then leave up free to
            turn about them), larger the more they turned.
        roll: the smallest over the middle eigenvalue: near 0 when the x axes lie in one
            plane (cameras held without roll).
        axis: the world axis ("+x" ... "-z") within `max_axis_deg` of `up`, else None.
        off_axis_deg: the angle between `up` and the nearest world axis.
    """

    up: np.ndarray
    spread: float
    roll: float
    axis: str | None
    off_axis_deg: float

    @property
    def reliable(self) -> bool:
        """Whether the cameras turned (spread > 0.05: about +-13 deg of heading) and kept
        level (roll < 0.25) enough for `up` to mean something."""
        return self.spread > 0.05 and self.roll < 0.25


def level_camera_up(world_from_cam: np.ndarray, max_axis_deg: float = 10.0) -> LevelUp:
    """Gravity's up from the camera poses alone: the direction the cameras' x axes are
    perpendicular to (people and robots hold cameras with little roll), i.e. the smallest
    eigenvector of sum x x^T, signed along the cameras' mean up.

    Unlike the mean up (`camera_up_estimate`) it does not tilt with a camera that keeps
    looking down: on the shared real kitchen (the camera pitched ~25 deg at the counter)
    the mean up is 24.6 deg from the true +z, this 2.4 deg; on generated walks 0.4-1.5 deg.

    Args:
        world_from_cam: (N, 4, 4) poses, N >= 1.
        max_axis_deg: how close to a world axis `up` must be for `axis` to name it.
    """
    poses = np.asarray(world_from_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise ValueError(f"world_from_cam must be (N, 4, 4) with N >= 1, got {poses.shape}")
    xs = poses[:, :3, 0]
    scatter = xs.T @ xs / len(xs)
    eig = np.linalg.eigvalsh((scatter + scatter.T) / 2)
    up = _smallest_eigvec(scatter, camera_up_estimate(poses))
    spread = float(eig[1] / max(eig[2], 1e-12))
    roll = float(eig[0] / max(eig[1], 1e-12))
    k = int(np.argmax(np.abs(up)))
    off = float(np.degrees(np.arccos(np.clip(abs(up[k]), -1.0, 1.0))))
    axis = ("+" if up[k] > 0 else "-") + "xyz"[k] if off <= max_axis_deg else None
    return LevelUp(up, spread, roll, axis, off)


@dataclass(frozen=True)
class FloorFit:
    """Gravity and the floor in SfM units.

    Attributes:
        normal: (3,) unit up direction (toward the cameras).
        offset: the floor is the plane normal . x = offset.
        floor_inliers: map points on the floor plane (0 when no floor plane was found
            and `offset` is a low percentile of the points' heights instead).
        walls: vertical planes that constrained `normal`.
        up_from: how `normal` was found, in words.
    """

    normal: np.ndarray
    offset: float
    floor_inliers: int
    walls: int
    up_from: str

    @property
    def found(self) -> bool:
        return self.floor_inliers > 0


def detect_planes(points: np.ndarray, threshold: float, *, max_planes: int = 8,
                  min_inliers: int = 20, iterations: int = 300, seed: int = 0
                  ) -> list[tuple[np.ndarray, float, int]]:
    """Dominant planes of a point cloud by sequential RANSAC.

    Args:
        points: (M, 3); threshold: inlier distance.
    Returns:
        (unit normal (3,), offset d with normal . x = d, inlier count) per plane, largest
        first; each plane's inliers are removed before the next is searched.
    """
    rng = np.random.default_rng(seed)
    left = np.asarray(points, dtype=np.float64)
    out = []
    while len(out) < max_planes and len(left) >= max(3, min_inliers):
        best_n, best_d, best_count = None, 0.0, 0
        samples = rng.integers(0, len(left), size=(iterations, 3))
        a, b, c = left[samples[:, 0]], left[samples[:, 1]], left[samples[:, 2]]
        normals = np.cross(b - a, c - a)
        norms = np.linalg.norm(normals, axis=1)
        good = norms > 1e-12
        normals = normals[good] / norms[good, None]
        offsets = (normals * a[good]).sum(1)
        for start in range(0, len(normals), 64):
            n = normals[start:start + 64]
            d = offsets[start:start + 64]
            counts = (np.abs(left @ n.T - d) < threshold).sum(0)
            k = int(np.argmax(counts)) if len(counts) else 0
            if len(counts) and counts[k] > best_count:
                best_n, best_d, best_count = n[k], float(d[k]), int(counts[k])
        if best_n is None or best_count < min_inliers:
            break
        mask = np.abs(left @ best_n - best_d) < threshold
        sel = left[mask]
        centroid = sel.mean(0)
        _, _, vt = np.linalg.svd(sel - centroid)
        n = vt[-1]
        out.append((n, float(n @ centroid), int(mask.sum())))
        left = left[~mask]
    return out


def fit_floor(points: np.ndarray, world_from_cam: np.ndarray, *, inlier_frac: float = 0.015,
              cone_deg: float = 10.0,
              seed: int = 0) -> FloorFit:
    """Gravity and the floor of a map, assuming an indoor, roughly Manhattan scene.

    Up is the direction that (a) the cameras' x axes are perpendicular to (people hold
    cameras with little roll), (b) vertical planes (walls) are parallel to, and (c)
    horizontal planes (floor, tables) are perpendicular to: the smallest eigenvector of
    sum_x x x^T + sum_walls w n n^T - sum_horizontal w n n^T, re-classifying the
    planes around the estimate twice (within `cone_deg`). The floor is the lowest
    horizontal plane under (almost) every camera, with less than 2% of the points below
    it and at least a third of the best such plane's support; without one, the 0.5th
    percentile of the points' heights (the lowest points, e.g. where walls meet the
    floor, minus a few outliers).

    Args:
        points: (M, 3) map points; world_from_cam: (C, 4, 4) the registered cameras.
        inlier_frac: plane distance threshold over the median camera-to-point distance.
        cone_deg: a plane counts as a wall / a horizontal plane within this angle of
            vertical / horizontal about the running estimate. Sequential RANSAC on a
            sparse, noisy map also finds slabs through clouds of points, tilted 15-40
            deg; a wide cone lets them pull gravity off (a generated walk: 11.5 deg off
            at 25 deg, 3.0 at 10, against 2.7 from the camera roll alone).
    """
    pts = np.asarray(points, dtype=np.float64)
    poses = np.asarray(world_from_cam, dtype=np.float64)
    centers = poses[:, :3, 3]
    cam_up = camera_up_estimate(poses)
    xs = poses[:, :3, 0]
    cams = xs.T @ xs / len(xs)
    if len(pts) < 30:
        return FloorFit(cam_up, float(np.percentile(pts @ cam_up, 2)) if len(pts) else 0.0,
                        0, 0, "cameras' mean up direction (too few map points)")
    scale = float(np.median(np.linalg.norm(pts - centers.mean(0), axis=1)))
    thresh = inlier_frac * scale
    planes = detect_planes(pts, thresh, min_inliers=max(20, int(0.02 * len(pts))), seed=seed)
    up = _smallest_eigvec(cams, cam_up)
    walls: list[tuple[np.ndarray, float, int]] = []
    horizontal: list[tuple[np.ndarray, float, int]] = []
    for _ in range(3):
        walls = [p for p in planes if abs(p[0] @ up) < np.sin(np.radians(cone_deg))]
        horizontal = [p for p in planes if abs(p[0] @ up) > np.cos(np.radians(cone_deg))]
        total = sum(p[2] for p in walls + horizontal) or 1
        m = cams.copy()
        for n, _, count in walls:
            m += (count / total) * np.outer(n, n)
        for n, _, count in horizontal:
            m -= (count / total) * np.outer(n, n)
        up = _smallest_eigvec(m, cam_up)
    what = []
    if walls:
        what.append(f"{len(walls)} wall plane(s)")
    if horizontal:
        what.append(f"{len(horizontal)} horizontal plane(s)")
    up_from = "camera roll" + (", " + ", ".join(what) if what else "")
    heights = centers @ up
    floors = []
    for n, d, count in horizontal:
        n2, d2 = (n, d) if n @ up > 0 else (-n, -d)
        # Under (almost) every camera, and with (almost) nothing below it: a table top
        # has the floor's points under it.
        below = np.mean(pts @ n2 < d2 - 2 * thresh)
        if np.mean(heights - d2 > thresh) >= 0.8 and below < 0.02:
            floors.append((n2, d2, count))
    if floors:
        best = max(c for _, _, c in floors)
        n, d, count = min((f for f in floors if f[2] >= best / 3), key=lambda f: f[1])
        # The plane's height along `up` below the cameras' centroid (n and up differ a
        # little).
        c = centers.mean(0)
        height = float(up @ c + (d - n @ c) / (n @ up))
        return FloorFit(up, height, count, len(walls), up_from)
    return FloorFit(up, float(np.percentile(pts @ up, 0.5)), 0, len(walls), up_from)


def _smallest_eigvec(m: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """(3,) unit eigenvector of the smallest eigenvalue of (3, 3) `m` (symmetrised),
    signed to point along (3,) `toward`."""
    _, v = np.linalg.eigh((m + m.T) / 2)
    u = v[:, 0]
    return u if u @ toward >= 0 else -u
