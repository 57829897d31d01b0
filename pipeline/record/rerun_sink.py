"""Rerun recording of a run: one recording per run, saved to an `.rrd` file, or to parts.

The stream is never Rerun's global one: a sink owns (or is handed) its stream, so several
runs (tests, a server) can record side by side. A sink with a file of its own writes it
from a child process (`pipeline.record.rerun_writer.WriterProcess`): Rerun's encoding
and the memory it keeps per chunk written stay out of the run's process. Every row carries
the timelines it is logged on (`frame` and/or `fragment`, as sequences).

What is logged (entity paths in `pipeline.record.paths`):
- static: world axes (+z up) and an AnnotationContext of the ScanNet-20 classes keyed
  by NYU40 id (so `class_ids` colour voxels, boxes and points).
- the default blueprint (`rerun_writer.default_blueprint`), sent to the sink's own
  stream: it opens on the labelled mesh (back faces culled) and the camera path, with
  the voxels, FBV and instance boxes hidden.
- per frame: the camera (Pinhole; Transform3D once the pose is known) and its image;
  per posed frame the camera path (`CameraPath`: the camera centres so far as one line
  strip, re-logged whole, so the latest row is the path up to the time cursor).
- per fragment: the FBV, named voxel sets, the scene mesh, instance boxes.
- timings: Scalars under `perf/<stage>/...` on the stage's own timeline.

A long run's recording is written in parts (`RerunSink.next_part`, `paths.part_path`),
each a file of its own with the run's application and recording ids, so the viewer
given all of them (`rerun recording.rrd recording.part1.rrd ...`) shows one recording;
each part also opens alone, with the static entities and the blueprint. Each part has a
writer of its own, whose memory goes with it.

The wall-clock `log_time` timeline is turned off, so two runs on the same input give the
same recording apart from `perf/` (what `rerun rrd compare` checks).
"""

from __future__ import annotations

import threading
import uuid
from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from eprecon.data.labels import class_colors, nyu40_name
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.volume import VoxelGrid
from pipeline.messages import FrameMsg
from pipeline.record import paths
from pipeline.record.rerun_writer import StreamWriter, WriterError, WriterProcess

# Every posed frame re-logs the whole strip, so a recording stores about N^2 / 2 points
# for a path of N: past this many the path is thinned (`CameraPath`).
CAMERA_PATH_MAX_POINTS = 1024


