"""The sparse 3D network of one level: residual blocks, the U-Net stage, the conv-GRU and
the occupancy / TSDF heads."""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eprecon.geometry.sparse import SparseVoxelTensor
from eprecon.geometry.sparse_conv import (
    SparseConvDown3d,
    SparseConvTransposeUp3d,
    SparseModule,
    SubmanifoldConv3d,
)


class VoxelBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over voxels that falls back to the running statistics when a training
    batch has fewer than 2 voxels (a level can hold a single voxel; plain BatchNorm1d then
    raises, and with 0 voxels it would write NaN into the running statistics)."""

    def forward(self, x: Tensor) -> Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight,
                                self.bias, False, 0.0, self.eps)
        return super().forward(x)


class SparseResBlock(SparseModule):
    """x + BN(conv(ReLU(BN(conv(x))))), then ReLU; two 3^3 submanifold convs."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = SubmanifoldConv3d(channels, channels, 3, bias=False)
        self.bn1 = VoxelBatchNorm(channels)
        self.conv2 = SubmanifoldConv3d(channels, channels, 3, bias=False)
        self.bn2 = VoxelBatchNorm(channels)

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        y = F.relu(self.bn1(self.conv1(x).feats))
        y = self.bn2(self.conv2(x.replace_feats(y)).feats)
        return x.replace_feats(F.relu(x.feats + y))


class SparseUStage(SparseModule):
    """One U-Net stage: stride-2 down, a residual block at half resolution, transposed up
    back onto the input voxels (the down map is reused transposed), added to the input."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        inner = 2 * channels
        self.down = SparseConvDown3d(channels, inner, 2, 2, bias=False)
        self.bn_down = VoxelBatchNorm(inner)
        self.block = SparseResBlock(inner)
        self.up = SparseConvTransposeUp3d(inner, channels, 2, 2, bias=False)
        self.bn_up = VoxelBatchNorm(channels)

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        d = self.down(x)
        d = self.block(d.replace_feats(F.relu(self.bn_down(d.feats))))
        u = self.up(d, out_coords=x)
        return x.replace_feats(F.relu(x.feats + self.bn_up(u.feats)))


class SparseConvGRU(nn.Module):
    """A convolutional GRU on sparse voxels: z, r = sigmoid(conv([h, x])),
    q = tanh(conv([r * h, x])), h' = (1 - z) * h + z * q, every conv a 3^3 submanifold conv
    on the current voxels (hidden and input share them).

    forward(x: SparseVoxelTensor (N, C_in), h: (N, C) float) -> (N, C) h'.
    """

    def __init__(self, in_channels: int, hidden_channels: int) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.gates = SubmanifoldConv3d(hidden_channels + in_channels, 2 * hidden_channels, 3)
        self.candidate = SubmanifoldConv3d(hidden_channels + in_channels, hidden_channels, 3)

    def forward(self, x: SparseVoxelTensor, h: Tensor) -> Tensor:
        zr = torch.sigmoid(self.gates(x.replace_feats(torch.cat([h, x.feats], 1))).feats)
        z, r = zr.split(self.hidden_channels, dim=1)
        q = torch.tanh(self.candidate(x.replace_feats(torch.cat([r * h, x.feats], 1))).feats)
        return (1.0 - z) * h + z * q


def _mlp(channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(channels, channels), nn.ReLU(inplace=True),
                         nn.Linear(channels, 1))


class ReconLevel(nn.Module):
    """One level: input projection, sparse 3D network, GRU fusion, heads.

    forward(coords, image_feats, parent, hidden) -> (feats h', occ_logits, tsdf)
        coords: (N, 3) int64 global voxels (global, so that the U-Net's stride-2 cells
            are the same world cells in every fragment, whatever the FBV's origin).
        image_feats: (N, C_img + 1 [+ cue]) from `backproject_features`.
        parent: (N, C_prev + 2) the parent's features, tsdf and logit; None at level 0.
        hidden: (N, C) the scene state at the voxels (zeros where it has none).
    """

    def __init__(self, image_channels: int, parent_channels: int, channels: int,
                 num_blocks: int, unet: bool, cue_channels: int = 0) -> None:
        super().__init__()
        self.channels = channels
        self.parent_channels = parent_channels
        in_ch = (image_channels + 1 + cue_channels
                 + (parent_channels + 2 if parent_channels else 0))
        self.inp = nn.Linear(in_ch, channels)
        self.inp_bn = VoxelBatchNorm(channels)
        self.blocks = nn.ModuleList(SparseResBlock(channels) for _ in range(num_blocks))
        self.ustage = SparseUStage(channels) if unet else None
        self.gru = SparseConvGRU(channels, channels)
        self.occ_head = _mlp(channels)
        self.tsdf_head = _mlp(channels)

    def forward(self, coords: Tensor, image_feats: Tensor, parent: Tensor | None,
                hidden: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x_in = image_feats if parent is None else torch.cat([image_feats, parent], 1)
        x = self.inp(x_in)
        if coords.shape[0] == 0:
            # Nothing to convolve; the heads still run so that the (empty) outputs have a
            # gradient path and the losses can always backprop.
            return x, self.occ_head(x).squeeze(1), torch.tanh(self.tsdf_head(x)).squeeze(1)
        t = SparseVoxelTensor(coords, F.relu(self.inp_bn(x)))
        for block in self.blocks:
            t = block(t)
        if self.ustage is not None:
            t = self.ustage(t)
        h = self.gru(t, hidden.to(t.dtype))
        return h, self.occ_head(h).squeeze(1), torch.tanh(self.tsdf_head(h)).squeeze(1)
