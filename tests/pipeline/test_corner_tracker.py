"""The SfM front end's corner tracker (`pipeline.stages.sfm.CornerTracker`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.stages.sfm import CornerTracker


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


def _frames(images):
    from eprecon.geometry.camera import Intrinsics
    from pipeline.messages import FrameMsg

    k = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
    return [FrameMsg(i, i / 30, np.repeat(im[..., None], 3, axis=2), k)
            for i, im in enumerate(images)]


@pytest.mark.parametrize("step_px, expected", [(2, "klt"), (60, "sift")])
def test_sfm_tracks_corners_on_smooth_video_and_matches_sift_on_jumps(tmp_path, step_px,
                                                                        expected):
    from pipeline.stages.sfm import IncrementalSfm, SfmConfig

    big = _texture(240, 320 + 8 * 60)
    images = [big[:, i * step_px:i * step_px + 320].copy() for i in range(8)]
    sfm = IncrementalSfm(SfmConfig(auto_frames=6), work_dir=tmp_path / "sfm")
    try:
        assert sfm.features is None
        for frame in _frames(images):
            sfm.add(frame)
        assert sfm.features == expected
        assert any(n.startswith("features: ") for n in sfm.notes)
        # Every frame reached the map's database, the waiting ones included.
        assert len(sfm._order) == len(images)
    finally:
        sfm.close()


def test_sfm_decides_at_the_end_of_a_short_stream(tmp_path):
    from pipeline.stages.sfm import IncrementalSfm, SfmConfig

    sfm = IncrementalSfm(SfmConfig(auto_frames=6), work_dir=tmp_path / "sfm")
    try:
        frames = _frames([_texture(seed=s) for s in range(3)])
        for frame in frames:
            assert sfm.add(frame) == []
        out = sfm.finish()
        assert sfm.features == "sift"  # unrelated frames: nothing tracks
        assert [f.index for f in out] == [0, 1, 2]
    finally:
        sfm.close()


def test_pycolmap_logging_is_quiet_unless_asked_for():
    import pycolmap

    from pipeline.stages.sfm import _quiet_colmap

    before = pycolmap.logging.minloglevel
    with _quiet_colmap(True):
        assert pycolmap.logging.minloglevel == 2
    assert pycolmap.logging.minloglevel == before
    pycolmap.logging.minloglevel = 0
    try:
        with _quiet_colmap(False):
            assert pycolmap.logging.minloglevel == 0
    finally:
        pycolmap.logging.minloglevel = before
