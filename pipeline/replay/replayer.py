"""`eprecon replay`: every recorded stage re-run on its recorded inputs and compared.

Each stage is isolated (it reads what the recording says its input was, not what the
replay of the stage before made), so the first stage that differs is where a change
took effect:
    pose         the capture topic -> the pose topic (a dataset's own poses only: a pose
                 file or SfM is not in the recording)
    keyframes    the pose topic, frame by frame -> each fragment's keyframe window
    depth_prior  the keyframe window -> backbone features, prior voxels and logits
    recon        the depth prior's tensors + the GRU state the fragment read
                 (`state_in/*`) -> every level
    panoptic     the depth prior's and the reconstruction's tensors -> fine level, labels
    fusion       the panoptic outputs in fragment order (the scene is rebuilt as it went)
                 -> the scene delta, the instance table and the mesh on `/scene/mesh`

Determinism. The same inputs, weights and torch thread count give bit-identical outputs
(checked by the tests: two runs diff equal, a replay of the golden passes at atol 0). The
thread count matters for one kernel family: dense convolutions (the backbone's conv2d,
oneDNN) split their reductions by thread count, so at another count the backbone
features differ by ~1e-6 (7e-7 max-abs on the tiny test scene at 1 vs 2 threads) and
everything after them by as much (TSDF ~4e-7); the pure-PyTorch sparse convolutions are
thread-count independent. The CPU's vector instructions choose those kernels too (the
golden recording's backbone features differ by up to 2.6e-6 between AVX2 and AVX-512
machines). Replay therefore runs at the recorded thread count (`summary.json` beside the
recording) unless `--threads` says otherwise, and says when the recording was made on
another CPU (its `cpu_kernels`); to replay at another count or on another CPU, give
`--atol 1e-4` (floats), knowing that a voxel whose occupancy sits on the threshold could
still flip.

Defaults read from the run's `summary.json` beside the recording (when there is one):
its `checkpoint` (a relative path is taken relative to that folder, then to the current
folder) and the threads its stages computed with (`stage_threads` of a threaded run, else
`threads`); else the shipped weights and torch's current thread count.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eprecon.data.readers import z_up_from_axis
from eprecon.fusion.mesh import scene_mesh
from eprecon.fusion.scene import SceneConfig
from eprecon.geometry.mvs import MvsConfig
from eprecon.geometry.volume import VoxelGrid
from eprecon.machine import cpu_kernels
from eprecon.model.types import LevelOutput, PanopticOutput
from pipeline.messages import DepthPriorMsg, FrameMsg, KeyframeWindowMsg, PanopticMsg, VolumeMsg
from pipeline.replay.compare import (
    BF16_SUFFIX,
    EXACT,
    MeshData,
    Report,
    RowDiff,
    Tolerance,
    compare_mesh,
    compare_row,
    frame_row,
)
from pipeline.replay.recording import (
    REPLAY_STAGES,
    Recording,
    ReplayError,
    first_line,
    run_facts,
)
from pipeline.run import shipped_checkpoint


# The model (`eprecon.inference`) and the stages (`pipeline.stages`, which pull in scipy)
# are imported where a stage is re-run: `eprecon diff` imports `pipeline.replay` without
# re-running any.
def _load_net(checkpoint: Path, device: str, cue_tta: bool = True) -> Any:
    from eprecon.inference import load_model
    from eprecon.model.checkpoint import CheckpointError

    try:
        return load_model(checkpoint, device, cue_tta=cue_tta)
    except CheckpointError as err:
        raise ReplayError(str(err)) from None


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[int]:
    before = torch.get_num_threads()
    if n is not None:
        torch.set_num_threads(int(n))
    try:
        yield torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


@dataclass(frozen=True)
class ReplayConfig:
    """One `eprecon replay`.

    Attributes:
        recording: the MCAP recording.
        stages: which of `REPLAY_STAGES` to re-run (None: every recorded one).
        checkpoint: the weights; None: the run's (summary.json), else the shipped ones.
        tolerance: see `Tolerance` (default: bit-identical).
        threads: torch threads; None: the run's (summary.json), else torch's current.
        device: torch device of the network.
    """

    recording: str | Path
    stages: tuple[str, ...] | None = None
    checkpoint: str | Path | None = None
    tolerance: Tolerance = EXACT
    threads: int | None = None
    device: str = "cpu"


@dataclass
class _Replayer:
    """The state one replay shares between its stages."""

    rec: Recording
    net: Any
    bf16: bool
    tol: Tolerance

    def call(self, prepare: Callable[[], Any], run: Callable[[Any], Any]
             ) -> tuple[Any, float, str]:
        """(result, ms, error line) of `run(prepare())`, timing `run` only: `prepare`
        rebuilds the stage's input from the recording (and, for recon, its state)."""
        try:
            arg = prepare()
        except Exception as e:  # a recording without the tensors this code expects
            return None, 0.0, (f"cannot rebuild its recorded input: {type(e).__name__}: "
                               f"{first_line(e)}")
        t0 = time.perf_counter()
        try:
            out, err = run(arg), ""
        except Exception as e:  # the current code failing on a recorded input
            out, err = None, f"raised {type(e).__name__}: {first_line(e)}"
        return out, (time.perf_counter() - t0) * 1000.0, err


