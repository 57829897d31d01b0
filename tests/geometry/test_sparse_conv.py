from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

import eprecon.geometry.sparse_conv.compute as sc_compute
import eprecon.geometry.sparse_conv.kernel_maps as sc_maps
from eprecon.geometry.sparse import CoordinateCache, SparseVoxelTensor
from eprecon.geometry.sparse_conv import (
    SparseConvDown3d,
    SparseConvTransposeUp3d,
    SparseSequential,
    SubmanifoldConv3d,
    downsample_kernel_map,
    kernel_offsets,
    sparse_conv3d_down,
    sparse_conv_transpose3d_up,
    submanifold_conv3d,
    submanifold_kernel_map,
    upsample_kernel_map,
)

F64 = torch.float64
METHODS = ["im2col", "pairs"]  # the two submanifold_conv3d paths


def random_sparse(
    shape: tuple[int, int, int],
    channels: int,
    density: float = 0.3,
    origin: tuple[int, int, int] = (0, 0, 0),
    dtype: torch.dtype = F64,
    seed: int = 0,
    stride: int = 1,
) -> SparseVoxelTensor:
    gen = torch.Generator().manual_seed(seed)
    mask = torch.rand(shape, generator=gen) < density
    dense = torch.randn((channels, *shape), generator=gen, dtype=F64).to(dtype)
    return SparseVoxelTensor.from_dense(dense, mask, origin=origin, stride=stride)


def conv_weight_to_dense(w: torch.Tensor, transposed: bool = False) -> torch.Tensor:
    """(K, C_in, C_out) -> conv3d (C_out, C_in, k, k, k) or conv_transpose3d (C_in, C_out, ...)."""
    vol, c_in, c_out = w.shape
    k = round(vol ** (1 / 3))
    w5 = w.reshape(k, k, k, c_in, c_out)
    return w5.permute(3, 4, 0, 1, 2) if transposed else w5.permute(4, 3, 0, 1, 2)


def dense_at(
    dense: torch.Tensor, coords: torch.Tensor, origin: tuple[int, int, int]
) -> torch.Tensor:
    """(C, X, Y, Z) dense, (M, 3) coords -> (M, C) values at coords - origin."""
    local = coords - torch.tensor(origin)
    return dense[:, local[:, 0], local[:, 1], local[:, 2]].t()


