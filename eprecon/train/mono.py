"""Training of the cue network (`eprecon.model.mono`) on 2D targets: `eprecon train --stage
mono`.

The cue network learns each view's depth (L1 of log depth against the depth images) and
classes (class-balanced cross-entropy against the label images) from single images, in
random batches drawn from every training scene: dense targets, so that it learns in
minutes what the 3D losses teach in hours. Only `model.mono` trains; every other weight of
the model (from `init`) is written back unchanged, so the result is a whole network that
`eprecon eval` and stage `all` take as they are.

    result = train_mono(MonoTrainConfig(data_dir="data/train", out_dir="runs/mono",
                                        init="weights/eprecon_cpu.safetensors", max_steps=4000))

Augmentation: horizontal flips, brightness / contrast jitter and, optionally
(`segment_colour`), every class's region of a view recoloured on its own
(`segment_colours`), so that colours a room keeps in every view cannot stand in for
shapes.

Images are resized exactly as a fragment's are (`eprecon.inference.resize_view` to the
model's image size; the cue network resizes on from there itself), and held in memory as
uint8 (~230 KB a view at 240 x 320). The shared training loop (`eprecon.train.trainer`)
runs the stage: it resumes from `out_dir/last.safetensors` (weights, optimizer, step and
the batch generator's state); `train.csv` logs the losses' means every `log_every` steps,
`val.csv` every validation (`mono_metrics`); best.safetensors holds the weights of the
lowest validation loss.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from eprecon.data.frames import DataError
from eprecon.inference import resize_view
from eprecon.model.backbone import load_pretrained_encoder
from eprecon.model.checkpoint import CheckpointError, load_weights, read_checkpoint
from eprecon.model.depth_cue import MIN_DEPTH_M, depth_loss
from eprecon.model.efficientnet import WeightsUnavailable
from eprecon.model.mono import MonoConfig
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.presets import get_preset
from eprecon.model.semantic_cue import IGNORE_INDEX, semantic_loss_2d
from eprecon.train.dataset import _SceneFrames, read_splits
from eprecon.train.part import PartStage
from eprecon.train.trainer import (
    RunSettings,
    StageContext,
    TrainResult,
    run_training,
    single_process_settings,
)

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class MonoTrainConfig:
    """One run of the cue network's stage.

    Attributes:
        data_dir: dataset folder (ScanNet-layout scenes with depth / label images and a
            `splits.json`).
        out_dir: checkpoints and logs (a run there is resumed).
        init: the whole network to start from (its other weights are kept as they are);
            None: the preset's network, at its initial values. Its stored config is
            kept, with a cue network added when it has none (`mono`). Ignored when
            resuming (the run's own checkpoint wins).
        preset: the model without `init`; where the cue network's config comes from
            when neither the network started from nor `mono` has one.
        mono: the cue network's config where the network started from (`init`'s stored
            config; without init, the preset's; resuming, the run's own checkpoint) has
            none; None: the preset's, else `MonoConfig()` (`resolved`: the one trained).
        fresh_mono: replace the cue network of the network started from by `mono` (which
            must be given), at its initial values: ImageNet weights for an
            EfficientNet-Lite0 encoder, the seed's for the rest; every other weight of
            `init` is kept. Ignored when resuming.
        max_steps: the run's length in optimizer steps.
        batch_size: views per optimizer step.
        lr: peak learning rate (AdamW).
        warmup_steps: optimizer steps of linear warm-up from 0; then cosine decay.
        min_lr_ratio: the last step's learning rate, as a fraction of `lr`.
        weight_decay: AdamW's decoupled decay, on weights of 2 or more dimensions only.
        grad_clip: global gradient-norm clip (<= 0: none).
        semantic_weight: weight of the class loss against the depth loss (1).
        semantic_balance: class balancing of that loss (`semantic_loss_2d`).
        flip: random horizontal flips (probability 0.5 a view).
        jitter: brightness / contrast factors are drawn in 1 +- jitter per view.
        segment_colour: the probability that a training view's regions of one class
            each get their own random colour (`segment_colours`), drawn anew every time
            the view is drawn. Our generator's materials carry no class information, yet
            a room keeps its materials in every view, so a network can learn a room's
            colours instead of shapes (2026-12-18: voxel mIoU 56 on its own training
            rooms, 20 on new ones); recoloured views leave it only shape and shading.
        val_every: optimizer steps between validations (0: after the last step only).
        log_every: optimizer steps a train.csv row sums up.
        checkpoint_every: optimizer steps between periodic checkpoints.
        val_frame_stride: validate on every this-many-th frame of the val scenes.
        time_budget_s: stop cleanly, with a checkpoint, before this many seconds.
        threads: torch threads; None: leave torch's setting (`resolved`: torch's count).
        seed: the initial values of what is not loaded (a new cue network), batch order
            and augmentation.
    """

    data_dir: str
    out_dir: str
    init: str | None = None
    preset: str = "cpu"
    mono: MonoConfig | None = None
    fresh_mono: bool = False
    max_steps: int = 4000
    batch_size: int = 12
    lr: float = 2e-3
    warmup_steps: int = 100
    min_lr_ratio: float = 0.005
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    semantic_weight: float = 0.5
    semantic_balance: float = 0.5
    flip: bool = True
    jitter: float = 0.2
    segment_colour: float = 0.0
    val_every: int = 500
    log_every: int = 50
    checkpoint_every: int = 250
    val_frame_stride: int = 4
    time_budget_s: float | None = None
    threads: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.fresh_mono and self.mono is None:
            raise ValueError("MonoTrainConfig.fresh_mono needs the new cue network's config "
                             "(mono)")
        for name in ("max_steps", "batch_size", "log_every", "checkpoint_every",
                     "val_frame_stride"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if self.val_every < 0 or self.warmup_steps < 0:
            raise ValueError("val_every and warmup_steps must be >= 0")
        if not self.lr > 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"lr must be > 0 and min_lr_ratio in [0, 1], got {self.lr}, "
                             f"{self.min_lr_ratio}")
        if self.semantic_weight < 0 or not 0 <= self.jitter < 1:
            raise ValueError("semantic_weight must be >= 0 and jitter in [0, 1)")
        if not 0 <= self.segment_colour <= 1:
            raise ValueError(f"segment_colour must be in [0, 1], got {self.segment_colour}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be positive, got {self.time_budget_s}")

    def resolved(self, start: ModelConfig) -> MonoTrainConfig:
        """This config with every None that depends on something else spelled out:
        `mono` the cue network trained (that of `start`, the network the run starts
        from, when it has one; else as `mono` says), `threads` torch's count now. A
        resolved config resolves to itself (for the same `start`).

        Args:
            start: the network the run starts from: the checkpoint resumed, else the
                init file's stored config, else the preset's.
        """
        if self.fresh_mono and self.mono is not None:
            mono = self.mono
        else:
            mono = start.mono or self.mono or get_preset(self.preset).mono or MonoConfig()
        threads = self.threads if self.threads is not None else torch.get_num_threads()
        return dataclasses.replace(self, mono=mono, threads=threads)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def run_settings(self) -> RunSettings:
        """The trainer's settings of this run (warm-up and cosine decay; one process)."""
        return single_process_settings(self, "mono")


