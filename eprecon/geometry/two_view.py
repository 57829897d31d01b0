"""Two views of structure from motion: descriptor matching, linear triangulation and
the checks a triangulated point must pass.

    m = mutual_matches(desc_a, desc_b)                    # (M, 2) [i in a, j in b]
    x = triangulate(p1, p2, normalise_pixels(uv1, kinv), normalise_pixels(uv2, kinv))
    ok = triangulation_ok(x, k, (p1, uv1), (p2, uv2), max_reproj_px=3.0,
                          min_angle_deg=1.5)

Pixels are in COLMAP's convention (the image corner at 0) wherever `k` is COLMAP's
calibration matrix; `p` is a (3, 4) cam_from_world.
"""

from __future__ import annotations

import numpy as np
import torch


def mutual_matches(a: torch.Tensor, b: torch.Tensor, ratio: float = 0.8) -> np.ndarray:
    """(M, 2) int64 [i in a, j in b] of mutual nearest neighbours passing the ratio test.

    a, b: (Na, 128), (Nb, 128) float32 unit descriptors (CPU)."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    sim = a @ b.T
    top, idx = sim.topk(2, dim=1)
    # Unit vectors: |x - y|^2 = 2 - 2 x.y.
    d1 = (2 - 2 * top[:, 0]).clamp_min(0).sqrt()
    d2 = (2 - 2 * top[:, 1]).clamp_min(0).sqrt()
    best = idx[:, 0]
    back = sim.T.contiguous().argmax(dim=1)
    ok = (d1 < ratio * d2) & (back[best] == torch.arange(len(a)))
    i = torch.nonzero(ok).squeeze(1)
    return torch.stack([i, best[i]], dim=1).numpy().astype(np.int64)


def normalise_pixels(pixels: np.ndarray, kinv: np.ndarray) -> np.ndarray:
    """(M, 2) pixels -> (M, 2) normalised image coordinates (K^-1 applied; `kinv`
    (3, 3))."""
    h = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1) @ kinv.T
    return h[:, :2] / h[:, 2:3]


def triangulate(p1: np.ndarray, p2: np.ndarray, x1: np.ndarray, x2: np.ndarray
                ) -> np.ndarray:
    """Linear (DLT) triangulation of normalised image points.

    Args:
        p1, p2: (3, 4) cam_from_world of the two views; x1, x2: (M, 2) normalised
            coordinates (K^-1 applied).
    Returns:
        (M, 3) float64 world points.
    """
    rows = np.stack([x1[:, 0:1] * p1[2] - p1[0], x1[:, 1:2] * p1[2] - p1[1],
                     x2[:, 0:1] * p2[2] - p2[0], x2[:, 1:2] * p2[2] - p2[1]], axis=1)
    _, _, vt = np.linalg.svd(rows)
    h = vt[:, -1]
    return h[:, :3] / h[:, 3:4]


def triangulation_ok(x: np.ndarray, k: np.ndarray, *views: tuple[np.ndarray, np.ndarray],
                     max_reproj_px: float, min_angle_deg: float) -> np.ndarray:
    """Which triangulated points to keep: finite, in front of both cameras, reprojecting
    within `max_reproj_px` of their keypoint in both views, and seen under a
    triangulation angle of at least `min_angle_deg`.

    Args:
        x: (M, 3) world points; k: (3, 3) calibration matrix.
        views: two (p, pixels): (3, 4) cam_from_world and the (M, 2) keypoints.
    Returns:
        (M,) bool.
    """
    ok = np.isfinite(x).all(1)
    rays = []
    for p, pix in views:
        cam = x @ p[:, :3].T + p[:, 3]
        ok &= cam[:, 2] > 1e-6
        proj = cam @ k.T
        uv = proj[:, :2] / np.where(np.abs(proj[:, 2:3]) > 1e-12, proj[:, 2:3], 1e-12)
        ok &= np.linalg.norm(uv - pix, axis=1) < max_reproj_px
        c = -p[:, :3].T @ p[:, 3]
        rays.append(x - c)
    a, b = rays
    cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1),
                                      1e-12)
    ok &= np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= min_angle_deg
    return ok
