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
a voxel from other views, and at the end of a sequence the summed evidence gives its
class (`SceneConfig.vote_classes`, `eprecon.fusion.regroup.vote_classes`).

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
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from eprecon.config import check_choices
from eprecon.data.labels import NUM_CLASSES, STUFF_IDS
from eprecon.geometry.sparse import COORD_LIMIT, decode_keys, encode_coords, find_keys
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.types import LevelOutput, PanopticOutput, lattice_offset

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

Combine = Literal["replace", "average"]
# Neighbours that connect two voxels: faces, faces and edges, faces, edges and corners.
Connectivity = Literal[6, 18, 26]

# Fragments must keep this many voxels away from the key range's edge, so that cells,
# block windows and their neighbours never wrap into a neighbouring key bit field.
_COORD_MARGIN = 256
# `SceneConfig.regroup_min_voxels` / `regroup_connectivity` when None, for components of
# one class and of any thing class (measured in the field docs; `SceneConfig.resolved`).
REGROUP_MIN_VOXELS_BY_CLASS = 1000
REGROUP_MIN_VOXELS = 200
REGROUP_CONNECTIVITY_BY_CLASS = 26
REGROUP_CONNECTIVITY = 6


@dataclass(frozen=True)
class SceneConfig:
    """Settings of the global scene.

    Attributes:
        voxel_size_m: edge of the scene's voxels, metres; must be the fragments' fine voxel.
        trunc_voxels: truncation distance in voxels; the scene's TSDF is in units of
            `trunc_voxels * voxel_size_m` (as the fine level predicts it), in [-1, 1].
        merge_iou: a fragment instance merges into a scene instance of the same class when
            their IoU (of cells, see `iou_factor`) exceeds this, in [0, 1) (paper: 0.05).
        merge_containment: ... or when at least this fraction (0, 1] of the fragment
            instance's cells lie on the scene instance (None: off, the paper's IoU rule
            alone; not a default that depends on other fields). A fragment
            that sees only the edge of a large object predicts a sliver whose IoU with the
            whole object is tiny although every voxel of it lies on the object; the
            paper's rule makes it a new instance (6 of 24 objects split so in a benchmark
            scene). Among the candidates that pass, the highest IoU wins.
        iou_factor: IoU is counted on cells of this many fine voxels per axis, 1..8
            (1: fine voxels).
        combine: "replace": the newest fragment's values replace the scene's at every voxel
            it predicts (occupied: set, free: removed). The fine level's GRU has already
            fused the scene's history at these voxels into its prediction (and was trained
            so), so averaging again would count history twice and pull towards stale
            estimates; this is NeuralRecon's behaviour. "average": running weighted mean of
            the TSDF over fragments, for predictions that were not fused with history.
        max_weight: cap of the per-voxel weight (fragments seen, >= 1) in "average", so the
            scene stays able to change; also caps the count kept in "replace".
        occ_threshold: a fragment voxel is occupied when its occupancy logit exceeds this
            (0: probability 0.5).
        block_voxels: edge of the mesh blocks, voxels, >= 4 (see `eprecon.fusion.mesh`).
        stuff_ids: NYU40 ids that never become instances (wall, floor).
        regroup_min_voxels: at the end of a sequence the instances are rebuilt from the
            connected components of the scene's thing voxels of at least this many
            voxels (`eprecon.fusion.regroup`; beyond the paper); 0: the fragment-wise
            instances stay (the paper). None (default; `resolved`):
            `REGROUP_MIN_VOXELS_BY_CLASS` (1000) when the components are of one class
            (refined classes, see `regroup_by_class`), else `REGROUP_MIN_VOXELS` (200).
            Measured on 18 unseen
            rooms (2026-12-18, refined classes, 26 neighbours, `island_max_voxels` 100):
            200 -> 1000 gave PQ 25.1 -> 30.9, AP50 0.397 -> 0.367: small components are
            mostly pieces of objects (on 8 of those rooms, of the components of 200
            voxels or more, 6 of the 37 that matched an object were under 1000 voxels,
            68 of the 106 that matched none); 1500: PQ 32.6, AP50 0.355. With unrefined
            classes (6 neighbours, no islands) 1000 lowered PQ 19.2 -> 18.1.
        regroup_connectivity: neighbours that connect voxels there: 6, 18 or 26; None
            (default; `resolved`): 26 for components of one class, else 6. Measured on
            18 unseen
            rooms (2026-12-18, 1000 voxels): of one class (islands 100) 6 gave PQ 27.7
            and AP50 0.318, 26 PQ 30.9 and AP50 0.367 (an object's parts that touch only
            at an edge join); of any class (no refiner, no islands) 6 gave PQ 18.1 and
            AP50 0.154, 26 PQ 14.4 and 0.117 (touching objects of different classes
            join).
        regroup_by_class: whether those components join voxels of one class only (True)
            or thing voxels of any class (False); None (default; `resolved`): of one class
            when the classes were refined (`refine_classes` and a model with a refiner),
            else of any. Measured on 6 validation rooms (2026-12-18, 80 voxels a component): with
            the cue network's classes one class only gave AP50 0.186 -> 0.189 but PQ
            14.0 -> 7.8 (noisy classes break objects into pieces); with refined classes
            AP50 0.151 -> 0.297 and PQ 15.5 -> 14.6 (touching objects of different
            classes no longer join).
        floor_band_voxels: at the end of a sequence voxels within this many voxels of
            the floor's height whose surface faces up become floor, and floor labels well
            above it are replaced (`eprecon.fusion.regroup.floor_by_height`); 0: off.
            Needs +z up: callers set 0 when the poses' up axis is unknown.
        refine_classes: at the end of a sequence, before the floor rule, the voxels'
            classes are predicted again from their context by the model's scene refiner
            when it has one (`eprecon.fusion.regroup.refine_classes`; beyond the paper).
            Needs +z up (heights above the floor): callers set False when the poses' up
            axis is unknown.
        vote_classes: at the end of a sequence, first of all, each voxel takes the class
            of its summed class probabilities (`SceneState.class_votes`) instead of the
            newest fragment's (`eprecon.fusion.regroup.vote_classes`; voxels no fragment
            gave probabilities keep theirs). Measured on 6 validation rooms (2026-12-18):
            voxel mIoU of the cue network's classes 20.1 (newest fragment) -> 21.5; with
            the shipped refiner after them, benchmark mIoU 25.8 -> 26.7, AP50 0.297 ->
            0.294, PQ 16.3 -> 16.0.
        island_max_voxels: at the end of a sequence, after the floor rule, 6-connected
            islands of one class smaller than this (voxels) take the class of the voxels
            around them (`eprecon.fusion.regroup.absorb_islands`); 0: off.

    The three `regroup_*` fields may be None for "depends": on each other and on
    whether the scene's classes were refined, which only a sequence's end knows;
    `resolved(refined)` spells them out, and the end of a sequence reads that.
    """

    voxel_size_m: float = 0.04
    trunc_voxels: float = 3.0
    merge_iou: float = 0.05
    merge_containment: float | None = 0.5
    iou_factor: int = 1
    combine: Combine = "replace"
    max_weight: float = 64.0
    occ_threshold: float = 0.0
    block_voxels: int = 16
    stuff_ids: tuple[int, ...] = STUFF_IDS
    regroup_min_voxels: int | None = None
    regroup_connectivity: Connectivity | None = None
    regroup_by_class: bool | None = None
    floor_band_voxels: int = 2
    refine_classes: bool = True
    vote_classes: bool = True
    island_max_voxels: int = 100

    def __post_init__(self) -> None:
        check_choices(self)
        if not (self.voxel_size_m > 0 and math.isfinite(self.voxel_size_m)):
            raise ValueError(f"voxel_size_m must be positive, got {self.voxel_size_m}")
        if not (self.trunc_voxels > 0 and math.isfinite(self.trunc_voxels)):
            raise ValueError(f"trunc_voxels must be positive, got {self.trunc_voxels}")
        if not 0.0 <= self.merge_iou < 1.0:
            raise ValueError(f"merge_iou must lie in [0, 1), got {self.merge_iou}")
        if self.merge_containment is not None and not 0.0 < self.merge_containment <= 1.0:
            raise ValueError(f"merge_containment must lie in (0, 1] or be None, got "
                             f"{self.merge_containment}")
        if isinstance(self.iou_factor, bool) or not isinstance(self.iou_factor, int) \
                or not 1 <= self.iou_factor <= 8:
            raise ValueError(f"iou_factor must be an int in [1, 8], got {self.iou_factor!r}")
        if not self.max_weight >= 1.0:
            raise ValueError(f"max_weight must be >= 1, got {self.max_weight}")
        if not math.isfinite(self.occ_threshold):
            raise ValueError(f"occ_threshold must be finite, got {self.occ_threshold}")
        if isinstance(self.block_voxels, bool) or not isinstance(self.block_voxels, int) \
                or self.block_voxels < 4:
            raise ValueError(f"block_voxels must be an int >= 4, got {self.block_voxels!r}")
        if self.regroup_min_voxels is not None and (isinstance(
                self.regroup_min_voxels, bool) or not isinstance(
                self.regroup_min_voxels, int) or self.regroup_min_voxels < 0):
            raise ValueError(f"regroup_min_voxels must be an int >= 0 or None, got "
                             f"{self.regroup_min_voxels!r}")
        if self.regroup_by_class is not None and not isinstance(self.regroup_by_class, bool):
            raise ValueError(f"regroup_by_class must be True, False or None, got "
                             f"{self.regroup_by_class!r}")
        if isinstance(self.floor_band_voxels, bool) or not isinstance(
                self.floor_band_voxels, int) or self.floor_band_voxels < 0:
            raise ValueError(f"floor_band_voxels must be an int >= 0, got "
                             f"{self.floor_band_voxels!r}")
        if isinstance(self.island_max_voxels, bool) or not isinstance(
                self.island_max_voxels, int) or self.island_max_voxels < 0:
            raise ValueError(f"island_max_voxels must be an int >= 0, got "
                             f"{self.island_max_voxels!r}")
        for name in ("refine_classes", "vote_classes"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")
        object.__setattr__(self, "stuff_ids", tuple(int(i) for i in self.stuff_ids))

    def resolved(self, refined: bool) -> SceneConfig:
        """This config with the `regroup_*` fields spelled out for a scene whose classes
        were refined (`refined`: the model's scene refiner ran, `refine_classes`) or
        not: `regroup_by_class` `refined` when None, then `regroup_min_voxels` and
        `regroup_connectivity` those of components of one class or of any thing class
        when None. A resolved config resolves to itself."""
        by_class = refined if self.regroup_by_class is None else self.regroup_by_class
        size = self.regroup_min_voxels
        if size is None:
            size = REGROUP_MIN_VOXELS_BY_CLASS if by_class else REGROUP_MIN_VOXELS
        conn = self.regroup_connectivity
        if conn is None:
            conn = REGROUP_CONNECTIVITY_BY_CLASS if by_class else REGROUP_CONNECTIVITY
        return dataclasses.replace(self, regroup_by_class=by_class, regroup_min_voxels=size,
                                   regroup_connectivity=conn)

    @classmethod
    def for_poses(cls, voxel_size_m: float, z_up: bool) -> SceneConfig:
        """The defaults for poses whose up axis is +z (`z_up`) or unknown: the floor rule
        (`floor_band_voxels`) and the class refiner (`refine_classes`) need +z up and are
        off otherwise."""
        return cls(voxel_size_m=voxel_size_m,
                   floor_band_voxels=cls.floor_band_voxels if z_up else 0,
                   refine_classes=z_up)

    @property
    def trunc_m(self) -> float:
        """The truncation distance, metres (TSDF 1 means this far in front of a surface)."""
        return self.trunc_voxels * self.voxel_size_m

    def lattice(self) -> VoxelGrid:
        """The global lattice as a grid: voxel g's centre at (g + 0.5) * voxel_size_m.

        Its `dims` are a placeholder (1, 1, 1); use it where only origin and voxel size
        matter (e.g. `transfer_sparse_voxel_attributes`).
        """
        return VoxelGrid((0.0, 0.0, 0.0), self.voxel_size_m, (1, 1, 1))


@dataclass(frozen=True)
class InstanceInfo:
    """One row of the instance table (plain Python values)."""

    id: int
    label: int
    score: float
    voxels: int
    cells: int
    first_fragment: int
    last_fragment: int


@dataclass(frozen=True, eq=False)
class InstanceTable:
    """The scene's instances, one row each, in increasing id order. Columns, never changed
    in place.

    Attributes:
        ids: (I,) int64 global instance ids, > 0, strictly increasing.
        labels: (I,) int64 NYU40 class.
        scores: (I,) float32 confidence: the voxel-weighted mean of the merged fragment
            instances' scores.
        voxels: (I,) int64 scene voxels that carry the id.
        cells: (I,) int64 IoU cells (`SceneConfig.iou_factor`) holding at least one of
            those voxels; equal to `voxels` when the factor is 1.
        first_fragment, last_fragment: (I,) int64 fragment indices that first / last
            contributed to the instance.
    """

    ids: Tensor
    labels: Tensor
    scores: Tensor
    voxels: Tensor
    cells: Tensor
    first_fragment: Tensor
    last_fragment: Tensor

    @classmethod
    def empty(cls) -> InstanceTable:
        z = torch.zeros(0, dtype=torch.int64)
        return cls(z, z, torch.zeros(0, dtype=torch.float32), z, z, z, z)

    def __len__(self) -> int:
        return int(self.ids.numel())

    def rows(self, ids: Tensor) -> Tensor:
        """(M,) int64 row of each of the (M,) integer `ids`, -1 where absent."""
        return _find(self.ids, ids.to(torch.int64))

    def get(self, instance_id: int) -> InstanceInfo | None:
        """The row of one instance, or None."""
        r = int(self.rows(torch.tensor([int(instance_id)]))[0])
        if r < 0:
            return None
        return InstanceInfo(int(self.ids[r]), int(self.labels[r]), float(self.scores[r]),
                            int(self.voxels[r]), int(self.cells[r]),
                            int(self.first_fragment[r]), int(self.last_fragment[r]))

    def equals(self, other: InstanceTable) -> bool:
        return all(torch.equal(getattr(self, n), getattr(other, n)) for n in _TABLE_COLUMNS)

    def _select(self, keep: Tensor) -> InstanceTable:
        return InstanceTable(*(getattr(self, n)[keep] for n in _TABLE_COLUMNS))


_TABLE_COLUMNS = ("ids", "labels", "scores", "voxels", "cells", "first_fragment",
                  "last_fragment")


@dataclass(frozen=True, eq=False)
class SceneState:
    """The global scene. Treat as immutable: `fuse` builds new tensors, never writes these.

    Attributes:
        config: the scene's settings.
        keys: (S,) int64 `encode_coords` keys of the global voxels, strictly increasing.
        tsdf: (S,) float32 TSDF in units of `config.trunc_m`, [-1, 1].
        weight: (S,) float32 fragments that predicted the voxel occupied (capped at
            `config.max_weight`); the averaging weight in "average" mode.
        semantic: (S,) int64 NYU40 id (0 = none).
        instance: (S,) int64 global instance id (0 = none / stuff); every nonzero id is a
            row of `instances`.
        instances: the instance table.
        next_instance_id: the id the next new instance gets (ids are never reused).
        class_votes: (S, NUM_CLASSES) float32 summed class probabilities (ScanNet-20
            training order) the fragments gave each voxel; a row of zeros where none
            did. None (the default) means all zeros.
    """

    config: SceneConfig
    keys: Tensor
    tsdf: Tensor
    weight: Tensor
    semantic: Tensor
    instance: Tensor
    instances: InstanceTable
    next_instance_id: int = 1
    class_votes: Tensor | None = None

    def __post_init__(self) -> None:
        n = self.keys.shape
        if self.keys.dim() != 1 or self.keys.dtype != torch.int64:
            raise ValueError(f"keys must be (S,) int64, got {tuple(n)} {self.keys.dtype}")
        for name in ("tsdf", "weight", "semantic", "instance"):
            if getattr(self, name).shape != n:
                raise ValueError(f"{name} must have shape {tuple(n)}")
        if self.class_votes is None:
            object.__setattr__(self, "class_votes", torch.zeros(n[0], NUM_CLASSES))
        elif self.class_votes.shape != (n[0], NUM_CLASSES):
            raise ValueError(f"class_votes must have shape ({n[0]}, {NUM_CLASSES}), got "
                             f"{tuple(self.class_votes.shape)}")

    @property
    def num_voxels(self) -> int:
        return int(self.keys.numel())

    def coords(self) -> Tensor:
        """(S, 3) int64 global voxel coordinates, in key order."""
        return decode_keys(self.keys)

    def equals(self, other: SceneState) -> bool:
        """Same config, voxels, values and instances (exact)."""
        return (self.config == other.config and self.next_instance_id == other.next_instance_id
                and all(torch.equal(getattr(self, n), getattr(other, n))
                        for n in ("keys", "tsdf", "weight", "semantic", "instance",
                                  "class_votes"))
                and self.instances.equals(other.instances))


@dataclass(frozen=True, eq=False)
class FragmentResult:
    """What the network predicts for one fragment, as the scene takes it.

    Attributes:
        grid: the fragment's fine grid (FBV), origin on the fine voxel lattice.
        level: the fine `LevelOutput` on `grid`: a TSDF (units of the level's truncation)
            and occupancy logit for every voxel in `level.coords` (local, unique).
        panoptic: labels of the occupied voxels (local coords), or None (geometry only).
        fragment_index: the fragment's position in the run (recorded in the table).
        trunc_voxels: the truncation of `level.tsdf` in voxels; None: the scene's.
    """

    grid: VoxelGrid
    level: LevelOutput
    panoptic: PanopticOutput | None = None
    fragment_index: int = 0
    trunc_voxels: float | None = None


@dataclass(frozen=True, eq=False)
class InstanceMerges:
    """What became of each fragment-local instance that has occupied voxels.

    Attributes:
        local_ids: (M,) int64 fragment-local ids, increasing.
        global_ids: (M,) int64 the global id each was given.
        merged: (M,) bool True: merged into an existing instance; False: a new one.
        iou: (M,) float64 IoU with the best same-class scene instance before the fragment
            (0 where none overlaps); the merge's IoU where `merged`.
    """

    local_ids: Tensor
    global_ids: Tensor
    merged: Tensor
    iou: Tensor

    @classmethod
    def empty(cls) -> InstanceMerges:
        z = torch.zeros(0, dtype=torch.int64)
        return cls(z, z, torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.float64))

    def as_dict(self) -> dict[int, tuple[int, bool, float]]:
        """local id -> (global id, merged, iou)."""
        return {int(a): (int(g), bool(m), float(i)) for a, g, m, i in
                zip(self.local_ids, self.global_ids, self.merged, self.iou)}


