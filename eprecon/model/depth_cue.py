"""A per-view depth cue for the reconstruction: a small head on the stride-4 image features
predicts each view's depth, and every voxel gets the truncated signed distance that depth
implies, averaged over the views that see it. An extension beyond the paper, off in the
`paper` preset (`ReconConfig.depth_cue`).

Why: the paper's back-projection gives a voxel the mean of its views' features, and the 3D
network must infer from that mean where along each ray the surface lies. With an
ImageNet-pretrained backbone and days of GPU training that works; with a backbone trained
from scratch in a few CPU hours it does not (measured on held-out rooms: occupancy AUC
0.66-0.69 at every level, the fine TSDF ~0.45 wherever the truth is 1). A view's depth map
says directly where its rays end, and depth is a dense 2D target (every pixel of every
view supervises the backbone), which trains in minutes where the 3D losses take hours.
The 3D network still fuses and corrects: the cue is one more input, not the output.

    head = DepthHead(24)
    depth_m = head(features[0])                        # (V, 1, h, w) metres
    cue = depth_cue_features(depth_m, views, trunc_m)  # (N, 2) per voxel
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eprecon.model.projection import ViewSamples, masked_mean_var, sample_features

# Depths the head can say, metres: a log-depth output is clamped to this range so that
# exp() never overflows and the cue stays finite on any input.
MIN_DEPTH_M = 0.05
MAX_DEPTH_M = 20.0
# Channels `depth_cue_features` returns per voxel.
CUE_CHANNELS = 2


class DepthHead(nn.Module):
    """Per-pixel metric depth from the stride-4 features.

    forward(feats: (V, C, h, w) float) -> (V, 1, h, w) float metres in
    [MIN_DEPTH_M, MAX_DEPTH_M]. The output is a log-depth around `prior_depth_m`, so an
    untrained head starts near that depth everywhere.
    """

    def __init__(self, in_channels: int, hidden: int = 32, prior_depth_m: float = 2.0) -> None:
        super().__init__()
        if in_channels < 1 or hidden < 1 or not prior_depth_m > 0:
            raise ValueError("in_channels and hidden must be positive, prior_depth_m > 0")
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 1, 1))
        self.log_prior = math.log(prior_depth_m)

    def forward(self, feats: Tensor) -> Tensor:
        if feats.dim() != 4:
            raise ValueError(f"feats must be (V, C, h, w), got {tuple(feats.shape)}")
        log_d = self.net(feats) + self.log_prior
        return torch.exp(log_d.clamp(math.log(MIN_DEPTH_M), math.log(MAX_DEPTH_M)))


def depth_cue_features(depth_m: Tensor, views: ViewSamples, trunc_m: float) -> Tensor:
    """The TSDF each view's depth implies at the voxels: mean and spread over the views.

    For a voxel at depth z in a view whose depth map reads D at its pixel, the view says
    s = clamp((D - z) / trunc_m, -1, 1) (positive in front of the surface, as the TSDF
    targets are). Pixels whose depth is 0 (unknown: a sensor's holes, a plane sweep's
    rejected pixels) say nothing: a view counts only where all four pixels around the
    voxel's projection are known, so that no hole edge is read as a near surface.

    Args:
        depth_m: (V, 1, h, w) float depth maps, metres (any resolution: `views.grid` is
            resolution-independent).
        views: the voxels' `ViewSamples` (grid (V, N, 2), valid (V, N), depth (V, N)).
        trunc_m: truncation distance, metres (> 0).
    Returns:
        (N, 2) float: the masked mean of s over the views that see the voxel with a known
        depth, and its standard deviation (> 0); both exactly 0 where no such view is.
    """
    if depth_m.dim() != 4 or depth_m.shape[1] != 1:
        raise ValueError(f"depth_m must be (V, 1, h, w), got {tuple(depth_m.shape)}")
    if views.grid.shape[0] != depth_m.shape[0]:
        raise ValueError(f"{depth_m.shape[0]} depth maps for {views.grid.shape[0]} views")
    if not trunc_m > 0:
        raise ValueError(f"trunc_m must be positive, got {trunc_m}")
    d = sample_features(depth_m, views.grid)[..., 0]  # (V, N)
    known = sample_features((depth_m > 0).to(depth_m.dtype), views.grid)[..., 0] > 0.999
    s = ((d - views.depth.to(d.dtype)) / trunc_m).clamp(-1.0, 1.0)
    mean, var, count = masked_mean_var(s.unsqueeze(-1), views.valid & known)
    # The epsilon keeps sqrt's gradient finite where the views agree exactly (var = 0),
    # which they do wherever one view sees a voxel; a spread of exactly 0 marks the
    # voxels no view knows (`eprecon.model.recon.cue_vote` reads it).
    spread = (var.clamp_min(0.0) + 1e-6).sqrt()
    spread = torch.where(count.unsqueeze(1) > 0, spread, torch.zeros_like(spread))
    return torch.cat([mean, spread], dim=1)


def depth_loss(pred_m: Tensor, target_m: Tensor, max_depth_m: float = 10.0) -> Tensor:
    """L1 of log depth over the pixels with a valid target.

    Args:
        pred_m: (V, 1, h, w) float predicted depth, metres.
        target_m: (V, 1, h', w') float ground-truth depth, metres, 0 where unknown; resized
            to the prediction's size (nearest) when the sizes differ.
        max_depth_m: targets beyond this (and below MIN_DEPTH_M) are ignored.
    Returns:
        () float; 0 with a gradient path when no pixel is valid.
    """
    if pred_m.dim() != 4 or target_m.dim() != 4:
        raise ValueError(f"depth maps must be (V, 1, h, w), got {tuple(pred_m.shape)} and "
                         f"{tuple(target_m.shape)}")
    if pred_m.shape[:2] != target_m.shape[:2]:
        raise ValueError(f"predicted {tuple(pred_m.shape)} and target "
                         f"{tuple(target_m.shape)} depth maps disagree")
    target_m = target_m.to(pred_m.device, pred_m.dtype)
    if target_m.shape[-2:] != pred_m.shape[-2:]:
        target_m = F.interpolate(target_m, size=pred_m.shape[-2:], mode="nearest")
    valid = (target_m > MIN_DEPTH_M) & (target_m < max_depth_m) & torch.isfinite(target_m)
    if not bool(valid.any()):
        return pred_m.sum() * 0.0
    err = torch.log(pred_m.float()) - torch.log(target_m.float().clamp_min(MIN_DEPTH_M))
    return err[valid].abs().mean()
