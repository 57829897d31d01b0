"""`benchmarks/depth_prior_probe.py`: its AUC, its surface / free labels and its probe on
known inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.benchmarks import load_benchmark


def _script():
    return load_benchmark("depth_prior_probe")


def test_auc_known_answers():
    probe = _script()
    assert probe.auc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([0, 0, 1, 1], bool)) == 1.0
    assert probe.auc(np.array([0.9, 0.8, 0.2, 0.1]), np.array([0, 0, 1, 1], bool)) == 0.0
    # One pair of four ordered wrongly; ties count a half.
    assert probe.auc(np.array([0.1, 0.5, 0.4, 0.9]), np.array([0, 0, 1, 1], bool)) == 0.75
    assert probe.auc(np.array([0.5, 0.5]), np.array([0, 1], bool)) == 0.5
    assert np.isnan(probe.auc(np.array([0.5]), np.array([1], bool)))


def test_voxel_labels_from_a_wall_at_2m():
    probe = _script()
    # One camera at the origin looking along +z at a wall 2 m away (depth 2 everywhere).
    k = torch.tensor([[[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]]], dtype=torch.float64)
    pose = torch.eye(4, dtype=torch.float64)[None]
    depth = [np.full((48, 64), 2.0, np.float32)]
    centres = torch.tensor([[0, 0, 2.03], [0, 0, 1.5], [0, 0, 2.5], [0, 0, 1.9],
                            [5.0, 0, 1.0]], dtype=torch.float64)
    labels, seen = probe.voxel_labels(centres, pose, k, depth)
    # On the wall: surface; 50 cm in front: free; behind it: left out; 10 cm in front
    # (between the bands): left out; outside the image: left out.
    assert labels.tolist() == [1, 0, -1, -1, -1]
    assert seen[0].tolist() == [True, True, True, True, False]


def test_probe_learns_a_separable_direction():
    probe = _script()
    rng = np.random.default_rng(0)
    y = rng.random(400) < 0.3
    x = np.exp(rng.normal(size=(400, 3)))
    x[y, 1] *= 0.05  # surface voxels: low variance in channel 1
    score = probe.fit_probe(x[:300], y[:300].astype(np.int8))(x[300:])
    assert probe.auc(score, y[300:]) > 0.95
    # Labels that carry nothing: the probe stays near chance on held-out voxels.
    noise = rng.random(400) < 0.3
    score = probe.fit_probe(x[:300], noise[:300].astype(np.int8))(x[300:])
    assert probe.auc(score, noise[300:]) == pytest.approx(0.5, abs=0.15)