def parse_stages(text: str | None) -> tuple[str, ...] | None:
    """"recon,panoptic" -> ("recon", "panoptic"); ReplayError naming the choices."""
    if text is None or not text.strip():
        return None
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in REPLAY_STAGES]
    if bad:
        raise ReplayError(f"--stages: unknown stage {bad[0]!r}; choose from "
                          f"{', '.join(REPLAY_STAGES)}")
    return names


def replay(config: ReplayConfig) -> Report:
    """Re-run every recorded stage on its recorded inputs and compare (module docstring).

    Raises:
        ReplayError: a missing / corrupt / foreign recording, or unusable weights.
    """
    rec = Recording(config.recording)
    facts = run_facts(rec.path)
    if config.checkpoint is not None:
        checkpoint = Path(config.checkpoint)
        source = "--checkpoint"
    elif facts.checkpoint is not None:
        checkpoint, source = facts.checkpoint, f"the run's ({facts.summary_path})"
    else:
        checkpoint, source = shipped_checkpoint(), "the shipped weights"
        if not checkpoint.is_file():
            named = f" (its summary names {facts.checkpoint_named}, not found)" \
                if facts.checkpoint_named else ""
            raise ReplayError(f"{rec.path}: no weights to replay with{named}: the shipped "
                              f"{checkpoint} is not there either; pass --checkpoint FILE")
    # A run with `--no-cue-tta` says so in its run_config (runs with the default do not).
    cue_tta = rec.metadata.get("run_config", {}).get("cue_tta") != "false"
    net = _load_net(checkpoint, config.device, cue_tta)
    if facts.model is not None and net.config.name != facts.model:
        raise ReplayError(f"{checkpoint}: a {net.config.name!r} model, but {rec.path} was "
                          f"recorded with a {facts.model!r} model")
    wanted = config.stages or REPLAY_STAGES
    notes = [] if rec.complete else ["the recording is incomplete (a killed run): "
                                     "replaying what it holds"]
    threads = config.threads if config.threads is not None else facts.threads
    with _torch_threads(threads) as threads_used:
        # bfloat16 autocast shows in the recording: its tensors are stored as bits.
        bf16 = False
        if "depth_prior" in rec.stages:
            records = rec.iter_stage("depth_prior")
            first = next(records, None)
            records.close()
            bf16 = first is not None and any(n.endswith(BF16_SUFFIX) for n in first.tensors)
        r = _Replayer(rec, net, bf16, config.tolerance)
        rows: list[RowDiff] = []
        for stage in REPLAY_STAGES:
            if stage not in wanted:
                continue
            if stage not in rec.stages:
                notes.append(f"stage {stage!r} is not in the recording")
                continue
            rows += _REPLAY[stage](r)
    if facts.threads is not None and threads_used != facts.threads:
        notes.append(f"replayed at {threads_used} threads, recorded at {facts.threads}: "
                     f"dense-convolution outputs may differ by ~1e-6 (see --atol)")
    cpu = cpu_kernels()
    if facts.cpu_kernels is not None and cpu != facts.cpu_kernels:
        notes.append(f"replayed on {cpu!r}, recorded on {facts.cpu_kernels!r}: "
                     f"dense-convolution outputs may differ by ~1e-6 (see --atol)")
    settings = {"checkpoint": str(checkpoint), "checkpoint_from": source,
                "model": net.config.name, "threads": threads_used,
                "recorded_threads": facts.threads, "cpu_kernels": cpu,
                "recorded_cpu_kernels": facts.cpu_kernels,
                "bf16": bf16, "device": config.device,
                "atol": config.tolerance.atol, "rtol": config.tolerance.rtol,
                "stages": list(wanted)}
    return Report("replay", str(rec.path), str(checkpoint), settings, rows, notes)


