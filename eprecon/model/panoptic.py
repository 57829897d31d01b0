"""The panoptic head: a mask transformer over the occupied fine voxels (EPRecon, Sec. III-D).

Pipeline of `PanopticHead.forward`:

1. Scales. The fine level's occupied voxels (occupancy logit > 0) are the voxels to
   segment. Their parents at the medium and coarse levels (floor division, unique) give
   two coarser voxel sets; each scale gathers its level's voxel features there (voxels the
   level did not work on get zeros).
2. Panoptic features per scale. Each voxel's feature is fused with image features by
   deformable cross-attention (Zhu et al. 2021): the query is the projected voxel feature
   plus a Fourier positional encoding; in every view that sees the voxel, each head
   samples the view's feature map (stride 16 / 8 / 4 for coarse / medium / fine) at
   `num_points` learned offsets around the projection and sums them with learned
   softmax weights; views are averaged. A linear layer fuses the voxel and image parts
   (`features_from` selects both, voxels only or images only: the paper's Table V).
3. Decoder. K learnable queries go through L blocks of masked cross-attention (to one
   scale per block, cycling coarse -> medium -> fine, each scale with a level embedding),
   self-attention and an FFN. After the initial queries and after every block a shared
   head predicts class logits (K, C + 1) and mask embeddings (K, D); masks are the dot
   products with per-voxel mask features of the fine scale, (K, N_fine). A block attends
   only where the previous prediction's sigmoid(mask) >= `mask_threshold`.
4. Inference (`panoptic_inference`): Mask2Former's panoptic post-processing, with stuff
   classes (wall, floor) as semantic-only segments and things as instances.

Design choices where the paper is silent:
- Fourier features (Mask3D style) of voxel centres in the FBV frame normalised by the FBV
  extent to [0, 1], with a fixed Gaussian matrix drawn from its own generator seeded by
  `PanopticConfig.pe_seed` and kept as a buffer, so it is saved with the weights and two
  heads built from one config agree; a learned linear layer maps them to D.
- Coarser scales' attention masks are the fine masks max-pooled to the parents: a parent
  voxel's feature summarises all its children, so it is relevant to a segment when any
  child is in it; mean pooling would drop the parents of thin structures and of segment
  borders, exactly where the coarse context helps.
- Post-norm blocks (as Mask2Former's decoder): every decoder output feeds the same
  prediction head, and post-norm keeps each block's output on one scale; with L = 6
  blocks post-norm's depth problems do not arise. No dropout, so forward is
  deterministic in training mode too.
- In "images" mode the deformable query is the positional encoding alone, so no voxel
  feature enters the panoptic features; in "voxels" mode no image feature is read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eprecon.config import check_choices
from eprecon.data.labels import SCANNET20_IDS, STUFF_IDS
from eprecon.geometry.volume import VoxelGrid, parent_coords
from eprecon.model.matcher import hungarian_match, match_cost
from eprecon.model.projection import project_to_views, sample_features
from eprecon.model.semantic_cue import (
    SemanticHead2D,
    balanced_cross_entropy,
    semantic_cue_probs,
)
from eprecon.model.types import FragmentInput, LevelOutput, PanopticOutput, ReconOutput

# What the panoptic features are made of (`PanopticConfig.features_from`).
FeaturesFrom = Literal["both", "voxels", "images"]
# Where a voxel's class comes from (`PanopticConfig.semantic_from`).
SemanticFrom = Literal["queries", "voxels"]
# Backbone strides the coarse / medium / fine scales read image features from.
SCALE_STRIDES: tuple[int, int, int] = (16, 8, 4)
_BACKBONE_STRIDES: tuple[int, int, int] = (4, 8, 16)


@dataclass(frozen=True)
class PanopticConfig:
    """Sizes, thresholds and loss weights of the panoptic head.

    Attributes:
        num_queries: K learnable queries (paper: 80).
        num_blocks: L decoder blocks (paper: 6); block b attends scale b % 3.
        hidden: D, feature width of queries, voxel features and mask embeddings
            (reference code: 48).
        heads: attention heads of the decoder and of the deformable attention (8);
            must divide `hidden`.
        ffn: hidden width of the decoder FFN (192).
        num_classes: C classes without "no object"; the vocabulary is ScanNet-20
            (`labels.SCANNET20_IDS`), so this must be 20. Class C is "no object".
        num_points: deformable sampling points per head and view.
        max_offset_px: largest deformable offset, in pixels of the sampled feature map.
        max_depth_m: views do not see voxels farther than this, metres along the
            camera's +z (paper: 3 m).
        pe_dims: Fourier features of a position (sin and cos of pe_dims / 2 projections);
            even, >= 2.
        pe_scale: standard deviation of the Gaussian frequency matrix, in cycles per FBV
            extent (Mask3D: 1.0).
        pe_seed: seed of the Gaussian frequency matrix.
        mask_threshold: masked attention attends where sigmoid(mask) >= this (0.5); also
            the binarisation threshold of masks at inference; a probability in (0, 1).
        score_threshold: inference keeps queries with score > this (0.3); a query's
            score is its class probability times its mean mask probability over its
            binary mask, 0..1 (`panoptic_inference`).
        min_kept_fraction: inference drops a segment that keeps less than this fraction
            of its own mask after voxels go to their best query (0.5).
        features_from: "both" | "voxels" | "images": what the panoptic features are made
            of (Table V ablation).
        mask_weight: lambda_M of the mask loss (BCE + dice), 0.6.
        class_weight: lambda_C of the classification loss, 0.24.
        no_object_weight: CE weight of the no-object class, 0.1 (the other classes' is 1).
        cost_bce, cost_class, cost_dice: Hungarian matching cost weights (0.8, 0.2, 0.8).
        semantic_weight: weight of an auxiliary per-voxel semantic loss (cross-entropy
            of a linear head on the fused fine voxel features); 0: no such head (the
            paper). Why: the set loss gives the voxel features a weak, slow signal (one
            Hungarian-matched mask per segment); measured, a head trained from scratch
            still labels every voxel "wall" after 20 steps on ONE fragment. A dense
            per-voxel loss trains the features every segment is built from.
        semantic_from: "queries" (Mask2Former's inference: each voxel takes its query's
            class) or "voxels" (each voxel takes the semantic head's class, instances
            come from the thing queries and take the majority class of their voxels;
            needs semantic_weight > 0).
        semantic_cue: a per-pixel semantic head on the stride-4 image features whose
            class distributions, averaged over the views that see a voxel, add their log
            to the voxel semantic head's logits (`eprecon.model.semantic_cue`; beyond the
            paper). Needs semantic_weight > 0; not built when features_from is "voxels"
            (it reads the images).
        semantic_cue_context: the semantic cue's image head also reads the stride-16
            features (a 1x1 projection, upsampled and added to its first layer), whose
            receptive field covers furniture-sized context the stride-4 map alone lacks.
            Its projection starts at zero, so weights without it load and compute what
            they did (`SemanticHead2D`).
        semantic_balance: class balancing of the semantic losses (the voxel head's and
            the semantic cue's): each class weighted by its count in the batch to the
            power -semantic_balance (`balanced_cross_entropy`), in [0, 1]; 0: plain
            cross-entropy.
        component_min_voxels: with semantic_from "voxels", thing voxels no query claims
            are grouped into instances by connected components of one class
            (`component_instances`) of at least this many fine voxels; 0: off (the
            paper: instances from queries only).
        component_by_class: those components are of one class (True), or of all thing
            classes together, each taking its most common class (`component_instances`).
    """

    num_queries: int = 80
    num_blocks: int = 6
    hidden: int = 48
    heads: int = 8
    ffn: int = 192
    num_classes: int = 20
    num_points: int = 4
    max_offset_px: float = 2.0
    max_depth_m: float = 3.0
    pe_dims: int = 48
    pe_scale: float = 1.0
    pe_seed: int = 0
    mask_threshold: float = 0.5
    score_threshold: float = 0.3
    min_kept_fraction: float = 0.5
    features_from: FeaturesFrom = "both"
    mask_weight: float = 0.6
    class_weight: float = 0.24
    no_object_weight: float = 0.1
    cost_bce: float = 0.8
    cost_class: float = 0.2
    cost_dice: float = 0.8
    semantic_weight: float = 0.0
    semantic_from: SemanticFrom = "queries"
    semantic_cue: bool = False
    semantic_cue_context: bool = False
    component_min_voxels: int = 0
    semantic_balance: float = 0.0
    component_by_class: bool = True

    def __post_init__(self) -> None:
        check_choices(self)
        if not 0.0 <= self.semantic_balance <= 1.0:
            raise ValueError(f"semantic_balance must be in [0, 1], got "
                             f"{self.semantic_balance}")
        if self.component_min_voxels < 0:
            raise ValueError(f"component_min_voxels must be >= 0, got "
                             f"{self.component_min_voxels}")
        if self.semantic_cue and self.semantic_weight <= 0:
            raise ValueError("semantic_cue needs semantic_weight > 0 (the voxel semantic head "
                             "it adds to)")
        if self.semantic_weight < 0 or (self.semantic_from == "voxels"
                                        and self.semantic_weight <= 0):
            raise ValueError("semantic_from='voxels' needs semantic_weight > 0 (a trained "
                             "semantic head); semantic_weight must be >= 0")
        if self.num_classes != len(SCANNET20_IDS):
            raise ValueError(f"num_classes must be {len(SCANNET20_IDS)} (ScanNet-20), "
                             f"got {self.num_classes}")
        if self.hidden % self.heads:
            raise ValueError(f"hidden {self.hidden} is not divisible by heads {self.heads}")
        if self.pe_dims < 2 or self.pe_dims % 2:
            raise ValueError(f"pe_dims must be even and >= 2, got {self.pe_dims}")
        if self.num_queries < 1 or self.num_blocks < 1 or self.num_points < 1:
            raise ValueError("num_queries, num_blocks and num_points must be >= 1")
        if not 0.0 < self.mask_threshold < 1.0:
            raise ValueError(f"mask_threshold must be in (0, 1), got {self.mask_threshold}")

    @property
    def no_object(self) -> int:
        """Index of the no-object class in the class logits."""
        return self.num_classes


# --------------------------------------------------------------------------------------
# Pure functions


def gaussian_fourier_matrix(num_features: int, scale: float, seed: int) -> Tensor:
    """(3, num_features // 2) float32 Gaussian frequencies, N(0, scale^2), from `seed`.

    Drawn from a private generator, so the result depends on the arguments only, never
    on the global RNG state.
    """
    g = torch.Generator().manual_seed(int(seed))
    return (torch.randn(3, num_features // 2, generator=g, dtype=torch.float64)
            * scale).float()


def fourier_encode(positions: Tensor, matrix: Tensor) -> Tensor:
    """Random Fourier features of 3D positions.

    Args:
        positions: (N, 3) float, normalised positions (here in [0, 1] over the FBV).
        matrix: (3, F / 2) float frequencies, cycles per unit of `positions`.
    Returns:
        (N, F) float: [sin(2 pi x B), cos(2 pi x B)].
    """
    proj = (2.0 * math.pi) * (positions.to(matrix.dtype) @ matrix)
    return torch.cat([proj.sin(), proj.cos()], dim=-1)


def masked_attention(q: Tensor, k: Tensor, v: Tensor, allowed: Tensor | None
                     ) -> tuple[Tensor, Tensor]:
    """Scaled dot-product attention where query i only sees keys j with allowed[i, j].

    Args:
        q: (H, K, d) queries per head.
        k: (H, N, d) keys.
        v: (H, N, dv) values.
        allowed: (K, N) bool, or None for no mask. Every row must allow a key.
    Returns:
        out (H, K, dv) and weights (H, K, N); weights are exactly 0 where not allowed.
    Raises:
        ValueError: when a row of `allowed` is all False (the softmax would be NaN).
    """
    scale = 1.0 / math.sqrt(q.shape[-1])
    kt = k.transpose(-1, -2)
    if allowed is None:
        logits = (q * scale) @ kt
    else:
        if allowed.shape != (q.shape[-2], k.shape[-2]):
            raise ValueError(f"allowed must be {(q.shape[-2], k.shape[-2])}, "
                             f"got {tuple(allowed.shape)}")
        if not bool(allowed.any(-1).all()):
            raise ValueError("every query must be allowed at least one key")
        # An additive 0 / -inf bias fused into the product writes the (H, K, N) logits
        # once; a broadcast masked_fill over them costs more than the product itself.
        bias = torch.zeros(allowed.shape, dtype=q.dtype, device=q.device)
        bias.masked_fill_(~allowed, float("-inf"))
        logits = torch.baddbmm(bias.expand(q.shape[0], -1, -1), q, kt, alpha=scale)
    weights = torch.softmax(logits, dim=-1)
    return weights @ v, weights


def pooled_attention_mask(mask_logits: Tensor, parent: Tensor | None, num_parents: int,
                          threshold: float) -> Tensor:
    """Where each query may attend at one scale, from the fine mask prediction.

    Args:
        mask_logits: (K, N) float fine mask logits.
        parent: (N,) int64 index of each fine voxel's voxel at the scale, or None for the
            fine scale itself.
        num_parents: number of voxels at the scale.
        threshold: a fine voxel is in a mask where sigmoid(logit) >= threshold.
    Returns:
        (K, num_parents) bool: a scale voxel is allowed when any of its fine voxels is in
        the mask (max pooling); a query whose mask is empty there is allowed everywhere
        (as Mask2Former), so its attention stays defined.
    """
    # sigmoid(x) >= t  <=>  x >= logit(t): compare logits, no sigmoid pass over (K, N).
    fg = mask_logits.detach() >= math.log(threshold / (1.0 - threshold))
    if parent is not None:
        counts = fg.new_zeros((fg.shape[0], num_parents), dtype=torch.int32)
        fg = counts.index_add_(1, parent, fg.to(torch.int32)) > 0
    empty = ~fg.any(-1)
    return fg | empty.unsqueeze(-1)


def unique_coords(coords: Tensor) -> tuple[Tensor, Tensor]:
    """Unique rows of (N, 3) int64 coordinates, as `torch.unique(dim=0)` gives them.

    Returns:
        unique (M, 3) int64 in lexicographic order and inverse (N,) int64 with
        coords == unique[inverse].
    """
    if coords.shape[0] == 0:
        return coords.reshape(0, 3).long(), torch.zeros(0, dtype=torch.int64,
                                                        device=coords.device)
    # One int64 key per row over the rows' own bounding box: 1-D unique is a sort,
    # while unique(dim=0) compares rows one by one (~75 ms for 20k rows).
    c = coords.long()
    lo = c.amin(0)
    span = c.amax(0) - lo + 1
    rel = c - lo
    keys = (rel[:, 0] * span[1] + rel[:, 1]) * span[2] + rel[:, 2]
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    out = torch.stack([uniq // (span[1] * span[2]), (uniq // span[2]) % span[1],
                       uniq % span[2]], dim=-1) + lo
    return out, inverse


def gather_level_features(level: LevelOutput, coords: Tensor) -> Tensor:
    """A level's voxel features at given voxels of its grid.

    Args:
        level: the level's output (coords (M, 3) local, feats (M, C)).
        coords: (N, 3) int64 local indices of `level.grid`.
    Returns:
        (N, C) features; zeros where the level has no such voxel.
    """
    grid = level.grid
    inside = grid.contains(level.coords)
    keys = grid.linear_index(level.coords[inside])
    feats = level.feats[inside]
    out_shape = (coords.shape[0], level.feats.shape[1])
    if keys.numel() == 0 or coords.shape[0] == 0:
        return level.feats.new_zeros(out_shape)
    sorted_keys, order = torch.sort(keys)
    q_inside = grid.contains(coords)
    q = torch.where(q_inside, grid.linear_index(coords.clamp_min(0)), -1)
    pos = torch.searchsorted(sorted_keys, q).clamp_max(sorted_keys.numel() - 1)
    hit = (sorted_keys[pos] == q) & q_inside
    picked = feats[order[pos]]
    return torch.where(hit.unsqueeze(-1), picked, torch.zeros_like(picked))


def _nyu_lut(device: torch.device) -> tuple[Tensor, Tensor]:
    """NYU40 -> training id (ignore = -1) over ids 0..max, and training id -> NYU40."""
    ids = torch.tensor(SCANNET20_IDS, dtype=torch.int64, device=device)
    to_train = torch.full((int(ids.max()) + 1,), -1, dtype=torch.int64, device=device)
    to_train[ids] = torch.arange(ids.numel(), device=device)
    return to_train, ids


def nyu40_to_train_tensor(semantic: Tensor) -> Tensor:
    """(N,) int64 training ids 0..19 of (N,) NYU40 ids; -1 for non-benchmark ids."""
    to_train, _ = _nyu_lut(semantic.device)
    ok = (semantic >= 0) & (semantic < to_train.numel())
    return torch.where(ok, to_train[semantic.clamp(0, to_train.numel() - 1)], -1)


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
    import numpy as np
    from scipy import ndimage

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
        out: the head's output; `class_logits` / `mask_logits` must be present.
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
    if not out.class_logits or len(out.class_logits) != len(out.mask_logits):
        raise ValueError("the output carries no decoder predictions to train on")
    n = out.coords.shape[0]
    if target_semantic.shape != (n,) or target_instance.shape != (n,):
        raise ValueError(f"targets must be ({n},), got {tuple(target_semantic.shape)} "
                         f"and {tuple(target_instance.shape)}")
    masks, classes, valid = target_segments(target_semantic, target_instance)
    tmasks = masks[:, valid].float()
    dev = out.class_logits[0].device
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


# --------------------------------------------------------------------------------------
# Modules


class VoxelImageAttention(nn.Module):
    """Deformable cross-attention from voxels to the views' feature maps at one stride.

    forward(query (N, D), points_world (N, 3), feats (V, C, h, w), inp) -> (N, D): per
    head, `num_points` bilinear samples at learned offsets (tanh-bounded to
    `max_offset_px` map pixels) around each view's projection, summed with learned
    softmax weights; the mean over the views that see the voxel; zeros where none does.
    Offsets and weights depend on the voxel's query only, as in Deformable DETR.
    """

    def __init__(self, in_channels: int, hidden: int, heads: int, num_points: int,
                 max_offset_px: float, stride: int, max_depth_m: float) -> None:
        super().__init__()
        self.heads, self.num_points = heads, num_points
        self.max_offset_px, self.stride, self.max_depth_m = max_offset_px, stride, max_depth_m
        # Values are projected on the (small) maps before sampling: a 1x1 conv over
        # h * w pixels is far cheaper than a linear layer over N * V * P samples.
        self.value = nn.Conv2d(in_channels, hidden, 1)
        self.offsets = nn.Linear(hidden, heads * num_points * 2)
        self.weights = nn.Linear(hidden, heads * num_points)
        # Deformable DETR's start: offsets independent of the query, each head looking in
        # its own direction with points at growing radii; equal point weights.
        nn.init.zeros_(self.offsets.weight)
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)
        with torch.no_grad():
            angle = torch.arange(heads, dtype=torch.float64) * (2.0 * math.pi / heads)
            direction = torch.stack([angle.cos(), angle.sin()], -1)  # (H, 2)
            radius = torch.arange(1, num_points + 1, dtype=torch.float64) / (num_points + 1)
            ring = direction[:, None, :] * radius[None, :, None]  # (H, P, 2), |.| < 1
            self.offsets.bias.copy_(torch.atanh(ring).reshape(-1).float())

    def forward(self, query: Tensor, points_world: Tensor, feats: Tensor,
                inp: FragmentInput) -> Tensor:
        n, d = query.shape
        v_count, _, h, w = feats.shape
        out = query.new_zeros((n, d))
        if n == 0:
            return out
        views = project_to_views(points_world, inp.world_from_cam, inp.intrinsics, (h, w),
                                 self.stride, self.max_depth_m)
        values = self.value(feats).view(v_count, self.heads, d // self.heads, h, w)
        scale = torch.tensor([2.0 / w, 2.0 / h], dtype=query.dtype, device=query.device)
        off = torch.tanh(self.offsets(query)).view(n, self.heads, self.num_points, 2)
        off = off * (self.max_offset_px * scale)
        attn = torch.softmax(self.weights(query).view(n, self.heads, self.num_points), -1)
        for v in range(v_count):
            idx = torch.nonzero(views.valid[v]).squeeze(1)
            if idx.numel() == 0:
                continue
            pts = views.grid[v, idx].to(query.dtype)[:, None, None, :] + off[idx]
            samples = sample_features(values[v], pts.transpose(0, 1))  # (H, M, P, d/H)
            mixed = (samples * attn[idx].transpose(0, 1).unsqueeze(-1)).sum(2)
            out = out.index_add(0, idx, mixed.transpose(0, 1).reshape(idx.numel(), d)
                                .to(out.dtype))
        count = views.valid.sum(0).clamp_min(1).to(query.dtype)
        return out / count.unsqueeze(-1)


class _Attention(nn.Module):
    """Multi-head attention on unbatched (K, D) queries and (N, D) keys / values."""

    def __init__(self, hidden: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(hidden, hidden)
        self.k = nn.Linear(hidden, hidden)
        self.v = nn.Linear(hidden, hidden)
        self.out = nn.Linear(hidden, hidden)

    def forward(self, q: Tensor, k: Tensor, v: Tensor, allowed: Tensor | None) -> Tensor:
        h = self.heads
        qh = self.q(q).view(q.shape[0], h, -1).transpose(0, 1)
        kh = self.k(k).view(k.shape[0], h, -1).transpose(0, 1)
        vh = self.v(v).view(v.shape[0], h, -1).transpose(0, 1)
        o, _ = masked_attention(qh, kh, vh, allowed)
        return self.out(o.transpose(0, 1).reshape(q.shape[0], -1))


class DecoderBlock(nn.Module):
    """Masked cross-attention -> self-attention -> FFN, post-norm, no dropout.

    forward(x (K, D), query_pos (K, D), memory (N, D), memory_pos (N, D),
    allowed (K, N) bool) -> (K, D). With no memory (N = 0) the cross-attention is skipped.
    """

    def __init__(self, hidden: int, heads: int, ffn: int) -> None:
        super().__init__()
        self.cross = _Attention(hidden, heads)
        self.self_attn = _Attention(hidden, heads)
        self.ffn = nn.Sequential(nn.Linear(hidden, ffn), nn.ReLU(inplace=True),
                                 nn.Linear(ffn, hidden))
        self.norm_cross = nn.LayerNorm(hidden)
        self.norm_self = nn.LayerNorm(hidden)
        self.norm_ffn = nn.LayerNorm(hidden)

    def forward(self, x: Tensor, query_pos: Tensor, memory: Tensor, memory_pos: Tensor,
                allowed: Tensor) -> Tensor:
        if memory.shape[0] > 0:
            x = self.norm_cross(x + self.cross(x + query_pos, memory + memory_pos, memory,
                                               allowed))
        q = x + query_pos
        x = self.norm_self(x + self.self_attn(q, q, x, None))
        return self.norm_ffn(x + self.ffn(x))


@dataclass
class _Scale:
    """One scale's voxels: coordinates at the level, the fine voxels' parent rows, the
    panoptic features and their positional encoding."""

    coords: Tensor  # (N_s, 3) int64 local indices of the level
    parent: Tensor | None  # (N_fine,) int64 row of each fine voxel; None at the fine scale
    feats: Tensor  # (N_s, D)
    pos: Tensor  # (N_s, D)


class PanopticHead(nn.Module):
    """Panoptic segmentation of a fragment's occupied fine voxels.

    Args:
        voxel_channels: feature channels of the recon levels, coarse / medium / fine.
        image_channels: backbone channels at strides 4 / 8 / 16 (the backbone's order).
        config: sizes, thresholds and loss weights.

    forward(inp, features, recon) -> PanopticOutput
        inp: the fragment (poses, intrinsics of the full images, FBV).
        features: backbone maps [(V, C4, H/4, W/4), (V, C8, ., .), (V, C16, ., .)]; not
            read when `features_from == "voxels"`.
        recon: the three levels, coarse first; segments `recon.fine`'s occupied voxels.
        Returns coords, the segmentation of the final decoder output (always computed,
        without gradient, by `panoptic_inference`) and every decoder output's class /
        mask logits (L + 1 of each) for `panoptic_loss`.
    """

    def __init__(self, voxel_channels: tuple[int, int, int],
                 image_channels: tuple[int, int, int],
                 config: PanopticConfig = PanopticConfig(),
                 external_view_logits: bool = False) -> None:
        """`external_view_logits`: the semantic cue's per-view logits come from outside
        (the cue network, `eprecon.model.mono`), given to `forward`; no image head of
        its own is built."""
        super().__init__()
        if len(voxel_channels) != 3 or len(image_channels) != 3:
            raise ValueError("voxel_channels and image_channels need 3 entries each")
        self.config = config
        cfg = config
        d = cfg.hidden
        self.use_voxels = cfg.features_from in ("both", "voxels")
        self.use_images = cfg.features_from in ("both", "images")
        # Only the scales some block attends, plus the fine one (mask features), are built
        # and computed.
        self.scales = tuple(sorted({b % 3 for b in range(cfg.num_blocks)} | {2}))
        self.register_buffer("pe_matrix",
                             gaussian_fourier_matrix(cfg.pe_dims, cfg.pe_scale, cfg.pe_seed))
        self.pe_proj = nn.Linear(cfg.pe_dims, d)
        self.voxel_proj = nn.ModuleDict()
        self.image_attn = nn.ModuleDict()
        self.fuse = nn.ModuleDict()
        self.fuse_norm = nn.ModuleDict()
        parts = int(self.use_voxels) + int(self.use_images)
        for s in self.scales:
            key = str(s)
            if self.use_voxels:
                self.voxel_proj[key] = nn.Linear(voxel_channels[s], d)
            if self.use_images:
                stride = SCALE_STRIDES[s]
                c_img = image_channels[_BACKBONE_STRIDES.index(stride)]
                self.image_attn[key] = VoxelImageAttention(
                    c_img, d, cfg.heads, cfg.num_points, cfg.max_offset_px, stride,
                    cfg.max_depth_m)
            self.fuse[key] = nn.Linear(parts * d, d)
            self.fuse_norm[key] = nn.LayerNorm(d)
        self.level_embed = nn.Parameter(torch.zeros(3, d))
        nn.init.normal_(self.level_embed, std=0.02)
        self.query_feat = nn.Embedding(cfg.num_queries, d)
        self.query_pos = nn.Embedding(cfg.num_queries, d)
        self.blocks = nn.ModuleList([DecoderBlock(d, cfg.heads, cfg.ffn)
                                     for _ in range(cfg.num_blocks)])
        self.mask_features = nn.Linear(d, d)
        self.semantic_head = (nn.Linear(d, cfg.num_classes) if cfg.semantic_weight > 0
                              else None)
        self.view_head: SemanticHead2D | None = None
        self.external_view_logits = bool(external_view_logits)
        self.uses_semantic_cue = bool(cfg.semantic_cue and self.use_images)
        if self.uses_semantic_cue:
            if not self.external_view_logits:
                self.view_head = SemanticHead2D(
                    image_channels[0], cfg.num_classes,
                    context_channels=image_channels[2] if cfg.semantic_cue_context else 0)
            # Weight of the views' log-probabilities in the voxel logits; starts at 1 so
            # that a head trained on images alone (stage 1) labels voxels by itself.
            self.cue_gain = nn.Parameter(torch.ones(()))
        self.decoder_norm = nn.LayerNorm(d)
        self.class_head = nn.Linear(d, cfg.num_classes + 1)
        self.mask_embed = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True),
                                        nn.Linear(d, d), nn.ReLU(inplace=True),
                                        nn.Linear(d, d))

    # -- features -----------------------------------------------------------------------
    def positional_encoding(self, coords: Tensor, grid: VoxelGrid, fbv: VoxelGrid) -> Tensor:
        """(N, D) encoding of (N, 3) voxel indices of `grid` (a level over `fbv`)."""
        origin = torch.tensor(grid.origin_m, dtype=torch.float64, device=coords.device)
        fbv_origin = torch.tensor(fbv.origin_m, dtype=torch.float64, device=coords.device)
        extent = torch.tensor(fbv.extent_m, dtype=torch.float64, device=coords.device)
        # Voxel centres in FBV-frame metres over the FBV extent: [0, 1] inside the FBV.
        centres = origin - fbv_origin + (coords.double() + 0.5) * grid.voxel_size_m
        return self.pe_proj(fourier_encode((centres / extent).float(), self.pe_matrix))

    def _scale(self, s: int, coords: Tensor, parent: Tensor | None, voxel_feats: Tensor,
               level: LevelOutput, inp: FragmentInput, features: list[Tensor]) -> _Scale:
        key = str(s)
        pos = self.positional_encoding(coords, level.grid, inp.fbv)
        parts: list[Tensor] = []
        voxel_part = None
        if self.use_voxels:
            voxel_part = self.voxel_proj[key](voxel_feats)
            parts.append(voxel_part)
        if self.use_images:
            query = pos if voxel_part is None else voxel_part + pos
            stride = SCALE_STRIDES[s]
            maps = features[_BACKBONE_STRIDES.index(stride)]
            centres = level.grid.centers(coords).to(query.device)
            parts.append(self.image_attn[key](query, centres, maps, inp))
        fused = self.fuse_norm[key](self.fuse[key](torch.cat(parts, dim=-1)))
        return _Scale(coords, parent, fused, pos)

    def _predict(self, x: Tensor, mask_feats: Tensor) -> tuple[Tensor, Tensor]:
        h = self.decoder_norm(x)
        return self.class_head(h), self.mask_embed(h) @ mask_feats.T

    # -- forward --------------------------------------------------------------------------
    def view_semantics(self, features: list[Tensor]) -> Tensor | None:
        """(V, C, h, w) per-pixel class logits at stride 4, or None without the cue."""
        if self.view_head is None:
            return None
        return self.view_head(features[0], features[2] if self.view_head.context else None)

    def forward(self, inp: FragmentInput, features: list[Tensor], recon: ReconOutput,
                view_logits: Tensor | None = None) -> PanopticOutput:
        """`view_logits`: `view_semantics(features)`, computed here when not given."""
        cfg = self.config
        if len(recon.levels) != 3:
            raise ValueError(f"the panoptic head needs 3 levels, got {len(recon.levels)}")
        if self.use_images and len(features) != 3:
            raise ValueError("features must be the backbone's maps at strides 4 / 8 / 16")
        fine = recon.fine
        occ = torch.nonzero(fine.occupied).squeeze(1)
        coords_f = fine.coords[occ]
        scales: dict[int, _Scale] = {}
        for s in self.scales:
            level = recon.levels[s]
            if s == 2:
                coords, parent, feats = coords_f, None, fine.feats[occ]
            else:
                ratio = level.grid.voxel_size_m / fine.grid.voxel_size_m
                factor = round(ratio)
                if factor < 1 or abs(ratio - factor) > 1e-6:
                    raise ValueError(f"level {s} does not nest over the fine level")
                coords, parent = unique_coords(parent_coords(coords_f, factor))
                feats = gather_level_features(level, coords)
            scales[s] = self._scale(s, coords, parent, feats, level, inp, features)
        mask_feats = self.mask_features(scales[2].feats)

        x = self.query_feat.weight
        query_pos = self.query_pos.weight
        class_logits, mask_logits = [], []
        cls, masks = self._predict(x, mask_feats)
        class_logits.append(cls)
        mask_logits.append(masks)
        for b, block in enumerate(self.blocks):
            sc = scales[b % 3]
            allowed = pooled_attention_mask(masks, sc.parent, sc.coords.shape[0],
                                            cfg.mask_threshold)
            x = block(x, query_pos, sc.feats + self.level_embed[b % 3], sc.pos, allowed)
            cls, masks = self._predict(x, mask_feats)
            class_logits.append(cls)
            mask_logits.append(masks)
        semantic, instance, labels, scores = panoptic_inference(cls, masks, cfg)
        sem_logits = (self.semantic_head(scales[2].feats) if self.semantic_head is not None
                      else None)
        if sem_logits is not None and self.uses_semantic_cue:
            if view_logits is None:
                if self.external_view_logits:
                    raise ValueError("this head's semantic cue takes the views' logits from "
                                     "the cue network: pass view_logits")
                view_logits = self.view_semantics(features)
            assert view_logits is not None
            views = project_to_views(fine.grid.centers(coords_f).to(view_logits.device),
                                     inp.world_from_cam, inp.intrinsics,
                                     tuple(view_logits.shape[-2:]), _BACKBONE_STRIDES[0],
                                     cfg.max_depth_m)
            probs = semantic_cue_probs(view_logits, views, recon.depth_m)
            sem_logits = sem_logits + self.cue_gain * torch.log(probs + 1e-4)
        if cfg.semantic_from == "voxels" and sem_logits is not None:
            semantic, instance, labels, scores = voxel_semantic_panoptic(
                sem_logits, instance, scores)
            if cfg.component_min_voxels > 0:
                conf = torch.softmax(sem_logits.detach().float(), -1).amax(-1)
                semantic, instance, labels, scores = component_instances(
                    coords_f, semantic, instance, labels, scores, conf,
                    cfg.component_min_voxels, cfg.component_by_class)
        return PanopticOutput(coords_f, semantic, instance, labels, scores,
                              class_logits, mask_logits, sem_logits)
