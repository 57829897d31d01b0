"""Corners tracked through a video (`eprecon.geometry.tracking.CornerTracker`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from eprecon.geometry.tracking import CornerTracker, match_corners


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w)) * 255).astype(np.uint8)
    return cv2.GaussianBlur(img, (5, 5), 1.0)


def test_first_frame_detects_spaced_corners():
    tracker = CornerTracker(max_corners=300, min_distance_px=8)
    points, ids = tracker.track(_texture())
    assert points.shape == (len(ids), 2) and points.dtype == np.float32
    assert ids.dtype == np.int64 and 100 < len(ids) <= 300
    assert len(np.unique(ids)) == len(ids)
    d = np.linalg.norm(points[:, None] - points[None], axis=2)
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 8 - 1e-3


def test_a_shifted_frame_keeps_its_tracks_at_the_shift():
    img = _texture()
    tracker = CornerTracker(max_corners=300)
    p0, i0 = tracker.track(img)
    p1, i1 = tracker.track(np.roll(img, (2, 3), axis=(0, 1)))  # 3 px right, 2 px down
    _, a, b = np.intersect1d(i0, i1, return_indices=True)
    # Corners rolled off the far edges (3 px, 2 px) are lost; the rest move by the shift.
    assert len(a) > 0.8 * len(i0)
    np.testing.assert_allclose(np.median(p1[b] - p0[a], axis=0), [3.0, 2.0], atol=0.05)
    # New corners get new ids.
    assert set(i1) - set(i0) == set(i1[~np.isin(i1, i0)])


def test_a_blank_frame_loses_every_track_and_texture_starts_new_ones():
    tracker = CornerTracker(max_corners=200)
    _, i0 = tracker.track(_texture(seed=0))
    points, ids = tracker.track(np.full((240, 320), 128, np.uint8))
    assert len(ids) == 0 and points.shape == (0, 2)
    _, i2 = tracker.track(_texture(seed=1))
    assert len(i2) > 100 and i2.min() > i0.max()


def test_a_new_image_size_restarts_the_tracks():
    tracker = CornerTracker(max_corners=100)
    _, i0 = tracker.track(_texture(240, 320))
    points, i1 = tracker.track(_texture(120, 160))
    assert len(np.intersect1d(i0, i1)) == 0
    assert (points[:, 0] < 160).all() and (points[:, 1] < 120).all()


def test_bad_input():
    tracker = CornerTracker()
    with pytest.raises(ValueError, match="uint8"):
        tracker.track(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        tracker.track(np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="positive"):
        CornerTracker(max_corners=0)


def _shifted(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, m, (img.shape[1], img.shape[0]), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def test_match_corners_finds_a_shift_in_every_image():
    img = _texture()
    shifts = [(3.5, -2.25), (-6.0, 4.75)]
    corners, found = match_corners(img, [_shifted(img, *s) for s in shifts], max_corners=200)
    assert corners.shape[1] == 2 and 100 < len(corners) <= 200 and len(found) == 2
    for (idx, uv), (dx, dy) in zip(found, shifts):
        assert idx.dtype == np.int64 and uv.shape == (len(idx), 2)
        # Away from the reflected border, nearly every corner is found at its shift.
        inner = (corners[idx, 0] > 12) & (corners[idx, 0] < 308) \
            & (corners[idx, 1] > 12) & (corners[idx, 1] < 228)
        assert inner.sum() > 0.6 * len(corners)
        err = uv[inner] - corners[idx][inner] - [dx, dy]
        assert np.median(np.abs(err)) < 0.05


def test_match_corners_follows_a_large_motion_from_a_prediction():
    img = _texture(seed=1)
    far = _shifted(img, 90.0, 0.0)
    corners, [(idx, uv)] = match_corners(img, [far], max_corners=200)
    lost = len(idx)
    corners, [(idx, uv)] = match_corners(img, [far], max_corners=200,
                                         predict=lambda i, p: p + np.array([88.0, 1.0]))
    visible = corners[idx, 0] < 320 - 90 - 8
    assert len(idx) > lost and visible.sum() > 50
    assert np.median(np.abs(uv[visible] - corners[idx][visible] - [90.0, 0.0])) < 0.05


def test_match_corners_rejects_bad_images():
    img = _texture()
    with pytest.raises(ValueError, match="uint8"):
        match_corners(img.astype(np.float32), [img])
    with pytest.raises(ValueError, match="one size"):
        match_corners(img, [img[:100]])
    blank = np.zeros_like(img)
    corners, [(idx, uv)] = match_corners(blank, [img])
    assert corners.shape == (0, 2) and idx.shape == (0,) and uv.shape == (0, 2)
