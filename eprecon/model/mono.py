"""A separate small image network for the per-view cues: depth (and classes) of every view.

Beyond the paper (`ModelConfig.mono`, off in the `paper` preset). The depth cue
(`eprecon.model.depth_cue`) and the semantic cue (`eprecon.model.semantic_cue`) began as
small heads on the main backbone's stride-4 features. Measured on a validation room
(2026-12-17): the reconstruction's occupancy AUC is 0.71 / 0.60 / 0.78 at the three levels,
and the TSDF that ground-truth depth implies separates occupied from free voxels with AUC
0.91 / 0.88 / 0.90, but the head's depth (log-depth L1 0.21) only with 0.62 / 0.53 / 0.55.
The cue is where the geometry is, and its quality is the depth map's. Trained from
scratch, the main backbone is shaped by the 3D losses as well as the cues' (and a
change to it is a change to everything the 3D network learnt); a network of its own is
trained on dense 2D targets alone, with large batches of single images, at a fraction of
a 3D step's cost, and swapped in without touching the rest.

    net = MonoNet(MonoConfig())
    depth_m, class_logits = net(images)   # (V, 1, h/4, w/4) metres, (V, 20, h/4, w/4)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from torch import Tensor, nn
from torch.nn import functional as F

from eprecon.config import check_choices
from eprecon.model.backbone import BackboneConfig, build_backbone
from eprecon.model.depth_cue import DepthHead
from eprecon.model.semantic_cue import SemanticHead2D


@dataclass(frozen=True)
class MonoConfig:
    """Sizes of the cue network.

    Attributes:
        image_size: (h, w) pixels the views are resized to first (area / bilinear,
            antialiased), each >= 16; its outputs are at a quarter of it. Smaller than
            the main network's: measured on 2 threads, 9 views take 54 ms at 180 x 240
            and 163 ms at 240 x 320.
        width_mult, repeats: its MnasNet FPN (`BackboneConfig`: channel multiplier > 0,
            blocks per stage >= 1); smaller than the main backbone (it runs on every view
            of every fragment, inside the latency budget). Not used by the Lite0 encoder.
        encoder: "mnasnet" (trained from scratch, batch norm) or "efficientnet_lite0"
            (ImageNet-pretrained blocks under the same FPN, frozen batch-norm statistics;
            `eprecon.model.backbone.EfficientLiteFPN`).
        hidden: channels of its heads' hidden layers.
        depth: a per-pixel depth head (`DepthHead`): the depth cue then comes from it.
        semantic: a per-pixel class head (`SemanticHead2D`, with stride-16 context): the
            semantic cue then comes from it.
        num_classes: classes of that head (ScanNet-20: 20).
        test_scales: in eval mode, the views are run at these multiples of `image_size`
            (factors in [0.25, 4]) and the outputs averaged (class log-probabilities;
            depth), resized to the output grid of `image_size` (test-time augmentation;
            (1.0,): none). Training is unchanged.
        test_flip: in eval mode, each of those runs also on the views mirrored left-right
            (the output mirrored back), twice the cost.
    """

    image_size: tuple[int, int] = (180, 240)
    width_mult: float = 0.5
    repeats: tuple[int, int, int] = (2, 2, 2)
    encoder: Literal["mnasnet", "efficientnet_lite0"] = "mnasnet"
    hidden: int = 32
    depth: bool = True
    semantic: bool = True
    num_classes: int = 20
    test_scales: tuple[float, ...] = (1.0,)
    test_flip: bool = False

    def __post_init__(self) -> None:
        check_choices(self)
        if not self.width_mult > 0 or any(r < 1 for r in self.repeats) or self.hidden < 1:
            raise ValueError(f"MonoConfig needs width_mult > 0, repeats >= 1 and hidden >= 1, "
                             f"got {self.width_mult}, {self.repeats}, {self.hidden}")
        if len(self.image_size) != 2 or min(self.image_size) < 16:
            raise ValueError(f"image_size must be (h, w) of at least 16, got {self.image_size}")
        if not (self.depth or self.semantic):
            raise ValueError("MonoConfig needs the depth head, the class head or both")
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {self.num_classes}")
        scales = tuple(self.test_scales)
        if not scales or not all(isinstance(f, (int, float)) and not isinstance(f, bool)
                                 and 0.25 <= f <= 4 for f in scales):
            raise ValueError(f"test_scales must be factors in [0.25, 4], got {self.test_scales}")
        if any(min(self.test_size(f)) < 16 for f in scales):
            raise ValueError(f"test_scales {scales} make images under 16 pixels from "
                             f"{self.image_size}")
        object.__setattr__(self, "test_scales", tuple(float(f) for f in scales))

    def test_size(self, factor: float) -> tuple[int, int]:
        """(h, w) of the views at `factor` times `image_size`."""
        return (round(self.image_size[0] * factor), round(self.image_size[1] * factor))


class MonoNet(nn.Module):
    """Per-view depth and class logits from the images alone.

    forward(images: (V, 3, H, W) float RGB in [0, 1], any H, W) ->
        depth_m: (V, 1, h/4, w/4) float metres (`DepthHead`'s range), or None without
            the depth head,
        logits: (V, num_classes, h/4, w/4) float, or None without the semantic head,
        with (h, w) = `config.image_size`.
    """

    def __init__(self, config: MonoConfig = MonoConfig()) -> None:
        super().__init__()
        self.config = config
        # Batch norm: eval-time cost is a scale and shift (group norm measured 20% of the
        # net's time), and the 2D training batches are large enough for its statistics.
        bb = BackboneConfig(width_mult=config.width_mult, repeats=config.repeats, norm="batch",
                            encoder=config.encoder)
        self.backbone = build_backbone(bb)
        c4, _, c16 = bb.channels
        self.depth = DepthHead(c4, config.hidden) if config.depth else None
        self.semantic = (SemanticHead2D(c4, config.num_classes, config.hidden,
                                        context_channels=c16)
                         if config.semantic else None)

    def forward(self, images: Tensor) -> tuple[Tensor | None, Tensor | None]:
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (V, 3, H, W), got {tuple(images.shape)}")
        cfg = self.config
        runs = [(cfg.image_size, False)]
        if not self.training:
            runs = [(cfg.test_size(f), flip) for f in cfg.test_scales
                    for flip in ((False, True) if cfg.test_flip else (False,))]
        if len(runs) == 1 and runs[0] == (cfg.image_size, False):
            return self._heads(_resized(images, cfg.image_size))
        # Test-time augmentation. Measured on 2D views of 17 rooms no weight saw
        # (2026-12-18): scales 0.83 / 1 / 1.2 with mirroring raised the 2D mIoU by 2.3-3.3 points;
        # the network errs differently at each scale and side, and the mean of its
        # log-probabilities keeps what they agree on.
        # The stride-4 grid of `image_size` (two stride-2 convolutions, padded: ceil).
        out_size = (-(-cfg.image_size[0] // 4), -(-cfg.image_size[1] // 4))
        depth_sum: Tensor | None = None
        logp_sum: Tensor | None = None
        for size, flip in runs:
            x = _resized(images, size)
            depth, logits = self._heads(x.flip(-1) if flip else x)
            if depth is not None:
                depth = F.interpolate(depth.flip(-1) if flip else depth, size=out_size,
                                      mode="bilinear", align_corners=False)
                depth_sum = depth if depth_sum is None else depth_sum + depth
            if logits is not None:
                logp = F.interpolate(logits.flip(-1) if flip else logits, size=out_size,
                                     mode="bilinear", align_corners=False).log_softmax(1)
                logp_sum = logp if logp_sum is None else logp_sum + logp
        n = len(runs)
        return (None if depth_sum is None else depth_sum / n,
                None if logp_sum is None else logp_sum / n)

    def _heads(self, images: Tensor) -> tuple[Tensor | None, Tensor | None]:
        f4, _, f16 = self.backbone(images)
        logits = None if self.semantic is None else self.semantic(f4, f16)
        return (None if self.depth is None else self.depth(f4)), logits


def _resized(images: Tensor, size: tuple[int, int]) -> Tensor:
    """(V, 3, H, W) images at `size` (area-like antialiased bilinear when smaller)."""
    if tuple(images.shape[-2:]) == tuple(size):
        return images
    return F.interpolate(images, size=size, mode="bilinear", align_corners=False,
                         antialias=True)
