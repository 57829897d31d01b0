"""Videos as phones and cameras make them: a rotation flag, a variable frame rate, an audio
track, other codecs and containers, 4K. Each is written with FFmpeg (the binary that
`imageio-ffmpeg` ships, a dev dependency) and read as a run reads it."""

from __future__ import annotations

import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from eprecon.data.readers import open_sequence
from eprecon.geometry.camera import Intrinsics, image_rotation
from pipeline.stages.capture import CaptureStage

FFMPEG = pytest.importorskip("imageio_ffmpeg").get_ffmpeg_exe()
W, H, N = 64, 48, 12
# OpenCV's turn for each clockwise rotation.
TURN = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}


def _ffmpeg(*args: object) -> None:
    subprocess.run([FFMPEG, "-hide_banner", "-loglevel", "error", "-y", *map(str, args)],
                   check=True)


def _frames(n: int = N, w: int = W, h: int = H) -> list[np.ndarray]:
    """Smooth RGB frames, each distinct (codecs keep them close)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return [np.stack([128 + 100 * np.sin(u / 7 + i), 128 + 100 * np.cos(v / 5 - i),
                      128 + 60 * np.sin((u + v) / 9)], -1).astype(np.uint8) for i in range(n)]


def _write(folder: Path, name: str, frames: list[np.ndarray], *args: object) -> Path:
    pngs = folder / f"{name}_png"
    pngs.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(pngs / f"{i:03d}.png"), cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    out = folder / name
    _ffmpeg("-framerate", 30, "-i", pngs / "%03d.png", *args, out)
    return out


@pytest.fixture(scope="module")
def clip(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    folder = tmp_path_factory.mktemp("clip")
    return _write(folder, "clip.mp4", _frames(), "-c:v", "libx264", "-pix_fmt", "yuv420p"), \
        _frames()


def _read(path: Path, **kw) -> tuple[object, list]:
    reader = open_sequence(path, load_depth=False, load_labels=False, **kw)
    return reader, list(reader)


def _log_file(path: Path, poses: np.ndarray) -> Path:
    path.write_text("".join(f"{i} {i} {i + 1}\n" + "\n".join(" ".join(repr(float(v)) for v in row)
                                                             for row in p) + "\n"
                            for i, p in enumerate(poses)))
    return path


@pytest.mark.parametrize("cw_deg", [90, 180, 270])
def test_a_rotation_flag_turns_frames_intrinsics_and_poses_upright(clip, tmp_path, cw_deg):
    path, _ = clip
    plain = [f.image for f in _read(path)[1]]
    turned = tmp_path / "turned.mp4"
    # FFmpeg's display rotation is counter-clockwise; the bitstream is copied as is.
    _ffmpeg("-display_rotation", (360 - cw_deg) % 360, "-i", path, "-c", "copy", turned)
    sensor = Intrinsics(60.0, 58.0, 31.5, 23.5, W, H)
    rng = np.random.default_rng(0)
    poses = np.repeat(np.eye(4)[None], N, 0)
    poses[:, :3, 3] = rng.normal(size=(N, 3))
    reader, frames = _read(turned, intrinsics="60,58,31.5,23.5",
                           poses=_log_file(tmp_path / "poses.log", poses))
    assert reader.rotation_deg == cw_deg
    for f, p in zip(frames, plain):
        assert np.array_equal(f.image, cv2.rotate(p, TURN[cw_deg]))
    notes = " ".join(reader.summary().notes)
    assert f"turned {cw_deg} deg clockwise" in notes
    if cw_deg == 180:
        # A half turn keeps the size: nothing tells the sensor's numbers apart.
        assert reader.intrinsics == Intrinsics(60.0, 58.0, 31.5, 23.5, W, H)
        assert np.allclose(frames[3].world_from_cam, poses[3])
        return
    # Numbers centred on the unturned 64 x 48 image are the sensor's: turned with it,
    # and so are the poses' camera axes.
    assert reader.intrinsics == sensor.rotated(cw_deg)
    assert (reader.intrinsics.width, reader.intrinsics.height) == (H, W)
    r = np.eye(4)
    r[:3, :3] = image_rotation(cw_deg)
    assert np.allclose(frames[3].world_from_cam, poses[3] @ r.T)
    assert "turned with the frames" in notes
    # Numbers made for the upright frames are used as given.
    upright, _ = _read(turned, intrinsics=f"58,60,{(H - 1) / 2},{(W - 1) / 2}")
    assert upright.intrinsics == Intrinsics(58.0, 60.0, (H - 1) / 2, (W - 1) / 2, H, W)


def test_a_variable_frame_rate_keeps_the_container_times(clip, tmp_path):
    # Frames 60 and 20 ms apart in turn, stamped in milliseconds.
    path = tmp_path / "vfr.mp4"
    _ffmpeg("-i", clip[0], "-vf", "settb=1/1000,setpts='(N*0.04+0.02*mod(N,2))/TB'",
            "-enc_time_base", "1/1000", "-fps_mode", "passthrough", "-video_track_timescale",
            1000, "-c:v", "libx264", "-bf", 0, path)
    times = np.arange(N) * 0.04 + 0.02 * (np.arange(N) % 2)
    # A TUM trajectory stamped at the true times, each pose a distinct position: k / fps
    # would miss most stamps by more than the 20 ms tolerance.
    lines = [f"{t:.4f} {i} 0 0 0 0 0 1" for i, t in enumerate(times)]
    traj = tmp_path / "traj.txt"
    traj.write_text("\n".join(lines) + "\n")
    reader, frames = _read(path, poses=traj)
    assert len(frames) == N
    assert np.allclose([f.timestamp_s for f in frames], times, atol=2e-3)
    assert [round(f.world_from_cam[0, 3]) for f in frames] == list(range(N))
    assert any("variable frame rate" in n for n in reader.summary().notes)
    # A constant rate says nothing.
    steady, _ = _read(clip[0])
    assert not any("variable" in n for n in steady.summary().notes)


@pytest.mark.parametrize("name,args", [
    ("audio.mp4", ["-f", "lavfi", "-i", "sine=frequency=440:duration=1", "-c:v", "libx264",
                   "-pix_fmt", "yuv420p", "-c:a", "aac", "-shortest"]),
    ("hevc.mkv", ["-c:v", "libx265", "-pix_fmt", "yuv420p", "-x265-params", "log-level=none"]),
    ("mjpeg.avi", ["-c:v", "mjpeg", "-q:v", "3"]),
    ("mpeg4.mov", ["-c:v", "mpeg4", "-q:v", "2"]),
    ("vp9.webm", ["-c:v", "libvpx-vp9", "-b:v", "0", "-crf", "20", "-deadline", "realtime"]),
])
def test_other_codecs_containers_and_an_audio_track_read_every_frame(tmp_path, name, args):
    if name == "vp9.webm" and b"libvpx-vp9" not in subprocess.run(
            [FFMPEG, "-hide_banner", "-encoders"], capture_output=True).stdout:
        pytest.skip("this FFmpeg has no VP9 encoder")
    want = _frames()
    path = _write(tmp_path, name, want, *args)
    reader, frames = _read(path)
    assert len(frames) == N == reader.frame_count, name
    for f, w in zip(frames, want):
        assert f.image.shape == (H, W, 3)
        assert np.abs(f.image.astype(int) - w).mean() < 12, name


def test_a_4k_video_is_resized_as_read_and_says_so(tmp_path):
    big = _write(tmp_path, "uhd.mp4", _frames(3, 3840, 2160), "-c:v", "libx264",
                 "-preset", "ultrafast", "-pix_fmt", "yuv420p")
    stage = CaptureStage(big, intrinsics="3000,3000,1919.5,1079.5")
    msgs = list(stage.messages())
    assert len(msgs) == 3
    assert msgs[0].image.shape == (720, 1280, 3)
    k = msgs[0].intrinsics
    assert (k.width, k.height) == (1280, 720)
    assert k.fx == pytest.approx(1000.0) and k.cx == pytest.approx(639.5)
    assert "frames of 3840x2160 resized to 1280x720" in " ".join(stage.summary().notes)
    whole = CaptureStage(big, intrinsics="3000,3000,1919.5,1079.5", max_image_side_px=None)
    assert next(iter(whole.messages())).image.shape == (2160, 3840, 3)
    assert not any("resized" in n for n in whole.summary().notes)


def test_intrinsics_of_the_unturned_size_are_turned(tmp_path):
    import json

    from eprecon.data.readers.common import intrinsics_for_turned_images

    sensor = Intrinsics(500.0, 490.0, 330.0, 235.0, 640, 480)
    camera = tmp_path / "camera.json"
    # Open3D's column-major matrix.
    camera.write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": [
        500.0, 0, 0, 0, 490.0, 0, 330.0, 235.0, 1]}))
    for spec in (camera, sensor):
        assert intrinsics_for_turned_images(spec, 480, 640, 90) == (sensor.rotated(90), True)
        assert intrinsics_for_turned_images(spec, 640, 480, 0) == (sensor, False)
    upright = Intrinsics(490.0, 500.0, 245.0, 330.0, 480, 640)
    assert intrinsics_for_turned_images(upright, 480, 640, 270) == (upright, False)
