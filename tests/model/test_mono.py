"""The cue network and its place in the model: shapes, bad input, gradients, loading, and
the depth cue's vote in the occupancy logits."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from eprecon.model.checkpoint import load_weights, save_checkpoint
from eprecon.model.depth_cue import CUE_CHANNELS, MAX_DEPTH_M, MIN_DEPTH_M
from eprecon.model.mono import MonoConfig, MonoNet
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.presets import get_preset
from eprecon.model.recon import ReconConfig, blend_cue_tsdf, cue_vote
from eprecon.model.types import ReconState
from tests.model.test_network import fragment

TINY_MONO = MonoConfig(image_size=(24, 32), width_mult=0.25, repeats=(1, 1, 1), hidden=8)


def _tiny(mono: MonoConfig | None = TINY_MONO, **panoptic) -> ModelConfig:
    cfg = get_preset("tiny")
    pan = dataclasses.replace(cfg.panoptic, **panoptic)
    return dataclasses.replace(cfg, mono=mono, panoptic=pan)


def test_mono_shapes_range_and_any_input_size():
    torch.manual_seed(0)
    net = MonoNet(TINY_MONO).eval()
    for size in ((24, 32), (48, 64), (37, 53)):
        depth, logits = net(torch.rand(2, 3, *size))
        assert depth.shape == (2, 1, 6, 8)
        assert logits is not None and logits.shape == (2, 20, 6, 8)
        assert bool(((depth >= MIN_DEPTH_M) & (depth <= MAX_DEPTH_M)).all())
    depth, logits = MonoNet(dataclasses.replace(TINY_MONO, semantic=False))(
        torch.rand(1, 3, 24, 32))
    assert logits is None and depth.shape == (1, 1, 6, 8)


def test_mono_bad_config_and_input():
    for bad in (dict(width_mult=0), dict(repeats=(1, 0, 1)), dict(hidden=0),
                dict(num_classes=1), dict(image_size=(8, 32))):
        with pytest.raises(ValueError):
            MonoConfig(**bad)
    with pytest.raises(ValueError, match="V, 3, H, W"):
        MonoNet(TINY_MONO)(torch.rand(3, 24, 32))


def test_test_time_augmentation_known_answer_and_eval_only():
    torch.manual_seed(0)
    plain = MonoNet(TINY_MONO).eval()
    tta = MonoNet(dataclasses.replace(TINY_MONO, test_scales=(1.0, 2.0), test_flip=True))
    tta.load_state_dict(plain.state_dict())
    tta.eval()
    images = torch.rand(2, 3, 24, 32)
    big = torch.nn.functional.interpolate(images, size=(48, 64), mode="bilinear",
                                          align_corners=False, antialias=True)
    # The heads at each size (a plain forward resizes its input to image_size first).
    runs = [plain._heads(x) for x in (images, images.flip(-1), big, big.flip(-1))]
    flipped = (False, True, False, True)

    def back(x, f):
        x = x.flip(-1) if f else x
        return torch.nn.functional.interpolate(x, size=(6, 8), mode="bilinear",
                                               align_corners=False)

    want_d = sum(back(d, f) for (d, _), f in zip(runs, flipped)) / 4
    want_l = sum(back(lg, f).log_softmax(1) for (_, lg), f in zip(runs, flipped)) / 4
    depth, logits = tta(images)
    assert depth.shape == (2, 1, 6, 8) and logits.shape == (2, 20, 6, 8)
    assert torch.allclose(depth, want_d, atol=1e-5)
    assert torch.allclose(logits, want_l, atol=1e-5)
    # Any input size lands on the output grid of image_size.
    assert tta(torch.rand(1, 3, 37, 53))[1].shape == (1, 20, 6, 8)
    # Training sees the plain network.
    tta.train()
    plain.train()
    assert torch.allclose(tta(images)[1], plain(images)[1], atol=1e-6)


def test_test_time_augmentation_bad_config():
    for bad in (dict(test_scales=()), dict(test_scales=(0.1,)), dict(test_scales=(True,)),
                dict(image_size=(24, 32), test_scales=(0.5,))):
        with pytest.raises(ValueError, match="test_scales"):
            MonoConfig(**bad)
    assert MonoConfig(test_scales=(1, 2)).test_scales == (1.0, 2.0)


def test_mono_gradients_reach_the_first_layer():
    net = MonoNet(TINY_MONO)
    depth, logits = net(torch.rand(2, 3, 24, 32))
    (depth.log().mean() + logits.mean()).backward()
    g = net.backbone.stem[0].weight.grad
    assert g is not None and bool(torch.isfinite(g).all()) and float(g.abs().sum()) > 0


def test_model_takes_both_cues_from_the_cue_network():
    torch.manual_seed(0)
    net = EPRecon(_tiny(semantic_cue=True)).eval()
    assert net.depth_head is None and net.panoptic.view_head is None
    inp = fragment()
    with torch.no_grad():
        feats = net.encode(inp.images)
        depth, logits = net.view_cues(inp.images, feats)
        m_depth, _ = net.mono(inp.images)
        out, _ = net(inp, ReconState())
        recon, _ = net.reconstruct(inp, feats, net.prior(inp, feats), ReconState())
    h, w = feats[0].shape[-2:]
    assert depth.shape == (inp.images.shape[0], 1, h, w) and logits.shape[-2:] == (h, w)
    # Resized from the cue network's own grid (bilinear): the same range of values.
    assert float(depth.min()) >= float(m_depth.min()) - 1e-6
    assert float(depth.max()) <= float(m_depth.max()) + 1e-6
    assert torch.equal(out.depth_m, depth) and torch.equal(out.view_semantic_logits, logits)
    # The staged path (reconstruct, then segment) runs the cue network once: reconstruct
    # keeps its class logits for the panoptic head.
    assert torch.equal(recon.view_logits, logits) and torch.equal(recon.depth_m, depth)
    with pytest.raises(ValueError, match="pass the images"):
        net.view_depth(feats)


def test_model_without_semantic_cue_keeps_no_view_logits():
    net = EPRecon(_tiny(semantic_cue=False)).eval()
    inp = fragment()
    with torch.no_grad():
        out, _ = net(inp, ReconState())
    assert out.depth_m is not None and out.view_semantic_logits is None


def test_cue_network_is_frozen_outside_its_stage():
    torch.manual_seed(0)
    net = EPRecon(_tiny(semantic_cue=True)).train()
    inp = fragment()
    out, _ = net(inp, ReconState())
    loss = out.recon.fine.occ_logits.sum() + out.depth_m.sum()
    loss.backward()
    assert all(p.grad is None for p in net.mono.parameters())
    assert any(p.grad is not None for p in net.recon.parameters())


def test_config_json_round_trip_with_and_without_the_cue_network():
    for cfg in (_tiny(), _tiny(mono=None)):
        assert ModelConfig.from_dict(cfg.to_dict()) == cfg
        assert ModelConfig.from_dict(__import__("json").loads(cfg.to_json())) == cfg
    with pytest.raises(ValueError, match="mono"):
        dataclasses.replace(_tiny(), mono={"width_mult": 0.5})


def test_init_from_a_model_with_heads_drops_what_the_cue_network_replaces(tmp_path):
    torch.manual_seed(0)
    old_cfg = _tiny(mono=None, semantic_cue=True)
    old = EPRecon(old_cfg).eval()
    path = save_checkpoint(tmp_path / "old.safetensors", old, old_cfg)
    new = EPRecon(_tiny(semantic_cue=True))
    load_weights(new, path, allow_missing=True)
    for k, v in old.state_dict().items():
        if not k.startswith(("depth_head.", "panoptic.view_head.")):
            assert torch.equal(new.state_dict()[k], v), k
    # Without allow_missing (a model file of its own) the replaced heads are an error.
    from eprecon.model.checkpoint import CheckpointError
    with pytest.raises(CheckpointError):
        load_weights(EPRecon(_tiny(semantic_cue=True)), path)


def test_cue_vote_known_answer_and_bad_input():
    feats = torch.zeros(5, 5 + 1 + CUE_CHANNELS)
    feats[:, 5] = torch.tensor([0.0, 0.7, 0.7, 1.1, 0.7])  # log1p(views)
    feats[:, 6] = torch.tensor([0.0, 0.0, -0.8, 0.3, 0.0])  # the cue's mean TSDF
    # The cue's spread: 0 exactly where no view knows the depth (unseen, or the last
    # voxel: seen, but only through holes of the depth maps).
    feats[:, 7] = torch.tensor([0.0, 1e-3, 0.2, 0.1, 0.0])
    assert torch.allclose(cue_vote(feats, 0.5), torch.tensor([0.0, 0.5, -0.3, 0.2, 0.0]))
    with pytest.raises(ValueError):
        cue_vote(torch.zeros(4, 2), 0.5)


def test_blend_cue_tsdf_known_answer_and_bad_input():
    feats = torch.zeros(3, 4 + 1 + CUE_CHANNELS)
    feats[:, -2] = torch.tensor([0.5, -1.0, 0.9])  # the cue's mean TSDF
    feats[:, -1] = torch.tensor([0.1, 0.2, 0.0])  # the last voxel: no view knows it
    tsdf = torch.tensor([-0.5, 1.0, 0.3])
    got = blend_cue_tsdf(tsdf, feats, 0.75)
    assert torch.allclose(got, torch.tensor([0.25, -0.5, 0.3]))
    assert torch.equal(blend_cue_tsdf(tsdf, feats, 0.0), tsdf)
    with pytest.raises(ValueError):
        blend_cue_tsdf(tsdf[:2], feats, 0.5)
    for bad in ((0.5, 0.5), (0.0, 0.0, 1.5)):
        with pytest.raises(ValueError, match="sensor_tsdf_weight"):
            ReconConfig(depth_cue=True, sensor_tsdf_weight=bad)
    with pytest.raises(ValueError, match="depth cue"):
        ReconConfig(depth_cue=False, sensor_tsdf_weight=(0.0, 0.0, 1.0))


def _recon_three_ways(base, **recon_changes):
    """The recon of one fragment by an untrained `base` net: as configured, then with
    `recon_changes` from predicted depth, then with them from 'sensor' depth (the same
    maps). Returns (plain, predicted, measured, feats, depth, inp)."""
    torch.manual_seed(0)
    net = EPRecon(base).eval()
    inp = fragment()
    with torch.no_grad():
        feats = net.encode(inp.images)
        prior = net.prior(inp, feats)
        depth = net.view_depth(feats)
        plain, _ = net.recon(inp, feats, prior.coarse_coords, ReconState(), None, depth)
        net.recon.config = dataclasses.replace(base.recon, **recon_changes)
        predicted, _ = net.recon(inp, feats, prior.coarse_coords, ReconState(), None, depth)
        measured, _ = net.recon(inp, feats, prior.coarse_coords, ReconState(), None, depth,
                                depth_from_sensor=True)
    return plain, predicted, measured, feats, depth, inp


def test_measured_depth_moves_the_fine_tsdf_and_predicted_depth_does_not():
    base = _tiny(mono=None)
    # Every voxel passes children, so that the untrained net reaches the fine level.
    base = dataclasses.replace(base, recon=dataclasses.replace(
        base.recon, child_thresholds=(-1e9, -1e9)))
    plain, predicted, measured, *_ = _recon_three_ways(
        base, sensor_tsdf_weight=(0.0, 0.0, 1.0))
    fine = plain.levels[-1]
    assert fine.coords.shape[0] > 0
    assert torch.equal(predicted.levels[-1].tsdf, fine.tsdf)
    # The coarser levels (weight 0) are as they were; the fine TSDF is the cue's.
    for a, b in zip(measured.levels[:-1], plain.levels[:-1]):
        assert torch.equal(a.tsdf, b.tsdf)
    assert torch.equal(measured.levels[-1].coords, fine.coords)
    assert not torch.allclose(measured.levels[-1].tsdf, fine.tsdf)
    assert bool((measured.levels[-1].tsdf.abs() <= 1.0 + 1e-6).all())


def test_sensor_cue_gain_config_is_checked():
    for bad in ((1.0, 1.0), (1.0, -1.0, 0.0), (float("nan"), 0.0, 0.0)):
        with pytest.raises(ValueError, match="sensor_cue_gain"):
            ReconConfig(depth_cue=True, sensor_cue_gain=bad)
    with pytest.raises(ValueError, match="depth cue"):
        ReconConfig(depth_cue=False, sensor_cue_gain=(1.0, 0.0, 0.0))
    ReconConfig(depth_cue=False, sensor_cue_gain=(0.0, 0.0, 0.0))


def test_sensor_depth_votes_in_the_coarse_logits_and_predicted_depth_does_not():
    base = _tiny(mono=None)
    plain, predicted, voted, feats, depth, inp = _recon_three_ways(
        base, sensor_cue_gain=(3.0, 0.0, 0.0))
    with torch.no_grad():
        from eprecon.model.recon import backproject_features
        lvl = plain.levels[0]
        cfg = base.recon
        img = backproject_features(lvl.grid, lvl.coords, feats[2], inp.world_from_cam,
                                   inp.intrinsics, cfg.feature_strides[0], cfg.max_depth_m,
                                   depth, cfg.depth_cue_trunc_voxels * lvl.grid.voxel_size_m)
    assert torch.equal(predicted.levels[0].occ_logits, plain.levels[0].occ_logits)
    expected = plain.levels[0].occ_logits + 3.0 * cue_vote(img, cfg.bands[0])
    assert torch.equal(voted.levels[0].coords, plain.levels[0].coords)
    assert torch.allclose(voted.levels[0].occ_logits, expected, atol=1e-5)
    assert not torch.allclose(voted.levels[0].occ_logits, plain.levels[0].occ_logits)


def test_sensor_depth_replaces_the_prediction():
    torch.manual_seed(0)
    net = EPRecon(_tiny(mono=None)).eval()
    inp = fragment()
    with torch.no_grad():
        feats = net.encode(inp.images)
        predicted = net.view_depth(feats)
        sensor = torch.full_like(predicted, 1.25)
        sensor[:, :, :2] = 0.0  # no measurement in the top rows
        merged, from_sensor = net.with_sensor_depth(
            dataclasses.replace(inp, depth_m=sensor), predicted)
        out, _ = net(dataclasses.replace(inp, depth_m=sensor), ReconState())
    # Holes stay unknown (0): the cue's prediction is not read there.
    assert from_sensor and bool((merged[:, :, :2] == 0).all())
    assert bool((merged[:, :, 2:] == 1.25).all())
    # The recon used the merged depth; the output's depth (the cue's loss) is predicted.
    assert torch.equal(out.recon.depth_m, merged) and torch.equal(out.depth_m, predicted)
    assert net.with_sensor_depth(inp, predicted) == (predicted, False)
    with pytest.raises(ValueError, match="sensor depth"):
        net.with_sensor_depth(dataclasses.replace(inp, depth_m=sensor[:, :, :3]), predicted)


def test_cue_network_without_its_depth_head_leaves_the_depth_to_the_backbone_head(tmp_path):
    torch.manual_seed(0)
    both = _tiny(semantic_cue=True)
    path = save_checkpoint(tmp_path / "both.safetensors", EPRecon(both).eval(), both)
    cfg = _tiny(mono=dataclasses.replace(TINY_MONO, depth=False), semantic_cue=True)
    net = EPRecon(cfg)
    assert net.depth_head is not None and net.mono.depth is None
    load_weights(net, path, allow_missing=True)  # mono.depth.* dropped, depth head new
    net.eval()
    inp = fragment()
    with torch.no_grad():
        feats = net.encode(inp.images)
        depth, logits = net.view_cues(inp.images, feats)
    assert torch.equal(depth, net.depth_head(feats[0]))
    assert torch.equal(logits, torch.nn.functional.interpolate(
        net.mono(inp.images)[1], size=feats[0].shape[-2:], mode="bilinear",
        align_corners=False))
    with pytest.raises(ValueError, match="depth head"):
        MonoConfig(depth=False, semantic=False)


def test_load_model_without_cue_tta_keeps_the_weights(tmp_path):
    from eprecon.inference import load_model

    mono = dataclasses.replace(TINY_MONO, test_scales=(1.0, 1.5), test_flip=True)
    net = EPRecon(_tiny(mono)).eval()
    path = save_checkpoint(tmp_path / "tta.safetensors", net, net.config)
    kept = load_model(path)
    assert kept.mono.config.test_scales == (1.0, 1.5) and kept.config.mono.test_flip
    once = load_model(path, cue_tta=False)
    assert once.mono.config.test_scales == (1.0,) and not once.mono.config.test_flip
    assert once.config.mono == once.mono.config
    for k, v in kept.state_dict().items():
        assert torch.equal(v, once.state_dict()[k])
    images = torch.rand(2, 3, 24, 32)
    assert not torch.allclose(kept.mono(images)[1], once.mono(images)[1])
