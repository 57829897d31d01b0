"""Panoptic post-processing: segments from the decoder's last output, classes from the
voxel semantic head, and instances from connected components of unclaimed thing voxels."""

from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage
from torch import Tensor

from eprecon.data.labels import STUFF_IDS
from eprecon.model.panoptic.config import PanopticConfig, _nyu_lut


@torch.no_grad()
def panoptic_inference(class_logits: Tensor, mask_logits: Tensor, config: PanopticConfig
                       ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Panoptic segmentation from the final decoder output (Mask2Former's rule).

    A query is kept when its most likely class is not "no object" and its score
    = p(class) * (mean of sigmoid(mask) over its binary mask) exceeds
    `score_threshold`. Each voxel goes to the kept query of largest
    score * sigmoid(mask) (ties: the lower query index), provided the voxel is in that
    query's binary mask (sigmoid >= mask_threshold). A segment that keeps fewer than
    `min_kept_fraction` of its binary mask's voxels is dropped and its voxels become
    unlabelled. Segments of a stuff class (wall, floor) label voxels semantically with
    instance 0 (segments of one stuff class merge); thing segments become instances
    1..I in order of decreasing score. Nothing is capped.

    Args:
        class_logits: (K, C + 1) float.
        mask_logits: (K, N) float over the voxels.
        config: thresholds and class count.
    Returns:
        semantic (N,) int64 NYU40 (0 = none), instance (N,) int64 (0 = none / stuff),
        instance_labels (I,) int64 NYU40, instance_scores (I,) float32.
    """
    n = mask_logits.shape[1]
    dev = mask_logits.device
    semantic = torch.zeros(n, dtype=torch.int64, device=dev)
    instance = torch.zeros(n, dtype=torch.int64, device=dev)
    empty_labels = torch.zeros(0, dtype=torch.int64, device=dev)
    empty_scores = torch.zeros(0, dtype=torch.float32, device=dev)
    if n == 0 or class_logits.shape[0] == 0:
        return semantic, instance, empty_labels, empty_scores
    prob = torch.softmax(class_logits.float(), dim=-1)
    conf, label = prob.max(-1)
    mp = torch.sigmoid(mask_logits.float())
    binary = mp >= config.mask_threshold
    area = binary.sum(-1)
    mask_score = (mp * binary).sum(-1) / area.clamp_min(1)
    score = conf * mask_score
    keep = (label != config.no_object) & (score > config.score_threshold) & (area > 0)
    ids = torch.nonzero(keep).squeeze(1)
    if ids.numel() == 0:
        return semantic, instance, empty_labels, empty_scores
    best = (score[ids].unsqueeze(-1) * mp[ids]).argmax(0)  # (N,) index into ids
    cols = torch.arange(n, device=dev)
    seg = torch.where(binary[ids[best], cols], best, -1)
    assigned = seg >= 0
    kept_area = torch.bincount(seg[assigned], minlength=ids.numel())
    survives = (kept_area > 0) & (kept_area >= config.min_kept_fraction * area[ids])
    seg = torch.where(assigned & survives[seg.clamp_min(0)], seg, -1)
    assigned = seg >= 0

    _, train_to_nyu = _nyu_lut(dev)
    seg_nyu = train_to_nyu[label[ids]]
    semantic = torch.where(assigned, seg_nyu[seg.clamp_min(0)], 0)
    is_thing = ~torch.isin(seg_nyu, torch.tensor(STUFF_IDS, device=dev))
    things = torch.nonzero(survives & is_thing).squeeze(1)
    # Stable sort: equal scores keep query order, so ids are reproducible.
    order = things[torch.sort(score[ids[things]], descending=True, stable=True).indices]
    inst_of_seg = torch.zeros(ids.numel(), dtype=torch.int64, device=dev)
    inst_of_seg[order] = torch.arange(1, order.numel() + 1, device=dev)
    instance = torch.where(assigned, inst_of_seg[seg.clamp_min(0)], 0)
    return semantic, instance, seg_nyu[order], score[ids[order]].float()


@torch.no_grad()
def voxel_semantic_panoptic(semantic_logits: Tensor, instance: Tensor,
                            instance_scores: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Panoptic labels whose classes come from the per-voxel semantic head.

    Every voxel takes the head's most likely class. The query instances (from
    `panoptic_inference`) keep only their voxels the head calls a thing class; each
    surviving instance takes the majority class of those voxels, and its voxels take that
    class (a segment has one class). Instances left without voxels are dropped; the rest
    keep their order (decreasing score) and are renumbered 1..I'.

    Args:
        semantic_logits: (N, C) float, C = 20 ScanNet-20 training classes.
        instance: (N,) int64 instance ids from the queries (0 = none), 1..I.
        instance_scores: (I,) float scores of instances 1..I.
    Returns:
        semantic (N,) int64 NYU40, instance (N,) int64, instance_labels (I',) int64 NYU40,
        instance_scores (I',) float32.
    """
    n, c = semantic_logits.shape
    dev = semantic_logits.device
    if instance.shape != (n,):
        raise ValueError(f"instance must be ({n},), got {tuple(instance.shape)}")
    _, train_to_nyu = _nyu_lut(dev)
    train = semantic_logits.float().argmax(-1) if n else torch.zeros(0, dtype=torch.int64,
                                                                      device=dev)
    semantic = train_to_nyu[train]
    thing = ~torch.isin(semantic, torch.tensor(STUFF_IDS, device=dev))
    inst = torch.where(thing, instance, 0)
    num = int(instance_scores.numel())
    if num == 0 or n == 0:
        return (semantic, torch.zeros_like(instance), torch.zeros(0, dtype=torch.int64,
                device=dev), torch.zeros(0, dtype=torch.float32, device=dev))
    sel = inst > 0
    counts = torch.bincount((inst[sel] - 1) * c + train[sel], minlength=num * c)
    counts = counts.reshape(num, c)
    alive = counts.sum(1) > 0
    majority = counts.argmax(1)
    new_id = torch.zeros(num + 1, dtype=torch.int64, device=dev)
    new_id[1:][alive] = torch.arange(1, int(alive.sum()) + 1, device=dev)
    inst = new_id[inst]
    labels = train_to_nyu[majority[alive]]
    if labels.numel():
        # (Indexing an empty table fails even where `where` would not pick it.)
        semantic = torch.where(inst > 0, labels[(inst - 1).clamp_min(0)], semantic)
    return semantic, inst, labels, instance_scores[alive].float()


@torch.no_grad()
def component_instances(coords: Tensor, semantic: Tensor, instance: Tensor,
                        instance_labels: Tensor, instance_scores: Tensor,
                        class_scores: Tensor, min_voxels: int, by_class: bool = True
                        ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Instances for the thing voxels no query claimed: 26-connected components of voxels
    of one thing class (`by_class`), or of any thing classes, each component then taking
    the most common class of its voxels (and its voxels that class: a segment has one).

    Why: the Hungarian-matched queries of a head trained for a few CPU hours rarely reach
    the score threshold (measured: no instance at all on held-out rooms), while the
    per-voxel classes are dense; a class's connected voxels are the classic stand-in for
    an object (as bottom-up 3D instance methods start from). Query instances keep
    priority: only their unclaimed voxels are grouped.

    Args:
        coords: (N, 3) int64 fine voxel indices. semantic: (N,) int64 NYU40 ids.
        instance: (N,) int64 query instance ids 1..I (0 = none); instance_labels (I,)
            int64 NYU40 ids, instance_scores (I,) float.
        class_scores: (N,) float in [0, 1], each voxel's confidence in its class; an
            instance's score is the mean over its voxels.
        min_voxels: components with fewer voxels stay without an instance.
        by_class: components of one class; False: of all thing classes together. Why
            both: with noisy per-voxel classes one object splits into pieces of several
            classes, none the object; touching objects of different classes, though,
            join into one component without the class split.
    Returns:
        semantic (N,) int64 (changed only without `by_class`), instance (N,) int64 (the
        query ids, then I+1.. for the components in order of decreasing score),
        instance_labels, instance_scores extended likewise.
    """
    n = coords.shape[0]
    thing = ~torch.isin(semantic, torch.tensor(STUFF_IDS, device=semantic.device))
    free = thing & (instance == 0) & (semantic > 0)
    if n == 0 or not bool(free.any()):
        return semantic, instance, instance_labels, instance_scores
    c = coords[free].cpu().numpy()
    cls = semantic[free].cpu().numpy()
    conf = class_scores[free].float().cpu().numpy()
    lo = c.min(0)
    c = c - lo
    dims = tuple(int(d) for d in c.max(0) + 1)
    # One dense grid per class over the unclaimed voxels' box: components never join
    # two classes.
    comp = np.zeros(len(c), dtype=np.int64)
    found = 0
    structure = np.ones((3, 3, 3), dtype=bool)
    for k in (np.unique(cls) if by_class else [None]):
        sel = cls == k if by_class else np.ones(len(cls), dtype=bool)
        grid = np.zeros(dims, dtype=bool)
        grid[c[sel, 0], c[sel, 1], c[sel, 2]] = True
        labels, num = ndimage.label(grid, structure=structure)
        ids = labels[c[sel, 0], c[sel, 1], c[sel, 2]]
        comp[sel] = np.where(ids > 0, ids + found, 0)
        found += num
    sizes = np.bincount(comp, minlength=found + 1)
    keep = np.nonzero(sizes[1:] >= max(1, int(min_voxels)))[0] + 1
    if keep.size == 0:
        return semantic, instance, instance_labels, instance_scores
    if not by_class:
        # Each component's most common class (ties: the smaller NYU40 id).
        votes = np.zeros((found + 1, int(cls.max()) + 1), dtype=np.int64)
        np.add.at(votes, (comp, cls), 1)
        majority = votes.argmax(1)
        big = sizes >= max(1, int(min_voxels))
        cls = np.where(big[comp] & (comp > 0), majority[comp], cls)
    score = np.bincount(comp, weights=conf, minlength=found + 1)[keep] / sizes[keep]
    order = keep[np.argsort(-score, kind="stable")]
    new_id = np.zeros(found + 1, dtype=np.int64)
    first = int(instance_scores.numel()) + 1
    new_id[order] = np.arange(first, first + order.size)
    label_of = np.zeros(found + 1, dtype=np.int64)
    label_of[comp] = cls
    dev = instance.device
    out = instance.clone()
    out[free] = torch.from_numpy(new_id[comp]).to(dev)
    sem = semantic.clone()
    sem[free] = torch.from_numpy(cls).to(dev, semantic.dtype)
    labels = torch.cat([instance_labels.to(dev),
                        torch.from_numpy(label_of[order]).to(dev, instance_labels.dtype)])
    ranked = score[np.argsort(-score, kind="stable")]
    scores = torch.cat([instance_scores.float().to(dev),
                        torch.from_numpy(ranked.copy()).float().to(dev)])
    return sem, out, labels, scores
