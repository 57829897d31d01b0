"""The scene's state and what goes in and out of `fuse`: the instance table, the scene
columns, a fragment's predictions and a fuse's changes."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from eprecon.data.labels import NUM_CLASSES
from eprecon.fusion.scene.config import SceneConfig
from eprecon.fusion.scene.keys import _find
from eprecon.geometry.sparse import decode_keys
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.types import LevelOutput, PanopticOutput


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