@dataclass(frozen=True, eq=False)
class SceneDelta:
    """What one `fuse` changed.

    Attributes:
        changed_keys: (C,) int64 keys of the voxels set or removed, increasing.
        removed_keys: (R,) int64 the removed ones among them, increasing.
        dirty_blocks: (K, 3) int64 mesh blocks (block b holds the marching cubes whose
            minimum voxel lies in [b * B, (b + 1) * B), B = `config.block_voxels`) whose
            triangles or vertex labels may have changed, unique, in key order.
        merges: the fragment-local instances and the global ids they got.
        removed_instances: (D,) int64 global ids whose last voxel was overwritten.
        lookups: keys looked up in the scene (work done; linear in the fragment's voxels).
        candidate_pairs: (fragment instance, scene instance) pairs whose IoU was computed:
            only pairs that share a cell, however many instances the scene holds.
    """

    changed_keys: Tensor
    removed_keys: Tensor
    dirty_blocks: Tensor
    merges: InstanceMerges
    removed_instances: Tensor
    lookups: int = 0
    candidate_pairs: int = 0

    @classmethod
    def empty(cls) -> SceneDelta:
        z = torch.zeros(0, dtype=torch.int64)
        return cls(z, z, torch.zeros((0, 3), dtype=torch.int64), InstanceMerges.empty(), z)

    @property
    def is_empty(self) -> bool:
        return self.changed_keys.numel() == 0


