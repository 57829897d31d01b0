"""What the stages that train one part of a network on its own share (`eprecon.train.mono`,
`eprecon.train.refiner`): the optimizer over that part, the curves PNG, the result."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from eprecon.train.loop import plot_curves

log = logging.getLogger(__name__)

__all__ = ["PartTrainResult", "part_optimizer", "write_curves"]


@dataclass(frozen=True)
class PartTrainResult:
    """How a run of such a stage ended: the step reached, steps run by this call, its
    seconds, the last checkpoint, the final weights (None until the last step) and the
    last validation's figures."""

    step: int
    steps_run: int
    seconds: float
    checkpoint: Path
    final: Path | None
    val: dict[str, float]


def part_optimizer(params: Iterable[nn.Parameter], lr: float,
                   weight_decay: float) -> torch.optim.AdamW:
    """AdamW over the part's parameters, weight decay on weights of 2+ dimensions only."""
    params = list(params)
    decay = [p for p in params if p.dim() >= 2]
    no_decay = [p for p in params if p.dim() < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr)


def write_curves(path: Path, series: Sequence[tuple[str, Sequence[float], Sequence[float]]],
                 title: str) -> Path | None:
    """The curves PNG (`plot_curves`), or None when there is nothing to plot or it cannot
    be written (logged: a plot never stops a run)."""
    if not series:
        return None
    try:
        return plot_curves(path, series, title)
    except OSError as err:
        log.warning("%s", err)
        return None
