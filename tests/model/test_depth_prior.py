import math

import pytest
import torch

from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.backbone import BackboneConfig, MnasNetFPN
from eprecon.model.depth_prior import (
    DeformableViewSampler,
    DepthPrior,
    DepthPriorConfig,
    depth_prior_loss,
)
from eprecon.model.projection import intrinsics_at_stride, masked_mean_var

K = Intrinsics(80.0, 80.0, 47.5, 35.5, 96, 72)
FBV = VoxelGrid((0.0, 0.0, 0.0), 0.08, (16, 16, 16))  # 1.28 m, depth prior at 16 cm


def views(n: int = 3, toward=(0.64, 0.64, 0.64)):
    poses = torch.stack([look_at([0.64 + 0.2 * i, -1.0, 0.9], toward) for i in range(n)])
    return poses.float(), K.matrix().expand(n, 3, 3)


def test_intrinsics_at_stride_matches_intrinsics_class():
    k = intrinsics_at_stride(K.matrix().unsqueeze(0), 8)[0]
    torch.testing.assert_close(k, K.at_stride(8).matrix())


def test_masked_mean_var_known_answer():
    values = torch.tensor([[[1.0], [5.0]], [[3.0], [7.0]], [[100.0], [9.0]]])  # (3, 2, 1)
    mask = torch.tensor([[True, True], [True, True], [False, True]])
    mean, var, count = masked_mean_var(values, mask)
    torch.testing.assert_close(mean, torch.tensor([[2.0], [7.0]]))
    torch.testing.assert_close(var, torch.tensor([[1.0], [8.0 / 3.0]]))
    torch.testing.assert_close(count, torch.tensor([2.0, 3.0]))


def test_sampler_starts_as_plain_projection():
    s = DeformableViewSampler(4, num_points=4, max_offset_px=2.0)
    plain = DeformableViewSampler(4, num_points=1, max_offset_px=0.0)
    plain.value.load_state_dict(s.value.state_dict())
    feats = torch.rand(2, 4, 6, 8)
    grid = torch.rand(2, 5, 2) * 1.6 - 0.8
    valid = torch.tensor([[True, False, True, True, True], [False] * 5])
    a, b = s(feats, grid, valid), plain(feats, grid, valid)
    torch.testing.assert_close(a, b)
    assert (a[1] == 0).all() and (a[0, 1] == 0).all()


def test_forward_backward_and_shapes():
    torch.manual_seed(0)
    backbone = MnasNetFPN(BackboneConfig(width_mult=0.5, repeats=(1, 1, 1)))
    prior = DepthPrior(backbone.config.channels, coarse_factor=4,
                       config=DepthPriorConfig(channels=8, conv_channels=(8,)))
    poses, ks = views()
    feats = backbone(torch.rand(3, 3, 72, 96))
    out = prior(feats, ks, poses, FBV, (72, 96))
    assert out.grid.dims == (8, 8, 8)
    n = out.coords.shape[0]
    assert 0 < n <= 512 and out.logits.shape == (n,)
    assert out.coarse_coords.dim() == 2 and (out.coarse_coords < 4).all()
    target = torch.rand(n) * 2 - 1
    loss = depth_prior_loss(out.logits, target, torch.ones(n, dtype=torch.bool))
    loss.backward()
    grads = {name: p.grad for name, p in prior.named_parameters()}
    missing = [k for k, g in grads.items() if g is None]
    assert missing == []
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in backbone.parameters())