@dataclass(frozen=True)
class ViewSet:
    """Single views with their 2D targets, in memory.

    Attributes:
        images: (N, 3, H, W) uint8 RGB at the model's image size.
        depth_m: (N, h, w) float32 metres at the cue network's output size, 0 = unknown.
        labels: (N, h, w) int64 ScanNet-20 training ids there, IGNORE_INDEX = unknown.
        segments: (N, H, W) uint8 the same ids at the image size (255 = unknown), for
            `segment_colours`; None when not loaded.
    """

    images: Tensor
    depth_m: Tensor
    labels: Tensor
    segments: Tensor | None = None

    def __len__(self) -> int:
        return int(self.images.shape[0])


def load_views(data_dir: Path, scenes: list[str], image_size: tuple[int, int],
               target_size: tuple[int, int], frame_stride: int = 1,
               segments: bool = False) -> ViewSet:
    """Every `frame_stride`-th frame of the scenes, resized as fragments are; with
    `segments`, their class ids at the image size too (`ViewSet.segments`).

    Raises:
        DataError: a scene that is not a ScanNet layout with colour and pose files, or an
            unreadable image.
    """

    images, depths, labels, segs = [], [], [], []
    for name in scenes:
        scene_dir = data_dir / name
        frames = _SceneFrames(scene_dir, load_depth=True, load_labels=True)
        if frames.color is None:
            raise DataError(scene_dir, "the cue network trains on ScanNet layouts (colour, "
                                       "depth and label files); this scene is not one")
        ids = np.array(sorted(frames.color))[::frame_stride]
        if ids.size == 0:
            continue
        for rgb, k, _ in frames.frames(ids):
            img, _ = resize_view(rgb, k, image_size)
            images.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
        d = frames.depths(ids, target_size)
        s = frames.semantics(ids, target_size)
        n = len(ids)
        depths.append(torch.from_numpy(d) if d is not None
                      else torch.zeros((n, *target_size), dtype=torch.float32))
        labels.append(torch.from_numpy(s) if s is not None
                      else torch.full((n, *target_size), IGNORE_INDEX, dtype=torch.int64))
        if segments:
            full = frames.semantics(ids, image_size)
            segs.append(torch.from_numpy(np.where(full < 0, 255, full).astype(np.uint8))
                        if full is not None
                        else torch.full((n, *image_size), 255, dtype=torch.uint8))
    if not images:
        raise DataError(data_dir, f"no frames in scenes {scenes[:3]}")
    return ViewSet(torch.stack(images), torch.cat(depths).float(), torch.cat(labels).long(),
                   torch.cat(segs) if segments else None)


