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

Modules: `config` (`PanopticConfig`, the class vocabulary), `decoder` (positional
encoding, masked attention, the deformable voxel-to-image attention, the decoder block),
`head` (`PanopticHead`), `inference` (post-processing: `panoptic_inference`,
`voxel_semantic_panoptic`, `component_instances`), `losses` (`target_segments`,
`panoptic_loss`).
"""

from eprecon.model.panoptic.config import (
    FeaturesFrom,
    PanopticConfig,
    SemanticFrom,
    nyu40_to_train_tensor,
)
from eprecon.model.panoptic.config import _nyu_lut as _nyu_lut
from eprecon.model.panoptic.decoder import (
    DecoderBlock,
    VoxelImageAttention,
    fourier_encode,
    gaussian_fourier_matrix,
    masked_attention,
    pooled_attention_mask,
)
from eprecon.model.panoptic.head import (
    SCALE_STRIDES,
    PanopticHead,
    gather_level_features,
    unique_coords,
)
from eprecon.model.panoptic.inference import (
    component_instances,
    panoptic_inference,
    voxel_semantic_panoptic,
)
from eprecon.model.panoptic.losses import bce_loss, dice_loss, panoptic_loss, target_segments

__all__ = [
    "SCALE_STRIDES",
    "DecoderBlock",
    "FeaturesFrom",
    "PanopticConfig",
    "PanopticHead",
    "SemanticFrom",
    "VoxelImageAttention",
    "bce_loss",
    "component_instances",
    "dice_loss",
    "fourier_encode",
    "gather_level_features",
    "gaussian_fourier_matrix",
    "masked_attention",
    "nyu40_to_train_tensor",
    "panoptic_inference",
    "panoptic_loss",
    "pooled_attention_mask",
    "target_segments",
    "unique_coords",
    "voxel_semantic_panoptic",
]