def _replay_pose(r: _Replayer) -> list[RowDiff]:
    from pipeline.stages.pose import GivenPoseStage

    meta = r.rec.metadata
    method = meta.get("pose", {}).get("method")
    if method != "dataset" or "capture" not in r.rec.stages:
        why = f"poses from {method or 'an unknown source'}" if method != "dataset" \
            else "no capture topic"
        return [RowDiff("pose", "frames", skipped=True,
                        note=f"not re-run: {why} (only a dataset's own poses are in the "
                             f"recording)")]
    up_axis = meta.get("capture", {}).get("up_axis", "unknown")
    try:
        scale = float(meta.get("pose", {}).get("scale", "1"))
    except ValueError:
        scale = 1.0
    stage = GivenPoseStage(None, up_from_world=z_up_from_axis(up_axis), scale=scale)

    def pairs() -> Iterator[tuple[int, dict, dict | None, float, str]]:
        recorded = r.rec.iter_stage("pose")
        for cap in r.rec.iter_stage("capture"):
            ref = next(recorded, None)
            if ref is None:
                return
            out, ms, err = r.call(
                lambda c=cap: FrameMsg.from_tensors(c.index, c.timestamp_s, c.tensors),
                stage.process)
            got = out[0].tensors() if out else None
            if got is not None and "image" not in ref.tensors:
                got.pop("image", None)  # recorded on the capture topic only
            yield cap.index, ref.tensors, got, ms, err

    return [frame_row("pose", pairs(), r.tol)]


def _with_images(frames: Iterator[Any], captured: Iterator[Any]) -> Iterator[Any]:
    """Frame records with their images: a pose record holds none (the capture topic does,
    see `pipeline.record.tee.FRAME_IMAGE_STAGE`); both topics list every frame in order."""
    for rec in frames:
        if "image" not in rec.tensors:
            cap = next(captured, None)
            while cap is not None and cap.index < rec.index:
                cap = next(captured, None)
            if cap is None or cap.index != rec.index:
                raise ReplayError(f"frame {rec.index}: its image is not on the capture "
                                  f"topic")
            rec = dataclasses.replace(rec, tensors={**rec.tensors,
                                                    "image": cap.tensors["image"]})
        yield rec


def recorded_z_up(metadata: dict[str, dict[str, str]]) -> bool:
    """Whether the run's poses were +z up, as `pipeline.run` decides from the pose
    stage's `z_up`: SfM, or given poses whose source has a known up axis."""
    pose = metadata.get("pose")
    if pose is not None:
        return pose.get("method") == "sfm" or not pose.get("up_from", "unknown").startswith(
            "unknown")
    # A killed run's file lacks the pose summary (written at end of stream): the
    # source's up axis is what decides for given poses.
    return metadata.get("capture", {}).get("up_axis", "unknown") != "unknown"


def keyframe_stage_for(net: Any, metadata: dict[str, dict[str, str]]) -> Any:
    """The keyframe stage a run builds for this network and these recorded poses (the
    FBV floor at -0.2 m when the poses are +z up, as `pipeline.run` decides from the pose
    stage's `z_up`: SfM, or given poses whose source has a known up axis), with the
    run's plane sweep (`run_config`'s `mvs`; none in recordings made before it)."""
    from pipeline.stages.keyframes import KeyframeStage

    z_up = recorded_z_up(metadata)
    mc = net.config
    mvs = None
    raw = metadata.get("run_config", {}).get("mvs")
    if raw not in (None, "null"):
        try:
            fields = json.loads(raw)
            mvs = MvsConfig(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in fields.items()})
        except (ValueError, TypeError) as err:
            raise ReplayError(f"the recording's run_config has an unusable mvs ({err})") \
                from None
    return KeyframeStage(max_depth_m=mc.max_depth_m, voxel_size_m=mc.voxel_size_m,
                         dims=tuple(mc.fbv_dims), fbv_z_min_m=-0.2 if z_up else None,
                         mvs=mvs)