# The six orders of the three colour channels.
_PERMUTATIONS = torch.tensor([[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]])


def segment_colours(images: Tensor, segments: Tensor, apply: Tensor,
                    generator: torch.Generator, gain: float = 0.6) -> Tensor:
    """Every region of one id of each chosen view recoloured on its own: its colour
    channels permuted at random and each scaled by a factor drawn in 1 +- `gain`, so
    that a region keeps its shading and pattern but not its colour.

    Args:
        images: (B, 3, H, W) float RGB in [0, 1].
        segments: (B, H, W) integer region ids in 0..255 (e.g. `ViewSet.segments`).
        apply: (B,) bool, the views to recolour (the others are returned as they are).
        generator: the draws' generator. gain: in [0, 1).
    Returns:
        (B, 3, H, W) float in [0, 1].
    """
    if images.dim() != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be (B, 3, H, W), got {tuple(images.shape)}")
    b, _, h, w = images.shape
    if segments.shape != (b, h, w) or apply.shape != (b,):
        raise ValueError(f"segments must be ({b}, {h}, {w}) and apply ({b},), got "
                         f"{tuple(segments.shape)} and {tuple(apply.shape)}")
    if not 0 <= gain < 1:
        raise ValueError(f"gain must be in [0, 1), got {gain}")
    seg = segments.long()
    if seg.numel() and (int(seg.min()) < 0 or int(seg.max()) > 255):
        raise ValueError("segments must hold ids in 0..255")
    perm = _PERMUTATIONS[torch.randint(0, 6, (b, 256), generator=generator)]  # (B, 256, 3)
    scale = 1.0 + gain * (2 * torch.rand(b, 256, 3, generator=generator) - 1)
    pick = torch.nonzero(apply).squeeze(1)
    out = images.clone()
    if pick.numel() == 0:
        return out
    n = pick.numel()
    idx = seg[pick].view(n, 1, h * w).expand(n, 3, h * w)
    # Channel c of a pixel in region r becomes channel perm[r, c] times scale[r, c].
    src = torch.gather(perm[pick].transpose(1, 2), 2, idx)              # (n, 3, HW)
    fac = torch.gather(scale[pick].transpose(1, 2), 2, idx)
    flat = images[pick].reshape(n, 3, h * w)
    out[pick] = (torch.gather(flat, 1, src) * fac).clamp(0.0, 1.0).view(n, 3, h, w)
    return out


