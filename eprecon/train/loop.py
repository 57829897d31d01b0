"""The training loop: the paper's two stages, resumable, optionally data-parallel.

    result = train(TrainConfig(data_dir="data/train", out_dir="runs/prior",
                               stage="depth_prior", max_steps=2000))
    result = train(TrainConfig(data_dir="data/train", out_dir="runs/all", stage="all",
                               init="runs/prior/final.safetensors", max_steps=20000))

Stages (EPRecon sec. IV): "depth_prior" trains the backbone and the depth prior alone,
with the image heads of the depth and semantic cues where the model has them (the recon
and the rest of the panoptic head are not run and get no gradient); "all" trains the rest
with the depth prior frozen (requires_grad False AND eval mode, so its BatchNorm
statistics stay those of stage 1). By default the depth prior is frozen in stage "all"
when it starts from `init` (stage 1's checkpoint); the backbone keeps training (its
depth-prior loss still reaches it, which keeps its features fit for the frozen prior)
unless `freeze_backbone`.

Order: a step takes `accumulation_steps` consecutive fragments of the epoch's sequence
(`FragmentDataset.epoch_sequence`: scenes shuffled per epoch, fragments in order); the
scene state (`ReconState`) is carried from fragment to fragment, detached (truncated
back-propagation through the GRU fusion), and reset at each new scene and each epoch.

Files in `out_dir`:
    last.safetensors    the latest checkpoint (model, optimizer, step, epoch, position in
                        the epoch, RNG states, every rank's carried scene state): a run
                        started again with the same out_dir resumes from it, and goes on
                        exactly as if it had never stopped (bit for bit on one thread)
    final.safetensors   weights and config only, when the run completes
    best.safetensors    weights and config of the best validation so far (highest eval
                        F-score when scenes are scored, else lowest validation loss;
                        `best_score` in its metadata), kept across resumes; its
                        config has the fine threshold the validation chose, if it did
    config.json         the model's config; train_config.json: this TrainConfig
    train.csv           per step: step, epoch, position, lr, grad_norm, seconds, losses
    val.csv             per validation (every `val_every_steps`, at each epoch's end and
                        after the last step): step, epoch, fragments, losses, metrics
    curves.png          the loss curves (log scale)

A resumed run takes its length and schedule from the config it is given (a larger
`max_steps` extends a finished run); the model config, stage and number of processes
must be the checkpoint's.

Stopping: `time_budget_s` (measured from the call) stops before a step that would not
finish, with its validation and checkpoint, in time; SIGTERM / SIGINT stop at the next step boundary
with a checkpoint (a second SIGINT interrupts at once). A SIGKILL loses the steps after
the last periodic checkpoint (`checkpoint_every_steps`) only.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import logging
import math
import random
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from eprecon.data.frames import DataError
from eprecon.data.groundtruth.store import atomic_write_bytes
from eprecon.model.checkpoint import (
    CheckpointError,
    load_optimizer_state,
    load_weights,
    read_checkpoint,
    save_checkpoint,
)
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.types import FragmentInput, LevelTargets, ReconState, SparseState
from eprecon.train.dataset import AugmentConfig, FragmentDataset, FragmentSample
from eprecon.train.ddp import (
    DistInfo,
    any_rank,
    broadcast_buffers,
    gather_to_main,
    init_distributed,
    mean_over_ranks,
    shutdown,
)

log = logging.getLogger(__name__)

STAGES = ("depth_prior", "all", "semantic_cue")
SCHEDULES = ("cosine", "step", "constant")
LAST = "last.safetensors"
FINAL = "final.safetensors"
# Weights of the best validation so far (highest eval F-score when scenes are scored,
# else lowest validation loss): a run can end worse than it was mid-way.
BEST = "best.safetensors"
TRAIN_CSV = "train.csv"
VAL_CSV = "val.csv"
CURVES_PNG = "curves.png"

# (model, validation dataset, step) -> {metric name: value}; see `train`.
ValMetricsFn = Callable[[EPRecon, FragmentDataset, int], dict[str, float]]


@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Attributes:
        data_dir: dataset folder (scene folders with ground truth, splits.json).
        out_dir: where checkpoints and logs go; a run there is resumed.
        preset: model preset (`eprecon.model.presets`).
        stage: "depth_prior" (stage 1), "all" (stage 2), or "semantic_cue" (the semantic
            cue's image head alone, everything else frozen, from `init`: a head trained
            on the features of a finished network; ~1 s a step on 1 thread here,
            against ~6 s for a stage-2 step on 2).
        init: weights to start from (stage 2: stage 1's final.safetensors); ignored when
            resuming (the run's own checkpoint wins).
        gt_root: ground-truth root when made with `make-gt --out` (else SCENE/gt).
        epochs, max_steps: the run's length (at least one); with both, whichever ends
            first. The learning-rate schedule spans that length.
        lr: peak learning rate (AdamW); warmup_steps: linear warm-up from 0.
        schedule: "cosine" (to `min_lr_ratio * lr`), "step" (x `step_gamma` every
            `step_every` steps; None: thirds of the run) or "constant".
        weight_decay: AdamW's decoupled decay, for weights of 2 or more dimensions only
            (biases and norm scales are not decayed).
        grad_clip: global gradient-norm clip (<= 0: none).
        accumulation_steps: fragments per optimizer step (gradients summed, each
            fragment's loss divided by the group size).
        threads: torch threads (None: leave torch's setting).
        seed: model initialisation, scene order and augmentation.
        checkpoint_every_steps: periodic checkpoints (the last one is always written).
        time_budget_s: stop cleanly, with a checkpoint, before this many seconds pass.
        val_every_steps: validate every this many steps (0: only at each epoch's end).
        val_max_fragments: cap on validation fragments (None: the whole val split).
        augment: training augmentation (None: none).
        image_size: (H, W) override of the preset's.
        use_depth_prior: override of the preset's `use_depth_prior` (None: the preset's).
            False trains reconstruction from every in-view coarse voxel (a superset of
            any depth prior's selection, so a prior can prune the start at inference).
        freeze_depth_prior: stage "all" only; None = freeze when starting from `init`.
        freeze_backbone: stage "all" only: freeze the image backbone too.
        find_unused_parameters: DDP option (parts of the net may see no voxels on a
            fragment of one rank; see the DDP notes in `train`).
        device: "cpu" or "cuda" (under DDP: cuda:LOCAL_RANK).
        progress: a tqdm progress bar on rank 0.
        resume: resume from out_dir/last.safetensors when it exists (False: start over).
    """

    data_dir: str
    out_dir: str
    preset: str = "cpu"
    stage: str = "all"
    init: str | None = None
    gt_root: str | None = None
    epochs: int | None = None
    max_steps: int | None = None
    lr: float = 1e-3
    warmup_steps: int = 200
    schedule: str = "cosine"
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
    find_unused_parameters: bool = True
    device: str = "cpu"
    progress: bool = True
    resume: bool = True

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {self.stage!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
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
        return cls(**data)


@dataclass
class TrainResult:
    """What `train` did.

    Attributes:
        stopped: "done" (epochs / max_steps reached), "time_budget" or "signal".
        step: optimizer steps taken in total; epoch, position: where the data order stands.
        total_steps: the run's length. steps_run: steps taken by this call.
        resumed_from: the step this call resumed from (None: a fresh start).
        seconds: this call's wall time; seconds_per_step: its mean step time.
        last_losses: the last step's losses (mean over ranks); last_val: the last
            validation row (rank 0).
        checkpoint: last.safetensors; final: final.safetensors when done.
        weights_sha256: of the final state dict (identical on every rank).
    """

    out_dir: Path
    stopped: str
    step: int
    epoch: int
    position: int
    total_steps: int
    steps_run: int
    resumed_from: int | None
    seconds: float
    seconds_per_step: float | None
    last_losses: dict[str, float]
    last_val: dict[str, float] | None
    checkpoint: Path | None
    final: Path | None
    weights_sha256: str
    rank: int = 0
    world_size: int = 1


# ------------------------------------------------------------------------ small helpers


def warmup_cosine(step: int, base_lr: float, warmup_steps: int, total_steps: int,
                  min_lr_ratio: float) -> float:
    """Linear warm-up from 0 over `warmup_steps`, then cosine decay to
    `min_lr_ratio * base_lr` at `total_steps` (step is 0-based)."""
    if warmup_steps and step < warmup_steps:
        return base_lr * (step + 1) / warmup_steps
    span = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / span)
    lo = min_lr_ratio
    return base_lr * (lo + (1.0 - lo) * 0.5 * (1.0 + math.cos(math.pi * progress)))