def _replay_keyframes(r: _Replayer) -> list[RowDiff]:
    if "pose" not in r.rec.stages:
        return [RowDiff("keyframes", "-", skipped=True, note="not re-run: no pose topic")]
    recorded = r.rec.stage("keyframes")
    stage = keyframe_stage_for(r.net, r.rec.metadata)
    windows: list[tuple[Any, float, str]] = []
    ms = 0.0
    error = ""
    for rec in _with_images(r.rec.iter_stage("pose"), r.rec.iter_stage("capture")
                            if "capture" in r.rec.stages else iter(())):
        out, call_ms, err = r.call(
            lambda p=rec: FrameMsg.from_tensors(p.index, p.timestamp_s, p.tensors),
            stage.process)
        ms += call_ms
        if err:
            error = f"frame {rec.index}: {err}"
            break
        for w in out or []:
            windows.append((w, ms, ""))
            ms = 0.0
    if not error:
        # Also for a cut recording: a window only the re-run made is left out below.
        out, call_ms, err = r.call(lambda: None, lambda _: stage.finish())
        ms += call_ms
        error = err
        for w in out or []:
            windows.append((w, ms, ""))
    made = {w.fragment: (w, t) for w, t, _ in windows}
    rows = []
    for fragment in sorted(set(recorded) | set(made)):
        ref = recorded.get(fragment)
        if ref is None:
            if not r.rec.complete:
                continue  # the cut came before this window was written
            rows.append(RowDiff("keyframes", str(fragment), fragment,
                                error="the re-run made a fragment the recording lacks"))
            continue
        if fragment not in made:
            rows.append(RowDiff("keyframes", str(fragment), fragment,
                                error=error or "the re-run made no such fragment"))
            continue
        w, t = made[fragment]
        row = compare_row("keyframes", str(fragment), fragment, ref.tensors, w.tensors(),
                          r.tol)
        row.ms = t
        rows.append(row)
    return rows


def _replay_depth_prior(r: _Replayer) -> list[RowDiff]:
    from pipeline.stages.model import DepthPriorStage

    stage = DepthPriorStage(r.net, bf16=r.bf16)
    windows = r.rec.stage("keyframes")
    rows = []
    for ref in r.rec.iter_stage("depth_prior"):
        f = ref.index
        if f not in windows:
            rows.append(RowDiff("depth_prior", str(f), f, skipped=True,
                                note="its keyframe window is not in the recording"))
            continue
        w = windows[f]
        out, ms, err = r.call(
            lambda w=w: KeyframeWindowMsg.from_tensors(w.index, w.timestamp_s, w.tensors),
            stage.process)
        rows.append(_model_row("depth_prior", f, ref.tensors, out, ms, err, r.tol))
    return rows


def _model_row(stage: str, fragment: int, ref: dict[str, np.ndarray], out: Any, ms: float,
               err: str, tol: Tolerance, skip: Sequence[str] = ()) -> RowDiff:
    if err or not out:
        return RowDiff(stage, str(fragment), fragment, ms=ms, error=err or "no output")
    row = compare_row(stage, str(fragment), fragment, ref, out[0].tensors(), tol, skip=skip)
    row.ms = ms
    return row


def _prior_payload(r: _Replayer, rec: Any) -> Any:
    """The depth-prior payload of a recorded fragment, on the network's device."""
    from pipeline.stages.model import DepthPriorPayload

    return DepthPriorPayload.from_tensors(rec.tensors, next(r.net.parameters()).device)


def _replay_recon(r: _Replayer) -> list[RowDiff]:
    from pipeline.stages.model import ReconPayload, ReconStage

    priors = r.rec.stage("depth_prior")
    device = next(r.net.parameters()).device
    rows = []
    for ref in r.rec.iter_stage("recon"):
        f = ref.index
        if f not in priors:
            rows.append(RowDiff("recon", str(f), f, skipped=True,
                                note="its depth prior is not in the recording"))
            continue

        def prepare(ref: Any = ref, f: int = f) -> tuple[Any, Any]:
            prior = _prior_payload(r, priors[f])
            # The GRU state the fragment read, as recorded: each fragment re-runs alone.
            stage = ReconStage(r.net, bf16=r.bf16)
            stage.state = ReconPayload.from_tensors(ref.tensors, prior, device).state_in
            return stage, DepthPriorMsg(f, ref.timestamp_s, prior)

        out, ms, err = r.call(prepare, lambda a: a[0].process(a[1]))
        # state_in/* is the recorded input, given back by the payload: not an output.
        rows.append(_model_row("recon", f, ref.tensors, out, ms, err, r.tol,
                               skip=("state_in/",)))
    return rows


