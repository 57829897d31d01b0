"""The panoptic head's configuration and its class vocabulary (ScanNet-20 training ids
and their NYU40 ids as tensors)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from eprecon.config import check_choices
from eprecon.data.labels import SCANNET20_IDS

# What the panoptic features are made of (`PanopticConfig.features_from`).
FeaturesFrom = Literal["both", "voxels", "images"]
# Where a voxel's class comes from (`PanopticConfig.semantic_from`).
SemanticFrom = Literal["queries", "voxels"]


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
        run_queries: in eval mode, run the mask-transformer queries (the paper's
            instances); False: skip them, the voxels' classes from the semantic head alone
            and no fragment instances (needs semantic_from "voxels"), for a model whose
            scene takes its instances from connected components
            (`eprecon.fusion.regroup`). Training always runs them.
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
    run_queries: bool = True

    def __post_init__(self) -> None:
        check_choices(self)
        if not self.run_queries and self.semantic_from != "voxels":
            raise ValueError("run_queries=False needs semantic_from='voxels' (the "
                             "classes must come from somewhere)")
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
