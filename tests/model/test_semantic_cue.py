"""The semantic cue: the per-pixel head, the class distribution the views give a voxel
(with the occlusion test), its loss, and the panoptic head taking it."""

import math

import pytest
import torch

from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.model.projection import project_to_views
from eprecon.model.semantic_cue import (
    IGNORE_INDEX,
    SemanticHead2D,
    semantic_cue_probs,
    semantic_loss_2d,
    view_weights,
)
from eprecon.model.types import ReconState
from tests.model.test_depth_cue import K, cameras_facing_wall


def one_hot_maps(classes: list[int], c: int = 5, size=(18, 24), scale: float = 20.0
                 ) -> torch.Tensor:
    """(V, c, h, w) logits: view v says class classes[v] everywhere, confidently."""
    out = torch.zeros(len(classes), c, *size)
    for v, cls in enumerate(classes):
        out[v, cls] = scale
    return out


def test_head_shapes_and_bad_input():
    head = SemanticHead2D(8, num_classes=20, hidden=4)
    assert head(torch.randn(2, 8, 6, 7)).shape == (2, 20, 6, 7)
    with pytest.raises(ValueError, match="in_channels"):
        SemanticHead2D(0)
    with pytest.raises(ValueError, match="num_classes"):
        SemanticHead2D(4, num_classes=1)
    with pytest.raises(ValueError, match=r"\(V, C, h, w\)"):
        head(torch.zeros(8, 5, 5))


def test_head_context_starts_at_zero_and_trains():
    torch.manual_seed(0)
    plain = SemanticHead2D(8, num_classes=5, hidden=4)
    ctx = SemanticHead2D(8, num_classes=5, hidden=4, context_channels=6)
    missing, unexpected = ctx.load_state_dict(plain.state_dict(), strict=False)
    assert sorted(missing) == ["context.bias", "context.weight"] and not unexpected
    feats, context = torch.randn(2, 8, 12, 16), torch.randn(2, 6, 3, 4).requires_grad_()
    # Zero-initialised: the same logits as the head without context, whatever it reads.
    out = ctx(feats, context)
    assert torch.allclose(out, plain(feats))
    out.square().sum().backward()
    assert ctx.context.weight.grad.abs().sum() > 0  # ...and it learns from there
    with torch.no_grad():
        ctx.context.weight.fill_(0.1)
    assert not torch.allclose(ctx(feats, context), plain(feats))
    with pytest.raises(ValueError, match="context must be"):
        ctx(feats)
    with pytest.raises(ValueError, match="context must be"):
        ctx(feats, torch.randn(3, 6, 3, 4))
    with pytest.raises(ValueError, match="without context_channels"):
        plain(feats, context)
    with pytest.raises(ValueError, match="context_channels"):
        SemanticHead2D(8, context_channels=-1)


def test_stage_semantic_cue_runs_the_image_head_alone():
    import dataclasses

    from tests.model.test_network import fragment

    base = get_preset("tiny")
    cfg = dataclasses.replace(base, panoptic=dataclasses.replace(
        base.panoptic, semantic_cue_context=True))
    net = EPRecon(cfg).train()
    assert net.panoptic.view_head.context is not None
    out, _ = net(fragment(), ReconState(), stage="semantic_cue")
    assert out.prior is None and out.recon is None and out.panoptic is None
    logits = out.view_semantic_logits
    assert logits.shape[:2] == (3, 20)
    target = torch.randint(-1, 20, (3, *logits.shape[-2:]))
    losses = net.losses(out, [], view_semantic=target)
    assert set(losses) == {"semantic_cue", "total"}
    losses["total"].backward()
    assert all(p.grad is None for p in net.backbone.parameters())
    assert net.panoptic.view_head.net[0].weight.grad.abs().sum() > 0
    no_cue = EPRecon(dataclasses.replace(base, panoptic=dataclasses.replace(
        base.panoptic, semantic_cue=False)))
    with pytest.raises(ValueError, match="semantic_cue"):
        no_cue(fragment(), ReconState(), stage="semantic_cue")
    with pytest.raises(ValueError, match="stage"):
        net(fragment(), ReconState(), stage="bogus")


def test_probs_known_answer_mean_over_views():
    poses = cameras_facing_wall(2)
    k = K.matrix().expand(2, 3, 3)
    pts = torch.tensor([[0.1, 2.0, 1.0], [0.1, -5.0, 1.0]])  # the second is behind both
    views = project_to_views(pts, poses, k, (18, 24), 4, None)
    probs = semantic_cue_probs(one_hot_maps([1, 3]), views)
    assert probs.shape == (2, 5)
    assert torch.allclose(probs.sum(1), torch.ones(2), atol=1e-5)
    # Seen by both views: half class 1, half class 3.
    assert probs[0, 1] == pytest.approx(0.5, abs=1e-4)
    assert probs[0, 3] == pytest.approx(0.5, abs=1e-4)
    # Seen by none: uniform.
    assert torch.allclose(probs[1], torch.full((5,), 0.2))