def empty_scene(config: SceneConfig | None = None) -> SceneState:
    """A scene with no voxels and no instances."""
    z = torch.zeros(0, dtype=torch.int64)
    f = torch.zeros(0, dtype=torch.float32)
    return SceneState(config or SceneConfig(), z, f, f, z, z, InstanceTable.empty(), 1)


# -- fuse -----------------------------------------------------------------------------------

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


def block_of_keys(keys: Tensor, block_voxels: int) -> Tensor:
    """The mesh blocks a change of these voxels can affect.

    A voxel v is a corner of the marching cubes with minimum voxel v - {0, 1}^3, and a
    vertex's label comes from the corners of its cube or, for a vertex on a cube face, of
    the cube beside it (the 8 voxels around it, see `transfer_voxel_attributes`): so every
    block holding a cube with minimum voxel in v + [-2, 1]^3 may change. B >= 4 makes that
    range touch at most 2 blocks per axis, so its two ends name them all.

    Args:
        keys: (C,) int64 voxel keys.
        block_voxels: B, the block edge in voxels.
    Returns:
        (K, 3) int64 unique block coordinates, in key order.
    """
    if keys.numel() == 0:
        return torch.zeros((0, 3), dtype=torch.int64)
    c = decode_keys(keys)
    ends = torch.tensor([-2, 1], dtype=torch.int64)
    off = torch.stack(torch.meshgrid(ends, ends, ends, indexing="ij"), -1).reshape(-1, 3)
    blocks = torch.div(c[:, None, :] + off[None], block_voxels, rounding_mode="floor")
    return decode_keys(torch.unique(encode_coords(blocks.reshape(-1, 3))))


