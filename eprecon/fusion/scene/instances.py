"""Instance fusion: a fragment's local instances matched to the scene's by same-class IoU
(merge or new), and the instance table updated."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from eprecon.fusion.scene.keys import _cell_keys, _distinct_cell_ids
from eprecon.fusion.scene.state import InstanceMerges, InstanceTable, SceneState


@dataclass(frozen=True)
class _Match:
    lut: Tensor  # (I + 1,) int64 local id -> global id (0 -> 0)
    merges: InstanceMerges
    sizes: Tensor  # (M,) int64 occupied fine voxels of each merged-or-new local instance
    scores: Tensor  # (M,) float32 their scores
    labels: Tensor  # (M,) int64 their labels
    next_id: int
    lookups: int
    candidate_pairs: int


def _match_instances(state: SceneState, keys: Tensor, local: Tensor, labels: Tensor,
                     scores: Tensor) -> _Match:
    """Global ids for the fragment's local instances (merge or new), from the old scene.

    keys (N,) sorted occupied voxel keys, local (N,) their local instance ids.
    """
    cfg = state.config
    lut = torch.zeros(labels.numel() + 1, dtype=torch.int64)
    sel = local > 0
    if not bool(sel.any()):
        return _Match(lut, InstanceMerges.empty(), lut[:0], scores[:0], lut[:0],
                      state.next_instance_id, 0, 0)
    a, vk = local[sel], keys[sel]
    present, sizes = torch.unique(a, return_counts=True)  # (M,) local ids with voxels
    # Unique (local id, cell) pairs: A's cells.
    cell_keys, cell_inv = torch.unique(_cell_keys(vk, cfg.iou_factor), return_inverse=True)
    u = cell_keys.numel()
    pair = torch.unique(a * u + cell_inv)
    pa, pc = torch.div(pair, u, rounding_mode="floor"), cell_keys[pair % u]
    size_a = torch.bincount(pa, minlength=lut.numel())  # |A| in cells, per local id
    # The scene instances in each of A's cells (each counted once per cell).
    ids = _distinct_cell_ids(state.keys, state.instance, pc, cfg.iou_factor)  # (P, f^3)
    lookups = int(ids.numel())
    hit = ids > 0
    p_a = pa[:, None].expand_as(ids)[hit]
    span = state.next_instance_id  # every scene id is < next_instance_id
    cand, inter = torch.unique(p_a * span + ids[hit], return_counts=True)
    cand_a, cand_g = torch.div(cand, span, rounding_mode="floor"), cand % span
    rows = state.instances.rows(cand_g)
    if bool((rows < 0).any()):
        raise ValueError("scene voxels carry an instance id missing from its table")
    size_b = state.instances.cells[rows]
    inter = inter.to(torch.float64)
    iou = inter / (size_a[cand_a].to(torch.float64) + size_b.to(torch.float64) - inter)
    same = state.instances.labels[rows] == labels[cand_a - 1]
    passes = iou > cfg.merge_iou
    if cfg.merge_containment is not None:
        passes = passes | (inter / size_a[cand_a].to(torch.float64) >= cfg.merge_containment)
    iou_same = torch.where(same & passes, iou, -1.0)
    # Best same-class candidate per local id (ties: the smaller global id).
    best = torch.full((lut.numel(),), -1.0, dtype=torch.float64)
    best = best.scatter_reduce(0, cand_a, iou_same, reduce="amax")
    is_best = same & (iou_same == best[cand_a])
    big = torch.iinfo(torch.int64).max
    best_g = torch.full((lut.numel(),), big, dtype=torch.int64)
    best_g = best_g.scatter_reduce(0, cand_a, torch.where(is_best, cand_g, big), reduce="amin")

    best_p, best_gp = best[present], best_g[present]
    merged = best_p >= 0.0  # some same-class candidate passed
    if cfg.merge_containment is not None:
        # Report the best same-class IoU even where no candidate passed (diagnostics).
        any_best = torch.full((lut.numel(),), -1.0, dtype=torch.float64).scatter_reduce(
            0, cand_a, torch.where(same, iou, -1.0), reduce="amax")
        best_p = torch.where(merged, best_p, any_best[present])
    n_new = int((~merged).sum())
    next_id = state.next_instance_id + n_new
    glob = best_gp.clone()
    glob[~merged] = torch.arange(state.next_instance_id, next_id, dtype=torch.int64)
    lut[present] = glob
    merges = InstanceMerges(present, glob, merged, best_p.clamp(min=0.0))
    return _Match(lut, merges, sizes, scores[present - 1], labels[present - 1], next_id,
                  lookups, int(cand.numel()))


def _update_table(table: InstanceTable, match: _Match, fragment_index: int,
                  vox_delta: tuple[Tensor, Tensor], cell_delta: tuple[Tensor, Tensor]
                  ) -> tuple[InstanceTable, Tensor]:
    m = match.merges
    scores, first, last = table.scores, table.first_fragment, table.last_fragment
    if bool(m.merged.any()):
        # Voxel-weighted running mean of the scores of everything merged so far.
        rows = table.rows(m.global_ids[m.merged])
        n = match.sizes[m.merged].to(torch.float64)
        s = match.scores[m.merged].to(torch.float64)
        add_n = torch.zeros(len(table), dtype=torch.float64).index_add(0, rows, n)
        add_sn = torch.zeros(len(table), dtype=torch.float64).index_add(0, rows, s * n)
        old_n = table.voxels.to(torch.float64)
        mean = (scores.double() * old_n + add_sn) / (old_n + add_n).clamp(min=1.0)
        scores = torch.where(add_n > 0, mean, scores.double()).float()
        touched = add_n > 0
        fi = torch.full_like(first, fragment_index)
        first = torch.where(touched, torch.minimum(first, fi), first)
        last = torch.where(touched, torch.maximum(last, fi), last)
    new = ~m.merged
    k = int(new.sum())
    zeros = torch.zeros(k, dtype=torch.int64)
    fi = torch.full((k,), fragment_index, dtype=torch.int64)
    table = InstanceTable(
        torch.cat([table.ids, m.global_ids[new]]), torch.cat([table.labels, match.labels[new]]),
        torch.cat([scores, match.scores[new]]), torch.cat([table.voxels, zeros]),
        torch.cat([table.cells, zeros]), torch.cat([first, fi]), torch.cat([last, fi]))
    voxels = _add_counts(table, table.voxels, vox_delta)
    cells = _add_counts(table, table.cells, cell_delta)
    if bool((voxels < 0).any()) or bool((cells < 0).any()):
        raise ValueError("instance counts went negative: the scene and its table disagree")
    table = InstanceTable(table.ids, table.labels, table.scores, voxels, cells,
                          table.first_fragment, table.last_fragment)
    gone = voxels == 0
    return table._select(~gone), table.ids[gone]


def _add_counts(table: InstanceTable, col: Tensor, delta: tuple[Tensor, Tensor]) -> Tensor:
    ids, d = delta
    rows = table.rows(ids)
    if bool((rows < 0).any()):
        raise ValueError("instance count change for an id missing from the table")
    return col.index_add(0, rows, d)
