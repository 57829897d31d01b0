"""Training: fragment datasets with augmentation, the two-stage training loop, checkpoints
(`eprecon.model.checkpoint`) and data-parallel runs.

    from eprecon.train import TrainConfig, train
    result = train(TrainConfig(data_dir="data/train", out_dir="runs/a", stage="depth_prior",
                               preset="cpu", max_steps=1000))
"""

from __future__ import annotations

from eprecon.train.dataset import (
    AugmentConfig,
    ColorJitter,
    FragmentDataset,
    FragmentSample,
    SceneTransform,
    draw_color_jitter,
    draw_scene_transform,
)
from eprecon.train.loop import (
    TrainConfig,
    TrainResult,
    learning_rate,
    plot_curves,
    train,
    validation_losses,
    weights_sha256,
)

__all__ = [
    "AugmentConfig",
    "ColorJitter",
    "FragmentDataset",
    "FragmentSample",
    "SceneTransform",
    "TrainConfig",
    "TrainResult",
    "draw_color_jitter",
    "draw_scene_transform",
    "learning_rate",
    "plot_curves",
    "train",
    "validation_losses",
    "weights_sha256",
]