# -- internals ------------------------------------------------------------------------------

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


@dataclass(frozen=True)
class _Match:
    lut: Tensor  # (I + 1,) int64 local id -> global id (0 -> 0)
    merges: InstanceMerges
    sizes: Tensor  # (M,) int64 occupied fine voxels of each merged-or-new local instance
    scores: Tensor  # (M,) float32 their scores
    labels: Tensor  # (M,) int64 their labels
    next_id: int
    lookups: int
    candidate_pairs: int


def _match_instances(state: SceneState, keys: Tensor, local: Tensor, labels: Tensor,
                     scores: Tensor) -> _Match:
    """Global ids for the fragment's local instances (merge or new), from the old scene.

    keys (N,) sorted occupied voxel keys, local (N,) their local instance ids.
    """
    cfg = state.config
    lut = torch.zeros(labels.numel() + 1, dtype=torch.int64)
    sel = local > 0
    if not bool(sel.any()):
        return _Match(lut, InstanceMerges.empty(), lut[:0], scores[:0], lut[:0],
                      state.next_instance_id, 0, 0)
    a, vk = local[sel], keys[sel]
    present, sizes = torch.unique(a, return_counts=True)  # (M,) local ids with voxels
    # Unique (local id, cell) pairs: A's cells.
    cell_keys, cell_inv = torch.unique(_cell_keys(vk, cfg.iou_factor), return_inverse=True)
    u = cell_keys.numel()
    pair = torch.unique(a * u + cell_inv)
    pa, pc = torch.div(pair, u, rounding_mode="floor"), cell_keys[pair % u]
    size_a = torch.bincount(pa, minlength=lut.numel())  # |A| in cells, per local id
    # The scene instances in each of A's cells (each counted once per cell).
    ids = _distinct_cell_ids(state.keys, state.instance, pc, cfg.iou_factor)  # (P, f^3)
    lookups = int(ids.numel())
    hit = ids > 0
    p_a = pa[:, None].expand_as(ids)[hit]
    span = state.next_instance_id  # every scene id is < next_instance_id
    cand, inter = torch.unique(p_a * span + ids[hit], return_counts=True)
    cand_a, cand_g = torch.div(cand, span, rounding_mode="floor"), cand % span
    rows = state.instances.rows(cand_g)
    if bool((rows < 0).any()):
        raise ValueError("scene voxels carry an instance id missing from its table")
    size_b = state.instances.cells[rows]
    inter = inter.to(torch.float64)
    iou = inter / (size_a[cand_a].to(torch.float64) + size_b.to(torch.float64) - inter)
    same = state.instances.labels[rows] == labels[cand_a - 1]
    passes = iou > cfg.merge_iou
    if cfg.merge_containment is not None:
        passes = passes | (inter / size_a[cand_a].to(torch.float64) >= cfg.merge_containment)
    iou_same = torch.where(same & passes, iou, -1.0)
    # Best same-class candidate per local id (ties: the smaller global id).
    best = torch.full((lut.numel(),), -1.0, dtype=torch.float64)
    best = best.scatter_reduce(0, cand_a, iou_same, reduce="amax")
    is_best = same & (iou_same == best[cand_a])
    big = torch.iinfo(torch.int64).max
    best_g = torch.full((lut.numel(),), big, dtype=torch.int64)
    best_g = best_g.scatter_reduce(0, cand_a, torch.where(is_best, cand_g, big), reduce="amin")

    best_p, best_gp = best[present], best_g[present]
    merged = best_p >= 0.0  # some same-class candidate passed
    if cfg.merge_containment is not None:
        # Report the best same-class IoU even where no candidate passed (diagnostics).
        any_best = torch.full((lut.numel(),), -1.0, dtype=torch.float64).scatter_reduce(
            0, cand_a, torch.where(same, iou, -1.0), reduce="amax")
        best_p = torch.where(merged, best_p, any_best[present])
    n_new = int((~merged).sum())
    next_id = state.next_instance_id + n_new
    glob = best_gp.clone()
    glob[~merged] = torch.arange(state.next_instance_id, next_id, dtype=torch.int64)
    lut[present] = glob
    merges = InstanceMerges(present, glob, merged, best_p.clamp(min=0.0))
    return _Match(lut, merges, sizes, scores[present - 1], labels[present - 1], next_id,
                  lookups, int(cand.numel()))


