"""Two-view geometry of structure from motion (`eprecon.geometry.two_view`)."""

import cv2
import numpy as np
import pytest
import torch

from eprecon.geometry.two_view import (
    mutual_matches,
    normalise_pixels,
    rotation_from_bearings,
    triangulate,
    triangulation_ok,
)

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _project(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    c = x @ p[:, :3].T + p[:, 3]
    return (c[:, :2] / c[:, 2:]) * 500.0 + [320.0, 240.0]


def _turn(deg_xyz) -> np.ndarray:
    return cv2.Rodrigues(np.radians(np.asarray(deg_xyz, float)))[0]


def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-2, -1.5, 3], [2, 1.5, 7], (n, 3))


def test_a_pure_turn_is_recovered():
    x = _points(300)
    r = _turn([1.0, 4.0, -0.5])
    pa = np.c_[np.eye(3), np.zeros(3)]
    pb = np.c_[r, np.zeros(3)]
    kinv = np.linalg.inv(K)
    est, inl = rotation_from_bearings(normalise_pixels(_project(pa, x), kinv),
                                      normalise_pixels(_project(pb, x), kinv))
    assert inl.all()
    assert np.allclose(est, r, atol=1e-9)
    assert np.isclose(np.linalg.det(est), 1.0)


def test_a_turn_with_a_small_step_and_wrong_tracks():
    x = _points(400, seed=1)
    r = _turn([0.0, -3.5, 0.0])
    pa = np.c_[np.eye(3), np.zeros(3)]
    pb = np.c_[r, -r @ np.array([0.015, 0.0, 0.01])]  # 1.5 cm while turning 3.5 deg
    kinv = np.linalg.inv(K)
    ua, ub = _project(pa, x), _project(pb, x)
    ub[:60] += np.random.default_rng(2).uniform(-40, 40, (60, 2))  # tracks that slid
    est, inl = rotation_from_bearings(normalise_pixels(ua, kinv), normalise_pixels(ub, kinv))
    off = np.degrees(np.arccos(np.clip((np.trace(est.T @ r) - 1) / 2, -1, 1)))
    assert off < 0.2
    assert inl[60:].mean() > 0.95 and inl[:60].mean() < 0.2


def test_rotation_from_bearings_rejects_bad_shapes():
    with pytest.raises(ValueError, match="same shape"):
        rotation_from_bearings(np.zeros((5, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="M >= 3"):
        rotation_from_bearings(np.zeros((2, 2)), np.zeros((2, 2)))


def test_triangulated_points_pass_their_checks_and_a_short_baseline_does_not():
    x = _points(50, seed=3)
    pa = np.c_[np.eye(3), np.zeros(3)]
    kinv = np.linalg.inv(K)
    for step, expect in ((0.5, True), (0.01, False)):
        pb = np.c_[np.eye(3), -np.array([step, 0.0, 0.0])]
        ua, ub = _project(pa, x), _project(pb, x)
        est = triangulate(pa, pb, normalise_pixels(ua, kinv), normalise_pixels(ub, kinv))
        assert np.allclose(est, x, atol=1e-6)
        ok = triangulation_ok(est, K, (pa, ua), (pb, ub), max_reproj_px=1.0,
                              min_angle_deg=1.5)
        assert ok.all() == expect


def test_mutual_matches_find_the_same_descriptors():
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(40, 128, generator=g), dim=1)
    perm = torch.randperm(40, generator=torch.Generator().manual_seed(1))
    m = mutual_matches(d, d[perm])
    assert len(m) == 40
    assert (perm[m[:, 1]].numpy() == m[:, 0]).all()
