from __future__ import annotations

import gc
import weakref

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from eprecon.geometry.sparse import (
    COORD_LIMIT,
    CoordinateCache,
    KernelMap,
    SparseVoxelTensor,
    decode_keys,
    encode_coords,
    sparse_from_points,
    unique_coords,
)


def _random_unique_coords(n: int, lo: int, hi: int, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    c = torch.randint(lo, hi, (4 * n + 8, 3), generator=gen)
    c = torch.unique(c, dim=0)
    return c[torch.randperm(c.shape[0], generator=gen)[:n]]


# ---------------------------------------------------------------- construction / validation


def test_construct_basic_and_int32_coords() -> None:
    coords = torch.tensor([[0, 0, 0], [1, -2, 3], [-5, 4, 2]], dtype=torch.int32)
    feats = torch.randn(3, 4)
    x = SparseVoxelTensor(coords, feats, stride=2)
    assert x.coords.dtype == torch.int64
    assert torch.equal(x.coords, coords.long())
    assert x.feats is feats
    assert (x.num_voxels, x.num_channels, x.stride, len(x)) == (3, 4, 2, 3)
    assert x.dtype == torch.float32 and x.device == feats.device
    assert "num_voxels=3" in repr(x)


def test_tensor_is_frozen() -> None:
    x = SparseVoxelTensor(torch.zeros(1, 3, dtype=torch.long), torch.zeros(1, 2))
    with pytest.raises(AttributeError):
        x.feats = torch.ones(1, 2)  # type: ignore[misc]
    with pytest.raises(AttributeError):
        x.other = 1  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("coords", "feats", "exc", "match"),
    [
        (torch.zeros(3, dtype=torch.long), torch.zeros(3, 1), ValueError, r"\(N, 3\)"),
        (torch.zeros(3, 2, dtype=torch.long), torch.zeros(3, 1), ValueError, r"\(N, 3\)"),
        (torch.zeros(1, 3), torch.zeros(1, 1), TypeError, "integer"),
        (torch.zeros(1, 3, dtype=torch.bool), torch.zeros(1, 1), TypeError, "integer"),
        (torch.zeros(1, 3, dtype=torch.long), torch.zeros(2, 1), ValueError, "rows"),
        (torch.zeros(1, 3, dtype=torch.long), torch.zeros(1), ValueError, r"\(N, C\)"),
        (torch.zeros(1, 3, dtype=torch.long), torch.zeros(1, 1, dtype=torch.long), TypeError,
         "floating"),
        (torch.tensor([[COORD_LIMIT, 0, 0]]), torch.zeros(1, 1), ValueError, "must lie in"),
        (torch.tensor([[0, -COORD_LIMIT - 1, 0]]), torch.zeros(1, 1), ValueError, "must lie in"),
        ([[0, 0, 0]], torch.zeros(1, 1), TypeError, "torch.Tensor"),
    ],
)
def test_construct_rejects_bad_input(coords, feats, exc, match) -> None:
    with pytest.raises(exc, match=match):
        SparseVoxelTensor(coords, feats)


def test_construct_rejects_duplicates() -> None:
    coords = torch.tensor([[0, 0, 0], [1, 2, 3], [0, 0, 0], [1, 2, 3], [4, 4, 4]])
    with pytest.raises(ValueError, match="2 duplicate voxel"):
        SparseVoxelTensor(coords, torch.zeros(5, 1))


@pytest.mark.parametrize("stride", [0, -1, 1.5, True])
def test_construct_rejects_bad_stride(stride) -> None:
    with pytest.raises(ValueError, match="stride"):
        SparseVoxelTensor(torch.zeros(1, 3, dtype=torch.long), torch.zeros(1, 1), stride)


def test_range_limits_allowed() -> None:
    coords = torch.tensor([[-COORD_LIMIT, COORD_LIMIT - 1, 0], [COORD_LIMIT - 1, -COORD_LIMIT, 7]])
    x = SparseVoxelTensor(coords, torch.zeros(2, 1))
    assert torch.equal(x.lookup(coords), torch.tensor([0, 1]))


def test_empty_tensor() -> None:
    x = SparseVoxelTensor(torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, 5))
    assert x.num_voxels == 0 and x.num_channels == 5
    assert x.lookup(torch.tensor([[0, 0, 0]])).tolist() == [-1]
    assert x.lookup(torch.zeros(0, 3, dtype=torch.long)).shape == (0,)
    assert x.cache.lookup_offsets(torch.tensor([[0, 0, 1]])).shape == (0, 1)
    dense = x.to_dense((2, 3, 4))
    assert dense.shape == (5, 2, 3, 4) and not dense.any()
    y = SparseVoxelTensor.from_dense(dense, torch.zeros(2, 3, 4, dtype=torch.bool))
    assert y.num_voxels == 0 and y.num_channels == 5


