"""The model stages: depth prior, reconstruction, panoptic segmentation, one thread each.

(By default `model_stages` gives the three one gate: in threaded mode they overlap the
other stages but not each other; see `model_stages`.)

    DepthPriorStage(net)   KeyframeWindowMsg -> DepthPriorMsg   backbone + depth prior
    ReconStage(net)        DepthPriorMsg     -> VolumeMsg       coarse-to-fine TSDF, GRU state
    PanopticStage(net)     VolumeMsg         -> PanopticMsg     mask-transformer head

Together they compute exactly what `eprecon.inference.predict_fragment` computes (the
network's `encode`, `prior`, `reconstruct`, `segment` in the order of its `forward`), split
so that each part's latency and outputs are visible. Every stage runs under
`torch.no_grad()` with the network in eval mode, optionally under bfloat16 autocast; both
are thread-local in torch, so each stage enters them itself.

The reconstruction's GRU state (`ReconState`) is explicit state of the `ReconStage`
instance: passed into `net.reconstruct` and replaced by what it returns, fragment after
fragment, never reset within a run (one stage instance = one scene).

Recording. Each payload's `tensors()` gives exact tensors (dtype kept; a bfloat16 tensor,
which numpy cannot hold, is stored bit for bit as int16 under `<name>.bf16`):
- depth prior: the fragment input's intrinsics, poses, FBV and image size (the images
  themselves are on the keyframe stage's topic), the backbone features, the depth-prior
  voxels and occupancy logits, and the coarse voxels reconstruction starts from;
- reconstruction: every level's voxels, features, occupancy logits and TSDF, and the
  GRU state the fragment read (`state_in/<level>`: the state's voxels inside this FBV,
  all that `reconstruct` looks at), so one fragment can be re-run on its own;
- panoptic: the fine level's voxels, occupancy logits and TSDF (what the scene fuses)
  and the panoptic labels (per-voxel class and instance, instance classes and scores,
  the final class logits).
Re-running: `DepthPriorPayload.from_tensors` rebuilds a depth-prior output (with
placeholder images) from its topic, `ReconPayload.from_tensors` a reconstruction from its
topic and the depth prior's; with these the reconstruction and panoptic stages can be
re-run on recorded fragments (tests check that they give the same tensors).

Each stage also logs its voxels, in world coordinates (voxel centres), to the recorder:
the depth prior's kept voxels (occupancy probability), each level's occupied voxels
(TSDF) and the panoptic voxels (class ids, and instance ids as values).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from eprecon.data.labels import SCANNET20_IDS
from eprecon.fusion.scene import FragmentResult
from eprecon.geometry.camera import backproject_depth
from eprecon.geometry.volume import VoxelGrid
from eprecon.inference import View, fragment_input
from eprecon.model.depth_prior import DepthPriorOutput
from eprecon.model.network import EPRecon
from eprecon.model.projection import intrinsics_at_stride
from eprecon.model.types import (
    FragmentInput,
    LevelOutput,
    PanopticOutput,
    ReconOutput,
    ReconState,
    SparseState,
    lattice_offset,
)
from pipeline.gate import StageGate
from pipeline.graph import Stage
from pipeline.messages import DepthPriorMsg, KeyframeWindowMsg, PanopticMsg, VolumeMsg
from pipeline.record.tee import Recorder

__all__ = [
    "DepthPriorPayload",
    "DepthPriorStage",
    "PanopticPayload",
    "PanopticStage",
    "ReconPayload",
    "ReconStage",
    "model_stages",
]

# Suffix of a bfloat16 tensor stored as its int16 bit pattern (numpy has no bfloat16).
_BF16_SUFFIX = ".bf16"


# --------------------------------------------------------------------------- tensors


def _put(out: dict[str, np.ndarray], name: str, t: Tensor) -> None:
    """Store `t` exactly under `name` (bfloat16 as its bits under `name.bf16`)."""
    t = t.detach().cpu().contiguous()
    if t.dtype == torch.bfloat16:
        out[name + _BF16_SUFFIX] = t.view(torch.int16).numpy()
    else:
        out[name] = t.numpy()


def _get(tensors: dict[str, np.ndarray], name: str, device: torch.device | str = "cpu"
         ) -> Tensor:
    """Inverse of `_put`."""
    if name + _BF16_SUFFIX in tensors:
        bits = torch.from_numpy(np.ascontiguousarray(tensors[name + _BF16_SUFFIX]))
        return bits.view(torch.bfloat16).to(device)
    return torch.from_numpy(np.ascontiguousarray(tensors[name])).to(device)


def _put_grid(out: dict[str, np.ndarray], prefix: str, grid: VoxelGrid) -> None:
    out[f"{prefix}/origin_m"] = np.array(grid.origin_m, dtype=np.float64)
    out[f"{prefix}/voxel_size_m"] = np.array([grid.voxel_size_m], dtype=np.float64)
    out[f"{prefix}/dims"] = np.array(grid.dims, dtype=np.int64)


def _get_grid(tensors: dict[str, np.ndarray], prefix: str) -> VoxelGrid:
    return VoxelGrid(tuple(float(v) for v in tensors[f"{prefix}/origin_m"]),
                     float(tensors[f"{prefix}/voxel_size_m"][0]),
                     tuple(int(v) for v in tensors[f"{prefix}/dims"]))


def _centres(grid: VoxelGrid, coords: Tensor) -> np.ndarray:
    """(N, 3) float32 world centres of (N, 3) local voxel indices of `grid`."""
    return grid.centers(coords.detach().cpu()).numpy().astype(np.float32)


def _inference(device: torch.device, bf16: bool) -> contextlib.ExitStack:
    """no_grad, and bfloat16 autocast when asked (both thread-local in torch)."""
    stack = contextlib.ExitStack()
    stack.enter_context(torch.no_grad())
    if bf16:
        stack.enter_context(torch.autocast(device_type=device.type, dtype=torch.bfloat16))
    return stack


def _net_device(net: EPRecon) -> torch.device:
    return next(net.parameters()).device


def _check_eval(net: EPRecon) -> None:
    if net.training:
        raise ValueError("the model stages need the network in eval mode (net.eval())")


# --------------------------------------------------------------------------- payloads


@dataclass(frozen=True, eq=False)
class DepthPriorPayload:
    """What the depth-prior stage made of one fragment.

    Attributes:
        input: the network's input (images (V, 3, H, W) float32 in [0, 1], intrinsics
            (V, 3, 3) float32, world_from_cam (V, 4, 4) float32, the FBV).
        features: backbone maps at strides 4 / 8 / 16, (V, C_s, H / s, W / s) float32
            (bfloat16 under autocast).
        prior: the depth prior: its 8 cm voxels `coords` (N, 3) int64 local, occupancy
            `logits` (N,), and `coarse_coords` (M, 3) int64 where reconstruction starts.
        cue_depth, cue_logits: with the cue network (`ModelConfig.mono`), its per-view
            predicted depth (V, 1, H / 4, W / 4) metres and class logits (V, 20, H / 4,
            W / 4), computed here from the images (which the later stages' records do
            not hold); None otherwise (the later stages compute the heads' cues from the
            features).
    """

    input: FragmentInput
    features: tuple[Tensor, ...]
    prior: DepthPriorOutput
    cue_depth: Tensor | None = None
    cue_logits: Tensor | None = None

    def tensors(self) -> dict[str, np.ndarray]:
        """input/intrinsics (V, 3, 3) f32, input/world_from_cam (V, 4, 4) f32,
        input/image_size (2,) int64 [H, W], input/fragment_index (1,) int64, input/fbv/*;
        features/<s> (V, C, h, w); prior/coords (N, 3) int64, prior/logits (N,),
        prior/coarse_coords (M, 3) int64, prior/grid/*; with sensor depth input/depth_m
        (V, 1, H / 4, W / 4) f32 metres; with the cue network cues/depth_m,
        cues/view_logits (each when present)."""
        inp = self.input
        out: dict[str, np.ndarray] = {}
        if inp.depth_m is not None:
            _put(out, "input/depth_m", inp.depth_m)
        if self.cue_depth is not None:
            _put(out, "cues/depth_m", self.cue_depth)
        if self.cue_logits is not None:
            _put(out, "cues/view_logits", self.cue_logits)
        _put(out, "input/intrinsics", inp.intrinsics)
        _put(out, "input/world_from_cam", inp.world_from_cam)
        out["input/image_size"] = np.array(inp.image_size, dtype=np.int64)
        out["input/fragment_index"] = np.array([inp.fragment_index], dtype=np.int64)
        _put_grid(out, "input/fbv", inp.fbv)
        for i, f in enumerate(self.features):
            _put(out, f"features/{i}", f)
        _put(out, "prior/coords", self.prior.coords)
        _put(out, "prior/logits", self.prior.logits)
        _put(out, "prior/coarse_coords", self.prior.coarse_coords)
        _put_grid(out, "prior/grid", self.prior.grid)
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, np.ndarray], device: torch.device | str = "cpu"
                     ) -> DepthPriorPayload:
        """Rebuild from `tensors()`. The images are not recorded here: the input gets a
        zero placeholder of the right shape (what follows the backbone reads only its
        size); the keyframe topic holds the real ones."""
        k = _get(tensors, "input/intrinsics", device)
        h, w = (int(v) for v in tensors["input/image_size"])
        images = torch.zeros((), dtype=torch.float32, device=device).expand(k.shape[0], 3, h, w)
        inp = FragmentInput(images, k, _get(tensors, "input/world_from_cam", device),
                            _get_grid(tensors, "input/fbv"),
                            int(tensors["input/fragment_index"][0]),
                            _get_optional(tensors, "input/depth_m", device))
        n = sum(1 for name in tensors if name.startswith("features/"))
        features = tuple(_get(tensors, f"features/{i}", device) for i in range(n))
        prior = DepthPriorOutput(_get_grid(tensors, "prior/grid"),
                                 _get(tensors, "prior/coords", device),
                                 _get(tensors, "prior/logits", device),
                                 _get(tensors, "prior/coarse_coords", device))
        return cls(inp, features, prior, _get_optional(tensors, "cues/depth_m", device),
                   _get_optional(tensors, "cues/view_logits", device))


def _get_optional(tensors: dict[str, np.ndarray], name: str,
                  device: torch.device | str) -> Tensor | None:
    """`_get` of a tensor a record holds only sometimes; None when it does not."""
    if name in tensors or name + _BF16_SUFFIX in tensors:
        return _get(tensors, name, device)
    return None


def _state_inside(state: ReconState, grids: tuple[VoxelGrid, ...]) -> ReconState:
    """The state's voxels inside each level's grid (all that a fragment on these grids
    reads); the rows keep their key order."""
    levels = []
    for s, grid in zip(state.levels, grids):
        lo = lattice_offset(grid).to(s.coords.device)
        hi = lo + torch.tensor(grid.dims, dtype=torch.int64, device=s.coords.device)
        keep = ((s.coords >= lo) & (s.coords < hi)).all(dim=1)
        levels.append(SparseState(s.coords[keep], s.feats[keep]))
    return ReconState(tuple(levels))


@dataclass(frozen=True, eq=False)
class ReconPayload:
    """What the reconstruction stage made of one fragment.

    Attributes:
        input, features: carried on from the depth prior (the panoptic head needs them).
        recon: the levels, coarse first: each `coords` (N, 3) int64 local, `feats` (N, C),
            `occ_logits` (N,), `tsdf` (N,) in the level's truncation units.
        state_in: the GRU state the fragment started from (whole scene; `tensors()`
            records only the part inside the FBV).
    """

    input: FragmentInput
    features: tuple[Tensor, ...]
    recon: ReconOutput
    state_in: ReconState

    def tensors(self) -> dict[str, np.ndarray]:
        """levels/<i>/{coords, feats, occ_logits, tsdf, grid/*},
        state_in/<i>/{coords (S, 3) int64 global, feats (S, C)} and, with a depth cue,
        depth_m (V, 1, h, w) the views' depth the levels saw, metres; with the cue
        network's classes, view_logits (V, 20, h, w)."""
        out: dict[str, np.ndarray] = {}
        if self.recon.depth_m is not None:
            _put(out, "depth_m", self.recon.depth_m)
        if self.recon.view_logits is not None:
            _put(out, "view_logits", self.recon.view_logits)
        for i, level in enumerate(self.recon.levels):
            p = f"levels/{i}"
            _put(out, f"{p}/coords", level.coords)
            _put(out, f"{p}/feats", level.feats)
            _put(out, f"{p}/occ_logits", level.occ_logits)
            _put(out, f"{p}/tsdf", level.tsdf)
            _put_grid(out, f"{p}/grid", level.grid)
        grids = tuple(level.grid for level in self.recon.levels)
        for i, s in enumerate(_state_inside(self.state_in, grids).levels):
            _put(out, f"state_in/{i}/coords", s.coords)
            _put(out, f"state_in/{i}/feats", s.feats)
        return out

    @classmethod
    def from_tensors(cls, tensors: dict[str, np.ndarray], prior: DepthPriorPayload,
                     device: torch.device | str = "cpu") -> ReconPayload:
        """Rebuild from `tensors()` and the same fragment's depth-prior payload."""
        levels = []
        i = 0
        while f"levels/{i}/grid/dims" in tensors:
            p = f"levels/{i}"
            levels.append(LevelOutput(_get_grid(tensors, f"{p}/grid"),
                                      _get(tensors, f"{p}/coords", device),
                                      _get(tensors, f"{p}/feats", device),
                                      _get(tensors, f"{p}/occ_logits", device),
                                      _get(tensors, f"{p}/tsdf", device)))
            i += 1
        states = []
        i = 0
        while any(n.startswith(f"state_in/{i}/coords") for n in tensors):
            states.append(SparseState(_get(tensors, f"state_in/{i}/coords", device),
                                      _get(tensors, f"state_in/{i}/feats", device)))
            i += 1
        depth = _get_optional(tensors, "depth_m", device)
        logits = _get_optional(tensors, "view_logits", device)
        return cls(prior.input, prior.features, ReconOutput(levels, depth, logits),
                   ReconState(tuple(states)))


@dataclass(frozen=True, eq=False)
class PanopticPayload:
    """What the panoptic stage made of one fragment: everything the scene fuses.

    Attributes:
        fbv: the fragment's fine grid.
        fine: the fine level (`coords` (N, 3) int64 local, `occ_logits` (N,), `tsdf` (N,)).
        panoptic: labels of the fine level's occupied voxels: `coords` (M, 3) int64 local,
            `semantic` (M,) int64 NYU40, `instance` (M,) int64 fragment-local (0 = none),
            `instance_labels` (I,) int64, `instance_scores` (I,), `semantic_logits`
            (M, 20) or None (the scene sums their softmax: `SceneState.class_votes`).
        fragment_index: the fragment's position in the run.
    """

    fbv: VoxelGrid
    fine: LevelOutput
    panoptic: PanopticOutput
    fragment_index: int

    def result(self) -> FragmentResult:
        """The fragment as `eprecon.fusion.fuse` takes it, on the CPU."""
        f, p = self.fine, self.panoptic
        fine = LevelOutput(f.grid, f.coords.cpu(), f.feats.cpu(), f.occ_logits.cpu(),
                           f.tsdf.cpu())
        pan = PanopticOutput(p.coords.cpu(), p.semantic.cpu(), p.instance.cpu(),
                             p.instance_labels.cpu(), p.instance_scores.cpu(),
                             semantic_logits=None if p.semantic_logits is None
                             else p.semantic_logits.cpu())
        return FragmentResult(self.fbv, fine, pan, self.fragment_index)

    def tensors(self) -> dict[str, np.ndarray]:
        """fbv/*; fine/{coords, occ_logits, tsdf}; panoptic/{coords, semantic, instance,
        instance_labels, instance_scores, class_logits (K, classes + 1), the final
        decoder output's, semantic_logits (M, 20) when the head has them: the scene's
        class votes, so replay fuses what the run fused}; fragment_index (1,) int64. The
        per-query mask logits (K, M) are left out: large, and only the loss reads them."""
        out: dict[str, np.ndarray] = {}
        _put_grid(out, "fbv", self.fbv)
        _put(out, "fine/coords", self.fine.coords)
        _put(out, "fine/occ_logits", self.fine.occ_logits)
        _put(out, "fine/tsdf", self.fine.tsdf)
        p = self.panoptic
        for name in ("coords", "semantic", "instance", "instance_labels", "instance_scores"):
            _put(out, f"panoptic/{name}", getattr(p, name))
        if p.class_logits:
            _put(out, "panoptic/class_logits", p.class_logits[-1])
        if p.semantic_logits is not None:
            _put(out, "panoptic/semantic_logits", p.semantic_logits)
        out["fragment_index"] = np.array([self.fragment_index], dtype=np.int64)
        return out


# --------------------------------------------------------------------------- stages


class _ModelStage(Stage):
    """Shared set-up: the network (eval mode), its device, autocast, the recorder."""

    def __init__(self, net: EPRecon, *, bf16: bool = False,
                 recorder: Recorder | None = None,
                 gate: StageGate | None = None) -> None:
        _check_eval(net)
        self.gate = gate
        self.net = net
        self.device = _net_device(net)
        self.bf16 = bool(bf16)
        self.recorder = recorder

    def _log_voxels(self, fragment: int, name: str, grid: VoxelGrid, coords: Tensor,
                    window: KeyframeWindowMsg | None, *, values: Tensor | None = None,
                    class_ids: Tensor | None = None) -> None:
        if self.recorder is None or not self.recorder.enabled:
            return
        frame = int(window.frames[-1].index) if window is not None else None
        ts = window.timestamp_s if window is not None else 0.0
        self.recorder.log_voxels(
            fragment, name, _centres(grid, coords),
            None if values is None else values.detach().float().cpu().numpy(),
            None if class_ids is None else class_ids.detach().cpu().numpy(),
            radius_m=grid.voxel_size_m / 2, frame=frame, timestamp_s=ts)


class DepthPriorStage(_ModelStage):
    """KeyframeWindowMsg -> DepthPriorMsg: the fragment's input, backbone and depth prior.

    The window's FBV must be on the model's voxel size and dims (the keyframe stage is
    built from the model's config). Logs the kept depth-prior voxels (occupancy
    probability above the prior's threshold) as "depth_prior".
    """

    name = "depth_prior"

    def process(self, msg: KeyframeWindowMsg) -> list[DepthPriorMsg]:
        if not isinstance(msg, KeyframeWindowMsg):
            raise TypeError(f"the depth-prior stage takes KeyframeWindowMsg, got "
                            f"{type(msg).__name__}")
        cfg = self.net.config
        grid = msg.grid
        if tuple(grid.dims) != tuple(cfg.fbv_dims) or \
                abs(grid.voxel_size_m - cfg.voxel_size_m) > 1e-9:
            raise ValueError(f"fragment {msg.fragment}: FBV of {grid.dims} voxels of "
                             f"{grid.voxel_size_m} m, but the model takes {cfg.fbv_dims} of "
                             f"{cfg.voxel_size_m} m")
        views = [View(f.image, f.intrinsics, f.world_from_cam, f.index, f.depth_m,
                      f.depth_intrinsics) for f in msg.frames]
        # Frames carry depth only in RGB-D runs (`eprecon run --sensor-depth`).
        sensor = any(f.depth_m is not None for f in msg.frames)
        inp = fragment_input(views, grid, cfg.image_size, msg.fragment, self.device, sensor)
        cue_depth = cue_logits = None
        with _inference(self.device, self.bf16):
            features = self.net.encode(inp.images)
            prior = self.net.prior(inp, features)
            if self.net.mono is not None:
                # The cue network reads the images, which only this stage has.
                cue_depth, cue_logits = self.net.view_cues(inp.images, features)
        payload = DepthPriorPayload(inp, tuple(features), prior, cue_depth, cue_logits)
        keep = prior.probabilities > cfg.depth_prior.threshold
        self._log_voxels(msg.fragment, "depth_prior", prior.grid, prior.coords[keep], msg,
                         values=prior.probabilities[keep])
        return [DepthPriorMsg(msg.fragment, msg.timestamp_s, payload, msg)]


class ReconStage(_ModelStage):
    """DepthPriorMsg -> VolumeMsg: coarse-to-fine reconstruction fused with the GRU state.

    `state` is the scene's `ReconState`, carried from fragment to fragment; it starts
    empty and is never reset (one instance per run). Logs each level's occupied voxels
    with their TSDF as "tsdf_<size>cm", and, with a depth cue, the views' predicted depth
    as world points ("depth_cue").
    """

    name = "recon"

    def __init__(self, net: EPRecon, *, bf16: bool = False,
                 recorder: Recorder | None = None,
                 gate: StageGate | None = None) -> None:
        super().__init__(net, bf16=bf16, recorder=recorder, gate=gate)
        self.state = ReconState()

    def process(self, msg: DepthPriorMsg) -> list[VolumeMsg]:
        if not isinstance(msg, DepthPriorMsg):
            raise TypeError(f"the recon stage takes DepthPriorMsg, got {type(msg).__name__}")
        p: DepthPriorPayload = msg.payload
        with _inference(self.device, self.bf16):
            recon, state = self.net.reconstruct(p.input, list(p.features), p.prior,
                                                self.state, depth_m=p.cue_depth)
        if p.cue_logits is not None:
            recon = dataclasses.replace(recon, view_logits=p.cue_logits)
        payload = ReconPayload(p.input, p.features, recon, self.state)
        self.state = state
        for level in recon.levels:
            occ = level.occupied
            size_cm = round(level.grid.voxel_size_m * 100)
            self._log_voxels(msg.fragment, f"tsdf_{size_cm}cm", level.grid,
                             level.coords[occ], msg.window, values=level.tsdf[occ])
        if recon.depth_m is not None:
            self._log_depth_cue(msg, recon.depth_m)
        return [VolumeMsg(msg.fragment, msg.timestamp_s, payload, msg.window)]

    def _log_depth_cue(self, msg: DepthPriorMsg, depth_m: Tensor) -> None:
        """The views' predicted depth as world points ("depth_cue", coloured by depth),
        every second pixel of the stride-4 maps: what the depth cue tells the levels."""
        if self.recorder is None or not self.recorder.enabled:
            return
        inp = msg.payload.input
        d = depth_m.detach().float().cpu()[:, 0, ::2, ::2]
        # Pixel i of the subsampled map is pixel 2i of the stride-4 map: halve its matrix.
        k = intrinsics_at_stride(inp.intrinsics.float().cpu(), 4)
        k[:, :2] = k[:, :2] / 2.0
        pts, valid = backproject_depth(d, k, inp.world_from_cam.float().cpu())
        frame = int(msg.window.frames[-1].index) if msg.window is not None else None
        ts = msg.window.timestamp_s if msg.window is not None else 0.0
        self.recorder.log_voxels(msg.fragment, "depth_cue", pts[valid].numpy(),
                                 d[valid].numpy(), None, radius_m=0.01, frame=frame,
                                 timestamp_s=ts)


class PanopticStage(_ModelStage):
    """VolumeMsg -> PanopticMsg: the panoptic head on the fine level's occupied voxels.

    Logs the labelled voxels twice: "panoptic" coloured by class, "panoptic_instance"
    with the fragment-local instance ids as values (0 = stuff / none); with a semantic and
    a depth cue, the views' per-pixel classes at their predicted depth ("semantic_cue").
    """

    name = "panoptic"

    def process(self, msg: VolumeMsg) -> list[PanopticMsg]:
        if not isinstance(msg, VolumeMsg):
            raise TypeError(f"the panoptic stage takes VolumeMsg, got {type(msg).__name__}")
        p: ReconPayload = msg.payload
        with _inference(self.device, self.bf16):
            view_logits = (p.recon.view_logits if p.recon.view_logits is not None
                           else self.net.view_semantics(list(p.features)))
            pan = self.net.segment(p.input, list(p.features), p.recon, view_logits)
        fine = p.recon.fine
        payload = PanopticPayload(p.input.fbv, fine, pan, p.input.fragment_index)
        self._log_voxels(msg.fragment, "panoptic", fine.grid, pan.coords, msg.window,
                         class_ids=pan.semantic)
        self._log_voxels(msg.fragment, "panoptic_instance", fine.grid, pan.coords,
                         msg.window, values=pan.instance)
        if view_logits is not None and p.recon.depth_m is not None:
            self._log_semantic_cue(msg, view_logits, p.recon.depth_m)
        return [PanopticMsg(msg.fragment, msg.timestamp_s, payload, msg.window)]

    def _log_semantic_cue(self, msg: VolumeMsg, view_logits: Tensor, depth_m: Tensor) -> None:
        """The views' per-pixel classes at the depth cue's world points ("semantic_cue",
        coloured by class), every second pixel of the stride-4 maps: what the semantic
        cue tells the voxel semantic head."""
        if self.recorder is None or not self.recorder.enabled:
            return
        inp = msg.payload.input
        d = depth_m.detach().float().cpu()[:, 0, ::2, ::2]
        cls = view_logits.detach().float().cpu().argmax(1)[:, ::2, ::2]
        if cls.shape != d.shape:
            return  # maps of other resolutions: nothing to pair pixel for pixel
        k = intrinsics_at_stride(inp.intrinsics.float().cpu(), 4)
        k[:, :2] = k[:, :2] / 2.0
        pts, valid = backproject_depth(d, k, inp.world_from_cam.float().cpu())
        nyu = torch.tensor(SCANNET20_IDS, dtype=torch.int64)[cls]
        frame = int(msg.window.frames[-1].index) if msg.window is not None else None
        ts = msg.window.timestamp_s if msg.window is not None else 0.0
        self.recorder.log_voxels(msg.fragment, "semantic_cue", pts[valid].numpy(), None,
                                 nyu[valid].numpy(), radius_m=0.01, frame=frame,
                                 timestamp_s=ts)


def model_stages(net: EPRecon, *, bf16: bool = False, recorder: Recorder | None = None,
                 serialize: bool = True, gate: StageGate | None = None) -> list[Stage]:
    """The three model stages over one network, in dataflow order.

    serialize: the three share one gate, so that in threaded mode only one of them
        computes at a time. Each is compute-bound; on a 2-core machine two of them at
        once (fragment k's panoptic beside fragment k+1's reconstruction) oversubscribe
        the cores and each takes about twice as long, for no gain. Decode, pose,
        keyframes and the recorders still overlap the model. False: no gate (every
        stage free-running).
    gate: the gate to share (with serialize), e.g. also held by the fusion stage, which
        is as compute-bound; None: a new one.
    """
    gate = (gate or StageGate()) if serialize else None
    return [DepthPriorStage(net, bf16=bf16, recorder=recorder, gate=gate),
            ReconStage(net, bf16=bf16, recorder=recorder, gate=gate),
            PanopticStage(net, bf16=bf16, recorder=recorder, gate=gate)]
