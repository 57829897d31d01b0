"""The scene state's lookups and merges: a level's hidden state at the current voxels and
the state with them written back, by binary search over keys in `encode_coords` order."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from eprecon.geometry.sparse import encode_coords
from eprecon.model.types import SparseState


@dataclass(frozen=True)
class IndexedState:
    """A level's scene state in key order, ready for lookups and merges.

    Attributes:
        keys: (S,) int64 `encode_coords` keys, strictly increasing.
        coords: (S, 3) int64 global voxels in key order.
        feats: (S, C) float features in key order.
    """

    keys: Tensor
    coords: Tensor
    feats: Tensor

    @classmethod
    def of(cls, state: SparseState) -> IndexedState:
        """Index `state`: one pass to encode its keys; sorted once only if it is not in key
        order already (every state `update_state` writes is)."""
        keys = encode_coords(state.coords)
        if keys.numel() > 1 and not bool((keys[1:] > keys[:-1]).all()):
            keys, perm = torch.sort(keys)
            return cls(keys, state.coords[perm], state.feats[perm])
        return cls(keys, state.coords, state.feats)

    def find(self, query: Tensor) -> Tensor:
        """(M,) int64 row of each (M,) query key, -1 where absent."""
        n = self.keys.numel()
        if n == 0 or query.numel() == 0:
            return torch.full_like(query, -1)
        pos = torch.searchsorted(self.keys, query).clamp_(max=n - 1)
        return torch.where(self.keys[pos] == query, pos, -1)

    def gather(self, coords: Tensor) -> tuple[Tensor, Tensor]:
        """Features at (N, 3) int64 global voxels: (N, C), zeros where absent; found (N,)."""
        row = self.find(encode_coords(coords))
        found = row >= 0
        if self.keys.numel() == 0:
            return self.feats.new_zeros((coords.shape[0], self.feats.shape[1])), found
        out = self.feats[row.clamp(min=0)]
        return torch.where(found.unsqueeze(1), out, torch.zeros_like(out)), found

    def merge(self, coords: Tensor, feats: Tensor) -> SparseState:
        """The state with (N, 3) unique global `coords` set to (N, C) `feats` (inserted or
        replaced), in key order; feats in `feats`' dtype, autograd history kept.

        One gather of the old rows and one scatter of the new, no sort of the state: a new
        key lands after the old keys below it and the new keys before it; every other
        output row takes the old row its index minus the insertions so far points at.
        """
        if coords.shape[0] == 0:
            return SparseState(self.coords, self.feats)
        new_keys, order = torch.sort(encode_coords(coords))
        new_coords, new_feats = coords[order], feats[order]
        s = self.keys.numel()
        if s == 0:
            return SparseState(new_coords, new_feats)
        pos = torch.searchsorted(self.keys, new_keys)  # old keys below each new key
        inserted = self.keys[pos.clamp(max=s - 1)] != new_keys
        ins = inserted.long()
        place_new = pos + torch.cumsum(ins, 0) - ins
        total = s + int(ins.sum())
        slot_inserted = torch.zeros(total, dtype=torch.long, device=pos.device)
        slot_inserted[place_new[inserted]] = 1
        src = (torch.arange(total, device=pos.device) - torch.cumsum(slot_inserted, 0))
        src = src.clamp_(0, s - 1)  # inserted slots get overwritten below
        out_feats = self.feats.index_select(0, src).to(new_feats.dtype)
        out_coords = self.coords.index_select(0, src)
        out_feats.index_copy_(0, place_new, new_feats)
        out_coords.index_copy_(0, place_new, new_coords)
        return SparseState(out_coords, out_feats)


def gather_state(state: SparseState, coords: Tensor) -> tuple[Tensor, Tensor]:
    """The state's features at given global voxels.

    Args:
        state: a level's scene state (global coords, unique).
        coords: (N, 3) int64 global voxels.
    Returns:
        feats: (N, C) the state's features, zeros where the state has no such voxel.
        found: (N,) bool.
    """
    return IndexedState.of(state).gather(coords)


def update_state(state: SparseState, coords: Tensor, feats: Tensor) -> SparseState:
    """The state with the features of `coords` inserted or replaced, all others kept.

    Args:
        state: a level's scene state (global coords, unique).
        coords: (N, 3) int64 global voxels, unique.
        feats: (N, C) float new features (autograd history kept).
    Returns:
        A new state (`state` itself when N = 0), coords unique and in `encode_coords` key
        order; feats in `feats`' dtype. Linear in the state's size plus binary searches for
        the N voxels; no sort of the state, no pairwise comparisons.
    """
    if coords.shape[0] == 0:
        return state
    return IndexedState.of(state).merge(coords, feats)
