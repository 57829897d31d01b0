"""The sweep sources' poses fitted to the images (`eprecon.geometry.source_poses`): a known
answer from exact projections of noisy poses, outliers, true poses left where they are,
bad input, and the whole path on rendered views of a textured room."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from eprecon.geometry.camera import look_at
from eprecon.geometry.source_poses import fitted_source_poses, pose_error_px, refine_sources

K = np.array([[300.0, 0.0, 159.5], [0.0, 300.0, 119.5], [0.0, 0.0, 1.0]])
ROOM_M = np.array([4.0, 3.5, 2.6])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(a @ b.T).as_rotvec())))


def _perturbed(pose: np.ndarray, deg: float, metres: float, rng) -> np.ndarray:
    out = pose.copy()
    out[:3, :3] = Rotation.from_rotvec(np.radians(deg) * rng.standard_normal(3)
                                       ).as_matrix() @ pose[:3, :3]
    out[:3, 3] += metres * rng.standard_normal(3)
    return out


def _problem(noise_px: float = 0.1, seed: int = 0):
    """Corners of a reference at 1-4 m, seen by four sources 8-15 cm away, turned a few
    degrees: (ref_px, point, source, uv, true src_from_ref (4, 4, 4))."""
    rng = np.random.default_rng(seed)
    n = 300
    ref_px = rng.uniform([10, 10], [310, 230], (n, 2))
    z = rng.uniform(1.0, 4.0, n)
    x = np.concatenate([ref_px, np.ones((n, 1))], 1) @ np.linalg.inv(K).T * z[:, None]
    truth = []
    for i in range(4):
        t = np.eye(4)
        t[:3, :3] = Rotation.from_rotvec(np.radians(3.0) * rng.standard_normal(3)).as_matrix()
        direction = rng.standard_normal(3)
        t[:3, 3] = (0.08 + 0.02 * i) * direction / np.linalg.norm(direction)
        truth.append(t)
    truth = np.stack(truth)
    point, source, uv = [], [], []
    for i, t in enumerate(truth):
        y = x @ t[:3, :3].T + t[:3, 3]
        q = y @ K.T
        q = q[:, :2] / q[:, 2:3] + noise_px * rng.standard_normal((n, 2))
        seen = rng.random(n) < 0.8
        point.append(np.nonzero(seen)[0])
        source.append(np.full(seen.sum(), i))
        uv.append(q[seen])
    return ref_px, np.concatenate(point), np.concatenate(source), np.concatenate(uv), truth


def test_noisy_poses_are_pulled_to_the_truth():
    ref_px, point, source, uv, truth = _problem()
    rng = np.random.default_rng(1)
    given = np.stack([_perturbed(t, 0.3, 0.002, rng) for t in truth])
    fit = refine_sources(ref_px, K, point, source, uv, np.repeat(K[None], 4, 0), given)
    assert fit.src_from_ref.shape == (4, 4, 4) and fit.inv_depth.shape == (len(ref_px),)
    before = [_angle_deg(g[:3, :3], t[:3, :3]) for g, t in zip(given, truth)]
    after = [_angle_deg(f[:3, :3], t[:3, :3]) for f, t in zip(fit.src_from_ref, truth)]
    assert np.mean(after) < 0.25 * np.mean(before)
    assert fit.before_px > 1.0 and fit.after_px < 0.3 and fit.inliers.mean() > 0.95
    # The baselines' lengths (the metric scale) stay near the given ones.
    lengths = np.linalg.norm(fit.src_from_ref[:, :3, 3], axis=1)
    assert np.allclose(lengths, np.linalg.norm(given[:, :3, 3], axis=1), atol=0.006)


def test_true_poses_stay_and_outliers_are_named():
    ref_px, point, source, uv, truth = _problem()
    rng = np.random.default_rng(2)
    bad = rng.random(len(uv)) < 0.1
    uv = uv.copy()
    uv[bad] += rng.uniform(20, 60, (bad.sum(), 2))
    fit = refine_sources(ref_px, K, point, source, uv, np.repeat(K[None], 4, 0), truth)
    moved = [_angle_deg(f[:3, :3], t[:3, :3]) for f, t in zip(fit.src_from_ref, truth)]
    assert max(moved) < 0.03 and fit.before_px < 0.3
    assert not fit.inliers[bad].any() and fit.inliers[~bad].mean() > 0.98


def test_too_few_observations_keep_the_given_poses():
    ref_px, point, source, uv, truth = _problem()
    fit = refine_sources(ref_px, K, point[:20], source[:20], uv[:20],
                         np.repeat(K[None], 4, 0), truth)
    assert np.array_equal(fit.src_from_ref, truth) and np.isnan(fit.before_px)


def test_bad_input_is_refused():
    ref_px, point, source, uv, truth = _problem()
    ks = np.repeat(K[None], 4, 0)
    with pytest.raises(ValueError, match="uv"):
        refine_sources(ref_px, K, point, source, uv[:-1], ks, truth)
    with pytest.raises(ValueError, match="k_src"):
        refine_sources(ref_px, K, point, source, uv, ks[:3], truth)
    with pytest.raises(ValueError, match="out of range"):
        refine_sources(ref_px, K, point, source + 4, uv, ks, truth)


def _render(pose: np.ndarray) -> np.ndarray:
    """(240, 320) uint8 view from inside a textured box room [0, ROOM_M]."""
    v, u = np.mgrid[0:240, 0:320].astype(np.float64)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) \
        @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (ROOM_M - o) / d, np.where(d < 0, -o / d, np.inf))
    p = o + d * t.min(-1, keepdims=True)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    g = (0.5 + 0.15 * np.sin(19 * x + 4 * np.sin(7 * z)) + 0.15 * np.cos(17 * y + 3 * x * z)
         + 0.1 * np.sin(29 * z + 6 * np.cos(5 * y)) + 0.1 * np.sin(41 * (x + y + z)))
    return np.clip(g * 255, 0, 255).round().astype(np.uint8)


def test_fitted_source_poses_on_rendered_views():
    poses = []
    for i in range(5):
        a = np.radians(25 + 2.5 * i)
        eye = np.array([1.0 + 0.05 * i, 1.0 + 0.02 * i, 1.4])
        poses.append(look_at(eye, eye + np.array([np.cos(a), np.sin(a), -0.1])).numpy())
    poses = np.stack(poses)
    greys = {i: _render(p) for i, p in enumerate(poses)}
    ref, sources = 2, [0, 1, 3, 4]
    ks = np.repeat(K[None], 4, 0)
    rng = np.random.default_rng(3)
    noisy = poses.copy()
    for j in sources:
        noisy[j] = _perturbed(poses[j], 0.3, 0.002, rng)
    # True poses agree with the images and are kept as they are.
    kept, fit = fitted_source_poses(greys[ref], [greys[j] for j in sources], K, ks,
                                    poses[ref], poses[sources])
    assert fit is not None and fit.before_px < 0.5 and np.array_equal(kept, poses[sources])
    fitted, fit = fitted_source_poses(greys[ref], [greys[j] for j in sources], K, ks,
                                      noisy[ref], noisy[sources])
    assert fit.before_px > 1.0 and fit.after_px < 0.5

    def errors(ps):
        return [_angle_deg((np.linalg.inv(p) @ poses[ref])[:3, :3],
                           (np.linalg.inv(poses[j]) @ poses[ref])[:3, :3])
                for p, j in zip(ps, sources)]

    assert np.mean(errors(fitted)) < 0.4 * np.mean(errors(noisy[sources]))
    assert pose_error_px(greys, K, poses, [(ref, sources)]) < 0.5
    assert pose_error_px(greys, K, noisy, [(ref, sources)]) > 1.0
    assert np.isnan(pose_error_px(greys, K, noisy, [(ref, [])]))
