"""The sparse convs as functions of a `SparseVoxelTensor` and a weight."""

from __future__ import annotations

import torch
from torch import Tensor

from eprecon.geometry.sparse import CoordinateCache, SparseVoxelTensor
from eprecon.geometry.sparse_conv.compute import _AddBias, _PairsConv, _SubmanifoldIm2col
from eprecon.geometry.sparse_conv.kernel_maps import (
    _check_pos_int,
    downsample_kernel_map,
    submanifold_kernel_map,
    upsample_kernel_map,
)


def _check_conv_args(
    x: SparseVoxelTensor, weight: Tensor, bias: Tensor | None, vol: int, op: str
) -> None:
    if not isinstance(x, SparseVoxelTensor):
        raise TypeError(f"{op}: x must be a SparseVoxelTensor, got {type(x).__name__}")
    if not isinstance(weight, Tensor) or weight.ndim != 3:
        shape = tuple(weight.shape) if isinstance(weight, Tensor) else type(weight).__name__
        raise ValueError(f"{op}: weight must have shape (K, C_in, C_out), got {shape}")
    if weight.shape[0] != vol:
        raise ValueError(f"{op}: weight has {weight.shape[0]} kernel offsets, expected {vol}")
    if weight.shape[1] != x.num_channels:
        raise ValueError(
            f"{op}: weight expects {weight.shape[1]} input channels, x has {x.num_channels}"
        )
    if weight.dtype != x.dtype:
        raise TypeError(f"{op}: weight dtype {weight.dtype} != feats dtype {x.dtype}")
    if weight.device != x.device:
        raise ValueError(f"{op}: weight is on {weight.device}, x on {x.device}")
    if bias is not None:
        if not isinstance(bias, Tensor) or tuple(bias.shape) != (weight.shape[2],):
            shape = tuple(bias.shape) if isinstance(bias, Tensor) else type(bias).__name__
            raise ValueError(f"{op}: bias must have shape ({weight.shape[2]},), got {shape}")
        if bias.dtype != x.dtype:
            raise TypeError(f"{op}: bias dtype {bias.dtype} != feats dtype {x.dtype}")
        if bias.device != x.device:
            raise ValueError(f"{op}: bias is on {bias.device}, x on {x.device}")


def _add_bias(out: Tensor, bias: Tensor | None) -> Tensor:
    return out if bias is None else _AddBias.apply(out, bias)


def _kernel_size_from_volume(vol: int) -> int:
    k = round(vol ** (1.0 / 3.0))
    for cand in (k - 1, k, k + 1):
        if cand > 0 and cand**3 == vol:
            return cand
    raise ValueError(f"weight.shape[0] must be a cube k**3, got {vol}")


def submanifold_conv3d(
    x: SparseVoxelTensor,
    weight: Tensor,
    bias: Tensor | None = None,
    dilation: int = 1,
    method: str = "auto",
) -> SparseVoxelTensor:
    """Submanifold sparse conv: outputs only at the input voxels.

    Args:
        x: N voxels, feats (N, C_in) float32/float64/bfloat16/float16.
        weight: (k**3, C_in, C_out), same dtype/device as feats; k odd, taken from the shape.
        bias: (C_out,) or None.
        dilation: kernel dilation.
        method: "im2col" (chunked im2col), "pairs" (per-offset gather/matmul/index_add) or
            "auto": im2col for bfloat16/float16, pairs otherwise, the faster of the two for
            that dtype on the benchmark scene. Both give the same values up to rounding.

    Returns:
        Same coordinates and cache as x, feats (N, C_out) in feats' dtype. Equals dense
        `conv3d(padding=dilation * (k - 1) // 2, dilation=dilation)` at the voxels.
    """
    if not isinstance(weight, Tensor) or weight.ndim != 3:
        _check_conv_args(x, weight, bias, 0, "submanifold_conv3d")
    if method not in ("auto", "im2col", "pairs"):
        raise ValueError(f"method must be 'auto', 'im2col' or 'pairs', got {method!r}")
    kernel_size = _kernel_size_from_volume(int(weight.shape[0]))
    _check_conv_args(x, weight, bias, kernel_size**3, "submanifold_conv3d")
    kmap = submanifold_kernel_map(x, kernel_size, dilation)
    if method == "auto":
        method = "im2col" if x.dtype in (torch.bfloat16, torch.float16) else "pairs"
    feats = x.feats.contiguous()
    if method == "im2col":
        out = _SubmanifoldIm2col.apply(feats, weight, kmap.padded_neighbors)
    else:
        out = _PairsConv.apply(feats, weight, kmap)
    return x.replace_feats(_add_bias(out, bias))


def sparse_conv3d_down(
    x: SparseVoxelTensor,
    weight: Tensor,
    bias: Tensor | None = None,
    kernel_size: int = 2,
    stride: int = 2,
) -> SparseVoxelTensor:
    """Strided sparse conv (down-sampling).

    Args:
        x: N voxels at stride S, feats (N, C_in).
        weight: (kernel_size**3, C_in, C_out), same dtype/device as feats.
        bias: (C_out,) or None.
        kernel_size: k; 2 (padding 0) or 3 (padding 1) for stride 2.
        stride: s.

    Returns:
        Voxels `unique(floor(coords / s))` at stride `S * s`, feats (M, C_out); equals dense
        `conv3d(kernel_size=k, stride=s, padding=(k - 1) // 2)` at those voxels. The map is
        cached on x's coordinates, so a second call, and `sparse_conv_transpose3d_up` with
        `out_coords=x`, reuse it.
    """
    _check_pos_int(kernel_size, "kernel_size")
    _check_conv_args(x, weight, bias, kernel_size**3, "sparse_conv3d_down")
    coarse, kmap = downsample_kernel_map(x, kernel_size, stride)
    out = _PairsConv.apply(x.feats.contiguous(), weight, kmap)
    return SparseVoxelTensor.from_cache(coarse, _add_bias(out, bias))


def sparse_conv_transpose3d_up(
    x: SparseVoxelTensor,
    weight: Tensor,
    bias: Tensor | None = None,
    kernel_size: int = 2,
    stride: int = 2,
    out_coords: Tensor | SparseVoxelTensor | CoordinateCache | None = None,
) -> SparseVoxelTensor:
    """Transposed sparse conv (up-sampling).

    Args:
        x: N voxels at stride S (divisible by s), feats (N, C_in).
        weight: (kernel_size**3, C_in, C_out), same dtype/device as feats.
        bias: (C_out,) or None.
        kernel_size: k (2 for the usual stride-2 up-sampling).
        stride: s.
        out_coords: output voxels, see `upsample_kernel_map`: None (every voxel reached, the
            8 children per voxel for k = s = 2), a SparseVoxelTensor/CoordinateCache (e.g. the
            skip tensor x was down-sampled from: the cached map is reused and the result shares
            its cache), or a (M, 3) integer tensor.

    Returns:
        Stride `S // s`, feats (M, C_out); equals dense `conv_transpose3d(kernel_size=k,
        stride=s, padding=(k - 1) // 2)` at the output voxels (bias only where no input
        reaches).
    """
    _check_pos_int(kernel_size, "kernel_size")
    _check_conv_args(x, weight, bias, kernel_size**3, "sparse_conv_transpose3d_up")
    fine, kmap = upsample_kernel_map(x, kernel_size, stride, out_coords)
    out = _PairsConv.apply(x.feats.contiguous(), weight, kmap)
    return SparseVoxelTensor.from_cache(fine, _add_bias(out, bias))
