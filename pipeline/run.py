"""`eprecon run`: the whole streaming pipeline on one input (`pipeline.demo` runs it on a
generated room).

    summary = run(RunConfig("walk.mp4", "out/walk", poses="poses.txt"))

The graph is capture -> pose -> keyframes -> depth_prior -> recon -> panoptic -> fusion,
one thread per stage (or all in order in the calling thread with `sync=True`; the outputs
are the same). Every stage records to `recording.rrd` / `recording.mcap` unless turned off.

Outputs in the output folder (`eprecon.eval` reads the first two):
- `mesh.ply`: the scene mesh, world frame of the poses, metres, vertex `label` (NYU40)
  and `instance`; `instances.json`: `[{"id", "label", "score"}]`;
- `scannet/`: the ScanNet benchmark export (`eprecon.eval.scannet_export`), written when
  the input is a ScanNet-layout folder with its `_vh_clean_2` mesh and its own poses
  (the format labels *that* mesh's vertices, so nothing else can be exported);
- `poses.txt`: one line per posed frame: the frame's index in the stream (the recording's
  `frame` timeline), then its camera-to-world 4x4, 16 numbers, row-major;
- `recording.rrd` (a long run's in parts: `recording.part1.rrd`, ...; `Recorder`),
  `recording.mcap`;
- `summary.json`: counts (frames, keyframes, fragments, skipped_frames), how the poses
  were got (pose_source, scale), wall_s, keyframes_per_s, peak_rss_mb (and the .rrd
  writer process's, rrd_writer_peak_rss_mb), and per stage
  the p50 / p95 / max of its per-message process times (`stages`).

Nothing already in the folder is damaged by a failed run: inputs, poses and weights are
checked before anything is written; outputs are written into a staging folder inside the
output folder and moved into place (`os.replace`, atomic per file) only when the run has
finished; the recordings are written as `recording.partial.*` and renamed at the end, so
a failed or killed run leaves its partial recording beside the last good one. Ctrl-C
drains the graph (the fragment in flight finishes) and then writes the scene so far.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import secrets
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eprecon.data.frames import DataError
from eprecon.fusion.scene import SceneConfig
from eprecon.geometry.mvs import MvsConfig
from eprecon.machine import cpu_kernels
from pipeline.calibrate import check_focal
from pipeline.diskspace import DiskSpaceError, check_free_space, recording_limits
from pipeline.gate import StageGate
from pipeline.graph import Graph, StageError, Timings
from pipeline.memory import limit_heap_arenas, peak_rss_mb, purge_rerun_heap_promptly
from pipeline.observer import FragmentProgress, RunObserver
from pipeline.outlock import FolderBusy, OutputLock
from pipeline.outputs import file_sha256, move_into_place, poses_text, scannet_export, write_synced
from pipeline.record.paths import part_path, recording_parts
from pipeline.trace import FragmentTrace

log = logging.getLogger(__name__)

# The shipped weights, relative to the repository root (the parent of `pipeline/`).
SHIPPED_CHECKPOINT = Path("weights") / "eprecon_cpu.safetensors"
RECORDING_NAME = "recording"
_PARTIAL = f"{RECORDING_NAME}.partial"


def repo_root() -> Path:
    """The folder holding the `pipeline` package (the repository root of a checkout)."""
    return Path(__file__).resolve().parent.parent


def shipped_checkpoint() -> Path:
    """Where the shipped weights live: `weights/eprecon_cpu.safetensors` in the repo."""
    return repo_root() / SHIPPED_CHECKPOINT


class RunError(Exception):
    """A run that could not be done or did not finish. `str()` is one line.

    Attributes:
        kind: "input" (bad input, weights or output folder: nothing was written) or
            "stage" (a stage raised while running).
    """

    def __init__(self, message: str, kind: str = "input") -> None:
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class RunConfig:
    """One `eprecon run`.

    Attributes:
        input: a video file, a dataset folder (any supported layout) or an MCAP
            recording of ours.
        out_dir: the output folder (created).
        poses: a pose file or folder (any format `load_poses` reads); None: the input's
            own poses, else structure from motion.
        intrinsics: for inputs without their own: a 3x3 / 4x4 matrix file or
            "fx,fy,cx,cy".
        checkpoint: the weights; None: the shipped ones (`shipped_checkpoint()`).
        camera_height_m: SfM only: the cameras' median height above the floor.
        sfm_log: SfM only: let pycolmap's own log lines through (stderr).
        scale: metres per unit of the poses (`--scale`); for SfM it replaces the height.
        sync: run every stage in order in this thread.
        threads: torch intra-op threads during the run (None: leave as is); threaded,
            each stage thread gets half of them.
        rrd, mcap: write the Rerun / MCAP recording.
        record: what the MCAP holds (`mcap_sink.RECORD_LEVELS`): "full", every stage's
            exact tensors (what `eprecon replay` and `diff` read); "review", what a person
            looks at (images, poses, voxels, meshes, boxes) with the tensors as hashes.
        bf16: run the network under bfloat16 autocast.
        sensor_depth: RGB-D: read the input's depth images and give them to the network's
            depth cue (`FragmentInput.depth_m`); needs a dataset with depth images and its
            own (or given) metric poses. False: monocular, whatever the input holds.
        mvs: monocular input: each keyframe's depth from a plane sweep over its
            neighbouring frames (`eprecon.geometry.mvs`, `KeyframeStage`), given to the
            network as measured depth (`--no-mvs`: the network's own depth cue alone).
            Not used with `sensor_depth`.
        cue_tta: the cue network's test-time augmentation as the checkpoint's config
            sets it (`MonoConfig.test_scales` / `test_flip`); False (`--no-cue-tta`): each
            view once (faster, lower mIoU).
        check_focal: with metric poses and monocular depth, check the focal length
            against the first frames' photo-consistency and use the better one
            (`pipeline.calibrate`; False: the intrinsics as given).
        overlap_model: let the model stages compute at the same time (threaded mode);
            by default they share one gate and take turns (the fusion runs beside them
            either way).
        device: torch device of the network ("cpu", "cuda").
        queue_size: capacity of the queues between stages.
        progress: progress bars on stderr; None: when stderr is a terminal.
        max_frames: read at most this many frames.
        max_image_side_px: larger frames are resized to this longer side as read
            (`CaptureStage`); None: frames as read.
        max_recording_gb: the recording (MCAP and .rrd) stays within this many GB
            (`recording_limits`; `McapSink`, `RerunSink`:
            thinned to what a person reviews from 80 % of it, stopped at it); None: no
            limit.
        rrd_part_fragments: fragments per part of the .rrd (`recording.rrd`, then
            `recording.part1.rrd`, ...: `pipeline.record.tee.Recorder`); 0: one file;
            None: the recorder's default (`RRD_PART_FRAGMENTS`).
        handle_sigint: Ctrl-C drains the graph (main thread only).
        on_fragment: called after each fragment is fused, with its `FragmentProgress`
            (for long-run monitoring; from the graph's thread, so keep it short).
        torch_profile: also write `trace.json`, a Chrome trace (torch.profiler) of one
            fragment (the second, else the only one) through the model stages, re-run
            after the graph (`pipeline.trace.FragmentTrace`).
        bound_heap: keep the heap from growing with the walk (`pipeline.memory`: at most
            2 malloc arenas from the run's start on, process-wide, and the free heap given
            back after every fragment, glibc only; Rerun's allocator told to give pages
            back at once, where rerun is not imported yet).
    """

    input: str | Path
    out_dir: str | Path
    poses: str | Path | None = None
    intrinsics: str | None = None
    checkpoint: str | Path | None = None
    camera_height_m: float = 1.5
    sfm_log: bool = False
    scale: float | None = None
    sync: bool = False
    threads: int | None = None
    rrd: bool = True
    mcap: bool = True
    record: str = "review"
    bf16: bool = False
    sensor_depth: bool = False
    mvs: bool = True
    cue_tta: bool = True
    overlap_model: bool = False
    check_focal: bool = True
    device: str = "cpu"
    queue_size: int = 4
    progress: bool | None = None
    max_frames: int | None = None
    max_image_side_px: int | None = 1280
    max_recording_gb: float | None = None
    rrd_part_fragments: int | None = None
    handle_sigint: bool = True
    torch_profile: bool = False
    on_fragment: Callable[[FragmentProgress], None] | None = None
    bound_heap: bool = True


@dataclass
class RunSummary:
    """What a run did.

    Attributes:
        out_dir: the output folder.
        files: output name -> path of what was written.
        summary: the contents of summary.json.
        interrupted: drained by Ctrl-C before the input's end (the outputs hold the scene
            so far).
        warnings: one line each (skipped frames, guessed intrinsics, ...).
    """

    out_dir: Path
    files: dict[str, Path]
    summary: dict[str, Any]
    interrupted: bool
    warnings: list[str] = field(default_factory=list)


# --------------------------------------------------------------------------- helpers


def stage_percentiles(timings: Timings) -> dict[str, dict[str, float]]:
    """Per stage: calls, p50 / p95 / max / mean of the per-message process ms, total s,
    mean input wait ms (from the per-call lists `Timings` keeps) and its end-of-stream
    `finish` s."""
    out: dict[str, dict[str, float]] = {}
    for t in timings:
        ms = np.asarray(t.process_ms, dtype=np.float64)
        if ms.size:
            p50, p95 = (float(v) for v in np.percentile(ms, [50, 95]))
        else:
            p50 = p95 = 0.0
        out[t.name] = {"calls": t.calls, "p50_ms": round(p50, 3), "p95_ms": round(p95, 3),
                       "max_ms": round(t.max_ms, 3), "mean_ms": round(t.mean_ms, 3),
                       "total_s": round(t.total_ms / 1000.0, 3),
                       "mean_wait_ms": round(t.mean_wait_ms, 3),
                       "finish_s": round(t.finish_ms / 1000.0, 3)}
    return out


# The readers (cv2), the model and the evaluation (scipy), the recorder (mcap, rerun) and
# the stages are imported where they run: `eprecon info` and the CLI's error handling
# import this module for `shipped_checkpoint` and `RunError`.
def _check_pose_numbers(path: Path) -> None:
    """A NaN in a pose text file is corruption, not ScanNet's -inf "no pose" mark: refuse
    it (the pose readers leave such a frame unposed, silently)."""
    if not path.is_file():
        return
    from eprecon.data.readers.common import read_numbers

    try:
        rows = read_numbers(path)
    except DataError:
        return  # not a plain text file of numbers: the pose reader reports it
    for line, values in rows:
        if any(math.isnan(v) for v in values):
            raise DataError(path, "a pose holds NaN (mark a frame without a pose with "
                                  "-inf, as ScanNet does)", line=line)


def _latency_figures(seconds: list[float]) -> dict[str, float] | None:
    """p50 / p90 / max of the fragments' update latencies, seconds; None for none."""
    if not seconds:
        return None
    v = np.sort(np.asarray(seconds, dtype=np.float64))
    return {"p50": round(float(np.percentile(v, 50)), 3),
            "p90": round(float(np.percentile(v, 90)), 3), "max": round(float(v[-1]), 3)}


def _intrinsics_origin(config: RunConfig, capture: Any, focal: Any) -> dict:
    """How the run got its camera (`capture`: its `CaptureStage`): where the intrinsics
    came from, and the focal check."""
    k = capture.intrinsics
    if config.intrinsics is not None:
        origin = "given (--intrinsics)"
    elif capture.intrinsics_guessed:
        origin = (f"guessed ({k.hfov_deg:.0f} deg horizontal field of view)" if k is not None
                  else "guessed")
    elif capture.kind == "mcap":
        origin = "the recording's"
    else:
        origin = f"the {capture.kind} input's own"
    if focal is not None and focal.estimate.used:
        origin += f"; focal length self-calibrated (x{focal.estimate.scale:.3f})"
    out: dict[str, Any] = {"from": origin}
    if k is not None:
        out.update(fx=round(k.fx, 2), fy=round(k.fy, 2), cx=round(k.cx, 2), cy=round(k.cy, 2),
                   width=k.width, height=k.height)
    return out


def _check_intrinsics_text(spec: str) -> None:
    """"fx,fy,cx,cy" given on the command line: four finite numbers, positive focals."""
    if Path(spec).exists():
        return
    try:
        values = [float(v) for v in spec.replace(",", " ").split()]
    except ValueError:
        # Not numbers: most likely a file name with a typo in it.
        what = "no such file" if os.sep in spec or Path(spec).suffix else "not a file"
        raise RunError(f"--intrinsics {spec!r}: {what}; expected a matrix file or "
                       "'fx,fy,cx,cy'") from None
    if len(values) != 4:
        raise RunError(f"--intrinsics {spec!r}: expected a matrix file or 'fx,fy,cx,cy' "
                       f"(4 numbers), got {len(values)} numbers")
    if not all(math.isfinite(v) for v in values):
        raise RunError(f"--intrinsics {spec!r}: values must be finite")
    if values[0] <= 0 or values[1] <= 0:
        raise RunError(f"--intrinsics {spec!r}: focal lengths must be positive, got "
                       f"fx={values[0]:g}, fy={values[1]:g}")


def check_out_dir(out: Path) -> None:
    """Before anything is read: the output folder is a folder or can be made one."""
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {out}: exists and is not a folder")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise RunError(f"--out {out}: cannot be created ({parent} is not a folder)")


def _prepare_out_dir(out: Path) -> Path:
    """Create the output folder and a staging folder in it; a one-line error when the
    folder cannot be written."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        staging = out / f".eprecon-run-{os.getpid()}-{secrets.token_hex(4)}"
        staging.mkdir()
        probe = staging / "probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise RunError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    return staging


def _load_net(config: RunConfig) -> tuple[Any, Path]:
    from eprecon.inference import load_model
    from eprecon.model.checkpoint import CheckpointError

    if config.checkpoint is None:
        path = shipped_checkpoint()
        if not path.is_file():
            raise RunError(f"{path}: the shipped weights are not available yet (not "
                           f"trained or not installed); pass --checkpoint FILE")
    else:
        path = Path(config.checkpoint)
    try:
        net = load_model(path, config.device, cue_tta=config.cue_tta)
    except CheckpointError as err:
        raise RunError(str(err)) from None
    return net, path


# --------------------------------------------------------------------------- run


def run(config: RunConfig) -> RunSummary:
    """Run the pipeline on one input and write its outputs (see the module docstring).

    One run at a time per output folder (`pipeline.outlock`): a second is refused while
    the first runs; a lock left by a run that was killed is taken over with a warning.

    Raises:
        RunError: bad input, weights or output folder (nothing written), another run
            writing to the folder, a stage that raised (the outputs are left as they
            were; the partial recording is kept as `recording.partial.*`), or an input
            without a single fragment.
        KeyboardInterrupt: a second Ctrl-C (nothing written but the partial recording).
    """
    out = Path(config.out_dir)
    check_out_dir(out)
    created = not out.exists()
    lock = OutputLock(out)
    try:
        lock.acquire()
    except FolderBusy as err:
        raise RunError(f"--out {err}") from None
    except OSError as err:
        raise RunError(f"--out {out}: cannot write there ({err.strerror or err})") from None
    try:
        result = _run(config)
        if lock.stale:
            result.warnings.insert(0, lock.stale)
        return result
    finally:
        lock.release()
        if created:
            # A run that wrote nothing leaves no folder behind (bad input).
            with contextlib.suppress(OSError):
                out.rmdir()


def _lane_threads(threads: int) -> int:
    """Torch threads of each stage thread in threaded mode: half of the run's, as two
    lanes compute at once (docs/findings.md, Speed: two OpenMP teams of every core each
    spin against each other)."""
    return max(1, int(threads) // 2)


def _run(config: RunConfig) -> RunSummary:
    from eprecon.eval.evaluate import save_prediction
    from pipeline.record.mcap_sink import RECORD_LEVELS
    from pipeline.record.tee import Recorder
    from pipeline.stages.capture import CaptureStage
    from pipeline.stages.fusion import FusionStage
    from pipeline.stages.keyframes import KeyframeStage
    from pipeline.stages.model import model_stages
    from pipeline.stages.pose import SfmPoseStage, make_pose_stage
    from pipeline.stages.sfm import SfmConfig

    if config.record not in RECORD_LEVELS:
        raise ValueError(f"record must be one of {RECORD_LEVELS}, got {config.record!r}")
    if config.bound_heap:
        # Before the model and the stage threads allocate: arenas are made on demand.
        limit_heap_arenas(2)
        purge_rerun_heap_promptly()
    t_start = time.perf_counter()
    out = Path(config.out_dir)
    check_out_dir(out)
    if config.intrinsics is not None:
        _check_intrinsics_text(str(config.intrinsics))
    try:
        if config.poses is not None:
            _check_pose_numbers(Path(config.poses))
        capture = CaptureStage(config.input, intrinsics=config.intrinsics,
                               max_frames=config.max_frames,
                               load_depth=config.sensor_depth,
                               max_image_side_px=config.max_image_side_px)
        pose = make_pose_stage(capture, poses=config.poses, scale=config.scale,
                               camera_height_m=config.camera_height_m,
                               sfm_config=SfmConfig(quiet=not config.sfm_log))
        if config.sensor_depth and isinstance(pose, SfmPoseStage):
            # Structure-from-motion poses have a guessed scale, the sensor a metric one.
            raise DataError(config.input, "--sensor-depth needs the input's own poses or "
                                          "--poses (metric); this input would get "
                                          "structure-from-motion poses")
    except DataError as err:
        raise RunError(str(err)) from None
    net, checkpoint = _load_net(config)
    mc = net.config
    mvs = MvsConfig() if config.mvs and not config.sensor_depth else None
    focal = None
    if mvs is not None and config.check_focal:
        try:
            focal = check_focal(config.input, intrinsics=config.intrinsics,
                                poses=config.poses, scale=config.scale, mvs=mvs,
                                workers=int(config.threads or torch.get_num_threads()))
        except DataError as err:
            raise RunError(str(err)) from None
        if focal is not None and focal.estimate.used:
            capture.focal_scale = focal.estimate.scale
    # Threaded, three lanes compute at once: the model stages, taking turns on one gate,
    # the fusion of the fragment before, and the plane sweeps in the keyframe stage's
    # thread, each at `_lane_threads`. Measured 2026-12-25 (AMD EPYC, 2 cores, the shared
    # real kitchen, alternating runs): with the fusion on the model stages' gate as well
    # the graph took 9.3-11.3 s, off it 7.6-8.0 s, the same outputs.
    gate = None if config.overlap_model else StageGate()
    # The FBV floor and the scene's floor rule need +z up.
    z_up = bool(getattr(pose, "z_up", False))
    keyframes = KeyframeStage(max_depth_m=mc.max_depth_m, voxel_size_m=mc.voxel_size_m,
                              dims=tuple(mc.fbv_dims),
                              fbv_z_min_m=-0.2 if z_up else None,
                              mvs=mvs)
    fusion = FusionStage(SceneConfig.for_poses(mc.voxel_size_m, z_up), refiner=net.refiner)

    frames = capture.frames_listed
    if frames is not None and config.max_frames is not None:
        frames = min(frames, config.max_frames)
    max_bytes = None if config.max_recording_gb is None else config.max_recording_gb * 1e9
    max_mcap, max_rrd = recording_limits(max_bytes, config.rrd, config.mcap,
                                         config.record)
    try:
        check_free_space(out, frames, config.rrd, config.mcap, max_bytes, config.record)
    except DiskSpaceError as err:
        raise RunError(str(err)) from None
    staging = _prepare_out_dir(out)
    try:
        # A killed run's parts would read as this run's.
        _rrd_parts_removed(out, _PARTIAL, 1)
        parts = {} if config.rrd_part_fragments is None else {
            "rrd_part_fragments": config.rrd_part_fragments or None}
        recorder = (Recorder.open(out, rrd=config.rrd, mcap=config.mcap, name=_PARTIAL,
                                  max_mcap_bytes=max_mcap, max_rrd_bytes=max_rrd,
                                  level=config.record, **parts)
                    if config.rrd or config.mcap else Recorder())
    except OSError as err:
        shutil.rmtree(staging, ignore_errors=True)
        raise RunError(f"--out {out}: cannot write the recording ({err})") from None
    # Stages were built before the recorder so that bad input fails before anything is
    # written; they log through their `recorder` attribute.
    capture.recorder = pose.recorder = keyframes.recorder = fusion.recorder = recorder
    models = model_stages(net, bf16=config.bf16, recorder=recorder,
                          serialize=not config.overlap_model, gate=gate)
    stages = [capture, pose, keyframes, *models, fusion]
    if gate is not None:
        # The model stages are the run's bottleneck: windows queued before them only
        # wait (a 2.5 s fragment each on the 2-core EPYC), so one waiting input is enough.
        for stage in (*models, fusion):
            stage.input_queue_size = 1

    progress = sys.stderr.isatty() if config.progress is None else config.progress
    trace = None
    if config.torch_profile:
        trace = FragmentTrace()
    observer = RunObserver(recorder, progress, capture.frames_listed, trace,
                            config.on_fragment, bound_heap=config.bound_heap)
    threads_before = torch.get_num_threads()
    if config.threads is not None:
        torch.set_num_threads(int(config.threads))
    threads_used = torch.get_num_threads()
    stage_threads = None if config.sync else _lane_threads(threads_used)
    for stage in stages:
        stage.threads = stage_threads
    # The recording says how it was made, so that a replay needs nothing beside it.
    recorder.log_summary("run_config", {
        "checkpoint": str(checkpoint), "checkpoint_sha256": file_sha256(checkpoint),
        "model": mc.name, "threads": threads_used, "bf16": bool(config.bf16),
        "sensor_depth": bool(config.sensor_depth),
        "mvs": json.dumps(None if mvs is None else dataclasses.asdict(mvs)),
        "torch": torch.__version__, "input": str(config.input),
        # Only when off, so that recordings of default runs stay as they were.
        **({} if config.cue_tta else {"cue_tta": "false"}),
        **({} if config.record == "full" else {"record": config.record})})
    graph = Graph(stages, queue_size=config.queue_size, observer=observer,
                  keep_outputs=False)
    t_graph = time.perf_counter()
    try:
        result = graph.run(sync=config.sync, handle_sigint=config.handle_sigint)
    except StageError as err:
        shutil.rmtree(staging, ignore_errors=True)
        raise RunError(str(err), kind="stage") from err
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    finally:
        graph_s = time.perf_counter() - t_graph
        observer.close()
        torch.set_num_threads(threads_before)
        recorder.close()

    cap_summary = capture.summary()
    pose_summary = pose.summary()
    scene = fusion.result()
    if scene.fragments == 0:
        shutil.rmtree(staging, ignore_errors=True)
        if result.interrupted:
            raise KeyboardInterrupt
        raise RunError(
            f"{config.input}: nothing to reconstruct: {cap_summary.frames_read} frames "
            f"read, {pose_summary.posed} with a pose, {len(keyframes.keyframe_indices)} "
            f"keyframes (a fragment needs {keyframes.min_fragment_size})")

    warnings = []
    if cap_summary.frames_skipped:
        why = ", ".join(f"{n} {r}" for r, n in sorted(cap_summary.skipped.items()))
        warnings.append(f"{config.input}: skipped {cap_summary.frames_skipped} unreadable "
                        f"frame(s) ({why})")
    unposed = sum(pose_summary.unposed.values())
    if unposed:
        warnings.append(f"{unposed} frame(s) without a pose were left out ("
                        + ", ".join(f"{n} {r}" for r, n in sorted(
                            pose_summary.unposed.items())) + ")")
    warnings += [f"{config.input}: {n}" for n in cap_summary.notes]
    if focal is not None and focal.estimate.used:
        warnings.append(f"{config.input}: {focal.describe()}")
    if result.interrupted:
        warnings.append(f"interrupted: the outputs hold the first {scene.fragments} "
                        f"fragment(s)")
    recording_notes = recorder.limit_notes(RECORDING_NAME)
    warnings += recording_notes

    # -- outputs, staged then moved into place
    try:
        save_prediction(staging, scene.mesh, scene.instances)
        write_synced(staging / "poses.txt", poses_text(observer.poses))
        names = ["mesh.ply", "instances.json", "poses.txt"]
        exported = None
        if capture.kind == "scannet" and pose_summary.method == "dataset":
            exported = scannet_export(staging, Path(config.input), scene.mesh,
                                       scene.instances)
            if exported is not None:
                names.append("scannet")
        kf = len(keyframes.keyframe_indices)
        wall_s = time.perf_counter() - t_start
        summary = {
            "input": str(config.input),
            "input_kind": capture.kind,
            "out": str(out),
            "checkpoint": str(checkpoint),
            "model": mc.name,
            "frames": cap_summary.frames_read,
            "posed_frames": pose_summary.posed,
            "keyframes": kf,
            "fragments": scene.fragments,
            "skipped_frames": cap_summary.frames_skipped,
            "skipped": dict(cap_summary.skipped),
            "pose_source": pose_summary.method,
            "pose": pose_summary.as_dict(),
            "scale": pose_summary.scale,
            "scale_from": pose_summary.scale_from,
            "interrupted": result.interrupted,
            "wall_s": round(wall_s, 3),
            "graph_s": round(graph_s, 3),
            "keyframes_per_s": round(kf / wall_s, 3) if wall_s > 0 else 0.0,
            "peak_rss_mb": round(peak_rss_mb(), 1),
            # The .rrd's writer processes' (the largest of its parts'), beside the run's.
            "rrd_writer_peak_rss_mb": None if recorder.rerun is None or
            recorder.rerun.writer_peak_rss_mb is None else
            round(recorder.rerun.writer_peak_rss_mb, 1),
            "stages": stage_percentiles(result.timings),
            # The stages' end-of-stream work (the last step of the last keyframes' plane
            # sweeps, and the final mesh): what the end of the input adds to the run.
            "end_of_input_s": round(sum(t.finish_ms for t in result.timings) / 1000.0, 3),
            "queue_high_water": result.queue_high_water,
            "update_latency_s": _latency_figures(observer.update_latency_s),
            "mesh": {"vertices": scene.mesh.num_vertices, "faces": scene.mesh.num_faces},
            "instances": len(scene.instances),
            "scene_voxels": scene.scene.num_voxels,
            "scannet_export": "scannet" if exported is not None else None,
            "mode": "sync" if config.sync else "threaded",
            "model_stages": "overlapping" if config.overlap_model else "one at a time",
            "threads": threads_used,
            "stage_threads": stage_threads,
            "cpu_kernels": cpu_kernels(),
            "bf16": config.bf16,
            "sensor_depth": config.sensor_depth,
            "mvs": mvs is not None,
            "focal_check": None if focal is None else focal.as_dict(),
            "intrinsics": _intrinsics_origin(config, capture, focal),
            "cue_tta": config.cue_tta,
            "device": config.device,
            "notes": list(cap_summary.notes) + list(pose_summary.notes) + recording_notes,
            "max_recording_gb": config.max_recording_gb,
            "record": config.record if config.mcap else "off",
            "rrd_parts": [] if recorder.rerun is None else [
                p.name.replace(_PARTIAL, RECORDING_NAME, 1) for p in recorder.rerun.parts],
        }
        write_synced(staging / "summary.json", json.dumps(summary, indent=1) + "\n")
        names.append("summary.json")
        # After the summary: the traced re-run is not part of the run's timings.
        if trace is not None and trace.write(net, staging / "trace.json", bf16=config.bf16,
                                             threads=threads_used) is not None:
            names.append("trace.json")
        files = move_into_place(staging, out, names)
    except OSError as err:
        raise RunError(f"--out {out}: cannot write the outputs ({err})") from None
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    if config.mcap and (out / f"{_PARTIAL}.mcap").is_file():
        final = out / f"{RECORDING_NAME}.mcap"
        os.replace(out / f"{_PARTIAL}.mcap", final)
        files[final.name] = final
    if config.rrd:
        files.update(_rrd_into_place(out))
    return RunSummary(out, files, summary, result.interrupted, warnings)


def _rrd_parts_removed(out: Path, name: str, start: int) -> None:
    """Remove the parts `start`, `start` + 1, ... of `out/<name>.rrd` (an earlier run's)."""
    part = start
    while part_path(out / f"{name}.rrd", part).is_file():
        part_path(out / f"{name}.rrd", part).unlink()
        part += 1


def _rrd_into_place(out: Path) -> dict[str, Path]:
    """Rename the staged .rrd parts to their final names, part 0 last (it names the
    recording, so it replaces the last good one only once its parts are in place), and
    remove the parts of an earlier run's recording beyond this one's."""
    staged = recording_parts(out / f"{_PARTIAL}.rrd")
    if not staged:
        return {}
    finals = [part_path(out / f"{RECORDING_NAME}.rrd", k) for k in range(len(staged))]
    for src, dst in list(zip(staged, finals))[::-1]:
        os.replace(src, dst)
    _rrd_parts_removed(out, RECORDING_NAME, len(staged))
    return {p.name: p for p in finals}
