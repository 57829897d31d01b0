"""The depth prior: surface occupancy estimated directly in the FBV (EPRecon, Sec. III-B).

Per view, the backbone's three scales go through a small convolutional transform into
"similarity" features and are merged at one stride (the 1/16 map upsampled, the 1/4 map
pooled). Every voxel of the depth-prior grid (8 cm over the FBV) is projected into every
view; around each projection, deformable sampling gathers `num_points` features at learned
offsets with learned weights (deformable attention, Zhu et al. 2021, with the voxel's
centre feature as the query). The masked mean and variance over the views that see the
voxel (eq. 1-2) go through sparse 3D convolutions and an MLP to one occupancy logit, trained
against 1 - |TSDF| with the log-L1 loss of eq. 3. Voxels above a threshold, pooled to the
coarse level and dilated, are where reconstruction starts.

The released code samples one point per view with plain grid_sample; the paper's
deformable sampling is implemented here (`num_points = 1` with zero offsets recovers the
released behaviour).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eprecon.config import check_choices
from eprecon.geometry.sparse import SparseVoxelTensor
from eprecon.geometry.sparse_conv import SparseSequential, SubmanifoldConv3d
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.projection import masked_mean_var, project_to_views, sample_features

# The depth prior's losses (`DepthPriorConfig.loss`, `depth_prior_loss`).
PriorLoss = Literal["log_l1", "bce"]


@dataclass(frozen=True)
class DepthPriorConfig:
    """Sizes and thresholds of the depth prior.

    Attributes:
        channels: similarity feature channels (official code: 32).
        merge_stride: image pixels per merged-feature pixel, where the three scales are
            merged (official: 8).
        level_factor: depth-prior voxel size over the fine voxel size (2: 8 cm at 4 cm);
            must be one of `ReconConfig.level_factors` (its loss reads that level's
            targets).
        num_points: deformable sampling points per view (1 = plain projection).
        max_offset_px: largest sampling offset, in merged-feature pixels.
        min_views: a voxel needs this many views to get a variance (official: 2).
        conv_channels: channels of the sparse conv layers, one entry a layer.
        threshold: occupancy probability (0..1) above which a voxel is kept (official:
            0.3).
        dilations: 3x3x3 dilations of the kept voxels on the coarse grid (official: 2,
            after one erosion; erosion is left out because with a recall-oriented
            threshold it removes thin structures).
        max_depth_m: views do not see voxels farther than this, metres along the
            camera's +z.
        inputs: what the 3D convolutions see per voxel: "var" (the paper: the variance of
            the views' similarity features) or "mean_var" (also their mean and log1p of
            the view count). On our generated rooms the variance alone hardly separates
            surface from free space (a linear probe's AUC 0.55; the raw RGB variance's
            0.63: large textureless walls look alike from every view), so the prior
            learns next to nothing from it.
        loss: "log_l1" (eq. 3) or "bce" (binary cross-entropy of the logit against the
            same soft target 1 - |TSDF|). Eq. 3 compares sigmoid outputs with an L1, whose
            gradient vanishes with the sigmoid once a voxel's logit is very negative; as
            most voxels are free, training drives the logits there and stalls (measured:
            the loss plateaus after ~400 steps with every probability < 0.3).
    """

    channels: int = 32
    merge_stride: int = 8
    level_factor: int = 2
    num_points: int = 4
    max_offset_px: float = 2.0
    min_views: int = 2
    conv_channels: tuple[int, ...] = (32, 32)
    threshold: float = 0.3
    dilations: int = 1
    max_depth_m: float = 3.0
    inputs: Literal["var", "mean_var"] = "var"
    loss: PriorLoss = "log_l1"

    def __post_init__(self) -> None:
        check_choices(self)


@dataclass
class DepthPriorOutput:
    """What the depth prior found in one FBV.

    Attributes:
        grid: the depth-prior level's grid (8 cm over the FBV).
        coords: (N, 3) int64 voxels of `grid` seen by >= min_views views.
        logits: (N,) float occupancy logits of those voxels.
        coarse_coords: (M, 3) int64 voxels of the coarse level where reconstruction
            starts (kept voxels pooled to the coarse grid, dilated, inside the grid).
    """

    grid: VoxelGrid
    coords: Tensor
    logits: Tensor
    coarse_coords: Tensor

    @property
    def probabilities(self) -> Tensor:
        return torch.sigmoid(self.logits)


class DeformableViewSampler(nn.Module):
    """Features of V views around each voxel's projections, at learned offsets and weights.

    forward(feats (V, C, h, w), grid (V, N, 2) grid_sample coords, valid (V, N) bool)
    -> (V, N, C); rows of invalid views are zero.
    """

    def __init__(self, channels: int, num_points: int, max_offset_px: float) -> None:
        super().__init__()
        self.num_points = num_points
        self.max_offset_px = max_offset_px
        self.offsets = nn.Linear(channels, 2 * num_points)
        self.weights = nn.Linear(channels, num_points)
        self.value = nn.Linear(channels, channels)
        # Start as plain projection: zero offsets and equal weights, so training begins
        # from the released code's behaviour and learns to look around.
        nn.init.zeros_(self.offsets.weight)
        nn.init.zeros_(self.offsets.bias)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def forward(self, feats: Tensor, grid: Tensor, valid: Tensor) -> Tensor:
        v_count, channels, h, w = feats.shape
        out = grid.new_zeros((v_count, grid.shape[1], channels), dtype=feats.dtype)
        for v in range(v_count):
            idx = torch.nonzero(valid[v]).squeeze(1)
            if idx.numel() == 0:
                continue
            g = grid[v, idx].unsqueeze(0)  # (1, M, 2)
            centre = sample_features(feats[v:v + 1], g)[0]  # (M, C)
            if self.num_points == 1:
                out[v, idx] = self.value(centre)
                continue
            off = torch.tanh(self.offsets(centre)).view(-1, self.num_points, 2)
            # Offsets in pixels of the map -> grid_sample units (2 / size per pixel).
            scale = torch.tensor([2.0 / w, 2.0 / h], dtype=off.dtype, device=off.device)
            pts = g[0].unsqueeze(1) + off * (self.max_offset_px * scale)
            samples = sample_features(feats[v:v + 1], pts.unsqueeze(0))[0]  # (M, P, C)
            attn = torch.softmax(self.weights(centre), dim=-1).unsqueeze(-1)
            out[v, idx] = self.value((samples * attn).sum(1))
        return out


class DepthPrior(nn.Module):
    """Occupancy of the depth-prior grid of one fragment from its views' features.

    forward(features, intrinsics, world_from_cam, fbv, image_size) -> DepthPriorOutput
        features: backbone outputs [(V, C4, ., .), (V, C8, ., .), (V, C16, ., .)] at
            strides 4 / 8 / 16.
        intrinsics: (V, 3, 3) of the images; world_from_cam: (V, 4, 4).
        fbv: the fragment's fine grid; image_size: (H, W).
    """

    def __init__(self, in_channels: tuple[int, int, int], coarse_factor: int,
                 config: DepthPriorConfig = DepthPriorConfig()) -> None:
        super().__init__()
        self.config = config
        # Coarse level size over the depth-prior level size (16 cm / 8 cm = 2).
        if coarse_factor % config.level_factor:
            raise ValueError("the coarse level must be a multiple of the depth-prior level")
        self.pool_factor = coarse_factor // config.level_factor
        c = config.channels
        self.transform = nn.ModuleList([
            nn.Sequential(nn.Conv2d(ci, c, 3, padding=1), nn.ReLU(inplace=True),
                          nn.Conv2d(c, c, 3, padding=1))
            for ci in in_channels
        ])
        self.sampler = DeformableViewSampler(c, config.num_points, config.max_offset_px)
        layers: list[nn.Module] = []
        c_in = c if config.inputs == "var" else 2 * c + 1
        for c_out in config.conv_channels:
            layers += [SubmanifoldConv3d(c_in, c_out, 3, bias=False), nn.BatchNorm1d(c_out),
                       nn.ReLU(inplace=True)]
            c_in = c_out
        self.convs = SparseSequential(*layers)
        self.head = nn.Sequential(nn.Linear(c_in, c_in), nn.ReLU(inplace=True),
                                  nn.Linear(c_in, 1))

    def merge(self, features: list[Tensor]) -> Tensor:
        """(V, C, h, w) similarity features at `merge_stride` (strides 4 / 8 / 16 in)."""
        strides = (4, 8, 16)
        target = features[strides.index(self.config.merge_stride)].shape[-2:]
        merged = 0
        for f, s, t in zip(features, strides, self.transform):
            y = t(f)
            if s < self.config.merge_stride:
                y = F.adaptive_avg_pool2d(y, target)
            elif s > self.config.merge_stride:
                y = F.interpolate(y, size=target, mode="bilinear", align_corners=False)
            merged = merged + y
        return merged

    def forward(self, features: list[Tensor], intrinsics: Tensor, world_from_cam: Tensor,
                fbv: VoxelGrid, image_size: tuple[int, int]) -> DepthPriorOutput:
        cfg = self.config
        grid = fbv.coarser(cfg.level_factor)
        sim = self.merge(features)
        coords = grid.all_indices(device=sim.device)
        centres = grid.centers(coords).to(sim.device)
        views = project_to_views(centres, world_from_cam, intrinsics, tuple(sim.shape[-2:]),
                                 cfg.merge_stride, cfg.max_depth_m)
        seen = views.valid.sum(0) >= cfg.min_views
        keep = torch.nonzero(seen).squeeze(1)
        coords = coords[keep]
        if keep.numel() == 0:
            empty = torch.zeros((0, 3), dtype=torch.int64, device=sim.device)
            return DepthPriorOutput(grid, empty, sim.new_zeros(0), empty)
        valid = views.valid[:, keep]
        per_view = self.sampler(sim, views.grid[:, keep], valid)
        mean, var, count = masked_mean_var(per_view, valid)
        if cfg.inputs == "mean_var":
            var = torch.cat([var, mean, torch.log1p(count).unsqueeze(1).to(var.dtype)], 1)
        x = self.convs(SparseVoxelTensor(coords, var))
        logits = self.head(x.feats).squeeze(-1)
        coarse = self.select(coords, logits, grid)
        return DepthPriorOutput(grid, coords, logits, coarse)

    @torch.no_grad()
    def select(self, coords: Tensor, logits: Tensor, grid: VoxelGrid) -> Tensor:
        """(M, 3) coarse-level voxels where reconstruction starts."""
        cfg = self.config
        coarse_dims = tuple(d // self.pool_factor for d in grid.dims)
        keep = torch.sigmoid(logits.float()) > cfg.threshold
        occ = torch.zeros(coarse_dims, dtype=torch.float32, device=coords.device)
        c = torch.div(coords[keep], self.pool_factor, rounding_mode="floor")
        occ[c[:, 0], c[:, 1], c[:, 2]] = 1.0
        occ = occ[None, None]
        for _ in range(cfg.dilations):
            occ = F.max_pool3d(occ, 3, stride=1, padding=1)
        return torch.nonzero(occ[0, 0] > 0)


def depth_prior_loss(logits: Tensor, target_tsdf: Tensor, observed: Tensor,
                     kind: PriorLoss = "log_l1") -> Tensor:
    """EPRecon eq. 3: |log(sigmoid(O) + 1) - log(2 - |T|)|, averaged over voxels; or, with
    `kind="bce"`, the binary cross-entropy of O against 1 - |T| (see DepthPriorConfig).

    Args:
        logits: (N,) occupancy logits.
        target_tsdf: (N,) ground-truth TSDF at those voxels, in units of the truncation,
            in [-1, 1].
        observed: (N,) bool, the ground truth is known there; others do not count.
    Returns:
        () loss; 0 (with a gradient path) when nothing is observed.
    """
    if logits.shape != target_tsdf.shape or logits.shape != observed.shape:
        raise ValueError("logits, target_tsdf and observed must have one shape")
    t = target_tsdf.float().clamp(-1.0, 1.0)
    if kind == "bce":
        err = F.binary_cross_entropy_with_logits(logits.float(), 1.0 - t.abs(),
                                                 reduction="none")
    elif kind == "log_l1":
        p = torch.sigmoid(logits.float())
        err = (torch.log1p(p) - torch.log(2.0 - t.abs())).abs()
    else:
        raise ValueError(f"kind must be 'log_l1' or 'bce', got {kind!r}")
    m = observed.float()
    return (err * m).sum() / m.sum().clamp_min(1.0)
