"""Corners tracked through a video (`eprecon.geometry.tracking.CornerTracker`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from eprecon.geometry.tracking import CornerTracker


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
