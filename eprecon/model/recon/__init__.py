"""Coarse-to-fine surface reconstruction with GRU fusion into the scene state (EPRecon,
Sec. III-C "Surface Reconstruction", after NeuralRecon).

Three levels over the fragment's FBV, 16 / 8 / 4 cm for a 4 cm FBV. At each level:

1. Voxels: the depth prior's coarse voxels at level 0; at the finer levels the 8 children
   of every voxel the previous level predicted occupied (logit > threshold). In training,
   with ground truth given and `train_with_gt_occupancy`, the children of ground-truth
   occupied voxels are added (teacher forcing), so that the fine levels see the surface
   while the coarse occupancy is still poor.
2. Features: every voxel centre is projected into every view at the level's image stride
   and the bilinear feature samples are averaged over the views that see it ("the average
   pixel features"), with the view count as one more feature. From level 1 on, the parent
   voxel's features, TSDF and occupancy logit are appended (nearest-neighbour upsampling,
   as in the paper). A linear layer maps this to the level's channels.
3. Sparse 3D network: submanifold residual blocks, optionally one strided down / transposed
   up stage back onto the same voxels for a larger receptive field.
4. GRU fusion (a sparse 3D conv-GRU, NeuralRecon's "GRUFusion"): the level's hidden state
   from earlier fragments is looked up at the current voxels through global lattice
   coordinates (zeros where the scene has none), updated by the GRU, and written back.
5. Heads: MLPs give an occupancy logit and a TSDF (tanh, in units of the level's
   truncation).

The scene state (`ReconState`) is an input and an output; nothing is kept on the module.
Its coordinates are global (`local + lattice_offset(grid)`), unique, and, as this package
writes them, sorted by `encode_coords` key, so that looking the current voxels up and
merging them in costs a binary search per current voxel and one pass over the state, never
a sort of the whole scene (an unsorted state from elsewhere is sorted once).

Modules: `config` (`ReconConfig`), `voxels` (image features of voxels, the depth cue's
vote, the next level's voxels), `state` (scene state lookups and merges), `layers` (the
sparse 3D network of a level), `coarse_to_fine` (`CoarseToFineRecon`), `losses`
(`recon_losses`).
"""

from eprecon.model.recon.coarse_to_fine import CoarseToFineRecon
from eprecon.model.recon.config import BACKBONE_STRIDES, ReconConfig
from eprecon.model.recon.layers import (
    ReconLevel,
    SparseConvGRU,
    SparseResBlock,
    SparseUStage,
    VoxelBatchNorm,
)
from eprecon.model.recon.losses import recon_losses
from eprecon.model.recon.state import IndexedState, gather_state, update_state
from eprecon.model.recon.voxels import (
    backproject_features,
    blend_cue_tsdf,
    cap_parents,
    clean_coords,
    cue_vote,
    select_children,
)

__all__ = [
    "BACKBONE_STRIDES",
    "CoarseToFineRecon",
    "IndexedState",
    "ReconConfig",
    "ReconLevel",
    "SparseConvGRU",
    "SparseResBlock",
    "SparseUStage",
    "VoxelBatchNorm",
    "backproject_features",
    "blend_cue_tsdf",
    "cap_parents",
    "clean_coords",
    "cue_vote",
    "gather_state",
    "recon_losses",
    "select_children",
    "update_state",
]
