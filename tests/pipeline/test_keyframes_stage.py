"""The keyframe stage: the same keyframes as `select_keyframes`, fragments of 9, FBVs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eprecon.data.keyframes import make_fragments, select_keyframes
from eprecon.data.synthetic import build_scene_description
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.volume import fragment_volume
from pipeline.graph import Graph, Source
from pipeline.messages import FrameMsg, KeyframeWindowMsg
from pipeline.stages.keyframes import KeyframeStage

# The generator's camera, at a tiny image size (the FBV depends on the field of view).
K = Intrinsics(577.87, 577.87, 319.5, 239.5, 640, 480).resized(8, 6)


@pytest.fixture(scope="module")
def walk() -> np.ndarray:
    """(150, 4, 4) a handheld-like camera path through a generated room (+z up)."""
    _, poses = build_scene_description(0, 0, "tiny", 150)
    return poses


def _frames(poses: np.ndarray, missing: set[int] = frozenset()) -> list[FrameMsg]:
    image = np.zeros((K.height, K.width, 3), dtype=np.uint8)
    return [FrameMsg(i, i / 30.0, image, K, None if i in missing else poses[i], "test", i)
            for i in range(len(poses))]


class Frames(Source):
    name = "capture"

    def __init__(self, frames):
        self.frames = frames

    def messages(self):
        yield from self.frames


def _run(frames, **kw) -> tuple[list[KeyframeWindowMsg], KeyframeStage]:
    stage = KeyframeStage(**kw)
    out = Graph([Frames(frames), stage]).run().outputs
    return out, stage


def test_matches_select_keyframes_and_make_fragments(walk):
    windows, stage = _run(_frames(walk))
    expected = select_keyframes(walk)
    assert stage.keyframe_indices == expected.tolist()
    fragments = make_fragments(expected, 9, 3)
    assert [w.fragment for w in windows] == list(range(len(fragments)))
    for w, ids in zip(windows, fragments):
        assert w.frame_indices.tolist() == ids.tolist()
        assert w.timestamp_s == w.frames[-1].timestamp_s
        fbv = fragment_volume(torch.from_numpy(walk[ids]),
                              torch.stack([K.matrix(torch.float64)] * len(ids)),
                              (K.height, K.width), 3.0, 0.04, (96, 96, 96), 8, -0.2)
        assert w.grid == fbv
    assert all(len(w.frames) == 9 for w in windows[:-1])


def test_rule_and_thresholds_are_passed_on(walk):
    _, stage = _run(_frames(walk), rule="and", min_rotation_deg=5.0, min_translation_m=0.05)
    expected = select_keyframes(walk, 5.0, 0.05, "and")
    assert stage.keyframe_indices == expected.tolist()


def test_frames_without_pose_are_skipped(walk):
    missing = {3, 4, 40, 41, 42}
    _, stage = _run(_frames(walk, missing))
    posed = [i for i in range(len(walk)) if i not in missing]
    expected = np.asarray(posed)[select_keyframes(walk[posed])]
    assert stage.keyframe_indices == expected.tolist()
    assert stage.frames_without_pose == len(missing)


@pytest.mark.parametrize(("keyframes", "sizes"), [(11, [9]), (12, [9, 3]), (20, [9, 9]),
                                                 (5, [5]), (2, [])])
def test_last_partial_fragment_needs_three_keyframes(keyframes, sizes):
    # A camera stepping 0.2 m per frame along x: every frame is a keyframe.
    poses = np.tile(np.eye(4), (keyframes, 1, 1))
    poses[:, 0, 3] = 0.2 * np.arange(keyframes)
    windows, _ = _run(_frames(poses))
    assert [len(w.frames) for w in windows] == sizes


def test_fbv_floor_can_be_centred():
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 0.2, 0.4]
    windows, _ = _run(_frames(poses), fbv_z_min_m=None, dims=None)
    fbv = fragment_volume(torch.from_numpy(poses),
                          torch.stack([K.matrix(torch.float64)] * 3), (K.height, K.width),
                          dims=None)
    assert windows[0].grid == fbv


def test_window_tensors_round_trip(walk):
    windows, _ = _run(_frames(walk[:60]))
    w = windows[0]
    back = KeyframeWindowMsg.from_tensors(w.fragment, w.timestamp_s, w.tensors())
    assert back.grid == w.grid and back.frame_indices.tolist() == w.frame_indices.tolist()
    assert np.array_equal(back.world_from_cam, w.world_from_cam)
    assert np.array_equal(back.images, w.images)
    assert [f.intrinsics for f in back.frames] == [f.intrinsics for f in w.frames]
