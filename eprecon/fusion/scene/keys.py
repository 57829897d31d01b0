"""Operations on columns over sorted voxel keys: lookups, IoU cells, mesh blocks, id count
changes and the splice that writes a fuse's changes in one pass."""

from __future__ import annotations

import torch
from torch import Tensor

from eprecon.geometry.sparse import decode_keys, encode_coords, find_keys


def block_of_keys(keys: Tensor, block_voxels: int) -> Tensor:
    """The mesh blocks a change of these voxels can affect.

    A voxel v is a corner of the marching cubes with minimum voxel v - {0, 1}^3, and a
    vertex's label comes from the corners of its cube or, for a vertex on a cube face, of
    the cube beside it (the 8 voxels around it, see `transfer_voxel_attributes`): so every
    block holding a cube with minimum voxel in v + [-2, 1]^3 may change. B >= 4 makes that
    range touch at most 2 blocks per axis, so its two ends name them all.

    Args:
        keys: (C,) int64 voxel keys.
        block_voxels: B, the block edge in voxels.
    Returns:
        (K, 3) int64 unique block coordinates, in key order.
    """
    if keys.numel() == 0:
        return torch.zeros((0, 3), dtype=torch.int64)
    c = decode_keys(keys)
    ends = torch.tensor([-2, 1], dtype=torch.int64)
    off = torch.stack(torch.meshgrid(ends, ends, ends, indexing="ij"), -1).reshape(-1, 3)
    blocks = torch.div(c[:, None, :] + off[None], block_voxels, rounding_mode="floor")
    return decode_keys(torch.unique(encode_coords(blocks.reshape(-1, 3))))


def _find(keys: Tensor, query: Tensor) -> Tensor:
    """(M,) int64 row of each (M,) query in the sorted (S,) `keys`, -1 where absent."""
    return find_keys(keys, query)


def _gather(col: Tensor, rows: Tensor, fill: float | int) -> Tensor:
    """col[rows] with `fill` where rows == -1 (col may be empty)."""
    if col.numel() == 0:
        return torch.full(rows.shape, fill, dtype=col.dtype)
    return torch.where(rows >= 0, col[rows.clamp(min=0)], torch.tensor(fill, dtype=col.dtype))


def _cell_keys(keys: Tensor, factor: int) -> Tensor:
    """(N,) keys of the IoU cells (`factor` voxels per axis) holding the (N,) voxel keys."""
    if factor == 1:
        return keys
    return encode_coords(torch.div(decode_keys(keys), factor, rounding_mode="floor"))


def _distinct_cell_ids(keys: Tensor, instance: Tensor, cell_keys: Tensor, factor: int
                       ) -> Tensor:
    """The instances in each cell, each once.

    Args:
        keys, instance: (S,) a scene's sorted keys and instance column.
        cell_keys: (P,) int64 cell keys.
        factor: cell edge in voxels.
    Returns:
        (P, factor^3) int64 instance ids of the cell's voxels, with absent voxels, id 0 and
        repeats within a row set to 0.
    """
    if factor == 1:
        return _gather(instance, _find(keys, cell_keys), 0)[:, None]
    r = torch.arange(factor, dtype=torch.int64)
    off = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    children = decode_keys(cell_keys)[:, None, :] * factor + off[None]
    ids = _gather(instance, _find(keys, encode_coords(children.reshape(-1, 3))), 0)
    ids = torch.sort(ids.view(-1, off.shape[0]), dim=1).values
    repeat = torch.zeros_like(ids, dtype=torch.bool)
    repeat[:, 1:] = ids[:, 1:] == ids[:, :-1]
    return torch.where(repeat, 0, ids)


def _id_count_delta(old: Tensor, new: Tensor) -> tuple[Tensor, Tensor]:
    """(ids, delta): for each nonzero id in `old` or `new`, count in new minus count in old."""
    ids = torch.cat([old, new])
    sign = torch.cat([torch.full_like(old, -1), torch.ones_like(new)])
    keep = ids > 0
    uid, inv = torch.unique(ids[keep], return_inverse=True)
    d = torch.zeros(uid.numel(), dtype=torch.int64).index_add(0, inv, sign[keep])
    nz = d != 0
    return uid[nz], d[nz]


def _splice(keys: Tensor, cols: tuple[Tensor, ...], upd_rows: Tensor,
            upd_vals: tuple[Tensor, ...], rm_rows: Tensor, ins_keys: Tensor,
            ins_vals: tuple[Tensor, ...]) -> tuple[Tensor, tuple[Tensor, ...]]:
    """New sorted columns: rows `upd_rows` take `upd_vals`, rows `rm_rows` are dropped, the
    sorted `ins_keys` (absent from `keys`) are inserted with `ins_vals`.

    One binary search per inserted key and one O(S) scatter per column; no sort of the
    scene. An old row's new place is its index minus the removed rows before it plus the
    inserted keys below it; an inserted key's is the kept old keys below it plus its rank.
    """
    s, n = keys.numel(), ins_keys.numel()
    removed = torch.zeros(s, dtype=torch.bool)
    removed[rm_rows] = True
    rm_before = torch.cumsum(removed.long(), 0) - removed.long()  # removed rows < i
    pos = torch.searchsorted(keys, ins_keys)  # old keys below each inserted key
    ins_before = torch.cumsum(torch.bincount(pos, minlength=s + 1), 0)[:s]  # pos <= i
    dest_old = torch.arange(s) - rm_before + ins_before
    rm_excl = torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(removed.long(), 0)])
    dest_new = pos - rm_excl[pos] + torch.arange(n)
    total = s - int(rm_rows.numel()) + n
    # Output slot -> source row, old rows first then inserted ones: one gather per column.
    kept = torch.nonzero(~removed).squeeze(1)
    src = torch.empty(total, dtype=torch.int64)
    src[dest_old[kept]] = kept
    src[dest_new] = s + torch.arange(n)
    out_keys = torch.cat([keys, ins_keys])[src]
    dest_upd = dest_old[upd_rows]
    out = []
    for col, uv, iv in zip(cols, upd_vals, ins_vals):
        o = torch.cat([col, iv.to(col.dtype)])[src]
        o[dest_upd] = uv.to(col.dtype)
        out.append(o)
    return out_keys, tuple(out)
