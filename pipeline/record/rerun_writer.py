"""What writes a run's `.rrd`: one Rerun stream, in this process or in one of its own.

`StreamWriter` turns `(entity, kind, fields)` rows into Rerun archetypes and logs them on
one `rr.RecordingStream` (the run's recording id, wall-clock time off, the blueprint and
the static entities first). `WriterProcess` runs a `StreamWriter` in a child process
(`python -m pipeline.record.rerun_writer`) and sends it the rows through a pipe, so that
Rerun's encoding, its allocator and what it keeps per chunk written live outside the run:
on a looped walk, a stream in the run's process grew one of Rerun's allocator's
reservations by ~8.5 MB a minute, which a new stream gave back only in part
(2026-12-25); a child's memory all goes when it exits, at the end of its part.

Rows are plain data (numpy arrays, bytes, strings), so the child imports numpy and rerun
only. A full pipe blocks the sender: the run's memory for the recording is the pipe's.
"""

from __future__ import annotations

import os
import pickle
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any, BinaryIO

import rerun as rr
import rerun.blueprint as rrb

from eprecon.data.labels import CEILING_ID, SCANNET20, class_colors
from pipeline.record import paths

# The camera path: a fixed colour (black reads against the class colours and the
# viewer's light background) and a width in UI points, so it shows at any zoom.
CAMERA_PATH_COLOR = (0, 0, 0)
CAMERA_PATH_RADIUS_UI = 2.0
# Seconds the stream batches rows before it writes a chunk unasked. Rerun keeps an entry
# of every chunk written (1-1.6 KB, rerun-sdk 0.41) until the file is closed, for the
# footer's manifest; at Rerun's default of 0.2 s a looped walk wrote 35 chunks a second
# (2026-12-25). A run flushes after every fragment, so a tick longer than a fragment
# leaves one chunk per entity and fragment (20 a second there), and a viewer reading the
# file while it is written sees it grow a fragment at a time.
FLUSH_TICK_S = 5.0


class WriterError(OSError):
    """The .rrd writer failed (its file, or its process)."""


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


def _archetype(kind: str, f: dict[str, Any]) -> Any:
    """The Rerun archetype of a row (`kind` and its fields, plain data)."""
    if kind == "Pinhole":
        return rr.Pinhole(image_from_camera=f["image_from_camera"],
                          resolution=f["resolution"], camera_xyz=rr.ViewCoordinates.RDF,
                          image_plane_distance=0.3)
    if kind == "Transform3D":
        return rr.Transform3D(translation=f["translation"], mat3x3=f["mat3x3"])
    if kind == "CameraPath":
        return rr.LineStrips3D([f["points_m"]], colors=[CAMERA_PATH_COLOR],
                               radii=rr.Radius.ui_points(CAMERA_PATH_RADIUS_UI))
    if kind == "EncodedImage":
        return rr.EncodedImage(contents=f["contents"], media_type=f["media_type"])
    if kind == "Image":
        image = rr.Image(f["image"])
        quality = f.get("jpeg_quality")
        return image if quality is None else image.compress(jpeg_quality=int(quality))
    if kind == "Clear":
        return rr.Clear(recursive=False)
    if kind == "TextLog":
        return rr.TextLog(f["text"], level=f["level"])
    if kind == "Scalars":
        return rr.Scalars(f["values"])
    if kind == "TextDocument":
        return rr.TextDocument(f["text"], media_type="text/markdown")
    if kind in ("Boxes3D", "Points3D", "Mesh3D"):
        return getattr(rr, kind)(**f)
    raise ValueError(f"no Rerun archetype for a row of kind {kind!r}")


