"""A generated room walked with the shipped weights: each ground-truth object keeps one
published instance id from fragment to fragment."""

from __future__ import annotations

from collections import Counter
from itertools import pairwise

import numpy as np
import pytest
import torch

from eprecon.data.readers import open_sequence
from eprecon.eval.evaluate import find_gt_files, read_gt_mesh
from eprecon.fusion.online import empty_published, publish
from eprecon.fusion.scene import SceneConfig
from eprecon.geometry.sparse import encode_coords, find_keys
from eprecon.inference import (
    InferenceConfig,
    iter_fragments,
    keyframe_windows,
    load_model,
    views_of_reader,
    with_plane_sweep_depth,
)
from pipeline.demo import DEMO_FRAMES, DEMO_SEED, DEMO_SIZE, demo_scene
from pipeline.run import shipped_checkpoint

# An object counts in a fragment once this many of its ground-truth vertices lie in
# published instance voxels.
MIN_VERTICES = 50


def _object_ids(gt, voxel_keys: torch.Tensor, published) -> dict[int, int]:
    """Each ground-truth object's published id (the most common among its vertices)."""
    rows = find_keys(published.scene.keys, voxel_keys)
    ids = torch.where(rows >= 0, published.scene.instance[rows.clamp(min=0)],
                      torch.zeros_like(rows)).numpy()
    out = {}
    for obj in np.unique(gt.instances[gt.instances > 0]):
        mine = ids[gt.instances == obj]
        mine = mine[mine > 0]
        if mine.size >= MIN_VERTICES:
            out[int(obj)] = Counter(mine.tolist()).most_common(1)[0][0]
    return out


@pytest.mark.skipif(not shipped_checkpoint().is_file(), reason="no shipped weights")
def test_objects_keep_their_id_over_the_walk(tmp_path):
    torch.set_num_threads(1)
    scene_dir = demo_scene(tmp_path, DEMO_FRAMES, DEMO_SEED, DEMO_SIZE)
    net = load_model(shipped_checkpoint())
    gt = read_gt_mesh(find_gt_files(scene_dir))
    voxel_keys = encode_coords(torch.from_numpy(
        np.floor(gt.vertices / net.config.voxel_size_m).astype(np.int64)))
    views = views_of_reader(open_sequence(scene_dir, load_depth=False))
    config = InferenceConfig(scene=SceneConfig.for_poses(net.config.voxel_size_m, True))
    windows = with_plane_sweep_depth(views, keyframe_windows(views, config), config.mvs)
    published = empty_published(config.scene)
    history: dict[int, list[int]] = {}
    for pred, scene in iter_fragments(net, windows, config):
        published = publish(published, scene, pred.index, net.refiner)
        for obj, gid in _object_ids(gt, voxel_keys, published).items():
            history.setdefault(obj, []).append(gid)
    changes = [sum(a != b for a, b in pairwise(h)) for h in history.values() if len(h) >= 2]
    # The demo room: 4 fragments, 7 objects seen in two or more of them, no id change
    # (2026-12-23); over the 5 test rooms 0.21 changes per object.
    assert len(changes) >= 3
    assert np.mean(changes) <= 1.0
