"""The training loop every stage runs: resume, checkpoints, learning-rate schedule, CSV
logs, curves, time budget and stop signals, optionally data-parallel.

A stage (`eprecon.train.fragments` for depth_prior / all / semantic_cue,
`eprecon.train.mono`, `eprecon.train.refiner`) is a `Stage`: its model with the trained
parameters' `requires_grad` set, the forward and backward of one optimizer step, its
validation and the state of its data order. `run_training` does the rest:
    result = run_training(settings, lambda ctx: MyStage(config, ctx))

Files in `settings.out_dir`:
    last.safetensors    the latest checkpoint (model, optimizer, step, the stage's data
                        order and carried state, RNG states): a run started again with the
                        same out_dir resumes from it, and goes on exactly as if it had never
                        stopped (bit for bit on one thread)
    final.safetensors   weights and config only, when the run completes
    best.safetensors    weights and config of the best validation so far (the stage's
                        `best_score`, kept in its metadata), kept across resumes; its
                        config is the stage's `best_config` of that validation
    config.json         the model's config; train_config.json: the stage's settings,
                        resolved (`Stage.run_config`)
    train.csv           every `log_every` steps: step, the stage's position columns, lr,
                        grad_norm, seconds (a step's mean), then the losses (means over
                        those steps; `total` first where a stage has one)
    val.csv             per validation: step, then the stage's validation row
    curves.png          the losses and the stage's validation curves (log scale)

Validation runs every `val_every` steps (0: never on a schedule), after a step that ends
an epoch, and after the last step. Checkpoints every `checkpoint_every` steps and when the
run ends, however it ends.

Stopping: `time_budget_s` (measured from the call) stops before a step that would not
finish, with its validation and checkpoint, in time; SIGTERM / SIGINT stop at the next step
boundary with a checkpoint (a second SIGINT interrupts at once). A SIGKILL loses the steps
after the last periodic checkpoint only.

Data parallelism (stages with `RunSettings.data_parallel`): started by torchrun
(WORLD_SIZE > 1) every rank runs this loop on its replica; the losses logged are means
over ranks, rank 0 alone validates and writes files; every rank returns a result.
"""

from __future__ import annotations

import dataclasses
import hashlib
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
from typing import Any, Literal

import torch
from torch import Tensor, nn
from tqdm import tqdm

from eprecon.config import check_choices
from eprecon.model.checkpoint import (
    Checkpoint,
    CheckpointError,
    load_optimizer_state,
    read_checkpoint,
    save_checkpoint,
)
from eprecon.model.network import ModelConfig
from eprecon.train.curves import ema, write_curves
from eprecon.train.ddp import (
    DistInfo,
    any_rank,
    broadcast_buffers,
    gather_to_main,
    init_distributed,
    mean_over_ranks,
    shutdown,
)
from eprecon.train.logs import CsvLog
from eprecon.train.schedule import SCHEDULES, LrSchedule, learning_rate, warmup_cosine

log = logging.getLogger(__name__)

__all__ = [
    "BEST", "CURVES_PNG", "FINAL", "LAST", "SCHEDULES", "TRAIN_CSV", "VAL_CSV", "Device",
    "LrSchedule", "RunSettings", "Stage", "StageContext", "TrainResult", "learning_rate",
    "run_training", "warmup_cosine", "weights_sha256",
]

LAST = "last.safetensors"
FINAL = "final.safetensors"
# Weights of the best validation so far: a run can end worse than it was mid-way.
BEST = "best.safetensors"
TRAIN_CSV = "train.csv"
VAL_CSV = "val.csv"
CURVES_PNG = "curves.png"
# The most often the curves are redrawn during a run, seconds (they are drawn at its end
# whatever the time).
PLOT_EVERY_S = 60.0

Device = Literal["cpu", "cuda"]
Say = Callable[[str], None]


