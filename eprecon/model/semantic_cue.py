"""A per-view semantic cue for the panoptic head: a small head on the stride-4 image features
labels every pixel of every view (ScanNet-20), and each voxel gets the class distribution
of the pixels it projects to, averaged over the views that see it. An extension beyond the
paper, off in the `paper` preset (`PanopticConfig.semantic_cue`).

Why: the panoptic head learns classes from 3D losses on the occupied fine voxels of a
fragment (a few thousand voxels a step, one Hungarian-matched mask per segment); trained
from scratch in a few CPU hours it labels nearly every voxel "wall" or "floor" (measured:
mIoU 1.6 on held-out rooms). Label images are a dense 2D target: every pixel of every view
supervises the backbone, as the depth images do for `depth_cue`. The voxel head still
decides: its logits get the views' log-probabilities added (a product of experts with a
learned gain), so it can correct the views where 3D context says otherwise.

    head = SemanticHead2D(24)
    logits = head(features[0])                           # (V, 20, h, w)
    probs = semantic_cue_probs(logits, views, depth_m)   # (N, 20) per voxel
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eprecon.model.projection import ViewSamples, sample_features

# Pixels without a benchmark class in the label images (unannotated, ceiling, other
# NYU40 ids) carry this target and get no loss.
IGNORE_INDEX = -1
# A voxel farther behind a view's predicted surface than
#   OCCLUSION_REL * depth + OCCLUSION_ABS_M
# is taken as hidden in that view: the pixel shows what occludes it. Loose, because the
# depth cue's maps are ~25 % off on held-out rooms.
OCCLUSION_REL = 0.2
OCCLUSION_ABS_M = 0.1


class SemanticHead2D(nn.Module):
    """Per-pixel class logits from the stride-4 features, optionally with context from
    the stride-16 ones.

    forward(feats: (V, C, h, w) float, context: (V, C16, h', w') float or None)
        -> (V, num_classes, h, w) float logits.

    With `context_channels` > 0 a 1x1 projection of the context map is upsampled
    (bilinear) to the stride-4 grid and added to the first layer's output. It starts at
    zero: a head without context (weights without `context.*`) computes the same logits
    when loaded into one with it, and training grows the context from there.
    """

    def __init__(self, in_channels: int, num_classes: int = 20, hidden: int = 32,
                 context_channels: int = 0) -> None:
        super().__init__()
        if in_channels < 1 or hidden < 1 or num_classes < 2 or context_channels < 0:
            raise ValueError("in_channels and hidden must be positive, num_classes >= 2, "
                             "context_channels >= 0")
        self.num_classes = num_classes
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=2, dilation=2), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, num_classes, 1))
        self.context: nn.Conv2d | None = None
        if context_channels:
            self.context = nn.Conv2d(context_channels, hidden, 1)
            nn.init.zeros_(self.context.weight)
            nn.init.zeros_(self.context.bias)

    def forward(self, feats: Tensor, context: Tensor | None = None) -> Tensor:
        if feats.dim() != 4:
            raise ValueError(f"feats must be (V, C, h, w), got {tuple(feats.shape)}")
        if self.context is None:
            if context is not None:
                raise ValueError("this head was built without context_channels")
            return self.net(feats)
        if context is None or context.dim() != 4 or context.shape[0] != feats.shape[0]:
            raise ValueError(f"context must be ({feats.shape[0]}, C, h, w), got "
                             f"{None if context is None else tuple(context.shape)}")
        x = self.net[0](feats)
        x = x + F.interpolate(self.context(context), size=feats.shape[-2:], mode="bilinear",
                              align_corners=False)
        for layer in self.net[1:]:
            x = layer(x)
        return x


def view_weights(views: ViewSamples, depth_m: Tensor | None) -> Tensor:
    """(V, N) float weight of each view for each voxel: 1 where the view sees the voxel
    and (with depth maps) the voxel is not hidden behind the view's surface (or the
    view's depth there is unknown, 0), else 0; a voxel hidden in every view that sees it
    falls back to all of them.

    Args:
        views: the voxels' `ViewSamples`.
        depth_m: (V, 1, h, w) float depth maps, metres, or None (visibility only).
    """
    valid = views.valid.to(views.depth.dtype)
    if depth_m is None:
        return valid
    if depth_m.dim() != 4 or depth_m.shape[:2] != (views.grid.shape[0], 1):
        raise ValueError(f"depth_m must be ({views.grid.shape[0]}, 1, h, w), got "
                         f"{tuple(depth_m.shape)}")
    d = sample_features(depth_m, views.grid)[..., 0].to(views.depth.dtype)  # (V, N)
    # Where the depth is unknown (0: a measured map's holes) nothing says the voxel is
    # hidden: the view counts.
    known = sample_features((depth_m > 0).to(depth_m.dtype), views.grid)[..., 0] > 0.999
    seen = ((views.depth <= d * (1.0 + OCCLUSION_REL) + OCCLUSION_ABS_M) | ~known
            ).to(valid.dtype)
    w = valid * seen
    none = w.sum(0, keepdim=True) <= 0
    return torch.where(none, valid, w)


def semantic_cue_probs(logits: Tensor, views: ViewSamples,
                       depth_m: Tensor | None = None) -> Tensor:
    """The class distribution the views give each voxel.

    Args:
        logits: (V, C, h, w) float per-pixel class logits (any resolution: `views.grid`
            is resolution-independent).
        views: the voxels' `ViewSamples` (grid (V, N, 2), valid (V, N), depth (V, N)).
        depth_m: (V, 1, h', w') float depth maps for the occlusion test, or None.
    Returns:
        (N, C) float: the weighted mean over views of the pixels' softmax (bilinear in the
        logits); uniform 1 / C where no view sees the voxel. Rows sum to 1.
    """
    if logits.dim() != 4:
        raise ValueError(f"logits must be (V, C, h, w), got {tuple(logits.shape)}")
    if views.grid.shape[0] != logits.shape[0]:
        raise ValueError(f"{logits.shape[0]} logit maps for {views.grid.shape[0]} views")
    c = logits.shape[1]
    w = view_weights(views, depth_m).float()  # (V, N)
    total = w.sum(0)  # (N,)
    # A view at a time, classes first ((C, N): the softmax runs along contiguous
    # voxels): the (V, N, C) samples at once held ~60 MB at a large fragment's fine
    # level, and their softmax along the strided class axis took 15 ms a call
    # (2026-12-25, AMD EPYC, 1 thread, 9 views x 25k voxels).
    acc = None
    for v in range(logits.shape[0]):
        grid = views.grid[v:v + 1, None].to(logits.dtype)  # (1, 1, N, 2)
        s = F.grid_sample(logits[v:v + 1], grid, mode="bilinear", padding_mode="zeros",
                          align_corners=False)[0, :, 0]  # (C, N), as `sample_features`
        p = torch.softmax(s.float(), dim=0) * w[v]
        acc = p if acc is None else acc + p
    if acc is None:  # no views
        return torch.full((views.grid.shape[1], c), 1.0 / c)
    mean = (acc / total.clamp_min(1e-6)).T.contiguous()
    return torch.where(total[:, None] > 0, mean, torch.full_like(mean, 1.0 / c))


def balanced_cross_entropy(logits: Tensor, target: Tensor, power: float = 0.5,
                           ignore_index: int = IGNORE_INDEX) -> Tensor:
    """Cross-entropy with each class weighted by (its count in `target`) ** -power.

    Why: walls and floor cover most pixels and voxels of a room; with plain cross-entropy
    a head trained for a few CPU hours predicts only those two (measured: the semantic cue's
    head after 620 steps, IoU 0 for every other class on validation rooms), and mIoU
    averages over classes. power 0 is plain cross-entropy, 1 equalises the classes.

    Args:
        logits: (N, C) or (V, C, h, w) float. target: (N,) or (V, h, w) int64 in
            [0, C) or `ignore_index`.
    Returns:
        () float, the weighted mean (weights computed without gradient); 0 with a
        gradient path when no target is valid.
    """
    c = logits.shape[1]
    valid = target != ignore_index
    if not bool(valid.any()):
        return logits.sum() * 0.0
    with torch.no_grad():
        counts = torch.bincount(target[valid].reshape(-1), minlength=c).float()
        weight = counts.clamp_min(1.0).pow(-float(power))
    return F.cross_entropy(logits.float(), target, weight=weight.to(logits.device),
                           ignore_index=ignore_index)


def semantic_loss_2d(logits: Tensor, target: Tensor, power: float = 0.5) -> Tensor:
    """Cross-entropy of per-pixel logits over the pixels with a benchmark class.

    Args:
        logits: (V, C, h, w) float.
        target: (V, h', w') int64 training ids 0..C-1, IGNORE_INDEX elsewhere; resized to
            the logits' size (nearest) when the sizes differ.
        power: class balancing (`balanced_cross_entropy`); 0: plain cross-entropy.
    Returns:
        () float; 0 with a gradient path when no pixel has a class.
    """
    if logits.dim() != 4 or target.dim() != 3 or logits.shape[0] != target.shape[0]:
        raise ValueError(f"logits must be (V, C, h, w) and target (V, h, w) with the same V, "
                         f"got {tuple(logits.shape)} and {tuple(target.shape)}")
    target = target.to(logits.device)
    if target.shape[-2:] != logits.shape[-2:]:
        target = F.interpolate(target[:, None].float(), size=logits.shape[-2:],
                               mode="nearest")[:, 0].long()
    target = target.long()
    bad = (target < 0) | (target >= logits.shape[1])
    target = torch.where(bad, torch.full_like(target, IGNORE_INDEX), target)
    return balanced_cross_entropy(logits, target, power)