def rand_params(vol: int, c_in: int, c_out: int, dtype=F64, seed: int = 1):
    gen = torch.Generator().manual_seed(seed)
    w = torch.randn(vol, c_in, c_out, generator=gen, dtype=F64) / math.sqrt(vol * c_in)
    b = torch.randn(c_out, generator=gen, dtype=F64)
    return w.to(dtype), b.to(dtype)


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """Run at one thread unless a test sets more, restoring the count afterwards.

    On a shared, oversubscribed machine each small multi-threaded op (index_add_ above all)
    can wait ~100 ms for a descheduled OpenMP thread, which made this file 3x slower.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


# ---------------------------------------------------------------- kernel offsets and maps


def test_kernel_offsets_order() -> None:
    off = kernel_offsets(3)
    assert off.shape == (27, 3) and off.dtype == torch.int64
    assert off[0].tolist() == [-1, -1, -1] and off[13].tolist() == [0, 0, 0]
    assert off[1].tolist() == [-1, -1, 0] and off[3].tolist() == [-1, 0, -1]
    assert kernel_offsets(3, 2)[26].tolist() == [2, 2, 2]
    assert kernel_offsets(2, centered=False).tolist()[1] == [0, 0, 1]
    assert kernel_offsets(2)[0].tolist() == [0, 0, 0]  # (k - 1) // 2 == 0
    with pytest.raises(ValueError, match="kernel_size"):
        kernel_offsets(0)
    with pytest.raises(ValueError, match="dilation"):
        kernel_offsets(3, 0)


@pytest.mark.parametrize(("kernel_size", "dilation"), [(3, 1), (3, 2), (5, 1), (1, 1)])
def test_submanifold_map_brute_force_and_symmetric(kernel_size: int, dilation: int) -> None:
    x = random_sparse((6, 7, 5), 1, 0.4, origin=(-3, -1, -9))
    km = submanifold_kernel_map(x, kernel_size, dilation)
    offsets = kernel_offsets(kernel_size, dilation)
    table = {tuple(c): i for i, c in enumerate(x.coords.tolist())}
    expect = [
        [table.get((c[0] + o[0], c[1] + o[1], c[2] + o[2]), -1) for o in offsets.tolist()]
        for c in x.coords.tolist()
    ]
    nbr = km.neighbors
    assert nbr.tolist() == expect
    vol = offsets.shape[0]
    i, k = torch.nonzero(nbr >= 0, as_tuple=True)
    assert torch.equal(nbr[nbr[i, k], vol - 1 - k], i)


def test_submanifold_map_rejects_even_kernel() -> None:
    x = random_sparse((3, 3, 3), 1)
    with pytest.raises(ValueError, match="odd"):
        submanifold_kernel_map(x, 2)
    with pytest.raises(TypeError, match="SparseVoxelTensor or CoordinateCache"):
        submanifold_kernel_map(x.coords, 3)  # type: ignore[arg-type]


def test_downsample_map_coords() -> None:
    x = random_sparse((7, 6, 5), 1, 0.5, origin=(-5, -2, 3), stride=2)
    coarse, km = downsample_kernel_map(x, 2, 2)
    expect = torch.unique(torch.div(x.coords, 2, rounding_mode="floor"), dim=0)
    assert torch.equal(coarse.coords, expect)
    assert coarse.stride == 4
    assert km.num_in == x.num_voxels and km.num_out == len(coarse)
    assert km.num_pairs == x.num_voxels  # kernel 2, stride 2: every input used exactly once
    coarse3, km3 = downsample_kernel_map(x, 3, 2)
    assert torch.equal(coarse3.coords, expect) and km3.kernel_volume == 27
    assert (km3.neighbors >= 0).any(dim=1).all()  # every output sees an input


# ---------------------------------------------------------------- dense equivalence


@settings(max_examples=15, deadline=None)
@given(
    shape=st.tuples(st.integers(1, 6), st.integers(1, 6), st.integers(1, 6)),
    origin=st.tuples(st.integers(-8, 8), st.integers(-8, 8), st.integers(-8, 8)),
    density=st.floats(0.05, 1.0),
    kd=st.sampled_from([(3, 1), (3, 2), (1, 1), (5, 1)]),
    channels=st.tuples(st.integers(1, 6), st.integers(1, 4)),
    seed=st.integers(0, 1000),
    method=st.sampled_from(METHODS),
)
def test_submanifold_equals_dense(shape, origin, density, kd, channels, seed, method) -> None:
    kernel_size, dilation = kd
    c_in, c_out = channels
    x = random_sparse(shape, c_in, density, origin, dtype=torch.float32, seed=seed)
    w, b = rand_params(kernel_size**3, c_in, c_out, torch.float32, seed)
    y = submanifold_conv3d(x, w, b, dilation, method)
    assert y.cache is x.cache and y.feats.shape == (x.num_voxels, c_out)
    pad = dilation * (kernel_size - 1) // 2
    ref = F.conv3d(
        x.to_dense(shape, origin)[None], conv_weight_to_dense(w), b, padding=pad, dilation=dilation
    )[0]
    torch.testing.assert_close(y.feats, dense_at(ref, x.coords, origin), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kernel_size", [2, 3])
@pytest.mark.parametrize("origin", [(0, 0, 0), (-4, -6, 2)])
def test_down_equals_dense(kernel_size: int, origin: tuple[int, int, int]) -> None:
    shape = (8, 6, 10)
    x = random_sparse(shape, 3, 0.3, origin, dtype=torch.float32, seed=kernel_size)
    w, b = rand_params(kernel_size**3, 3, 5, torch.float32)
    y = sparse_conv3d_down(x, w, b, kernel_size, 2)
    assert y.stride == 2 and y.feats.shape == (y.num_voxels, 5)
    assert torch.equal(y.coords, torch.unique(torch.div(x.coords, 2, rounding_mode="floor"), dim=0))
    ref = F.conv3d(
        x.to_dense(shape, origin)[None],
        conv_weight_to_dense(w),
        b,
        stride=2,
        padding=(kernel_size - 1) // 2,
    )[0]
    coarse_origin = tuple(o // 2 for o in origin)
    expect = dense_at(ref, y.coords, coarse_origin)
    torch.testing.assert_close(y.feats, expect, atol=1e-5, rtol=1e-5)


def test_down_kernel3_stride3_equals_dense() -> None:
    shape = (9, 6, 3)
    x = random_sparse(shape, 2, 0.4, (-3, 3, 0), seed=4)
    w, b = rand_params(27, 2, 3)
    y = sparse_conv3d_down(x, w, b, kernel_size=3, stride=3)
    ref = F.conv3d(x.to_dense(shape, (-3, 3, 0))[None], conv_weight_to_dense(w), b, stride=3,
                   padding=1)[0]
    torch.testing.assert_close(y.feats, dense_at(ref, y.coords, (-1, 1, 0)))


def _transpose_dense_ref(x, w, b, kernel_size, stride, shape, origin, out_coords):
    """Dense conv_transpose3d (padding 0) read at out_coords; the sparse op uses padding
    (k - 1) // 2, i.e. output f sits at dense index f - stride * origin + padding."""
    pad = (kernel_size - 1) // 2
    ref = F.conv_transpose3d(
        x.to_dense(shape, origin)[None], conv_weight_to_dense(w, transposed=True), b, stride=stride
    )[0]
    fine_origin = tuple(stride * o - pad for o in origin)
    return dense_at(ref, out_coords, fine_origin)


