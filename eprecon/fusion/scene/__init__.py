"""The global panoptic scene, built fragment by fragment: `fuse(state, fragment) -> state`.

The scene is a sparse TSDF on the global lattice of the fine voxel size (voxel g covers
[g, g + 1) * voxel_size_m in world metres, see `eprecon.model.types`), held as columns over
voxel keys (`encode_coords` of the global coordinates) in increasing order, plus a table of
the instances found so far. Nothing is kept anywhere else: `fuse` takes a `SceneState` and a
`FragmentResult` and returns a new `SceneState` (the inputs are never modified) and a
`SceneDelta` saying what changed, so that the mesh can be updated block by block
(`eprecon.fusion.mesh`).

Geometry. A fragment's fine level predicts a TSDF for every voxel it worked on (`coords`),
and occupancy (logit > `occ_threshold`). Its occupied voxels enter the scene; with
`combine="replace"` (the default) the fragment's values replace the scene's at those voxels
and its predicted-free voxels are removed from the scene, with `combine="average"` the
occupied voxels are averaged into the scene (running mean, weight capped) and free
predictions are ignored. Voxels the fragment did not predict are never touched.

Labels. In both modes the newest fragment's semantic class and instance replace the
scene's at every voxel it predicts occupied (the panoptic head, too, saw the fused
history); voxels it predicts occupied but leaves unlabelled get class 0 and instance 0.
Beside them the scene sums, per voxel, the class probabilities (softmax of the voxel
semantic head, `PanopticOutput.semantic_logits`) of every fragment that predicted it
occupied and labelled it (`SceneState.class_votes`; beyond the paper): each fragment sees
a voxel from other views, and the published scene takes its class from the summed
evidence (`SceneConfig.vote_classes`, `eprecon.fusion.regroup.vote_classes`).

Instances (the paper's rule: same class and voxel IoU > 0.05). For each fragment-local thing
instance A, the scene's instances it overlaps are found by looking A's voxel keys up in the
scene's sorted keys (a binary search per key) and counting the global ids hit, so the work
is linear in A's voxels (times log of the scene size) and independent of how many instances
the scene holds: no pairwise voxel-distance matrix, no loop over the map's instances (which
is what the released code does, the inefficiency the paper names). IoU = |A n B| / |A u B|
with |B| from the instance table, which `fuse` keeps up to date from the voxels it touches.
A merges into its best same-class candidate above the threshold (or, with
`merge_containment`, one that holds most of A: see `SceneConfig`), else it becomes a new
global instance. Stuff (wall, floor) carries instance 0 and never becomes an instance.

IoU is counted on cells of `iou_factor` fine voxels per axis (1: the fine voxels; 2: 8 cm
cells for 4 cm voxels): a cell belongs to an instance when any of its fine voxels does. Two
fragments' estimates of one surface are often a voxel apart, which a fine-voxel IoU counts
as no overlap at all; coarser cells make the rule robust to that.

Modules: `config` (`SceneConfig`), `state` (`SceneState`, the instance table,
`FragmentResult`, `SceneDelta`), `integrate` (`fuse`), `instances` (instance matching and
the table's update), `keys` (sorted-key columns: lookups, cells, mesh blocks, splices).
"""

from eprecon.fusion.scene.config import SceneConfig
from eprecon.fusion.scene.integrate import fuse
from eprecon.fusion.scene.keys import block_of_keys
from eprecon.fusion.scene.state import (
    FragmentResult,
    InstanceInfo,
    InstanceMerges,
    InstanceTable,
    SceneDelta,
    SceneState,
    empty_scene,
)

__all__ = [
    "FragmentResult",
    "InstanceInfo",
    "InstanceMerges",
    "InstanceTable",
    "SceneConfig",
    "SceneDelta",
    "SceneState",
    "block_of_keys",
    "empty_scene",
    "fuse",
]