def _update_table(table: InstanceTable, match: _Match, fragment_index: int,
                  vox_delta: tuple[Tensor, Tensor], cell_delta: tuple[Tensor, Tensor]
                  ) -> tuple[InstanceTable, Tensor]:
    m = match.merges
    scores, first, last = table.scores, table.first_fragment, table.last_fragment
    if bool(m.merged.any()):
        # Voxel-weighted running mean of the scores of everything merged so far.
        rows = table.rows(m.global_ids[m.merged])
        n = match.sizes[m.merged].to(torch.float64)
        s = match.scores[m.merged].to(torch.float64)
        add_n = torch.zeros(len(table), dtype=torch.float64).index_add(0, rows, n)
        add_sn = torch.zeros(len(table), dtype=torch.float64).index_add(0, rows, s * n)
        old_n = table.voxels.to(torch.float64)
        mean = (scores.double() * old_n + add_sn) / (old_n + add_n).clamp(min=1.0)
        scores = torch.where(add_n > 0, mean, scores.double()).float()
        touched = add_n > 0
        fi = torch.full_like(first, fragment_index)
        first = torch.where(touched, torch.minimum(first, fi), first)
        last = torch.where(touched, torch.maximum(last, fi), last)
    new = ~m.merged
    k = int(new.sum())
    zeros = torch.zeros(k, dtype=torch.int64)
    fi = torch.full((k,), fragment_index, dtype=torch.int64)
    table = InstanceTable(
        torch.cat([table.ids, m.global_ids[new]]), torch.cat([table.labels, match.labels[new]]),
        torch.cat([scores, match.scores[new]]), torch.cat([table.voxels, zeros]),
        torch.cat([table.cells, zeros]), torch.cat([first, fi]), torch.cat([last, fi]))
    voxels = _add_counts(table, table.voxels, vox_delta)
    cells = _add_counts(table, table.cells, cell_delta)
    if bool((voxels < 0).any()) or bool((cells < 0).any()):
        raise ValueError("instance counts went negative: the scene and its table disagree")
    table = InstanceTable(table.ids, table.labels, table.scores, voxels, cells,
                          table.first_fragment, table.last_fragment)
    gone = voxels == 0
    return table._select(~gone), table.ids[gone]


