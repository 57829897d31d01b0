"""Sparse voxel tensors: integer voxel coordinates with per-voxel features.

A `SparseVoxelTensor` holds one fragment or scene: there is no batch column. Batching
several scenes means either running them one after another or offsetting their
coordinates far apart in one grid.

Coordinates are integer voxel indices in the tensor's own grid. `stride` says how many
finest-level voxels one voxel spans along each axis (1 at the finest level, 2, 4, ... after
each down-sampling), so voxel `c` at stride `s` covers the finest-level voxels
`s * c ... s * c + s - 1`. Every coordinate must lie in `[-COORD_LIMIT, COORD_LIMIT)`,
i.e. `|c| < 2**20` (negative coordinates are fine); this lets a coordinate triple be packed
into one non-negative int64 key (21 bits per axis) that sorts like `(x, y, z)`.

Coordinates are looked up by binary search (`torch.searchsorted`) in the keys sorted once
per coordinate set. The sorted keys, and every kernel map built on a coordinate set, live
in a `CoordinateCache` shared by all tensors with those coordinates, see
`SparseVoxelTensor.replace_feats`.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

COORD_BITS = 21
COORD_LIMIT = 1 << (COORD_BITS - 1)  # coordinates lie in [-COORD_LIMIT, COORD_LIMIT)
_COORD_MASK = (1 << COORD_BITS) - 1

__all__ = [
    "COORD_LIMIT",
    "CoordinateCache",
    "KernelMap",
    "KeyTable",
    "SparseVoxelTensor",
    "decode_keys",
    "encode_coords",
    "find_keys",
    "sparse_from_points",
    "unique_coords",
]


def _check_coords(coords: Tensor, name: str = "coords") -> Tensor:
    if not isinstance(coords, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(coords).__name__}")
    if coords.ndim != 2 or coords.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {tuple(coords.shape)}")
    if coords.dtype.is_floating_point or coords.dtype.is_complex or coords.dtype == torch.bool:
        raise TypeError(f"{name} must have an integer dtype, got {coords.dtype}")
    coords = coords.to(torch.int64)
    if coords.numel() > 0:
        lo, hi = int(coords.min()), int(coords.max())
        if lo < -COORD_LIMIT or hi >= COORD_LIMIT:
            raise ValueError(
                f"{name} must lie in [-{COORD_LIMIT}, {COORD_LIMIT}), got values in [{lo}, {hi}]"
            )
    return coords.contiguous()


def encode_coords(coords: Tensor) -> Tensor:
    """Pack voxel coordinates into sortable int64 keys.

    Args:
        coords: (N, 3) int64, voxel indices, each in [-COORD_LIMIT, COORD_LIMIT). Not checked
            here; out-of-range values give wrong keys.

    Returns:
        (N,) int64 keys, non-negative, ordered like the coordinates lexicographically.
    """
    c = coords + COORD_LIMIT
    return (c[:, 0] << (2 * COORD_BITS)) | (c[:, 1] << COORD_BITS) | c[:, 2]


def decode_keys(keys: Tensor) -> Tensor:
    """Inverse of `encode_coords`.

    Args:
        keys: (N,) int64, keys made by `encode_coords`.

    Returns:
        (N, 3) int64 voxel indices.
    """
    c = torch.stack(
        [keys >> (2 * COORD_BITS), (keys >> COORD_BITS) & _COORD_MASK, keys & _COORD_MASK], dim=1
    )
    return c - COORD_LIMIT


def find_keys(sorted_keys: Tensor, query: Tensor) -> Tensor:
    """Position of each query in a sorted key array (a binary search each).

    Args:
        sorted_keys: (S,) int64, increasing. query: (M,) int64.
    Returns:
        (M,) int64 index into `sorted_keys`, -1 where the query is absent.
    """
    n = sorted_keys.numel()
    if n == 0 or query.numel() == 0:
        return torch.full(query.shape, -1, dtype=torch.int64, device=query.device)
    pos = torch.searchsorted(sorted_keys, query).clamp_(max=n - 1)
    return torch.where(sorted_keys[pos] == query, pos, -1)


class KeyTable:
    """Where voxels sit in a sorted key array, for many lookups against the same keys.

    Where the keys' bounding box holds few cells per key (a room's or a fragment's voxels:
    a few to a few tens), a dense table over the box (and `pad` cells around it) answers
    each lookup with one gather, and the neighbours of voxels inside the box
    (`find_shifted`) with one add and one gather per offset; elsewhere a binary search
    (`find_keys`). The answers are the same. Measured 2026-12-25 (AMD EPYC, 1 thread; a
    4 x 4 x 3 m room's shell of 86 k voxels): one offset of every voxel 4.1 ms by binary
    search, 1.7 ms by `find_coords`, and the table built in 3-5 ms.

    Args:
        sorted_keys: (S,) int64 increasing keys (`encode_coords`).
        pad: cells of table around the box (the reach of `find_shifted`'s fast path).
        max_cells_per_key, max_cells: the largest table, in cells per key and in all (it
            is int32, 4 bytes a cell).
    """

    def __init__(self, sorted_keys: Tensor, pad: int = 1, max_cells_per_key: int = 64,
                 max_cells: int = 1 << 24) -> None:
        self.keys = sorted_keys
        self.pad = int(pad)
        self._table: Tensor | None = None
        n = sorted_keys.numel()
        if n == 0:
            return
        coords = decode_keys(sorted_keys)
        self._lo = coords.min(0).values - self.pad
        self._ext = coords.max(0).values + self.pad - self._lo + 1
        cells = int(torch.prod(self._ext))
        if cells > max_cells or cells > max_cells_per_key * n:
            return
        table = torch.full((cells,), -1, dtype=torch.int32, device=sorted_keys.device)
        table[self._linear(coords - self._lo)] = torch.arange(
            n, dtype=torch.int32, device=sorted_keys.device)
        self._table = table

    def _linear(self, rel: Tensor) -> Tensor:
        return (rel[..., 0] * self._ext[1] + rel[..., 1]) * self._ext[2] + rel[..., 2]

    def find_coords(self, coords: Tensor) -> Tensor:
        """(M, 3) int64 voxels -> (M,) int64 index into the sorted keys, -1 where absent
        (any values: those outside the keys' box are absent)."""
        if self._table is None:
            inside = _in_range(coords)
            return torch.where(inside, find_keys(self.keys, torch.where(
                inside, encode_coords(coords), -1)), -1)
        rel = coords - self._lo
        inside = ((rel >= 0) & (rel < self._ext)).all(dim=1)
        pos = self._table[torch.where(inside, self._linear(rel), 0)].long()
        return torch.where(inside, pos, -1)

    def find_shifted(self, coords: Tensor, offsets: Tensor) -> Tensor:
        """(K, M) int64 index of `coords[m] + offsets[k]` into the sorted keys, -1 where
        absent.

        Args:
            coords: (M, 3) int64 voxels (any values).
            offsets: (K, 3) int64 shifts.
        """
        offsets = offsets.to(coords.device, torch.int64)
        if self._table is None or offsets.numel() == 0 or int(offsets.abs().max()) > self.pad:
            return torch.stack([self.find_coords(coords + o) for o in offsets]) \
                if offsets.shape[0] else torch.zeros((0, coords.shape[0]), dtype=torch.int64)
        rel = coords - self._lo
        # A voxel inside the box stays inside the table within `pad` of it: no bounds
        # test per offset.
        inside = ((rel >= self.pad) & (rel < self._ext - self.pad)).all(dim=1)
        base = torch.where(inside, self._linear(rel), 0)
        out = self._table[base[None, :] + self._linear(offsets)[:, None]].long()
        if not bool(inside.all()):
            out[:, ~inside] = torch.stack([self.find_coords(coords[~inside] + o)
                                           for o in offsets])
        return out


def _in_range(coords: Tensor) -> Tensor:
    return ((coords >= -COORD_LIMIT) & (coords < COORD_LIMIT)).all(dim=1)


class KernelMap:
    """Which input voxel feeds which output voxel through which kernel offset.

    For kernel offset `k` the pairs `(in_idx[k], out_idx[k])` say that input row
    `in_idx[k][j]` contributes to output row `out_idx[k][j]` through weight `k`. Within one
    offset both index lists hold no repeats (every map built here is injective per offset),
    so accumulating one offset at a time has no write collisions and is deterministic.

    The same map can be held as a neighbour table `neighbors: (num_out, K) int64`, the input
    row of each output and offset or -1; either form is built from the other on demand.

    Attributes:
        num_in: number of input voxels.
        num_out: number of output voxels.
        kernel_volume: K, the number of offsets.
    """

    def __init__(
        self,
        num_in: int,
        num_out: int,
        kernel_volume: int,
        *,
        neighbors: Tensor | None = None,
        pairs: Sequence[tuple[Tensor, Tensor]] | None = None,
    ) -> None:
        if (neighbors is None) == (pairs is None):
            raise ValueError("give exactly one of neighbors and pairs")
        if neighbors is not None and tuple(neighbors.shape) != (num_out, kernel_volume):
            raise ValueError(
                f"neighbors must have shape ({num_out}, {kernel_volume}), "
                f"got {tuple(neighbors.shape)}"
            )
        if pairs is not None and len(pairs) != kernel_volume:
            raise ValueError(f"pairs must hold {kernel_volume} entries, got {len(pairs)}")
        self.num_in = int(num_in)
        self.num_out = int(num_out)
        self.kernel_volume = int(kernel_volume)
        self._neighbors = neighbors
        self._pairs = None if pairs is None else tuple(pairs)
        self._transposed: KernelMap | None = None
        self._transpose_of: weakref.ref[KernelMap] | None = None
        self._padded: Tensor | None = None

    @property
    def neighbors(self) -> Tensor:
        """(num_out, K) int64: input row per output row and offset, -1 where none."""
        if self._neighbors is None:
            assert self._pairs is not None
            device = self._pairs[0][0].device if self._pairs else torch.device("cpu")
            nbr = torch.full(
                (self.num_out, self.kernel_volume), -1, dtype=torch.int64, device=device
            )
            for k, (i_in, i_out) in enumerate(self._pairs):
                nbr[i_out, k] = i_in
            self._neighbors = nbr
        return self._neighbors

    @property
    def padded_neighbors(self) -> Tensor:
        """(num_out, K) int64: `neighbors` with -1 replaced by num_in (a zero padding row)."""
        if self._padded is None:
            nbr = self.neighbors
            self._padded = torch.where(nbr < 0, self.num_in, nbr)
        return self._padded

    @property
    def pairs(self) -> tuple[tuple[Tensor, Tensor], ...]:
        """Per offset k, `(in_idx, out_idx)`: two (P_k,) int64 tensors of row indices."""
        if self._pairs is None:
            assert self._neighbors is not None
            pairs = []
            for k in range(self.kernel_volume):
                col = self._neighbors[:, k]
                out_idx = torch.nonzero(col >= 0).squeeze(1)
                pairs.append((col[out_idx], out_idx))
            self._pairs = tuple(pairs)
        return self._pairs

    @property
    def num_pairs(self) -> int:
        """Total number of (input, output, offset) contributions."""
        if self._pairs is not None:
            return sum(int(p[0].numel()) for p in self._pairs)
        assert self._neighbors is not None
        return int((self._neighbors >= 0).sum())

    def transpose(self) -> KernelMap:
        """The same contributions with inputs and outputs swapped (cached)."""
        if self._transposed is None and self._transpose_of is not None:
            original = self._transpose_of()
            if original is not None:
                return original
        if self._transposed is None:
            t = KernelMap(
                self.num_out,
                self.num_in,
                self.kernel_volume,
                pairs=[(o, i) for i, o in self.pairs],
            )
            # Weak back to this map: two maps holding each other would be a reference
            # cycle, freed only by Python's cycle collector, which runs rarely once a
            # process holds many objects; a fragment's maps (~20 MB) then pile up by
            # hundreds of MB between its runs.
            t._transpose_of = weakref.ref(self)
            self._transposed = t
        return self._transposed


class CoordinateCache:
    """One set of unique voxel coordinates, its sorted keys and the kernel maps built on it.

    Shared by every `SparseVoxelTensor` with these coordinates (see
    `SparseVoxelTensor.replace_feats`), so that layers on the same coordinates build each
    kernel map once. Treat it as immutable apart from the caches it fills.

    Attributes:
        coords: (N, 3) int64, unique voxel indices.
        stride: how many finest-level voxels one voxel spans per axis.
        num_builds: how many kernel maps (of any kind) were computed on this object; for
            tests and profiling.
        maps: the cached maps, keyed by a tuple naming the op and its parameters.
    """

    def __init__(
        self,
        coords: Tensor,
        stride: int = 1,
        *,
        _sorted_keys: Tensor | None = None,
    ) -> None:
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive int, got {stride!r}")
        if _sorted_keys is None:
            coords = _check_coords(coords)
            keys = encode_coords(coords)
            sorted_keys, perm = torch.sort(keys)
            if sorted_keys.numel() > 1:
                dup = sorted_keys[1:] == sorted_keys[:-1]
                if bool(dup.any()):
                    first = int(torch.nonzero(dup)[0, 0])
                    c = decode_keys(sorted_keys[first : first + 1])[0].tolist()
                    n_dup = int(dup.sum())
                    raise ValueError(
                        f"coords hold {n_dup} duplicate voxel(s), e.g. {c}; use "
                        "unique_coords or sparse_from_points to merge duplicates first"
                    )
        else:
            # Trusted path for coordinates that come out of a sort + unique already.
            sorted_keys = _sorted_keys
            perm = torch.arange(coords.shape[0], device=coords.device)
        self.coords = coords
        self.stride = stride
        self.num_builds = 0
        self.maps: dict[tuple[Any, ...], Any] = {}
        self._sorted_keys = sorted_keys
        self._perm = perm

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @property
    def device(self) -> torch.device:
        return self.coords.device

    def lookup(self, query: Tensor) -> Tensor:
        """Row index of each query coordinate, -1 where absent.

        Args:
            query: (M, 3) integer voxel indices, any values (out-of-range ones are absent).

        Returns:
            (M,) int64 row indices into `coords`, or -1.
        """
        if not isinstance(query, Tensor) or query.ndim != 2 or query.shape[1] != 3:
            shape = tuple(query.shape) if isinstance(query, Tensor) else type(query).__name__
            raise ValueError(f"query must be a (M, 3) tensor, got {shape}")
        if query.dtype.is_floating_point or query.dtype.is_complex or query.dtype == torch.bool:
            raise TypeError(f"query must have an integer dtype, got {query.dtype}")
        query = query.to(device=self.device, dtype=torch.int64)
        out = torch.full((query.shape[0],), -1, dtype=torch.int64, device=self.device)
        n = self._sorted_keys.numel()
        if n == 0 or query.shape[0] == 0:
            return out
        # Out-of-range queries would wrap into a neighbouring bit field and alias a real key;
        # key -1 matches nothing.
        keys = torch.where(_in_range(query), encode_coords(query), -1)
        pos = torch.searchsorted(self._sorted_keys, keys).clamp_(max=n - 1)
        found = self._sorted_keys[pos] == keys
        return torch.where(found, self._perm[pos], out)

    def lookup_offsets(self, offsets: Tensor) -> Tensor:
        """Row index of `coords[i] + offsets[k]` for every voxel i and offset k, -1 where absent.

        Faster than `lookup` on the shifted coordinates: every offset of every voxel is
        one gather from a `KeyTable` of the coordinates (a binary search where their box
        is too sparse for a table).

        Args:
            offsets: (K, 3) integer offsets.

        Returns:
            (N, K) int64 row indices into `coords`, or -1.
        """
        offsets = _check_coords(offsets, "offsets").to(self.device)
        n, k = len(self), offsets.shape[0]
        out = torch.full((n, k), -1, dtype=torch.int64, device=self.device)
        if n == 0 or k == 0:
            return out
        table = KeyTable(self._sorted_keys, pad=int(offsets.abs().max()))
        pos = table.find_shifted(self.coords[self._perm], offsets)  # (K, N), sorted order
        out[self._perm] = torch.where(pos >= 0, self._perm[pos.clamp_min(0)], -1).t()
        return out

    def cached(self, key: tuple[Any, ...], build: Callable[[], Any]) -> Any:
        """Return `maps[key]`, calling `build()` (and counting it) the first time."""
        if key not in self.maps:
            self.maps[key] = build()
            self.num_builds += 1
        return self.maps[key]


class SparseVoxelTensor:
    """Features on a sparse set of voxels of one fragment/scene (no batch column).

    Args:
        coords: (N, 3) integer voxel indices in this tensor's grid (converted to int64), unique,
            each in [-COORD_LIMIT, COORD_LIMIT) = [-2**20, 2**20).
        feats: (N, C) floating point, one feature row per voxel, same device as `coords`.
        stride: finest-level voxels spanned by one voxel per axis (1, 2, 4, ...); used in
            messages and cache keys, not in the arithmetic.

    Raises:
        ValueError: bad shapes, duplicate or out-of-range coordinates, device mismatch.
        TypeError: non-integer coordinates or non-floating features.

    The tensor is immutable; `replace_feats` makes a new one on the same `CoordinateCache`.
    N = 0 is valid.
    """

    __slots__ = ("_cache", "_feats")

    def __init__(self, coords: Tensor, feats: Tensor, stride: int = 1) -> None:
        cache = CoordinateCache(coords, stride)
        self._init(cache, feats)

    def _init(self, cache: CoordinateCache, feats: Tensor) -> None:
        if not isinstance(feats, Tensor):
            raise TypeError(f"feats must be a torch.Tensor, got {type(feats).__name__}")
        if feats.ndim != 2:
            raise ValueError(f"feats must have shape (N, C), got {tuple(feats.shape)}")
        if not feats.dtype.is_floating_point:
            raise TypeError(f"feats must have a floating point dtype, got {feats.dtype}")
        if feats.shape[0] != len(cache):
            raise ValueError(
                f"feats has {feats.shape[0]} rows but coords has {len(cache)}"
            )
        if feats.device != cache.device:
            raise ValueError(f"feats is on {feats.device} but coords on {cache.device}")
        self._cache = cache
        self._feats = feats

    @classmethod
    def from_cache(cls, cache: CoordinateCache, feats: Tensor) -> SparseVoxelTensor:
        """A tensor on an existing coordinate set.

        Args:
            cache: the coordinate set (shared, not copied).
            feats: (len(cache), C) floating point.
        """
        if not isinstance(cache, CoordinateCache):
            raise TypeError(f"cache must be a CoordinateCache, got {type(cache).__name__}")
        x = cls.__new__(cls)
        x._init(cache, feats)
        return x

    @property
    def coords(self) -> Tensor:
        """(N, 3) int64 voxel indices."""
        return self._cache.coords

    @property
    def feats(self) -> Tensor:
        """(N, C) floating point features."""
        return self._feats

    @property
    def stride(self) -> int:
        return self._cache.stride

    @property
    def cache(self) -> CoordinateCache:
        return self._cache

    @property
    def num_voxels(self) -> int:
        return len(self._cache)

    @property
    def num_channels(self) -> int:
        return int(self._feats.shape[1])

    @property
    def device(self) -> torch.device:
        return self._feats.device

    @property
    def dtype(self) -> torch.dtype:
        return self._feats.dtype

    def __len__(self) -> int:
        return len(self._cache)

    def __repr__(self) -> str:
        return (
            f"SparseVoxelTensor(num_voxels={self.num_voxels}, channels={self.num_channels}, "
            f"stride={self.stride}, dtype={self.dtype}, device={self.device})"
        )

    def replace_feats(self, feats: Tensor) -> SparseVoxelTensor:
        """Same coordinates and the same cache object, new features.

        Args:
            feats: (N, C') floating point, any C'.
        """
        return SparseVoxelTensor.from_cache(self._cache, feats)

    def apply_feats(self, fn: Callable[[Tensor], Tensor]) -> SparseVoxelTensor:
        """`replace_feats(fn(feats))`, e.g. with a BatchNorm1d or ReLU module."""
        return self.replace_feats(fn(self._feats))

    def lookup(self, query: Tensor) -> Tensor:
        """Row index of each (M, 3) integer query coordinate, -1 where absent; (M,) int64."""
        return self._cache.lookup(query)

    def to_dense(
        self, spatial_shape: Sequence[int], origin: Sequence[int] | Tensor | None = None
    ) -> Tensor:
        """Scatter into a dense channels-first grid (zeros where no voxel), for tests/debugging.

        Args:
            spatial_shape: (X, Y, Z) grid size.
            origin: voxel index of dense cell (0, 0, 0); default (0, 0, 0). Shift negative
                coordinates into the grid with it.

        Returns:
            (C, X, Y, Z) tensor, dtype and device of `feats`.

        Raises:
            ValueError: a voxel falls outside the grid.
        """
        shape = _check_shape(spatial_shape)
        local = self.coords - _origin_tensor(origin, self.coords.device)
        if local.numel() > 0:
            hi = torch.tensor(shape, device=local.device)
            if bool(((local < 0) | (local >= hi)).any()):
                raise ValueError(
                    f"voxels fall outside the dense grid of shape {shape}: local coordinates "
                    f"span {local.min(0).values.tolist()} to {local.max(0).values.tolist()}"
                )
        dense = self._feats.new_zeros((*shape, self.num_channels))
        dense[local[:, 0], local[:, 1], local[:, 2]] = self._feats
        return dense.permute(3, 0, 1, 2)

    @classmethod
    def from_dense(
        cls,
        dense: Tensor,
        mask: Tensor,
        origin: Sequence[int] | Tensor | None = None,
        stride: int = 1,
    ) -> SparseVoxelTensor:
        """The voxels of a dense channels-first grid where `mask` is set.

        Args:
            dense: (C, X, Y, Z) floating point.
            mask: (X, Y, Z) bool, which cells become voxels.
            origin: voxel index of dense cell (0, 0, 0); default (0, 0, 0).
            stride: stride of the result.

        Returns:
            A tensor with coords `nonzero(mask) + origin` (in x, y, z lexicographic order).
        """
        if not isinstance(dense, Tensor) or dense.ndim != 4:
            raise ValueError("dense must be a (C, X, Y, Z) tensor")
        if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
            raise TypeError("mask must be a bool tensor")
        if tuple(mask.shape) != tuple(dense.shape[1:]):
            raise ValueError(
                f"mask shape {tuple(mask.shape)} != dense spatial shape {tuple(dense.shape[1:])}"
            )
        local = torch.nonzero(mask)
        feats = dense.permute(1, 2, 3, 0)[mask]
        coords = local + _origin_tensor(origin, local.device)
        return cls(coords, feats, stride)


def _check_shape(spatial_shape: Sequence[int]) -> tuple[int, int, int]:
    shape = tuple(int(s) for s in spatial_shape)
    if len(shape) != 3 or min(shape) < 0:
        raise ValueError(f"spatial_shape must be 3 non-negative ints, got {spatial_shape!r}")
    return shape  # type: ignore[return-value]


def _origin_tensor(origin: Sequence[int] | Tensor | None, device: torch.device) -> Tensor:
    if origin is None:
        return torch.zeros(3, dtype=torch.int64, device=device)
    o = torch.as_tensor(origin, device=device)
    if o.shape != (3,) or o.dtype.is_floating_point:
        raise ValueError(f"origin must be 3 ints, got {origin!r}")
    return o.to(torch.int64)


def unique_coords(
    coords: Tensor, feats: Tensor, reduce: str = "mean"
) -> tuple[Tensor, Tensor]:
    """Merge rows with equal coordinates.

    Args:
        coords: (N, 3) integer voxel indices, repeats allowed, in [-2**20, 2**20).
        feats: (N, C) floating point.
        reduce: "mean" or "sum" of the features of equal coordinates.

    Returns:
        `(coords_u, feats_u)`: (U, 3) int64 unique coordinates in (x, y, z) lexicographic order
        and (U, C) merged features, dtype of `feats`. Deterministic.
    """
    coords = _check_coords(coords)
    if not isinstance(feats, Tensor) or feats.ndim != 2 or feats.shape[0] != coords.shape[0]:
        raise ValueError("feats must be a (N, C) tensor with one row per coordinate")
    if not feats.dtype.is_floating_point:
        raise TypeError(f"feats must have a floating point dtype, got {feats.dtype}")
    if reduce not in ("mean", "sum"):
        raise ValueError(f"reduce must be 'mean' or 'sum', got {reduce!r}")
    keys, inverse = torch.unique(encode_coords(coords), sorted=True, return_inverse=True)
    acc_dtype = torch.float32 if feats.dtype in (torch.float16, torch.bfloat16) else feats.dtype
    out = feats.new_zeros((keys.numel(), feats.shape[1]), dtype=acc_dtype)
    out.index_add_(0, inverse, feats.to(acc_dtype))
    if reduce == "mean":
        counts = torch.bincount(inverse, minlength=keys.numel()).clamp_(min=1)
        out = out / counts[:, None].to(acc_dtype)
    return decode_keys(keys), out.to(feats.dtype)


def sparse_from_points(
    points: Tensor,
    feats: Tensor,
    voxel_size: float,
    origin: Sequence[float] | Tensor | None = None,
    reduce: str = "mean",
    stride: int = 1,
) -> SparseVoxelTensor:
    """Voxelise a point cloud, merging points that fall in the same voxel.

    Args:
        points: (P, 3) floating point positions.
        feats: (P, C) floating point per-point features.
        voxel_size: edge length of a voxel, > 0.
        origin: (3,) position of the corner of voxel (0, 0, 0); default the world origin.
        reduce: "mean" or "sum".
        stride: stride of the result.

    Returns:
        A tensor with coords `floor((points - origin) / voxel_size)`.
    """
    if not isinstance(points, Tensor) or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError("points must be a (P, 3) tensor")
    if not points.dtype.is_floating_point:
        raise TypeError(f"points must have a floating point dtype, got {points.dtype}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    o = torch.zeros(3) if origin is None else torch.as_tensor(origin, dtype=points.dtype)
    coords = torch.floor((points - o.to(points)) / voxel_size).to(torch.int64)
    coords_u, feats_u = unique_coords(coords, feats, reduce)
    return SparseVoxelTensor(coords_u, feats_u, stride)
