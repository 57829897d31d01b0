"""Image backbones with a feature pyramid, features at strides 4 / 8 / 16.

Two encoders under one FPN (`BackboneConfig.encoder`):
- "mnasnet": MnasNet-style, trained from scratch (below);
- "efficientnet_lite0": the first 8 blocks of EfficientNet-Lite0 (`eprecon.model.efficientnet`),
  whose outputs at strides 4 / 8 / 16 have MnasNet-1.0's channels (24 / 40 / 80), with
  ImageNet weights from the registry (`load_pretrained_encoder`).

MnasNet-1.0 (Tan et al., 2019) is what EPRecon and NeuralRecon use, ImageNet-pretrained;
no weights can be downloaded here, so it is written out and trained from scratch. The
layer sizes follow MnasNet-1.0 up to stride 16 (channels 24 / 40 / 80, scaled by
`width_mult`); the FPN (Lin et al., 2017) adds top-down context so that stride-4 features
also see the stride-16 receptive field.

Loading ImageNet MnasNet weights, where a user has them: torchvision's `mnasnet1_0`
state dict maps onto `MnasNetFPN.stages` block by block (`layers.0-7` -> `stem`,
`layers.8` -> `stages.0`, `layers.9` -> `stages.1`, `layers.10` -> `stages.2`); see
`load_torchvision_mnasnet`. Always load such files with `weights_only=True`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn

from eprecon.config import check_choices
from eprecon.model.efficientnet import (
    STRIDE_BLOCKS,
    EfficientNetLite0,
    Lite0Config,
    LoadReport,
    load_imagenet_weights,
    normalize_imagenet,
)

# (expansion, out channels, repeats, first stride, kernel) of MnasNet-1.0's stages that
# reach stride 16.
_MNASNET_STAGES: tuple[tuple[int, int, int, int, int], ...] = (
    (3, 24, 3, 2, 3),
    (3, 40, 3, 2, 5),
    (6, 80, 3, 2, 5),
)


@dataclass(frozen=True)
class BackboneConfig:
    """Sizes of the image backbone.

    Attributes:
        width_mult: channel multiplier of MnasNet (1.0 = the paper's 24 / 40 / 80
            channels at strides 4 / 8 / 16); a factor, > 0.
        repeats: inverted-residual blocks in each of the three stages (MnasNet-1.0:
            3, 3, 3), each >= 1.
        norm: "batch" (as MnasNet) or "group" (batch-size independent: a fragment is one
            batch of 9 views, and statistics over 9 views of one room are poor).
        encoder: "mnasnet" (the three fields above size it) or "efficientnet_lite0"
            (fixed sizes, frozen ImageNet batch-norm statistics; the fields above are
            not used).
    """

    width_mult: float = 1.0
    repeats: tuple[int, int, int] = (3, 3, 3)
    norm: Literal["batch", "group"] = "group"
    encoder: Literal["mnasnet", "efficientnet_lite0"] = "mnasnet"

    def __post_init__(self) -> None:
        check_choices(self)
        if not self.width_mult > 0 or len(self.repeats) != 3 or any(r < 1 for r in self.repeats):
            raise ValueError(f"BackboneConfig needs width_mult > 0 and three repeats >= 1, "
                             f"got {self.width_mult}, {self.repeats}")

    @property
    def channels(self) -> tuple[int, int, int]:
        """Output channels at strides 4, 8, 16."""
        if self.encoder == "efficientnet_lite0":
            return (24, 40, 80)
        return tuple(_round8(c * self.width_mult) for _, c, _, _, _ in _MNASNET_STAGES)


def _round8(x: float) -> int:
    # MnasNet rounds channels to multiples of 8, never below 90% of the scaled value.
    v = max(8, int(x + 4) // 8 * 8)
    return v + 8 if v < 0.9 * x else v


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        groups = 8 if channels % 8 == 0 else 1
        return nn.GroupNorm(groups, channels)
    raise ValueError(f"norm must be 'batch' or 'group', got {kind!r}")


class _InvertedResidual(nn.Module):
    def __init__(self, c_in: int, c_out: int, kernel: int, stride: int, expansion: int,
                 norm: str) -> None:
        super().__init__()
        mid = c_in * expansion
        self.residual = c_in == c_out and stride == 1
        self.layers = nn.Sequential(
            nn.Conv2d(c_in, mid, 1, bias=False), _norm(norm, mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, mid, kernel, stride, kernel // 2, groups=mid, bias=False),
            _norm(norm, mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid, c_out, 1, bias=False), _norm(norm, c_out),
        )

    def forward(self, x: Tensor) -> Tensor:
        y = self.layers(x)
        return x + y if self.residual else y


class MnasNetFPN(nn.Module):
    """Images to features at strides 4, 8 and 16.

    forward(images: (V, 3, H, W) float, RGB in [0, 1]) -> [(V, C4, H/4, W/4),
    (V, C8, H/8, W/8), (V, C16, H/16, W/16)] with (C4, C8, C16) = `config.channels`
    (sizes rounded up for H, W not divisible by 16).
    """

    # ImageNet statistics, as MnasNet was trained with; kept so that pretrained weights
    # (if a user loads them) see the input they expect.
    _MEAN = (0.485, 0.456, 0.406)
    _STD = (0.229, 0.224, 0.225)

    def __init__(self, config: BackboneConfig = BackboneConfig()) -> None:
        super().__init__()
        self.config = config
        n = config.norm
        c0 = _round8(32 * config.width_mult)
        c1 = _round8(16 * config.width_mult)
        self.stem = nn.Sequential(
            nn.Conv2d(3, c0, 3, 2, 1, bias=False), _norm(n, c0), nn.ReLU(inplace=True),
            nn.Conv2d(c0, c0, 3, 1, 1, groups=c0, bias=False), _norm(n, c0),
            nn.ReLU(inplace=True),
            nn.Conv2d(c0, c1, 1, bias=False), _norm(n, c1),
        )
        stages = []
        c_in = c1
        for (expansion, _, _, stride, kernel), c_out, reps in zip(
                _MNASNET_STAGES, config.channels, config.repeats):
            blocks = [_InvertedResidual(c_in if i == 0 else c_out, c_out, kernel,
                                        stride if i == 0 else 1, expansion, n)
                      for i in range(reps)]
            stages.append(nn.Sequential(*blocks))
            c_in = c_out
        self.stages = nn.ModuleList(stages)
        self.lateral, self.smooth = _fpn_layers(config.channels)
        self.register_buffer("mean", torch.tensor(self._MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(self._STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> list[Tensor]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (V, 3, H, W), got {tuple(images.shape)}")
        x = _channels_last((images - self.mean) / self.std)
        x = self.stem(x)
        f4 = self.stages[0](x)
        f8 = self.stages[1](f4)
        f16 = self.stages[2](f8)
        return _contiguous(_top_down(f4, f8, f16, self.lateral, self.smooth))


def _channels_last(x: Tensor) -> Tensor:
    """The encoders run on channels-last images: oneDNN's depthwise and 1x1 convolutions
    are faster in that layout. Measured 2026-12-24 (AMD EPYC with AVX-512, 9 images of
    240 x 320, the shipped MnasNet FPN): 227 -> 100 ms at 2 threads, 234 -> 187 ms at 1;
    the features differ by rounding only (2e-6 of their magnitude)."""
    return x.contiguous(memory_format=torch.channels_last)


def _contiguous(features: list[Tensor]) -> list[Tensor]:
    # Back to the usual layout for the consumers (grid sampling, views, reshapes).
    return [f.contiguous() for f in features]


def _fpn_layers(channels: tuple[int, int, int]) -> tuple[nn.ModuleList, nn.ModuleList]:
    """The FPN's 1x1 laterals (strides 4 and 8 to the stride-16 width) and 3x3 smoothing
    convolutions back to each level's width."""
    c4, c8, c16 = channels
    lateral = nn.ModuleList([nn.Conv2d(c4, c16, 1), nn.Conv2d(c8, c16, 1)])
    smooth = nn.ModuleList([nn.Conv2d(c16, c4, 3, padding=1), nn.Conv2d(c16, c8, 3, padding=1)])
    return lateral, smooth