class StreamWriter:
    """Rows onto one RecordingStream, saved to `path` (or the caller's `stream`).

    Args:
        path: the `.rrd` file (created / overwritten); None: `stream`'s own sinks only.
        app_id, recording_id: the recording's ids.
        summaries: name -> markdown of the static summaries to log at the start (a new
            part of a recording carries those logged before it).
        stream: a RecordingStream to use instead of creating one.

    Raises:
        WriterError: `path` cannot be created.
    """

    def __init__(self, path: str | Path | None, app_id: str, recording_id: str,
                 summaries: dict[str, str] | None = None,
                 stream: rr.RecordingStream | None = None) -> None:
        if stream is None:
            stream = rr.RecordingStream(
                app_id, recording_id=recording_id,
                batcher_config=rr.ChunkBatcherConfig(flush_tick=FLUSH_TICK_S))
        self.stream = stream
        # Wall-clock times would make every run's recording differ; timings are logged
        # explicitly under perf/ instead.
        stream.set_log_time_enabled(False)
        if path is not None:
            try:
                stream.save(Path(path))
            except RuntimeError as err:  # Rerun's error for a file it cannot create
                stream.disconnect()
                raise WriterError(f"{path}: {err}") from None
        # Active as well as default: a viewer that kept another layout for this app id
        # from an earlier recording still opens this one on the mesh.
        stream.send_blueprint(default_blueprint(), make_active=True, make_default=True)
        stream.reset_time()
        stream.log(paths.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        stream.log(paths.WORLD, annotation_context(), static=True)
        for name, text in (summaries or {}).items():
            self.log(paths.summary_entity(name), "TextDocument", {"text": text}, static=True)

    def log(self, entity: str, kind: str, fields: dict[str, Any], *,
            frame: int | None = None, fragment: int | None = None,
            static: bool = False) -> None:
        """One row on `entity` at the given `frame` / `fragment` sequence times (the
        thread's other times cleared), or static."""
        self.stream.reset_time()
        if frame is not None:
            self.stream.set_time(paths.TIMELINE_FRAME, sequence=int(frame))
        if fragment is not None:
            self.stream.set_time(paths.TIMELINE_FRAGMENT, sequence=int(fragment))
        self.stream.log(entity, _archetype(kind, fields), static=static)

    def flush(self) -> None:
        self.stream.flush(timeout_sec=30.0)

    def close(self) -> None:
        self.stream.flush(timeout_sec=30.0)
        self.stream.disconnect()


# -- the child process: length-prefixed pickles on stdin, replies on stdout

_HEADER = struct.Struct("<Q")


def _send(pipe: BinaryIO, obj: object) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    pipe.write(_HEADER.pack(len(data)))
    pipe.write(data)
    pipe.flush()


def _receive(pipe: BinaryIO) -> Any:
    """The next message; None at the end of the pipe (its writer has gone)."""
    header = pipe.read(_HEADER.size)
    if len(header) < _HEADER.size:
        return None
    (size,) = _HEADER.unpack(header)
    data = pipe.read(size)
    if len(data) < size:
        return None
    return pickle.loads(data)


# Linux's fcntl to size a pipe (F_SETPIPE_SZ; Python's fcntl names it from 3.10 on).
_F_SETPIPE_SZ = 1031
# The pipe to the child holds this much (Linux's default limit for a user, 1 MiB;
# elsewhere the system's size stays): the first frames of a run and a fragment's rows
# pass without waiting for the child, which starts while the run does. Measured
# 2026-12-25 (AMD EPYC, 2 cores, the shared real kitchen): with the 64 KiB default the
# pose stage's thread waited 446 ms for the child's start at its first frames.
PIPE_BYTES = 1 << 20


def _widen(pipe: BinaryIO | None) -> None:
    """Make `pipe` hold `PIPE_BYTES` where the system allows it (best effort)."""
    if pipe is None or not sys.platform.startswith("linux"):
        return
    import fcntl

    try:
        fcntl.fcntl(pipe.fileno(), getattr(fcntl, "F_SETPIPE_SZ", _F_SETPIPE_SZ), PIPE_BYTES)
    except OSError:  # above the system's limit for this user: the default size stays
        pass


def _peak_rss_mb() -> float | None:
    """This process's peak resident memory, MiB, since it started its program (Linux's
    VmHWM; `getrusage` would count the parent's memory at the fork); None elsewhere."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def serve(commands: BinaryIO, replies: BinaryIO) -> int:
    """The child's loop: ("open", path, app_id, recording_id, summaries), then rows
    ("log", entity, kind, fields, frame, fragment, static), ("flush",) and ("close",);
    "open", "flush" and "close" are answered ("ok", None) or ("error", message), the
    latter with the first error since the last answer; "close" with ("ok", its peak
    resident memory in MiB, or None). The end of `commands` (the run's
    process has gone) closes the file too, so it stays readable."""
    writer: StreamWriter | None = None
    error: str | None = None
    while True:
        msg = _receive(commands)
        if msg is None or msg[0] == "close":
            if writer is not None:
                try:
                    writer.close()
                except Exception as err:
                    error = error or f"{type(err).__name__}: {err}"
            if msg is not None:
                _send(replies, ("error", error) if error else ("ok", _peak_rss_mb()))
            return 0
        op = msg[0]
        try:
            if op == "open":
                _, path, app_id, recording_id, summaries = msg
                writer = StreamWriter(path, app_id, recording_id, summaries)
            elif op == "log" and writer is not None:
                _, entity, kind, fields, frame, fragment, static = msg
                writer.log(entity, kind, fields, frame=frame, fragment=fragment,
                           static=static)
            elif op == "flush" and writer is not None:
                writer.flush()
        except Exception as err:
            error = error or f"{type(err).__name__}: {err}"
        if op in ("open", "flush"):
            _send(replies, ("error", error) if error else ("ok", None))
            error = None


class WriterProcess:
    """A `StreamWriter` in a child process of its own (`serve`), with the same calls.

    Starting it takes about half a second (the child imports numpy and rerun), and the
    constructor does not wait for it: the child's answer to opening the file is read at
    the first call that waits (`flush`, `close`), so that the start overlaps
    the run's own. `log` returns once the row is in the pipe (a full pipe blocks until
    the child reads), `flush` once the child has written what it was sent.

    Raises (every call):
        WriterError: the file cannot be created or written, or the child has gone.
    """

    def __init__(self, path: str | Path, app_id: str, recording_id: str,
                 summaries: dict[str, str] | None = None) -> None:
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [root, *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
        self.path = Path(path)
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.record.rerun_writer"], stdin=subprocess.PIPE,
            # A process group of its own (setsid): a Ctrl-C at the terminal reaches the
            # run, which drains its graph and then closes this writer, not the child.
            stdout=subprocess.PIPE, env=env, start_new_session=True)
        _widen(self._proc.stdin)
        self._closed = False
        self.peak_rss_mb: float | None = None
        self._put(("open", str(self.path), app_id, recording_id, dict(summaries or {})))
        # Answers owed to calls that did not wait for them (the open's).
        self._owed = 1

    def _end(self) -> None:
        """Close the pipes, so the child ends, and wait for it."""
        self._closed = True
        for pipe in (self._proc.stdin, self._proc.stdout):
            if pipe is not None:
                try:
                    pipe.close()
                except OSError:  # what was left in the buffer of a child that has gone
                    pass
        self._proc.wait()

    def _put(self, msg: tuple) -> None:
        try:
            _send(self._proc.stdin, msg)  # type: ignore[arg-type]
        except (BrokenPipeError, OSError, ValueError):
            raise WriterError(f"{self.path}: the .rrd writer's process has gone (exit "
                              f"code {self._proc.poll()})") from None

    def _call(self, msg: tuple) -> Any:
        self._put(msg)
        # The child answers in the order it was sent: the answers owed first. One that
        # raises leaves this call's answer owed, to be read first by the next call.
        self._owed += 1
        while self._owed > 1:
            self._owed -= 1
            self._reply()
        self._owed -= 1
        return self._reply()

    def _reply(self) -> Any:
        reply = _receive(self._proc.stdout)  # type: ignore[arg-type]
        if reply is None:
            raise WriterError(f"{self.path}: the .rrd writer's process has gone (exit "
                              f"code {self._proc.wait()})")
        if reply[0] == "error":
            raise WriterError(f"{self.path}: {reply[1]}")
        return reply[1]

    def log(self, entity: str, kind: str, fields: dict[str, Any], *,
            frame: int | None = None, fragment: int | None = None,
            static: bool = False) -> None:
        self._put(("log", entity, kind, fields, frame, fragment, static))

    def flush(self) -> None:
        self._call(("flush",))

    def close(self) -> None:
        """Finish the file and wait for the child (idempotent); `peak_rss_mb` then holds
        the child's peak resident memory (None where unknown)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.peak_rss_mb = self._call(("close",))
        finally:
            self._end()


def _main() -> int:
    replies = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    # Anything else printing to stdout (a library's warning) would corrupt the replies.
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())
    return serve(sys.stdin.buffer, replies)


if __name__ == "__main__":
    sys.exit(_main())
