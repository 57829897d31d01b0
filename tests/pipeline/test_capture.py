"""The capture stage: dataset folders, videos, recordings; skips and input errors."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from eprecon.data.frames import DataError
from pipeline.graph import Graph
from pipeline.record import Recorder
from pipeline.stages.capture import CaptureStage
from tests.data import fixtures as fx


def _frames(stage: CaptureStage) -> list:
    return list(stage.messages())


def test_dataset_folder(tmp_path):
    scene = fx.make_scannet(tmp_path, n=6)
    cap = CaptureStage(scene)
    assert cap.kind == "scannet" and cap.has_poses and cap.up_axis == "+z"
    assert cap.frames_listed == 6 and not cap.intrinsics_guessed
    frames = _frames(cap)
    assert [f.index for f in frames] == list(range(6))
    assert [f.source_id for f in frames] == list(range(6))
    np.testing.assert_allclose(frames[2].world_from_cam, fx.pose(2), atol=1e-6)
    assert frames[0].image.shape == (fx.H, fx.W, 3)
    assert abs(int(frames[3].image[0, 0, 0]) - fx.frame_color(3)[0]) <= 4
    assert cap.summary().frames_read == 6


def test_stride_and_max_frames(tmp_path):
    scene = fx.make_scannet(tmp_path, n=9)
    frames = _frames(CaptureStage(scene, stride=2, max_frames=3))
    assert [f.source_id for f in frames] == [0, 2, 4]
    assert [f.index for f in frames] == [0, 1, 2]


def test_corrupt_frame_is_skipped_and_counted(tmp_path):
    scene = fx.make_scannet(tmp_path, n=5)
    jpg = scene / "color" / "2.jpg"
    jpg.write_bytes(jpg.read_bytes()[:40])  # cut short: undecodable
    cap = CaptureStage(scene)
    frames = _frames(cap)
    assert [f.source_id for f in frames] == [0, 1, 3, 4]
    assert [f.index for f in frames] == [0, 1, 2, 3]
    summary = cap.summary()
    assert summary.frames_read == 4 and summary.frames_skipped == 1
    assert "1 unreadable colour image" in str(summary)


def test_video_file_streams(tmp_path):
    video = fx.make_video(tmp_path / "walk.avi", n=7, fps=10.0)
    cap = CaptureStage(video)
    assert cap.kind == "video" and not cap.has_poses and cap.intrinsics_guessed
    assert cap.frames_listed == 7
    frames = []
    it = iter(cap.messages())
    first = next(it)  # decoded before the rest is read
    frames = [first, *it]
    assert [f.index for f in frames] == list(range(7))
    np.testing.assert_allclose([f.timestamp_s for f in frames], np.arange(7) / 10.0)
    assert frames[0].intrinsics.width == fx.W and frames[0].world_from_cam is None
    given = CaptureStage(video, intrinsics="40,41,31.5,23.5")
    assert not given.intrinsics_guessed and given.intrinsics.fx == 40.0


def test_replay_of_a_recording_is_bit_exact(tmp_path):
    scene = fx.make_scannet(tmp_path, n=5)
    recorder = Recorder.open(tmp_path / "run", rrd=False)
    cap = CaptureStage(scene, recorder=recorder)
    original = Graph([cap], observer=recorder).run().outputs
    recorder.close()
    replay = CaptureStage(tmp_path / "run" / "recording.mcap")
    assert replay.kind == "mcap" and replay.has_poses and replay.up_axis == "+z"
    frames = _frames(replay)
    assert len(frames) == len(original) == 5
    for a, b in zip(original, frames):
        assert np.array_equal(a.image, b.image) and a.image.dtype == b.image.dtype
        assert np.array_equal(a.world_from_cam, b.world_from_cam)
        assert a.intrinsics == b.intrinsics and a.timestamp_s == b.timestamp_s
        assert a.source_id == b.source_id
    assert replay.summary().notes == ()


def test_replay_of_a_cut_recording_stops_at_the_cut(tmp_path):
    scene = fx.make_scannet(tmp_path, n=6)
    recorder = Recorder.open(tmp_path / "run", rrd=False)
    cap = CaptureStage(scene, recorder=recorder)
    frames = iter(cap.messages())
    for _ in range(3):
        recorder.log_message("capture", next(frames))
    recorder.flush()
    cut = tmp_path / "cut.mcap"
    shutil.copy(tmp_path / "run" / "recording.mcap", cut)  # what a kill leaves
    for f in frames:
        recorder.log_message("capture", f)
    recorder.close()
    replay = CaptureStage(cut)
    assert len(_frames(replay)) == 3
    assert "recording cut short" in str(replay.summary())


@pytest.mark.parametrize("make", ["missing", "empty_dir", "empty_video", "not_mcap",
                                  "no_frames_mcap", "unknown_layout"])
def test_bad_input_is_one_line_data_error(tmp_path, make):
    if make == "missing":
        path = tmp_path / "nope"
    elif make == "empty_dir":
        path = tmp_path / "empty"
        path.mkdir()
    elif make == "empty_video":
        path = tmp_path / "empty.avi"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
        w.release()
    elif make == "not_mcap":
        path = tmp_path / "x.mcap"
        path.write_bytes(b"not an mcap file at all")
    elif make == "no_frames_mcap":
        path = tmp_path / "r" / "recording.mcap"
        Recorder.open(tmp_path / "r", rrd=False).close()
    else:
        path = tmp_path / "odd"
        path.mkdir()
        (path / "notes.txt").write_text("hello")
    with pytest.raises(DataError) as info:
        CaptureStage(path)
    text = str(info.value)
    assert "\n" not in text and str(path.name) in text


def test_all_frames_unreadable_fails_at_end_of_stream(tmp_path):
    scene = fx.make_scannet(tmp_path, n=3)
    cap = CaptureStage(scene)
    for jpg in (scene / "color").iterdir():  # gone bad after opening
        jpg.write_bytes(b"garbage")
    with pytest.raises(DataError, match="no readable frame"):
        _frames(cap)


def test_intrinsics_for_a_dataset_with_its_own_is_refused(tmp_path):
    scene = fx.make_scannet(tmp_path, n=2)
    with pytest.raises(DataError, match="its own intrinsics"):
        CaptureStage(scene, intrinsics="1,1,1,1")