def _top_down(f4: Tensor, f8: Tensor, f16: Tensor, lateral: nn.ModuleList,
              smooth: nn.ModuleList) -> list[Tensor]:
    """FPN top-down pass: stride-16 context added to the stride-8 and stride-4 maps."""
    mid = lateral[1](f8) + nn.functional.interpolate(f16, size=f8.shape[-2:], mode="nearest")
    low = lateral[0](f4) + nn.functional.interpolate(mid, size=f4.shape[-2:], mode="nearest")
    return [smooth[0](low), smooth[1](mid), f16]


class EfficientLiteFPN(nn.Module):
    """Images to features at strides 4, 8 and 16 with EfficientNet-Lite0's first 8 blocks.

    forward(images: (V, 3, H, W) float, RGB in [0, 1]) -> [(V, 24, ceil(H/4), ceil(W/4)),
    (V, 40, ceil(H/8), ceil(W/8)), (V, 80, ceil(H/16), ceil(W/16))], as `MnasNetFPN`.
    """

    def __init__(self, config: BackboneConfig = BackboneConfig(encoder="efficientnet_lite0")
                 ) -> None:
        super().__init__()
        self.config = config
        self.encoder = EfficientNetLite0(Lite0Config(num_blocks=STRIDE_BLOCKS[16] + 1,
                                                     classifier=False))
        self.lateral, self.smooth = _fpn_layers(config.channels)

    def forward(self, images: Tensor) -> list[Tensor]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (V, 3, H, W), got {tuple(images.shape)}")
        f4, f8, f16 = self.encoder.features(_channels_last(normalize_imagenet(images)),
                                            (4, 8, 16))
        return _contiguous(_top_down(f4, f8, f16, self.lateral, self.smooth))