def test_occluded_views_are_left_out():
    poses = cameras_facing_wall(2)
    k = K.matrix().expand(2, 3, 3)
    pts = torch.tensor([[0.1, 2.0, 1.0]])
    views = project_to_views(pts, poses, k, (18, 24), 4, None)
    # View 0 sees a surface at 1.0 m in front of the voxel (2 m away): it is hidden there.
    depth = torch.stack([torch.full((1, 18, 24), 1.0), torch.full((1, 18, 24), 2.0)])
    w = view_weights(views, depth)
    assert w[:, 0].tolist() == [0.0, 1.0]
    probs = semantic_cue_probs(one_hot_maps([1, 3]), views, depth)
    assert probs[0].argmax().item() == 3
    assert probs[0, 3] == pytest.approx(1.0, abs=1e-4)
    # Hidden in every view: all the views that see it count again.
    both = torch.full((2, 1, 18, 24), 1.0)
    assert view_weights(views, both)[:, 0].tolist() == [1.0, 1.0]
    # Unknown depth (0, a hole of a measured map) hides nothing: view 1 counts beside
    # view 0's measured surface behind the voxel.
    holes = torch.stack([torch.full((1, 18, 24), 3.0), torch.zeros(1, 18, 24)])
    assert view_weights(views, holes)[:, 0].tolist() == [1.0, 1.0]
    holes[0] = 1.0  # view 0 hides it, view 1 does not know: view 1 alone
    assert view_weights(views, holes)[:, 0].tolist() == [0.0, 1.0]
    with pytest.raises(ValueError, match="depth_m"):
        view_weights(views, torch.ones(2, 18, 24))


def test_probs_bad_input_and_gradient():
    poses = cameras_facing_wall(2)
    k = K.matrix().expand(2, 3, 3)
    views = project_to_views(torch.tensor([[0.1, 1.95, 1.0]]), poses, k, (18, 24), 4, None)
    with pytest.raises(ValueError, match="logits"):
        semantic_cue_probs(torch.ones(2, 18, 24), views)
    with pytest.raises(ValueError, match="views"):
        semantic_cue_probs(torch.ones(3, 5, 18, 24), views)
    logits = torch.randn(2, 5, 18, 24, requires_grad=True)
    semantic_cue_probs(logits, views)[0, 2].backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()
    assert logits.grad.abs().sum() > 0


def test_loss_known_answers_and_ignored_pixels():
    logits = torch.zeros(2, 4, 6, 6)
    target = torch.zeros(2, 6, 6, dtype=torch.int64)
    assert semantic_loss_2d(logits, target).item() == pytest.approx(math.log(4), rel=1e-5)
    # Ignored pixels (and ids outside the classes) do not count.
    sure = torch.full((2, 4, 6, 6), -30.0)
    sure[:, 2] = 30.0
    t = torch.full((2, 6, 6), 2, dtype=torch.int64)
    t[:, :3] = IGNORE_INDEX
    t[0, 5, 5] = 17  # not a class of a 4-class head: ignored too
    assert semantic_loss_2d(sure, t).item() == pytest.approx(0.0, abs=1e-6)
    # A target at another resolution is resized (nearest).
    big = torch.full((2, 12, 12), 2, dtype=torch.int64)
    assert semantic_loss_2d(sure, big).item() == pytest.approx(0.0, abs=1e-6)
    pred = torch.zeros(2, 4, 6, 6, requires_grad=True)
    none = semantic_loss_2d(pred, torch.full((2, 6, 6), IGNORE_INDEX))
    assert none.item() == 0.0
    none.backward()  # still a gradient path
    with pytest.raises(ValueError, match="same V"):
        semantic_loss_2d(torch.zeros(2, 4, 6, 6), torch.zeros(3, 6, 6, dtype=torch.int64))


