import pytest
import torch

from eprecon.model.backbone import (
    BackboneConfig,
    MnasNetFPN,
    load_torchvision_mnasnet,
    torchvision_name,
)


def test_shapes_and_channels():
    m = MnasNetFPN(BackboneConfig())
    assert m.config.channels == (24, 40, 80)
    out = m(torch.rand(2, 3, 64, 96))
    assert [tuple(o.shape) for o in out] == [(2, 24, 16, 24), (2, 40, 8, 12), (2, 80, 4, 6)]
    # Sizes that are not multiples of 16 round up, as a padded stride-2 conv does.
    out = m(torch.rand(1, 3, 50, 70))
    assert [tuple(o.shape[-2:]) for o in out] == [(13, 18), (7, 9), (4, 5)]
    assert MnasNetFPN(BackboneConfig(width_mult=0.5)).config.channels == (16, 24, 40)


def test_bad_input():
    m = MnasNetFPN()
    with pytest.raises(ValueError, match="images"):
        m(torch.rand(3, 64, 64))
    with pytest.raises(ValueError, match="norm"):
        MnasNetFPN(BackboneConfig(norm="layer"))


def test_gradients_reach_every_parameter():
    m = MnasNetFPN(BackboneConfig(width_mult=0.5, repeats=(1, 1, 1)))
    out = m(torch.rand(2, 3, 32, 32))
    sum(o.square().mean() for o in out).backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None or not p.grad.abs().sum()]
    assert missing == []


def test_views_are_independent():
    # Group norm keeps each view's features independent of the other views in the batch.
    m = MnasNetFPN().eval()
    x = torch.rand(3, 3, 32, 48)
    with torch.no_grad():
        together = m(x)
        alone = m(x[1:2])
    for a, b in zip(together, alone):
        torch.testing.assert_close(a[1:2], b, atol=1e-5, rtol=1e-4)


def test_channels_last_encoder_gives_the_usual_layout_and_values(monkeypatch):
    # The encoder runs channels-last for speed: its features come back contiguous, and
    # equal the plain layout's up to rounding.
    import eprecon.model.backbone as backbone

    m = MnasNetFPN().eval()
    x = torch.rand(2, 3, 48, 64)
    with torch.no_grad():
        fast = m(x)
        monkeypatch.setattr(backbone, "_channels_last", lambda t: t)
        plain = m(x)
    for a, b in zip(fast, plain):
        assert a.is_contiguous()
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)


def test_torchvision_weight_mapping_round_trip():
    src = MnasNetFPN(BackboneConfig(norm="batch"))
    state = {torchvision_name(k): v.clone() for k, v in src.state_dict().items()
             if torchvision_name(k) is not None}
    assert "layers.0.weight" in state and "layers.10.2.layers.7.running_var" in state
    dst = MnasNetFPN(BackboneConfig(norm="batch"))
    loaded = load_torchvision_mnasnet(dst, state)
    assert len(loaded) == len(state)
    for k in loaded:
        torch.testing.assert_close(dst.state_dict()[k], src.state_dict()[k])


def test_efficientnet_lite0_encoder_shapes_weights_and_independence():
    from eprecon.model.backbone import EfficientLiteFPN, build_backbone, load_pretrained_encoder

    cfg = BackboneConfig(encoder="efficientnet_lite0")
    m = build_backbone(cfg)
    assert isinstance(m, EfficientLiteFPN) and cfg.channels == (24, 40, 80)
    out = m(torch.rand(2, 3, 64, 96))
    assert [tuple(o.shape) for o in out] == [(2, 24, 16, 24), (2, 40, 8, 12), (2, 80, 4, 6)]
    out = m(torch.rand(1, 3, 50, 70))
    assert [tuple(o.shape[-2:]) for o in out] == [(13, 18), (7, 9), (4, 5)]
    report = load_pretrained_encoder(m)
    # The first 8 blocks: every tensor of the encoder comes from ImageNet.
    assert set(report.loaded) == set(m.encoder.state_dict())
    assert load_pretrained_encoder(MnasNetFPN()) is None
    # Frozen batch-norm statistics keep views independent, in training mode too.
    m.train()
    x = torch.rand(3, 3, 32, 48)
    together = m(x)
    alone = m(x[1:2])
    for a, b in zip(together, alone):
        # (ImageNet weights give larger activations: float round-off differs by batch size)
        torch.testing.assert_close(a[1:2], b, atol=1e-4, rtol=1e-3)
    sum(o.square().mean() for o in together).backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None]
    assert missing == []
    with pytest.raises(ValueError, match="encoder"):
        BackboneConfig(encoder="resnet")
