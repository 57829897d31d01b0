"""The learning rate over a training run: linear warm-up, then cosine decay, steps or a
constant, as every stage's `RunSettings.schedule` says (`eprecon.train.trainer`).

    schedule = LrSchedule(1e-3, warmup_steps=200, kind="step", step_gamma=0.5)
    lr = learning_rate(step, schedule, total_steps)   # step 0-based
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Literal

from eprecon.config import check_choices

__all__ = ["SCHEDULES", "LrSchedule", "Schedule", "learning_rate", "warmup_cosine"]

Schedule = Literal["cosine", "step", "constant"]
SCHEDULES: tuple[str, ...] = typing.get_args(Schedule)


@dataclass(frozen=True)
class LrSchedule:
    """The learning rate over a run.

    Attributes:
        lr: peak learning rate, reached at the end of the warm-up.
        warmup_steps: optimizer steps of linear warm-up from 0 (0: none).
        kind: after the warm-up, "cosine" (decay to `min_lr_ratio * lr` at the run's last
            step), "step" (x `step_gamma` every `step_every` steps) or "constant".
        min_lr_ratio: kind "cosine": the last step's learning rate, as a fraction of `lr`.
        step_every: kind "step": optimizer steps between two decays; None: thirds of the
            run (`resolved` spells it out; the other kinds do not use it).
        step_gamma: kind "step": the factor of each decay.
    """

    lr: float
    warmup_steps: int = 0
    kind: Schedule = "cosine"
    min_lr_ratio: float = 0.01
    step_every: int | None = None
    step_gamma: float = 0.1

    def __post_init__(self) -> None:
        check_choices(self)
        if self.step_every is not None and (not isinstance(self.step_every, int)
                                            or self.step_every < 1):
            raise ValueError(f"LrSchedule.step_every must be a positive integer or None, "
                             f"got {self.step_every!r}")

    def resolved(self, total_steps: int) -> LrSchedule:
        """This schedule for a run of `total_steps` optimizer steps, with `step_every`
        spelled out for kind "step" (a third of the run, at least 1, when None). The
        learning rates are the same with either; a resolved schedule resolves to
        itself."""
        if self.kind != "step" or self.step_every is not None:
            return self
        return dataclasses.replace(self, step_every=max(1, math.ceil(total_steps / 3)))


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


def learning_rate(step: int, schedule: LrSchedule, total_steps: int) -> float:
    """The learning rate of optimizer step `step` (0-based) of a `total_steps` run."""
    base = schedule.lr
    if schedule.warmup_steps and step < schedule.warmup_steps:
        return base * (step + 1) / schedule.warmup_steps
    if schedule.kind == "constant":
        return base
    if schedule.kind == "step":
        every = schedule.resolved(total_steps).step_every
        assert every is not None
        return base * schedule.step_gamma ** (step // every)
    return warmup_cosine(step, base, schedule.warmup_steps, total_steps,
                         schedule.min_lr_ratio)
