"""The depth cue: the head, the per-voxel TSDF the views' depths imply, its loss, and the
reconstruction taking it."""

import math

import pytest
import torch

from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.depth_cue import (
    CUE_CHANNELS,
    MAX_DEPTH_M,
    MIN_DEPTH_M,
    DepthHead,
    depth_cue_features,
    depth_loss,
)
from eprecon.model.projection import project_to_views
from eprecon.model.recon import CoarseToFineRecon, ReconConfig, backproject_features
from eprecon.model.types import FragmentInput, ReconState

K = Intrinsics(80.0, 80.0, 47.5, 35.5, 96, 72)


def cameras_facing_wall(n: int = 3) -> torch.Tensor:
    """(n, 4, 4) cameras on the plane y = 0 looking along +y at a wall y = 2 m: every
    view's depth to the wall is 2 m along the optical axis (a fronto-parallel plane)."""
    return torch.stack([look_at([0.2 * i, 0.0, 1.0], [0.2 * i, 2.0, 1.0])
                        for i in range(n)]).float()


def test_head_shapes_range_and_prior():
    head = DepthHead(8, hidden=4, prior_depth_m=2.0)
    torch.nn.init.zeros_(head.net[-1].weight)
    torch.nn.init.zeros_(head.net[-1].bias)
    d = head(torch.randn(2, 8, 6, 7)).detach()
    assert d.shape == (2, 1, 6, 7)
    assert torch.allclose(d, torch.full_like(d, 2.0))  # an untrained head says the prior
    with torch.no_grad():
        head.net[-1].bias.fill_(100.0)  # exp() would overflow; the clamp holds it
        assert torch.allclose(head(torch.randn(1, 8, 3, 3)), torch.tensor(MAX_DEPTH_M))
        head.net[-1].bias.fill_(-100.0)
        assert torch.allclose(head(torch.randn(1, 8, 3, 3)), torch.tensor(MIN_DEPTH_M))


def test_head_bad_input():
    with pytest.raises(ValueError, match="in_channels"):
        DepthHead(0)
    with pytest.raises(ValueError, match=r"\(V, C, h, w\)"):
        DepthHead(4)(torch.zeros(4, 5, 5))


def test_cue_known_answer_on_a_wall():
    poses = cameras_facing_wall()
    k = K.matrix().expand(3, 3, 3)
    depth = torch.full((3, 1, 18, 24), 2.0)  # a stride-4 map of the wall at 2 m
    trunc = 0.12
    # Points straight ahead of camera 1 (x = 0.2) at depths 1.7 .. 2.3 m.
    ys = torch.tensor([1.7, 1.94, 2.0, 2.06, 2.3])
    pts = torch.stack([torch.full_like(ys, 0.2), ys, torch.ones_like(ys)], 1)
    views = project_to_views(pts, poses, k, (18, 24), 4, None)
    assert views.valid.all()
    cue = depth_cue_features(depth, views, trunc)
    assert cue.shape == (5, CUE_CHANNELS)
    expect = ((2.0 - ys) / trunc).clamp(-1, 1)  # every camera's z to a point is its y
    assert torch.allclose(cue[:, 0], expect, atol=1e-4)
    assert torch.allclose(cue[:, 1], torch.zeros(5), atol=1e-3)  # the views agree


def test_cue_spread_and_unseen_voxels():
    poses = cameras_facing_wall(2)
    k = K.matrix().expand(2, 3, 3)
    depth = torch.stack([torch.full((1, 18, 24), 2.0), torch.full((1, 18, 24), 2.24)])
    pts = torch.tensor([[0.1, 2.0, 1.0], [0.1, -5.0, 1.0]])  # the second is behind both
    views = project_to_views(pts, poses, k, (18, 24), 4, None)
    cue = depth_cue_features(depth, views, 0.12)
    assert cue[0, 0] == pytest.approx(0.5, abs=1e-4)  # views say 0 and +1
    assert cue[0, 1] == pytest.approx(0.5, abs=1e-4)
    assert torch.allclose(cue[1], torch.zeros(2), atol=2e-3)