def learning_rate(step: int, config: TrainConfig, total_steps: int) -> float:
    """The learning rate of optimizer step `step` (0-based) of a `total_steps` run."""
    base = config.lr
    if config.warmup_steps and step < config.warmup_steps:
        return base * (step + 1) / config.warmup_steps
    if config.schedule == "constant":
        return base
    if config.schedule == "step":
        every = config.step_every or max(1, math.ceil(total_steps / 3))
        return base * config.step_gamma ** (step // every)
    return warmup_cosine(step, base, config.warmup_steps, total_steps, config.min_lr_ratio)


def weights_sha256(model: nn.Module) -> str:
    """SHA-256 over a state dict's keys, dtypes, shapes and bytes (sorted by key)."""
    module = model.module if hasattr(model, "module") else model
    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        t = v.detach().to("cpu").contiguous()
        h.update(f"{k}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def sample_to(sample: FragmentSample, device: torch.device) -> FragmentSample:
    """The sample with its tensors on `device`."""
    if device.type == "cpu":
        return sample
    inp = sample.input
    moved = FragmentInput(inp.images.to(device), inp.intrinsics.to(device),
                          inp.world_from_cam.to(device), inp.fbv, inp.fragment_index)
    targets = [LevelTargets(t.tsdf.to(device), t.observed.to(device), t.semantic.to(device),
                            t.instance.to(device)) for t in sample.targets]
    depth = None if sample.view_depth_m is None else sample.view_depth_m.to(device)
    labels = None if sample.view_semantic is None else sample.view_semantic.to(device)
    return dataclasses.replace(sample, input=moved, targets=targets, view_depth_m=depth,
                               view_semantic=labels)


def _rng_state() -> dict[str, Any]:
    """The global RNG states as JSON lists. Nothing in training draws from them (the data
    order and augmentation use their own seeded generators, the model has no randomness),
    but code added later (a hook, a new layer) might: resuming restores them too."""
    return {"torch": torch.get_rng_state().tolist(),
            "python": json.loads(json.dumps(random.getstate()))}


def _set_rng_state(state: dict[str, Any]) -> None:
    if "torch" in state:
        torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if "python" in state:
        v = state["python"]
        random.setstate((v[0], tuple(v[1]), v[2]))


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


# ---------------------------------------------------------------------------- CSV logs


class _Csv:
    """A CSV log that keeps its columns across resumes and drops rows a resumed run
    will write again (steps after its checkpoint)."""

    def __init__(self, path: Path, fixed: Sequence[str]) -> None:
        self.path = path
        self.fixed = list(fixed)
        self.columns: list[str] | None = None
        self.rows: list[dict[str, str]] = []

    def load(self, upto_step: int | None) -> None:
        """Read an existing log, keeping rows with step <= upto_step (None: none)."""
        self.rows, self.columns = [], None
        if upto_step is None or not self.path.is_file():
            return
        with open(self.path, newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            self.columns = list(reader.fieldnames or []) or None
            for row in reader:
                try:
                    if int(row.get("step", "")) <= upto_step:
                        self.rows.append(row)
                except ValueError:
                    continue
        self._rewrite()

    def _rewrite(self) -> None:
        if self.columns is None:
            return
        buf = io.StringIO()
        w = csv.DictWriter(buf, self.columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(self.rows)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        tmp.write_text(buf.getvalue(), encoding="utf-8")
        tmp.replace(self.path)

    def append(self, row: dict[str, Any]) -> None:
        text = {k: (f"{v:.6g}" if isinstance(v, float) else str(v)) for k, v in row.items()}
        if self.columns is None:
            extra = [k for k in row if k not in self.fixed]
            self.columns = [k for k in self.fixed if k in row] + extra
            self.rows = []
            self._rewrite()
        self.rows.append(text)
        with open(self.path, "a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, self.columns, extrasaction="ignore").writerow(text)

    def series(self, column: str) -> tuple[list[float], list[float]]:
        xs, ys = [], []
        for r in self.rows:
            try:
                x, y = float(r["step"]), float(r[column])
            except (KeyError, TypeError, ValueError):
                continue
            xs.append(x)
            ys.append(y)
        return xs, ys


# ------------------------------------------------------------------------- the plotter

_PALETTE = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
            (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23))


def _nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    if hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    start = math.ceil(lo / step) * step
    return [start + i * step for i in range(int((hi - start) / step + 1e-9) + 1)]


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1e4 or abs(v) < 1e-2:
        return f"{v:.0e}"
    return f"{v:g}"


def plot_curves(path: str | Path, series: Sequence[tuple[str, Sequence[float],
                                                         Sequence[float]]],
                title: str = "", x_label: str = "step", log_y: bool = True,
                size: tuple[int, int] = (960, 540)) -> Path:
    """A line chart PNG with axes, ticks and a legend, drawn with OpenCV.

    Args:
        series: (name, xs, ys) per line; non-finite values (and, with `log_y`,
            non-positive ones) are left out.
        size: (width, height) pixels.
    Returns:
        The path written.
    """
    import cv2

    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 36, 46
    pw, ph = w - left - right, h - top - bottom
    clean = []
    for name, xs, ys in series:
        x = np.asarray(xs, np.float64)
        y = np.asarray(ys, np.float64)
        ok = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True)
        if ok.any():
            clean.append((name, x[ok], np.log10(y[ok]) if log_y else y[ok]))
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, title, (left, 24), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
    cv2.putText(img, x_label, (left + pw // 2 - 15, h - 10), font, 0.45, (0, 0, 0), 1,
                cv2.LINE_AA)
    if clean:
        x_lo = min(float(c[1].min()) for c in clean)
        x_hi = max(float(c[1].max()) for c in clean)
        y_lo = min(float(c[2].min()) for c in clean)
        y_hi = max(float(c[2].max()) for c in clean)
        if x_hi <= x_lo:
            x_lo, x_hi = x_lo - 1, x_hi + 1
        pad = 0.05 * (y_hi - y_lo) if y_hi > y_lo else 0.5
        y_lo, y_hi = y_lo - pad, y_hi + pad

        def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
            u = left + (x - x_lo) / (x_hi - x_lo) * pw
            v = top + ph - (y - y_lo) / (y_hi - y_lo) * ph
            return np.stack([u, v], 1).round().astype(np.int32)

        for t in _nice_ticks(x_lo, x_hi):
            u = round(left + (t - x_lo) / (x_hi - x_lo) * pw)
            cv2.line(img, (u, top + ph), (u, top + ph + 4), (0, 0, 0), 1)
            cv2.line(img, (u, top), (u, top + ph), (235, 235, 235), 1)
            cv2.putText(img, _fmt(t), (u - 12, top + ph + 18), font, 0.4, (0, 0, 0), 1,
                        cv2.LINE_AA)
        if log_y:
            ticks = [float(e) for e in range(math.ceil(y_lo), math.floor(y_hi) + 1)]
            if len(ticks) < 3:  # a narrow range: 1-2-5 steps within each decade
                ticks = [math.log10(m) + e for e in range(math.floor(y_lo), math.ceil(y_hi) + 1)
                         for m in (1, 2, 5) if y_lo <= math.log10(m) + e <= y_hi]
            labels = [_fmt(10 ** t) for t in ticks]
        else:
            ticks = _nice_ticks(y_lo, y_hi)
            labels = [_fmt(t) for t in ticks]
        for t, label in zip(ticks, labels):
            v = round(top + ph - (t - y_lo) / (y_hi - y_lo) * ph)
            cv2.line(img, (left - 4, v), (left, v), (0, 0, 0), 1)
            cv2.line(img, (left + 1, v), (left + pw - 1, v), (235, 235, 235), 1)
            cv2.putText(img, label, (4, v + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.rectangle(img, (left, top), (left + pw, top + ph), (0, 0, 0), 1)
        for i, (_name, x, y) in enumerate(clean):
            color = _PALETTE[i % len(_PALETTE)]
            pts = px(x, y)
            if len(pts) == 1:
                cv2.circle(img, tuple(int(c) for c in pts[0]), 3, color, -1, cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, color, 1, cv2.LINE_AA)
        # Legend, top right inside the plot.
        lw = max(cv2.getTextSize(n, font, 0.4, 1)[0][0] for n, _, _ in clean) + 40
        x0, y0 = left + pw - lw - 8, top + 8
        cv2.rectangle(img, (x0, y0), (x0 + lw, y0 + 16 * len(clean) + 6), (255, 255, 255), -1)
        cv2.rectangle(img, (x0, y0), (x0 + lw, y0 + 16 * len(clean) + 6), (160, 160, 160), 1)
        for i, (name, _, _) in enumerate(clean):
            color = _PALETTE[i % len(_PALETTE)]
            yy = y0 + 14 + 16 * i
            cv2.line(img, (x0 + 6, yy - 4), (x0 + 30, yy - 4), color, 2, cv2.LINE_AA)
            cv2.putText(img, name, (x0 + 36, yy), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: could not encode the plot")
    atomic_write_bytes(path, lambda f: f.write(png.tobytes()))
    return path


def _ema(ys: list[float], alpha: float = 0.1) -> list[float]:
    out, m = [], None
    for y in ys:
        if math.isfinite(y):
            m = y if m is None else (1 - alpha) * m + alpha * y
        out.append(m if m is not None else float("nan"))
    return out


# --------------------------------------------------------------------------- the loop


class _StopSignals:
    """SIGTERM / SIGINT set a flag checked at step boundaries (main thread only); a
    second SIGINT raises KeyboardInterrupt as usual."""

    def __init__(self) -> None:
        self.flag = False
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopSignals:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        if self.flag and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.flag = True
        log.warning("signal %d: stopping after this step (with a checkpoint)", signum)

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


_STEP_COLUMNS = ("step", "epoch", "position", "lr", "grad_norm", "seconds", "total")
_VAL_COLUMNS = ("step", "epoch", "fragments", "total")
_CURVE_KEYS = ("depth", "depth_cue", "semantic_cue", "occ", "tsdf", "pan_mask", "pan_cls",
               "pan_sem")


class _Trainer:
    def __init__(self, cfg: TrainConfig, info: DistInfo, val_metrics_fn: ValMetricsFn | None,
                 t0: float) -> None:
        from eprecon.model.presets import get_preset

        self.cfg, self.info, self.val_metrics_fn, self.t0 = cfg, info, val_metrics_fn, t0
        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        if cfg.device.startswith("cuda"):
            self.device = torch.device(f"cuda:{info.local_rank}" if info.distributed
                                       else cfg.device)
        else:
            self.device = torch.device(cfg.device)
        self.out = Path(cfg.out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        mcfg = get_preset(cfg.preset)
        if cfg.image_size is not None:
            mcfg = dataclasses.replace(mcfg, image_size=tuple(cfg.image_size))
        if cfg.use_depth_prior is not None:
            mcfg = dataclasses.replace(mcfg, use_depth_prior=bool(cfg.use_depth_prior))
        self.model_config: ModelConfig = mcfg
        # Depth / label images only when the model has a depth / semantic cue to supervise.
        # The cue network's cues are trained in its own stage (`eprecon.train.mono`).
        depth = mcfg.recon.depth_cue and cfg.stage != "semantic_cue" and not mcfg.mono_depth
        labels = mcfg.panoptic.semantic_cue and not mcfg.mono_semantics
        self.data = FragmentDataset(cfg.data_dir, "train", mcfg.image_size, cfg.augment,
                                    cfg.seed, cfg.gt_root, load_depth=depth,
                                    load_labels=labels)
        if len(self.data) == 0:
            raise DataError(cfg.data_dir, "no training fragments (train split empty?)")
        if self.data.levels != tuple(mcfg.recon.level_factors):
            raise DataError(cfg.data_dir, f"ground-truth levels {self.data.levels} differ "
                                          f"from the model's {tuple(mcfg.recon.level_factors)}")
        self.val = None
        if info.is_main:
            val = FragmentDataset(cfg.data_dir, "val", mcfg.image_size, None, cfg.seed,
                                  cfg.gt_root, load_depth=depth, load_labels=labels)
            self.val = val if len(val) else None
        torch.manual_seed(cfg.seed)
        self.module = EPRecon(mcfg).to(self.device)
        self.frozen = self._freeze()
        self.no_depth_scenes: set[str] = set()
        self.no_label_scenes: set[str] = set()
        self.best_score: float | None = None
        last = self.out / LAST
        self.ckpt = read_checkpoint(last) if cfg.resume and last.is_file() else None
        if self.ckpt is not None:
            self._check_resumable(self.ckpt)
            load_weights(self.module, last)
        elif cfg.init is not None:
            # A new part (e.g. a head the init file predates) starts from its initial
            # values; anything that exists in both must fit exactly.
            stored = load_weights(self.module, cfg.init, allow_missing=True)
            if stored != mcfg:
                log.warning("%s was made with another model config (%s); shapes match, "
                            "training with preset %s", cfg.init, stored.name, cfg.preset)
        decay = [p for p in self.module.parameters() if p.requires_grad and p.dim() > 1]
        no_decay = [p for p in self.module.parameters() if p.requires_grad and p.dim() <= 1]
        self.params = decay + no_decay
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                                      {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
        if self.ckpt is not None:
            load_optimizer_state(self.opt, self.ckpt)
        self.net: nn.Module = self.module
        if info.distributed:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(
                self.module, device_ids=[self.device.index] if self.device.type == "cuda"
                else None, find_unused_parameters=cfg.find_unused_parameters)
        self.total_steps = self._total_steps()
        self.train_csv = _Csv(self.out / TRAIN_CSV, _STEP_COLUMNS)
        self.val_csv = _Csv(self.out / VAL_CSV, _VAL_COLUMNS)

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
        frozen: list[nn.Module] = list(mono)
        freeze_prior = cfg.freeze_depth_prior
        if freeze_prior is None:
            freeze_prior = cfg.init is not None
        if freeze_prior:
            frozen.append(m.depth_prior)
        if cfg.freeze_backbone:
            frozen.append(m.backbone)
        for part in frozen:
            part.requires_grad_(False)
        return frozen

    def _train_mode(self) -> None:
        self.net.train()
        for part in self.frozen:
            part.eval()  # BatchNorm keeps the statistics of the stage that trained it

    def _check_resumable(self, ckpt: Any) -> None:
        meta = ckpt.extra.get("train") if isinstance(ckpt.extra, dict) else None
        if not isinstance(meta, dict):
            raise CheckpointError(ckpt.path, "not a training checkpoint (no train metadata)")
        if meta.get("stage") != self.cfg.stage:
            raise CheckpointError(ckpt.path, f"holds a stage {meta.get('stage')!r} run, not "
                                             f"{self.cfg.stage!r}: use another out_dir")
        if ckpt.config != self.model_config:
            raise CheckpointError(ckpt.path, f"holds a run of another model config "
                                             f"({ckpt.config.name}): use another out_dir")
        if int(meta.get("world_size", 1)) != self.info.world_size:
            raise CheckpointError(ckpt.path, f"was written by {meta.get('world_size')} "
                                             f"process(es), this run has "
                                             f"{self.info.world_size}")

    def _sequence(self, epoch: int) -> list[tuple[str, int]]:
        return self.data.epoch_sequence(epoch, self.info.rank, self.info.world_size)

    def _steps_in(self, epoch: int) -> int:
        n = len(self.data.epoch_sequence(epoch, 0, self.info.world_size))
        return math.ceil(n / self.cfg.accumulation_steps)

    def _total_steps(self) -> int:
        cfg = self.cfg
        if cfg.epochs is None:
            assert cfg.max_steps is not None
            return cfg.max_steps
        total = 0
        for e in range(cfg.epochs):
            total += self._steps_in(e)
            if cfg.max_steps is not None and total >= cfg.max_steps:
                return cfg.max_steps
        return total

    # -- checkpoints
    def _checkpoint(self, step: int, epoch: int, position: int, losses: dict[str, float],
                    complete: bool) -> Path | None:
        t = time.monotonic()
        broadcast_buffers(self.module, self.info)
        states = gather_to_main(_state_tensors(self.state, self.info.rank), self.info)
        if not self.info.is_main:
            return None
        assert states is not None
        tensors: dict[str, Tensor] = {}
        for s in states:
            tensors.update(s)
        levels = [sum(1 for k in s if k.endswith(".coords")) for s in states]
        extra = {
            "train": {"step": step, "epoch": epoch, "position": position,
                      "stage": self.cfg.stage, "world_size": self.info.world_size,
                      "total_steps": self.total_steps, "complete": complete,
                      "recon_levels": levels},
            "train_config": self.cfg.to_dict(),
            "rng": _rng_state(),
            "losses": {k: (v if math.isfinite(v) else None) for k, v in losses.items()},
            "val": self.last_val,
            "elapsed_s": round(self.elapsed_before + time.monotonic() - self.t0, 3),
        }
        path = save_checkpoint(self.out / LAST, self.module, self.model_config, self.opt,
                               extra, tensors)
        self.ckpt_seconds = time.monotonic() - t
        return path

    # -- validation and curves
    def _validate(self, step: int, epoch: int) -> None:
        if not self.info.is_main or self.val is None:
            return
        t = time.monotonic()
        row: dict[str, Any] = {"step": step, "epoch": epoch}
        vals = validation_losses(self.module, self.val, self.cfg.stage, self.device,
                                 self.cfg.val_max_fragments)
        row["fragments"] = int(vals.pop("fragments"))
        row.update(vals)
        if self.val_metrics_fn is not None:
            self.module.eval()
            with torch.no_grad():
                row.update({f"metric_{k}": float(v) for k, v in
                            self.val_metrics_fn(self.module, self.val, step).items()})
        self._train_mode()
        self.val_csv.append(row)
        self.last_val = {k: float(v) for k, v in row.items()}
        self._keep_best(step, epoch)
        self.val_seconds = time.monotonic() - t
        self._plot()

    def _best_score(self) -> float | None:
        """The score `_keep_best` ranks the last validation by (higher is better)."""
        v = self.last_val or {}
        score = v.get("metric_fscore", -v["total"] if "total" in v else None)
        return score if score is not None and math.isfinite(score) else None

    def _keep_best(self, step: int, epoch: int) -> None:
        score = self._best_score()
        if score is None:
            return
        if self.best_score is None and (self.out / BEST).is_file() and self.ckpt is not None:
            # A resumed run: the best so far is the file's (kept in its metadata).
            prev = read_checkpoint(self.out / BEST).extra.get("best_score")
            self.best_score = float(prev) if prev is not None else None
        if self.best_score is not None and score <= self.best_score:
            return
        self.best_score = score
        # A validation that chose a fine threshold (`scene_metrics` over several) leaves
        # the best file with it, so that the file is deployable as it scored.
        config = self.model_config
        chosen = (self.last_val or {}).get("metric_fine_threshold")
        if chosen is not None and math.isfinite(chosen):
            config = dataclasses.replace(config, recon=dataclasses.replace(
                config.recon, fine_occ_threshold=float(chosen)))
        save_checkpoint(self.out / BEST, self.module, config, None,
                        {"train": {"step": step, "epoch": epoch, "stage": self.cfg.stage,
                                   "complete": False},
                         "val": self.last_val, "best_score": score})

    def _plot(self) -> None:
        if not self.info.is_main:
            return
        series = []
        xs, ys = self.train_csv.series("total")
        if xs:
            series.append(("train total", xs, ys))
            if len(xs) > 20:
                series.append(("train total (EMA)", xs, _ema(ys)))
        for k in _CURVE_KEYS:
            kx, ky = self.train_csv.series(k)
            if kx:
                series.append((f"train {k} (EMA)" if len(kx) > 20 else f"train {k}", kx,
                               _ema(ky) if len(kx) > 20 else ky))
        vx, vy = self.val_csv.series("total")
        if vx:
            series.append(("val total", vx, vy))
        try:
            plot_curves(self.out / CURVES_PNG, series,
                        f"EPRecon {self.cfg.preset}, stage {self.cfg.stage}")
        except OSError as err:
            log.warning("%s", err)

    # -- the run
    def run(self) -> TrainResult:
        cfg, info = self.cfg, self.info
        self.last_val: dict[str, float] | None = None
        self.ckpt_seconds = 0.25  # until one is measured
        self.val_seconds = 0.0
        self.elapsed_before = 0.0
        step, epoch, position = 0, 0, 0
        self.state = ReconState()
        resumed_from = None
        losses: dict[str, float] = {}
        if self.ckpt is not None:
            meta = self.ckpt.extra["train"]
            step, epoch, position = int(meta["step"]), int(meta["epoch"]), int(meta["position"])
            levels = meta.get("recon_levels") or [0] * info.world_size
            self.state = _state_from(self.ckpt.extra_tensors, info.rank,
                                     int(levels[info.rank]), self.device)
            _set_rng_state(self.ckpt.extra.get("rng", {}))
            losses = {k: float(v) for k, v in (self.ckpt.extra.get("losses") or {}).items()
                      if v is not None}
            self.last_val = self.ckpt.extra.get("val")
            self.elapsed_before = float(self.ckpt.extra.get("elapsed_s", 0.0))
            resumed_from = step
            log.info("resuming %s at step %d (epoch %d, fragment %d)", self.out, step, epoch,
                     position)
        if info.is_main:
            self.train_csv.load(step if resumed_from is not None else None)
            self.val_csv.load(step if resumed_from is not None else None)
            (self.out / "config.json").write_text(self.model_config.to_json() + "\n")
            (self.out / "train_config.json").write_text(
                json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n")
            if resumed_from is None and (self.out / TRAIN_CSV).exists():
                (self.out / TRAIN_CSV).unlink()
                if (self.out / VAL_CSV).exists():
                    (self.out / VAL_CSV).unlink()
        seq = self._sequence(epoch)
        if position >= len(seq) and position:
            epoch, position, seq = epoch + 1, 0, self._sequence(epoch + 1)
        prev_scene = seq[position - 1][0] if 0 < position <= len(seq) else None
        if prev_scene is None:
            self.state = ReconState()
        step_times: list[float] = []
        ewma = None
        stopped = "done"
        path: Path | None = None
        from tqdm import tqdm

        bar = tqdm(total=self.total_steps, initial=min(step, self.total_steps),
                   desc=f"train {cfg.stage}", unit="step", dynamic_ncols=True,
                   disable=not (cfg.progress and info.is_main))
        self._train_mode()
        with _StopSignals() as signals, bar:
            while step < self.total_steps and (cfg.epochs is None or epoch < cfg.epochs):
                if not seq:
                    raise DataError(cfg.data_dir, f"epoch {epoch} gives rank {info.rank} no "
                                                  f"fragments (fewer train scenes than ranks?)")
                # Stop before a step that would not finish, with its checkpoint, in time.
                elapsed = time.monotonic() - self.t0
                reserve = (1.5 * ewma if ewma is not None else 0.0) + self.ckpt_seconds
                nxt = step + 1
                if ((cfg.val_every_steps and nxt % cfg.val_every_steps == 0)
                        or position + cfg.accumulation_steps >= len(seq)
                        or nxt >= self.total_steps):
                    reserve += self.val_seconds  # that step validates too
                over = cfg.time_budget_s is not None and elapsed + reserve > cfg.time_budget_s
                if any_rank(over or signals.flag, info, self.device):
                    # Another rank's reason is not known here: its budget, else a signal.
                    stopped = ("time_budget" if over or (not signals.flag and cfg.time_budget_s)
                               else "signal")
                    break
                t = time.monotonic()
                group = seq[position:position + cfg.accumulation_steps]
                losses, grad_norm = self._step(group, epoch, prev_scene, step)
                prev_scene = group[-1][0]
                lr = self.opt.param_groups[0]["lr"]
                step += 1
                position += len(group)
                dt = time.monotonic() - t
                step_times.append(dt)
                ewma = dt if ewma is None else 0.8 * ewma + 0.2 * dt
                if info.is_main:
                    self.train_csv.append({"step": step, "epoch": epoch, "position": position,
                                           "lr": lr, "grad_norm": grad_norm, "seconds": dt,
                                           **losses})
                    bar.update(1)
                    bar.set_postfix(loss=f"{losses.get('total', float('nan')):.4g}",
                                    lr=f"{lr:.2e}")
                epoch_end = position >= len(seq)
                # Validate every val_every_steps, at each epoch's end and after the last step.
                if ((cfg.val_every_steps and step % cfg.val_every_steps == 0) or epoch_end
                        or step >= self.total_steps):
                    self._validate(step, epoch)
                if epoch_end:
                    epoch, position = epoch + 1, 0
                    seq = self._sequence(epoch)
                    prev_scene = None
                    self.state = ReconState()
                if step % cfg.checkpoint_every_steps == 0 and step < self.total_steps:
                    path = self._checkpoint(step, epoch, position, losses, False)
                    self._plot()
        done = step >= self.total_steps or (cfg.epochs is not None and epoch >= cfg.epochs)
        path = self._checkpoint(step, epoch, position, losses, done) or path
        final = None
        if done and info.is_main:
            final = save_checkpoint(self.out / FINAL, self.module, self.model_config, None,
                                    {"train": {"step": step, "epoch": epoch,
                                               "stage": cfg.stage, "complete": True},
                                     "train_config": cfg.to_dict()})
        self._plot()
        run_steps = len(step_times)
        return TrainResult(
            out_dir=self.out, stopped="done" if done else stopped, step=step, epoch=epoch,
            position=position, total_steps=self.total_steps, steps_run=run_steps,
            resumed_from=resumed_from, seconds=time.monotonic() - self.t0,
            seconds_per_step=(sum(step_times) / run_steps) if run_steps else None,
            last_losses=losses, last_val=self.last_val,
            checkpoint=self.out / LAST if info.is_main else None, final=final,
            weights_sha256=weights_sha256(self.module), rank=info.rank,
            world_size=info.world_size)

    def _step(self, group: list[tuple[str, int]], epoch: int, prev_scene: str | None,
              step: int) -> tuple[dict[str, float], float]:
        """One optimizer step over `group`; returns its mean losses (over the group and
        the ranks) and the gradient norm before clipping."""
        cfg = self.cfg
        n = len(group)
        sums: dict[str, Tensor] = {}
        for j, (scene, index) in enumerate(group):
            if scene != prev_scene:
                self.state = ReconState()
            sample = sample_to(self.data.load(scene, index, epoch), self.device)
            if (sample.view_depth_m is None and self.module.depth_head is not None
                    and cfg.stage != "semantic_cue" and scene not in self.no_depth_scenes):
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
        clip = cfg.grad_clip if cfg.grad_clip > 0 else float("inf")
        norm = float(torch.nn.utils.clip_grad_norm_(self.params, clip))
        lr = learning_rate(step, cfg, self.total_steps)
        for g in self.opt.param_groups:
            g["lr"] = lr
        if math.isfinite(norm):
            self.opt.step()
        else:
            # Every rank sees the same averaged gradients, so all skip together.
            log.warning("step %d: non-finite gradient norm, update skipped", step + 1)
        self.opt.zero_grad(set_to_none=True)
        keys = sorted(sums)
        vals = mean_over_ranks(torch.stack([sums[k].float() for k in keys]), self.info)
        return dict(zip(keys, vals.tolist())), norm


def train(config: TrainConfig, val_metrics_fn: ValMetricsFn | None = None) -> TrainResult:
    """Run (or resume) training as `config` says; see the module docstring.

    Args:
        config: the run.
        val_metrics_fn: optional hook called at each validation on rank 0, after the
            validation losses, as `val_metrics_fn(model, val_dataset, step)` with the
            model in eval mode under `torch.no_grad()`; its {name: value} are logged to
            val.csv as `metric_<name>`. The place for `eprecon.eval` metrics (fuse the
            val scenes, score Acc/Comp/F, mIoU, PQ) once the runtime produces meshes.

    Data parallelism: started by torchrun (WORLD_SIZE > 1) the model is wrapped in
    DistributedDataParallel (gloo on CPU, nccl on CUDA), with `find_unused_parameters`
    as configured: a level that gets no voxels on a fragment still runs its (empty)
    convolutions, but the option keeps DDP safe when a part of the graph is skipped.
    Rank 0 alone validates, logs and writes files; all ranks return a result.

    Raises:
        DataError: bad or missing data / ground truth.
        CheckpointError: an unusable `init` or resume checkpoint.
    """
    t0 = time.monotonic()
    info = init_distributed(config.device)
    try:
        return _Trainer(config, info, val_metrics_fn, t0).run()
    finally:
        shutdown(info)
