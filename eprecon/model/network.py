"""The whole EPRecon network, its losses, and its configuration (saved as plain JSON).

    net = EPRecon(get_preset("cpu"))
    out, state = net(fragment, ReconState())          # one fragment; state carries over
    losses = net.losses(out, targets)                  # training

Each part is also callable on its own (`encode`, `prior`, `reconstruct`, `segment`) so the
streaming runtime can run them as separate stages and time them.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from eprecon.geometry.volume import VoxelGrid
from eprecon.model.backbone import BackboneConfig, build_backbone
from eprecon.model.depth_cue import MIN_DEPTH_M, DepthHead, depth_loss
from eprecon.model.depth_prior import (
    DepthPrior,
    DepthPriorConfig,
    DepthPriorOutput,
    depth_prior_loss,
)
from eprecon.model.mono import MonoConfig, MonoNet
from eprecon.model.panoptic import PanopticConfig, PanopticHead, panoptic_loss
from eprecon.model.projection import project_to_views
from eprecon.model.recon import CoarseToFineRecon, ReconConfig, recon_losses
from eprecon.model.refiner import RefinerConfig, SceneRefiner
from eprecon.model.semantic_cue import semantic_loss_2d
from eprecon.model.types import (
    FragmentInput,
    LevelTargets,
    PanopticOutput,
    ReconOutput,
    ReconState,
)


@dataclass(frozen=True)
class LossWeights:
    """The weights of the losses in a fragment's total (`EPRecon.losses`): the paper's
    {lambda_D, lambda_O, lambda_T, lambda_M, lambda_C} and two beyond it. Unitless
    factors; each multiplies a loss that is itself a mean over its voxels or pixels.

    Attributes:
        depth: lambda_D, the depth prior's loss (`depth_prior_loss`).
        occupancy: lambda_O, the levels' occupancy BCE (`recon_losses`' `occ`).
        tsdf: lambda_T, the levels' log-L1 TSDF loss (`recon_losses`' `tsdf`).
        mask: lambda_M, the panoptic masks' BCE + dice.
        cls: lambda_C, the panoptic classes' cross-entropy.
        depth_cue: not in the paper: the per-view depth of the depth cue
            (`ReconConfig.depth_cue`, `depth_loss`).
        semantic_cue: not in the paper: the per-pixel classes of the semantic cue
            (`PanopticConfig.semantic_cue`, `semantic_loss_2d`).
    """

    depth: float = 0.5
    occupancy: float = 1.0
    tsdf: float = 1.0
    mask: float = 0.6
    cls: float = 0.24
    depth_cue: float = 1.0
    semantic_cue: float = 0.5


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a network; saved as JSON beside its weights.

    Attributes:
        name: preset name (`eprecon.model.presets`), or "custom".
        image_size: (H, W) pixels the network sees; inputs are resized to it.
        voxel_size_m: edge of a fine voxel, metres (the scene's voxel too).
        fbv_dims: fine voxels along each axis of a fragment's bounding volume (FBV):
            96^3 at 4 cm is 3.84 m a side.
        max_depth_m: the FBV is fitted to what the views see up to this depth, metres
            along the camera's +z (`fragment_volume`), and without the depth prior the
            coarse level starts from the voxels in view up to it (the parts have their
            own `max_depth_m`).
        use_depth_prior: False is the Table V ablation "without depth prior": the coarse
            level starts from every coarse voxel some view sees (NeuralRecon's start).
        backbone: the image backbone (`BackboneConfig`).
        depth_prior: the depth prior (`DepthPriorConfig`).
        recon: the coarse-to-fine reconstruction (`ReconConfig`).
        panoptic: the panoptic head (`PanopticConfig`).
        loss: the weights of the training losses (`LossWeights`).
        mono: the cue network (`eprecon.model.mono`, beyond the paper), or None. With it,
            the depth cue's per-view depth (with `ReconConfig.depth_cue` and
            `MonoConfig.depth`) and the semantic cue's per-view classes (with
            `PanopticConfig.semantic_cue` and `MonoConfig.semantic`) come from it instead
            of heads on the backbone (which are then not built). It trains in its own
            stage on 2D targets (`eprecon train --stage mono`) and is frozen in the
            others.
        refiner: the scene refiner (`eprecon.model.refiner`, beyond the paper), or None:
            the fused scene's voxel classes predicted again from their context whenever
            the scene is published (`eprecon.fusion.online.publish`). Trained last, on the
            scenes this network reconstructs (`eprecon train --stage refiner`); no other
            stage trains it.

    `mono` and `refiner` None mean "no such part", not "depends on other fields"; the
    fields that do depend on others are spelled out by `resolved()`.
    """

    name: str = "custom"
    image_size: tuple[int, int] = (480, 640)
    voxel_size_m: float = 0.04
    fbv_dims: tuple[int, int, int] = (96, 96, 96)
    max_depth_m: float = 3.0
    use_depth_prior: bool = True
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    depth_prior: DepthPriorConfig = field(default_factory=DepthPriorConfig)
    recon: ReconConfig = field(default_factory=ReconConfig)
    panoptic: PanopticConfig = field(default_factory=PanopticConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    mono: MonoConfig | None = None
    refiner: RefinerConfig | None = None

    def __post_init__(self) -> None:
        if self.mono is not None and not isinstance(self.mono, MonoConfig):
            raise ValueError(f"mono must be a MonoConfig or None, got {type(self.mono).__name__}")
        if self.refiner is not None and not isinstance(self.refiner, RefinerConfig):
            raise ValueError(f"refiner must be a RefinerConfig or None, got "
                             f"{type(self.refiner).__name__}")

    @property
    def mono_depth(self) -> bool:
        """Whether the depth cue's per-view depth comes from the cue network."""
        return bool(self.mono is not None and self.mono.depth and self.recon.depth_cue)

    @property
    def mono_semantics(self) -> bool:
        """Whether the semantic cue's view logits come from the cue network."""
        return bool(self.mono is not None and self.mono.semantic and self.panoptic.semantic_cue
                    and self.panoptic.features_from in ("both", "images"))

    def resolved(self) -> ModelConfig:
        """This config with every field whose None means "depends on other fields"
        made explicit (`ReconConfig.resolved`); the network computes the same with
        either. What `eprecon config show` prints."""
        return dataclasses.replace(self, recon=self.recon.resolved())

    def to_dict(self) -> dict[str, Any]:
        """Every field, nested configs as dicts, tuples as tuples (JSON: lists)."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """`to_dict` as JSON, keys sorted, indent 2 (what a checkpoint stores)."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any], complete: bool = False) -> ModelConfig:
        """Inverse of `to_dict`; unknown keys are an error (a config from elsewhere).

        Args:
            complete: every field of every part present must be given too (a
                checkpoint's config once migrated to the current schema,
                `eprecon.model.migrate`); False: a missing field takes its default.
        Raises:
            ValueError: one line naming the class and the keys, or a bad value.
        """
        return _from_dict(cls, data, complete)


def _resize_map(x: Tensor, size: tuple[int, int]) -> Tensor:
    """(V, C, h, w) maps bilinearly resized to `size` (unchanged when already that size)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return nn.functional.interpolate(x, size=size, mode="bilinear", align_corners=False)


# Pixels one call of an image network takes outside training (`_in_chunks`).
_PIXELS_PER_CALL = 1 << 17


def _in_chunks(module: nn.Module, images: Tensor, size: tuple[int, int] | None = None
               ) -> Any:
    """`module(images)` for (V, 3, H, W) images, a few views at a time outside training:
    at most `_PIXELS_PER_CALL` pixels a call (counted at `size` = (h, w), the resolution
    the module works at, default the images'), at least one view.

    Every op of the image networks is per image (convolutions, group norm), so the
    outputs are a batched call's, to float rounding (oneDNN's blocking follows the batch
    size). Why: the activations of 9 views at 320 x 240 held ~100 MB at once (the
    backbone's stride-2 expansion layers), the largest short-lived allocation of a
    fragment, and a long run's memory swung by that much from fragment to fragment; one
    view at a time holds ~25 MB. Measured 2026-12-25 (AMD EPYC, 2 threads, 9 views,
    median of 5): the backbone at 320 x 240 took 184 / 166 / 253 ms at 1 / 2 / 9 views a
    call, the cue network at 180 x 240 107 / 60 / 62 ms at 1 / 3 / 9. Small images
    (tests, the golden recording) stay one call.
    """
    v, _, h, w = images.shape
    if size is not None:
        h, w = size
    step = max(1, _PIXELS_PER_CALL // max(1, h * w))
    if module.training or step >= v:
        return module(images)
    outs = [module(images[i:i + step]) for i in range(0, v, step)]
    first = outs[0]
    if isinstance(first, Tensor):
        return torch.cat(outs)
    return type(first)(None if first[j] is None else torch.cat([o[j] for o in outs])
                       for j in range(len(first)))


# Config fields that hold a part's config or None (JSON: an object or null).
_OPTIONAL_PARTS: dict[str, type] = {"mono": MonoConfig, "refiner": RefinerConfig}


def _from_dict(cls: type, data: dict[str, Any], complete: bool = False) -> Any:
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__}: expected an object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    missing = set(fields) - set(data)
    if complete and missing:
        raise ValueError(f"{cls.__name__}: missing keys {sorted(missing)}")
    kwargs = {}
    for name, value in data.items():
        ftype = fields[name].default_factory if fields[name].default_factory is not \
            dataclasses.MISSING else None
        if ftype is not None and dataclasses.is_dataclass(ftype):
            kwargs[name] = _from_dict(ftype, value, complete)
        elif name in _OPTIONAL_PARTS and isinstance(value, dict):
            kwargs[name] = _from_dict(_OPTIONAL_PARTS[name], value, complete)
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


@dataclass
class NetworkOutput:
    """One fragment through the network (parts are None when not run)."""

    prior: DepthPriorOutput | None  # None in stage "semantic_cue" only
    recon: ReconOutput | None
    panoptic: PanopticOutput | None
    # (V, 1, h, w) per-view depth of the depth cue, metres; None without one.
    depth_m: Tensor | None = None
    # (V, 20, h, w) per-pixel class logits of the semantic cue; None without one.
    view_semantic_logits: Tensor | None = None


class EPRecon(nn.Module):
    """The network. Stateless: the scene state is an argument and a return value."""

    def __init__(self, config: ModelConfig = ModelConfig()) -> None:
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config.backbone)
        channels = config.backbone.channels
        coarse_factor = config.recon.level_factors[0]
        self.depth_prior = DepthPrior(channels, coarse_factor, config.depth_prior)
        self.recon = CoarseToFineRecon(channels, config.recon)
        self.mono = MonoNet(config.mono) if config.mono is not None else None
        self.refiner = SceneRefiner(config.refiner) if config.refiner is not None else None
        # Built only with the cue (and without the cue network, which gives the depth
        # then), so that weights without one load unchanged.
        self.depth_head = (DepthHead(channels[0])
                           if config.recon.depth_cue and not config.mono_depth else None)
        self.panoptic = PanopticHead(tuple(config.recon.channels), channels, config.panoptic,
                                     external_view_logits=config.mono_semantics)

    # -- the parts, in dataflow order ---------------------------------------------------
    def encode(self, images: Tensor) -> list[Tensor]:
        """(V, 3, H, W) images -> backbone features at strides 4 / 8 / 16."""
        return _in_chunks(self.backbone, images)

    def prior(self, inp: FragmentInput, features: list[Tensor]) -> DepthPriorOutput:
        """Depth prior of the fragment (or, without it, every coarse voxel in view).

        Without the depth prior, in eval mode the prior is not computed at all (its
        `coords` and `logits` are empty): nothing uses it, and it costs ~40% of the
        backbone's time. In training mode it still runs, for its loss's report.
        """
        if not self.config.use_depth_prior and not self.training:
            grid = inp.fbv.coarser(self.depth_prior.config.level_factor)
            dev = inp.images.device
            return DepthPriorOutput(grid, torch.zeros((0, 3), dtype=torch.int64, device=dev),
                                    torch.zeros(0, device=dev), self._coarse_in_view(inp))
        out = self.depth_prior(features, inp.intrinsics, inp.world_from_cam, inp.fbv,
                               inp.image_size)
        if self.config.use_depth_prior:
            return out
        return dataclasses.replace(out, coarse_coords=self._coarse_in_view(inp))

    def reconstruct(self, inp: FragmentInput, features: list[Tensor],
                    prior: DepthPriorOutput, state: ReconState,
                    targets: list[LevelTargets] | None = None,
                    depth_m: Tensor | None = None) -> tuple[ReconOutput, ReconState]:
        """`depth_m`: the views' predicted depth (`view_depth`), computed here when not
        given (with the cue network, its class logits too, kept in
        `ReconOutput.view_logits` for `segment`: the cue network runs once a fragment).
        With measured depth in `inp` (`FragmentInput.depth_m`: a sensor's or a plane
        sweep's), it replaces the prediction (its holes are unknown) and the levels add its
        vote (`with_sensor_depth`,
        `ReconConfig.sensor_cue_gain`); `ReconOutput.depth_m` is what the levels saw."""
        view_logits = None
        if depth_m is None:
            if self.mono is not None:
                depth_m, view_logits = self.view_cues(inp.images, features)
                view_logits = view_logits if self.config.mono_semantics else None
            else:
                depth_m = self.view_depth(features)
        depth_m, sensor = self.with_sensor_depth(inp, depth_m)
        recon, state = self.recon(inp, features, prior.coarse_coords, state, targets, depth_m,
                                  sensor)
        if view_logits is not None:
            recon = dataclasses.replace(recon, view_logits=view_logits)
        return recon, state

    def view_cues(self, images: Tensor, features: list[Tensor]
                  ) -> tuple[Tensor | None, Tensor | None]:
        """The per-view cues: (V, 1, H/4, W/4) depth (metres) for the depth cue and
        (V, 20, H/4, W/4) class logits for the semantic cue, each None when the model
        has no such cue; from the cue network when there is one (its outputs resized to
        stride 4 of `images`, so every consumer sees one grid), else from the heads on
        the backbone's `features`."""
        depth_m = logits = None
        if self.mono is not None:
            h, w = features[0].shape[-2:]
            # The cue network trains in its own stage (`eprecon.train.mono`, which calls it
            # directly) and is frozen everywhere else.
            with torch.no_grad():
                m_depth, m_logits = _in_chunks(self.mono, images, self.mono.config.image_size)
            if self.config.mono_depth and m_depth is not None:
                depth_m = _resize_map(m_depth, (h, w))
            if self.config.mono_semantics and m_logits is not None:
                logits = _resize_map(m_logits, (h, w))
        if depth_m is None and self.depth_head is not None:
            depth_m = self.depth_head(features[0])
        if logits is None and not self.config.mono_semantics:
            logits = self.panoptic.view_semantics(features)
        return depth_m, logits

    def with_sensor_depth(self, inp: FragmentInput, depth_m: Tensor | None
                          ) -> tuple[Tensor | None, bool]:
        """The depth cue's depth: the sensor's (`inp.depth_m`) where it measured, 0
        (unknown) elsewhere; and whether a sensor gave it. Without sensor depth
        (or without a depth cue), `depth_m` unchanged and False."""
        if inp.depth_m is None or not self.config.recon.depth_cue or depth_m is None:
            return depth_m, False
        sensor = inp.depth_m.to(device=depth_m.device, dtype=depth_m.dtype)
        if sensor.shape != depth_m.shape:
            raise ValueError(f"sensor depth of shape {tuple(sensor.shape)} for predicted "
                             f"depth maps of {tuple(depth_m.shape)}")
        # Holes stay unknown (0): the cue's prediction there measured worse than nothing
        # with plane-sweep depth (validation F 0.464 with it, 0.51 without).
        return torch.where(sensor > MIN_DEPTH_M, sensor, torch.zeros_like(sensor)), True

    def view_depth(self, features: list[Tensor], images: Tensor | None = None
                   ) -> Tensor | None:
        """(V, 1, h, w) per-view depth (metres) at stride 4 for the depth cue, or None when
        the model has no cue; a model with the cue network needs `images`."""
        if self.config.mono_depth:
            if images is None:
                raise ValueError("this model's depth cue comes from its cue network: pass "
                                 "the images")
            return self.view_cues(images, features)[0]
        return None if self.depth_head is None else self.depth_head(features[0])

    def view_semantics(self, features: list[Tensor], images: Tensor | None = None
                       ) -> Tensor | None:
        """(V, 20, h, w) per-pixel class logits at stride 4 for the semantic cue, or None
        when the model has no cue; a model whose cue network gives them needs `images`."""
        if self.config.mono_semantics:
            if images is None:
                raise ValueError("this model's semantic cue comes from its cue network: "
                                 "pass the images")
            return self.view_cues(images, features)[1]
        return self.panoptic.view_semantics(features)

    def segment(self, inp: FragmentInput, features: list[Tensor], recon: ReconOutput,
                view_logits: Tensor | None = None) -> PanopticOutput:
        """`view_logits`: the views' class logits (`view_semantics`), computed when needed
        and not given."""
        if view_logits is None and self.config.mono_semantics:
            view_logits = (recon.view_logits if recon.view_logits is not None
                           else self.view_semantics(features, inp.images))
        return self.panoptic(inp, features, recon, view_logits)

    def forward(self, inp: FragmentInput, state: ReconState,
                targets: list[LevelTargets] | None = None, stage: str = "all"
                ) -> tuple[NetworkOutput, ReconState]:
        """One fragment. `stage="depth_prior"` runs the backbone, the depth prior and the
        cues' image heads only (the paper's first training stage, plus the per-view depth
        and classes); "semantic_cue" runs the backbone without autograd and the semantic
        cue's image head (training that head alone on a trained network); "queries" runs
        everything but the panoptic head without autograd (training its mask-transformer
        queries alone, `PanopticHead.query_parameters`), and so does "panoptic" (training
        the whole panoptic head on a trained network); "all" runs everything."""
        if stage not in ("all", "depth_prior", "semantic_cue", "queries", "panoptic"):
            raise ValueError(f"stage must be 'all', 'depth_prior', 'semantic_cue', "
                             f"'queries' or 'panoptic', got {stage!r}")
        if stage in ("queries", "panoptic"):
            with torch.no_grad():
                features = self.encode(inp.images)
                prior = self.prior(inp, features)
                depth_m, view_sem = self.view_cues(inp.images, features)
                recon, state = self.reconstruct(inp, features, prior, state, targets, depth_m)
            panoptic = self.segment(inp, features, recon, view_sem)
            return NetworkOutput(prior, recon, panoptic, depth_m, view_sem), state
        if stage == "semantic_cue":
            if self.panoptic.view_head is None:
                raise ValueError("stage 'semantic_cue' needs a model with the semantic cue")
            with torch.no_grad():
                features = self.encode(inp.images)
            return NetworkOutput(None, None, None, None, self.view_semantics(features)), state
        features = self.encode(inp.images)
        prior = self.prior(inp, features)
        depth_m, view_sem = self.view_cues(inp.images, features)
        if stage == "depth_prior":
            return NetworkOutput(prior, None, None, depth_m, view_sem), state
        # The depth cue's loss is on the prediction; the levels see the sensor's depth.
        predicted = depth_m
        recon, state = self.reconstruct(inp, features, prior, state, targets, depth_m)
        panoptic = self.segment(inp, features, recon, view_sem)
        return NetworkOutput(prior, recon, panoptic, predicted, view_sem), state

    def losses(self, out: NetworkOutput, targets: list[LevelTargets],
               view_depth_m: Tensor | None = None,
               view_semantic: Tensor | None = None) -> dict[str, Tensor]:
        """All losses of one fragment and their weighted `total` (paper eq. 7, plus the
        depth cue's `depth_cue` when the model has one and `view_depth_m` is given, and
        the semantic cue's `semantic_cue` likewise with `view_semantic`).

        Args:
            targets: coarse, medium, fine `LevelTargets` over the fragment's FBV.
            view_depth_m: (V, 1, h, w) float ground-truth depth of the views, metres, 0
                where unknown; None: no depth-cue loss.
            view_semantic: (V, h, w) int64 ScanNet-20 training ids of the views' pixels,
                -1 where no benchmark class; None: no semantic-cue loss.
        """
        w = self.config.loss
        losses: dict[str, Tensor] = {}
        total: Tensor | float = 0.0
        if out.prior is not None:
            t = targets[self._prior_level()]
            c = out.prior.coords
            l_d = depth_prior_loss(out.prior.logits, t.tsdf[c[:, 0], c[:, 1], c[:, 2]],
                                   t.observed[c[:, 0], c[:, 1], c[:, 2]],
                                   self.config.depth_prior.loss)
            losses["depth"] = l_d
            total = w.depth * l_d
        if out.depth_m is not None and view_depth_m is not None:
            losses["depth_cue"] = depth_loss(out.depth_m, view_depth_m)
            total = total + w.depth_cue * losses["depth_cue"]
        if out.view_semantic_logits is not None and view_semantic is not None:
            losses["semantic_cue"] = semantic_loss_2d(out.view_semantic_logits, view_semantic,
                                                      self.config.panoptic.semantic_balance)
            total = total + w.semantic_cue * losses["semantic_cue"]
        if out.recon is not None:
            rl = recon_losses(out.recon, targets, bands=self.config.recon.bands,
                              unobserved_as_empty=self.config.recon.unobserved_as_empty)
            losses.update(rl)
            total = total + w.occupancy * rl["occ"] + w.tsdf * rl["tsdf"]
        if out.panoptic is not None:
            fine = targets[-1]
            pc = out.panoptic.coords
            sem = fine.semantic[pc[:, 0], pc[:, 1], pc[:, 2]].long()
            ins = fine.instance[pc[:, 0], pc[:, 1], pc[:, 2]].long()
            pl = panoptic_loss(out.panoptic, sem, ins, self.config.panoptic)
            losses.update({f"pan_{k}": v for k, v in pl.items()})
            # panoptic_loss weighs mask and class with the head's own weights; the network
            # applies the paper's lambda_M and lambda_C here so that one place holds them.
            total = (total + w.mask * pl["mask"] + w.cls * pl["cls"]
                     + self.config.panoptic.semantic_weight * pl["sem"])
        if not isinstance(total, Tensor):  # stage semantic_cue without label images
            total = out.view_semantic_logits.sum() * 0.0 if (
                out.view_semantic_logits is not None) else torch.zeros(())
        losses["total"] = total
        return losses

    def widen_weights(self, weights: dict[str, Tensor], stored: ModelConfig
                      ) -> dict[str, Tensor]:
        """Weights of a model without the depth cue, fitted to this one with it: every
        recon level's input layer gets zero columns for the cue's channels, so the widened
        network computes what the stored one did (the new depth head is left to its
        initial values, see `load_weights(allow_missing=True)`). With the cue network
        (`ModelConfig.mono`), the heads it replaces (`depth_head.*`, and
        `panoptic.view_head.*` when it gives the classes) are dropped. Anything else
        unchanged.
        """
        own = self.state_dict()
        replaced = [p for p, gone in (("depth_head.", self.config.mono_depth),
                                      ("panoptic.view_head.", self.config.mono_semantics),
                                      ("mono.depth.", self.mono is not None
                                       and self.mono.depth is None),
                                      ("mono.semantic.", self.mono is not None
                                       and self.mono.semantic is None))
                    if gone]
        if replaced:
            weights = {k: v for k, v in weights.items()
                       if not (k.startswith(tuple(replaced)) and k not in own)}
        weights = self._narrow_panoptic(weights, stored)
        if stored.recon.depth_cue or not self.config.recon.depth_cue:
            return weights
        out = dict(weights)
        for i, level in enumerate(self.recon.levels):
            key = f"recon.levels.{i}.inp.weight"
            if key not in out:
                continue
            w = out[key]
            cue = level.inp.in_features - w.shape[1]
            parent = level.parent_channels + 2 if level.parent_channels else 0
            at = w.shape[1] - parent  # the cue goes after the image features and count
            if cue <= 0:
                continue
            out[key] = torch.cat([w[:, :at], w.new_zeros(w.shape[0], cue), w[:, at:]], 1)
        return out

    def _narrow_panoptic(self, weights: dict[str, Tensor], stored: ModelConfig
                         ) -> dict[str, Tensor]:
        """Weights of a panoptic head that fused voxel and image features, fitted to this
        one that reads only one of them (`PanopticConfig.features_from`, Table V): the
        other part's layers (and the semantic cue's, without images) are dropped and
        each fusion layer keeps the columns of the part it still reads, so that it
        computes what the stored head did with the other part's features at zero."""
        mine, theirs = self.config.panoptic.features_from, stored.panoptic.features_from
        if mine == theirs or theirs != "both":
            return weights
        d = self.config.panoptic.hidden
        gone = ["panoptic.image_attn." if mine == "voxels" else "panoptic.voxel_proj."]
        if not self.panoptic.uses_semantic_cue:
            gone += ["panoptic.cue_gain", "panoptic.view_head."]
        out = {k: v for k, v in weights.items() if not k.startswith(tuple(gone))}
        # `PanopticHead._scale` concatenates the voxel part first, then the image part.
        cols = slice(0, d) if mine == "voxels" else slice(d, 2 * d)
        for k, v in weights.items():
            if k.startswith("panoptic.fuse.") and k.endswith(".weight") and v.shape[1] == 2 * d:
                out[k] = v[:, cols].clone()
        return out

    # -- helpers ------------------------------------------------------------------------
    def _prior_level(self) -> int:
        factor = self.config.depth_prior.level_factor
        factors = tuple(self.config.recon.level_factors)
        if factor not in factors:
            raise ValueError(f"depth-prior level factor {factor} is not a recon level "
                             f"{factors}")
        return factors.index(factor)

    @torch.no_grad()
    def _coarse_in_view(self, inp: FragmentInput) -> Tensor:
        coarse: VoxelGrid = inp.fbv.coarser(self.config.recon.level_factors[0])
        coords = coarse.all_indices(device=inp.images.device)
        views = project_to_views(coarse.centers(coords).to(inp.images.device),
                                 inp.world_from_cam, inp.intrinsics, inp.image_size, 1,
                                 self.config.max_depth_m)
        return coords[views.valid.any(0)]
