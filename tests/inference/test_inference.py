"""Offline inference: a posed sequence through the network into a labelled scene."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from eprecon.data.keyframes import make_fragments, select_keyframes
from eprecon.fusion.scene import SceneConfig
from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.inference import (
    InferenceConfig,
    View,
    fragment_input,
    instance_list,
    keyframe_windows,
    predict_fragment,
    reconstruct_sequence,
    window_fbv,
)
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.model.types import ReconState

K = Intrinsics(60.0, 60.0, 31.5, 23.5, 64, 48)
CFG = InferenceConfig(fragment_size=3, min_fragment_size=2, fbv_z_min_m=None,
                      scene=SceneConfig(voxel_size_m=0.04))


def views(n: int = 8) -> list[View]:
    g = np.random.default_rng(0)
    out = []
    for i in range(n):
        pose = look_at([0.15 * i, -1.0, 1.2], [0.15 * i, 0.5, 0.6]).double().numpy()
        img = g.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        out.append(View(img, K, pose, i))
    return out


def net(bias: float | None = None) -> EPRecon:
    torch.manual_seed(0)
    m = EPRecon(get_preset("tiny")).eval()
    if bias is not None:  # force every voxel occupied so the finer levels have voxels
        for level in m.recon.levels:
            torch.nn.init.zeros_(level.occ_head[-1].weight)
            torch.nn.init.constant_(level.occ_head[-1].bias, bias)
        torch.nn.init.constant_(m.depth_prior.head[-1].bias, 10.0)
    return m


def test_windows_follow_keyframe_rule():
    vs = views(8)
    windows = keyframe_windows(vs, CFG)
    poses = np.stack([v.world_from_cam for v in vs])
    expect = make_fragments(select_keyframes(poses), 3, 2)
    assert [[v.index for v in w] for w in windows] == [list(f) for f in expect]
    assert keyframe_windows([], CFG) == []


def test_fragment_input_shapes_and_intrinsics():
    from eprecon.geometry.volume import VoxelGrid

    vs = views(3)
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (16, 16, 16))
    inp = fragment_input(vs, grid, (24, 32), 5)
    assert inp.images.shape == (3, 3, 24, 32) and inp.images.dtype == torch.float32
    assert float(inp.images.max()) <= 1.0 and float(inp.images.min()) >= 0.0
    assert torch.allclose(inp.intrinsics[0], K.resized(32, 24).matrix(torch.float32))
    assert inp.world_from_cam.shape == (3, 4, 4) and inp.fragment_index == 5
    with pytest.raises(ValueError):
        fragment_input([], grid, (24, 32))
    bad = dataclasses.replace(vs[0], image=np.zeros((48, 64), np.uint8))
    with pytest.raises(ValueError):
        fragment_input([bad], grid, (24, 32))


def test_predict_fragment_needs_eval_mode_and_leaves_state():
    m = net()
    vs = views(3)
    grid = window_fbv(vs, m, CFG)
    inp = fragment_input(vs, grid, m.config.image_size)
    with pytest.raises(ValueError, match="eval mode"):
        predict_fragment(m.train(), inp, ReconState())
    m.eval()
    out, state = predict_fragment(m, inp, ReconState())
    assert out.recon is not None and out.panoptic is not None
    assert len(state.levels) == 3
    again, _ = predict_fragment(m, inp, ReconState())
    assert torch.equal(out.recon.fine.tsdf, again.recon.fine.tsdf)


def test_reconstruct_sequence_end_to_end():
    m = net(bias=5.0)
    vs = views(8)
    out = reconstruct_sequence(m, vs, CFG)
    windows = keyframe_windows(vs, CFG)
    assert out.fragments == len(windows) >= 2
    assert out.keyframes == [v.index for w in windows for v in w]
    assert out.scene.num_voxels > 0
    # Every instance listed is carried by the scene; the mesh's ids are a subset + 0.
    assert set(out.instances) <= set(out.scene.instance.unique().tolist())
    if out.mesh.num_vertices:
        assert set(np.unique(out.mesh.instances).tolist()) <= set(out.instances) | {0}
    assert instance_list(out.scene) == out.instances
    # Deterministic.
    again = reconstruct_sequence(m, vs, CFG)
    assert torch.equal(again.scene.tsdf, out.scene.tsdf)


def test_nothing_occupied_gives_an_empty_scene():
    m = net(bias=-20.0)
    out = reconstruct_sequence(m, views(8), CFG)
    assert out.mesh.num_vertices == 0 and out.instances == {}