def test_network_trains_the_head_and_the_voxel_logits_take_the_cue():
    from tests.model.test_network import FBV, fragment, plane_targets

    torch.manual_seed(0)
    net = EPRecon(get_preset("tiny")).train()
    assert net.panoptic.view_head is not None
    inp = fragment()
    out, _ = net(inp, ReconState(), plane_targets(FBV))
    v, _, h, w = inp.images.shape
    assert out.view_semantic_logits is not None
    assert out.view_semantic_logits.shape == (v, 20, h // 4, w // 4)
    labels = torch.randint(0, 20, (v, h // 4, w // 4), generator=torch.Generator().manual_seed(0))
    loss = net.losses(out, plane_targets(FBV), view_semantic=labels)
    assert "semantic_cue" in loss and torch.isfinite(loss["semantic_cue"])
    loss["total"].backward()
    assert net.panoptic.view_head.net[-1].weight.grad.abs().sum() > 0
    assert net.panoptic.cue_gain.grad is not None
    assert "semantic_cue" not in net.losses(out, plane_targets(FBV))  # no labels, no loss
    # The voxel logits are the head's plus the gain times the views' log-probabilities:
    # a gain of 0 leaves the head's own logits. Every voxel in view is kept, so that
    # there are voxels to label.
    import dataclasses

    base = get_preset("tiny")
    cfg = dataclasses.replace(base, use_depth_prior=False, recon=dataclasses.replace(
        base.recon, child_thresholds=(-1e4, -1e4), fine_occ_threshold=-1e4))
    state = net.state_dict()
    net = EPRecon(cfg).eval()
    net.load_state_dict(state)
    with torch.no_grad():
        a, _ = net(inp, ReconState())
        net.panoptic.cue_gain.zero_()
        b, _ = net(inp, ReconState())
        net.panoptic.view_head.net[-1].bias[3] = 50.0  # every pixel says class 3
        net.panoptic.cue_gain.fill_(1.0)
        c, _ = net(inp, ReconState())
    assert a.panoptic.coords.shape[0] > 0
    assert not torch.allclose(a.panoptic.semantic_logits, b.panoptic.semantic_logits)
    # Voxels some view sees are class 3; for the rest the cue is uniform (a constant
    # shift of the head's logits).
    shift = c.panoptic.semantic_logits - b.panoptic.semantic_logits
    seen = shift.std(1) > 1e-3
    assert seen.any() and (~seen).any()
    assert (c.panoptic.semantic_logits[seen].argmax(1) == 3).all()
    assert torch.equal(c.panoptic.semantic_logits[~seen].argmax(1),
                       b.panoptic.semantic_logits[~seen].argmax(1))


def test_stage_one_runs_the_image_head():
    from tests.model.test_network import fragment

    net = EPRecon(get_preset("tiny")).train()
    out, _ = net(fragment(), ReconState(), stage="depth_prior")
    assert out.panoptic is None and out.view_semantic_logits is not None


def test_semantic_cue_needs_a_voxel_semantic_head():
    from eprecon.model.panoptic import PanopticConfig

    with pytest.raises(ValueError, match="semantic_cue"):
        PanopticConfig(semantic_cue=True)
    # The voxels-only ablation builds no image head.
    from eprecon.model.panoptic import PanopticHead

    head = PanopticHead((8, 8, 8), (8, 12, 16), PanopticConfig(
        num_queries=4, num_blocks=3, hidden=8, heads=2, ffn=16, pe_dims=8,
        semantic_weight=0.5, semantic_cue=True, features_from="voxels"))
    assert head.view_head is None


def test_balanced_cross_entropy_known_answer():
    from eprecon.model.semantic_cue import balanced_cross_entropy

    # One pixel of class 0, four of class 1, one ignored; logits give log-probabilities
    # l0 at the class-0 pixel and l1 at the others.
    logits = torch.tensor([[2.0, 0.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0],
                           [5.0, 0.0]])
    target = torch.tensor([0, 1, 1, 1, 1, IGNORE_INDEX])
    ce = torch.nn.functional.cross_entropy(logits[:5], target[:5], reduction="none")
    # power 0.5: weights 1 and 4 ** -0.5 = 0.5, a weighted mean.
    expect = (1.0 * ce[0] + 0.5 * ce[1:].sum()) / (1.0 + 0.5 * 4)
    got = balanced_cross_entropy(logits, target, 0.5)
    assert got.item() == pytest.approx(expect.item(), rel=1e-6)
    assert balanced_cross_entropy(logits, target, 0.0).item() == pytest.approx(
        ce.mean().item(), rel=1e-6)
    # (V, C, h, w) maps work alike; nothing valid is a zero with a gradient path.
    maps = logits[:5].T.reshape(1, 2, 1, 5)
    assert balanced_cross_entropy(maps, target[:5].reshape(1, 1, 5), 0.5).item() == \
        pytest.approx(expect.item(), rel=1e-6)
    x = torch.zeros(3, 4, requires_grad=True)
    z = balanced_cross_entropy(x, torch.full((3,), IGNORE_INDEX))
    assert z.item() == 0.0
    z.backward()
    from eprecon.model.panoptic import PanopticConfig

    with pytest.raises(ValueError, match="semantic_balance"):
        PanopticConfig(semantic_balance=1.5)
