"""Sparse 3D convolutions on `SparseVoxelTensor`, in pure PyTorch.

Weights are `(K, C_in, C_out)` with `K = k**3`; offset index `k = t0 * k**2 + t1 * k + t2`
for the kernel cell `(t0, t1, t2)`, the same cell order as a dense `conv3d` weight
`(C_out, C_in, k, k, k)` (use `w.permute(2, 3, 4, 1, 0).reshape(K, C_in, C_out)`) or a
`conv_transpose3d` weight `(C_in, C_out, k, k, k)` (`w.permute(2, 3, 4, 0, 1)...`).

Every op equals its dense counterpart evaluated on the output voxels, with zeros where
there is no input voxel:

- `submanifold_conv3d`: `conv3d(padding=dilation * (k - 1) // 2, dilation=dilation)`,
  output voxels == input voxels.
- `sparse_conv3d_down`: `conv3d(kernel_size=k, stride=s, padding=(k - 1) // 2)`, i.e.
  kernel 2 / padding 0 or kernel 3 / padding 1 for stride 2. The output voxels are
  `unique(floor(coords / s))` for every kernel size: each holds an input voxel in its
  receptive field, and the coarse grid is the same whichever kernel made it (dense outputs
  whose receptive field only reaches an input from the side, possible for kernel 3, are
  not produced).
- `sparse_conv_transpose3d_up`: `conv_transpose3d(kernel_size=k, stride=s,
  padding=(k - 1) // 2)`; the output voxels are `out_coords` when given, else every voxel
  the kernel reaches (`s * c + t - (k - 1) // 2`, the 8 children of each voxel for k = s = 2).

Compute ("pairs"): the convs gather the input rows of each kernel offset, multiply by that
offset's weight and index_add the products into the output; every offset's map is injective,
so no index_add_ call sees a repeated row. The submanifold conv can instead use a
row-chunked im2col ("im2col"), `(rows, K * C_in) @ (K * C_in, C_out)` per chunk, whose input
gradient is the same im2col on the (symmetric) neighbour table with the flipped kernel:
gathers only, no scatter, and the chunks bound the memory. On the 70k voxel surface
benchmark (benchmarks/sparse_conv.py) im2col measured 10-40% faster than pairs in bfloat16
and 0-40% slower in float32 (where the K blocking below costs it most), so
`method="auto"` picks im2col for bfloat16/float16 and pairs otherwise. Autograd is by hand
(`torch.autograd.Function`), so only feats and weight are saved, not the gathered rows.

Determinism: results are bit-identical between runs and between thread counts. That needs
more than collision-free scatters: MKL (and oneDNN for bfloat16) split long matmul reductions
across threads, so a plain `mm` with K = 864 already changes its rounding between 1 and 2
threads. Every matmul here therefore reduces over at most `_MAX_TERMS` = 128 terms (K
blocks for the forward, row blocks for the weight gradient), with the partial results added
in a fixed order; single-column products are padded to two columns (MKL's gemv path is not
thread-count invariant either), and the bias gradient is a pairwise tree of adds rather than
`sum(0)` (which splits one long column across threads). This was checked on this machine's
MKL/oneDNN for 1-8 threads; it is not a documented BLAS guarantee. bfloat16/float16 inputs
are multiplied in their dtype and the partial products accumulated in float32.
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from eprecon.geometry.sparse import (
    CoordinateCache,
    KernelMap,
    SparseVoxelTensor,
    _check_coords,
    decode_keys,
    encode_coords,
)

__all__ = [
    "SparseConvDown3d",
    "SparseConvTransposeUp3d",
    "SparseModule",
    "SparseSequential",
    "SubmanifoldConv3d",
    "downsample_kernel_map",
    "kernel_offsets",
    "sparse_conv3d_down",
    "sparse_conv_transpose3d_up",
    "submanifold_conv3d",
    "submanifold_kernel_map",
    "upsample_kernel_map",
]

# Bytes of one im2col chunk: big enough for efficient matmuls, small enough to stay in cache
# and to bound memory (a full 70k x 27 x 32 float32 im2col would be 240 MB). 4 MB measured
# best for float32 and bfloat16 on the benchmark scene.
_IM2COL_CHUNK_BYTES = 4 << 20
# Longest reduction handed to one BLAS call, see `_mm`.
_MAX_TERMS = 128


# ----------------------------------------------------------------------------- kernel maps


def kernel_offsets(
    kernel_size: int,
    dilation: int = 1,
    *,
    centered: bool = True,
    device: torch.device | None = None,
) -> Tensor:
    """Kernel cell offsets in weight order.

    Args:
        kernel_size: k >= 1.
        dilation: spacing of the cells.
        centered: True: `dilation * (t - (k - 1) // 2)`, the cells a conv with padding
            `dilation * (k - 1) // 2` reads (every op here uses these); False:
            `dilation * t`.
        device: device of the result.

    Returns:
        (k**3, 3) int64, row `t0 * k**2 + t1 * k + t2` is the offset of cell (t0, t1, t2).
    """
    _check_pos_int(kernel_size, "kernel_size")
    _check_pos_int(dilation, "dilation")
    r = torch.arange(kernel_size, dtype=torch.int64, device=device)
    t = torch.cartesian_prod(r, r, r).reshape(-1, 3)
    if centered:
        t = t - (kernel_size - 1) // 2
    return t * dilation


def _check_pos_int(v: object, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be a positive int, got {v!r}")
    return v


def _as_cache(x: SparseVoxelTensor | CoordinateCache) -> CoordinateCache:
    if isinstance(x, SparseVoxelTensor):
        return x.cache
    if isinstance(x, CoordinateCache):
        return x
    raise TypeError(f"expected a SparseVoxelTensor or CoordinateCache, got {type(x).__name__}")


def submanifold_kernel_map(
    x: SparseVoxelTensor | CoordinateCache, kernel_size: int = 3, dilation: int = 1
) -> KernelMap:
    """Neighbour map of a submanifold conv, cached on the coordinate set.

    Args:
        x: the tensor (or its coordinate set) with N voxels.
        kernel_size: odd k.
        dilation: kernel dilation.

    Returns:
        KernelMap with num_in == num_out == N, K = k**3; `neighbors[i, k]` is the voxel at
        `coords[i] + kernel_offsets(k, dilation)[k]` or -1. Symmetric: `neighbors[i, k] == j`
        iff `neighbors[j, K - 1 - k] == i`.
    """
    cache = _as_cache(x)
    _check_pos_int(kernel_size, "kernel_size")
    _check_pos_int(dilation, "dilation")
    if kernel_size % 2 == 0:
        raise ValueError(f"submanifold conv needs an odd kernel_size, got {kernel_size}")
    key = ("submanifold", kernel_size, dilation)
    return cache.cached(key, lambda: _build_submanifold_map(cache, kernel_size, dilation))


def _build_submanifold_map(cache: CoordinateCache, kernel_size: int, dilation: int) -> KernelMap:
    n = len(cache)
    offsets = kernel_offsets(kernel_size, dilation, device=cache.device)
    vol = offsets.shape[0]
    half = vol // 2  # the centre offset; offsets k and vol - 1 - k are opposite
    rows = torch.arange(n, device=cache.device)
    # Search only half the offsets: j = i + d  <=>  i = j - d fills the mirrored column.
    first = cache.lookup_offsets(offsets[:half])
    mirrored = torch.full((n, half), -1, dtype=torch.int64, device=cache.device)
    hit = first >= 0
    cols = torch.arange(half, device=cache.device).expand(n, half)
    mirrored[first[hit], cols[hit]] = rows[:, None].expand(n, half)[hit]
    nbr = torch.cat([first, rows[:, None], mirrored.flip(1)], dim=1)
    return KernelMap(n, n, vol, neighbors=nbr)


def _upsampled_stride(cache: CoordinateCache, stride: int) -> int:
    if cache.stride % stride != 0:
        raise ValueError(
            f"up-sampling by {stride} needs an input stride divisible by it, got stride "
            f"{cache.stride}"
        )
    return cache.stride // stride


def downsample_kernel_map(
    x: SparseVoxelTensor | CoordinateCache, kernel_size: int = 2, stride: int = 2
) -> tuple[CoordinateCache, KernelMap]:
    """Output coordinates and kernel map of a strided conv, cached on the input coordinates.

    Args:
        x: the fine tensor (or coordinate set), N voxels at stride S.
        kernel_size: k (2 or 3 for stride 2).
        stride: s >= 1.

    Returns:
        `(coarse, kmap)`: the coordinate set `unique(floor(coords / s))` at stride `S * s`
        (its `parent` is the input's), and a KernelMap from the N input to the coarse voxels:
        output `o` reads input `s * o + t - (k - 1) // 2` through weight `t`.
    """
    cache = _as_cache(x)
    _check_pos_int(kernel_size, "kernel_size")
    _check_pos_int(stride, "stride")
    key = ("down", kernel_size, stride)
    return cache.cached(key, lambda: _build_down_map(cache, kernel_size, stride))


def _build_down_map(
    cache: CoordinateCache, kernel_size: int, stride: int
) -> tuple[CoordinateCache, KernelMap]:
    keys = torch.unique(encode_coords(torch.div(cache.coords, stride, rounding_mode="floor")))
    coarse = CoordinateCache(
        decode_keys(keys), cache.stride * stride, parent=cache, _sorted_keys=keys
    )
    nbr = _strided_neighbors(coarse.coords, cache, kernel_size, stride, down=True)
    return coarse, KernelMap(len(cache), len(coarse), kernel_size**3, neighbors=nbr)


def _strided_neighbors(
    out_coords: Tensor, in_cache: CoordinateCache, kernel_size: int, stride: int, *, down: bool
) -> Tensor:
    """(M, K) int64 input row per output row and kernel cell, -1 where none.

    down: output o (coarse) reads input s * o + d. Up: output f (fine) reads input
    (f - d) / s where that is an integer. d = t - (k - 1) // 2.
    """
    m = out_coords.shape[0]
    d = kernel_offsets(kernel_size, device=out_coords.device)
    vol = d.shape[0]
    if down:
        query = (out_coords[:, None, :] * stride + d[None]).reshape(-1, 3)
        return in_cache.lookup(query).view(m, vol)
    num = out_coords[:, None, :] - d[None]
    exact = (torch.remainder(num, stride) == 0).all(dim=2).reshape(-1)
    query = torch.div(num, stride, rounding_mode="floor").reshape(-1, 3)
    idx = in_cache.lookup(query)
    return torch.where(exact, idx, -1).view(m, vol)


def upsample_kernel_map(
    x: SparseVoxelTensor | CoordinateCache,
    kernel_size: int = 2,
    stride: int = 2,
    out_coords: Tensor | SparseVoxelTensor | CoordinateCache | None = None,
) -> tuple[CoordinateCache, KernelMap]:
    """Output coordinates and kernel map of a transposed (up-sampling) conv.

    Args:
        x: the coarse tensor (or coordinate set), N voxels at stride S (divisible by s).
        kernel_size: k.
        stride: s.
        out_coords: the output voxels: None for every voxel the kernel reaches; a
            SparseVoxelTensor or CoordinateCache (typically the fine tensor `x` was
            down-sampled from, whose cached down map is then reused transposed); or a
            (M, 3) integer tensor of unique coordinates (a new coordinate set, nothing cached).

    Returns:
        `(fine, kmap)`: the output coordinate set at stride `S // s` and a KernelMap from the
        N input to its voxels; output `f` reads input `i` through weight `t` where
        `f == s * i + t - (k - 1) // 2`.
    """
    cache = _as_cache(x)
    _check_pos_int(kernel_size, "kernel_size")
    _check_pos_int(stride, "stride")
    fine_stride = _upsampled_stride(cache, stride)
    if out_coords is None:
        key = ("up", kernel_size, stride)
        return cache.cached(key, lambda: _build_generative_up_map(cache, kernel_size, stride))
    if isinstance(out_coords, Tensor):
        fine = CoordinateCache(out_coords, fine_stride)
        nbr = _strided_neighbors(fine.coords, cache, kernel_size, stride, down=False)
        return fine, KernelMap(len(cache), len(fine), kernel_size**3, neighbors=nbr)
    fine = _as_cache(out_coords)
    if fine.device != cache.device:
        raise ValueError(f"out_coords is on {fine.device} but x on {cache.device}")
    if fine.stride != fine_stride:
        raise ValueError(
            f"out_coords has stride {fine.stride}, but up-sampling stride {cache.stride} by "
            f"{stride} gives {fine_stride}"
        )
    down = fine.maps.get(("down", kernel_size, stride))
    if down is not None and down[0] is cache:
        return fine, down[1].transpose()
    # The value holds `fine`, so its id cannot be reused by another object while cached.
    key = ("up_to", kernel_size, stride, id(fine))
    return cache.cached(key, lambda: _build_up_map_to(cache, fine, kernel_size, stride))


def _build_up_map_to(
    cache: CoordinateCache, fine: CoordinateCache, kernel_size: int, stride: int
) -> tuple[CoordinateCache, KernelMap]:
    nbr = _strided_neighbors(fine.coords, cache, kernel_size, stride, down=False)
    return fine, KernelMap(len(cache), len(fine), kernel_size**3, neighbors=nbr)


def _build_generative_up_map(
    cache: CoordinateCache, kernel_size: int, stride: int
) -> tuple[CoordinateCache, KernelMap]:
    n = len(cache)
    d = kernel_offsets(kernel_size, device=cache.device)
    vol = d.shape[0]
    children = (cache.coords[:, None, :] * stride + d[None]).reshape(-1, 3)
    _check_coords(children, "up-sampled coords")
    keys, inverse = torch.unique(encode_coords(children), sorted=True, return_inverse=True)
    fine = CoordinateCache(decode_keys(keys), _upsampled_stride(cache, stride), _sorted_keys=keys)
    # Child (i, t) is unique per t, so each offset's map is injective without a lookup.
    inverse = inverse.view(n, vol)
    rows = torch.arange(n, device=cache.device)
    pairs = [(rows, inverse[:, t].contiguous()) for t in range(vol)]
    return fine, KernelMap(n, len(fine), vol, pairs=pairs)


# ----------------------------------------------------------------------------- compute


def _acc_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def _pad_cols(b: Tensor) -> Tensor:
    # A single output column sends MKL to gemv, whose result changes with the thread count.
    return torch.cat([b, torch.zeros_like(b)], dim=-1) if b.shape[-1] == 1 else b


def _mm(a: Tensor, b: Tensor) -> Tensor:
    """`a @ b` for a: (M, K), b: (K, N) in one dtype; (M, N) in the accumulation dtype.

    MKL splits long reductions (K >~ 256-1024 here) across threads, which changes the
    rounding with the thread count. Every BLAS call here reduces over at most
    `_MAX_TERMS` terms; longer reductions add the partial products in a fixed order.
    """
    n = b.shape[1]
    b = _pad_cols(b)
    k = a.shape[1]
    out = torch.mm(a[:, :_MAX_TERMS], b[:_MAX_TERMS])
    if out.dtype != _acc_dtype(a.dtype):
        out = out.to(_acc_dtype(a.dtype))
        for s in range(_MAX_TERMS, k, _MAX_TERMS):
            out += torch.mm(a[:, s : s + _MAX_TERMS], b[s : s + _MAX_TERMS])
    else:
        for s in range(_MAX_TERMS, k, _MAX_TERMS):
            out.addmm_(a[:, s : s + _MAX_TERMS], b[s : s + _MAX_TERMS])
    return out[:, :n]


def _mm_tn(a: Tensor, b: Tensor) -> Tensor:
    """`a.T @ b` for a: (R, M), b: (R, N), R large; (M, N) in the accumulation dtype.

    Thread-count invariant like `_mm`: blocks of `_MAX_TERMS` rows go through one batched
    matmul, whose partial products are then added in block order.
    """
    r, m = a.shape
    n = b.shape[1]
    b = _pad_cols(b)
    acc = _acc_dtype(a.dtype)
    out = a.new_zeros((m, b.shape[1]), dtype=acc)
    full = (r // _MAX_TERMS) * _MAX_TERMS
    if full:
        a3 = a[:full].reshape(-1, _MAX_TERMS, m).transpose(1, 2)
        parts = torch.bmm(a3, b[:full].reshape(-1, _MAX_TERMS, b.shape[1]))
        for part in parts:
            out += part
    if r > full:
        out += torch.mm(a[full:].t(), b[full:])
    return out[:, :n]


def _colsum(g: Tensor) -> Tensor:
    """Column sums of g: (R, N) -> (N,) in the accumulation dtype, by a pairwise tree of
    elementwise adds: unlike `g.sum(0)` (which splits a long single-column sum across
    threads) its rounding does not depend on the thread count."""
    x = g.to(_acc_dtype(g.dtype))
    if x.shape[0] == 0:
        return x.new_zeros(x.shape[1])
    while x.shape[0] > 1:
        h = x.shape[0] // 2
        y = x[:h] + x[h : 2 * h]
        if x.shape[0] % 2:
            y[0] += x[2 * h]
        x = y
    return x[0]


class _AddBias(torch.autograd.Function):
    """`out + bias` with a thread-count invariant bias gradient."""

    @staticmethod
    def forward(ctx, out: Tensor, bias: Tensor) -> Tensor:  # type: ignore[override]
        return out + bias

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor):  # type: ignore[override]
        grad_bias = _colsum(grad).to(grad.dtype) if ctx.needs_input_grad[1] else None
        return grad, grad_bias


def _pairs_matmul(
    feats: Tensor, weight: Tensor, pairs: tuple[tuple[Tensor, Tensor], ...], num_out: int
) -> Tensor:
    """out[o] = sum_k sum_{(i, o) in pairs[k]} feats[i] @ weight[k]; (num_out, C_out)."""
    acc = _acc_dtype(feats.dtype)
    out = feats.new_zeros((num_out, weight.shape[2]), dtype=acc)
    for k, (i_in, i_out) in enumerate(pairs):
        if i_in.numel() == 0:
            continue
        # Injective per offset: no two rows of one index_add_ hit the same output row.
        out.index_add_(0, i_out, _mm(feats.index_select(0, i_in), weight[k]))
    return out.to(feats.dtype)


def _pairs_weight_grad(
    feats: Tensor, grad_out: Tensor, pairs: tuple[tuple[Tensor, Tensor], ...]
) -> Tensor:
    vol = len(pairs)
    grad = feats.new_zeros((vol, feats.shape[1], grad_out.shape[1]))
    for k, (i_in, i_out) in enumerate(pairs):
        if i_in.numel() == 0:
            continue
        grad[k] = _mm_tn(feats.index_select(0, i_in), grad_out.index_select(0, i_out))
    return grad


class _PairsConv(torch.autograd.Function):
    """Gather-matmul-scatter conv over per-offset pairs; saves only feats and weight."""

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, kmap: KernelMap) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        return _pairs_matmul(feats, weight, kmap.pairs, kmap.num_out)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        feats, weight = ctx.saved_tensors
        kmap: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            t = kmap.transpose()
            grad_feats = _pairs_matmul(grad_out, weight.transpose(1, 2), t.pairs, t.num_out)
        if ctx.needs_input_grad[1]:
            grad_weight = _pairs_weight_grad(feats, grad_out, kmap.pairs)
        return grad_feats, grad_weight, None


def _im2col_chunks(rows: int, vol: int, channels: int, itemsize: int) -> list[tuple[int, int]]:
    step = max(1, _IM2COL_CHUNK_BYTES // max(1, vol * channels * itemsize))
    # Equal chunks rather than a short tail: tiny matmuls are slow.
    count = max(1, -(-rows // step))
    bounds = [rows * i // count for i in range(count + 1)]
    return [(a, b) for a, b in itertools.pairwise(bounds) if b > a]


def _padded(feats: Tensor) -> Tensor:
    # Row N is the zero row that missing neighbours (index N in the padded table) read.
    return torch.cat([feats, feats.new_zeros((1, feats.shape[1]))], dim=0)


def _im2col_matmul(feats: Tensor, wflat: Tensor, table: Tensor) -> Tensor:
    """out[r] = concat_k(feats_pad[table[r, k]]) @ wflat; (M, C_out) in feats' dtype."""
    m, vol = table.shape
    c_in = feats.shape[1]
    src = _padded(feats)
    out = feats.new_empty((m, wflat.shape[1]))
    for start, stop in _im2col_chunks(m, vol, c_in, feats.element_size()):
        cols = src.index_select(0, table[start:stop].reshape(-1)).view(-1, vol * c_in)
        out[start:stop] = _mm(cols, wflat)
    return out


def _im2col_weight_grad(feats: Tensor, grad_out: Tensor, table: Tensor) -> Tensor:
    m, vol = table.shape
    c_in = feats.shape[1]
    src = _padded(feats)
    grad = feats.new_zeros((vol * c_in, grad_out.shape[1]), dtype=_acc_dtype(feats.dtype))
    for start, stop in _im2col_chunks(m, vol, c_in, feats.element_size()):
        cols = src.index_select(0, table[start:stop].reshape(-1)).view(-1, vol * c_in)
        grad += _mm_tn(cols, grad_out[start:stop])
    return grad.to(feats.dtype).view(vol, c_in, grad_out.shape[1])


class _SubmanifoldIm2col(torch.autograd.Function):
    """Submanifold conv via chunked im2col; the backward reuses the symmetric table."""

    @staticmethod
    def forward(ctx, feats: Tensor, weight: Tensor, table: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(feats, weight, table)
        vol, c_in, c_out = weight.shape
        return _im2col_matmul(feats, weight.reshape(vol * c_in, c_out), table)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        feats, weight, table = ctx.saved_tensors
        vol, c_in, c_out = weight.shape
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            # table[i, k] == j  <=>  table[j, K-1-k] == i, so the input gradient is the same
            # conv of grad_out with the flipped, transposed kernel: a gather, not a scatter.
            w_t = weight.flip(0).transpose(1, 2).reshape(vol * c_out, c_in)
            grad_feats = _im2col_matmul(grad_out, w_t, table)
        if ctx.needs_input_grad[1]:
            grad_weight = _im2col_weight_grad(feats, grad_out, table)
        return grad_feats, grad_weight, None


# ----------------------------------------------------------------------------- functional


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


# ----------------------------------------------------------------------------- modules


class SparseModule(nn.Module):
    """Base of modules whose forward takes and returns a SparseVoxelTensor."""


class _SparseConvBase(SparseModule):
    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int,
        bias: bool,
        device: torch.device | str | None,
        dtype: torch.dtype | None,
    ) -> None:
        super().__init__()
        _check_pos_int(in_channels, "in_channels")
        _check_pos_int(out_channels, "out_channels")
        _check_pos_int(kernel_size, "kernel_size")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        factory = {"device": device, "dtype": dtype}
        self.weight = nn.Parameter(
            torch.empty((kernel_size**3, in_channels, out_channels), **factory)
        )
        self.bias = nn.Parameter(torch.empty(out_channels, **factory)) if bias else None
        self.reset_parameters()

    def _params_for(self, x: SparseVoxelTensor
                    ) -> tuple[SparseVoxelTensor, Tensor, Tensor | None]:
        """Inputs and parameters in one dtype. Under autocast (CPU or CUDA) that is the
        autocast dtype, as for nn.Conv3d: the functional ops require matching dtypes, and
        autocast cannot cast for them because they are not dispatcher ops."""
        dev = x.feats.device.type
        if dev in ("cpu", "cuda") and torch.is_autocast_enabled(dev):
            dt = torch.get_autocast_dtype(dev)
            if x.feats.dtype != dt:
                x = x.replace_feats(x.feats.to(dt))
            bias = None if self.bias is None else self.bias.to(dt)
            return x, self.weight.to(dt), bias
        return x, self.weight, self.bias

    def reset_parameters(self) -> None:
        # nn.Conv3d's default (kaiming_uniform with a = sqrt(5)): U(-1/sqrt(fan_in), ..).
        bound = 1.0 / math.sqrt(self.weight.shape[0] * self.in_channels)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def extra_repr(self) -> str:
        return (
            f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, "
            f"bias={self.bias is not None}"
        )


class SubmanifoldConv3d(_SparseConvBase):
    """Module form of `submanifold_conv3d`; weight (k**3, C_in, C_out), bias (C_out,)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 3,
        dilation: int = 1,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        if kernel_size % 2 == 0:
            raise ValueError(f"SubmanifoldConv3d needs an odd kernel_size, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, bias, device, dtype)
        self.dilation = _check_pos_int(dilation, "dilation")

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        x, weight, bias = self._params_for(x)
        return submanifold_conv3d(x, weight, bias, self.dilation)


class SparseConvDown3d(_SparseConvBase):
    """Module form of `sparse_conv3d_down` (kernel 2 or 3, stride 2 by default)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, bias, device, dtype)
        self.stride = _check_pos_int(stride, "stride")

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        x, weight, bias = self._params_for(x)
        return sparse_conv3d_down(x, weight, bias, self.kernel_size, self.stride)


class SparseConvTransposeUp3d(_SparseConvBase):
    """Module form of `sparse_conv_transpose3d_up`; `forward(x, out_coords=None)`."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int = 2,
        stride: int = 2,
        bias: bool = True,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, bias, device, dtype)
        self.stride = _check_pos_int(stride, "stride")

    def forward(
        self,
        x: SparseVoxelTensor,
        out_coords: Tensor | SparseVoxelTensor | CoordinateCache | None = None,
    ) -> SparseVoxelTensor:
        x, weight, bias = self._params_for(x)
        return sparse_conv_transpose3d_up(
            x, weight, bias, self.kernel_size, self.stride, out_coords
        )


class SparseSequential(nn.Sequential):
    """nn.Sequential over a SparseVoxelTensor: SparseModules get the tensor, any other
    module (BatchNorm1d, ReLU, Linear, ...) is applied to its (N, C) feats."""

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:  # type: ignore[override]
        for module in self:
            x = module(x) if isinstance(module, SparseModule) else x.apply_feats(module)
        return x

