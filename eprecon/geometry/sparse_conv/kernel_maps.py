"""Kernel maps of the sparse convs: which input voxel each output voxel reads through each
kernel cell, built from coordinate lookups and cached on the coordinate set."""

from __future__ import annotations

import torch
from torch import Tensor

from eprecon.geometry.sparse import (
    CoordinateCache,
    KernelMap,
    SparseVoxelTensor,
    _check_coords,
    decode_keys,
    encode_coords,
)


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
        and a KernelMap from the N input to the coarse voxels:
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
        decode_keys(keys), cache.stride * stride, _sorted_keys=keys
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
