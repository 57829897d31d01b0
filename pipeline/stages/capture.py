"""Capture: the source stage. Frames from a dataset folder, a video, a recording or a camera.

    CaptureStage(source, stride=1, max_frames=None, intrinsics=None, recorder=None)

`source` is told apart by what it is:
- an `int` (or a string of digits that is not a path): a live camera,
  `cv2.VideoCapture(index)`, read until Ctrl-C or until it stops delivering frames;
- a `.mcap` file: a recording of ours, replayed from the capture stage's exact-tensor
  topic (bit-exact frames, poses when the recording's source had them; a recording cut
  short by a kill replays up to its last complete chunk);
- anything else: `eprecon.data.readers.open_sequence` (a video file, decoded as it is
  read, or a dataset folder of any supported layout, auto-detected).

Frames that cannot be decoded are skipped and counted (`summary()`); a source that is
missing, empty or yields no readable frame raises `DataError` (one line naming it):
missing and empty at construction, "no readable frame" at the end of the stream.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from eprecon.data.frames import DataError
from eprecon.data.readers import detect_format, open_sequence, parse_intrinsics, z_up_from_axis
from eprecon.data.readers.common import SequenceReader, default_intrinsics
from eprecon.geometry.camera import Intrinsics
from pipeline.graph import Source
from pipeline.messages import FrameMsg
from pipeline.record import paths
from pipeline.record.mcap_read import iter_tensors, read_metadata, recording_is_complete
from pipeline.record.mcap_sink import RECORDING_FORMAT, recording_format, recording_level
from pipeline.record.tee import Recorder

log = logging.getLogger(__name__)

# Metadata record in which a recording describes its capture source (see `describe`).
_CAPTURE_METADATA = "capture"


@dataclass(frozen=True)
class CaptureSummary:
    """What the capture stage read.

    Attributes:
        kind: "camera", "mcap", or the reader format ("video", "scannet", ...).
        source: the path or camera index.
        frames_read: frames emitted.
        skipped: reason -> frames dropped for it.
        notes: facts worth knowing (intrinsics guessed, recording cut short, ...).
    """

    kind: str
    source: str
    frames_read: int
    skipped: dict[str, int]
    notes: tuple[str, ...] = ()

    @property
    def frames_skipped(self) -> int:
        return sum(self.skipped.values())

    def __str__(self) -> str:
        why = ", ".join(f"{n} {reason}" for reason, n in sorted(self.skipped.items()))
        text = (f"{self.kind} {self.source}: {self.frames_read} frames read, "
                f"{self.frames_skipped} skipped" + (f" ({why})" if why else ""))
        return text + "".join(f"; {n}" for n in self.notes)


def _is_camera_index(source: object) -> bool:
    if isinstance(source, bool):
        return False
    if isinstance(source, int):
        return True
    return isinstance(source, str) and source.strip().isdigit() and not Path(source).exists()


class CaptureStage(Source):
    """The source stage (see the module docstring).

    Args:
        source: a camera index, a `.mcap` recording, a video file or a dataset folder.
        stride: keep every n-th frame.
        max_frames: stop after this many frames (None: all).
        intrinsics: the camera, for sources without their own (video, camera, TUM, ...):
            anything `parse_intrinsics` takes; default a 60 deg horizontal FOV guess.
        format: skip auto-detection of a path (one of `eprecon.data.readers.FORMATS`).
        reader_options: further keyword arguments for the dataset reader.
        recorder: the run's recorder; the source description and the final summary are
            written to it as summaries "capture" and "capture_end".
        camera_max_failures: a camera that fails this many reads in a row has stopped.
        max_image_side_px: frames whose longer side is above this many pixels (a 4K
            video) are resized to it as they are read (area filter, intrinsics with
            them; the summary says so): the shipped network takes 320 x 240 and the
            plane sweep 120 x 90, so larger frames only cost decoding, queue memory and
            recording size. None: frames as read. Recorded frames replay as recorded.
        load_depth: RGB-D runs: read a dataset's depth images too and pass them on
            (`FrameMsg.depth_m`); a camera, a video or a dataset without depth images is
            then a DataError. A recording passes on whatever depth it holds either way.

    Public attributes (known at construction):
        kind, intrinsics (None for a camera until its first frame), intrinsics_guessed,
        has_poses, metric_scale, up_axis, z_up_from_world (4, 4), fps,
        frames_listed (frames the source lists before stride and skips; None for a
        camera or a recording).
    """

    name = "capture"

    def __init__(self, source: str | Path | int, *, stride: int = 1,
                 max_frames: int | None = None, intrinsics: object = None,
                 format: str | None = None, reader_options: dict | None = None,
                 recorder: Recorder | None = None, camera_max_failures: int = 30,
                 load_depth: bool = False, max_image_side_px: int | None = 1280) -> None:
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 0):
            raise ValueError(f"max_frames must be None or an integer >= 0, got {max_frames!r}")
        if max_image_side_px is not None and int(max_image_side_px) < 16:
            raise ValueError(f"max_image_side_px must be None or >= 16, got {max_image_side_px}")
        self.stride = stride
        self.max_frames = max_frames
        self.max_image_side_px = None if max_image_side_px is None else int(max_image_side_px)
        self.load_depth = bool(load_depth)
        self.recorder = recorder
        self.reader: SequenceReader | None = None
        self.intrinsics: Intrinsics | None = None
        self.intrinsics_guessed = False
        self.has_poses = False
        self.metric_scale = True
        self.up_axis = "unknown"
        self.fps = 30.0
        self.frames_listed: int | None = None
        self._intrinsics_spec = intrinsics
        # fx and fy of every frame a reader yields are multiplied by this (a focal length
        # checked against the video, `pipeline.calibrate`); recorded frames keep theirs.
        self.focal_scale = 1.0
        self._skips: Counter = Counter()
        self._notes: list[str] = []
        self._resize_notes: list[str] = []
        self._frames_read = 0
        self._camera: cv2.VideoCapture | None = None
        self._camera_max_failures = int(camera_max_failures)

        if self.load_depth and _is_camera_index(source):
            raise DataError(f"camera {source}", "a camera gives no depth images to use as "
                                                "sensor depth; drop --sensor-depth")
        if _is_camera_index(source):
            self.kind = "camera"
            self.source = f"camera {int(source)}"
            self._open_camera(int(source))
        else:
            path = Path(source)
            self.source = str(path)
            if path.suffix.lower() == ".mcap":
                self.kind = "mcap"
                self._open_recording(path)
            else:
                self._open_reader(path, format, intrinsics, dict(reader_options or {}))

    # -- opening

    def _open_reader(self, path: Path, format: str | None, intrinsics: object,
                     options: dict) -> None:
        fmt = format or detect_format(path)
        if intrinsics is not None:
            options["intrinsics"] = intrinsics
        try:
            reader = open_sequence(path, format=fmt, stride=self.stride,
                                   max_frames=self.max_frames, load_depth=self.load_depth,
                                   load_labels=False, **options)
        except TypeError as err:
            if intrinsics is not None and "intrinsics" in str(err):
                raise DataError(path, f"{fmt} data has its own intrinsics; do not pass "
                                      f"intrinsics") from None
            raise
        if len(reader) == 0:
            raise DataError(path, f"no frames to read ({reader.summary()})")
        if self.load_depth and getattr(reader, "depth_intrinsics", None) is None:
            raise DataError(path, f"this {fmt} input has no depth images to use as sensor "
                                  f"depth; drop --sensor-depth")
        self.kind = fmt
        self.reader = reader
        self.intrinsics = reader.intrinsics
        self.intrinsics_guessed = fmt == "video" and intrinsics is None
        self.has_poses = reader.has_poses
        self.metric_scale = reader.metric_scale
        self.up_axis = reader.up_axis
        self.fps = float(reader.fps)
        self.frames_listed = int(getattr(reader, "frame_count", reader.summary().frames_listed))

    def _open_recording(self, path: Path) -> None:
        if not path.is_file():
            raise DataError(path, "recording is missing")
        metadata = read_metadata(path)
        try:
            fmt = recording_format(metadata)
        except ValueError as err:
            raise DataError(path, str(err)) from None
        if fmt > RECORDING_FORMAT:
            raise DataError(path, f"recording format {fmt} is newer than this eprecon reads "
                                  f"(up to {RECORDING_FORMAT}): use the eprecon version that "
                                  f"made it")
        if recording_level(metadata) == "review":
            raise DataError(path, "a review recording (--record review) holds no exact "
                                  "frames: run from one made with --record full, or from "
                                  "the input it was made from")
        self._topic = paths.tensor_topic(self.name)
        first = next((r for r in iter_tensors(path, self._topic) if r.kind == "frame"), None)
        if first is None:
            raise DataError(path, f"no frames recorded on {self._topic} (not an eprecon "
                                  f"recording, or one made without MCAP tensors)")
        self._path = path
        meta = metadata.get(_CAPTURE_METADATA, {})
        self.up_axis = meta.get("up_axis", "unknown")
        self.metric_scale = meta.get("metric_scale", "True") == "True"
        self.intrinsics_guessed = meta.get("intrinsics_guessed", "False") == "True"
        self.fps = float(meta.get("fps", 30.0))
        frame = FrameMsg.from_tensors(first.index, first.timestamp_s, first.tensors)
        self.intrinsics = frame.intrinsics
        self.has_poses = frame.world_from_cam is not None

    def _open_camera(self, index: int) -> None:
        cap = cv2.VideoCapture(index)
        if not cap.isOpened():
            cap.release()
            raise DataError(f"camera {index}", "OpenCV cannot open this camera")
        self._camera = cap
        self.intrinsics_guessed = self._intrinsics_spec is None

    # -- what the stage knows

    @property
    def z_up_from_world(self) -> np.ndarray:
        """(4, 4) float64 rotation making the source's up axis +z (identity if unknown)."""
        return z_up_from_axis(self.up_axis)

    def describe(self) -> dict[str, str]:
        """The source's facts, as written to the recording."""
        return {"kind": self.kind, "source": self.source, "up_axis": self.up_axis,
                "metric_scale": str(self.metric_scale), "has_poses": str(self.has_poses),
                "intrinsics_guessed": str(self.intrinsics_guessed), "fps": f"{self.fps:g}"}

    def summary(self) -> CaptureSummary:
        if self.reader is not None:
            s = self.reader.summary()
            return CaptureSummary(self.kind, self.source, s.frames_read, dict(s.skipped),
                                  tuple(s.notes) + tuple(self._resize_notes))
        return CaptureSummary(self.kind, self.source, self._frames_read, dict(self._skips),
                              tuple(self._notes) + tuple(self._resize_notes))

    # -- the stream

    def messages(self) -> Iterator[FrameMsg]:
        if self.recorder is not None:
            self.recorder.log_summary(_CAPTURE_METADATA, self.describe())
        if self.kind == "camera":
            frames = self._camera_frames()
        elif self.kind == "mcap":
            frames = self._recorded_frames()
        else:
            frames = self._reader_frames()
        completed = False
        try:
            for frame in frames:
                self._frames_read += 1
                yield frame
            completed = True
        finally:
            # Also when the graph stops early (drain, failure): the recording says how
            # far capture got.
            summary = self.summary()
            if self.recorder is not None:
                self.recorder.log_summary("capture_end", {"summary": str(summary)})
        if completed and summary.frames_read == 0:
            raise DataError(self.source, f"no readable frame ({summary})")

    def _fitted(self, image: np.ndarray, k: Intrinsics) -> tuple[np.ndarray, Intrinsics]:
        """The frame and its intrinsics within `max_image_side_px` (noted once)."""
        h, w = image.shape[:2]
        limit = self.max_image_side_px
        if limit is None or max(w, h) <= limit:
            return image, k
        s = limit / max(w, h)
        size = (max(1, round(w * s)), max(1, round(h * s)))
        note = (f"frames of {w}x{h} resized to {size[0]}x{size[1]} as read (longer side at "
                f"most {limit} px)")
        if note not in self._resize_notes:
            self._resize_notes.append(note)
            log.info("%s: %s", self.source, note)
        return cv2.resize(image, size, interpolation=cv2.INTER_AREA), k.resized(*size)

    def _reader_frames(self) -> Iterator[FrameMsg]:
        assert self.reader is not None
        for f in self.reader:
            k = f.intrinsics
            if self.focal_scale != 1.0:
                k = dataclasses.replace(k, fx=k.fx * self.focal_scale,
                                        fy=k.fy * self.focal_scale)
            image, k = self._fitted(f.image, k)
            yield FrameMsg(index=f.index, timestamp_s=f.timestamp_s, image=image,
                           intrinsics=k, world_from_cam=f.world_from_cam,
                           source=f.source, source_id=int(f.extras.get("frame_id", f.index)),
                           depth_m=f.depth_m if self.load_depth else None,
                           depth_intrinsics=f.depth_intrinsics if self.load_depth else None)

    def _recorded_frames(self) -> Iterator[FrameMsg]:
        n = 0
        seen = 0
        last = -1
        for rec in iter_tensors(self._path, self._topic):
            if rec.kind != "frame":
                continue
            last = rec.index
            seen += 1
            if (seen - 1) % self.stride:
                continue
            if self.max_frames is not None and n >= self.max_frames:
                return
            frame = FrameMsg.from_tensors(n, rec.timestamp_s, rec.tensors,
                                          source=f"{self._path} frame {rec.index}")
            n += 1
            yield frame
        if not recording_is_complete(self._path):
            self._notes.append(f"recording cut short: replayed up to recorded frame {last}")

    def _camera_frames(self) -> Iterator[FrameMsg]:
        cap = self._camera
        assert cap is not None
        t0 = time.monotonic()
        n = 0
        kept = 0
        failures = 0
        try:
            while self.max_frames is None or kept < self.max_frames:
                ok, bgr = cap.read()
                if not ok or bgr is None or bgr.ndim != 3:
                    self._skips["unreadable camera frame"] += 1
                    failures += 1
                    if failures >= self._camera_max_failures:
                        self._notes.append(f"camera stopped after {failures} failed reads")
                        return
                    continue
                failures = 0
                n += 1
                if (n - 1) % self.stride:
                    continue
                h, w = bgr.shape[:2]
                if self.intrinsics is None or (self.intrinsics.width,
                                               self.intrinsics.height) != (w, h):
                    self.intrinsics = (default_intrinsics(w, h) if self._intrinsics_spec is None
                                       else parse_intrinsics(self._intrinsics_spec, w, h))
                image, k = self._fitted(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.intrinsics)
                yield FrameMsg(index=kept, timestamp_s=time.monotonic() - t0, image=image,
                               intrinsics=k, source=f"{self.source} frame {n - 1}",
                               source_id=n - 1)
                kept += 1
        finally:
            cap.release()

    def close(self) -> None:
        if self._camera is not None:
            self._camera.release()
