"""`SceneConfig`: the settings of the global scene."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from eprecon.config import check_choices
from eprecon.data.labels import STUFF_IDS
from eprecon.geometry.volume import VoxelGrid

Combine = Literal["replace", "average"]
# Neighbours that connect two voxels: faces, faces and edges, faces, edges and corners.
Connectivity = Literal[6, 18, 26]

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
        regroup_min_voxels: when the scene is published, the instances are rebuilt from the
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
        floor_band_voxels: when the scene is published, voxels within this many voxels of
            the floor's height whose surface faces up become floor, and floor labels well
            above it are replaced (`eprecon.fusion.regroup.floor_by_height`); 0: off.
            Needs +z up: callers set 0 when the poses' up axis is unknown.
        refine_classes: when the scene is published, before the floor rule, the voxels'
            classes are predicted again from their context by the model's scene refiner
            when it has one (`eprecon.fusion.regroup.refine_classes`; beyond the paper).
            Needs +z up (heights above the floor): callers set False when the poses' up
            axis is unknown.
        vote_classes: when the scene is published, first of all, each voxel takes the class
            of its summed class probabilities (`SceneState.class_votes`) instead of the
            newest fragment's (`eprecon.fusion.regroup.vote_classes`; voxels no fragment
            gave probabilities keep theirs). Measured on 6 validation rooms (2026-12-18):
            voxel mIoU of the cue network's classes 20.1 (newest fragment) -> 21.5; with
            the shipped refiner after them, benchmark mIoU 25.8 -> 26.7, AP50 0.297 ->
            0.294, PQ 16.3 -> 16.0.
        island_max_voxels: when the scene is published, after the floor rule, 6-connected
            islands of one class smaller than this (voxels) take the class of the voxels
            around them (`eprecon.fusion.regroup.absorb_islands`); 0: off.

    The three `regroup_*` fields may be None for "depends": on each other and on
    whether the scene's classes were refined, which only publishing knows;
    `resolved(refined)` spells them out, and publishing reads that.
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
