"""The whole network: every preset runs a forward and backward step on a tiny fragment."""

import dataclasses
import json

import pytest
import torch

from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.presets import PRESETS, get_preset
from eprecon.model.refiner import RefinerConfig
from eprecon.model.types import FragmentInput, LevelTargets, ReconState

FBV = VoxelGrid((0.0, 0.0, 0.0), 0.08, (16, 16, 16))  # 1.28 m cube; levels 32/16/8 cm


def fragment(h: int = 48, w: int = 64, views: int = 3) -> FragmentInput:
    k = Intrinsics(0.9 * w, 0.9 * w, (w - 1) / 2, (h - 1) / 2, w, h).matrix()
    poses = torch.stack([look_at([0.3 + 0.3 * i, -0.6, 1.0], [0.64, 0.64, 0.4])
                         for i in range(views)]).float()
    gen = torch.Generator().manual_seed(0)
    return FragmentInput(torch.rand(views, 3, h, w, generator=gen), k.expand(views, 3, 3),
                         poses, FBV)


def plane_targets(fbv: VoxelGrid, factors=(4, 2, 1)) -> list[LevelTargets]:
    """A floor at z = 0.3 m: a chair instance on one half, floor stuff on the other."""
    out = []
    for f in factors:
        g = fbv.coarser(f)
        c = g.centers(dtype=torch.float32).reshape(*g.dims, 3)
        trunc = 3 * g.voxel_size_m
        tsdf = ((c[..., 2] - 0.3) / trunc).clamp(-1, 1)
        band = tsdf.abs() < 1
        sem = torch.where(band, torch.where(c[..., 0] < 0.64, 5, 2), 0)
        ins = torch.where(band & (c[..., 0] < 0.64), 1, 0)
        out.append(LevelTargets(tsdf, torch.ones(g.dims, dtype=torch.bool), sem.long(),
                                ins.long()))
    return out


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_trains_one_step(name):
    cfg = get_preset(name)
    net = EPRecon(cfg).train()
    inp = fragment()
    out, state = net(inp, ReconState(), targets=plane_targets(FBV))
    h, w = inp.image_size
    view_depth = torch.full((inp.images.shape[0], 1, h // 4, w // 4), 1.5)
    losses = net.losses(out, plane_targets(FBV), view_depth)
    assert torch.isfinite(losses["total"])
    assert ("depth_cue" in losses) == cfg.recon.depth_cue
    losses["total"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.backbone.parameters())
    if net.depth_head is not None:
        assert all(p.grad is not None for p in net.depth_head.parameters())
    assert len(state.levels) == 3


def test_depth_prior_stage_only():
    net = EPRecon(get_preset("tiny")).train()
    out, state = net(fragment(), ReconState(), stage="depth_prior")
    assert out.recon is None and out.panoptic is None and state.levels == ()
    losses = net.losses(out, plane_targets(FBV))
    assert set(losses) == {"depth", "total"}
    losses["total"].backward()
    assert all(p.grad is None for p in net.recon.parameters())
    with pytest.raises(ValueError):
        net(fragment(), ReconState(), stage="recon")


def test_eval_inference_and_state_carry_over():
    net = EPRecon(get_preset("tiny")).eval()
    with torch.no_grad():
        out1, s1 = net(fragment(), ReconState())
        _, s2 = net(fragment(), s1)
        again, _ = net(fragment(), ReconState())
    assert out1.panoptic is not None
    torch.testing.assert_close(again.prior.logits, out1.prior.logits)
    assert len(s2.levels) == 3


def test_without_depth_prior_starts_from_every_voxel_in_view():
    cfg = dataclasses.replace(get_preset("tiny"), use_depth_prior=False)
    net = EPRecon(cfg).eval()
    with torch.no_grad():
        prior = net.prior(fragment(), net.encode(fragment().images))
    assert prior.coarse_coords.shape[0] > 0
    assert (prior.coarse_coords < 4).all()
    # Eval mode skips the unused prior; training mode runs it (same start voxels).
    assert prior.coords.shape == (0, 3) and prior.logits.shape == (0,)
    with torch.no_grad():
        trained = net.train().prior(fragment(), net.encode(fragment().images))
    assert trained.coords.shape[0] > 0
    assert torch.equal(trained.coarse_coords, prior.coarse_coords)
    out, _ = net.eval()(fragment(), ReconState())
    assert out.recon is not None and out.panoptic is not None


def test_config_json_round_trip():
    for cfg in PRESETS.values():
        back = ModelConfig.from_dict(__import__("json").loads(cfg.to_json()))
        assert back == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        ModelConfig.from_dict({"name": "x", "bogus": 1})
    # A scene refiner round-trips too; a config from before it (no key) has none.
    with_refiner = dataclasses.replace(PRESETS["tiny"], refiner=RefinerConfig(hidden=8))
    back = ModelConfig.from_dict(json.loads(with_refiner.to_json()))
    assert back == with_refiner and back.refiner.box_cells == (1, 3, 7)
    old = json.loads(PRESETS["tiny"].to_json())
    del old["refiner"]
    assert ModelConfig.from_dict(old).refiner is None
    assert EPRecon(with_refiner).refiner is not None and EPRecon(PRESETS["tiny"]).refiner is None
    with pytest.raises(ValueError, match="refiner"):
        ModelConfig(refiner="yes")
    with pytest.raises(ValueError, match="unknown model preset"):
        get_preset("huge")


def test_child_thresholds_decide_what_the_finer_levels_get():
    from eprecon.model.recon import ReconConfig

    with pytest.raises(ValueError, match="child_thresholds"):
        ReconConfig(child_thresholds=(0.0,))
    with pytest.raises(ValueError, match="child_thresholds"):
        ReconConfig(child_thresholds=(0.0, float("nan")))
    base = dataclasses.replace(get_preset("tiny"), use_depth_prior=False)
    torch.manual_seed(0)
    ref = EPRecon(base).eval()

    def counts(thresholds):
        cfg = dataclasses.replace(base, recon=dataclasses.replace(
            base.recon, child_thresholds=thresholds))
        net = EPRecon(cfg).eval()
        net.load_state_dict(ref.state_dict())  # same weights: only the thresholds differ
        with torch.no_grad():
            out, _ = net(fragment(), ReconState())
        return [lv.coords.shape[0] for lv in out.recon.levels]

    default, everything, nothing = counts(None), counts((-1e4, -1e4)), counts((1e4, 1e4))
    assert default[0] == everything[0] == nothing[0] > 0
    assert nothing[1:] == [0, 0]
    assert everything[1] >= default[1] and everything[2] >= default[2]
    assert everything[1] > 0


def test_child_max_abs_tsdf_keeps_only_voxels_near_their_predicted_surface():
    from eprecon.model.recon import ReconConfig

    for bad in ((0.5,), (0.0, 0.5), (0.5, 1.5), (float("nan"), None)):
        with pytest.raises(ValueError, match="child_max_abs_tsdf"):
            ReconConfig(child_max_abs_tsdf=bad)
    base = dataclasses.replace(get_preset("tiny"), use_depth_prior=False)
    torch.manual_seed(0)
    ref = EPRecon(base).eval()

    def run(limits):
        # Every occupancy logit passes, so only the TSDF limit decides the children.
        cfg = dataclasses.replace(base, recon=dataclasses.replace(
            base.recon, child_thresholds=(-1e4, -1e4), child_max_abs_tsdf=limits))
        net = EPRecon(cfg).eval()
        net.load_state_dict(ref.state_dict())
        with torch.no_grad():
            out, _ = net(fragment(), ReconState())
        return out.recon.levels

    free = run(None)
    coarse_t = free[0].tsdf.abs()
    limit = float(coarse_t.median())  # about half of the coarse voxels pass
    levels = run((limit, None))
    # The FBV's dims are multiples of 4: every child of a kept voxel lies inside it.
    assert levels[1].coords.shape[0] == 8 * int((coarse_t < limit).sum()) > 0
    assert levels[1].coords.shape[0] < free[1].coords.shape[0]
    medium_t = levels[1].tsdf.abs()
    limit2 = float(medium_t.median())
    both = run((limit, limit2))
    assert both[2].coords.shape[0] == 8 * int((medium_t < limit2).sum()) > 0
    assert run((None, None))[2].coords.shape[0] == free[2].coords.shape[0]
    # Training mode ignores it (as it does fine_occ_threshold).
    cfg = dataclasses.replace(base, recon=dataclasses.replace(
        base.recon, child_thresholds=(-1e4, -1e4), child_max_abs_tsdf=(1e-6, 1e-6)))
    net = EPRecon(cfg).train()
    net.load_state_dict(ref.state_dict())
    with torch.no_grad():
        out, _ = net(fragment(), ReconState())
    assert out.recon.levels[1].coords.shape[0] == 8 * out.recon.levels[0].coords.shape[0]


def test_fine_occ_threshold_shifts_only_the_fine_logits_in_eval():
    from eprecon.model.recon import ReconConfig

    with pytest.raises(ValueError, match="fine_occ_threshold"):
        ReconConfig(fine_occ_threshold=float("inf"))
    base = dataclasses.replace(get_preset("tiny"), use_depth_prior=False)
    torch.manual_seed(0)
    ref = EPRecon(base).eval()
    cfg = dataclasses.replace(base, recon=dataclasses.replace(base.recon,
                                                              fine_occ_threshold=-2.5))
    net = EPRecon(cfg).eval()
    net.load_state_dict(ref.state_dict())
    with torch.no_grad():
        a, _ = ref(fragment(), ReconState())
        b, _ = net(fragment(), ReconState())
    for la, lb in zip(a.recon.levels[:-1], b.recon.levels[:-1]):
        assert torch.equal(la.occ_logits, lb.occ_logits)   # coarse levels untouched
    fa, fb = a.recon.levels[-1], b.recon.levels[-1]
    assert torch.equal(fa.coords, fb.coords)
    torch.testing.assert_close(fb.occ_logits, fa.occ_logits + 2.5)
    assert int(fb.occupied.sum()) >= int(fa.occupied.sum())
    assert b.panoptic.coords.shape[0] == int(fb.occupied.sum())
    # Training mode never shifts: the loss sees the head's logits.
    net.train(), ref.train()
    with torch.no_grad():
        ta, _ = ref(fragment(), ReconState())
        tb, _ = net(fragment(), ReconState())
    torch.testing.assert_close(tb.recon.levels[-1].occ_logits, ta.recon.levels[-1].occ_logits)


@pytest.mark.parametrize("mode, cols", [("voxels", 0), ("images", 1)])
def test_a_head_of_both_features_narrows_to_one_kind(mode, cols):
    both = get_preset("tiny")
    torch.manual_seed(0)
    stored = EPRecon(both).state_dict()
    cfg = dataclasses.replace(both, panoptic=dataclasses.replace(both.panoptic,
                                                                 features_from=mode))
    net = EPRecon(cfg)
    weights = net.widen_weights(stored, both)
    # Every parameter of the narrow head is there and nothing else: a strict load.
    net.load_state_dict(weights, strict=True)
    gone = "panoptic.image_attn." if mode == "voxels" else "panoptic.voxel_proj."
    assert any(k.startswith(gone) for k in stored)
    assert not any(k.startswith(gone) for k in weights)
    d = both.panoptic.hidden
    fused = [k for k in stored if k.startswith("panoptic.fuse.") and k.endswith(".weight")]
    assert fused
    for k in fused:
        # The kept kind's columns: the voxel part comes first in the concatenation.
        assert torch.equal(weights[k], stored[k][:, cols * d:(cols + 1) * d])
    # The same kind stored as wanted: nothing changes.
    same = net.widen_weights(net.state_dict(), cfg)
    assert all(torch.equal(same[k], v) for k, v in net.state_dict().items())


def test_image_networks_run_a_few_views_at_a_time_outside_training(monkeypatch):
    # Outside training large views go through the image networks in chunks (memory);
    # the outputs must be the batched call's, and training keeps one batched call.
    import eprecon.model.network as network

    calls = []

    class Probe(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 4, 3, padding=1)

        def forward(self, x):
            calls.append(x.shape[0])
            return [self.conv(x), None, self.conv(x).mean(1, keepdim=True)]

    torch.manual_seed(0)
    probe = Probe().eval()
    images = torch.rand(5, 3, 16, 24)
    monkeypatch.setattr(network, "_PIXELS_PER_CALL", 2 * 16 * 24)
    with torch.no_grad():
        got = network._in_chunks(probe, images)
        assert calls == [2, 2, 1]
        want = probe(images)
    assert isinstance(got, list) and got[1] is None
    for g, w in zip((got[0], got[2]), (want[0], want[2])):
        assert g.shape == w.shape
        assert torch.allclose(g, w, atol=1e-6)
    # The module's own resolution decides the chunk, not the input's.
    calls.clear()
    with torch.no_grad():
        network._in_chunks(probe, images, size=(8, 12))
    assert calls == [5]
    calls.clear()
    probe.train()
    network._in_chunks(probe, images)
    assert calls == [5]
