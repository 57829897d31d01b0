"""Training targets and Mask2Former's set loss of the panoptic head."""

from __future__ import annotations

import torch
from torch import Tensor
from torch.nn import functional as F

from eprecon.data.labels import STUFF_IDS
from eprecon.model.matcher import hungarian_match, match_cost
from eprecon.model.panoptic.config import PanopticConfig, nyu40_to_train_tensor
from eprecon.model.semantic_cue import balanced_cross_entropy
from eprecon.model.types import PanopticOutput


def target_segments(semantic: Tensor, instance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Ground-truth segments of a fragment's voxels.

    One segment per present stuff class (all its voxels, whatever their instance id)
    and one per thing instance (voxels sharing an instance id and a thing class).
    Voxels with a non-benchmark label (0, ceiling, ...) are ignored, and so are thing
    voxels without an instance id (> 0): they belong to no segment one could match.

    Args:
        semantic: (N,) int64 NYU40 ids.
        instance: (N,) int64 instance ids (0 = none).
    Returns:
        masks (T, N) bool, classes (T,) int64 training ids, valid (N,) bool: the voxels
        that count in the mask losses. Stuff segments come first, by class, then thing
        segments by (instance, class).
    """
    if semantic.shape != instance.shape or semantic.dim() != 1:
        raise ValueError("semantic and instance must be (N,) of one shape")
    n = semantic.shape[0]
    train = nyu40_to_train_tensor(semantic.long())
    stuff_train = nyu40_to_train_tensor(torch.tensor(STUFF_IDS, device=semantic.device))
    is_stuff = torch.isin(train, stuff_train)
    is_thing = (train >= 0) & ~is_stuff & (instance > 0)
    valid = is_stuff | is_thing
    masks: list[Tensor] = []
    classes: list[Tensor] = []
    for c in stuff_train.tolist():
        m = train == c
        if bool(m.any()):
            masks.append(m)
            classes.append(torch.tensor(c, device=semantic.device))
    thing_idx = torch.nonzero(is_thing).squeeze(1)
    thing_masks = torch.zeros((0, n), dtype=torch.bool, device=semantic.device)
    thing_classes = torch.zeros(0, dtype=torch.int64, device=semantic.device)
    if thing_idx.numel():
        # One key per (instance, class) pair; training ids are < 32. 1-D unique sorts
        # the keys, i.e. by instance, then class.
        keys = instance[thing_idx].long() * 32 + train[thing_idx]
        uniq, inv = torch.unique(keys, sorted=True, return_inverse=True)
        thing_masks = torch.zeros((uniq.shape[0], n), dtype=torch.bool,
                                  device=semantic.device)
        thing_masks[inv, thing_idx] = True
        thing_classes = uniq % 32
    stuff_masks = (torch.stack(masks) if masks
                   else torch.zeros((0, n), dtype=torch.bool, device=semantic.device))
    stuff_classes = (torch.stack(classes) if classes
                     else torch.zeros(0, dtype=torch.int64, device=semantic.device))
    return (torch.cat([stuff_masks, thing_masks]), torch.cat([stuff_classes, thing_classes]),
            valid)


def dice_loss(mask_logits: Tensor, target_masks: Tensor) -> Tensor:
    """Dice loss per mask pair.

    Args:
        mask_logits: (M, N) float logits.
        target_masks: (M, N) float in {0, 1}.
    Returns:
        (M,) float 1 - (2 sum(p t) + 1) / (sum(p) + sum(t) + 1); 0 for a perfect mask.
    """
    p = torch.sigmoid(mask_logits)
    t = target_masks.to(p.dtype)
    return 1.0 - (2.0 * (p * t).sum(-1) + 1.0) / (p.sum(-1) + t.sum(-1) + 1.0)


def bce_loss(mask_logits: Tensor, target_masks: Tensor) -> Tensor:
    """(M,) mean BCE over voxels of (M, N) mask logits against (M, N) targets in {0, 1}."""
    return F.binary_cross_entropy_with_logits(
        mask_logits, target_masks.to(mask_logits.dtype), reduction="none").mean(-1)


def panoptic_loss(out: PanopticOutput, target_semantic: Tensor, target_instance: Tensor,
                  config: PanopticConfig) -> dict[str, Tensor]:
    """Mask2Former's set loss, averaged over every decoder output (auxiliary losses).

    Per decoder output: Hungarian matching (no gradient) of the K queries to the target
    segments (`target_segments`) on `match_cost`; BCE and dice on the matched pairs over
    the valid voxels, averaged over pairs; CE over all K queries, unmatched ones against
    "no object" with weight `no_object_weight` (weighted mean). With more targets than
    queries the unmatched targets get no mask loss. Without targets only the no-object
    CE remains (mask terms are 0).

    Args:
        out: the head's output; `class_logits` / `mask_logits` must be present, or else
            `semantic_logits` (a head run without its queries: the mask and class terms
            are then 0).
        target_semantic: (N,) int64 NYU40 ids at `out.coords`.
        target_instance: (N,) int64 instance ids at `out.coords`.
        config: loss weights and matching costs.
    With a semantic head (`out.semantic_logits`), "sem" is its cross-entropy over the
    voxels with a benchmark class (0 without).

    Returns:
        {"bce", "dice", "mask" (= bce + dice), "cls", "sem", "panoptic"
        (= mask_weight * mask + class_weight * cls + semantic_weight * sem)}, each a ()
        tensor.
    """
    if len(out.class_logits) != len(out.mask_logits) or (
            not out.class_logits and out.semantic_logits is None):
        raise ValueError("the output carries no decoder predictions to train on")
    n = out.coords.shape[0]
    if target_semantic.shape != (n,) or target_instance.shape != (n,):
        raise ValueError(f"targets must be ({n},), got {tuple(target_semantic.shape)} "
                         f"and {tuple(target_instance.shape)}")
    masks, classes, valid = target_segments(target_semantic, target_instance)
    tmasks = masks[:, valid].float()
    dev = (out.class_logits[0] if out.class_logits else out.semantic_logits).device
    weight = torch.ones(config.num_classes + 1, device=dev)
    weight[config.no_object] = config.no_object_weight
    bce_total = dice_total = cls_total = None
    for cls_logits, mask_logits in zip(out.class_logits, out.mask_logits):
        target_cls = torch.full((cls_logits.shape[0],), config.no_object, dtype=torch.int64,
                                device=dev)
        if classes.numel():
            m = mask_logits[:, valid]
            with torch.no_grad():
                cost = match_cost(cls_logits, m, classes, tmasks, config.cost_bce,
                                  config.cost_class, config.cost_dice)
                rows, cols = hungarian_match(cost)
            target_cls[rows] = classes[cols]
            bce = bce_loss(m[rows], tmasks[cols]).mean()
            dice = dice_loss(m[rows], tmasks[cols]).mean()
        else:
            # Zero with a gradient path, so callers can always backpropagate.
            bce = dice = mask_logits.sum() * 0.0
        ce = F.cross_entropy(cls_logits.float(), target_cls, weight=weight)
        bce_total = bce if bce_total is None else bce_total + bce
        dice_total = dice if dice_total is None else dice_total + dice
        cls_total = ce if cls_total is None else cls_total + ce
    if cls_total is None:
        # The head ran without its queries (eval mode, `run_queries` off): only the
        # semantic head's term is there to score.
        bce_m = dice_m = cls_m = out.semantic_logits.sum() * 0.0
    else:
        count = float(len(out.class_logits))
        bce_m, dice_m, cls_m = bce_total / count, dice_total / count, cls_total / count
    mask = bce_m + dice_m
    if out.semantic_logits is not None:
        train = nyu40_to_train_tensor(target_semantic.long())
        has = train >= 0
        sem = balanced_cross_entropy(out.semantic_logits, torch.where(has, train, -1),
                                     config.semantic_balance)
    else:
        sem = cls_m * 0.0
    return {"bce": bce_m, "dice": dice_m, "mask": mask, "cls": cls_m, "sem": sem,
            "panoptic": config.mask_weight * mask + config.class_weight * cls_m
            + config.semantic_weight * sem}