def label_colors(labels: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 class colours of (N,) NYU40 ids (grey for ids without a colour)."""
    lut = np.full((65536, 3), 128, dtype=np.uint8)
    for i, c in class_colors().items():
        lut[i] = c
    return lut[np.asarray(labels, dtype=np.int64).clip(0, 65535)]


def instance_colors(ids: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 colours of (N,) instance ids: each id its own, the same in every
    fragment (hues spaced by the golden ratio, so that consecutive ids differ)."""
    i = np.asarray(ids, dtype=np.int64).reshape(-1)
    if i.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    hue = (i * 0.618033988749895) % 1.0
    hsv = np.stack([hue * 180.0, np.full_like(hue, 200.0), np.full_like(hue, 230.0)], 1)
    rgb = cv2.cvtColor(hsv.astype(np.uint8).reshape(-1, 1, 3), cv2.COLOR_HSV2RGB)
    return rgb.reshape(-1, 3)


def value_colors(values: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 viridis colours of (N,) values scaled to their own min..max."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    lo, hi = float(np.nanmin(v)), float(np.nanmax(v))
    scaled = np.zeros_like(v) if hi <= lo else (v - lo) / (hi - lo)
    u8 = np.nan_to_num(scaled * 255.0).clip(0, 255).astype(np.uint8).reshape(-1, 1)
    bgr = cv2.applyColorMap(u8, cv2.COLORMAP_VIRIDIS).reshape(-1, 3)
    return bgr[:, ::-1].copy()


class CameraPath:
    """The camera centres of the posed frames so far, at most `max_points` of them.

    It keeps the centre of every `stride`-th posed frame (the 0th, the stride-th, ...);
    when a new one would exceed `max_points`, every other kept centre is dropped and the
    stride doubles, so the kept centres stay evenly spaced in frames and the strip's
    re-logging costs at most `max_points` points a posed frame.
    """

    def __init__(self, max_points: int = CAMERA_PATH_MAX_POINTS) -> None:
        if max_points < 2:
            raise ValueError(f"a camera path needs at least 2 points, got {max_points}")
        self.max_points = int(max_points)
        self.stride = 1
        self._posed = 0
        self._count = 0
        self._centers_m = np.zeros((self.max_points + 1, 3), dtype=np.float32)

    def add(self, center_m: np.ndarray) -> bool:
        """Count one posed frame with camera centre (3,) metres; True when it was kept
        (the strip changed)."""
        keep = self._posed % self.stride == 0
        self._posed += 1
        if not keep:
            return False
        self._centers_m[self._count] = np.asarray(center_m, dtype=np.float32).reshape(3)
        self._count += 1
        if self._count > self.max_points:
            kept = self._centers_m[:self._count:2].copy()
            self._count = len(kept)
            self._centers_m[:self._count] = kept
            self.stride *= 2
        return True

    def points_m(self) -> np.ndarray:
        """(N, 3) float32 kept camera centres, world metres, oldest first (a copy)."""
        return self._centers_m[:self._count].copy()


class RerunSink:
    """Writes a run to an `.rrd` file (thread-safe).

    Args:
        path: the `.rrd` file (created / overwritten); None records into `stream`'s
            own sinks only (e.g. a viewer the caller connected).
        recording_id: this run's id (default: a fresh UUID); every run needs its own.
        stream: a RecordingStream to log on, in this process, instead of a writer of the
            sink's own.
        image_jpeg_quality: camera images are stored JPEG-compressed at this quality;
            None stores raw RGB (exact, ~30x larger).
        camera_path_max_points: the most camera centres the camera path keeps
            (`CameraPath`).
        max_bytes: the most the file may take (within what the writer has buffered since
            the last `flush`, a fragment's worth); None: no limit. From `THIN_AT` of it
            on, the camera images and voxel sets are no longer logged and the mesh only
            every `THIN_MESH_EVERY`-th time (cameras, camera path, boxes, id changes and
            timings still are; `thinned_at_frame` says from when); at `max_bytes`
            nothing more is logged (`stopped`, `stopped_at_frame`). The file stays
            readable either way. The limit is on all parts together.
        in_process: write the file from this process (`StreamWriter`) rather than from
            a child (`WriterProcess`, the default).

    Raises:
        OSError: the file cannot be created.

    `parts` lists the files written so far (`next_part` adds one). A writer that fails
    (its disk, its process) stops the recording where it was (`stopped`); one that fails
    as its part ends is in `part_errors`, and the next part goes on.
    """

    # The share of `max_bytes` from which only the light entities are logged.
    THIN_AT = 0.8
    THIN_MESH_EVERY = 10

    def __init__(self, path: str | Path | None, *, recording_id: str | None = None,
                 app_id: str = paths.APP_ID, stream: rr.RecordingStream | None = None,
                 image_jpeg_quality: int | None = 85,
                 camera_path_max_points: int = CAMERA_PATH_MAX_POINTS,
                 max_bytes: int | None = None, in_process: bool = False) -> None:
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        if max_bytes is not None and path is None:
            raise ValueError("max_bytes needs a path: the limit is the .rrd file's size")
        if path is None and stream is None:
            raise ValueError("a Rerun sink needs a path or a stream")
        self.max_bytes = max_bytes
        self.thinned_at_frame: int | None = None
        self.stopped: str | None = None
        self.stopped_at_frame: int | None = None
        # Why a finished part may lack its last rows (its writer failed as it closed).
        self.part_errors: list[str] = []
        # The largest peak memory of the writer processes so far, MiB (None: none ended
        # yet, or the writer runs in this process).
        self.writer_peak_rss_mb: float | None = None
        self._meshes_thinned = 0
        self._last_frame: int | None = None
        self.app_id = app_id
        self._recording_id = (str(stream.get_recording_id()) if stream is not None
                              else recording_id or str(uuid.uuid4()))
        self._in_process = in_process or stream is not None
        self.path = Path(path) if path is not None else None
        self.parts: list[Path] = [] if self.path is None else [self.path]
        self._parts_bytes = 0  # the finished parts' bytes
        self.image_jpeg_quality = image_jpeg_quality
        self.camera_path = CameraPath(camera_path_max_points)
        self._summaries: dict[str, str] = {}
        self._lock = threading.Lock()
        self._closed = False
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        # Only a writer of the sink's own is replaced by a new part's: a caller's stream
        # may feed a viewer of its own.
        self._owns_writer = stream is None
        if stream is not None:
            self._writer: StreamWriter | WriterProcess = StreamWriter(
                self.path, app_id, self._recording_id, stream=stream)
        else:
            # The writer process reports a file it cannot open only when next waited on:
            # checked here, so that such a file fails the constructor, as documented.
            if not self._in_process:
                _check_creatable(self.path)  # type: ignore[arg-type]
            self._writer = self._new_writer(self.path)  # type: ignore[arg-type]

    def _new_writer(self, path: Path) -> StreamWriter | WriterProcess:
        kind = StreamWriter if self._in_process else WriterProcess
        return kind(path, self.app_id, self._recording_id, dict(self._summaries))

    @property
    def recording_id(self) -> str:
        return self._recording_id

    def next_part(self) -> Path | None:
        """End the current part and go on in the next file (`paths.part_path`), with a
        writer of its own for the same recording; the part's path, or None when nothing
        was started (no file, a caller's stream, closed, stopped).

        Raises:
            OSError: the next file cannot be created; the current part goes on.
        """
        with self._lock:
            if (self.path is None or not self._owns_writer or self._closed
                    or self.stopped is not None):
                return None
            path = paths.part_path(self.path, len(self.parts))
            # Where the next part cannot go, the current one goes on. Checked first: the
            # next writer starts once the current one has ended, so that the two
            # processes' memory never adds up.
            _check_creatable(path)
            try:
                self._writer_closed()
            except WriterError as err:
                # The finished part keeps what its writer wrote; the next goes on.
                self._stop_writing(err, stop=False)
            self._parts_bytes += _size(self.parts[-1])
            self.parts.append(path)
            try:
                self._writer = self._new_writer(path)
            except WriterError as err:
                self._stop_writing(err)
            return path

    def _writer_closed(self) -> None:
        """Close the current writer and keep its process's peak memory."""
        try:
            self._writer.close()
        finally:
            peak = getattr(self._writer, "peak_rss_mb", None)
            if peak is not None:
                self.writer_peak_rss_mb = max(self.writer_peak_rss_mb or 0.0, peak)

    def _stop_writing(self, err: WriterError, *, stop: bool = True) -> None:
        if not stop:
            self.part_errors.append(str(err))
        elif self.stopped is None:
            self.stopped = f"the .rrd writer failed: {err}"
            self.stopped_at_frame = self._last_frame

    def _log(self, entity: str, kind: str, fields: dict[str, object], *,
             frame: int | None = None, fragment: int | None = None,
             static: bool = False) -> None:
        """One row through the writer (the caller holds the lock); a failed writer stops
        the recording."""
        try:
            self._writer.log(entity, kind, fields, frame=frame, fragment=fragment,
                             static=static)
        except WriterError as err:
            self._stop_writing(err)

    def _admit(self, detail: bool, frame: int | None = None) -> bool:
        """Whether to log the next entity under `max_bytes` (the caller holds the lock);
        `detail`: one that a thinned recording leaves out."""
        if frame is not None:
            self._last_frame = int(frame)
        if self.stopped is not None or self._closed:
            return False
        if self.max_bytes is None:
            return True
        size = self._parts_bytes + _size(self.parts[-1])
        if size >= self.max_bytes:
            self.stopped = f"the {self.max_bytes / 1e9:g} GB limit"
            self.stopped_at_frame = self._last_frame
            return False
        if size >= self.THIN_AT * self.max_bytes:
            if self.thinned_at_frame is None:
                self.thinned_at_frame = self._last_frame
            return not detail
        return True

    # -- per frame

    def log_frame(self, frame: FrameMsg, jpeg: bytes | None = None) -> None:
        """The camera at `frame.index`: Pinhole, its image, and its pose when known (an
        unposed frame leaves the camera where the last pose put it); a posed frame also
        extends the camera path, re-logged whole when it changed.

        jpeg: the image already JPEG-encoded (the recorder encodes once for both sinks);
            None: encoded here when `image_jpeg_quality` is set, else logged raw."""
        k = frame.intrinsics
        # Rerun's image origin is the top-left corner of the top-left pixel; eprecon's is
        # that pixel's centre, so the principal point moves by half a pixel.
        matrix = np.array([[k.fx, 0.0, k.cx + 0.5], [0.0, k.fy, k.cy + 0.5], [0.0, 0.0, 1.0]])
        if jpeg is not None:
            image = ("EncodedImage", {"contents": jpeg, "media_type": "image/jpeg"})
        else:
            image = ("Image", {"image": np.ascontiguousarray(frame.image),
                               "jpeg_quality": self.image_jpeg_quality})
        t = {"frame": frame.index}
        with self._lock:
            if not self._admit(False, frame.index):
                return
            self._log(paths.CAMERA, "Pinhole", {"image_from_camera": matrix,
                                                "resolution": [k.width, k.height]}, **t)
            if frame.world_from_cam is not None:
                pose = np.asarray(frame.world_from_cam)
                self._log(paths.CAMERA, "Transform3D", {"translation": pose[:3, 3],
                                                        "mat3x3": pose[:3, :3]}, **t)
                if self.camera_path.add(pose[:3, 3]):
                    self._log(paths.CAMERA_PATH, "CameraPath",
                              {"points_m": self.camera_path.points_m()}, **t)
            if self._admit(True):
                self._log(paths.CAMERA_IMAGE, *image, **t)

    # -- per fragment

    def log_fbv(self, fragment: int, grid: VoxelGrid, frame: int | None = None) -> None:
        """The fragment bounding volume as a wire box."""
        with self._lock:
            if not self._admit(False, frame):
                return
            self._log(paths.FBV, "Boxes3D", {
                "mins": [np.asarray(grid.origin_m, dtype=np.float32)],
                "sizes": [np.asarray(grid.extent_m, dtype=np.float32)],
                "colors": [(255, 200, 0)], "labels": [f"fragment {fragment}"]},
                frame=frame, fragment=fragment)

    def log_voxels(self, fragment: int, name: str, coords_world: np.ndarray,
                   values: np.ndarray | None = None, class_ids: np.ndarray | None = None,
                   radius_m: float | None = None, frame: int | None = None) -> None:
        """A named voxel set as points.

        Args:
            coords_world: (N, 3) float voxel centres, world metres.
            values: optional (N,) float, coloured viridis over their range.
            class_ids: optional (N,) int NYU40 ids, coloured by the annotation context
                (takes precedence over `values`).
            radius_m: point radius (e.g. half the voxel size).
            frame: also place it on the frame timeline (e.g. the last keyframe's index).
        """
        pts = np.ascontiguousarray(coords_world, dtype=np.float32).reshape(-1, 3)
        colors = None
        ids = None
        if class_ids is not None:
            ids = np.asarray(class_ids, dtype=np.uint16).reshape(-1)
        elif values is not None:
            colors = value_colors(values)
        with self._lock:
            if not self._admit(True, frame):
                return
            self._log(paths.voxel_entity(name), "Points3D", {
                "positions": pts, "class_ids": ids, "colors": colors,
                "radii": None if radius_m is None else float(radius_m)},
                frame=frame, fragment=fragment)

    def log_mesh(self, mesh: Mesh, fragment: int, frame: int | None = None,
                 color_by: str = "labels") -> None:
        """The scene mesh; vertices coloured by class ("labels") or by `mesh.colors`
        ("colors"), whichever the mesh has, preferring `color_by`."""
        colors = _mesh_colors(mesh, color_by)
        with self._lock:
            if not self._admit(False, frame):
                return
            if self.thinned_at_frame is not None:
                self._meshes_thinned += 1
                if (self._meshes_thinned - 1) % self.THIN_MESH_EVERY:
                    return
            t = {"frame": frame, "fragment": fragment}
            if mesh.num_faces == 0:
                self._log(paths.MESH, "Clear", {}, **t)
                return
            self._log(paths.MESH, "Mesh3D", {
                "vertex_positions": _array(mesh.vertices),
                "triangle_indices": _array(mesh.faces, np.uint32),
                "vertex_normals": None if mesh.normals is None else _array(mesh.normals),
                "vertex_colors": colors}, **t)

    def log_boxes(self, fragment: int, centers: np.ndarray, half_sizes: np.ndarray,
                  class_ids: np.ndarray | None = None, instance_ids: np.ndarray | None = None,
                  frame: int | None = None) -> None:
        """Instance boxes: (N, 3) centres and half sizes, world metres; optional (N,)
        NYU40 class ids and instance ids. With ids, each box is labelled "#id class" and
        coloured by its id (`instance_colors`: one colour for the instance's whole life),
        else by its class."""
        c = np.asarray(centers, dtype=np.float32).reshape(-1, 3)
        h = np.asarray(half_sizes, dtype=np.float32).reshape(-1, 3)
        labels = colors = None
        cls = None if class_ids is None else np.asarray(class_ids, dtype=np.int64).reshape(-1)
        if instance_ids is not None:
            ids = np.asarray(instance_ids, dtype=np.int64).reshape(-1)
            names = [nyu40_name(int(k)) for k in cls] if cls is not None else [""] * len(ids)
            labels = [f"#{int(i)} {n}".rstrip() for i, n in zip(ids, names)]
            colors = instance_colors(ids)
        with self._lock:
            if not self._admit(False, frame):
                return
            self._log(paths.BOXES, "Boxes3D", {
                "centers": c, "half_sizes": h, "labels": labels, "colors": colors,
                "class_ids": None if cls is None else cls.astype(np.uint16)},
                frame=frame, fragment=fragment)

    def log_id_changes(self, fragment: int, merged: list[tuple[int, int]],
                       split: list[tuple[int, int]], frame: int | None = None) -> None:
        """One text line of the instance ids a fragment merged ((from, into) pairs) and
        split ((from, new id) pairs); nothing when it did neither."""
        if not merged and not split:
            return
        parts = [f"#{a} merged into #{b}" for a, b in merged] + \
            [f"#{b} split from #{a}" for a, b in split]
        with self._lock:
            if not self._admit(False, frame):
                return
            self._log(paths.ID_CHANGES, "TextLog", {
                "text": f"fragment {fragment}: " + "; ".join(parts), "level": "INFO"},
                frame=frame, fragment=fragment)

    # -- timings and summaries

    def log_latency(self, stage: str, ms: float, *, frame: int | None = None,
                    fragment: int | None = None, what: str = "process_ms") -> None:
        """One timing sample of a stage, on the frame or fragment timeline."""
        with self._lock:
            if not self._admit(False, frame):
                return
            self._log(paths.perf_entity(stage, what), "Scalars", {"values": [float(ms)]},
                      frame=frame, fragment=fragment)

    def log_summary(self, name: str, data: dict[str, object]) -> None:
        """A key/value summary (e.g. how poses were obtained) as a static text document."""
        text = "\n".join(f"- **{k}**: {v}" for k, v in data.items())
        with self._lock:
            if not self._admit(False):
                return
            self._summaries[name] = text
            self._log(paths.summary_entity(name), "TextDocument", {"text": text},
                      static=True)

    # -- lifetime

    def flush(self) -> None:
        """Write what was logged so far (the file readable up to here)."""
        with self._lock:
            if self._closed:
                return
            try:
                self._writer.flush()
            except WriterError as err:
                self._stop_writing(err)

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer_closed()
            except WriterError as err:
                self._stop_writing(err)


def _array(values: np.ndarray, dtype: type = np.float32) -> np.ndarray:
    return np.ascontiguousarray(values, dtype=dtype)


def _check_creatable(path: Path) -> None:
    """Create (or empty) `path`; OSError naming it when that fails."""
    try:
        with open(path, "wb"):
            pass
    except OSError as err:
        raise OSError(f"{path}: {err.strerror or err}") from None


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _mesh_colors(mesh: Mesh, color_by: str) -> np.ndarray | None:
    if color_by not in ("labels", "colors"):
        raise ValueError(f"color_by must be 'labels' or 'colors', got {color_by!r}")
    if color_by == "labels" and mesh.labels is not None:
        return label_colors(mesh.labels)
    if mesh.colors is not None:
        return mesh.colors
    if mesh.labels is not None:
        return label_colors(mesh.labels)
    return None
