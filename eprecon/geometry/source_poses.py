"""The poses of a plane sweep's source views, fitted to the images: a small bundle
adjustment around one reference view.

Given poses of real sequences disagree with their images (a tracker's drift, a depth
camera's poses used for the colour camera, timing): on the shared real kitchen corners
matched between neighbouring frames lie a median 1.5 px off the epipolar lines its poses
imply, against 0.2-0.4 px on rendered sequences, and a plane sweep's depth errs in
proportion to that over the baseline. Here the reference stays as given, its corners are
points on its own rays (one inverse depth each), and each source gets a rotation and
translation that reproject those points onto where the corners were found in it, with a
Gaussian prior that holds it near the given pose (which fixes the metric scale and keeps
weakly seen directions where they were). Gauss-Newton with the points eliminated (Schur
complement) and a Cauchy loss; a few ms for hundreds of points.

    fit = refine_sources(ref_px, k_ref, point, source, uv, k_src, src_from_ref)
    world_from_src = world_from_ref @ inv(fit.src_from_ref[s])
    # or, from the images: corners matched, fitted, kept where the given poses are off
    world_from_src, fit = fitted_source_poses(gray_ref, gray_srcs, k_ref, k_srcs,
                                              world_from_ref, world_from_srcs)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from eprecon.geometry.tracking import match_corners


@dataclass(frozen=True)
class SourceFit:
    """What `refine_sources` found.

    Attributes:
        src_from_ref: (S, 4, 4) float64 refined poses of the reference in each source's
            camera, metres.
        inv_depth: (N,) float64 inverse depth (1 / z, 1/m) of each reference corner.
        before_px, after_px: median reprojection error, pixels, of the inlier
            observations with the depths fitted to the given poses, and after.
        inliers: (M,) bool, observations within `max_error_px` after the fit.
    """

    src_from_ref: np.ndarray
    inv_depth: np.ndarray
    before_px: float
    after_px: float
    inliers: np.ndarray


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _project(k: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(M, 3, 3) camera matrices, (M, 3) camera points -> (M, 2) pixels."""
    z = np.maximum(y[:, 2], 1e-9)
    return np.stack([k[:, 0, 0] * y[:, 0] / z + k[:, 0, 2],
                     k[:, 1, 1] * y[:, 1] / z + k[:, 1, 2]], 1)


