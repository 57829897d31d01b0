"""The decoder's parts: positional encoding, masked attention, the deformable
voxel-to-image attention and the decoder block."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from eprecon.model.projection import project_to_views, sample_features
from eprecon.model.types import FragmentInput


def gaussian_fourier_matrix(num_features: int, scale: float, seed: int) -> Tensor:
    """(3, num_features // 2) float32 Gaussian frequencies, N(0, scale^2), from `seed`.

    Drawn from a private generator, so the result depends on the arguments only, never
    on the global RNG state.
    """
    g = torch.Generator().manual_seed(int(seed))
    return (torch.randn(3, num_features // 2, generator=g, dtype=torch.float64)
            * scale).float()


def fourier_encode(positions: Tensor, matrix: Tensor) -> Tensor:
    """Random Fourier features of 3D positions.

    Args:
        positions: (N, 3) float, normalised positions (here in [0, 1] over the FBV).
        matrix: (3, F / 2) float frequencies, cycles per unit of `positions`.
    Returns:
        (N, F) float: [sin(2 pi x B), cos(2 pi x B)].
    """
    proj = (2.0 * math.pi) * (positions.to(matrix.dtype) @ matrix)
    return torch.cat([proj.sin(), proj.cos()], dim=-1)


def masked_attention(q: Tensor, k: Tensor, v: Tensor, allowed: Tensor | None
                     ) -> tuple[Tensor, Tensor]:
    """Scaled dot-product attention where query i only sees keys j with allowed[i, j].

    Args:
        q: (H, K, d) queries per head.
        k: (H, N, d) keys.
        v: (H, N, dv) values.
        allowed: (K, N) bool, or None for no mask. Every row must allow a key.
    Returns:
        out (H, K, dv) and weights (H, K, N); weights are exactly 0 where not allowed.
    Raises:
        ValueError: when a row of `allowed` is all False (the softmax would be NaN).
    """
    scale = 1.0 / math.sqrt(q.shape[-1])
    kt = k.transpose(-1, -2)
    if allowed is None:
        logits = (q * scale) @ kt
    else:
        if allowed.shape != (q.shape[-2], k.shape[-2]):
            raise ValueError(f"allowed must be {(q.shape[-2], k.shape[-2])}, "
                             f"got {tuple(allowed.shape)}")
        if not bool(allowed.any(-1).all()):
            raise ValueError("every query must be allowed at least one key")
        # An additive 0 / -inf bias fused into the product writes the (H, K, N) logits
        # once; a broadcast masked_fill over them costs more than the product itself.
        bias = torch.zeros(allowed.shape, dtype=q.dtype, device=q.device)
        bias.masked_fill_(~allowed, float("-inf"))
        logits = torch.baddbmm(bias.expand(q.shape[0], -1, -1), q, kt, alpha=scale)
    weights = torch.softmax(logits, dim=-1)
    return weights @ v, weights


def pooled_attention_mask(mask_logits: Tensor, parent: Tensor | None, num_parents: int,
                          threshold: float) -> Tensor:
    """Where each query may attend at one scale, from the fine mask prediction.

    Args:
        mask_logits: (K, N) float fine mask logits.
        parent: (N,) int64 index of each fine voxel's voxel at the scale, or None for the
            fine scale itself.
        num_parents: number of voxels at the scale.
        threshold: a fine voxel is in a mask where sigmoid(logit) >= threshold.
    Returns:
        (K, num_parents) bool: a scale voxel is allowed when any of its fine voxels is in
        the mask (max pooling); a query whose mask is empty there is allowed everywhere
        (as Mask2Former), so its attention stays defined.
    """
    # sigmoid(x) >= t  <=>  x >= logit(t): compare logits, no sigmoid pass over (K, N).
    fg = mask_logits.detach() >= math.log(threshold / (1.0 - threshold))
    if parent is not None:
        counts = fg.new_zeros((fg.shape[0], num_parents), dtype=torch.int32)
        fg = counts.index_add_(1, parent, fg.to(torch.int32)) > 0
    empty = ~fg.any(-1)
    return fg | empty.unsqueeze(-1)


class VoxelImageAttention(nn.Module):
    """Deformable cross-attention from voxels to the views' feature maps at one stride.

    forward(query (N, D), points_world (N, 3), feats (V, C, h, w), inp) -> (N, D): per
    head, `num_points` bilinear samples at learned offsets (tanh-bounded to
    `max_offset_px` map pixels) around each view's projection, summed with learned
    softmax weights; the mean over the views that see the voxel; zeros where none does.
    Offsets and weights depend on the voxel's query only, as in Deformable DETR.
    """

    def __init__(self, in_channels: int, hidden: int, heads: int, num_points: int,
                 max_offset_px: float, stride: int, max_depth_m: float) -> None:
        super().__init__()
        self.heads, self.num_points = heads, num_points
        self.max_offset_px, self.stride, self.max_depth_m = max_offset_px, stride, max_depth_m
        # Values are projected on the (small) maps before sampling: a 1x1 conv over
        # h * w pixels is far cheaper than a linear layer over N * V * P samples.
        self.value = nn.Conv2d(in_channels, hidden, 1)
        self.offsets = nn.Linear(hidden, heads * num_points * 2)
        self.weights = nn.Linear(hidden, heads * num_points)
        # Deformable DETR's start: offsets independent of the query, each head looking in
        # its own direction with points at growing radii; equal point weights.
        nn.init.zeros_(self.offsets.weight)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        with torch.no_grad():
            angle = torch.arange(heads, dtype=torch.float64) * (2.0 * math.pi / heads)
            direction = torch.stack([angle.cos(), angle.sin()], -1)  # (H, 2)
            radius = torch.arange(1, num_points + 1, dtype=torch.float64) / (num_points + 1)
            ring = direction[:, None, :] * radius[None, :, None]  # (H, P, 2), |.| < 1
            self.offsets.bias.copy_(torch.atanh(ring).reshape(-1).float())

    def forward(self, query: Tensor, points_world: Tensor, feats: Tensor,
                inp: FragmentInput) -> Tensor:
        n, d = query.shape
        v_count, _, h, w = feats.shape
        out = query.new_zeros((n, d))
        if n == 0:
            return out
        views = project_to_views(points_world, inp.world_from_cam, inp.intrinsics, (h, w),
                                 self.stride, self.max_depth_m)
        values = self.value(feats).view(v_count, self.heads, d // self.heads, h, w)
        scale = torch.tensor([2.0 / w, 2.0 / h], dtype=query.dtype, device=query.device)
        off = torch.tanh(self.offsets(query)).view(n, self.heads, self.num_points, 2)
        off = off * (self.max_offset_px * scale)
        attn = torch.softmax(self.weights(query).view(n, self.heads, self.num_points), -1)
        for v in range(v_count):
            idx = torch.nonzero(views.valid[v]).squeeze(1)
            if idx.numel() == 0:
                continue
            pts = views.grid[v, idx].to(query.dtype)[:, None, None, :] + off[idx]
            samples = sample_features(values[v], pts.transpose(0, 1))  # (H, M, P, d/H)
            mixed = (samples * attn[idx].transpose(0, 1).unsqueeze(-1)).sum(2)
            out = out.index_add(0, idx, mixed.transpose(0, 1).reshape(idx.numel(), d)
                                .to(out.dtype))
        count = views.valid.sum(0).clamp_min(1).to(query.dtype)
        return out / count.unsqueeze(-1)


class _Attention(nn.Module):
    """Multi-head attention on unbatched (K, D) queries and (N, D) keys / values."""

    def __init__(self, hidden: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(hidden, hidden)
        self.k = nn.Linear(hidden, hidden)
        self.v = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, hidden)

    def forward(self, q: Tensor, k: Tensor, v: Tensor, allowed: Tensor | None) -> Tensor:
        h = self.heads
        qh = self.q(q).view(q.shape[0], h, -1).transpose(0, 1)
        kh = self.k(k).view(k.shape[0], h, -1).transpose(0, 1)
        vh = self.v(v).view(v.shape[0], h, -1).transpose(0, 1)
        o, _ = masked_attention(qh, kh, vh, allowed)
        return self.out(o.transpose(0, 1).reshape(q.shape[0], -1))


class DecoderBlock(nn.Module):
    """Masked cross-attention -> self-attention -> FFN, post-norm, no dropout.

    forward(x (K, D), query_pos (K, D), memory (N, D), memory_pos (N, D),
    allowed (K, N) bool) -> (K, D). With no memory (N = 0) the cross-attention is skipped.
    """

    def __init__(self, hidden: int, heads: int, ffn: int) -> None:
        super().__init__()
        self.cross = _Attention(hidden, heads)
        self.self_attn = _Attention(hidden, heads)
        self.ffn = nn.Sequential(nn.Linear(hidden, ffn), nn.ReLU(inplace=True),
                                 nn.Linear(ffn, hidden))
        self.norm_cross = nn.LayerNorm(hidden)
        self.norm_self = nn.LayerNorm(hidden)
        self.norm_ffn = nn.LayerNorm(hidden)

    def forward(self, x: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor,
                allowed: Tensor) -> Tensor:
        if memory.shape[0] > 0:
            x = self.norm_cross(x + self.cross(x + query_pos, memory + memory_pos, memory,
                                               allowed))
        q = x + query_pos
        x = self.norm_self(x + self.self_attn(q, q, x, None))
        return self.norm_ffn(x + self.ffn(x))
