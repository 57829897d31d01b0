"""Validation metrics during training: whole validation scenes reconstructed by the model
being trained and scored by `eprecon eval` (F-score, mIoU, AP50, PQ).

    train(config, val_metrics_fn=scene_metrics(max_scenes=2))

Each validation runs `eprecon.inference.reconstruct_sequence` on the raw frames of the
first `max_scenes` validation scenes (no augmentation, eval mode), writes the prediction to
a scratch folder and scores it against the scene's annotations. The ground truth's
visibility (a render at every pose) is computed once per scene and kept by the closure.

With several `fine_thresholds` the scenes are reconstructed once per threshold (the fine
level's `fine_occ_threshold`, a knob on trained weights) and the figures of the threshold
with the best mean F-score are returned, with that threshold as `fine_threshold`: a
network trained with many negatives calls too little occupied at threshold 0 (measured 2026-12-17:
F 0.009 at 0, 0.23 at -4 on a validation room), so a validation at 0 alone ranks
checkpoints by noise. The trainer stores the chosen threshold in the best checkpoint's
config.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eprecon.data.readers import open_sequence
from eprecon.eval.evaluate import (
    EvalConfig,
    evaluate_prediction,
    load_ground_truth,
    load_prediction,
    save_prediction,
    summarize,
)
from eprecon.fusion.scene import SceneConfig
from eprecon.geometry.mvs import MvsConfig
from eprecon.inference import InferenceConfig, reconstruct_sequence, views_of_reader
from eprecon.model.network import EPRecon
from eprecon.train.dataset import FragmentDataset

# The figures logged per validation, from `SceneEvaluation.row` / `summarize`.
METRICS = ("fscore", "precision", "recall", "miou", "ap50", "pq")


def predict_scene_dir(model: Any, scene_dir: Path, out_dir: Path,
                      fragment_size: int = 9, sensor_depth: bool = False,
                      mvs: bool = True, scene_overrides: dict[str, Any] | None = None
                      ) -> Path:
    """Reconstruct one scene folder (any reader layout) and write its prediction folder;
    with `sensor_depth`, from its depth images too (`InferenceConfig.sensor_depth`);
    without `mvs`, without the keyframes' plane-sweep depth (`InferenceConfig.mvs`);
    `scene_overrides`: `SceneConfig` fields changed from the defaults for the poses."""

    reader = open_sequence(scene_dir, load_depth=sensor_depth, load_labels=False)
    views = views_of_reader(reader)
    config = InferenceConfig(fragment_size=fragment_size, sensor_depth=sensor_depth,
                             mvs=MvsConfig() if mvs else None,
                             fbv_z_min_m=-0.2 if reader.up_axis == "+z" else None,
                             scene=dataclasses.replace(
                                 SceneConfig.for_poses(model.config.voxel_size_m,
                                                       reader.up_axis == "+z"),
                                 **(scene_overrides or {})))
    device = next(model.parameters()).device
    out = reconstruct_sequence(model, views, config, device)
    return save_prediction(out_dir / scene_dir.name, out.mesh, out.instances)


def with_fine_threshold(model: Any, threshold: float) -> Any:
    """`model` itself if its fine threshold is `threshold`, else an eval-mode copy (same
    weights, shared by value) whose config has `fine_occ_threshold = threshold`."""

    cfg = model.config
    if cfg.recon.fine_occ_threshold == threshold:
        return model
    variant = EPRecon(dataclasses.replace(cfg, recon=dataclasses.replace(
        cfg.recon, fine_occ_threshold=float(threshold))))
    variant.load_state_dict(model.state_dict())
    return variant.to(next(model.parameters()).device).eval()


def scene_metrics(max_scenes: int = 2, fine_thresholds: Sequence[float] = (0.0,)):
    """A `val_metrics_fn` for `eprecon.train.fragments.train` (see the module docstring).

    Raises:
        ValueError: `max_scenes` < 1, or `fine_thresholds` empty or not finite.
    """
    thresholds = tuple(float(t) for t in fine_thresholds)
    if max_scenes < 1:
        raise ValueError(f"max_scenes must be >= 1, got {max_scenes}")
    if not thresholds or not all(math.isfinite(t) for t in thresholds):
        raise ValueError(f"fine_thresholds must be finite numbers, got {fine_thresholds}")

    config = EvalConfig()
    cache: dict[str, Any] = {}

    def one(model: Any, dataset: FragmentDataset) -> dict[str, float]:
        evals = []
        with tempfile.TemporaryDirectory(prefix="eprecon_val_") as tmp:
            for name in dataset.scenes[:max_scenes]:
                scene_dir = dataset.scene_dir(name)
                if name not in cache:
                    cache[name] = load_ground_truth(scene_dir, config)
                pred_dir = predict_scene_dir(model, scene_dir, Path(tmp))
                evals.append(evaluate_prediction(load_prediction(pred_dir), cache[name],
                                                 config))
        summary = summarize(evals)
        out = {}
        for key in METRICS:
            value = summary.get(key)
            if isinstance(value, (int, float)) and np.isfinite(value):
                out[key] = float(value)
        return out

    def fn(model: Any, dataset: FragmentDataset, step: int) -> dict[str, float]:
        if len(thresholds) == 1 and thresholds[0] == model.config.recon.fine_occ_threshold:
            return one(model, dataset)
        best: dict[str, float] | None = None
        for t in thresholds:
            row = {**one(with_fine_threshold(model, t), dataset), "fine_threshold": t}
            if best is None or row.get("fscore", -1.0) > best.get("fscore", -1.0):
                best = row
        assert best is not None
        return best

    return fn
