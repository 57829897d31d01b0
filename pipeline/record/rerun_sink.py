"""Rerun recording of a run: one recording per run, saved to an `.rrd` file, or to parts.

The stream is never Rerun's global one: a sink owns (or is handed) its stream and every
call goes through it, so several runs (tests, a server) can record side by side. Times
are per thread in Rerun, so every method sets the timelines it logs on itself
(`frame` and/or `fragment`, as sequences) after clearing the thread's others.

What is logged (entity paths in `pipeline.record.paths`):
- static: world axes (+z up) and an AnnotationContext of the ScanNet-20 classes keyed
  by NYU40 id (so `class_ids` colour voxels, boxes and points).
- the default blueprint (`default_blueprint`), sent to the sink's own stream: it opens
  on the labelled mesh (back faces culled) and the camera path, with the voxels, FBV
  and instance boxes hidden.
- per frame: the camera (Pinhole; Transform3D once the pose is known) and its image;
  per posed frame the camera path (`CameraPath`: the camera centres so far as one line
  strip, re-logged whole, so the latest row is the path up to the time cursor).
- per fragment: the FBV, named voxel sets, the scene mesh, instance boxes.
- timings: Scalars under `perf/<stage>/...` on the stage's own timeline.

A long run's recording is written in parts (`RerunSink.next_part`, `paths.part_path`): each part
is a file of its own, written by a fresh `rr.RecordingStream` with the run's application
and recording ids, so the viewer given all of them (`rerun recording.rrd
recording.part1.rrd ...`) shows one recording; each part also opens alone, with the
static entities and the blueprint. A stream keeps memory for every chunk it has written
until it is closed (`RerunSink.FLUSH_TICK_S`), which a part's end gives back.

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
import rerun.blueprint as rrb

from eprecon.data.labels import CEILING_ID, SCANNET20, class_colors, nyu40_name
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.volume import VoxelGrid
from pipeline.messages import FrameMsg
from pipeline.record import paths

# The camera path: a fixed colour (black reads against the class colours and the
# viewer's light background) and a width in UI points, so it shows at any zoom.
CAMERA_PATH_COLOR = (0, 0, 0)
CAMERA_PATH_RADIUS_UI = 2.0
# Every posed frame re-logs the whole strip, so a recording stores about N^2 / 2 points
# for a path of N: past this many the path is thinned (`CameraPath`).
CAMERA_PATH_MAX_POINTS = 1024


def default_blueprint() -> rrb.Blueprint:
    """Two tabs: "scene" (the labelled mesh, the camera path and the camera with its
    image in 3D, the current image in 2D beside it) and "stage latency" (the `perf/` series).

    In the 3D view the voxel sets, the FBV and the instance boxes (`paths.HIDDEN_IN_3D`)
    are hidden by an `EntityBehavior(visible=False)` override, which the viewer's eye
    toggle undoes per entity. The mesh is drawn front faces only (`Mesh` faces are
    counter-clockwise seen from the free space the cameras saw them from): seen from
    outside, as the viewer's automatic eye sees a room, the near walls let the camera
    path and the insides of the far walls show through. The frame timeline is selected
    (the camera lives on it, the mesh is on it too) with the cursor following the latest
    frame. The latency plot shows the stages timed per frame there; those timed per
    fragment are on the fragment timeline.
    """
    overrides: dict[str, object] = {
        path: rrb.EntityBehavior(visible=False) for path in paths.HIDDEN_IN_3D}
    overrides[paths.MESH] = rr.Mesh3D.from_fields(
        face_rendering=rr.components.MeshFaceRendering.Front).visualizer()
    scene = rrb.Horizontal(
        rrb.Spatial3DView(name="scene (3D)", origin=paths.WORLD, overrides=overrides),
        rrb.Spatial2DView(name="camera image", origin=paths.CAMERA),
        column_shares=[3, 1],
        name="scene",
    )
    latency = rrb.TimeSeriesView(name="stage latency (ms)", origin=paths.PERF)
    return rrb.Blueprint(
        rrb.Tabs(scene, latency, active_tab=0),
        # Collapsed panels leave the room to the views; the blueprint panel stays open
        # for the eye toggles of the hidden entities.
        rrb.SelectionPanel(state=rrb.PanelState.Collapsed),
        # Following: the time cursor sits on the latest frame, where the mesh is the
        # whole scene so far (a file otherwise plays from frame 0, before any mesh).
        rrb.TimePanel(timeline=paths.TIMELINE_FRAME, state=rrb.PanelState.Collapsed,
                      play_state="following"),
    )


def annotation_context() -> rr.AnnotationContext:
    """Class id -> name and colour for NYU40 ids of the ScanNet-20 classes (+ 0, ceiling)."""
    colors = class_colors()
    infos = [rr.AnnotationInfo(id=0, label="unlabelled", color=colors[0]),
             rr.AnnotationInfo(id=CEILING_ID, label="ceiling", color=colors[CEILING_ID])]
    infos += [rr.AnnotationInfo(id=i, label=name, color=colors[i]) for i, name in SCANNET20]
    return rr.AnnotationContext(infos)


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
    """Writes a run to an `.rrd` file through one RecordingStream (thread-safe).

    Args:
        path: the `.rrd` file (created / overwritten); None records into `stream`'s
            own sinks only (e.g. a viewer the caller connected).
        recording_id: this run's id (default: a fresh UUID); every run needs its own.
        stream: a RecordingStream to use instead of creating one.
        image_jpeg_quality: camera images are stored JPEG-compressed at this quality;
            None stores raw RGB (exact, ~30x larger).
        camera_path_max_points: the most camera centres the camera path keeps
            (`CameraPath`).
        max_bytes: the most the file may take (within what the stream has buffered since
            the last `flush`, a fragment's worth); None: no limit. From `THIN_AT` of it
            on, the camera images and voxel sets are no longer logged and the mesh only
            every `THIN_MESH_EVERY`-th time (cameras, camera path, boxes, id changes and
            timings still are; `thinned_at_frame` says from when); at `max_bytes`
            nothing more is logged (`stopped`, `stopped_at_frame`). The file stays
            readable either way. The limit is on all parts together.

    `parts` lists the files written so far (`next_part` adds one).
    """

    # The share of `max_bytes` from which only the light entities are logged.
    THIN_AT = 0.8
    THIN_MESH_EVERY = 10
    # Seconds the stream batches rows before it writes a chunk unasked. Rerun keeps an
    # entry of every chunk written (1-1.6 KB, rerun-sdk 0.41) until the file is closed,
    # for the footer's manifest; at Rerun's default of 0.2 s a looped walk wrote 35
    # chunks a second (2026-12-25). A run flushes after every fragment, so a tick longer
    # than a fragment leaves one chunk per entity and fragment (20 a second there), and a
    # viewer reading the file while it is written sees it grow a fragment at a time.
    FLUSH_TICK_S = 5.0

    def __init__(self, path: str | Path | None, *, recording_id: str | None = None,
                 app_id: str = paths.APP_ID, stream: rr.RecordingStream | None = None,
                 image_jpeg_quality: int | None = 85,
                 camera_path_max_points: int = CAMERA_PATH_MAX_POINTS,
                 max_bytes: int | None = None) -> None:
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"max_bytes must be positive, got {max_bytes}")
        if max_bytes is not None and path is None:
            raise ValueError("max_bytes needs a path: the limit is the .rrd file's size")
        self.max_bytes = max_bytes
        self.thinned_at_frame: int | None = None
        self.stopped: str | None = None
        self.stopped_at_frame: int | None = None
        self._meshes_thinned = 0
        self._last_frame: int | None = None
        # Only a stream of the sink's own is replaced by a new part's: a caller's may
        # feed a viewer of its own.
        self._owns_stream = stream is None
        self.app_id = app_id
        if stream is None:
            stream = self._new_stream(recording_id or str(uuid.uuid4()))
        self.stream = stream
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
        with self._lock:
            self._start(stream, self.path)

    def _new_stream(self, recording_id: str) -> rr.RecordingStream:
        return rr.RecordingStream(
            self.app_id, recording_id=recording_id,
            batcher_config=rr.ChunkBatcherConfig(flush_tick=self.FLUSH_TICK_S))

    def _start(self, stream: rr.RecordingStream, path: Path | None) -> None:
        """Open `path` (when given) on `stream` and log what every part holds: the
        blueprint, the world's axes, the annotation context and the summaries so far."""
        # Wall-clock times would make every run's recording differ; timings are logged
        # explicitly under perf/ instead.
        stream.set_log_time_enabled(False)
        if path is not None:
            stream.save(path)
        # Active as well as default: a viewer that kept another layout for this app id
        # from an earlier recording still opens this one on the mesh.
        stream.send_blueprint(default_blueprint(), make_active=True, make_default=True)
        stream.reset_time()
        stream.log(paths.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        stream.log(paths.WORLD, annotation_context(), static=True)
        for name, text in self._summaries.items():
            stream.log(paths.summary_entity(name),
                       rr.TextDocument(text, media_type="text/markdown"), static=True)

    def next_part(self) -> Path | None:
        """End the current part and go on in the next file (`paths.part_path`), with a fresh
        stream of the same recording; the part's path, or None when nothing was started
        (no file, a caller's stream, closed, stopped at `max_bytes`).

        Raises:
            OSError: the next file cannot be created; the current part goes on.
        """
        with self._lock:
            if (self.path is None or not self._owns_stream or self._closed
                    or self.stopped is not None):
                return None
            path = paths.part_path(self.path, len(self.parts))
            stream = self._new_stream(str(self.stream.get_recording_id()))
            try:
                self._start(stream, path)
            except RuntimeError as err:  # Rerun's error for a file it cannot create
                stream.disconnect()
                raise OSError(f"{path}: {err}") from None
            old = self.stream
            old.flush(timeout_sec=30.0)
            old.disconnect()
            self._parts_bytes += _size(self.parts[-1])
            self.stream = stream
            self.parts.append(path)
            return path

    @property
    def recording_id(self) -> str:
        return str(self.stream.get_recording_id())

    def _admit(self, detail: bool, frame: int | None = None) -> bool:
        """Whether to log the next entity under `max_bytes` (the caller holds the lock);
        `detail`: one that a thinned recording leaves out."""
        if frame is not None:
            self._last_frame = int(frame)
        if self.max_bytes is None:
            return True
        if self.stopped is not None:
            return False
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

    def _set_time(self, frame: int | None = None, fragment: int | None = None) -> None:
        self.stream.reset_time()
        if frame is not None:
            self.stream.set_time(paths.TIMELINE_FRAME, sequence=int(frame))
        if fragment is not None:
            self.stream.set_time(paths.TIMELINE_FRAGMENT, sequence=int(fragment))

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
            image = rr.EncodedImage(contents=jpeg, media_type="image/jpeg")
        else:
            image = rr.Image(frame.image)
            if self.image_jpeg_quality is not None:
                image = image.compress(jpeg_quality=int(self.image_jpeg_quality))
        with self._lock:
            if not self._admit(False, frame.index):
                return
            self._set_time(frame=frame.index)
            self.stream.log(paths.CAMERA, rr.Pinhole(
                image_from_camera=matrix, resolution=[k.width, k.height],
                camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3))
            if frame.world_from_cam is not None:
                pose = frame.world_from_cam
                self.stream.log(paths.CAMERA, rr.Transform3D(
                    translation=pose[:3, 3], mat3x3=pose[:3, :3]))
                if self.camera_path.add(pose[:3, 3]):
                    self.stream.log(paths.CAMERA_PATH, rr.LineStrips3D(
                        [self.camera_path.points_m()], colors=[CAMERA_PATH_COLOR],
                        radii=rr.Radius.ui_points(CAMERA_PATH_RADIUS_UI)))
            if self._admit(True):
                self.stream.log(paths.CAMERA_IMAGE, image)

    # -- per fragment

    def log_fbv(self, fragment: int, grid: VoxelGrid, frame: int | None = None) -> None:
        """The fragment bounding volume as a wire box."""
        with self._lock:
            if not self._admit(False, frame):
                return
            self._set_time(frame=frame, fragment=fragment)
            self.stream.log(paths.FBV, rr.Boxes3D(
                mins=[grid.origin_m], sizes=[grid.extent_m], colors=[(255, 200, 0)],
                labels=[f"fragment {fragment}"]))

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
        pts = np.asarray(coords_world, dtype=np.float32).reshape(-1, 3)
        colors = None
        ids = None
        if class_ids is not None:
            ids = np.asarray(class_ids, dtype=np.uint16).reshape(-1)
        elif values is not None:
            colors = value_colors(values)
        with self._lock:
            if not self._admit(True, frame):
                return
            self._set_time(frame=frame, fragment=fragment)
            self.stream.log(paths.voxel_entity(name), rr.Points3D(
                pts, class_ids=ids, colors=colors,
                radii=None if radius_m is None else float(radius_m)))

    def log_mesh(self, mesh: Mesh, fragment: int, frame: int | None = None,
                 color_by: str = "labels") -> None:
        """The scene mesh; vertices coloured by class ("labels") or by `mesh.colors`
        ("colors"), whichever the mesh has, preferring `color_by`."""
        with self._lock:
            if not self._admit(False, frame):
                return
            if self.thinned_at_frame is not None:
                self._meshes_thinned += 1
                if (self._meshes_thinned - 1) % self.THIN_MESH_EVERY:
                    return
            self._set_time(frame=frame, fragment=fragment)
            if mesh.num_faces == 0:
                self.stream.log(paths.MESH, rr.Clear(recursive=False))
                return
            self.stream.log(paths.MESH, rr.Mesh3D(
                vertex_positions=mesh.vertices,
                triangle_indices=mesh.faces.astype(np.uint32),
                vertex_normals=mesh.normals,
                vertex_colors=_mesh_colors(mesh, color_by)))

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
            self._set_time(frame=frame, fragment=fragment)
            self.stream.log(paths.BOXES, rr.Boxes3D(
                centers=c, half_sizes=h, labels=labels, colors=colors,
                class_ids=None if cls is None else cls.astype(np.uint16)))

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
            self._set_time(frame=frame, fragment=fragment)
            self.stream.log(paths.ID_CHANGES, rr.TextLog(
                f"fragment {fragment}: " + "; ".join(parts), level="INFO"))

    # -- timings and summaries

    def log_latency(self, stage: str, ms: float, *, frame: int | None = None,
                    fragment: int | None = None, what: str = "process_ms") -> None:
        """One timing sample of a stage, on the frame or fragment timeline."""
        with self._lock:
            if not self._admit(False, frame):
                return
            self._set_time(frame=frame, fragment=fragment)
            self.stream.log(paths.perf_entity(stage, what), rr.Scalars([float(ms)]))

    def log_summary(self, name: str, data: dict[str, object]) -> None:
        """A key/value summary (e.g. how poses were obtained) as a static text document."""
        text = "\n".join(f"- **{k}**: {v}" for k, v in data.items())
        with self._lock:
            if not self._admit(False):
                return
            self._summaries[name] = text
            self.stream.reset_time()
            self.stream.log(paths.summary_entity(name),
                            rr.TextDocument(text, media_type="text/markdown"), static=True)

    # -- lifetime

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self.stream.flush(timeout_sec=30.0)

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self.stream.flush(timeout_sec=30.0)
            self.stream.disconnect()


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
