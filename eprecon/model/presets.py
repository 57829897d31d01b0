"""The one registry of network sizes.

- `paper`: the paper's sizes (640 x 480 images, 96^3 FBV at 4 cm, MnasNet-1.0 channels
  24 / 40 / 80, recon channels 96 / 48 / 24, 80 queries, 6 decoder blocks, hidden 48).
- `cpu`: the preset we ship, sized to train on a 2-core CPU and run in real time there.
  Changes from `paper`, and why: images at 320 x 240 (the backbone's cost is ~4x lower and
  decides whether training fits a few CPU hours: 0.3 s vs 2.0 s per step); recon
  channels 48 / 24 / 16 (the fine level's sparse convs dominate inference); 40 queries
  and 3 decoder blocks, one per scale (a room fragment holds far fewer than 80 segments,
  and the fine-scale masked attention is the head's main cost); 16 similarity channels
  and 2 deformable points in the depth prior (its budget is 15% of a fragment); occupancy
  bands of 0.5 truncation at the coarse and medium levels (the finer level gets half the
  voxels and still covers every fine voxel within ~8 cm of the surface) and training-time
  caps of 24576 / 49152 voxels at the medium / fine levels (NeuralRecon's TRAIN_NUM_SAMPLE;
  a step then takes ~2.6 s on 2 threads instead of 12-30 s); occupancy also trained on
  unobserved voxels, as empty (`ReconConfig.unobserved_as_empty`: fewer voxels behind
  walls, so fewer children); an auxiliary per-voxel semantic head whose classes label the
  voxels (`PanopticConfig.semantic_weight` / `semantic_from`: the set loss alone trains
  the voxel features too slowly for a few CPU hours of training); a depth cue, beyond the paper
  (`ReconConfig.depth_cue`, `eprecon.model.depth_cue`: per-view depth from a small head on
  the stride-4 features, supervised by the training set's depth images, gives each voxel
  the TSDF the views' depths imply; a backbone trained from scratch in a few CPU hours does not
  learn geometry from the 3D losses alone); a semantic cue, beyond the paper
  (`PanopticConfig.semantic_cue`, `eprecon.model.semantic_cue`: per-pixel classes from a
  small head on the stride-4 features, supervised by the training set's label images,
  averaged over the views that see a voxel and added as log-probabilities to the voxel
  semantic head's logits: with the 3D losses alone the head labelled almost every voxel
  wall or floor, mIoU 1.6 on held-out rooms); instances also from connected components
  of one thing class among the voxels no query claims (`component_min_voxels`: the
  queries, trained for a few CPU hours, gave no instance at all on held-out rooms); both
  semantic losses class-balanced (`semantic_balance` 0.5: with plain cross-entropy the
  heads learn walls and floor only); the semantic cue's image head also reads the
  stride-16 features (`semantic_cue_context`, zero-initialised: the stride-4 map's
  receptive field is smaller than a chair; no gain measured: a head-only
  run of 600 steps on frozen features, val 2D mIoU 5.9 -> 6.9, 3D mIoU unchanged); at
  inference a voxel passes children only where its own predicted |TSDF| is below 0.54
  (coarse) / 0.6 (medium) of its truncation (`ReconConfig.child_max_abs_tsdf`: a coarse
  voxel whose TSDF puts the surface more than 26 cm away cannot hold the medium level's
  12 cm band; the medium limit is tighter than its geometric bound, 0.79, chosen on a
  validation room at the same F-score; on the semantic-cue weights of 2026-12-17 the fine
  voxels a fragment fell from ~64k to 31-45k, 3.1 s -> 1.6-1.8 s); the semantic cue's
  classes come from a separate small image network (`mono`, `eprecon.model.mono`: MnasNet-0.5 FPN at
  180 x 240, trained on single views' label images, `eprecon train --stage mono`; the
  main backbone's head labelled only walls and floor), whose depth head is left out
  (trained on the same views its depth did not generalise: validation log-depth L1
  0.22-0.25, against 0.25 for a constant 2 m); with RGB-D input
  (`FragmentInput.depth_m`: a sensor's, or monocular, by default, the keyframes'
  plane-sweep depth from their neighbouring frames, `eprecon.geometry.mvs`) the
  measured depth votes in every level's occupancy (`sensor_cue_gain`) and every
  level's TSDF moves 3/4 of the way to the one it implies (`sensor_tsdf_weight`): the
  trained levels barely read the depth cue, so without the vote a perfect depth changes
  little. Both were chosen on the validation rooms (2026-12-17: plane-sweep depth, F 0.51
  without the TSDF blend, 0.659 with it at the fine level alone; gains (32, 64, 8)
  0.659, (16, 32, 8) 0.664, (8, 16, 8) 0.669, (4, 8, 8) 0.613; with the depth images,
  (32, 64, 4) 0.873 and (8, 16, 8) 0.864); the blend at the coarse and medium levels
  leaves F as it is (0.668) and lets `child_max_abs_tsdf` read the measured geometry
  (without the blend the limits cost F: 0.521), so fewer voxels reach the finer levels.
  The FBV and voxel sizes are the paper's, so geometry and ground truth are shared.
- `tiny`: for tests: every part present, everything small.
"""

