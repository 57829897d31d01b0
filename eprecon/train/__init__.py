"""Training: fragment datasets with augmentation, one training loop for every stage
(`eprecon.train.trainer`: resume, checkpoints, the learning-rate schedule of
`eprecon.train.schedule`, logs, curves, time budget, signals, data-parallel runs), and the
stages: the fragment stages depth_prior / all / semantic_cue (`eprecon.train.fragments`),
the cue network (`eprecon.train.mono`) and the scene refiner (`eprecon.train.refiner`).

    from eprecon.train import TrainConfig, train
    result = train(TrainConfig(data_dir="data/train", out_dir="runs/a", stage="depth_prior",
                               preset="cpu", max_steps=1000))
"""

from __future__ import annotations

from eprecon.train.curves import plot_curves
from eprecon.train.dataset import (
    AugmentConfig,
    ColorJitter,
    FragmentDataset,
    FragmentSample,
    SceneTransform,
    draw_color_jitter,
    draw_scene_transform,
)
from eprecon.train.fragments import TrainConfig, train, validation_losses
from eprecon.train.schedule import LrSchedule, learning_rate
from eprecon.train.trainer import (
    RunSettings,
    Stage,
    TrainResult,
    run_training,
    weights_sha256,
)

__all__ = [
    "AugmentConfig",
    "ColorJitter",
    "FragmentDataset",
    "FragmentSample",
    "LrSchedule",
    "RunSettings",
    "SceneTransform",
    "Stage",
    "TrainConfig",
    "TrainResult",
    "draw_color_jitter",
    "draw_scene_transform",
    "learning_rate",
    "plot_curves",
    "run_training",
    "train",
    "validation_losses",
    "weights_sha256",
]
