"""One recorder for a run: fans every call out to the Rerun and the MCAP sink.

`Recorder` is what stages are handed (one per run, one RecordingStream inside) and the
graph's observer: it records every stage output as exact tensors, every stage timing
under `perf/`, and flushes both files when the last stage has finished a fragment.
Either sink may be absent (`--no-rrd`, `--no-mcap`); with neither, every call is a
no-op.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from eprecon.geometry.mesh import Mesh
from eprecon.geometry.volume import VoxelGrid
from pipeline.messages import FrameMsg, message_index, message_timestamp
from pipeline.record import paths
from pipeline.record.mcap_sink import McapSink, encode_jpeg
from pipeline.record.rerun_sink import RerunSink

# The one stage whose frame outputs keep their images in the MCAP tensors.
FRAME_IMAGE_STAGE = "capture"
# Fragments per part of the .rrd (`RerunSink.next_part`): each part's writer process
# ends with it, and with it what Rerun keeps per chunk written (~20 chunks a second on a
# looped walk, 36 fragments a minute: a part of 100 is ~3 minutes there). A 150-frame
# walk (~40 fragments) stays one file.
RRD_PART_FRAGMENTS = 100


class Recorder:
    """Fan-out to an optional `RerunSink` and an optional `McapSink` (thread-safe: each
    sink has its own lock).

    Args:
        rerun: the run's Rerun sink, or None.
        mcap: the run's MCAP sink, or None.
        record_tensors: write every stage output's `tensors()` to MCAP: exact on the
            stage's tensor topic when the MCAP sink's level is "full", as hashes on its
            hash topic when it is "review".
        rrd_part_fragments: start a new part of the .rrd after this many fragments
            (`RerunSink.next_part`); None: one file.
    """

    def __init__(self, rerun: RerunSink | None = None, mcap: McapSink | None = None, *,
                 record_tensors: bool = True,
                 rrd_part_fragments: int | None = RRD_PART_FRAGMENTS) -> None:
        if rrd_part_fragments is not None and rrd_part_fragments < 1:
            raise ValueError(f"rrd_part_fragments must be >= 1, got {rrd_part_fragments}")
        self.rerun = rerun
        self.mcap = mcap
        self.record_tensors = record_tensors
        self.hashes_only = mcap is not None and mcap.level == "review"
        self.rrd_part_fragments = rrd_part_fragments
        self._fragments_in_part = 0
        # Why the .rrd stayed in its current part where the next could not be started.
        self.part_error: str | None = None

    @classmethod
    def open(cls, out_dir: str | Path, *, rrd: bool = True, mcap: bool = True,
             recording_id: str | None = None, name: str = "recording",
             image_jpeg_quality: int = 85, max_mcap_bytes: int | None = None,
             max_rrd_bytes: int | None = None, level: str = "full",
             rrd_part_fragments: int | None = RRD_PART_FRAGMENTS) -> Recorder:
        """Recorder writing `out_dir/<name>.rrd` (and its parts, `rrd_part_fragments`)
        and/or `out_dir/<name>.mcap` (at most `max_rrd_bytes` / `max_mcap_bytes`:
        `RerunSink`, `McapSink`; the MCAP at `level`, `mcap_sink.RECORD_LEVELS`)."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        rerun_sink = RerunSink(out / f"{name}.rrd", recording_id=recording_id,
                               image_jpeg_quality=image_jpeg_quality,
                               max_bytes=max_rrd_bytes) if rrd else None
        mcap_sink = McapSink(out / f"{name}.mcap", image_jpeg_quality=image_jpeg_quality,
                             max_bytes=max_mcap_bytes, level=level) if mcap else None
        return cls(rerun_sink, mcap_sink, rrd_part_fragments=rrd_part_fragments)

    def limit_notes(self, name: str) -> list[str]:
        """One line per file that a limit thinned or stopped (`--max-recording-gb`, a
        full disk), saying from where; the files named `name`.mcap / .rrd, as the run
        leaves them."""
        notes = []
        m = self.mcap
        if m is not None and m.thinned_at_s is not None:
            # A review recording has no tensors to drop, only their hashes.
            dropped = ("only what a person reviews from there; replay covers the run up "
                       "to there") if m.level == "full" else "no tensor hashes from there"
            notes.append(f"{name}.mcap thinned from {m.thinned_at_s:.2f} s of the input "
                         f"(80 % of --max-recording-gb): {dropped}")
        if m is not None and m.stopped is not None:
            at = m.stopped_at_s
            notes.append(f"{name}.mcap stopped" + (f" at {at:.2f} s of the input" if at
                                                      else "")
                         + f" ({m.stopped}): it holds the run up to there and replays so far")
        r = self.rerun
        if r is not None:
            notes += [f"{name}.rrd: a part may lack its last rows ({e})" for e in r.part_errors]
        if r is not None and self.part_error is not None:
            notes.append(f"{name}.rrd: part {len(r.parts)} could not be started "
                         f"({self.part_error}); part {len(r.parts) - 1} holds the rest")
        if r is not None and r.thinned_at_frame is not None:
            notes.append(f"{name}.rrd thinned from frame {r.thinned_at_frame} (80 % of "
                         f"--max-recording-gb): no camera images or voxels from there, "
                         f"the mesh every {r.THIN_MESH_EVERY}th fragment")
        if r is not None and r.stopped is not None:
            at = r.stopped_at_frame
            notes.append(f"{name}.rrd stopped" + (f" at frame {at}" if at is not None
                                                      else "") + f" ({r.stopped})")
        return notes

    @property
    def enabled(self) -> bool:
        return self.rerun is not None or self.mcap is not None

    # -- what stages log

    def log_frame(self, frame: FrameMsg) -> None:
        # One JPEG encode for both sinks (Rerun's own encoder takes ~4 ms a 640x480
        # frame here, OpenCV's < 1 ms).
        jpeg = None
        if self.rerun is not None and self.rerun.image_jpeg_quality is not None:
            jpeg = encode_jpeg(frame.image, self.rerun.image_jpeg_quality)
        if self.rerun is not None:
            self.rerun.log_frame(frame, jpeg)
        if self.mcap is not None:
            same = self.rerun is not None and \
                self.rerun.image_jpeg_quality == self.mcap.image_jpeg_quality
            self.mcap.log_frame(frame, jpeg if same else None)

    def log_fbv(self, fragment: int, grid: VoxelGrid, *, frame: int | None = None,
                timestamp_s: float = 0.0) -> None:
        if self.rerun is not None:
            self.rerun.log_fbv(fragment, grid, frame=frame)
        if self.mcap is not None:
            self.mcap.log_fbv(fragment, grid, timestamp_s=timestamp_s)

    def log_voxels(self, fragment: int, name: str, coords_world: np.ndarray,
                   values: np.ndarray | None = None, class_ids: np.ndarray | None = None, *,
                   radius_m: float | None = None, frame: int | None = None,
                   timestamp_s: float = 0.0) -> None:
        """See `RerunSink.log_voxels` (coords (N, 3) float metres, values (N,), class_ids
        (N,) NYU40)."""
        if self.rerun is not None:
            self.rerun.log_voxels(fragment, name, coords_world, values, class_ids,
                                  radius_m=radius_m, frame=frame)
        if self.mcap is not None:
            self.mcap.log_voxels(fragment, name, coords_world, values, class_ids,
                                 timestamp_s=timestamp_s)

    def log_mesh(self, mesh: Mesh, fragment: int, *, frame: int | None = None,
                 timestamp_s: float = 0.0) -> None:
        if self.rerun is not None:
            self.rerun.log_mesh(mesh, fragment, frame=frame)
        if self.mcap is not None:
            self.mcap.log_mesh(mesh, fragment, timestamp_s=timestamp_s)

    def log_boxes(self, fragment: int, centers: np.ndarray, half_sizes: np.ndarray,
                  class_ids: np.ndarray | None = None, instance_ids: np.ndarray | None = None,
                  *, frame: int | None = None, timestamp_s: float = 0.0) -> None:
        if self.rerun is not None:
            self.rerun.log_boxes(fragment, centers, half_sizes, class_ids, instance_ids,
                                 frame=frame)
        if self.mcap is not None:
            self.mcap.log_boxes(fragment, centers, half_sizes, class_ids,
                                timestamp_s=timestamp_s)

    def log_id_changes(self, fragment: int, merged: list[tuple[int, int]],
                       split: list[tuple[int, int]], *, frame: int | None = None) -> None:
        # Rerun only: the MCAP has them as exact tensors (the fusion stage's
        # `id_changes/*`).
        if self.rerun is not None:
            self.rerun.log_id_changes(fragment, merged, split, frame=frame)

    def log_latency(self, stage: str, ms: float, *, frame: int | None = None,
                    fragment: int | None = None, what: str = "process_ms") -> None:
        # Timings go to Rerun only: the MCAP holds what is needed to re-run, and wall
        # clock numbers there would make two recordings of one input differ.
        if self.rerun is not None:
            self.rerun.log_latency(stage, ms, frame=frame, fragment=fragment, what=what)

    def log_tensors(self, topic: str, index: int, tensors: dict[str, np.ndarray], *,
                    timestamp_s: float = 0.0, kind: str = "fragment") -> None:
        if self.mcap is not None:
            self.mcap.log_tensors(topic, index, tensors, timestamp_s=timestamp_s, kind=kind)

    def log_message(self, stage: str, msg: Any) -> None:
        """A stage output's exact tensors on `paths.tensor_topic(stage)`."""
        if self.mcap is None or not self.record_tensors:
            return
        tensors = getattr(msg, "tensors", None)
        position = message_index(msg)
        if tensors is None or position is None:
            return
        kind, index = position
        data = tensors()
        if isinstance(msg, FrameMsg) and stage != FRAME_IMAGE_STAGE:
            # Frame images are recorded once, on the capture topic: later frame topics
            # (pose) would repeat them byte for byte (half of a run's recording). Readers
            # join them back by frame index (`pipeline.replay`).
            data = {k: v for k, v in data.items() if k != "image"}
        if self.hashes_only:
            self.mcap.log_tensors(paths.hash_topic(stage), index, data, hashes_only=True,
                                  timestamp_s=message_timestamp(msg), kind=kind)
            return
        self.mcap.log_tensors(paths.tensor_topic(stage), index, data,
                              timestamp_s=message_timestamp(msg), kind=kind)

    def log_summary(self, name: str, data: dict[str, object]) -> None:
        if self.rerun is not None:
            self.rerun.log_summary(name, data)
        if self.mcap is not None:
            self.mcap.log_summary(name, data)

    # -- the graph's observer

    def on_output(self, stage: str, msg: Any) -> None:
        self.log_message(stage, msg)

    def on_timing(self, stage: str, msg: Any, process_ms: float, wait_ms: float) -> None:
        position = message_index(msg)
        if position is None or self.rerun is None:
            return
        kind, index = position
        where = {"frame": index} if kind == "frame" else {"fragment": index}
        self.rerun.log_latency(stage, process_ms, what="process_ms", **where)
        self.rerun.log_latency(stage, wait_ms, what="wait_ms", **where)

    def on_fragment_done(self, fragment: int) -> None:
        self.flush()
        if self.rerun is None or self.rrd_part_fragments is None or self.part_error:
            return
        self._fragments_in_part += 1
        if self._fragments_in_part >= self.rrd_part_fragments:
            self._fragments_in_part = 0
            try:
                self.rerun.next_part()
            except OSError as err:
                # A full disk: the current part goes on, within the run's limits.
                self.part_error = str(err)

    # -- lifetime

    def flush(self) -> None:
        if self.mcap is not None:
            self.mcap.flush()
        if self.rerun is not None:
            self.rerun.flush()

    def close(self) -> None:
        """Finish both files (idempotent); the MCAP index and footer are written here."""
        try:
            if self.mcap is not None:
                self.mcap.close()
        finally:
            if self.rerun is not None:
                self.rerun.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