# ---------------------------------------------------------------- keys and lookup


def test_encode_decode_roundtrip_and_order() -> None:
    coords = torch.cat(
        [
            _random_unique_coords(300, -50, 50),
            torch.tensor([[-COORD_LIMIT] * 3, [COORD_LIMIT - 1] * 3, [0, -COORD_LIMIT, 5]]),
        ]
    )
    keys = encode_coords(coords)
    assert (keys >= 0).all()
    assert torch.equal(decode_keys(keys), coords)
    # Sorting keys sorts coordinates lexicographically (x, then y, then z).
    order = torch.argsort(keys)
    srt = coords[order].tolist()
    assert srt == sorted(coords.tolist())


@settings(max_examples=30, deadline=None)
@given(
    n=st.integers(0, 60),
    lo=st.integers(-20, 0),
    span=st.integers(1, 12),
    seed=st.integers(0, 2**16),
)
def test_lookup_matches_dict(n: int, lo: int, span: int, seed: int) -> None:
    coords = _random_unique_coords(n, lo, lo + span, seed)
    x = SparseVoxelTensor(coords, torch.zeros(coords.shape[0], 1))
    table = {tuple(c): i for i, c in enumerate(coords.tolist())}
    gen = torch.Generator().manual_seed(seed + 1)
    query = torch.randint(lo - 2, lo + span + 2, (50, 3), generator=gen)
    expect = [table.get(tuple(q), -1) for q in query.tolist()]
    assert x.lookup(query).tolist() == expect


def test_lookup_out_of_range_queries_do_not_alias() -> None:
    # (0, COORD_LIMIT, 0) would carry into the x field and alias (1, -COORD_LIMIT, 0).
    coords = torch.tensor([[1, -COORD_LIMIT, 0], [0, 0, 0]])
    x = SparseVoxelTensor(coords, torch.zeros(2, 1))
    q = torch.tensor([[0, COORD_LIMIT, 0], [1, -COORD_LIMIT, 0], [5 * COORD_LIMIT, 0, 0]])
    assert x.lookup(q).tolist() == [-1, 0, -1]
    # The same through a shift: (0, COORD_LIMIT - 1, 0) + (0, 1, 0) must not find row 0.
    coords = torch.tensor([[1, -COORD_LIMIT, 0], [0, COORD_LIMIT - 1, 0]])
    cache = CoordinateCache(coords)
    offsets = torch.tensor([[0, 1, 0], [0, 0, 0], [0, -1, 0]])
    assert cache.lookup_offsets(offsets).tolist() == [[-1, 0, -1], [-1, 1, -1]]


def test_lookup_rejects_bad_query() -> None:
    x = SparseVoxelTensor(torch.zeros(1, 3, dtype=torch.long), torch.zeros(1, 1))
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        x.lookup(torch.zeros(4, dtype=torch.long))
    with pytest.raises(TypeError, match="integer"):
        x.lookup(torch.zeros(1, 3))


@pytest.mark.parametrize("near_limit", [False, True])
def test_lookup_offsets_matches_lookup(near_limit: bool) -> None:
    coords = _random_unique_coords(400, -6, 6, seed=3)
    if near_limit:
        coords = torch.cat([coords, torch.tensor([[COORD_LIMIT - 1, 0, 0], [0, -COORD_LIMIT, 1]])])
    cache = CoordinateCache(coords)
    r = torch.arange(-2, 3)
    offsets = torch.cartesian_prod(r, r, r)
    got = cache.lookup_offsets(offsets)
    expect = torch.stack([cache.lookup(coords + o) for o in offsets], dim=1)
    assert torch.equal(got, expect)


# ---------------------------------------------------------------- replace_feats / dense


def test_replace_feats_shares_cache() -> None:
    x = SparseVoxelTensor(_random_unique_coords(20, -3, 3), torch.randn(20, 2))
    y = x.replace_feats(torch.randn(20, 7, dtype=torch.float64))
    assert y.cache is x.cache and y.coords is x.coords
    assert y.num_channels == 7 and y.dtype == torch.float64
    z = x.apply_feats(torch.nn.ReLU())
    assert z.cache is x.cache and (z.feats >= 0).all()
    with pytest.raises(ValueError, match="rows"):
        x.replace_feats(torch.randn(19, 2))
    with pytest.raises(TypeError, match="CoordinateCache"):
        SparseVoxelTensor.from_cache(x, torch.randn(20, 2))  # type: ignore[arg-type]