def mono_metrics(model: EPRecon, views: ViewSet, batch_size: int = 16) -> dict[str, float]:
    """Depth and class quality of the cue network on `views` (eval mode, no autograd).

    Returns:
        `depth_log_l1` (mean over valid pixels), `depth_d125` (fraction within 25 %),
        `miou_2d` (percent, over the classes present in targets or predictions) and the
        losses `depth`, `semantic` of `mono_losses`.
    """
    mono = model.mono
    assert mono is not None
    was = mono.training
    mono.eval()
    err_sum, n_valid, n_good = 0.0, 0, 0
    num_classes = mono.config.num_classes
    inter = torch.zeros(num_classes, dtype=torch.float64)
    union = torch.zeros(num_classes, dtype=torch.float64)
    loss_d, loss_s, batches = 0.0, 0.0, 0
    with torch.no_grad():
        for i in range(0, len(views), batch_size):
            x = views.images[i:i + batch_size].float() / 255.0
            d_gt = views.depth_m[i:i + batch_size].unsqueeze(1)
            lab = views.labels[i:i + batch_size]
            depth, logits = mono(x)
            valid = (d_gt > MIN_DEPTH_M) & (d_gt < 10.0)
            if depth is not None and bool(valid.any()):
                e = (depth.log() - d_gt.clamp_min(MIN_DEPTH_M).log()).abs()[valid]
                err_sum += float(e.sum())
                n_valid += int(e.numel())
                n_good += int((e < math.log(1.25)).sum())
            losses = mono_losses(depth, logits, d_gt, lab, 0.0)
            loss_d += float(losses.get("depth", 0.0))
            loss_s += float(losses.get("semantic", 0.0))
            batches += 1
            if logits is not None:
                pred = logits.argmax(1)
                known = lab != IGNORE_INDEX
                for c in range(num_classes):
                    p, t = (pred == c) & known, lab == c
                    inter[c] += float((p & t).sum())
                    union[c] += float((p | t).sum())
    mono.train(was)
    present = union > 0
    return {"depth_log_l1": err_sum / max(n_valid, 1),
            "depth_d125": n_good / max(n_valid, 1),
            "miou_2d": float((inter[present] / union[present]).mean() * 100)
            if bool(present.any()) else 0.0,
            "depth": loss_d / max(batches, 1), "semantic": loss_s / max(batches, 1)}


def mono_losses(depth_m: Tensor, logits: Tensor | None, depth_gt: Tensor, labels: Tensor,
                semantic_balance: float) -> dict[str, Tensor]:
    """The cue network's losses: with depth, `depth` (`depth_loss`); with logits,
    `semantic` (`semantic_loss_2d`). depth_m: (V, 1, h, w) or None; logits: (V, C, h, w)
    or None; depth_gt: (V, 1, h', w') metres; labels: (V, h', w') int64."""
    out = {}
    if depth_m is not None:
        out["depth"] = depth_loss(depth_m, depth_gt)
    if logits is not None:
        out["semantic"] = semantic_loss_2d(logits, labels, semantic_balance)
    return out


def _load_all_but_mono(model: EPRecon, path: str) -> None:
    """`path`'s weights into `model` except its cue network's (`mono.*`, which stays as
    initialised); every other weight must fit.

    Raises:
        CheckpointError: the file lacks one of the model's other weights or holds
            weights the model does not have (besides its cue network's).
    """
    ckpt = read_checkpoint(path)
    # Fitted to this model's parts first, as `load_weights(allow_missing=True)` does (a
    # cue network's class head replaces the main backbone's, for instance).
    weights = model.widen_weights(ckpt.weights, ckpt.config)
    weights = {k: v for k, v in weights.items() if not k.startswith("mono.")}
    result = model.load_state_dict(weights, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith("mono.")]
    if missing or result.unexpected_keys:
        raise CheckpointError(ckpt.path, f"its weights do not fit the model: missing "
                                         f"{missing[:3]}, unexpected "
                                         f"{list(result.unexpected_keys)[:3]}")


