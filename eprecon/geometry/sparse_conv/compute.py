"""The convs' arithmetic: thread-count invariant matmuls, the per-offset pairs conv and
the chunked im2col submanifold conv, with hand-written autograd."""

from __future__ import annotations

import itertools

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from eprecon.geometry.sparse import KernelMap

# Bytes of one im2col chunk: big enough for efficient matmuls, small enough to stay in cache
# and to bound memory (a full 70k x 27 x 32 float32 im2col would be 240 MB). 4 MB measured
# best for float32 and bfloat16 on the benchmark scene.
_IM2COL_CHUNK_BYTES = 4 << 20
# Longest reduction handed to one BLAS call, see `_mm`.
_MAX_TERMS = 128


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