def test_no_view_sees_the_volume():
    prior = DepthPrior((16, 24, 40), 4, DepthPriorConfig(channels=8, conv_channels=(8,)))
    poses, ks = views(toward=(0.64, -5.0, 0.9))  # all cameras look away
    feats = [torch.rand(3, c, 72 // s, 96 // s) for c, s in ((16, 4), (24, 8), (40, 16))]
    out = prior(feats, ks, poses, FBV, (72, 96))
    assert out.coords.shape == (0, 3) and out.coarse_coords.shape == (0, 3)


def test_selection_pools_and_dilates():
    prior = DepthPrior((8, 8, 8), 4, DepthPriorConfig(channels=8, dilations=1))
    coords = torch.tensor([[0, 0, 0], [5, 5, 5], [6, 6, 6]])
    logits = torch.tensor([10.0, 10.0, -10.0])
    coarse = prior.select(coords, logits, FBV.coarser(2))
    # (0,0,0) -> coarse (0,0,0); (5,5,5) -> (2,2,2); each dilated to its 3^3 neighbours
    # inside the 4^3 coarse grid.
    got = {tuple(c) for c in coarse.tolist()}
    assert (0, 0, 0) in got and (1, 1, 1) in got and (2, 2, 2) in got and (3, 3, 3) in got
    assert (3, 0, 0) not in got
    assert len(got) == 8 + 27 - 1  # 2^3 corner block and 3^3 block share (1, 1, 1)


def test_loss_known_answers():
    t = torch.tensor([0.0, 0.5, -1.0])
    # sigmoid(logit) = 1 - |t| is a perfect prediction.
    p = 1 - t.abs()
    logits = torch.log(p.clamp(1e-6, 1 - 1e-6) / (1 - p).clamp(1e-6, 1))
    obs = torch.ones(3, dtype=torch.bool)
    assert depth_prior_loss(logits, t, obs).item() == pytest.approx(0.0, abs=1e-5)
    worst = depth_prior_loss(torch.tensor([-50.0]), torch.tensor([0.0]), obs[:1])
    assert worst.item() == pytest.approx(math.log(2.0), abs=1e-5)
    masked = depth_prior_loss(torch.tensor([-50.0, 50.0]), torch.tensor([0.0, 1.0]),
                              torch.tensor([False, False]))
    assert masked.item() == 0.0
    with pytest.raises(ValueError):
        depth_prior_loss(logits, t[:2], obs)


def test_mean_var_inputs_train():
    torch.manual_seed(0)
    backbone = MnasNetFPN(BackboneConfig(width_mult=0.5, repeats=(1, 1, 1)))
    cfg = DepthPriorConfig(channels=8, conv_channels=(8,), inputs="mean_var", loss="bce")
    prior = DepthPrior(backbone.config.channels, coarse_factor=4, config=cfg)
    assert prior.convs[0].in_channels == 17  # var 8 + mean 8 + view count
    poses, ks = views()
    out = prior(backbone(torch.rand(3, 3, 72, 96)), ks, poses, FBV, (72, 96))
    n = out.logits.shape[0]
    assert n > 0
    target = torch.zeros(n)
    depth_prior_loss(out.logits, target, torch.ones(n, dtype=torch.bool), "bce").backward()
    assert prior.convs[0].weight.grad is not None
    assert prior.convs[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        DepthPriorConfig(inputs="rgb")
    with pytest.raises(ValueError):
        DepthPriorConfig(loss="l2")


def test_bce_loss_known_answer_and_no_saturation():
    t = torch.tensor([0.0, 1.0, 0.5])
    obs = torch.ones(3, dtype=torch.bool)
    logits = torch.tensor([0.0, 0.0, 0.0])
    # BCE with p = 0.5 is log 2 for any target in [0, 1].
    assert depth_prior_loss(logits, t, obs, "bce").item() == pytest.approx(math.log(2.0))
    # A surface voxel with a very negative logit keeps a gradient under BCE (not eq. 3).
    lg = torch.tensor([-20.0], requires_grad=True)
    depth_prior_loss(lg, torch.tensor([0.0]), obs[:1], "bce").backward()
    assert lg.grad.abs().item() == pytest.approx(1.0, rel=1e-6)
    lg2 = torch.tensor([-20.0], requires_grad=True)
    depth_prior_loss(lg2, torch.tensor([0.0]), obs[:1]).backward()
    assert lg2.grad.abs().item() < 1e-8
    with pytest.raises(ValueError):
        depth_prior_loss(logits, t, obs, "l2")