def refine_sources(ref_px: np.ndarray, k_ref: np.ndarray, point: np.ndarray,
                   source: np.ndarray, uv: np.ndarray, k_src: np.ndarray,
                   src_from_ref: np.ndarray, *, sigma_rot_deg: float = 0.5,
                   sigma_trans_m: float = 0.005, loss_px: float = 1.0,
                   max_error_px: float = 4.0, iterations: int = 10) -> SourceFit:
    """Source poses (and the reference corners' depths) fitted to the corners' positions
    in the sources (module docstring).

    Args:
        ref_px: (N, 2) float pixels of the corners in the reference view.
        k_ref: (3, 3) float camera matrix of the reference.
        point, source: (M,) int index of each observation's corner (into `ref_px`) and
            source view (into `k_src`).
        uv: (M, 2) float pixels of each observation in its source view.
        k_src: (S, 3, 3) float camera matrices of the sources.
        src_from_ref: (S, 4, 4) float given poses of the reference in each source's
            camera, metres.
        sigma_rot_deg, sigma_trans_m: the prior's standard deviations: a source turned
            by `sigma_rot_deg` from its given pose (or moved by `sigma_trans_m` along one
            axis) costs as much as one observation off by `loss_px`.
        loss_px: the Cauchy loss's scale.
        max_error_px: observations further off than this after fitting the depths to the
            given poses are left out; `SourceFit.inliers` uses it after the fit too.
        iterations: Gauss-Newton (Levenberg-Marquardt damped) steps at most.
    Returns:
        `SourceFit`.
    """
    ref_px = np.asarray(ref_px, np.float64)
    uv = np.asarray(uv, np.float64)
    point = np.asarray(point, np.int64)
    source = np.asarray(source, np.int64)
    k_src = np.asarray(k_src, np.float64)
    given = np.asarray(src_from_ref, np.float64)
    n, s = len(ref_px), len(k_src)
    m = len(point)
    if ref_px.ndim != 2 or ref_px.shape[1] != 2 or uv.shape != (m, 2) or source.shape != (m,):
        raise ValueError(f"need ref_px (N, 2), point and source (M,), uv (M, 2); got "
                         f"{ref_px.shape}, {point.shape}, {source.shape}, {uv.shape}")
    if k_src.shape != (s, 3, 3) or given.shape != (s, 4, 4) or np.shape(k_ref) != (3, 3):
        raise ValueError(f"need k_ref (3, 3), k_src (S, 3, 3), src_from_ref (S, 4, 4); got "
                         f"{np.shape(k_ref)}, {k_src.shape}, {given.shape}")
    if m and (point.min() < 0 or point.max() >= n or source.min() < 0 or source.max() >= s):
        raise ValueError("an observation's point or source index is out of range")
    rays = np.concatenate([ref_px, np.ones((n, 1))], 1) @ np.linalg.inv(k_ref).T  # z = 1
    r0, t0 = given[:, :3, :3], given[:, :3, 3]
    ks = k_src[source]

    def residuals(rot, trans, inv):
        x = rays[point] / inv[point, None]
        y = np.einsum("mij,mj->mi", rot[source], x) + trans[source]
        return _project(ks, y) - uv, x, y

    # Each corner's depth from the given poses: the median over its observations of the
    # least-squares z along its ray that each one implies (x_n * y_z = y_x and
    # y_n * y_z = y_y with y = z R ray + t), so that one wrong match does not move it.
    rr = np.einsum("mij,mj->mi", r0[source], rays[point])
    xn = (uv - ks[:, :2, 2]) / np.stack([ks[:, 0, 0], ks[:, 1, 1]], 1)
    tt = t0[source]
    a = np.stack([xn[:, 0] * rr[:, 2] - rr[:, 0], xn[:, 1] * rr[:, 2] - rr[:, 1]], 1)
    b = np.stack([tt[:, 0] - xn[:, 0] * tt[:, 2], tt[:, 1] - xn[:, 1] * tt[:, 2]], 1)
    den = (a * a).sum(1)
    z_obs = np.where(den > 1e-12, (a * b).sum(1) / np.maximum(den, 1e-12), 0.0)
    z = np.zeros(n)
    if m:
        order = np.lexsort((z_obs, point))
        starts = np.searchsorted(point[order], np.arange(n))
        counts = np.bincount(point, minlength=n)
        has = counts > 0
        mid = starts + (counts - 1) // 2
        z[has] = z_obs[order][mid[has]]
    ok = z > 0.05
    inv = 1.0 / np.clip(np.where(ok, z, np.median(z[ok]) if ok.any() else 2.0), 0.05, 100.0)
    res0, _, _ = residuals(r0, t0, inv)
    use = np.linalg.norm(res0, axis=1) < max_error_px
    empty = SourceFit(given.copy(), inv, float("nan"), float("nan"), use)
    if use.sum() < 6 * s + 10:
        return empty
    before = float(np.median(np.linalg.norm(res0[use], axis=1)))
    prior = np.concatenate([np.full(3, (loss_px / np.radians(sigma_rot_deg)) ** 2),
                            np.full(3, (loss_px / sigma_trans_m) ** 2)])

    def cost(rot, trans, inv, omega):
        res, _, _ = residuals(rot, trans, inv)
        e2 = (res[use] ** 2).sum(1)
        return float((loss_px ** 2 * np.log1p(e2 / loss_px ** 2)).sum()
                     + (prior[:3] * (omega ** 2).sum(1)[:, None]).sum() / 3
                     + (prior[3:] * ((trans - t0) ** 2).sum(1)[:, None]).sum() / 3)

    rot, trans, omega = r0.copy(), t0.copy(), np.zeros((s, 3))
    current = cost(rot, trans, inv, omega)
    lam = 1e-3
    pt, sc = point[use], source[use]
    for _ in range(iterations):
        res, x, y = residuals(rot, trans, inv)
        res, x, y = res[use], x[use], y[use]
        kk = ks[use]
        zc = np.maximum(y[:, 2], 1e-9)
        fx, fy = kk[:, 0, 0], kk[:, 1, 1]
        dproj = np.zeros((len(y), 2, 3))  # d pixel / d camera point
        dproj[:, 0, 0] = fx / zc
        dproj[:, 0, 2] = -fx * y[:, 0] / zc ** 2
        dproj[:, 1, 1] = fy / zc
        dproj[:, 1, 2] = -fy * y[:, 1] / zc ** 2
        rx = np.einsum("mij,mj->mi", rot[sc], x)
        # Left perturbations: rot <- exp(d_omega) rot, trans <- trans + d_trans.
        jp = np.concatenate([dproj @ -_skew(rx), dproj], 2)  # (M, 2, 6)
        jd = (dproj @ (-rx / inv[pt, None])[:, :, None])[:, :, 0]  # (M, 2): d / d inv
        w = 1.0 / (1.0 + (res ** 2).sum(1) / loss_px ** 2)  # Cauchy IRLS weights
        hpp = np.zeros((s, 6, 6))
        np.add.at(hpp, sc, w[:, None, None] * np.einsum("mki,mkj->mij", jp, jp))
        gp = np.zeros((s, 6))
        np.add.at(gp, sc, w[:, None] * np.einsum("mki,mk->mi", jp, res))
        hdd = np.bincount(pt, w * (jd ** 2).sum(1), n) + 1e-9
        gd = np.bincount(pt, w * (jd * res).sum(1), n)
        hpd = np.zeros((s, n, 6))
        np.add.at(hpd, (sc, pt), w[:, None] * np.einsum("mki,mk->mi", jp, jd))
        gp = gp + np.concatenate([omega, trans - t0], 1) * prior
        big_h = np.zeros((6 * s, 6 * s))
        for i in range(s):
            big_h[6 * i:6 * i + 6, 6 * i:6 * i + 6] = hpp[i] + np.diag(prior)
        flat = hpd.transpose(0, 2, 1).reshape(6 * s, n)  # (6S, N)
        schur = big_h - (flat / hdd) @ flat.T
        g_red = gp.reshape(-1) - flat @ (gd / hdd)
        improved = False
        for _ in range(5):
            step = -np.linalg.solve(schur + lam * np.diag(np.diag(schur) + 1e-9), g_red)
            d_inv = -(gd + flat.T @ step) / (hdd * (1 + lam))
            dp = step.reshape(s, 6)
            turn = Rotation.from_rotvec(dp[:, :3]).as_matrix()
            rot_n = turn @ rot
            trans_n = trans + dp[:, 3:]
            inv_n = np.clip(inv + d_inv, 1e-3, 20.0)
            omega_n = Rotation.from_matrix(rot_n @ np.transpose(r0, (0, 2, 1))).as_rotvec()
            new = cost(rot_n, trans_n, inv_n, omega_n)
            if new < current:
                rot, trans, inv, omega, current = rot_n, trans_n, inv_n, omega_n, new
                lam = max(lam / 3, 1e-6)
                improved = True
                break
            lam *= 10
        if not improved or np.abs(step).max() < 1e-7:
            break
    res, _, _ = residuals(rot, trans, inv)
    err = np.linalg.norm(res, axis=1)
    out = np.tile(np.eye(4), (s, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = rot, trans
    return SourceFit(out, inv, before, float(np.median(err[use])), err < max_error_px)


def fitted_source_poses(gray_ref: np.ndarray, gray_sources: list[np.ndarray],
                        k_ref: np.ndarray, k_sources: np.ndarray, world_from_ref: np.ndarray,
                        world_from_sources: np.ndarray, *, min_error_px: float = 1.0,
                        max_corners: int = 400, min_observations: int = 60,
                        guess_depth_m: float = 2.0
                        ) -> tuple[np.ndarray, SourceFit | None]:
    """The sources' poses for a plane sweep of the reference: fitted to the reference's
    corners found in them (`match_corners`, `refine_sources`) where the given poses leave
    those corners a median of more than `min_error_px` off; else as given.

    Measured 2026-12-24 (keyframes of a photometric generated room and ICL-NUIM, their
    sweep sources; AMD EPYC, 2 threads): with 0.1 deg / 3 mm of noise per frame (the
    shared real kitchen's epipolar error) the given poses leave a median 2.0-2.2 px
    (10th percentile 1.3), the true ones 0.2-0.4 px (90th percentile 0.6); fitted, the
    sources' rotation error against the truth falls 0.23 -> 0.09-0.16 deg and the sweep's
    median depth error 3.3 -> 2.8-3.0 % (abs rel 0.080 -> 0.068-0.070). On true poses
    the fit moves them by 0.05-0.07 deg for nothing (depth error 1.5 -> 2.7 % on
    ICL-NUIM), hence the threshold. ~70 ms a keyframe of four sources at 640 x 480.

    Args:
        gray_ref, gray_sources: (H, W) uint8 images of the reference and its sources,
            full resolution (corner positions need it).
        k_ref, k_sources: (3, 3) and (S, 3, 3) float camera matrices at that resolution.
        world_from_ref, world_from_sources: (4, 4) and (S, 4, 4) float poses, metres.
        guess_depth_m: where the corners are first looked for in a source: at this depth
            under the given poses.
    Returns:
        ((S, 4, 4) float64 poses of the sources; the `SourceFit`, None where too few
        corners were found to fit).
    """
    world_from_sources = np.asarray(world_from_sources, np.float64)
    world_from_ref = np.asarray(world_from_ref, np.float64)
    s = len(gray_sources)
    if world_from_sources.shape != (s, 4, 4) or np.shape(k_sources) != (s, 3, 3):
        raise ValueError(f"need (S, 4, 4) poses and (S, 3, 3) camera matrices for "
                         f"{s} sources, got {world_from_sources.shape} and "
                         f"{np.shape(k_sources)}")
    src_from_ref = np.linalg.inv(world_from_sources) @ world_from_ref
    k_inv = np.linalg.inv(np.asarray(k_ref, np.float64))

    def predict(i: int, px: np.ndarray) -> np.ndarray:
        # Where a corner at `guess_depth_m` would be in source i: a turn moves every
        # pixel alike, which the pyramid alone may not follow.
        rays = np.concatenate([px, np.ones((len(px), 1))], 1) @ k_inv.T
        y = rays * guess_depth_m @ src_from_ref[i, :3, :3].T + src_from_ref[i, :3, 3]
        q = y @ np.asarray(k_sources[i], np.float64).T
        return q[:, :2] / np.maximum(q[:, 2:3], 1e-6)

    corners, found = match_corners(gray_ref, list(gray_sources), max_corners,
                                   predict=predict)
    point = np.concatenate([f[0] for f in found]) if found else np.zeros(0, np.int64)
    if len(point) < min_observations:
        return world_from_sources.copy(), None
    source = np.concatenate([np.full(len(f[0]), i, np.int64) for i, f in enumerate(found)])
    uv = np.concatenate([f[1] for f in found])
    fit = refine_sources(corners, k_ref, point, source, uv, k_sources, src_from_ref)
    if not fit.before_px > min_error_px:  # also where the fit had too little to go on
        return world_from_sources.copy(), fit
    return world_from_ref @ np.linalg.inv(fit.src_from_ref), fit


def pose_error_px(greys: dict[int, np.ndarray], k: np.ndarray, world_from_cam: np.ndarray,
                  pairs: list[tuple[int, list[int]]]) -> float:
    """How far given poses are from their images: the median, over reference frames, of
    the median reprojection error (pixels) of each reference's corners in its sources
    with the corners' depths fitted to the given poses (`SourceFit.before_px`).

    Args:
        greys: (H, W) uint8 full-resolution grey images by frame index.
        k: (3, 3) float camera matrix (one camera).
        world_from_cam: (N, 4, 4) float poses, metres.
        pairs: (reference, its sources) frame indices.
    Returns:
        pixels; nan where no reference had enough corners.
    """
    poses = np.asarray(world_from_cam, np.float64)
    errors = []
    for ref, sources in pairs:
        if not sources:
            continue
        kk = np.repeat(np.asarray(k, np.float64)[None], len(sources), 0)
        _, fit = fitted_source_poses(greys[ref], [greys[j] for j in sources], k, kk,
                                     poses[ref], poses[list(sources)],
                                     min_error_px=float("inf"))
        if fit is not None and np.isfinite(fit.before_px):
            errors.append(fit.before_px)
    return float(np.median(errors)) if errors else float("nan")


__all__ = ["SourceFit", "fitted_source_poses", "pose_error_px", "refine_sources"]
