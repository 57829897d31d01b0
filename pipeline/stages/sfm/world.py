"""Where the SfM map sits in the world: gravity, the floor and the scale (the
similarity world_from_sfm), and how a re-mapped window joins the running map.

A monocular map has neither scale nor gravity. The floor gives both once a camera
height is assumed: +z up along the floor's normal, z = 0 on it, and the cameras' median
height at `camera_height_m`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eprecon.data.readers import z_up_rotation
from eprecon.geometry.alignment import align_sim3_poses
from eprecon.geometry.floor import fit_floor


@dataclass(frozen=True)
class World:
    """world_from_sfm: x_world = scale * rotation @ x_sfm + shift.

    Attributes:
        scale: metres per SfM unit; rotation: (3, 3); shift: (3,) metres.
        scale_from, up_from: what the summary says; notes: anything it should add.
    """

    scale: float
    rotation: np.ndarray
    shift: np.ndarray
    scale_from: str
    up_from: str
    notes: tuple[str, ...] = ()


def fix_world(points: np.ndarray, world_from_cam: np.ndarray, *, camera_height_m: float,
              user_scale: float | None = None, inlier_frac: float = 0.015,
              seed: int = 0) -> World:
    """The similarity from gravity and the floor (`fit_floor`) of `points`.

    Args:
        points: (M, 3) float64 map (and dense) points, SfM units.
        world_from_cam: (C, 4, 4) float64 the registered cameras, SfM units.
        camera_height_m: the cameras' median height above the floor.
        user_scale: metres per SfM unit given by the user (the floor still gives up).
    The first camera lands above the world origin.
    """
    centers = world_from_cam[:, :3, 3]
    floor = fit_floor(points, world_from_cam, inlier_frac=inlier_frac, seed=seed)
    h = float(np.median(centers @ floor.normal - floor.offset))
    where = "the floor plane" if floor.found else "the lowest map points"
    notes = [] if floor.found else \
        ["no floor plane in the map: floor height from the lowest map points"]
    if user_scale is not None:
        s, scale_from = float(user_scale), "--scale"
    elif h > 0:
        s, scale_from = camera_height_m / h, f"camera height {camera_height_m:g} m above {where}"
    else:
        s, scale_from = 1.0, "unknown (cameras not above the floor): SfM units"
        notes.append("scale unknown")
    r = z_up_rotation(floor.normal)[:3, :3]
    c0 = s * (r @ centers[0])
    return World(float(s), r, np.array([-c0[0], -c0[1], -s * floor.offset]), scale_from,
                 floor.up_from, tuple(notes))


def window_similarity(src: np.ndarray, dst: np.ndarray, *, max_turn_deg: float = 2.0
                      ) -> tuple[float, np.ndarray, np.ndarray] | None:
    """The similarity that puts a re-mapped window's cameras onto the running map's.

    Args:
        src: (N, 4, 4) world_from_cam of the re-mapped window; dst: the same frames'
            poses in the running map, in order.
    Returns:
        (s, R (3, 3), t (3,)) with dst ~ s * R @ src + t, or None when the two disagree
        (centres off by more than a tenth of the window's spread, or orientations by
        more than `max_turn_deg`).
    """
    centres = dst[:, :3, 3]
    spread = float(np.linalg.norm(centres - centres.mean(0), axis=1).mean())
    if spread < 1e-9:
        return None
    # Align on the most recent shared frames (continuity where the next frame joins),
    # unless they barely moved (a pause): then on all of them.
    a, b = src[-20:], dst[-20:]
    recent = b[:, :3, 3]
    if float(np.linalg.norm(recent - recent.mean(0), axis=1).mean()) < 0.25 * spread:
        a, b = src, dst
    # The rotation from the cameras' orientations: their centres alone leave it free
    # about the line of a straight walk.
    s, r, t = align_sim3_poses(a, b)
    resid = np.linalg.norm(s * a[:, :3, 3] @ r.T + t - b[:, :3, 3], axis=1)
    turn = np.einsum("nij,nij->n", r @ a[:, :3, :3], b[:, :3, :3])
    turn_deg = np.degrees(np.arccos(np.clip((turn - 1) / 2, -1, 1)))
    if not np.isfinite(s) or s <= 0 or float(np.median(resid)) > 0.1 * spread \
            or float(np.median(turn_deg)) > max_turn_deg:
        return None
    return float(s), r, t
