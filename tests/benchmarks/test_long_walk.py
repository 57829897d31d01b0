"""benchmarks/long_walk.py: the looped walk it streams."""

from __future__ import annotations

import numpy as np

from eprecon.data.readers import open_sequence
from tests.benchmarks import load_benchmark
from tests.pipeline.test_model_stages import make_scene

long_walk = load_benchmark("long_walk")


def test_the_looped_walk_goes_forward_and_back_with_continuous_poses(tmp_path):
    scene = make_scene(tmp_path / "scene")
    n = long_walk.looped_scene(scene, tmp_path / "loop", passes=3)
    src = open_sequence(scene, load_depth=False, load_labels=False)
    loop = open_sequence(tmp_path / "loop", load_depth=False, load_labels=False)
    m = len(src.poses)
    assert n == len(loop.poses) == m + (m - 2) + m
    # Forward, then back without repeating the turning frames, then forward again.
    assert np.array_equal(loop.poses[:m], src.poses)
    assert np.array_equal(loop.poses[m:2 * m - 2], src.poses[::-1][1:-1])
    assert np.array_equal(loop.poses[2 * m - 2:], src.poses)
    steps = np.linalg.norm(np.diff(loop.poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() <= 2 * np.linalg.norm(np.diff(src.poses[:, :3, 3], axis=0), axis=1).max()
