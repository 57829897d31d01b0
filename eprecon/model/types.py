"""Typed values that flow between the model's parts (and out to the runtime).

Voxel coordinates are integer indices of a level's grid over the fragment's FBV ("local"),
or of the same level's world lattice ("global": voxel g covers [g, g + 1) * voxel_size_m
in world metres). FBV origins lie on a 32 cm lattice and level voxel sizes divide it, so
`global = local + fbv_offset(fbv, level)` exactly; the scene state is kept in global
coordinates so that fragments meet without resampling.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from eprecon.geometry.volume import VoxelGrid


def lattice_offset(grid: VoxelGrid) -> Tensor:
    """(3,) int64: global lattice index of `grid`'s voxel (0, 0, 0) at its own voxel size.

    Raises ValueError when the grid's origin is not on its voxel lattice.
    """
    q = torch.tensor(grid.origin_m, dtype=torch.float64) / grid.voxel_size_m
    r = torch.round(q)
    if (q - r).abs().max() > 1e-4:
        raise ValueError(f"grid origin {grid.origin_m} is not on the {grid.voxel_size_m} m "
                         "lattice")
    return r.long()


@dataclass(frozen=True)
class FragmentInput:
    """One fragment (window of keyframes) as the network takes it.

    Attributes:
        images: (V, 3, H, W) float32 RGB in [0, 1].
        intrinsics: (V, 3, 3) float32 camera matrices of the H x W images.
        world_from_cam: (V, 4, 4) float32 poses, metres, OpenCV axes.
        fbv: the fragment's fine grid (e.g. 96^3 at 4 cm).
        fragment_index: position of the fragment in its scene.
        depth_m: (V, 1, H / 4, W / 4) float32 metres of a depth sensor on the images'
            stride-4 grid, 0 where it measured nothing; None (monocular input, the
            default). With it, the depth cue takes the sensor's depth where it has one
            (`EPRecon.view_cues`), and the levels its vote (`ReconConfig.sensor_cue_gain`).
    """

    images: Tensor
    intrinsics: Tensor
    world_from_cam: Tensor
    fbv: VoxelGrid
    fragment_index: int = 0
    depth_m: Tensor | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        return int(self.images.shape[-2]), int(self.images.shape[-1])


@dataclass(frozen=True)
class LevelTargets:
    """Ground truth of one level over the FBV (dense crops, see data.groundtruth).

    Attributes:
        tsdf: (X, Y, Z) float32 in units of the level's truncation, [-1, 1].
        observed: (X, Y, Z) bool.
        semantic: (X, Y, Z) int64 NYU40 ids (0 = none).
        instance: (X, Y, Z) int64 instance ids (0 = none / stuff).
    """

    tsdf: Tensor
    observed: Tensor
    semantic: Tensor
    instance: Tensor

    @property
    def occupied(self) -> Tensor:
        """(X, Y, Z) bool: observed voxels inside the truncation band (|tsdf| < 1)."""
        return self.observed & (self.tsdf.abs() < 1.0)

    def occupied_within(self, band: float) -> Tensor:
        """(X, Y, Z) bool: observed voxels with |tsdf| < `band` (in truncation units; 1.0
        is `occupied`)."""
        return self.observed & (self.tsdf.abs() < band)


@dataclass
class LevelOutput:
    """Reconstruction at one level of one fragment.

    Attributes:
        grid: the level's grid over the FBV.
        coords: (N, 3) int64 local voxel indices the level worked on.
        feats: (N, C) float voxel features after GRU fusion.
        occ_logits: (N,) float occupancy logits.
        tsdf: (N,) float predicted TSDF in units of the level's truncation, [-1, 1].
    """

    grid: VoxelGrid
    coords: Tensor
    feats: Tensor
    occ_logits: Tensor
    tsdf: Tensor

    @property
    def occupied(self) -> Tensor:
        """(N,) bool: voxels predicted occupied (logit > 0)."""
        return self.occ_logits > 0


@dataclass
class SparseState:
    """A level's part of the scene state: global coordinates and features.

    Attributes:
        coords: (N, 3) int64 global lattice indices, unique.
        feats: (N, C) float.
    """

    coords: Tensor
    feats: Tensor

    @classmethod
    def empty(cls, channels: int, device: torch.device | str | None = None,
              dtype: torch.dtype = torch.float32) -> SparseState:
        return cls(torch.zeros((0, 3), dtype=torch.int64, device=device),
                   torch.zeros((0, channels), dtype=dtype, device=device))


@dataclass
class ReconState:
    """The scene state the reconstruction carries from fragment to fragment (GRU hidden
    states per level). Passed in and returned; never stored on a module."""

    levels: tuple[SparseState, ...] = field(default_factory=tuple)

    def detached(self) -> ReconState:
        """The same state without autograd history (truncated back-propagation)."""
        return ReconState(tuple(SparseState(s.coords, s.feats.detach()) for s in self.levels))


@dataclass
class ReconOutput:
    """All levels of one fragment, coarse first.

    Attributes:
        levels: one `LevelOutput` per level.
        depth_m: (V, 1, h, w) float per-view depth maps (metres) the depth cue used, or
            None without one (`ReconConfig.depth_cue`).
        view_logits: (V, C, h, w) float per-view class logits of the semantic cue when the
            cue network computed them with the depth (`ModelConfig.mono`), so that the
            panoptic head reuses them; None otherwise.
    """

    levels: list[LevelOutput]
    depth_m: Tensor | None = None
    view_logits: Tensor | None = None

    @property
    def fine(self) -> LevelOutput:
        return self.levels[-1]


@dataclass
class PanopticOutput:
    """Panoptic segmentation of a fragment's occupied fine voxels.

    Attributes:
        coords: (N, 3) int64 local fine voxel indices (the fine level's occupied voxels).
        semantic: (N,) int64 NYU40 id per voxel (0 = none).
        instance: (N,) int64 fragment-local instance id per voxel (0 = none / stuff).
        instance_labels: (I,) int64 NYU40 id of instance 1..I.
        instance_scores: (I,) float confidence of instance 1..I.
        class_logits: per decoder output (initial queries + each block), (K, classes + 1)
            logits; the last entry is the final prediction. For the loss.
        mask_logits: per decoder output, (K, N) mask logits over `coords`. For the loss.
        semantic_logits: (N, classes) logits of the per-voxel semantic head, or None
            when the head has none (`PanopticConfig.semantic_weight`).
    """

    coords: Tensor
    semantic: Tensor
    instance: Tensor
    instance_labels: Tensor
    instance_scores: Tensor
    class_logits: list[Tensor] = field(default_factory=list)
    mask_logits: list[Tensor] = field(default_factory=list)
    semantic_logits: Tensor | None = None
