"""Rigid and similarity transforms of poses and point sets (numpy, float64).

    s, r, t = align_sim3(src, dst)          # dst ~ s R src + t (Umeyama)
    err = trajectory_error(estimated, truth)  # ATE after Sim(3), scale and up errors

Poses are (4, 4) homogeneous matrices; `cam_from_world` / `world_from_cam` name their
direction as everywhere in eprecon.
"""

from __future__ import annotations

import numpy as np


def to_4x4(m34: np.ndarray) -> np.ndarray:
    """(3, 4) [R | t] -> (4, 4) float64 with the row [0, 0, 0, 1] below."""
    out = np.eye(4)
    out[:3] = m34
    return out


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform (rotation transposed, not a general inverse):
    (4, 4) float64."""
    out = np.eye(4)
    r = pose[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ pose[:3, 3]
    return out


def align_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama).

    Args:
        src, dst: (N, 3) float corresponding points, N >= 3, not collinear.
    Returns:
        s (float), R (3, 3) float64 rotation, t (3,) float64.
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    ma, mb = a.mean(0), b.mean(0)
    da, db = a - ma, b - mb
    cov = db.T @ da / len(a)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    r = u @ sign @ vt
    var = (da ** 2).sum() / len(a)
    s = float(np.trace(np.diag(d) @ sign) / var) if var > 0 else 1.0
    return s, r, mb - s * r @ ma


def align_sim3_poses(src: np.ndarray, dst: np.ndarray
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity taking camera poses `src` onto `dst`: the rotation from the cameras'
    orientations (their chordal mean), then scale and translation from their centres.

    Camera centres alone leave the rotation about their line free when they lie near
    one (a straight walk, a pause), and a map re-aligned that way can turn by tens of
    degrees; orientations fix it whatever the path.

    Args:
        src, dst: (N, 4, 4) float camera-to-world poses of the same cameras, N >= 1.
    Returns:
        s (float; 1 when the centres do not spread), R (3, 3) float64, t (3,) float64,
        with dst_pose ~ [s R | t] src_pose (rotations: R @ src_R ~ dst_R).
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4) or a.shape != b.shape or len(a) == 0:
        raise ValueError(f"align_sim3_poses: expected two (N, 4, 4) pose stacks, got "
                         f"{a.shape} and {b.shape}")
    m = np.einsum("nij,nkj->ik", b[:, :3, :3], a[:, :3, :3])
    u, _, vt = np.linalg.svd(m)
    r = u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt
    ca, cb = a[:, :3, 3], b[:, :3, 3]
    da, db = ca - ca.mean(0), cb - cb.mean(0)
    var = float((da ** 2).sum())
    s = float(((da @ r.T) * db).sum() / var) if var > 1e-18 else 1.0
    return s, r, cb.mean(0) - s * r @ ca.mean(0)


def trajectory_error(estimated: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Absolute trajectory error after Sim(3) alignment, and the scale and up errors.

    Args:
        estimated, truth: (N, 4, 4) camera-to-world poses of the same frames.
    Returns:
        ate_rmse_m: RMS camera-centre error after aligning `estimated` onto `truth` with
            the best similarity; scale_error: |s - 1| of that similarity (0 when the
            estimate is metric); up_error_deg: angle between the estimate's +z mapped by
            the rotation that best aligns the camera orientations and truth's +z;
            ate_se3_rmse_m: RMS error after the best rigid alignment (scale kept, so
            metric errors count).
    """
    e = np.asarray(estimated)[:, :3, 3]
    g = np.asarray(truth)[:, :3, 3]
    s, r, t = align_sim3(e, g)
    aligned = (s * (r @ e.T)).T + t
    ate = float(np.sqrt(((aligned - g) ** 2).sum(1).mean()))
    # Best rigid alignment: Umeyama without scale.
    ma, mb = e.mean(0), g.mean(0)
    u, _, vt = np.linalg.svd((g - mb).T @ (e - ma))
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r2 = u @ sign @ vt
    rigid = (r2 @ (e - ma).T).T + mb
    # Gravity error from the orientations (the chordal mean rotation truth <- estimate):
    # camera centres alone leave the roll about a straight path undetermined.
    _, r_rot, _ = align_sim3_poses(estimated, truth)
    up = r_rot @ np.array([0.0, 0.0, 1.0])
    return {"ate_rmse_m": ate, "scale_error": abs(s - 1.0),
            "ate_se3_rmse_m": float(np.sqrt(((rigid - g) ** 2).sum(1).mean())),
            "up_error_deg": float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))}
