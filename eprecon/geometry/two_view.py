"""Two views of structure from motion: descriptor matching, linear triangulation, the
checks a triangulated point must pass, and the rotation of a turning camera.

    m = mutual_matches(desc_a, desc_b)                    # (M, 2) [i in a, j in b]
    x = triangulate(p1, p2, normalise_pixels(uv1, kinv), normalise_pixels(uv2, kinv))
    ok = triangulation_ok(x, k, (p1, uv1), (p2, uv2), max_reproj_px=3.0,
                          min_angle_deg=1.5)
    r, inliers = rotation_from_bearings(xa, xb)            # a look-around's turn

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


def rotation_from_bearings(x_a: np.ndarray, x_b: np.ndarray, *, max_error_deg: float = 1.0,
                           iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The rotation between two views of the same points, as if the camera only turned.

    For a camera that turns fast and moves little (a look-around) the points are far
    against the baseline, so their bearings rotate together. The least-squares
    rotation (Kabsch) of the unit bearings, refitted on the inliers `iterations` times.

    Args:
        x_a, x_b: (M, 2) normalised image coordinates (`normalise_pixels`) of the same
            points in views a and b, M >= 3.
        max_error_deg: a bearing further than this from its rotated partner is an
            outlier.
    Returns:
        ((3, 3) float64 R with bearing_b ~ R @ bearing_a, i.e. cam_b_from_cam_a's
        rotation; (M,) bool inliers).
    """
    if x_a.shape != x_b.shape or x_a.ndim != 2 or x_a.shape[1] != 2 or len(x_a) < 3:
        raise ValueError(f"need two (M, 2) arrays of the same shape, M >= 3, got "
                         f"{x_a.shape} and {x_b.shape}")
    a = np.concatenate([x_a, np.ones((len(x_a), 1))], 1)
    b = np.concatenate([x_b, np.ones((len(x_b), 1))], 1)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    inliers = np.ones(len(a), dtype=bool)
    r = np.eye(3)
    for _ in range(iterations):
        if inliers.sum() < 3:
            break
        u, _, vt = np.linalg.svd(b[inliers].T @ a[inliers])
        d = np.sign(np.linalg.det(u @ vt))
        r = u @ np.diag([1.0, 1.0, d]) @ vt
        cos = np.clip(np.einsum("ij,ij->i", b, a @ r.T), -1.0, 1.0)
        inliers = np.degrees(np.arccos(cos)) <= max_error_deg
    return r, inliers
