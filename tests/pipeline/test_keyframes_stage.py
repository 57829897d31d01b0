"""The keyframe stage: the same keyframes as `select_keyframes`, fragments of 9, FBVs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eprecon.data.keyframes import make_fragments, select_keyframes
from eprecon.data.synthetic import build_scene_description
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.mvs import MvsConfig, view_depth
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


def _plane_image(world_from_cam: np.ndarray, k: Intrinsics) -> np.ndarray:
    """(H, W, 3) uint8 view of a textured wall at world z = 2 m, for a camera looking
    down +z."""
    v, u = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1)
    d = rays @ world_from_cam[:3, :3].T
    pts = world_from_cam[:3, 3] + d * ((2.0 - world_from_cam[2, 3]) / d[..., 2])[..., None]
    x, y = pts[..., 0], pts[..., 1]
    g = 0.5 + 0.2 * np.sin(23 * x + 3 * np.sin(11 * y)) + 0.2 * np.cos(17 * y + 5 * x * x)
    return np.repeat((g * 255).round().astype(np.uint8)[..., None], 3, -1)


def test_streamed_sweep_depth_is_the_offline_depth():
    # A camera sliding sideways 3 cm a frame in front of a textured wall (a frame 6 cm
    # away is a short baseline that a 9 cm one displaces once it arrives), pausing for
    # 15 frames, with a frame that has no pose, and the last keyframe ending the stream
    # short of sources: each keyframe's streamed depth equals, bit for bit, the sweep
    # over `pick_sources` of the whole posed sequence.
    k = Intrinsics(72.0, 72.0, 39.5, 29.5, 80, 60)
    cfg = MvsConfig(size=(30, 40), num_planes=16)
    steps = np.r_[np.zeros(1), np.full(25, 0.03), np.full(15, 0.001), np.full(18, 0.03)]
    poses = np.repeat(np.eye(4)[None], len(steps), 0)
    poses[:, 0, 3] = np.cumsum(steps)
    frames = [FrameMsg(i, i / 30.0, _plane_image(p, k), k, None if i == 50 else p, "test", i)
              for i, p in enumerate(poses)]
    windows, stage = _run(frames, mvs=cfg, fragment_size=4, min_fragment_size=1)
    posed = [f for f in frames if f.world_from_cam is not None]
    position = {f.index: n for n, f in enumerate(posed)}
    all_poses = np.stack([f.world_from_cam for f in posed])
    got = [f for w in windows for f in w.frames]
    assert [f.index for f in got] == stage.keyframe_indices
    for f in got:
        want = view_depth([p.image for p in posed], [p.intrinsics for p in posed], all_poses,
                          position[f.index], cfg)
        assert want is not None and (want[0] > 0).mean() > 0.5
        assert np.array_equal(f.depth_m, want[0]) and f.depth_intrinsics == want[1]
