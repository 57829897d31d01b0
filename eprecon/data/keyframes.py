"""Keyframe selection and fragments: the windows of views EPRecon reconstructs at once.

A frame becomes a keyframe when the camera has moved or turned enough since the LAST
KEYFRAME (not since the previous frame, so slow drifts still add up); the first frame is
always one. Consecutive keyframes are cut into non-overlapping fragments of `size`
(the paper: 9), each reconstructed inside its own fragment bounding volume.

Rule ("or" vs "and"): the paper's text says a keyframe needs translation > t_max AND
rotation > R_max; its released code uses OR. OR is the default here: with AND a camera
that walks straight ahead without turning (or turns on the spot) never makes a new
keyframe, so whole corridors would be reconstructed from one view.

Thresholds are reached, not strictly exceeded, up to a 1e-9 tolerance: motion of exactly
the threshold (e.g. two steps of 5 cm against 10 cm) counts, and float rounding of such a
sum (0.09999999999999998) does not decide the outcome.
"""

from __future__ import annotations

import math

import numpy as np

KEYFRAME_RULES = ("or", "and")

# Absolute slack on both thresholds (metres, degrees): see the module docstring.
_THRESHOLD_TOL = 1e-9


def rotation_angle_deg(rel_rotation: np.ndarray) -> np.ndarray:
    """Rotation angles of (..., 3, 3) rotation matrices, degrees in [0, 180], float64.

    Uses atan2(|sin|, cos) from the skew and trace parts, which stays accurate for small
    angles where acos((trace - 1) / 2) loses half its digits.
    """
    r = np.asarray(rel_rotation, dtype=np.float64)
    cos = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0],
                     r[..., 1, 0] - r[..., 0, 1]], axis=-1)
    sin = np.linalg.norm(skew, axis=-1) / 2.0
    return np.degrees(np.arctan2(sin, cos))


def select_keyframes(world_from_cam: np.ndarray, min_rotation_deg: float = 15.0,
                     min_translation_m: float = 0.1, rule: str = "or") -> np.ndarray:
    """Indices of the keyframes of a camera path.

    Frame i is a keyframe when, relative to the last keyframe before it, the camera turned
    by at least `min_rotation_deg` OR (rule "and": AND) moved by at least
    `min_translation_m`; frame 0 is a keyframe. See the module docstring for the choice
    of "or" and for the tolerance.

    Args:
        world_from_cam: (N, 4, 4) float64 rigid poses, metres.
        min_rotation_deg: rotation threshold, degrees (paper: 15).
        min_translation_m: translation threshold, metres (paper: 0.1).
        rule: "or" (the released code, default) or "and" (the paper's text).
    Returns:
        (K,) int64 increasing frame indices, K >= 1 when N >= 1 (empty for N = 0).
    """
    poses = np.asarray(world_from_cam, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam must be (N, 4, 4), got {poses.shape}")
    if not np.isfinite(poses).all():
        raise ValueError("world_from_cam must be finite")
    if rule not in KEYFRAME_RULES:
        raise ValueError(f"rule must be one of {KEYFRAME_RULES}, got {rule!r}")
    for name, value in (("min_rotation_deg", min_rotation_deg),
                        ("min_translation_m", min_translation_m)):
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
    if len(poses) == 0:
        return np.zeros(0, dtype=np.int64)
    rot = poses[:, :3, :3]
    pos = poses[:, :3, 3]
    keep = [0]
    last = 0
    # Sequential by nature (each test is against the last keyframe); a few array ops per
    # frame keep 10^4 frames well under a second.
    for i in range(1, len(poses)):
        moved = float(np.linalg.norm(pos[i] - pos[last]))
        turned = float(rotation_angle_deg(rot[last].T @ rot[i]))
        far = moved >= min_translation_m - _THRESHOLD_TOL
        turn = turned >= min_rotation_deg - _THRESHOLD_TOL
        if (far or turn) if rule == "or" else (far and turn):
            keep.append(i)
            last = i
    return np.asarray(keep, dtype=np.int64)


def make_fragments(keyframe_ids: np.ndarray, size: int = 9, min_size: int = 3
                   ) -> list[np.ndarray]:
    """Cut keyframes into consecutive, non-overlapping fragments.

    Full fragments have `size` keyframes. The tail (the last len % size keyframes) is kept
    as a last, shorter fragment when it has at least `min_size` keyframes and dropped
    otherwise: a window of one or two views has too little parallax to supervise, and
    the full-scene ground truth still covers the dropped views. In particular a sequence
    with fewer than `min_size` keyframes has no fragment.

    Args:
        keyframe_ids: (K,) integer keyframe indices, in order.
        size: keyframes per fragment (paper: 9).
        min_size: smallest tail kept, 1 <= min_size <= size.
    Returns:
        A list of (n,) int64 arrays, in order, n == size except possibly for the last.
    """
    ids = np.asarray(keyframe_ids)
    if ids.ndim != 1:
        raise ValueError(f"keyframe_ids must be 1-D, got shape {ids.shape}")
    if ids.size and not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"keyframe_ids must be integers, got {ids.dtype}")
    if int(size) < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    if not 1 <= int(min_size) <= int(size):
        raise ValueError(f"min_size must be in [1, size={size}], got {min_size}")
    ids = ids.astype(np.int64)
    out = [ids[a:a + size].copy() for a in range(0, len(ids), size)]
    if out and len(out[-1]) < min_size:
        out.pop()
    return out