def _add_counts(table: InstanceTable, col: Tensor, delta: tuple[Tensor, Tensor]) -> Tensor:
    ids, d = delta
    rows = table.rows(ids)
    if bool((rows < 0).any()):
        raise ValueError("instance count change for an id missing from the table")
    return col.index_add(0, rows, d)


def _find(keys: Tensor, query: Tensor) -> Tensor:
    """(M,) int64 row of each (M,) query in the sorted (S,) `keys`, -1 where absent."""
    return find_keys(keys, query)


def _gather(col: Tensor, rows: Tensor, fill: float | int) -> Tensor:
    """col[rows] with `fill` where rows == -1 (col may be empty)."""
    if col.numel() == 0:
        return torch.full(rows.shape, fill, dtype=col.dtype)
    return torch.where(rows >= 0, col[rows.clamp(min=0)], torch.tensor(fill, dtype=col.dtype))


def _cell_keys(keys: Tensor, factor: int) -> Tensor:
    """(N,) keys of the IoU cells (`factor` voxels per axis) holding the (N,) voxel keys."""
    if factor == 1:
        return keys
    return encode_coords(torch.div(decode_keys(keys), factor, rounding_mode="floor"))


def _distinct_cell_ids(keys: Tensor, instance: Tensor, cell_keys: Tensor, factor: int
                       ) -> Tensor:
    """The instances in each cell, each once.

    Args:
        keys, instance: (S,) a scene's sorted keys and instance column.
        cell_keys: (P,) int64 cell keys.
        factor: cell edge in voxels.
    Returns:
        (P, factor^3) int64 instance ids of the cell's voxels, with absent voxels, id 0 and
        repeats within a row set to 0.
    """
    if factor == 1:
        return _gather(instance, _find(keys, cell_keys), 0)[:, None]
    r = torch.arange(factor, dtype=torch.int64)
    off = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    children = decode_keys(cell_keys)[:, None, :] * factor + off[None]
    ids = _gather(instance, _find(keys, encode_coords(children.reshape(-1, 3))), 0)
    ids = torch.sort(ids.view(-1, off.shape[0]), dim=1).values
    repeat = torch.zeros_like(ids, dtype=torch.bool)
    repeat[:, 1:] = ids[:, 1:] == ids[:, :-1]
    return torch.where(repeat, 0, ids)