from __future__ import annotations

from eprecon.model.backbone import BackboneConfig
from eprecon.model.depth_prior import DepthPriorConfig
from eprecon.model.mono import MonoConfig
from eprecon.model.network import ModelConfig
from eprecon.model.panoptic import PanopticConfig
from eprecon.model.recon import ReconConfig

PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(
        name="paper",
        image_size=(480, 640),
        backbone=BackboneConfig(width_mult=1.0),
        depth_prior=DepthPriorConfig(channels=32, num_points=4, conv_channels=(32, 32)),
        recon=ReconConfig(channels=(96, 48, 24)),
        panoptic=PanopticConfig(num_queries=80, num_blocks=6, hidden=48, heads=8, ffn=192),
    ),
    "cpu": ModelConfig(
        name="cpu",
        image_size=(240, 320),
        backbone=BackboneConfig(width_mult=1.0),
        depth_prior=DepthPriorConfig(channels=16, num_points=2, conv_channels=(16, 16)),
        recon=ReconConfig(channels=(48, 24, 16), occupancy_band=(0.5, 0.5, 1.0),
                          train_max_voxels=(None, 24576, 49152), unobserved_as_empty=True,
                          depth_cue=True, child_max_abs_tsdf=(0.54, 0.6),
                          sensor_cue_gain=(8.0, 16.0, 8.0),
                          sensor_tsdf_weight=(0.75, 0.75, 0.75)),
        panoptic=PanopticConfig(num_queries=40, num_blocks=3, hidden=32, heads=4, ffn=128,
                                pe_dims=32, semantic_weight=0.5, semantic_from="voxels",
                                semantic_cue=True, semantic_cue_context=True,
                                component_min_voxels=40, semantic_balance=0.5),
        mono=MonoConfig(depth=False),
    ),
    "tiny": ModelConfig(
        name="tiny",
        image_size=(48, 64),
        fbv_dims=(16, 16, 16),
        backbone=BackboneConfig(width_mult=0.5, repeats=(1, 1, 1)),
        depth_prior=DepthPriorConfig(channels=8, num_points=2, conv_channels=(8,)),
        recon=ReconConfig(channels=(16, 8, 8), depth_cue=True),
        panoptic=PanopticConfig(num_queries=8, num_blocks=3, hidden=16, heads=2, ffn=32,
                                pe_dims=16, semantic_weight=0.5, semantic_cue=True),
    ),
}


def get_preset(name: str) -> ModelConfig:
    """A preset by name; ValueError naming the choices otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown model preset {name!r}; choose from "
                         f"{', '.join(PRESETS)}") from None
