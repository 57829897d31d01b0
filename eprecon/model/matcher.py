"""Bipartite matching of predicted masks to ground-truth segments (Mask2Former-style).

The cost of assigning query k to target segment t mixes a mask BCE, a mask dice term and
the negative class probability; `scipy.optimize.linear_sum_assignment` finds the
assignment of least total cost. Costs are computed over every valid voxel (Mask2Former
samples points because its images hold millions of pixels; a fragment holds tens of
thousands of occupied voxels, and K x N x T products of that size are cheap).
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor
from torch.nn import functional as F


def pairwise_bce(mask_logits: Tensor, target_masks: Tensor) -> Tensor:
    """Mean BCE of every predicted mask against every target mask.

    Args:
        mask_logits: (K, N) float mask logits over N voxels.
        target_masks: (T, N) float in {0, 1}.
    Returns:
        (K, T) float: mean over the N voxels of BCE(sigmoid(mask k), target t); zeros
        when N is 0.
    """
    n = mask_logits.shape[1]
    if n == 0:
        return mask_logits.new_zeros((mask_logits.shape[0], target_masks.shape[0]))
    # BCE(x, y) = y * softplus(-x) + (1 - y) * softplus(x): linear in y, so all pairs
    # come from two matrix products instead of a (K, T, N) tensor.
    pos = F.softplus(-mask_logits)
    neg = F.softplus(mask_logits)
    t = target_masks.to(mask_logits.dtype)
    return (pos @ t.T + neg @ (1.0 - t).T) / n


def pairwise_dice(mask_logits: Tensor, target_masks: Tensor) -> Tensor:
    """Dice loss of every predicted mask against every target mask.

    Args:
        mask_logits: (K, N) float mask logits.
        target_masks: (T, N) float in {0, 1}.
    Returns:
        (K, T) float: 1 - (2 sum(p t) + 1) / (sum(p) + sum(t) + 1), p = sigmoid(logits).
    """
    p = torch.sigmoid(mask_logits)
    t = target_masks.to(p.dtype)
    num = 2.0 * (p @ t.T)
    den = p.sum(-1, keepdim=True) + t.sum(-1).unsqueeze(0)
    return 1.0 - (num + 1.0) / (den + 1.0)


def match_cost(class_logits: Tensor, mask_logits: Tensor, target_classes: Tensor,
               target_masks: Tensor, cost_bce: float, cost_class: float,
               cost_dice: float) -> Tensor:
    """The matching cost of every query against every target segment.

    Args:
        class_logits: (K, C + 1) float class logits (last = no object).
        mask_logits: (K, N) float mask logits over the voxels that count (ignored voxels
            already removed).
        target_classes: (T,) int64 training class ids in [0, C).
        target_masks: (T, N) float in {0, 1}.
        cost_bce, cost_class, cost_dice: weights of the three terms.
    Returns:
        (K, T) float cost = cost_bce * BCE + cost_dice * dice - cost_class * p(class).
    """
    prob = torch.softmax(class_logits.float(), dim=-1)
    cls = -prob[:, target_classes]
    bce = pairwise_bce(mask_logits.float(), target_masks)
    dice = pairwise_dice(mask_logits.float(), target_masks)
    return cost_bce * bce + cost_class * cls + cost_dice * dice


def hungarian_match(cost: Tensor) -> tuple[Tensor, Tensor]:
    """Assignment of least total cost between K queries and T targets.

    Args:
        cost: (K, T) float cost matrix.
    Returns:
        rows (M,), cols (M,) int64 with M = min(K, T): query rows[i] is matched to target
        cols[i]; rows ascending. Each query and each target appears at most once.
    Raises:
        ValueError: when the cost matrix has a non-finite entry.
    """
    if cost.dim() != 2:
        raise ValueError(f"cost must be (K, T), got {tuple(cost.shape)}")
    c = cost.detach().double().cpu().numpy()
    if not np.isfinite(c).all():
        raise ValueError("the matching cost has non-finite entries")
    rows, cols = linear_sum_assignment(c)
    dev = cost.device
    return (torch.as_tensor(rows, dtype=torch.int64, device=dev),
            torch.as_tensor(cols, dtype=torch.int64, device=dev))
