"""The SfM front end: tracked corners or SIFT chosen from the first frames' motion, and
pycolmap's logging (`pipeline.stages.sfm`)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest


def _texture(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = (rng.random((h, w)) * 255).astype(np.uint8)
    return cv2.GaussianBlur(img, (5, 5), 1.0)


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

    from pipeline.stages.sfm.state import quiet_colmap

    before = pycolmap.logging.minloglevel
    with quiet_colmap(True):
        assert pycolmap.logging.minloglevel == 2
    assert pycolmap.logging.minloglevel == before
    pycolmap.logging.minloglevel = 0
    try:
        with quiet_colmap(False):
            assert pycolmap.logging.minloglevel == 0
    finally:
        pycolmap.logging.minloglevel = before


def test_link_checks_on_two_threads_match_one_thread(tmp_path):
    """The two-view checks run on a pool: the verified links, and the order they reach
    the database, are those of one thread."""
    from pipeline.stages.sfm import IncrementalSfm, SfmConfig

    big = _texture(240, 320 + 8 * 12)
    images = [big[:, i * 3:i * 3 + 320].copy() for i in range(12)]
    links = []
    for threads in (1, 2):
        # No first map yet (bootstrap_frames beyond the stream): every frame's links are
        # checked as it comes.
        sfm = IncrementalSfm(SfmConfig(features="klt", num_threads=threads,
                                       bootstrap_frames=50, max_bootstrap_frames=60),
                             work_dir=tmp_path / f"sfm{threads}")
        try:
            for frame in _frames(images):
                sfm.add(frame)
            assert (sfm._pool is None) == (threads == 1)
            links.append({(j, f.index): m.tolist() for f in sfm._feats.values()
                          for j, m in f.matches.items()})
            checked = sorted(sfm._verified)
        finally:
            sfm.close()
    assert links[0] == links[1]
    # Frames 1 .. 11, each checked against every earlier frame at the match offsets.
    assert len(checked) == sum(sum(1 for off in SfmConfig().match_offsets if off <= n)
                               for n in range(1, 12))
    assert len(links[0]) >= len(checked)
