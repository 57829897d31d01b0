"""`fuse`: one fragment into the scene, voxels and instances."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from eprecon.data.labels import NUM_CLASSES
from eprecon.fusion.scene.config import SceneConfig
from eprecon.fusion.scene.instances import _match_instances, _update_table
from eprecon.fusion.scene.keys import (
    _cell_keys,
    _distinct_cell_ids,
    _find,
    _gather,
    _id_count_delta,
    _splice,
    block_of_keys,
)
from eprecon.fusion.scene.state import FragmentResult, SceneDelta, SceneState
from eprecon.geometry.sparse import COORD_LIMIT, encode_coords
from eprecon.model.types import lattice_offset

# Fragments must keep this many voxels away from the key range's edge, so that cells,
# block windows and their neighbours never wrap into a neighbouring key bit field.
_COORD_MARGIN = 256


def fuse(state: SceneState, fragment: FragmentResult) -> tuple[SceneState, SceneDelta]:
    """Fuse one fragment into the scene.

    Args:
        state: the scene so far (not modified).
        fragment: the fragment's fine level and panoptic labels (not modified).
    Returns:
        The new scene (`state` itself when nothing changes, e.g. an empty fragment) and
        what changed.

    Cost: O(N log S) binary searches for the fragment's N voxels (times `iou_factor`^3 for
    the instance cells), plus one O(S) pass to write the new columns (they are new tensors,
    so the old state stays valid). No structure of size N x S or N x (instances) is built.

    Raises:
        ValueError: the fragment's grid is not on the scene's lattice, duplicate or
            out-of-grid coords, non-finite TSDF, or inconsistent panoptic output.
    """
    cfg = state.config
    frag = _prepare(fragment, cfg)
    if frag.keys.numel() == 0:
        return state, SceneDelta.empty()

    occ = frag.occupied
    o_keys, o_tsdf = frag.keys[occ], frag.tsdf[occ]
    o_sem, o_loc, o_probs = frag.semantic[occ], frag.local[occ], frag.probs[occ]
    o_rows = _find(state.keys, o_keys)
    lookups = int(o_keys.numel())
    if cfg.combine == "replace":
        f_keys = frag.keys[~occ]
        f_rows = _find(state.keys, f_keys)
        lookups += int(f_keys.numel())
        hit = f_rows >= 0
        rm_rows, rm_keys = f_rows[hit], f_keys[hit]
    else:
        rm_rows = rm_keys = torch.zeros(0, dtype=torch.int64)
    if o_keys.numel() == 0 and rm_rows.numel() == 0:
        return state, SceneDelta.empty()

    match = _match_instances(state, o_keys, o_loc, frag.labels, frag.scores)
    lookups += match.lookups
    o_inst = match.lut[o_loc]

    # New values of the occupied voxels.
    found = o_rows >= 0
    w_old = _gather(state.weight, o_rows, 0.0)
    if cfg.combine == "replace":
        tsdf_new = o_tsdf
    else:
        t_old = _gather(state.tsdf, o_rows, 0.0)
        tsdf_new = (w_old * t_old + o_tsdf) / (w_old + 1.0)
    weight_new = torch.clamp(w_old + 1.0, max=cfg.max_weight)
    assert state.class_votes is not None
    votes_new = o_probs.clone()
    votes_new[found] += state.class_votes[o_rows[found]]

    new_vals = (tsdf_new, weight_new, o_sem, o_inst, votes_new)
    keys, (tsdf, weight, semantic, instance, votes) = _splice(
        state.keys, (state.tsdf, state.weight, state.semantic, state.instance,
                     state.class_votes),
        o_rows[found], tuple(v[found] for v in new_vals), rm_rows,
        o_keys[~found], tuple(v[~found] for v in new_vals))

    # Instance table: merged / new rows, then the count changes of every touched voxel.
    old_ids = torch.cat([_gather(state.instance, o_rows, 0), state.instance[rm_rows]])
    new_ids = torch.cat([o_inst, torch.zeros_like(rm_rows)])
    vox_delta = _id_count_delta(old_ids, new_ids)
    touched = torch.sort(torch.cat([o_keys, rm_keys])).values
    if cfg.iou_factor == 1:
        cell_delta = vox_delta
    else:
        cells = torch.unique(_cell_keys(touched, cfg.iou_factor))
        old_c = _distinct_cell_ids(state.keys, state.instance, cells, cfg.iou_factor)
        new_c = _distinct_cell_ids(keys, instance, cells, cfg.iou_factor)
        lookups += 2 * int(old_c.numel())
        cell_delta = _id_count_delta(old_c.reshape(-1), new_c.reshape(-1))
    table, removed_instances = _update_table(state.instances, match, frag.fragment_index,
                                             vox_delta, cell_delta)

    new_state = SceneState(cfg, keys, tsdf, weight, semantic, instance, table,
                           match.next_id, votes)
    delta = SceneDelta(touched, rm_keys, block_of_keys(touched, cfg.block_voxels),
                       match.merges, removed_instances, lookups, match.candidate_pairs)
    return new_state, delta


@dataclass(frozen=True)
class _Fragment:
    """A fragment on the scene's lattice, in key order.

    keys (N,) int64 sorted; tsdf (N,) float32 in scene truncation units; occupied (N,)
    bool; semantic (N,) int64 NYU40; local (N,) int64 local instance (0 off occupied
    voxels, for stuff and for unlabelled voxels); labels / scores (I,) of local ids 1..I;
    probs (N, NUM_CLASSES) float32 class probabilities (zeros where unlabelled).
    """

    keys: Tensor
    tsdf: Tensor
    occupied: Tensor
    semantic: Tensor
    local: Tensor
    probs: Tensor
    labels: Tensor
    scores: Tensor
    fragment_index: int


def _prepare(fragment: FragmentResult, cfg: SceneConfig) -> _Fragment:
    grid, level = fragment.grid, fragment.level
    if not math.isclose(grid.voxel_size_m, cfg.voxel_size_m, rel_tol=1e-6):
        raise ValueError(f"fragment voxels are {grid.voxel_size_m} m, the scene's "
                         f"{cfg.voxel_size_m} m")
    if level.grid != grid:
        raise ValueError("fragment.level.grid must be fragment.grid (the fine level)")
    coords = level.coords.detach().cpu()
    if coords.dim() != 2 or coords.shape[1] != 3 or coords.dtype.is_floating_point:
        raise ValueError(f"level.coords must be (N, 3) integer, got {tuple(coords.shape)}")
    coords = coords.long()
    n = coords.shape[0]
    tsdf = level.tsdf.detach().cpu().reshape(-1).float()
    logits = level.occ_logits.detach().cpu().reshape(-1)
    if tsdf.shape != (n,) or logits.shape != (n,):
        raise ValueError(f"level.tsdf and level.occ_logits must be ({n},)")
    if n and not bool(grid.contains(coords).all()):
        raise ValueError("level.coords hold voxels outside the fragment grid")
    if not bool(torch.isfinite(tsdf).all()):
        raise ValueError("level.tsdf must be finite")
    offset = lattice_offset(grid)
    lim = COORD_LIMIT - _COORD_MARGIN
    if n and (int((coords + offset).abs().max()) >= lim):
        raise ValueError(f"fragment voxels must lie within +-{lim} voxels of the world origin")
    keys, order = torch.sort(encode_coords(coords + offset))
    if n > 1 and bool((keys[1:] == keys[:-1]).any()):
        raise ValueError("level.coords hold duplicate voxels")
    tsdf = tsdf[order]
    if fragment.trunc_voxels is not None:
        tsdf = tsdf * (float(fragment.trunc_voxels) / cfg.trunc_voxels)
    tsdf = tsdf.clamp(-1.0, 1.0)
    occupied = logits[order] > cfg.occ_threshold
    semantic = torch.zeros(n, dtype=torch.int64)
    local = torch.zeros(n, dtype=torch.int64)
    probs = torch.zeros(n, NUM_CLASSES)
    labels = torch.zeros(0, dtype=torch.int64)
    scores = torch.zeros(0, dtype=torch.float32)
    pan = fragment.panoptic
    if pan is not None:
        labels = pan.instance_labels.detach().cpu().reshape(-1).long()
        scores = pan.instance_scores.detach().cpu().reshape(-1).float()
        p_coords = pan.coords.detach().cpu().long()
        p_sem = pan.semantic.detach().cpu().reshape(-1).long()
        p_inst = pan.instance.detach().cpu().reshape(-1).long()
        m = p_coords.shape[0]
        if p_coords.dim() != 2 or p_coords.shape[1] != 3 or p_sem.shape != (m,) \
                or p_inst.shape != (m,) or scores.shape != labels.shape:
            raise ValueError("panoptic coords (M, 3), semantic (M,), instance (M,) and "
                             "instance_labels / instance_scores (I,) do not agree")
        if m and (int(p_inst.min()) < 0 or int(p_inst.max()) > labels.numel()):
            raise ValueError(f"panoptic instance ids must lie in [0, {labels.numel()}]")
        if m and not bool(grid.contains(p_coords).all()):
            raise ValueError("panoptic coords hold voxels outside the fragment grid")
        p_logits = pan.semantic_logits
        if p_logits is not None and tuple(p_logits.shape) != (m, NUM_CLASSES):
            raise ValueError(f"panoptic semantic_logits must be ({m}, {NUM_CLASSES}), got "
                             f"{tuple(p_logits.shape)}")
        if m and n:
            rows = _find(keys, encode_coords(p_coords + offset))
            # Labels only go where the scene will hold the voxel (occupied in the fine level).
            ok = (rows >= 0) & occupied[rows.clamp(min=0)]
            semantic[rows[ok]] = p_sem[ok]
            local[rows[ok]] = p_inst[ok]
            if p_logits is not None:
                p = torch.softmax(p_logits.detach().cpu().float()[ok], dim=1)
                if not bool(torch.isfinite(p).all()):
                    raise ValueError("panoptic semantic_logits must be finite")
                probs[rows[ok]] = p
        stuff = torch.tensor(cfg.stuff_ids, dtype=torch.int64)
        is_thing = torch.cat([torch.zeros(1, dtype=torch.bool),
                              (labels > 0) & ~torch.isin(labels, stuff)])
        local = torch.where(is_thing[local] & ~torch.isin(semantic, stuff), local, 0)
    return _Fragment(keys, tsdf, occupied, semantic, local, probs, labels, scores,
                     int(fragment.fragment_index))