def weights_sha256(model: nn.Module) -> str:
    """SHA-256 over a state dict's keys, dtypes, shapes and bytes (sorted by key)."""
    module = model.module if hasattr(model, "module") else model
    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        t = v.detach().to("cpu").contiguous()
        h.update(f"{k}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


# ------------------------------------------------------------ settings, stage, result


@dataclass(frozen=True)
class RunSettings:
    """What `run_training` needs of a stage's config.

    Attributes:
        out_dir: checkpoints and logs; a run there is resumed (with `resume`).
        stage: the stage's name, kept in every checkpoint (a run folder holds one stage).
        schedule: the learning rate over the run (`resolved`: for the stage's length).
        weight_decay: AdamW's decoupled decay, on weights of 2 or more dimensions only.
        grad_clip: global gradient-norm clip (<= 0: none).
        checkpoint_every: optimizer steps between periodic checkpoints (the last one is
            always written).
        val_every: optimizer steps between validations (0: never on a schedule; see the
            module docstring).
        log_every: optimizer steps a train.csv row sums up.
        time_budget_s: stop cleanly, with a checkpoint, before this many seconds pass.
        threads: torch threads; None: leave torch's setting (`resolved`: torch's count).
        device: "cpu" or "cuda" (under torchrun: cuda:LOCAL_RANK).
        progress: a tqdm progress bar on rank 0 (without one, `say` gets a line per log
            row).
        resume: resume from out_dir/last.safetensors when it exists (False: start over).
        data_parallel: the stage runs under torchrun (else more than one process is an
            error).
    """

    out_dir: str
    stage: str
    schedule: LrSchedule
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    checkpoint_every: int = 100
    val_every: int = 0
    log_every: int = 1
    time_budget_s: float | None = None
    threads: int | None = None
    device: Device = "cpu"
    progress: bool = False
    resume: bool = True
    data_parallel: bool = False

    def __post_init__(self) -> None:
        check_choices(self)

    def resolved(self, total_steps: int) -> RunSettings:
        """These settings for a run of `total_steps` optimizer steps: the schedule
        resolved for it (`LrSchedule.resolved`), `threads` torch's count now when None
        (`run_training` resolves after applying a given count). A resolved config
        resolves to itself."""
        threads = self.threads if self.threads is not None else torch.get_num_threads()
        return dataclasses.replace(self, schedule=self.schedule.resolved(total_steps),
                                   threads=threads)


@dataclass(frozen=True)
class StageContext:
    """What a stage is built with.

    Attributes:
        info: this process's place in the run.
        device: the device its model goes on.
        resume: the checkpoint being resumed (its weights are the stage's to load); None:
            a fresh start.
        say: where progress messages go.
    """

    info: DistInfo
    device: torch.device
    resume: Checkpoint | None
    say: Say


class Stage:
    """One stage's part of a run; subclasses set `model` and `model_config` and implement
    `total_steps`, `step`, `validate` and `best_score`; the rest has defaults for stages
    that draw random batches on one process.

    Attributes:
        model: the module saved in checkpoints (the whole network), its trained
            parameters with requires_grad True and every other False.
        model_config: its config (config.json, checkpoints).
        title: the curves' title.
        train_curves: the train.csv losses drawn (None: every one; `curve_losses`).
        val_curves: (val.csv column, label, scale) of the validation curves drawn.
    """

    model: nn.Module
    model_config: ModelConfig
    title: str = ""
    train_curves: Sequence[str] | None = None
    val_curves: Sequence[tuple[str, str, float]] = ()

    def total_steps(self) -> int:
        """The run's length in optimizer steps."""
        raise NotImplementedError

    def run_config(self) -> dict[str, Any]:
        """The stage's config as it resolved it (no None left to depend on something
        else), as JSON: train_config.json and the checkpoints' `train_config`."""
        return {}

    def curve_losses(self, losses: Sequence[str]) -> list[str]:
        """The losses of `losses` (train.csv's, in its order) the curves draw: those in
        `train_curves`, every one when it is None."""
        if self.train_curves is None:
            return list(losses)
        return [k for k in losses if k in self.train_curves]

    def train_mode(self) -> None:
        """Put the model in the mode its training steps run in."""
        self.model.train()

    def step(self, step: int) -> tuple[dict[str, Tensor], bool]:
        """Forward and backward of optimizer step `step` (0-based): gradients summed into
        the trained parameters' `.grad`. Returns its losses (detached 0-d tensors, means
        over the step's batches) and whether the step ended an epoch."""
        raise NotImplementedError

    def advance(self) -> None:
        """Called after a step's log row and validation, before its checkpoint: move the
        data order past an epoch the step ended."""

    def exhausted(self) -> bool:
        """True when the data order is done (its epochs), whatever the step count."""
        return False

    def epoch_ends_next(self) -> bool:
        """True when the next step ends an epoch (and so validates)."""
        return False

    def log_columns(self) -> dict[str, int]:
        """The data order's position, logged in train.csv after `step`."""
        return {}

    def order(self) -> dict[str, int]:
        """Where the data order stands now (`TrainResult.order`)."""
        return {}

    def validate(self, step: int) -> dict[str, float] | None:
        """The validation row after step `step` (rank 0 only; None or empty: nothing to
        validate on). The model may be left in any mode (`train_mode` follows)."""
        raise NotImplementedError

    def best_score(self, row: dict[str, float]) -> float | None:
        """How good a validation row is, higher is better (None: not rankable)."""
        raise NotImplementedError

    def best_config(self, row: dict[str, float]) -> ModelConfig:
        """The config best.safetensors is written with for that row."""
        return self.model_config

    def state_tensors(self) -> dict[str, Tensor]:
        """This rank's carried state (names unique across ranks); every rank's goes into
        the checkpoint."""
        return {}

    def checkpoint_meta(self, rank_tensors: list[dict[str, Tensor]]) -> dict[str, Any]:
        """The data order's place for the checkpoint's `train` metadata (rank 0, with
        every rank's `state_tensors`)."""
        return {}

    def restore(self, meta: dict[str, Any], tensors: dict[str, Tensor]) -> None:
        """Resume the data order and carried state from a checkpoint's `train` metadata
        and extra tensors."""

    def final_model(self) -> tuple[nn.Module, ModelConfig, dict[str, Any]]:
        """What final.safetensors holds: a module, its config and more `train` metadata."""
        return self.model, self.model_config, {}


@dataclass
class TrainResult:
    """What a run did.

    Attributes:
        stage: the stage run. stopped: "done" (its length reached), "time_budget" or
            "signal".
        step: optimizer steps taken in total; order: where the stage's data order stands
            (`Stage.order`: epoch and position for the fragment stages).
        total_steps: the run's length. steps_run: steps taken by this call.
        resumed_from: the step this call resumed from (None: a fresh start).
        seconds: this call's wall time; seconds_per_step: its mean step time.
        last_losses: the last step's losses (mean over ranks); last_val: the last
            validation row (rank 0).
        checkpoint: last.safetensors (rank 0; None elsewhere); final: final.safetensors
            when done (rank 0).
        weights_sha256: of the trained model's state dict (identical on every rank).
    """

    out_dir: Path
    stage: str
    stopped: str
    step: int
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
    order: dict[str, int] = field(default_factory=dict)
    rank: int = 0
    world_size: int = 1


# ----------------------------------------------------------------------- the run


def _rng_state() -> dict[str, Any]:
    """The global RNG states as JSON lists (dropout draws from torch's; hooks and new
    layers may draw from either): resuming restores them."""
    return {"torch": torch.get_rng_state().tolist(),
            "python": json.loads(json.dumps(random.getstate()))}


def _set_rng_state(state: dict[str, Any]) -> None:
    if "torch" in state:
        torch.set_rng_state(torch.tensor(state["torch"], dtype=torch.uint8))
    if "python" in state:
        v = state["python"]
        random.setstate((v[0], tuple(v[1]), v[2]))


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


def _check_resumable(ckpt: Checkpoint, stage: str, info: DistInfo) -> None:
    meta = ckpt.extra.get("train") if isinstance(ckpt.extra, dict) else None
    if not isinstance(meta, dict):
        raise CheckpointError(ckpt.path, "not a training checkpoint (no train metadata)")
    if meta.get("stage") != stage:
        raise CheckpointError(ckpt.path, f"holds a stage {meta.get('stage')!r} run, not "
                                         f"{stage!r}: use another out_dir")
    if int(meta.get("world_size", 1)) != info.world_size:
        raise CheckpointError(ckpt.path, f"was written by {meta.get('world_size')} "
                                         f"process(es), this run has {info.world_size}")


def _device(name: str, info: DistInfo) -> torch.device:
    if name.startswith("cuda") and info.distributed:
        return torch.device(f"cuda:{info.local_rank}")
    return torch.device(name)


def single_process_settings(cfg: Any, stage: str) -> RunSettings:
    """The trainer's settings of a one-process stage whose config has the common fields
    (out_dir, lr, warmup_steps, min_lr_ratio, weight_decay, grad_clip, checkpoint_every,
    val_every, log_every, time_budget_s, threads): warm-up, then cosine decay."""
    return RunSettings(
        out_dir=cfg.out_dir, stage=stage,
        schedule=LrSchedule(cfg.lr, cfg.warmup_steps, "cosine", cfg.min_lr_ratio),
        weight_decay=cfg.weight_decay, grad_clip=cfg.grad_clip,
        checkpoint_every=cfg.checkpoint_every, val_every=cfg.val_every,
        log_every=cfg.log_every, time_budget_s=cfg.time_budget_s, threads=cfg.threads)


def run_training(settings: RunSettings, build: Callable[[StageContext], Stage],
                 say: Say | None = None) -> TrainResult:
    """Build the stage and run (or resume) it as `settings` say; see the module docstring.

    Args:
        build: makes the stage (after torch's threads are set and the process group, if
            any, is joined); with `StageContext.resume` it loads that checkpoint's
            weights.
        say: progress messages (default: logging at INFO).
    Raises:
        CheckpointError: an unusable resume checkpoint (another stage's, another number
            of processes'); whatever `build` raises.
        ValueError: several processes for a stage that is not data-parallel.
    """
    t0 = time.monotonic()
    if settings.threads is not None:
        torch.set_num_threads(settings.threads)
    info = init_distributed(settings.device)
    clean = False
    try:
        if info.distributed and not settings.data_parallel:
            raise ValueError(f"stage {settings.stage} runs in one process, not "
                             f"{info.world_size}")
        out = Path(settings.out_dir)
        out.mkdir(parents=True, exist_ok=True)
        last = out / LAST
        ckpt = read_checkpoint(last) if settings.resume and last.is_file() else None
        if ckpt is not None:
            _check_resumable(ckpt, settings.stage, info)
        tell = say or (lambda msg: log.info("%s", msg))
        stage = build(StageContext(info, _device(settings.device, info), ckpt, tell))
        result = _Run(settings, stage, info, ckpt, t0, tell).run()
        # The DDP wrapper holds the process group's pending work; it goes before the
        # group does.
        del stage
        clean = True
        return result
    finally:
        shutdown(info, clean)


# Columns of train.csv that are not losses.
_BOOKKEEPING = ("step", "lr", "grad_norm", "seconds")


class _Run:
    def __init__(self, settings: RunSettings, stage: Stage, info: DistInfo,
                 ckpt: Checkpoint | None, t0: float, say: Say) -> None:
        self.total_steps = stage.total_steps()
        settings = settings.resolved(self.total_steps)
        self.s, self.stage, self.info, self.ckpt, self.t0, self.say = (
            settings, stage, info, ckpt, t0, say)
        # What train_config.json and the checkpoints record: the stage's resolved config.
        self.config = stage.run_config()
        self.out = Path(settings.out_dir)
        self.module = stage.model
        self.device = next(self.module.parameters()).device
        decay = [p for p in self.module.parameters() if p.requires_grad and p.dim() > 1]
        no_decay = [p for p in self.module.parameters() if p.requires_grad and p.dim() <= 1]
        self.params = decay + no_decay
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": settings.weight_decay},
             {"params": no_decay, "weight_decay": 0.0}], lr=settings.schedule.lr)
        if ckpt is not None:
            load_optimizer_state(self.opt, ckpt)
        self.position_keys = set(stage.log_columns())
        self.train_csv = CsvLog(self.out / TRAIN_CSV)
        self.val_csv = CsvLog(self.out / VAL_CSV)
        self.best_score: float | None = None
        self.last_val: dict[str, float] | None = None
        self.ckpt_seconds = 0.25  # until one is measured
        self.val_seconds = 0.0
        self._last_plot = time.monotonic()
        self.elapsed_before = 0.0

    # -- checkpoints
    def _checkpoint(self, step: int, losses: dict[str, float], complete: bool
                    ) -> Path | None:
        t = time.monotonic()
        broadcast_buffers(self.module, self.info)
        states = gather_to_main(self.stage.state_tensors(), self.info)
        if not self.info.is_main:
            return None
        assert states is not None
        tensors: dict[str, Tensor] = {}
        for s in states:
            tensors.update(s)
        extra = {
            "train": {"step": step, **self.stage.checkpoint_meta(states),
                      "stage": self.s.stage, "world_size": self.info.world_size,
                      "total_steps": self.total_steps, "complete": complete},
            "train_config": self.config,
            "rng": _rng_state(),
            "losses": {k: (v if math.isfinite(v) else None) for k, v in losses.items()},
            "val": self.last_val,
            "elapsed_s": round(self.elapsed_before + time.monotonic() - self.t0, 3),
        }
        path = save_checkpoint(self.out / LAST, self.module, self.stage.model_config,
                               self.opt, extra, tensors)
        self.ckpt_seconds = time.monotonic() - t
        return path

    # -- validation, the best weights, curves
    def _validate(self, step: int) -> None:
        if not self.info.is_main:
            return
        t = time.monotonic()
        row = self.stage.validate(step)
        self.stage.train_mode()
        if not row:
            return
        self.val_csv.append({"step": step, **row})
        self.last_val = {"step": float(step), **{k: float(v) for k, v in row.items()}}
        self._keep_best(step)
        self.val_seconds = time.monotonic() - t
        self._plot()

    def _keep_best(self, step: int) -> None:
        assert self.last_val is not None
        score = self.stage.best_score(self.last_val)
        if score is None or not math.isfinite(score):
            return
        if self.best_score is None and (self.out / BEST).is_file() and self.ckpt is not None:
            # A resumed run: the best so far is the file's (kept in its metadata).
            prev = read_checkpoint(self.out / BEST).extra.get("best_score")
            self.best_score = float(prev) if prev is not None else None
        if self.best_score is not None and score <= self.best_score:
            return
        self.best_score = score
        save_checkpoint(self.out / BEST, self.module, self.stage.best_config(self.last_val),
                        None, {"train": {"step": step, **self.stage.log_columns(),
                                         "stage": self.s.stage, "complete": False},
                               "val": self.last_val, "best_score": score})

    def _plot(self, force: bool = False) -> None:
        # Drawing the curves takes ~0.5 s with matplotlib: during a run at most once every
        # `PLOT_EVERY_S`, and always when it stops.
        if not self.info.is_main:
            return
        now = time.monotonic()
        if not force and now - self._last_plot < PLOT_EVERY_S:
            return
        self._last_plot = now
        series = []
        keys = self.stage.curve_losses([k for k in (self.train_csv.columns or [])
                                        if k not in _BOOKKEEPING
                                        and k not in self.position_keys])
        for i, k in enumerate(keys):
            xs, ys = self.train_csv.series(k)
            if not xs:
                continue
            long = len(xs) > 20
            if i == 0:  # the main loss: raw, and smoothed on a long run
                series.append((f"train {k}", xs, ys))
                if long:
                    series.append((f"train {k} (EMA)", xs, ema(ys)))
            else:
                series.append((f"train {k} (EMA)" if long else f"train {k}", xs,
                               ema(ys) if long else ys))
        for column, label, scale in self.stage.val_curves:
            xs, ys = self.val_csv.series(column)
            if xs:
                series.append((label, xs, [y * scale for y in ys]))
        write_curves(self.out / CURVES_PNG, series, self.stage.title)

    def _log_row(self, step: int, window: list[tuple[dict[str, float], float, float]],
                 columns: dict[str, int], lr: float, bar: Any) -> None:
        """One train.csv row: the means over the steps since the last row."""
        n = len(window)
        keys = list(window[-1][0])
        keys = (["total"] if "total" in keys else []) + sorted(k for k in keys if k != "total")
        losses = {k: sum(w[0].get(k, math.nan) for w in window) / n for k in keys}
        grad = sum(w[1] for w in window) / n
        seconds = sum(w[2] for w in window) / n
        self.train_csv.append({"step": step, **columns, "lr": lr, "grad_norm": grad,
                               "seconds": seconds, **losses})
        if bar.disable:
            self.say(f"step {step}/{self.total_steps}: "
                     + ", ".join(f"{k} {v:.4g}" for k, v in losses.items()))

    # -- the loop
    def run(self) -> TrainResult:
        s, info, stage = self.s, self.info, self.stage
        step = 0
        resumed_from = None
        losses: dict[str, float] = {}
        if self.ckpt is not None:
            meta = self.ckpt.extra["train"]
            step = int(meta["step"])
            stage.restore(meta, self.ckpt.extra_tensors)
            _set_rng_state(self.ckpt.extra.get("rng", {}))
            losses = {k: float(v) for k, v in (self.ckpt.extra.get("losses") or {}).items()
                      if v is not None}
            self.last_val = self.ckpt.extra.get("val")
            self.elapsed_before = float(self.ckpt.extra.get("elapsed_s", 0.0))
            resumed_from = step
            log.info("resuming %s at step %d %s", self.out, step, stage.order())
        if info.is_main:
            self.train_csv.load(resumed_from)
            self.val_csv.load(resumed_from)
            (self.out / "config.json").write_text(stage.model_config.to_json() + "\n")
            (self.out / "train_config.json").write_text(
                json.dumps(self.config, indent=2, sort_keys=True) + "\n")
        step_times: list[float] = []
        window: list[tuple[dict[str, float], float, float]] = []
        ewma = None
        stopped = "done"
        path: Path | None = None

        bar = tqdm(total=self.total_steps, initial=min(step, self.total_steps),
                   desc=f"train {s.stage}", unit="step", dynamic_ncols=True,
                   disable=not (s.progress and info.is_main))
        stage.train_mode()
        with _StopSignals() as signals, bar:
            while step < self.total_steps and not stage.exhausted():
                # Stop before a step that would not finish, with its checkpoint, in time.
                elapsed = time.monotonic() - self.t0
                reserve = (1.5 * ewma if ewma is not None else 0.0) + self.ckpt_seconds
                nxt = step + 1
                if ((s.val_every and nxt % s.val_every == 0) or stage.epoch_ends_next()
                        or nxt >= self.total_steps):
                    reserve += self.val_seconds  # that step validates too
                over = s.time_budget_s is not None and elapsed + reserve > s.time_budget_s
                if any_rank(over or signals.flag, info, self.device):
                    # Another rank's reason is not known here: its budget, else a signal.
                    stopped = ("time_budget" if over or (not signals.flag and s.time_budget_s)
                               else "signal")
                    break
                t = time.monotonic()
                losses, grad_norm, epoch_end = self._step(step)
                lr = self.opt.param_groups[0]["lr"]
                step += 1
                dt = time.monotonic() - t
                step_times.append(dt)
                ewma = dt if ewma is None else 0.8 * ewma + 0.2 * dt
                window.append((losses, grad_norm, dt))
                if step % s.log_every == 0 or step >= self.total_steps:
                    if info.is_main:
                        self._log_row(step, window, stage.log_columns(), lr, bar)
                    window = []
                if info.is_main:
                    main_loss = losses.get("total", next(iter(losses.values()), math.nan))
                    bar.update(1)
                    bar.set_postfix(loss=f"{main_loss:.4g}", lr=f"{lr:.2e}")
                if ((s.val_every and step % s.val_every == 0) or epoch_end
                        or step >= self.total_steps):
                    self._validate(step)
                stage.advance()
                if step % s.checkpoint_every == 0 and step < self.total_steps:
                    path = self._checkpoint(step, losses, False)
                    self._plot()
        done = step >= self.total_steps or stage.exhausted()
        path = self._checkpoint(step, losses, done) or path
        sha = weights_sha256(self.module)
        final = None
        if done and info.is_main:
            module, config, more = stage.final_model()
            final = save_checkpoint(self.out / FINAL, module, config, None,
                                    {"train": {"step": step, **stage.order(),
                                               "stage": s.stage, "complete": True, **more},
                                     "train_config": self.config, "val": self.last_val})
        self._plot(force=True)
        run_steps = len(step_times)
        return TrainResult(
            out_dir=self.out, stage=s.stage, stopped="done" if done else stopped, step=step,
            total_steps=self.total_steps, steps_run=run_steps, resumed_from=resumed_from,
            seconds=time.monotonic() - self.t0,
            seconds_per_step=(sum(step_times) / run_steps) if run_steps else None,
            last_losses=losses, last_val=self.last_val,
            checkpoint=self.out / LAST if info.is_main else None, final=final,
            weights_sha256=sha, order=stage.order(), rank=info.rank,
            world_size=info.world_size)

    def _step(self, step: int) -> tuple[dict[str, float], float, bool]:
        """One optimizer step; returns its losses (mean over the ranks), the gradient
        norm before clipping and whether it ended an epoch."""
        sums, epoch_end = self.stage.step(step)
        clip = self.s.grad_clip if self.s.grad_clip > 0 else float("inf")
        norm = float(torch.nn.utils.clip_grad_norm_(self.params, clip))
        lr = learning_rate(step, self.s.schedule, self.total_steps)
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
        return dict(zip(keys, vals.tolist())), norm, epoch_end