def _id_count_delta(old: Tensor, new: Tensor) -> tuple[Tensor, Tensor]:
    """(ids, delta): for each nonzero id in `old` or `new`, count in new minus count in old."""
    ids = torch.cat([old, new])
    sign = torch.cat([torch.full_like(old, -1), torch.ones_like(new)])
    keep = ids > 0
    uid, inv = torch.unique(ids[keep], return_inverse=True)
    d = torch.zeros(uid.numel(), dtype=torch.int64).index_add(0, inv, sign[keep])
    nz = d != 0
    return uid[nz], d[nz]


def _splice(keys: Tensor, cols: tuple[Tensor, ...], upd_rows: Tensor,
            upd_vals: tuple[Tensor, ...], rm_rows: Tensor, ins_keys: Tensor,
            ins_vals: tuple[Tensor, ...]) -> tuple[Tensor, tuple[Tensor, ...]]:
    """New sorted columns: rows `upd_rows` take `upd_vals`, rows `rm_rows` are dropped, the
    sorted `ins_keys` (absent from `keys`) are inserted with `ins_vals`.

    One binary search per inserted key and one O(S) scatter per column; no sort of the
    scene. An old row's new place is its index minus the removed rows before it plus the
    inserted keys below it; an inserted key's is the kept old keys below it plus its rank.
    """
    s, n = keys.numel(), ins_keys.numel()
    removed = torch.zeros(s, dtype=torch.bool)
    removed[rm_rows] = True
    rm_before = torch.cumsum(removed.long(), 0) - removed.long()  # removed rows < i
    pos = torch.searchsorted(keys, ins_keys)  # old keys below each inserted key
    ins_before = torch.cumsum(torch.bincount(pos, minlength=s + 1), 0)[:s]  # pos <= i
    dest_old = torch.arange(s) - rm_before + ins_before
    rm_excl = torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(removed.long(), 0)])
    dest_new = pos - rm_excl[pos] + torch.arange(n)
    total = s - int(rm_rows.numel()) + n
    # Output slot -> source row, old rows first then inserted ones: one gather per column.
    kept = torch.nonzero(~removed).squeeze(1)
    src = torch.empty(total, dtype=torch.int64)
    src[dest_old[kept]] = kept
    src[dest_new] = s + torch.arange(n)
    out_keys = torch.cat([keys, ins_keys])[src]
    dest_upd = dest_old[upd_rows]
    out = []
    for col, uv, iv in zip(cols, upd_vals, ins_vals):
        o = torch.cat([col, iv.to(col.dtype)])[src]
        o[dest_upd] = uv.to(col.dtype)
        out.append(o)
    return out_keys, tuple(out)