class MonoStage(PartStage):
    """Stage mono: random batches of single views, the cue network alone trained."""

    title = "EPRecon cue network, stage mono"
    val_curves = (("depth", "val depth", 1.0), ("semantic", "val classes", 1.0),
                  ("miou_2d", "val 2D mIoU / 100", 0.01))

    def __init__(self, cfg: MonoTrainConfig, ctx: StageContext) -> None:
        self.cfg, self.say = cfg, ctx.say
        data_dir = Path(cfg.data_dir)
        splits = read_splits(data_dir / "splits.json")
        train_scenes, val_scenes = splits["train"], splits["val"]
        ckpt = ctx.resume
        if ckpt is not None:
            start = ckpt.config
            if start.mono is None:
                raise CheckpointError(ckpt.path, "holds a model without a cue network")
        else:
            start = (get_preset(cfg.preset) if cfg.init is None
                     else read_checkpoint(cfg.init).config)
        self.cfg = cfg = cfg.resolved(start)
        mcfg = dataclasses.replace(start, mono=cfg.mono)
        assert mcfg.mono is not None
        self.model_config = mcfg
        torch.manual_seed(cfg.seed)
        model = EPRecon(mcfg)
        if ckpt is None and model.mono is not None:
            # A Lite0 encoder starts from ImageNet (a resumed run has its own weights).
            try:
                load_pretrained_encoder(model.mono.backbone)
            except WeightsUnavailable as err:
                raise DataError(data_dir, str(err)) from None
        if ckpt is not None:
            load_weights(model, ckpt.path)
        elif cfg.init is not None and cfg.fresh_mono:
            _load_all_but_mono(model, cfg.init)
        elif cfg.init is not None:
            load_weights(model, cfg.init, allow_missing=True)
        assert model.mono is not None
        model.requires_grad_(False)
        model.mono.requires_grad_(True)
        self.model = model
        self.gen = torch.Generator().manual_seed(cfg.seed)
        h, w = mcfg.image_size
        mh, mw = mcfg.mono.image_size
        target = (mh // 4, mw // 4)
        t0 = time.perf_counter()
        self.train_views = load_views(data_dir, train_scenes, (h, w), target,
                                      segments=cfg.segment_colour > 0)
        self.val_views = (load_views(data_dir, val_scenes, (h, w), target,
                                     cfg.val_frame_stride) if val_scenes else None)
        ctx.say(f"{len(self.train_views)} training views, "
                f"{0 if self.val_views is None else len(self.val_views)} validation views "
                f"({time.perf_counter() - t0:.0f} s to load)")

    @property
    def trained(self) -> torch.nn.Module:
        assert self.model.mono is not None
        return self.model.mono

    def step(self, step: int) -> tuple[dict[str, Tensor], bool]:
        """A batch of `batch_size` random training views, augmented."""
        cfg, gen, views, mono = self.cfg, self.gen, self.train_views, self.model.mono
        assert mono is not None
        idx = torch.randint(0, len(views), (cfg.batch_size,), generator=gen)
        x = views.images[idx].float() / 255.0
        d_gt = views.depth_m[idx].unsqueeze(1)
        lab = views.labels[idx]
        u = torch.rand(cfg.batch_size, 3, generator=gen)
        if cfg.segment_colour > 0:
            assert views.segments is not None
            pick = torch.rand(cfg.batch_size, generator=gen) < cfg.segment_colour
            x = segment_colours(x, views.segments[idx], pick, gen)
        if cfg.jitter:
            bright = 1.0 + cfg.jitter * (2 * u[:, 0] - 1)
            contrast = 1.0 + cfg.jitter * (2 * u[:, 1] - 1)
            mean = x.mean((1, 2, 3), keepdim=True)
            x = ((x - mean) * contrast.view(-1, 1, 1, 1) + mean) * bright.view(-1, 1, 1, 1)
            x = x.clamp(0.0, 1.0)
        if cfg.flip:
            f = u[:, 2] < 0.5
            x = torch.where(f.view(-1, 1, 1, 1), x.flip(-1), x)
            d_gt = torch.where(f.view(-1, 1, 1, 1), d_gt.flip(-1), d_gt)
            lab = torch.where(f.view(-1, 1, 1), lab.flip(-1), lab)
        depth, logits = mono(x)
        losses = mono_losses(depth, logits, d_gt, lab, cfg.semantic_balance)
        zero = torch.zeros(())
        total = losses.get("depth", zero) + cfg.semantic_weight * losses.get("semantic", zero)
        total.backward()
        return {"total": total.detach(), "depth": losses.get("depth", zero).detach(),
                "semantic": losses.get("semantic", zero).detach()}, False

    def validate(self, step: int) -> dict[str, float] | None:
        if self.val_views is None:
            return None
        m = mono_metrics(self.model, self.val_views)
        self.say(f"step {step}: val depth log-L1 {m['depth_log_l1']:.3f}, within 25 % "
                 f"{m['depth_d125']:.3f}, 2D mIoU {m['miou_2d']:.1f}")
        return m

    def best_score(self, row: dict[str, float]) -> float | None:
        """Minus the validation views' loss, weighted as in training (the class loss
        unbalanced)."""
        if "depth" not in row or "semantic" not in row:
            return None
        return -(row["depth"] + self.cfg.semantic_weight * row["semantic"])


def train_mono(cfg: MonoTrainConfig, say: Callable[[str], None] | None = None
               ) -> TrainResult:
    """Train the cue network; see the module docstring.

    Args:
        say: progress messages (loading, a line per log row, validations; default:
            logging at INFO).
    Raises:
        DataError: unusable data; CheckpointError: an unusable init or resume file;
        ValueError: a preset without a backbone-compatible config.
    """
    return run_training(cfg.run_settings(), lambda ctx: MonoStage(cfg, ctx), say)
