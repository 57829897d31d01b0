"""Training tests: a tiny generated dataset shared by all of them (made once per test run).

Four 160 x 120 scenes of 24 frames with ground truth at 8 cm, a 16^3 FBV (1.28 m) and
fragments of 3 keyframes, so that every scene has one or more fragments and the tiny
model preset trains a step in a fraction of a second.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from eprecon.data.groundtruth import GroundTruthConfig

GT_CONFIG = GroundTruthConfig(voxel_size_m=0.08, fbv_dims=(16, 16, 16), fragment_size=3,
                              min_fragment_size=2)
SCENES = 4
_CACHE: dict[str, Path] = {}


def tiny_dataset(tmp_path_factory) -> Path:
    """The shared dataset folder (scenes, SCENE/gt, splits.json); made on first use."""
    if "root" not in _CACHE:
        from eprecon.data.groundtruth import make_ground_truth
        from eprecon.data.synthetic import generate_scene, get_preset

        root = tmp_path_factory.mktemp("train_data")
        preset = dataclasses.replace(get_preset("tiny"), width=160, height=120, video=False)
        for i in range(SCENES):
            generate_scene(root, i, frames=24, seed=0, preset=preset)
        make_ground_truth(root, config=GT_CONFIG, progress=False)
        _CACHE["root"] = root
    return _CACHE["root"]


def tiny_checkpoint(tmp_path_factory) -> Path:
    """The tiny preset's network at its seed-0 initial values, as a checkpoint file."""
    import torch

    from eprecon.model.checkpoint import save_checkpoint
    from eprecon.model.network import EPRecon
    from eprecon.model.presets import get_preset

    torch.manual_seed(0)
    cfg = get_preset("tiny")
    path = tmp_path_factory.mktemp("init") / "tiny.safetensors"
    return save_checkpoint(path, EPRecon(cfg).eval(), cfg)