def test_dense_roundtrip_with_negative_origin() -> None:
    coords = _random_unique_coords(50, -4, 4, seed=5)
    feats = torch.randn(50, 3, dtype=torch.float64)
    x = SparseVoxelTensor(coords, feats)
    dense = x.to_dense((8, 8, 8), origin=(-4, -4, -4))
    assert dense.shape == (3, 8, 8, 8)
    local = coords + 4
    assert torch.equal(dense[:, local[:, 0], local[:, 1], local[:, 2]].t(), feats)
    mask = torch.zeros(8, 8, 8, dtype=torch.bool)
    mask[local[:, 0], local[:, 1], local[:, 2]] = True
    y = SparseVoxelTensor.from_dense(dense, mask, origin=(-4, -4, -4), stride=4)
    assert y.stride == 4
    rows = x.lookup(y.coords)
    assert (rows >= 0).all() and torch.equal(y.feats, feats[rows])
    with pytest.raises(ValueError, match="outside"):
        x.to_dense((8, 8, 8))
    with pytest.raises(ValueError, match="spatial_shape"):
        x.to_dense((8, 8))
    with pytest.raises(ValueError, match="origin"):
        x.to_dense((8, 8, 8), origin=(1, 2))
    with pytest.raises(ValueError, match="mask shape"):
        SparseVoxelTensor.from_dense(dense, mask[:4])
    with pytest.raises(TypeError, match="bool"):
        SparseVoxelTensor.from_dense(dense, mask.float())


# ---------------------------------------------------------------- merging duplicates


def test_unique_coords_mean_and_sum() -> None:
    coords = torch.tensor([[1, 0, 0], [0, 0, 0], [1, 0, 0], [-1, 2, 0], [1, 0, 0]])
    feats = torch.tensor([[1.0], [2.0], [3.0], [4.0], [8.0]])
    cu, fm = unique_coords(coords, feats, "mean")
    assert cu.tolist() == [[-1, 2, 0], [0, 0, 0], [1, 0, 0]]
    assert fm.flatten().tolist() == [4.0, 2.0, 4.0]
    _, fs = unique_coords(coords, feats, "sum")
    assert fs.flatten().tolist() == [4.0, 2.0, 12.0]
    _, fb = unique_coords(coords, feats.bfloat16())
    assert fb.dtype == torch.bfloat16 and fb.float().flatten().tolist() == [4.0, 2.0, 4.0]
    x = SparseVoxelTensor(cu, fm)
    assert x.num_voxels == 3
    with pytest.raises(ValueError, match="reduce"):
        unique_coords(coords, feats, "max")
    with pytest.raises(ValueError, match="one row per"):
        unique_coords(coords, feats[:2])
    e_c, e_f = unique_coords(torch.zeros(0, 3, dtype=torch.long), torch.zeros(0, 2))
    assert e_c.shape == (0, 3) and e_f.shape == (0, 2)


def test_sparse_from_points() -> None:
    points = torch.tensor([[0.05, 0.05, 0.05], [0.09, 0.01, 0.0], [-0.01, 0.25, 0.1]])
    feats = torch.tensor([[1.0, 0.0], [3.0, 2.0], [5.0, 5.0]])
    x = sparse_from_points(points, feats, voxel_size=0.1)
    assert x.coords.tolist() == [[-1, 2, 1], [0, 0, 0]]
    assert x.feats.tolist() == [[5.0, 5.0], [2.0, 1.0]]
    y = sparse_from_points(points, feats, 0.1, origin=(-0.1, 0.0, 0.0), reduce="sum", stride=2)
    assert y.coords.tolist() == [[0, 2, 1], [1, 0, 0]]
    assert y.feats.tolist() == [[5.0, 5.0], [4.0, 2.0]] and y.stride == 2
    with pytest.raises(ValueError, match="voxel_size"):
        sparse_from_points(points, feats, 0.0)
    with pytest.raises(TypeError, match="floating"):
        sparse_from_points(points.long(), feats, 0.1)


# ---------------------------------------------------------------- kernel map


