"""Video files (anything OpenCV decodes), optionally with poses.

Frames are decoded as they are read (streaming); each has the time the container gives
it (so a variable frame rate keeps its true times, and the run says the video has one),
else k / fps (30 fps when the container reports none). A rotation flag (phone videos) is
applied by OpenCV: frames come upright, the size is the upright one, and the run says so.
Frames OpenCV fails to decode are skipped and counted. Caveat: some OpenCV backends
(FFmpeg) drop a corrupt packet silently and hand out the next frame instead, which no
reader can notice; the frame count from the container's metadata is used for pose
matching.

Poses (`poses=`), camera-to-world, OpenCV axes:
- a folder of ScanNet-style 4x4 pose txts (`{i}.txt` or `frame-{i}.pose.txt`): the i-th in
  numeric order belongs to frame i; -inf/nan poses skip their frame;
- a Redwood `.log`: block i belongs to frame i;
- any other file is read as a TUM trajectory (`timestamp tx ty tz qx qy qz qw`): frame k
  takes the pose interpolated at k / fps + `time_offset_s`; frames with no trajectory
  stamp within `tolerance_s` are skipped and counted.
For the first two the pose count must equal the video's frame count.

Intrinsics (`intrinsics=`): anything `parse_intrinsics` takes (a 3x3/4x4 txt, "fx,fy,cx,cy",
an Open3D json), else a guess with a warning: square pixels, centred principal point and
a `hfov_deg` (60 deg) horizontal field of view. In a video turned by its rotation flag,
intrinsics made for the unturned (sensor) image (an Open3D json of that size, or numbers
whose principal point is nearer that image's centre) are turned with the frames, and so
are the given poses' camera axes (`eprecon.geometry.camera.image_rotation`), with a note.

Gravity: unknown unless `up_axis=` says so (the poses' world is whatever made them).
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from eprecon.data.frames import DataError, Frame
from eprecon.data.readers.common import (
    FrameRecord,
    SequenceReader,
    default_intrinsics,
    intrinsics_for_turned_images,
    numbered_files,
)
from eprecon.data.readers.redwood import parse_log
from eprecon.data.readers.scannet import read_scannet_pose
from eprecon.data.readers.tum import interpolate_poses, parse_tum_trajectory
from eprecon.geometry.camera import image_rotation

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv",
                  ".flv", ".3gp", ".ts", ".mts", ".mjpeg", ".h264", ".hevc")
_POSE_FILE = re.compile(r"^(?:frame-)?(?P<n>\d+)(?:\.pose)?\.txt$")


def _clean_times(times: list[float], fps: float) -> np.ndarray:
    """The container's frame times, seconds, where they are finite and increasing; k / fps
    elsewhere (streams without timestamps)."""
    t = np.asarray(times, np.float64)
    fallback = np.arange(len(t), dtype=np.float64) / fps
    if len(t) == 0 or not np.isfinite(t).all() or (len(t) > 1 and (np.diff(t) <= 0).any()):
        return fallback
    return t


def _matched_by_time(poses: Path) -> bool:
    """Whether a pose source is a TUM trajectory, matched to frames by time (a pose
    folder or a `.log` is matched by frame number)."""
    return not (poses.is_dir() or poses.suffix.lower() == ".log")


def looks_like_video(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES


def video_poses(poses: Path, frame_count: int, fps: float, time_offset_s: float = 0.0,
                tolerance_s: float = 0.02, frame_times_s: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray, str]:
    """Per-frame poses of a video from a pose folder, `.log` or TUM trajectory (matched
    at `frame_times_s`, (frame_count,) seconds, default k / fps).

    Returns:
        world_from_cam: (frame_count, 4, 4) float64 (identity where not ok).
        ok: (frame_count,) bool, whether the frame has a pose.
        reason: why frames without a pose have none (for the skip count).
    Raises:
        DataError: missing files, bad poses (naming the line), or a pose count that is
            not the frame count.
    """
    poses = Path(poses)
    if not poses.exists():
        raise DataError(poses, "pose file/folder is missing")
    out = np.tile(np.eye(4), (frame_count, 1, 1))
    if not _matched_by_time(poses):
        if poses.is_dir():
            files = numbered_files(poses, _POSE_FILE)
            if not files:
                raise DataError(poses, "no pose files ({i}.txt or frame-{i}.pose.txt)")
            listed = [read_scannet_pose(p) for p in files.values()]
            reason = "pose is -inf/nan"
        else:
            _, matrices = parse_log(poses)
            listed = list(matrices)
            reason = ""
        if len(listed) != frame_count:
            raise DataError(poses, f"{len(listed)} poses but the video has {frame_count} "
                                   f"frames")
        ok = np.array([m is not None for m in listed], dtype=bool)
        for i, m in enumerate(listed):
            if m is not None:
                out[i] = m
        return out, ok, reason
    stamps, positions, quats = parse_tum_trajectory(poses)
    if frame_times_s is None:
        frame_times_s = np.arange(frame_count, dtype=np.float64) / fps
    times = np.asarray(frame_times_s, np.float64) + time_offset_s
    out, ok = interpolate_poses(stamps, positions, quats, times, tolerance_s)
    if frame_count and not ok.any():
        span = f"{stamps[0]:.3f}..{stamps[-1]:.3f} s" if len(stamps) else "empty"
        raise DataError(poses, f"no trajectory stamp within {tolerance_s} s of any frame time "
                               f"({times[0]:.3f}..{times[-1]:.3f} s; trajectory {span}); "
                               f"pass time_offset_s=")
    return out, ok, f"no trajectory pose within {tolerance_s * 1000:g} ms"


class VideoReader(SequenceReader):
    """A video file (see the module docstring).

    Args:
        path: the video.
        poses: optional pose folder, `.log` or TUM trajectory.
        intrinsics: the camera (default: a `hfov_deg` guess, with a warning).
        time_offset_s: added to frame times before matching a TUM trajectory.
        tolerance_s: how far a trajectory stamp may be from a frame time.
        load_depth / load_labels: accepted for a uniform interface; videos have neither.
    """

    format_name = "video"

    def __init__(self, path: str | Path, *, poses: str | Path | None = None,
                 intrinsics: object = None, hfov_deg: float = 60.0,
                 time_offset_s: float = 0.0, tolerance_s: float = 0.02, stride: int = 1,
                 max_frames: int | None = None, load_depth: bool = True,
                 load_labels: bool = True, up_axis: str | None = None) -> None:
        super().__init__(path, stride=stride, max_frames=max_frames, load_depth=load_depth,
                         load_labels=load_labels, up_axis=up_axis)
        if not self.path.is_file():
            raise DataError(self.path, "a video must be a file")
        self._set_up_axis("unknown")
        cap = self._open_capture()
        try:
            if not cap.isOpened():
                raise DataError(self.path, "OpenCV cannot open this video")
            width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            fps = float(cap.get(cv2.CAP_PROP_FPS))
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            # The rotation flag, degrees clockwise, which OpenCV applies as it decodes
            # (CAP_PROP_ORIENTATION_AUTO): the size above is already the upright one.
            turn = round(cap.get(cv2.CAP_PROP_ORIENTATION_META) or 0.0) % 360
            self.rotation_deg = turn if turn in (90, 180, 270) and \
                cap.get(cv2.CAP_PROP_ORIENTATION_AUTO) else 0
            # A trajectory is matched by time: the frames' own times, one pass through
            # the stream (a variable frame rate strays from k / fps).
            timed = poses is not None and Path(poses).is_file() and _matched_by_time(Path(poses))
            times: list[float] | None = None
            if count <= 0 or timed:
                # Streams without an index: count by skipping through once.
                count, times = 0, []
                while cap.grab():
                    count += 1
                    times.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
        finally:
            cap.release()
        if width <= 0 or height <= 0:
            raise DataError(self.path, "OpenCV reports no frame size for this video")
        if not math.isfinite(fps) or fps <= 0:
            log.warning("%s reports no frame rate; assuming 30 fps", self.path)
            self._notes.append("frame rate unknown: 30 fps assumed")
            fps = 30.0
        self.fps = fps
        self.frame_count = count

        if self.rotation_deg:
            self._notes.append(f"video turned {self.rotation_deg} deg clockwise by its rotation "
                               f"flag: {width}x{height} frames, upright")
        turned = False
        if intrinsics is not None:
            self.intrinsics, turned = intrinsics_for_turned_images(
                intrinsics, width, height, self.rotation_deg)
            if turned:
                # Only quarter turns are recognised, so the unturned image is height x width.
                log.warning("%s: the intrinsics are for the unturned %dx%d image; turning "
                            "them, and the poses' camera axes, with the frames", self.path,
                            height, width)
                self._notes.append("intrinsics and poses given for the unturned image: "
                                   "turned with the frames")
        else:
            self.intrinsics = default_intrinsics(width, height, hfov_deg)
            log.warning("%s: no intrinsics given; guessing a %g deg horizontal field of view "
                        "(fx = %.1f px)", self.path, hfov_deg, self.intrinsics.fx)
            self._notes.append(f"intrinsics guessed ({hfov_deg:g} deg horizontal FOV)")

        frame_times = _clean_times(times, fps) if times is not None else None
        if poses is not None:
            matrices, ok, reason = video_poses(Path(poses), count, fps, time_offset_s,
                                               tolerance_s, frame_times)
            if turned:
                r = np.eye(4)
                r[:3, :3] = image_rotation(self.rotation_deg)
                matrices = matrices @ r.T
        else:
            self.has_poses = False
            matrices, ok, reason = None, np.ones(count, dtype=bool), ""
        records = []
        for k in self._select(range(count)):
            if not ok[k]:
                self._open_skips.add(reason, f"{self.path} frame {k}")
                continue
            records.append(FrameRecord(
                frame_id=k, timestamp_s=k / fps if frame_times is None else frame_times[k],
                color=self.path,
                world_from_cam=None if matrices is None else matrices[k],
            ))
        self._set_records(records)

    def _note_frame_rate(self, intervals: list[float]) -> None:
        """Say when the frames' times are not evenly spaced (a variable frame rate)."""
        gaps = np.asarray(intervals)
        gaps = gaps[gaps > 0]
        if len(gaps) < 2:
            return
        lo, hi, mid = np.percentile(gaps, 5), np.percentile(gaps, 95), np.median(gaps)
        note = (f"variable frame rate: frame intervals {1000 * lo:.0f}-{1000 * hi:.0f} ms "
                f"(median {1000 * mid:.0f}); frame times from the container")
        if hi - lo > 0.25 * mid and note not in self._notes:
            self._notes.append(note)

    def _open_capture(self) -> cv2.VideoCapture:
        return cv2.VideoCapture(str(self.path))

    def __iter__(self) -> Iterator[Frame]:
        self._reset_iteration()
        if not self._records:
            return
        wanted = {r.frame_id: r for r in self._records}
        last = self._records[-1].frame_id
        k = 0
        k_dims = (self.intrinsics.width, self.intrinsics.height)
        last_stamp, intervals = -1.0, []
        cap = self._open_capture()
        try:
            while k <= last:
                if self.max_frames is not None and self._frames_read >= self.max_frames:
                    return
                if not cap.grab():
                    break
                stamp = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                record = wanted.get(k)
                k += 1
                if math.isfinite(stamp) and stamp >= last_stamp:
                    if last_stamp >= 0:
                        intervals.append(stamp - last_stamp)
                    last_stamp = stamp
                else:
                    stamp = (k - 1) / self.fps
                if record is None:
                    continue
                ok, bgr = cap.retrieve()
                where = f"{self.path} frame {record.frame_id}"
                if not ok or bgr is None or bgr.ndim != 3:
                    self._iter_skips.add("unreadable video frame", where)
                    continue
                if (bgr.shape[1], bgr.shape[0]) != k_dims:
                    self._iter_skips.add("video frame size differs from the video's", where)
                    continue
                frame = Frame(
                    index=self._frames_read, timestamp_s=stamp,
                    image=cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), intrinsics=self.intrinsics,
                    world_from_cam=None if record.world_from_cam is None
                    else record.world_from_cam.copy(),
                    source=where, extras={"frame_id": record.frame_id},
                )
                self._frames_read += 1
                yield frame
        finally:
            cap.release()
            self._note_frame_rate(intervals)
        left = sum(1 for r in self._records if r.frame_id >= k)
        if left:
            self._iter_skips.add("video ended before its reported frame count",
                                 f"{self.path} after frame {k - 1}", n=left)
