"""The fragment stages (EPRecon sec. IV): "depth_prior", "all", "semantic_cue",
"queries" and "panoptic", run by the shared training loop (`eprecon.train.trainer`),
resumable, optionally data-parallel.

    result = train(TrainConfig(data_dir="data/train", out_dir="runs/prior",
                               stage="depth_prior", max_steps=2000))
    result = train(TrainConfig(data_dir="data/train", out_dir="runs/all", stage="all",
                               init="runs/prior/final.safetensors", max_steps=20000))

Stages: "depth_prior" trains the backbone and the depth prior alone, with the image heads
of the depth and semantic cues where the model has them (the recon and the rest of the
panoptic head are not run and get no gradient); "all" trains the rest with the depth prior
frozen (requires_grad False AND eval mode, so its BatchNorm statistics stay those of stage
1). By default the depth prior is frozen in stage "all" when it starts from `init` (stage
1's checkpoint); the backbone keeps training (its depth-prior loss still reaches it, which
keeps its features fit for the frozen prior) unless `freeze_backbone`.

Order: a step takes `accumulation_steps` consecutive fragments of the epoch's sequence
(`FragmentDataset.epoch_sequence`: scenes shuffled per epoch, fragments in order); the
scene state (`ReconState`) is carried from fragment to fragment, detached (truncated
back-propagation through the GRU fusion), and reset at each new scene and each epoch.
Every rank's carried state is in the checkpoint, so a resumed run goes on inside a scene
as if it had never stopped.

The run folder holds what the trainer writes (`eprecon.train.trainer`); train.csv has a
row per step (step, epoch, position, lr, grad_norm, seconds, losses), val.csv a row per
validation (every `val_every_steps`, at each epoch's end and after the last step: step,
epoch, fragments, losses, `metric_*` of the `val_metrics_fn`). best.safetensors ranks
validations by the eval F-score when scenes are scored, else by the validation loss; its
config has the fine threshold the validation chose, if it did.

A resumed run takes its length and schedule from the config it is given (a larger
`max_steps` extends a finished run); the model config, stage and number of processes
must be the checkpoint's.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel

from eprecon.config import check_choices
from eprecon.data.frames import DataError
from eprecon.geometry.mvs import MvsConfig
from eprecon.model.checkpoint import CheckpointError, load_weights, read_checkpoint
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.panoptic.config import FeaturesFrom
from eprecon.model.presets import get_preset
from eprecon.model.types import FragmentInput, LevelTargets, ReconState, SparseState
from eprecon.train.dataset import AugmentConfig, FragmentDataset, FragmentSample
from eprecon.train.schedule import LrSchedule, Schedule
from eprecon.train.sweep_input import SweepInput
from eprecon.train.trainer import (
    Device,
    RunSettings,
    Stage,
    StageContext,
    TrainResult,
    run_training,
)

log = logging.getLogger(__name__)

__all__ = ["STAGES", "FragmentStage", "StageName", "TrainConfig", "sample_to", "train",
           "validation_losses"]

StageName = Literal["depth_prior", "all", "semantic_cue", "queries", "panoptic"]
STAGES: tuple[str, ...] = typing.get_args(StageName)
# Stages that train one part of a finished network (`init`), the rest frozen.
_PART_STAGES = ("semantic_cue", "queries", "panoptic")

# (model, validation dataset, step) -> {metric name: value}; see `train`.
ValMetricsFn = Callable[[EPRecon, FragmentDataset, int], dict[str, float]]


@dataclass(frozen=True)
class TrainConfig:
    """One training run of a fragment stage.

    Attributes:
        data_dir: dataset folder (scene folders with ground truth, splits.json).
        out_dir: where checkpoints and logs go; a run there is resumed.
        preset: model preset (`eprecon.model.presets`).
        stage: "depth_prior" (stage 1), "all" (stage 2), or "semantic_cue" (the semantic
            cue's image head alone, everything else frozen, from `init`: a head trained
            on the features of a finished network; ~1 s a step on 1 thread here,
            against ~6 s for a stage-2 step on 2), or "queries" (the panoptic head's
            mask-transformer queries alone, `PanopticHead.query_parameters`, on the voxels
            and features of a finished network, everything else frozen, from `init`), or
            "panoptic" (the whole panoptic head likewise: what the Table V rows of
            `features_from` retrain).
        init: weights to start from (stage 2: stage 1's final.safetensors); None: the
            preset's initial values. Ignored when resuming (the run's own checkpoint
            wins).
        gt_root: ground-truth root when made with `make-gt --out` (GT_ROOT/SCENE/ and
            GT_ROOT/splits.json); None: the ground truth lies in each scene folder
            (SCENE/gt/, with DATA/splits.json).
        epochs: the run's length in epochs (passes over the train split); None: as many
            as `max_steps` takes (`resolved`).
        max_steps: the run's length in optimizer steps; None: those of `epochs`
            (`resolved`). At least one of the two; with both, whichever ends first
            (`resolved`: the steps of the shorter). The learning-rate schedule spans the
            run.
        lr: peak learning rate (AdamW).
        warmup_steps: optimizer steps of linear warm-up from 0.
        schedule: after the warm-up, "cosine" (to `min_lr_ratio * lr`), "step"
            (x `step_gamma` every `step_every` steps) or "constant".
        min_lr_ratio: schedule "cosine": the last step's learning rate, as a fraction of
            `lr`.
        step_every: schedule "step": optimizer steps between two decays; None: thirds of
            the run (`resolved` spells it out; the other schedules do not use it).
        step_gamma: schedule "step": the factor of each decay.
        weight_decay: AdamW's decoupled decay, for weights of 2 or more dimensions only
            (biases and norm scales are not decayed).
        grad_clip: global gradient-norm clip (<= 0: none).
        accumulation_steps: fragments per optimizer step (gradients summed, each
            fragment's loss divided by the group size).
        threads: torch threads; None: leave torch's setting (`resolved`: torch's count).
        seed: model initialisation, scene order and augmentation.
        checkpoint_every_steps: optimizer steps between periodic checkpoints (the last
            one is always written).
        time_budget_s: stop cleanly, with a checkpoint, before this many seconds pass.
        val_every_steps: validate every this many optimizer steps (0: only at each
            epoch's end and after the last step).
        val_max_fragments: cap on validation fragments; None: the whole val split
            (`resolved`: its number of fragments).
        augment: training augmentation (None: none).
        image_size: (H, W) pixels, override of the preset's; None: the preset's
            (`resolved`).
        use_depth_prior: override of the preset's `use_depth_prior`; None: the preset's
            (`resolved`). False trains reconstruction from every in-view coarse voxel (a
            superset of any depth prior's selection, so a prior can prune the start at
            inference).
        freeze_depth_prior: stage "all": keep the depth prior as it is (requires_grad
            False, eval mode); None: freeze it when starting from `init` (`resolved`).
            Stage "depth_prior" trains it and stage "semantic_cue" freezes it, whatever
            this says (`resolved`: False and True when None).
        freeze_backbone: stage "all" only: freeze the image backbone too.
        features_from: override of the panoptic head's `features_from` ("both", "voxels"
            or "images", the paper's Table V); None: the model's. From an `init` made with
            "both", the kept part's weights are loaded and the fusion layer keeps its
            columns (`EPRecon.widen_weights`).
        sweep_input: train (and validate) with measured depth: the keyframes' plane-sweep
            depth on disturbed poses, as `eprecon run` gives the network monocular
            (`eprecon.train.sweep_input`); None: without measured depth.
        find_unused_parameters: DDP option (parts of the net may see no voxels on a
            fragment of one rank; see the DDP notes in `train`).
        device: "cpu" or "cuda" (under DDP: cuda:LOCAL_RANK).
        progress: a tqdm progress bar on rank 0.
        resume: resume from out_dir/last.safetensors when it exists (False: start over).

    The stage resolves the None fields that depend on the model, the data or torch
    (`resolved`) before it trains; train_config.json records the resolved config.
    """

    data_dir: str
    out_dir: str
    preset: str = "cpu"
    stage: StageName = "all"
    init: str | None = None
    gt_root: str | None = None
    epochs: int | None = None
    max_steps: int | None = None
    lr: float = 1e-3
    warmup_steps: int = 200
    schedule: Schedule = "cosine"
    min_lr_ratio: float = 0.01
    step_every: int | None = None
    step_gamma: float = 0.1
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    accumulation_steps: int = 1
    threads: int | None = None
    seed: int = 0
    checkpoint_every_steps: int = 100
    time_budget_s: float | None = None
    val_every_steps: int = 0
    val_max_fragments: int | None = None
    augment: AugmentConfig | None = field(default_factory=AugmentConfig)
    image_size: tuple[int, int] | None = None
    use_depth_prior: bool | None = None
    freeze_depth_prior: bool | None = None
    freeze_backbone: bool = False
    features_from: FeaturesFrom | None = None
    sweep_input: SweepInput | None = None
    find_unused_parameters: bool = True
    device: Device = "cpu"
    progress: bool = True
    resume: bool = True

    def __post_init__(self) -> None:
        check_choices(self)
        if self.epochs is None and self.max_steps is None:
            raise ValueError("give epochs or max_steps (or both)")
        for name in ("epochs", "max_steps", "step_every", "val_max_fragments", "threads"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"{name} must be a positive integer or None, got {v!r}")
        for name in ("warmup_steps", "val_every_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
        for name in ("accumulation_steps", "checkpoint_every_steps"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be positive, got {self.lr}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not 0 <= self.min_lr_ratio <= 1 or not 0 < self.step_gamma <= 1:
            raise ValueError("min_lr_ratio must be in [0, 1] and step_gamma in (0, 1]")
        if not math.isfinite(self.grad_clip):
            raise ValueError(f"grad_clip must be finite, got {self.grad_clip}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be positive, got {self.time_budget_s}")
        if self.image_size is not None:
            size = tuple(int(v) for v in self.image_size)
            if len(size) != 2 or min(size) < 1:
                raise ValueError(f"image_size must be (H, W), got {self.image_size}")
            object.__setattr__(self, "image_size", size)

    def model_config(self) -> ModelConfig:
        """The network this run trains: the preset's (stages "semantic_cue" and "queries"
        with `init`: init's own, the finished network whose one part they train; stage
        "all" with an `init` that has a cue network or a scene refiner, parts of its own
        stages: init's own too, so that they come along, frozen, and a fine-tuned file is
        still the whole network), with `image_size` and `use_depth_prior` where given (a
        resumed run's checkpoint must hold the same)."""
        init = None if self.init is None else read_checkpoint(self.init).config
        if init is not None and (self.stage in _PART_STAGES or (
                self.stage == "all" and (init.mono is not None or init.refiner is not None))):
            mcfg = init
        else:
            mcfg = get_preset(self.preset)
        if self.image_size is not None:
            mcfg = dataclasses.replace(mcfg, image_size=tuple(self.image_size))
        if self.use_depth_prior is not None:
            mcfg = dataclasses.replace(mcfg, use_depth_prior=bool(self.use_depth_prior))
        if self.features_from is not None:
            mcfg = dataclasses.replace(mcfg, panoptic=dataclasses.replace(
                mcfg.panoptic, features_from=self.features_from))
        return mcfg

    def resolved(self, model: ModelConfig, epoch_steps: Callable[[int], int],
                 val_fragments: int | None) -> TrainConfig:
        """This config with every None that depends on something else spelled out:
        `image_size` and `use_depth_prior` the model's; `freeze_depth_prior` the stage's
        rule; `max_steps` the run's length in optimizer steps (with `epochs` too, the
        shorter of the two), `epochs` when None the epochs that length reaches into;
        `step_every` (schedule "step") a third of that length; `threads` torch's count
        now; `val_max_fragments` the val split's fragments. The run is the same with
        either; a resolved config resolves to itself.

        Args:
            model: the network the run trains (`model_config()`).
            epoch_steps: the optimizer steps of epoch e (0-based) of the train split,
                at least 1.
            val_fragments: the val split's fragments; None where this process does not
                validate (or there is no val split): `val_max_fragments` stays as given.
        Raises:
            ValueError: an epoch without steps.
        """
        # Epochs until the given length (either or both) is reached.
        epochs, steps = self.epochs, self.max_steps
        total, e = 0, 0
        while (epochs is None or e < epochs) and (steps is None or total < steps):
            n = epoch_steps(e)
            if n < 1:
                raise ValueError(f"epoch {e} of the train split has no steps")
            total, e = total + n, e + 1
        length = total if steps is None else min(steps, total)
        freeze = self.freeze_depth_prior
        if freeze is None:
            freeze = {"depth_prior": False, "all": self.init is not None,
                      "semantic_cue": True, "queries": True, "panoptic": True}[self.stage]
        return dataclasses.replace(
            self, image_size=tuple(model.image_size),
            use_depth_prior=bool(model.use_depth_prior), freeze_depth_prior=freeze,
            epochs=e if epochs is None else epochs, max_steps=length,
            step_every=self.lr_schedule().resolved(length).step_every,
            threads=self.threads if self.threads is not None else torch.get_num_threads(),
            val_max_fragments=(self.val_max_fragments if self.val_max_fragments is not None
                               else val_fragments))

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown train settings {sorted(unknown)}")
        data = dict(data)
        if isinstance(data.get("augment"), dict):
            data["augment"] = AugmentConfig(**data["augment"])
        if data.get("image_size") is not None:
            data["image_size"] = tuple(data["image_size"])
        if isinstance(data.get("sweep_input"), dict):
            sweep = dict(data["sweep_input"])
            mvs = dict(sweep.get("mvs", {}))
            if "size" in mvs:
                mvs["size"] = tuple(mvs["size"])
            data["sweep_input"] = SweepInput(**{**sweep, "mvs": MvsConfig(**mvs)})
        return cls(**data)

    def lr_schedule(self) -> LrSchedule:
        return LrSchedule(self.lr, self.warmup_steps, self.schedule, self.min_lr_ratio,
                          self.step_every, self.step_gamma)

    def run_settings(self) -> RunSettings:
        """The trainer's settings of this run: a row every step, validation as
        `val_every_steps` says (and at each epoch's end)."""
        return RunSettings(
            out_dir=self.out_dir, stage=self.stage, schedule=self.lr_schedule(),
            weight_decay=self.weight_decay, grad_clip=self.grad_clip,
            checkpoint_every=self.checkpoint_every_steps, val_every=self.val_every_steps,
            log_every=1, time_budget_s=self.time_budget_s, threads=self.threads,
            device=self.device, progress=self.progress, resume=self.resume,
            data_parallel=True)


def sample_to(sample: FragmentSample, device: torch.device) -> FragmentSample:
    """The sample with its tensors on `device`."""
    if device.type == "cpu":
        return sample
    inp = sample.input
    moved = FragmentInput(inp.images.to(device), inp.intrinsics.to(device),
                          inp.world_from_cam.to(device), inp.fbv, inp.fragment_index,
                          None if inp.depth_m is None else inp.depth_m.to(device))
    targets = [LevelTargets(t.tsdf.to(device), t.observed.to(device), t.semantic.to(device),
                            t.instance.to(device)) for t in sample.targets]
    depth = None if sample.view_depth_m is None else sample.view_depth_m.to(device)
    labels = None if sample.view_semantic is None else sample.view_semantic.to(device)
    return dataclasses.replace(sample, input=moved, targets=targets, view_depth_m=depth,
                               view_semantic=labels)


def _state_tensors(state: ReconState, rank: int) -> dict[str, Tensor]:
    out = {}
    for i, s in enumerate(state.levels):
        out[f"recon.{rank}.{i}.coords"] = s.coords.detach().cpu()
        out[f"recon.{rank}.{i}.feats"] = s.feats.detach().cpu()
    return out


def _state_from(tensors: dict[str, Tensor], rank: int, levels: int,
                device: torch.device) -> ReconState:
    return ReconState(tuple(SparseState(tensors[f"recon.{rank}.{i}.coords"].to(device),
                                        tensors[f"recon.{rank}.{i}.feats"].to(device))
                            for i in range(levels)))


def validation_losses(model: EPRecon, dataset: FragmentDataset, stage: str = "all",
                      device: torch.device | str = "cpu", max_fragments: int | None = None
                      ) -> dict[str, float]:
    """Mean losses over a dataset's fragments (scene state carried within each scene),
    in eval mode, without gradients. The model is left in eval mode.

    Returns:
        {loss name: mean value, "fragments": count}.
    """
    device = torch.device(device)
    was = model.training
    model.eval()
    sums: dict[str, float] = {}
    n = 0
    with torch.no_grad():
        for scene, fragments in dataset.scene_sequences():
            state = ReconState()
            for index in fragments:
                if max_fragments is not None and n >= max_fragments:
                    break
                sample = sample_to(dataset.load(scene, index), device)
                out, state = model(sample.input, state, sample.targets, stage=stage)
                for k, v in model.losses(out, sample.targets, sample.view_depth_m,
                                         sample.view_semantic).items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                n += 1
    if was:
        model.train()
    return {**{k: v / max(n, 1) for k, v in sums.items()}, "fragments": float(n)}


class FragmentStage(Stage):
    """Stages depth_prior, all and semantic_cue: fragments of the training scenes in the
    epoch's order, the scene state carried between them (see the module docstring)."""

    # The sums over levels and heads; train.csv has each level's too.
    train_curves = ("total", "depth", "depth_cue", "semantic_cue", "occ", "tsdf", "pan_mask",
                    "pan_cls", "pan_sem")
    val_curves = (("total", "val total", 1.0),)

    def __init__(self, cfg: TrainConfig, ctx: StageContext,
                 val_metrics_fn: ValMetricsFn | None) -> None:
        self.cfg, self.info, self.device = cfg, ctx.info, ctx.device
        self.val_metrics_fn = val_metrics_fn
        self.title = f"EPRecon {cfg.preset}, stage {cfg.stage}"
        mcfg = cfg.model_config()
        self.model_config: ModelConfig = mcfg
        # Depth / label images only when the model has a depth / semantic cue to supervise.
        # The cue network's cues are trained in its own stage (`eprecon.train.mono`).
        depth = mcfg.recon.depth_cue and cfg.stage not in _PART_STAGES \
            and not mcfg.mono_depth
        labels = (mcfg.panoptic.semantic_cue and not mcfg.mono_semantics
                  and mcfg.panoptic.features_from != "voxels")
        self.data = FragmentDataset(cfg.data_dir, "train", mcfg.image_size, cfg.augment,
                                    cfg.seed, cfg.gt_root, load_depth=depth,
                                    load_labels=labels, sweep_input=cfg.sweep_input)
        if len(self.data) == 0:
            raise DataError(cfg.data_dir, "no training fragments (train split empty?)")
        if self.data.levels != tuple(mcfg.recon.level_factors):
            raise DataError(cfg.data_dir, f"ground-truth levels {self.data.levels} differ "
                                          f"from the model's {tuple(mcfg.recon.level_factors)}")
        self.val = None
        if self.info.is_main:
            val = FragmentDataset(cfg.data_dir, "val", mcfg.image_size, None, cfg.seed,
                                  cfg.gt_root, load_depth=depth, load_labels=labels,
                                  sweep_input=cfg.sweep_input)
            self.val = val if len(val) else None
        # Every epoch splits the same scenes across the ranks: with fewer train scenes
        # than ranks, every epoch leaves a rank without fragments.
        if not self._sequence(0):
            raise DataError(cfg.data_dir, f"epoch 0 gives rank {self.info.rank} no "
                                          f"fragments (fewer train scenes than ranks?)")
        self.cfg = cfg = cfg.resolved(mcfg, self._steps_in,
                                      None if self.val is None else len(self.val))
        torch.manual_seed(cfg.seed)
        self.model = self.module = EPRecon(mcfg).to(self.device)
        self.frozen = self._freeze()
        self.no_depth_scenes: set[str] = set()
        self.no_label_scenes: set[str] = set()
        ckpt = ctx.resume
        if ckpt is not None:
            if ckpt.config != mcfg:
                raise CheckpointError(ckpt.path, f"holds a run of another model config "
                                                 f"({ckpt.config.name}): use another out_dir")
            load_weights(self.module, ckpt.path)
        elif cfg.init is not None:
            # A new part (e.g. a head the init file predates) starts from its initial
            # values; anything that exists in both must fit exactly.
            stored = load_weights(self.module, cfg.init, allow_missing=True)
            if stored != mcfg:
                log.warning("%s was made with another model config (%s); shapes match, "
                            "training with preset %s", cfg.init, stored.name, cfg.preset)
        self.net: nn.Module = self.module
        if self.info.distributed:
            self.net = DistributedDataParallel(
                self.module, device_ids=[self.device.index] if self.device.type == "cuda"
                else None, find_unused_parameters=cfg.find_unused_parameters)
        self.epoch, self.position = 0, 0
        self.seq = self._sequence(0)
        self.prev_scene: str | None = None
        self.state = ReconState()

    # -- set-up
    def _freeze(self) -> list[nn.Module]:
        """Set requires_grad per stage; returns the modules kept in eval mode."""
        cfg, m = self.cfg, self.module
        # The cue network trains in stage mono only (`eprecon.train.mono`): frozen here,
        # its batch-norm statistics included. So does the scene refiner (stage refiner,
        # `eprecon.train.refiner`): the fragment forward never runs it.
        mono = [part for part in (m.mono, m.refiner) if part is not None]
        for part in mono:
            part.requires_grad_(False)
        if cfg.stage == "depth_prior":
            # Not run in this stage: no gradient, not in the optimizer, ignored by DDP.
            for part in (m.recon, m.panoptic):
                part.requires_grad_(False)
            if m.panoptic.view_head is not None:
                # The semantic cue's image head trains here with the backbone.
                m.panoptic.view_head.requires_grad_(True)
            return mono
        if cfg.stage == "semantic_cue":
            # The semantic cue's image head alone, on the features of a trained network
            # (which the forward computes without autograd): nothing else changes, so
            # the rest of the file stays what it was.
            m.requires_grad_(False)
            if m.panoptic.view_head is None:
                raise ValueError(f"stage semantic_cue needs a model with the semantic cue; "
                                 f"preset {cfg.preset} has none")
            m.panoptic.view_head.requires_grad_(True)
            return [part for part in (m.backbone, m.depth_prior, m.recon, m.depth_head)
                    if part is not None] + mono
        if cfg.stage in ("queries", "panoptic"):
            m.requires_grad_(False)
            for p in (m.panoptic.query_parameters() if cfg.stage == "queries"
                      else m.panoptic.parameters()):
                p.requires_grad_(True)
            return [part for part in (m.backbone, m.depth_prior, m.recon, m.depth_head)
                    if part is not None] + mono
        frozen: list[nn.Module] = list(mono)
        if cfg.freeze_depth_prior:
            frozen.append(m.depth_prior)
        if cfg.freeze_backbone:
            frozen.append(m.backbone)
        for part in frozen:
            part.requires_grad_(False)
        return frozen

    def train_mode(self) -> None:
        self.net.train()
        for part in self.frozen:
            part.eval()  # BatchNorm keeps the statistics of the stage that trained it

    def _sequence(self, epoch: int) -> list[tuple[str, int]]:
        return self.data.epoch_sequence(epoch, self.info.rank, self.info.world_size)

    def _steps_in(self, epoch: int) -> int:
        n = len(self.data.epoch_sequence(epoch, 0, self.info.world_size))
        return math.ceil(n / self.cfg.accumulation_steps)

    def total_steps(self) -> int:
        assert self.cfg.max_steps is not None  # resolved
        return self.cfg.max_steps

    def run_config(self) -> dict[str, Any]:
        return self.cfg.to_dict()

    # -- the data order
    def exhausted(self) -> bool:
        assert self.cfg.epochs is not None  # resolved
        return self.epoch >= self.cfg.epochs

    def epoch_ends_next(self) -> bool:
        return self.position + self.cfg.accumulation_steps >= len(self.seq)

    def log_columns(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position}

    order = log_columns

    def advance(self) -> None:
        if self.position >= len(self.seq):
            self.epoch, self.position = self.epoch + 1, 0
            self.seq = self._sequence(self.epoch)
            self.prev_scene = None
            self.state = ReconState()

    def state_tensors(self) -> dict[str, Tensor]:
        return _state_tensors(self.state, self.info.rank)

    def checkpoint_meta(self, rank_tensors: list[dict[str, Tensor]]) -> dict[str, Any]:
        levels = [sum(1 for k in s if k.endswith(".coords")) for s in rank_tensors]
        return {"epoch": self.epoch, "position": self.position, "recon_levels": levels}

    def restore(self, meta: dict[str, Any], tensors: dict[str, Tensor]) -> None:
        self.epoch, self.position = int(meta["epoch"]), int(meta["position"])
        levels = meta.get("recon_levels") or [0] * self.info.world_size
        self.state = _state_from(tensors, self.info.rank, int(levels[self.info.rank]),
                                 self.device)
        self.seq = self._sequence(self.epoch)
        if self.position >= len(self.seq) and self.position:
            self.epoch, self.position = self.epoch + 1, 0
            self.seq = self._sequence(self.epoch)
        n = len(self.seq)
        self.prev_scene = self.seq[self.position - 1][0] if 0 < self.position <= n else None
        if self.prev_scene is None:
            self.state = ReconState()

    # -- a step
    def step(self, step: int) -> tuple[dict[str, Tensor], bool]:
        """The forward and backward of `accumulation_steps` consecutive fragments (each
        loss divided by the group size)."""
        cfg = self.cfg
        group = self.seq[self.position:self.position + cfg.accumulation_steps]
        n = len(group)
        sums: dict[str, Tensor] = {}
        prev_scene = self.prev_scene
        for j, (scene, index) in enumerate(group):
            if scene != prev_scene:
                self.state = ReconState()
            sample = sample_to(self.data.load(scene, index, self.epoch), self.device)
            if (sample.view_depth_m is None and self.module.depth_head is not None
                    and cfg.stage not in _PART_STAGES
                    and scene not in self.no_depth_scenes):
                self.no_depth_scenes.add(scene)
                log.warning("%s has no depth images: the depth cue's head gets no loss on "
                            "its fragments", scene)
            if (sample.view_semantic is None and self.module.panoptic.view_head is not None
                    and scene not in self.no_label_scenes):
                self.no_label_scenes.add(scene)
                log.warning("%s has no label images: the semantic cue's head gets no loss "
                            "on its fragments", scene)
            sync = j == n - 1 or not self.info.distributed
            ctx = contextlib.nullcontext() if sync else self.net.no_sync()  # type: ignore
            with ctx:
                out, state = self.net(sample.input, self.state, sample.targets, stage=cfg.stage)
                loss = self.module.losses(out, sample.targets, sample.view_depth_m,
                                          sample.view_semantic)
                (loss["total"] / n).backward()
            self.state = state.detached()
            prev_scene = scene
            for k, v in loss.items():
                sums[k] = sums.get(k, torch.zeros((), device=self.device)) + v.detach() / n
        self.prev_scene = group[-1][0]
        self.position += n
        return sums, self.position >= len(self.seq)

    # -- validation
    def validate(self, step: int) -> dict[str, float] | None:
        if self.val is None:
            return None
        row: dict[str, Any] = {"epoch": self.epoch}
        vals = validation_losses(self.module, self.val, self.cfg.stage, self.device,
                                 self.cfg.val_max_fragments)
        row["fragments"] = int(vals.pop("fragments"))
        if "total" in vals:
            row["total"] = vals.pop("total")
        row.update(vals)
        if self.val_metrics_fn is not None:
            self.module.eval()
            with torch.no_grad():
                row.update({f"metric_{k}": float(v) for k, v in
                            self.val_metrics_fn(self.module, self.val, step).items()})
        return row

    def best_score(self, row: dict[str, float]) -> float | None:
        """The eval F-score when scenes are scored, else minus the validation loss."""
        return row.get("metric_fscore", -row["total"] if "total" in row else None)

    def best_config(self, row: dict[str, float]) -> ModelConfig:
        # A validation that chose a fine threshold (`scene_metrics` over several) leaves
        # the best file with it, so that the file is deployable as it scored.
        chosen = row.get("metric_fine_threshold")
        if chosen is None or not math.isfinite(chosen):
            return self.model_config
        return dataclasses.replace(self.model_config, recon=dataclasses.replace(
            self.model_config.recon, fine_occ_threshold=float(chosen)))


def train(config: TrainConfig, val_metrics_fn: ValMetricsFn | None = None,
          say: Callable[[str], None] | None = None) -> TrainResult:
    """Run (or resume) training as `config` says; see the module docstring.

    Args:
        config: the run.
        val_metrics_fn: optional hook called at each validation on rank 0, after the
            validation losses, as `val_metrics_fn(model, val_dataset, step)` with the
            model in eval mode under `torch.no_grad()`; its {name: value} are logged to
            val.csv as `metric_<name>` (`eprecon.train.validate.scene_metrics`: whole
            validation scenes scored by `eprecon eval`).
        say: progress messages (a line per step without the progress bar; default:
            logging at INFO).

    Data parallelism: started by torchrun (WORLD_SIZE > 1) the model is wrapped in
    DistributedDataParallel (gloo on CPU, nccl on CUDA), with `find_unused_parameters`
    as configured: a level that gets no voxels on a fragment still runs its (empty)
    convolutions, but the option keeps DDP safe when a part of the graph is skipped.
    Scenes are split across ranks; rank 0 alone validates, logs and writes files; all
    ranks return a result.

    Raises:
        DataError: bad or missing data / ground truth.
        CheckpointError: an unusable `init` or resume checkpoint.
    """
    return run_training(config.run_settings(),
                        lambda ctx: FragmentStage(config, ctx, val_metrics_fn), say)