def test_kernel_map_forms_agree_and_transpose() -> None:
    nbr = torch.tensor([[1, -1], [-1, 0], [2, 1]])
    km = KernelMap(3, 3, 2, neighbors=nbr)
    (i0, o0), (i1, o1) = km.pairs
    assert (i0.tolist(), o0.tolist()) == ([1, 2], [0, 2])
    assert (i1.tolist(), o1.tolist()) == ([0, 1], [1, 2])
    assert km.num_pairs == 4
    assert km.padded_neighbors.tolist() == [[1, 3], [3, 0], [2, 1]]
    km2 = KernelMap(3, 3, 2, pairs=km.pairs)
    assert torch.equal(km2.neighbors, nbr) and km2.num_pairs == 4
    t = km.transpose()
    assert t.transpose() is km and km.transpose() is t
    # No reference cycle: held alone, the transposed map lets the original go at once.
    gc.disable()
    try:
        alone = KernelMap(3, 3, 2, neighbors=nbr)
        t_alone = alone.transpose()
        gone = weakref.ref(alone)
        del alone
        assert gone() is None
        assert t_alone.transpose().num_pairs == 4   # rebuilt
    finally:
        gc.enable()
    assert [p[0].tolist() for p in t.pairs] == [[0, 2], [1, 2]]
    with pytest.raises(ValueError, match="exactly one"):
        KernelMap(1, 1, 1)
    with pytest.raises(ValueError, match="shape"):
        KernelMap(3, 3, 3, neighbors=nbr)
    with pytest.raises(ValueError, match="entries"):
        KernelMap(3, 3, 3, pairs=km.pairs)


def test_cache_cached_counts_builds() -> None:
    cache = CoordinateCache(torch.zeros(1, 3, dtype=torch.long))
    calls = []
    for _ in range(3):
        assert cache.cached(("k",), lambda: calls.append(1) or "v") == "v"
    assert calls == [1] and cache.num_builds == 1


def _key_table_case(seed: int = 0):
    """Voxels of a thin box shell with negative coordinates, queries in and around it."""
    from eprecon.geometry.sparse import encode_coords

    g = torch.stack(torch.meshgrid(torch.arange(-6, 14), torch.arange(-3, 9),
                                   torch.arange(0, 7), indexing="ij"), -1).reshape(-1, 3)
    keep = (g[:, 0] < -4) | (g[:, 1] > 6) | (g[:, 2] == 0) | (g.sum(1) % 7 == 0)
    coords = g[keep]
    keys = torch.sort(encode_coords(coords)).values
    gen = torch.Generator().manual_seed(seed)
    query = torch.randint(-9, 17, (500, 3), generator=gen)
    return coords, keys, query


@pytest.mark.parametrize("max_cells", [1 << 24, 10])  # the dense table, and the search
def test_key_table_answers_as_the_binary_search(max_cells):
    from eprecon.geometry.sparse import KeyTable, encode_coords, find_keys

    coords, keys, query = _key_table_case()
    table = KeyTable(keys, max_cells=max_cells)
    assert (table._table is not None) == (max_cells > 10)
    want = find_keys(keys, encode_coords(query))
    assert torch.equal(table.find_coords(query), want)
    # Every voxel's neighbours, inside the box and beyond it, within the pad and past it.
    offsets = torch.tensor([[0, 0, 0], [1, 0, 0], [0, -1, 0], [0, 0, 1], [-1, 1, -1]])
    for q in (coords, query):
        got = table.find_shifted(q, offsets)
        assert got.shape == (5, q.shape[0])
        for k, off in enumerate(offsets):
            assert torch.equal(got[k], find_keys(keys, encode_coords(q + off)))
    far = torch.tensor([[3, 0, 0], [0, -2, 0]])
    assert torch.equal(table.find_shifted(coords, far)[1],
                       find_keys(keys, encode_coords(coords + far[1])))
    assert table.find_shifted(coords, far[:0]).shape == (0, coords.shape[0])


def test_key_table_of_no_keys_finds_nothing():
    from eprecon.geometry.sparse import KeyTable

    empty = KeyTable(torch.zeros(0, dtype=torch.int64))
    assert empty.find_coords(torch.zeros((3, 3), dtype=torch.int64)).tolist() == [-1] * 3
    assert empty.find_shifted(torch.zeros((2, 3), dtype=torch.int64),
                              torch.tensor([[1, 0, 0]])).tolist() == [[-1, -1]]


def test_find_keys_known_answer():
    from eprecon.geometry.sparse import find_keys

    keys = torch.tensor([2, 5, 9])
    assert find_keys(keys, torch.tensor([9, 1, 5, 10, 2])).tolist() == [2, -1, 1, -1, 0]
    assert find_keys(keys[:0], torch.tensor([3])).tolist() == [-1]
    assert find_keys(keys, torch.zeros(0, dtype=torch.int64)).shape == (0,)