def build_backbone(config: BackboneConfig) -> nn.Module:
    """The backbone `config.encoder` names (`MnasNetFPN` or `EfficientLiteFPN`)."""
    if config.encoder == "efficientnet_lite0":
        return EfficientLiteFPN(config)
    return MnasNetFPN(config)


def load_pretrained_encoder(backbone: nn.Module,
                            state: Mapping[str, Tensor] | None = None) -> LoadReport | None:
    """ImageNet weights into a backbone's encoder where it has them (`EfficientLiteFPN`:
    every encoder tensor, from the installed registry package unless `state` is given);
    None for a backbone without pretrained weights (`MnasNetFPN`). The FPN layers keep
    their initial values."""
    if isinstance(backbone, EfficientLiteFPN):
        return load_imagenet_weights(backbone.encoder, state)
    return None


def torchvision_name(name: str) -> str | None:
    """The torchvision `mnasnet1_0` state-dict key of one of our parameters, if it has one.

    Our stem and stages repeat torchvision's module order exactly, so names map by prefix:
    `stem.i.*` -> `layers.i.*` and `stages.s.*` -> `layers.(8 + s).*`.
    """
    if name.startswith("stem."):
        return "layers." + name[len("stem."):]
    if name.startswith("stages."):
        stage, rest = name[len("stages."):].split(".", 1)
        return f"layers.{8 + int(stage)}.{rest}"
    return None


def load_torchvision_mnasnet(model: MnasNetFPN, state: Mapping[str, Tensor]) -> list[str]:
    """Copy a torchvision `mnasnet1_0` state dict into `model` where names and shapes agree.

    Meaningful for `BackboneConfig(width_mult=1.0, repeats=(3, 3, 3), norm="batch")`; the
    FPN layers stay as initialised. Returns the names of the entries that were loaded.
    """
    own = model.state_dict()
    loaded = []
    with torch.no_grad():
        for mine, value in own.items():
            src = torchvision_name(mine)
            if src is not None and src in state and state[src].shape == value.shape:
                value.copy_(state[src])
                loaded.append(mine)
    return loaded