@pytest.mark.parametrize("kernel_size", [2, 3])
def test_up_generative_equals_dense(kernel_size: int) -> None:
    shape, origin = (4, 5, 3), (-2, 1, -3)
    x = random_sparse(shape, 3, 0.3, origin, dtype=torch.float32, seed=7, stride=2)
    w, b = rand_params(kernel_size**3, 3, 4, torch.float32)
    y = sparse_conv_transpose3d_up(x, w, b, kernel_size, 2)
    assert y.stride == 1
    children = (x.coords[:, None, :] * 2 + kernel_offsets(kernel_size)[None]).reshape(-1, 3)
    assert torch.equal(y.coords, torch.unique(children, dim=0))
    if kernel_size == 2:
        assert y.num_voxels == 8 * x.num_voxels
    ref = _transpose_dense_ref(x, w, b, kernel_size, 2, shape, origin, y.coords)
    torch.testing.assert_close(y.feats, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("kernel_size", [2, 3])
def test_down_then_up_reuses_map_and_equals_dense(kernel_size: int) -> None:
    shape, origin = (8, 6, 6), (-4, 2, -6)
    fine = random_sparse(shape, 3, 0.3, origin, seed=kernel_size)
    w_d, b_d = rand_params(kernel_size**3, 3, 4, seed=2)
    w_u, b_u = rand_params(kernel_size**3, 4, 2, seed=3)
    coarse = sparse_conv3d_down(fine, w_d, b_d, kernel_size)
    builds = fine.cache.num_builds
    coarse = submanifold_conv3d(coarse, *rand_params(27, 4, 4, seed=5))  # same coords, same cache
    up = sparse_conv_transpose3d_up(coarse, w_u, b_u, kernel_size, 2, out_coords=fine)
    assert up.cache is fine.cache and up.stride == 1
    assert fine.cache.num_builds == builds and coarse.cache.num_builds == 1  # only the subm map
    coarse_shape = tuple(s // 2 for s in shape)
    coarse_origin = tuple(o // 2 for o in origin)
    ref = _transpose_dense_ref(
        coarse, w_u, b_u, kernel_size, 2, coarse_shape, coarse_origin, fine.coords
    )
    torch.testing.assert_close(up.feats, ref)
    # Passing the cache or a plain coordinate tensor gives the same answer.
    up2 = sparse_conv_transpose3d_up(coarse, w_u, b_u, kernel_size, 2, out_coords=fine.cache)
    up3 = sparse_conv_transpose3d_up(coarse, w_u, b_u, kernel_size, 2, out_coords=fine.coords)
    assert torch.equal(up2.feats, up.feats) and up2.cache is fine.cache
    torch.testing.assert_close(up3.feats, up.feats, atol=1e-12, rtol=0)
    assert up3.cache is not fine.cache


def test_up_to_unrelated_coords_is_cached_and_equals_dense() -> None:
    shape, origin = (3, 4, 3), (-1, 0, 2)
    x = random_sparse(shape, 2, 0.4, origin, seed=11, stride=2)
    target = random_sparse((6, 8, 6), 1, 0.3, (-2, 0, 4), seed=12)  # not x's parent
    w, b = rand_params(8, 2, 3)
    y = sparse_conv_transpose3d_up(x, w, b, 2, 2, out_coords=target)
    n = x.cache.num_builds
    y2 = sparse_conv_transpose3d_up(x, w, b, 2, 2, out_coords=target)
    assert x.cache.num_builds == n == 1 and torch.equal(y.feats, y2.feats)
    assert y.cache is target.cache
    ref = _transpose_dense_ref(x, w, b, 2, 2, shape, origin, target.coords)
    torch.testing.assert_close(y.feats, ref)


# ---------------------------------------------------------------- bad input


def test_bad_conv_arguments() -> None:
    x = random_sparse((4, 4, 4), 3, 0.5, stride=2)
    w, b = rand_params(27, 3, 5)
    with pytest.raises(TypeError, match="SparseVoxelTensor"):
        submanifold_conv3d(x.feats, w)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(K, C_in, C_out\)"):
        submanifold_conv3d(x, w[0])
    with pytest.raises(ValueError, match="cube"):
        submanifold_conv3d(x, w[:26])
    with pytest.raises(ValueError, match="odd"):
        submanifold_conv3d(x, w[:8])
    with pytest.raises(ValueError, match="input channels"):
        submanifold_conv3d(x, rand_params(27, 4, 5)[0])
    with pytest.raises(TypeError, match="dtype"):
        submanifold_conv3d(x, w.float())
    with pytest.raises(ValueError, match="bias"):
        submanifold_conv3d(x, w, b[:3])
    with pytest.raises(TypeError, match="bias dtype"):
        submanifold_conv3d(x, w, b.float())
    with pytest.raises(ValueError, match="dilation"):
        submanifold_conv3d(x, w, b, dilation=0)
    with pytest.raises(ValueError, match="method"):
        submanifold_conv3d(x, w, b, method="dense")
    with pytest.raises(ValueError, match="expected 8"):
        sparse_conv3d_down(x, w, b, kernel_size=2)
    with pytest.raises(ValueError, match="kernel_size"):
        sparse_conv3d_down(x, w, b, kernel_size=0)
    with pytest.raises(ValueError, match="stride"):
        sparse_conv3d_down(x, w, b, kernel_size=3, stride=0)
    with pytest.raises(ValueError, match="expected 8"):
        sparse_conv_transpose3d_up(x, w, b)
    w8 = rand_params(8, 3, 5)[0]
    fine = random_sparse((4, 4, 4), 3, 0.5)  # stride 1 cannot be up-sampled
    with pytest.raises(ValueError, match="divisible"):
        sparse_conv_transpose3d_up(fine, w8)
    with pytest.raises(ValueError, match="duplicate"):
        sparse_conv_transpose3d_up(x, w8, out_coords=torch.zeros(2, 3, dtype=torch.long))
    with pytest.raises(TypeError, match="SparseVoxelTensor or CoordinateCache"):
        sparse_conv_transpose3d_up(x, w8, out_coords=[[0, 0, 0]])  # type: ignore[arg-type]


# ---------------------------------------------------------------- empty input


def _empty(channels: int, stride: int = 1) -> SparseVoxelTensor:
    return SparseVoxelTensor(
        torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, channels, dtype=F64), stride
    )


def _grads(fn, x: SparseVoxelTensor, w: torch.Tensor, b: torch.Tensor):
    f = x.feats.clone().requires_grad_()
    wr, br = w.clone().requires_grad_(), b.clone().requires_grad_()
    y = fn(x.replace_feats(f), wr, br)
    upstream = torch.cos(torch.arange(y.feats.numel(), dtype=F64)).view(y.feats.shape)
    (y.feats.double() * upstream).sum().backward()
    return y, f.grad, wr.grad, br.grad


@pytest.mark.parametrize("op", ["subm", "subm_pairs", "down2", "down3", "up", "up_to"])
def test_empty_input(op: str) -> None:
    stride = 2 if op.startswith("up") else 1
    x = _empty(3, stride)
    vol = {"subm": 27, "subm_pairs": 27, "down2": 8, "down3": 27, "up": 8, "up_to": 8}[op]
    w, b = rand_params(vol, 3, 4)
    target = random_sparse((2, 2, 2), 1, 1.0)
    fns = {
        "subm": lambda x, w, b: submanifold_conv3d(x, w, b, method="im2col"),
        "subm_pairs": lambda x, w, b: submanifold_conv3d(x, w, b, method="pairs"),
        "down2": lambda x, w, b: sparse_conv3d_down(x, w, b, 2),
        "down3": lambda x, w, b: sparse_conv3d_down(x, w, b, 3),
        "up": lambda x, w, b: sparse_conv_transpose3d_up(x, w, b),
        "up_to": lambda x, w, b: sparse_conv_transpose3d_up(x, w, b, out_coords=target),
    }
    y, gf, gw, gb = _grads(fns[op], x, w, b)
    assert gf.shape == (0, 3) and gw.shape == w.shape and not gw.any()
    if op == "up_to":
        # No input reaches the 8 outputs: bias only.
        assert y.num_voxels == 8 and torch.equal(y.feats, b.expand(8, 4))
    else:
        assert y.num_voxels == 0 and y.feats.shape == (0, 4) and not gb.any()


# ---------------------------------------------------------------- gradients


def _gradcheck(fn, x: SparseVoxelTensor, vol: int, c_out: int) -> None:
    w, b = rand_params(vol, x.num_channels, c_out)
    inputs = (x.feats.clone().requires_grad_(), w.requires_grad_(), b.requires_grad_())
    assert torch.autograd.gradcheck(
        lambda f, w, b: fn(x.replace_feats(f), w, b).feats, inputs, eps=1e-6, atol=1e-7
    )


@pytest.mark.parametrize("method", METHODS)
def test_gradcheck_submanifold(method: str) -> None:
    x = random_sparse((4, 4, 3), 2, 0.5, (-2, 0, 1))
    _gradcheck(lambda x, w, b: submanifold_conv3d(x, w, b, method=method), x, 27, 3)
    _gradcheck(lambda x, w, b: submanifold_conv3d(x, w, b, 2, method), x, 27, 2)


@pytest.mark.parametrize("kernel_size", [2, 3])
def test_gradcheck_down(kernel_size: int) -> None:
    x = random_sparse((4, 4, 4), 2, 0.4, (-1, 1, 0), seed=3)
    _gradcheck(lambda x, w, b: sparse_conv3d_down(x, w, b, kernel_size), x, kernel_size**3, 3)


@pytest.mark.parametrize("kernel_size", [2, 3])
def test_gradcheck_up(kernel_size: int) -> None:
    fine = random_sparse((4, 4, 4), 1, 0.4, (-2, 0, 2), seed=5)
    coarse, _ = downsample_kernel_map(fine, kernel_size)
    x = SparseVoxelTensor.from_cache(coarse, torch.randn(len(coarse), 2, dtype=F64))
    vol = kernel_size**3
    _gradcheck(lambda x, w, b: sparse_conv_transpose3d_up(x, w, b, kernel_size), x, vol, 2)
    _gradcheck(
        lambda x, w, b: sparse_conv_transpose3d_up(x, w, b, kernel_size, out_coords=fine),
        x, vol, 2,
    )


# ---------------------------------------------------------------- caching


def test_layers_on_same_coords_share_one_map(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    original = sc_maps._build_submanifold_map
    monkeypatch.setattr(
        sc_maps, "_build_submanifold_map", lambda *a: calls.append(a[1:]) or original(*a)
    )
    torch.manual_seed(0)
    x = random_sparse((5, 5, 5), 4, 0.3, dtype=torch.float32)
    net = SparseSequential(
        SubmanifoldConv3d(4, 8), torch.nn.BatchNorm1d(8), torch.nn.ReLU(), SubmanifoldConv3d(8, 8)
    )
    y = net(x)
    assert y.cache is x.cache and y.feats.shape == (x.num_voxels, 8)
    assert calls == [(3, 1)] and x.cache.num_builds == 1
    net(x)
    assert calls == [(3, 1)]
    SubmanifoldConv3d(4, 4, dilation=2)(x)  # a different kernel map
    assert calls == [(3, 1), (3, 2)] and x.cache.num_builds == 2
    # Same coordinates but a new tensor: a new cache, so the map is built again.
    SubmanifoldConv3d(4, 4)(SparseVoxelTensor(x.coords.clone(), x.feats))
    assert len(calls) == 3
    # Two down convs on the same coordinates share the coarse coordinate set.
    d1, d2 = SparseConvDown3d(4, 4)(x), SparseConvDown3d(4, 6)(x)
    assert d1.cache is d2.cache and x.cache.num_builds == 3


# ---------------------------------------------------------------- determinism / dtypes


def _run_all(x: SparseVoxelTensor, method: str, seed: int = 0) -> list[torch.Tensor]:
    """A 1 -> 16 -> 16 -> down -> up -> 1 channel chain (single channels hit MKL's gemv)."""
    dt = x.dtype
    shapes = [(27, 1, 16), (27, 16, 16), (8, 16, 16), (27, 16, 16), (8, 16, 16), (27, 16, 1)]
    params = []
    for i, (vol, c_in, c_out) in enumerate(shapes):
        params += [p.requires_grad_() for p in rand_params(vol, c_in, c_out, dt, seed + i)]
    f = x.feats.clone().requires_grad_()
    w = iter(params)
    h1 = submanifold_conv3d(x.replace_feats(f), next(w), next(w), method=method)
    h2 = submanifold_conv3d(h1, next(w), next(w), method=method)
    d = sparse_conv3d_down(h2, next(w), next(w))
    d = submanifold_conv3d(d, next(w), next(w), method=method)
    u = sparse_conv_transpose3d_up(d, next(w), next(w), out_coords=h2)
    out = submanifold_conv3d(u, next(w), next(w), method=method)
    (out.feats.float() * torch.linspace(-1, 1, out.num_voxels)[:, None]).sum().backward()
    return [h1.feats, h2.feats, d.feats, u.feats, out.feats, f.grad, *[p.grad for p in params]]


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_deterministic_across_runs_and_threads(dtype: torch.dtype, method: str) -> None:
    x = random_sparse((24, 24, 24), 1, 0.15, (-12, -3, 0), dtype=dtype, seed=2)
    torch.set_num_threads(1)
    ref = _run_all(SparseVoxelTensor(x.coords, x.feats), method)
    again = _run_all(SparseVoxelTensor(x.coords, x.feats), method)
    torch.set_num_threads(2)
    two = _run_all(SparseVoxelTensor(x.coords, x.feats), method)
    for a, b, c in zip(ref, again, two, strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)


def test_bias_grad_deterministic_for_one_long_column() -> None:
    # torch's sum over 40k rows of one column splits across threads; ours must not.
    gen = torch.Generator().manual_seed(0)
    coords = torch.unique(torch.randint(-60, 60, (45_000, 3), generator=gen), dim=0)
    x = SparseVoxelTensor(coords, torch.randn(coords.shape[0], 1, generator=gen))
    w, b = rand_params(27, 1, 1, torch.float32)
    grads = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        grads.append(_grads(lambda x, w, b: submanifold_conv3d(x, w, b), x, w, b)[1:])
    for a, c in zip(*grads, strict=True):
        assert torch.equal(a, c)
    torch.testing.assert_close(
        grads[0][2], torch.cos(torch.arange(x.num_voxels, dtype=F64)).sum().float()[None]
    )


def test_bfloat16_close_to_float32() -> None:
    x = random_sparse((12, 12, 12), 16, 0.3, dtype=torch.bfloat16, seed=9)
    x32 = x.replace_feats(x.feats.float())
    for fn, vol in [
        (lambda x, w, b: submanifold_conv3d(x, w, b, method="im2col"), 27),
        (lambda x, w, b: submanifold_conv3d(x, w, b, method="pairs"), 27),
        (lambda x, w, b: sparse_conv3d_down(x, w, b, 3), 27),
    ]:
        w, b = rand_params(vol, 16, 16, torch.bfloat16)
        y, gf, gw, _ = _grads(fn, x, w, b)
        y32, gf32, gw32, _ = _grads(fn, x32, w.float(), b.float())
        assert y.feats.dtype == gf.dtype == gw.dtype == torch.bfloat16
        for lo, hi in [(y.feats, y32.feats), (gf, gf32), (gw, gw32)]:
            err = (lo.float() - hi).abs().max() / hi.abs().max()
            assert err < 2e-2, err
    up = sparse_conv_transpose3d_up(sparse_conv3d_down(x, *rand_params(8, 16, 16, x.dtype)),
                                    *rand_params(8, 16, 16, x.dtype), out_coords=x)
    assert up.feats.dtype == torch.bfloat16 and up.cache is x.cache


# ---------------------------------------------------------------- modules


def test_modules_match_functional_and_init() -> None:
    torch.manual_seed(0)
    x = random_sparse((6, 6, 6), 4, 0.3, dtype=torch.float32, stride=1)
    subm = SubmanifoldConv3d(4, 6)
    assert subm.weight.shape == (27, 4, 6) and subm.bias.shape == (6,)
    assert subm.weight.abs().max() <= 1 / math.sqrt(27 * 4)
    assert "4, 6, kernel_size=3" in repr(subm)
    torch.testing.assert_close(
        subm(x).feats, submanifold_conv3d(x, subm.weight, subm.bias).feats, rtol=0, atol=0
    )
    down = SparseConvDown3d(4, 6, kernel_size=3, bias=False)
    assert down.bias is None and down.weight.shape == (27, 4, 6)
    d = down(x)
    up = SparseConvTransposeUp3d(6, 2, dtype=torch.float64)
    assert up.weight.dtype == torch.float64
    up = up.float()
    u = up(d, out_coords=x)
    assert u.cache is x.cache and u.feats.shape == (x.num_voxels, 2)
    g = up(d)
    assert g.num_voxels == 8 * d.num_voxels
    with pytest.raises(ValueError, match="odd"):
        SubmanifoldConv3d(4, 4, kernel_size=2)
    with pytest.raises(ValueError, match="in_channels"):
        SubmanifoldConv3d(0, 4)
    loss = u.feats.sum() + g.feats.sum()
    loss.backward()
    assert up.weight.grad is not None and down.weight.grad is not None


def test_upsample_kernel_map_direct() -> None:
    x = random_sparse((3, 3, 3), 1, 0.5, stride=4)
    fine, km = upsample_kernel_map(x, 2, 2)
    assert fine.stride == 2 and km.num_out == 8 * x.num_voxels
    assert upsample_kernel_map(x.cache, 2, 2)[0] is fine  # cached
    assert isinstance(fine, CoordinateCache)


# ---------------------------------------------------------------- blocked matmuls


@pytest.mark.parametrize(("m", "k", "n"), [(0, 5, 3), (1, 300, 1), (7, 128, 2), (300, 129, 5)])
@pytest.mark.parametrize("dtype", [F64, torch.bfloat16])
def test_blocked_matmuls_match_plain(m: int, k: int, n: int, dtype: torch.dtype) -> None:
    gen = torch.Generator().manual_seed(m + k + n)
    a = torch.randn(m, k, generator=gen, dtype=F64).to(dtype)
    b = torch.randn(k, n, generator=gen, dtype=F64).to(dtype)
    c = torch.randn(m, n, generator=gen, dtype=F64).to(dtype)
    tol = {"atol": 1e-10, "rtol": 1e-10} if dtype == F64 else {"atol": 0.1, "rtol": 0.02}
    got = sc_compute._mm(a, b)
    assert got.shape == (m, n) and got.dtype == (F64 if dtype == F64 else torch.float32)
    torch.testing.assert_close(got, a.double() @ b.double(), check_dtype=False, **tol)
    got_tn = sc_compute._mm_tn(a, c)
    assert got_tn.shape == (k, n)
    torch.testing.assert_close(got_tn, a.double().t() @ c.double(), check_dtype=False, **tol)


def _dense_grads(fn_dense, x: SparseVoxelTensor, shape, origin, w_dense, b, out_coords, out_origin):
    """Gradients of sum(out * up) over the sparse output voxels, through the dense op."""
    d = x.to_dense(shape, origin).detach().requires_grad_()
    wd = w_dense.detach().requires_grad_()
    bd = b.detach().requires_grad_()
    out = dense_at(fn_dense(d[None], wd, bd)[0], out_coords, out_origin)
    up = torch.cos(torch.arange(out.numel(), dtype=F64)).view(out.shape)
    (out * up).sum().backward()
    return dense_at(d.grad, x.coords, origin), wd.grad, bd.grad


@pytest.mark.parametrize("op", ["im2col", "pairs", "down3", "up2"])
def test_grads_equal_dense_autograd(op: str) -> None:
    # Big enough for the blocked matmuls: K * C_in > 128, more than 128 rows per offset.
    shape, origin = (16, 16, 12), (-4, 2, -6)
    x = random_sparse(shape, 8, 0.4, origin, seed=13)
    if op in METHODS:
        w, b = rand_params(27, 8, 3)
        y, gf, gw, gb = _grads(lambda x, w, b: submanifold_conv3d(x, w, b, method=op), x, w, b)
        ref = _dense_grads(
            lambda d, w, b: F.conv3d(d, w, b, padding=1),
            x, shape, origin, conv_weight_to_dense(w), b, y.coords, origin,
        )
        rows = max(int(p[0].numel()) for p in submanifold_kernel_map(x).pairs)
    elif op == "down3":
        w, b = rand_params(27, 8, 3)
        y, gf, gw, gb = _grads(lambda x, w, b: sparse_conv3d_down(x, w, b, 3), x, w, b)
        ref = _dense_grads(
            lambda d, w, b: F.conv3d(d, w, b, stride=2, padding=1),
            x, shape, origin, conv_weight_to_dense(w), b, y.coords, tuple(o // 2 for o in origin),
        )
        rows = max(int(p[0].numel()) for p in downsample_kernel_map(x, 3)[1].pairs)
    else:
        c_shape, c_origin = (8, 8, 6), (-2, 1, -3)
        xc = random_sparse(c_shape, 8, 1.0, c_origin, seed=14, stride=2)
        w, b = rand_params(8, 8, 3)
        y, gf, gw, gb = _grads(
            lambda x_, w, b: sparse_conv_transpose3d_up(x_, w, b, out_coords=x), xc, w, b
        )
        ref = _dense_grads(
            lambda d, w, b: F.conv_transpose3d(d, w, b, stride=2),
            xc, c_shape, c_origin, conv_weight_to_dense(w, transposed=True), b, y.coords, origin,
        )
        rows = max(int(p[0].numel()) for p in upsample_kernel_map(xc, 2, 2, x)[1].pairs)
    assert rows > 128
    torch.testing.assert_close(gf, ref[0])
    torch.testing.assert_close(gw, conv_weight_to_dense_grad(ref[1], op == "up2"))
    torch.testing.assert_close(gb, ref[2])


def conv_weight_to_dense_grad(gw_dense: torch.Tensor, transposed: bool) -> torch.Tensor:
    """Inverse of conv_weight_to_dense: dense (.., k, k, k) layout -> (K, C_in, C_out)."""
    k = gw_dense.shape[-1]
    if transposed:
        return gw_dense.permute(2, 3, 4, 0, 1).reshape(k**3, gw_dense.shape[0], gw_dense.shape[1])
    return gw_dense.permute(2, 3, 4, 1, 0).reshape(k**3, gw_dense.shape[1], gw_dense.shape[0])


def test_up_rejects_out_coords_at_wrong_stride() -> None:
    x = random_sparse((3, 3, 3), 2, 0.5, stride=4)
    target = random_sparse((6, 6, 6), 1, 0.3, stride=1)
    with pytest.raises(ValueError, match="stride 1"):
        sparse_conv_transpose3d_up(x, rand_params(8, 2, 2)[0], out_coords=target)
