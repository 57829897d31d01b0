"""A training stage that trains one part of the network on random batches (`mono`,
`refiner`): what such stages share beside their own data and losses."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from eprecon.train.trainer import Stage


class PartStage(Stage):
    """A stage that trains one part of the network (`trained`, a module of `model`) for
    `cfg.max_steps` steps on random batches drawn with `gen` on one process, its config
    `cfg` (with `to_dict`); the rest of the model stays in eval mode."""

    cfg: Any
    gen: torch.Generator

    @property
    def trained(self) -> nn.Module:
        raise NotImplementedError

    def total_steps(self) -> int:
        return self.cfg.max_steps

    def run_config(self) -> dict[str, Any]:
        return self.cfg.to_dict()

    def train_mode(self) -> None:
        self.model.eval()
        self.trained.train()

    def state_tensors(self) -> dict[str, Tensor]:
        return {"rng": self.gen.get_state()}

    def restore(self, meta: dict[str, Any], tensors: dict[str, Tensor]) -> None:
        if "rng" in tensors:
            self.gen.set_state(tensors["rng"])