def test_cue_ignores_unknown_depth():
    poses = cameras_facing_wall(2)
    k = K.matrix().expand(2, 3, 3)
    depth = torch.stack([torch.full((1, 18, 24), 2.0), torch.zeros(1, 18, 24)])
    depth[0, 0, :, 12:] = 0.0  # the right half of view 0 is a hole too
    pts = torch.tensor([[-0.1, 2.06, 1.0], [0.4, 2.06, 1.0]])
    views = project_to_views(pts, poses, k, (18, 24), 4, None)
    assert views.valid.all()
    cue = depth_cue_features(depth, views, 0.12)
    # The first point: view 0 alone knows its depth (view 1's zeros say nothing).
    assert cue[0, 0] == pytest.approx(-0.5, abs=1e-4)
    assert cue[0, 1] > 0
    # The second projects into holes of both views: exactly 0, 0.
    assert torch.equal(cue[1], torch.zeros(2))


def test_cue_bad_input_and_gradient():
    poses = cameras_facing_wall(2)
    k = K.matrix().expand(2, 3, 3)
    views = project_to_views(torch.tensor([[0.1, 1.95, 1.0]]), poses, k, (18, 24), 4, None)
    with pytest.raises(ValueError, match="depth_m"):
        depth_cue_features(torch.ones(2, 18, 24), views, 0.1)
    with pytest.raises(ValueError, match="views"):
        depth_cue_features(torch.ones(3, 1, 18, 24), views, 0.1)
    with pytest.raises(ValueError, match="trunc_m"):
        depth_cue_features(torch.ones(2, 1, 18, 24), views, 0.0)
    depth = torch.full((2, 1, 18, 24), 2.0, requires_grad=True)
    depth_cue_features(depth, views, 0.12).sum().backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all()
    assert depth.grad.abs().sum() > 0


def test_depth_loss_known_answers():
    target = torch.full((2, 1, 8, 8), 2.0)
    assert depth_loss(target.clone(), target) == pytest.approx(0.0)
    assert depth_loss(target * math.e, target) == pytest.approx(1.0, rel=1e-5)
    # A target at another resolution is resized; unknown (0) and too far pixels ignored.
    big = torch.full((2, 1, 16, 16), 2.0)
    big[:, :, :8] = 0.0
    assert depth_loss(torch.full((2, 1, 8, 8), 2.0), big) == pytest.approx(0.0)
    pred = torch.full((2, 1, 8, 8), 1.0, requires_grad=True)
    none = depth_loss(pred, torch.zeros(2, 1, 8, 8))
    assert none.item() == 0.0
    none.backward()  # still a gradient path
    with pytest.raises(ValueError, match="disagree"):
        depth_loss(torch.ones(2, 1, 4, 4), torch.ones(3, 1, 4, 4))


def test_recon_takes_the_cue():
    fbv = VoxelGrid((-0.64, 1.28, 0.32), 0.08, (16, 16, 16))  # around the wall at y = 2
    poses = cameras_facing_wall()
    inp = FragmentInput(torch.rand(3, 3, 72, 96), K.matrix().expand(3, 3, 3), poses, fbv)
    feats = [torch.randn(3, c, 72 // s, 96 // s) for c, s in ((8, 4), (12, 8), (16, 16))]
    cfg = ReconConfig(channels=(8, 8, 8), depth_cue=True)
    net = CoarseToFineRecon((8, 12, 16), cfg).eval()
    coarse = fbv.coarser(4).all_indices()
    with pytest.raises(ValueError, match="depth cue"):
        net(inp, feats, coarse, ReconState())
    depth = torch.full((3, 1, 18, 24), 2.0)
    out, _ = net(inp, feats, coarse, ReconState(), depth_m=depth)
    assert out.depth_m is depth
    # The level input holds the cue: the coarse voxels' features with it equal the
    # back-projection without it plus the cue's two channels.
    g = fbv.coarser(4)
    with_cue = backproject_features(g, coarse, feats[2], poses, inp.intrinsics, 16, 3.0,
                                    depth, 3 * g.voxel_size_m)
    plain = backproject_features(g, coarse, feats[2], poses, inp.intrinsics, 16, 3.0)
    assert with_cue.shape[1] == plain.shape[1] + CUE_CHANNELS
    assert torch.equal(with_cue[:, :plain.shape[1]], plain)
    # A model without the cue ignores a depth map it is given.
    plain_net = CoarseToFineRecon((8, 12, 16), ReconConfig(channels=(8, 8, 8))).eval()
    a, _ = plain_net(inp, feats, coarse, ReconState())
    b, _ = plain_net(inp, feats, coarse, ReconState(), depth_m=depth)
    assert torch.equal(a.levels[0].occ_logits, b.levels[0].occ_logits) and b.depth_m is None


def test_config_rejects_bad_truncation():
    with pytest.raises(ValueError, match="depth_cue_trunc_voxels"):
        ReconConfig(depth_cue=True, depth_cue_trunc_voxels=0.0)