def _replay_panoptic(r: _Replayer) -> list[RowDiff]:
    from pipeline.stages.model import PanopticStage, ReconPayload

    priors = r.rec.stage("depth_prior")
    recons = r.rec.stage("recon")
    device = next(r.net.parameters()).device
    stage = PanopticStage(r.net, bf16=r.bf16)
    rows = []
    for ref in r.rec.iter_stage("panoptic"):
        f = ref.index
        if f not in priors or f not in recons:
            rows.append(RowDiff("panoptic", str(f), f, skipped=True,
                                note="its depth prior or reconstruction is not recorded"))
            continue
        out, ms, err = r.call(
            lambda f=f, ts=ref.timestamp_s: VolumeMsg(f, ts, ReconPayload.from_tensors(
                recons[f].tensors, _prior_payload(r, priors[f]), device)),
            stage.process)
        rows.append(_model_row("panoptic", f, ref.tensors, out, ms, err, r.tol))
    return rows


def _tensor(t: dict[str, np.ndarray], name: str) -> Any:
    if name + BF16_SUFFIX in t:
        bits = torch.from_numpy(np.ascontiguousarray(t[name + BF16_SUFFIX]))
        return bits.view(torch.bfloat16)
    return torch.from_numpy(np.ascontiguousarray(t[name]))


def panoptic_payload(t: dict[str, np.ndarray], index: int) -> Any:
    """A `PanopticPayload` rebuilt from its recorded tensors (what fusion reads; the
    fine features, which fusion does not read, come back empty)."""
    from pipeline.stages.model import PanopticPayload

    grid = VoxelGrid(tuple(float(v) for v in t["fbv/origin_m"]),
                     float(t["fbv/voxel_size_m"][0]), tuple(int(v) for v in t["fbv/dims"]))
    coords = _tensor(t, "fine/coords")
    fine = LevelOutput(grid, coords, torch.zeros((coords.shape[0], 0)),
                       _tensor(t, "fine/occ_logits"), _tensor(t, "fine/tsdf"))
    pan = PanopticOutput(*(_tensor(t, f"panoptic/{n}") for n in (
        "coords", "semantic", "instance", "instance_labels", "instance_scores")),
        semantic_logits=(_tensor(t, "panoptic/semantic_logits")
                         if any(k.startswith("panoptic/semantic_logits") for k in t)
                         else None))
    return PanopticPayload(grid, fine, pan, int(t["fragment_index"][0]) if
                           "fragment_index" in t else index)


def _mesh_of(mesh: Any) -> MeshData:
    return MeshData(np.asarray(mesh.vertices, dtype=np.float64),
                    np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3))


def _replay_fusion(r: _Replayer) -> list[RowDiff]:
    from pipeline.stages.fusion import FusionStage

    panoptic = r.rec.stage("panoptic")
    meshes = r.rec.meshes()
    stage = FusionStage(SceneConfig.for_poses(r.net.config.voxel_size_m,
                                              recorded_z_up(r.rec.metadata)),
                        refiner=r.net.refiner)
    rows = []
    broken = ""
    last = -1
    for ref in r.rec.iter_stage("fusion"):
        f = ref.index
        if broken or f != last + 1 or f not in panoptic:
            # The scene is rebuilt fragment by fragment: a gap stops the replay.
            broken = broken or (f"fragment {last + 1} is missing" if f != last + 1
                                else "its panoptic output is not recorded")
            rows.append(RowDiff("fusion", str(f), f, skipped=True, note=f"not re-run: "
                                f"{broken}"))
            continue
        last = f
        out, ms, err = r.call(
            lambda f=f, ts=ref.timestamp_s: PanopticMsg(
                f, ts, panoptic_payload(panoptic[f].tensors, f)),
            stage.process)
        row = _model_row("fusion", f, ref.tensors, out, ms, err, r.tol)
        if err:
            broken = f"fragment {f} could not be fused"  # the scene after it is unknown
        elif f < len(meshes):
            diffs, row.chamfer_m = compare_mesh(meshes[f], _mesh_of(
                scene_mesh(stage.mesh_cache)), r.tol)
            row.tensors += diffs
        rows.append(row)
    if not broken and rows and len(meshes) == len(rows) + 1:
        final, ms, err = r.call(lambda: None, lambda _: _mesh_of(stage.result().mesh))
        diffs, chamfer = ([], None) if err else compare_mesh(meshes[-1], final, r.tol)
        rows.append(RowDiff("fusion", "final", None, diffs, chamfer_m=chamfer, ms=ms,
                            error=err, note="the end-of-stream mesh"))
    return rows


_REPLAY = {"pose": _replay_pose, "keyframes": _replay_keyframes,
           "depth_prior": _replay_depth_prior, "recon": _replay_recon,
           "panoptic": _replay_panoptic, "fusion": _replay_fusion}
