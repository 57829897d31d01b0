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
Its coordinates are global (`local + lattice_offset(grid)`), unique, and, as this module
writes them, sorted by `encode_coords` key, so that looking the current voxels up and
merging them in costs a binary search per current voxel and one pass over the state, never
a sort of the whole scene (an unsorted state from elsewhere is sorted once).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from eprecon.geometry.sparse import SparseVoxelTensor, decode_keys, encode_coords
from eprecon.geometry.sparse_conv import (
    SparseConvDown3d,
    SparseConvTransposeUp3d,
    SparseModule,
    SubmanifoldConv3d,
)
from eprecon.geometry.volume import VoxelGrid, child_coords, level_grids
from eprecon.model.depth_cue import CUE_CHANNELS, depth_cue_features
from eprecon.model.projection import project_to_views, sample_features
from eprecon.model.types import (
    FragmentInput,
    LevelOutput,
    LevelTargets,
    ReconOutput,
    ReconState,
    SparseState,
    lattice_offset,
)

# Strides of the backbone's outputs, in the order `features` lists them.
BACKBONE_STRIDES: tuple[int, int, int] = (4, 8, 16)


@dataclass(frozen=True)
class ReconConfig:
    """Sizes and thresholds of the coarse-to-fine reconstruction.

    Attributes:
        level_factors: voxel size of each level over the fine FBV voxel, coarse first
            ((4, 2, 1): 16 / 8 / 4 cm for a 4 cm FBV). Each must divide the one before.
        feature_strides: backbone stride (4, 8 or 16) whose features each level samples
            (paper: coarse levels take coarse features, 16 / 8 / 4).
        channels: voxel feature channels per level (NeuralRecon-sized: (96, 48, 24)).
        num_blocks: submanifold residual blocks per level (each two 3^3 convs).
        unet: add one strided down / transposed up stage per level (receptive field x2).
        occ_threshold: a voxel's children go to the next level where its occupancy logit
            exceeds this (0: probability 0.5).
        child_thresholds: per level but the last (coarse first), the logit above which a
            voxel's children go to the next level; None: `occ_threshold` at every level
            (`resolved`).
            A voxel a coarse level drops loses all its children, so a lower (more
            recall) threshold at the coarse levels trades time for completeness; the
            fine level's own occupancy (logit > 0) still decides the surface. Shapes do
            not depend on it: it can be changed on trained weights.
        child_max_abs_tsdf: per level but the last (coarse first), the predicted |TSDF|
            (in that level's truncation) at or above which a voxel passes no children,
            whatever its occupancy logit; a None entry: no such limit at that level;
            None: no limit at any level (`resolved`: None at every level). A voxel
            whose own TSDF puts the surface at least `limit * trunc` away cannot hold the
            finer level's surface band when `limit * trunc` exceeds the finer band plus
            half the voxel's diagonal; an occupancy head that calls many voxels occupied
            (trained for recall) then passes far fewer children for the same surfaces.
            Eval mode only, like `fine_occ_threshold`: a knob for trained weights (a
            stage-2 run that applied it in training too lost its fine TSDF: validation
            F 0.16 -> 0.05 in 400 steps).
        fine_occ_threshold: in eval mode, the last level's occupancy logits are reported
            minus this, so that its voxels count as occupied (`LevelOutput.occupied`:
            logit > 0, what the panoptic head segments and the scene fuses) where the
            head's logit exceeds it. 0: as trained. Like `child_thresholds`, a knob for
            trained weights (a net trained with many negatives is conservative); training
            mode never shifts (the loss sees the head's logits).
        max_depth_m: views do not see voxels farther than this, metres along the
            camera's +z (paper: 3 m).
        train_with_gt_occupancy: teacher forcing: in training mode and with targets
            given, the children of ground-truth occupied voxels go to the next level too.
            Never used at inference (no targets) nor in eval mode.
        occupancy_band: per level, the |TSDF| (in that level's truncation) below which a
            voxel counts as occupied, for the occupancy loss and teacher forcing; None:
            1.0 at every level (NeuralRecon's band; `resolved`). A level's band decides
            how many children the next level gets: a medium band of 0.5 (+-12 cm at 8 cm) still
            covers every fine voxel within ~8 cm of the surface (a child's centre is at
            most 3.5 cm from its parent's), and halves the fine level's voxels.
        train_max_voxels: per level, a cap on the voxels that level works on in training
            mode (a None entry: no cap at that level; None: no cap at any level, as
            `resolved` spells it; NeuralRecon's TRAIN_NUM_SAMPLE). The parents are chosen
            deterministically (no RNG in forward): up to a quarter of the budget goes to
            predicted-occupied voxels that the ground truth says are free, highest logit
            first (the hardest false positives), the rest to ground-truth occupied
            voxels in an order hashed from their global coordinates (it changes with the
            training augmentation). Never applied in eval mode: inference drops nothing.
        unobserved_as_empty: train occupancy on the voxels no ground-truth camera
            observed too, as empty (NeuralRecon and the paper train on observed voxels
            only). Those are behind walls and furniture; trained on observed voxels only,
            an undertrained net keeps most of them (measured on held-out rooms: 4.2k of
            5.2k coarse voxels kept, 1.2k in the surface band, 2.2k unobserved), and every
            kept voxel costs the finer levels and the panoptic head 8 or 64 children.
        depth_cue: every level also takes the TSDF that per-view predicted depth maps
            imply (`eprecon.model.depth_cue`; the forward then needs `depth_m`). Not in
            the paper; off in the `paper` preset.
        depth_cue_trunc_voxels: the cue's truncation in each level's voxels (the ground
            truth's `trunc_voxels`, so the cue and the TSDF target share units).
        sensor_cue_gain: per level (coarse first), when the depth cue's depth comes from a
            depth sensor (`FragmentInput.depth_m`): `gain * (band - |m|)` is added to the
            occupancy logit of every voxel some view sees, m being the cue's mean TSDF
            there (`depth_cue_features`) and band the level's occupancy band: the
            sensor's own vote, occupied where the views' depths put the surface within
            the band. None (or 0): none. Predicted depth never votes (its vote did not
            separate occupied from free voxels better than the network's own, measured
            2026-12-17). Not a weight: a knob chosen on validation rooms, as the thresholds
            are. None: 0 at every level (`resolved`).
        sensor_tsdf_weight: per level, with measured depth, the level's TSDF becomes
            `(1 - w) * tsdf + w * m` where some view knows the voxel's depth
            (`blend_cue_tsdf`): the trained TSDF heads ignore the cue (measured
            2026-12-17), and the mesh's surface lies where the fine TSDF crosses zero.
            None: 0 at every level, the TSDF unchanged (`resolved`).

    The fields that may be None for "the same at every level" are spelled out per level
    by `resolved()`, which the reconstruction reads; the config as given is what a
    checkpoint stores.
    """

    level_factors: tuple[int, ...] = (4, 2, 1)
    feature_strides: tuple[int, ...] = (16, 8, 4)
    channels: tuple[int, ...] = (96, 48, 24)
    num_blocks: int = 1
    unet: bool = True
    occ_threshold: float = 0.0
    child_thresholds: tuple[float, ...] | None = None
    child_max_abs_tsdf: tuple[float | None, ...] | None = None
    fine_occ_threshold: float = 0.0
    max_depth_m: float = 3.0
    train_with_gt_occupancy: bool = True
    occupancy_band: tuple[float, ...] | None = None
    train_max_voxels: tuple[int | None, ...] | None = None
    unobserved_as_empty: bool = False
    depth_cue: bool = False
    depth_cue_trunc_voxels: float = 3.0
    sensor_cue_gain: tuple[float, ...] | None = None
    sensor_tsdf_weight: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        n = len(self.level_factors)
        if self.sensor_tsdf_weight is not None and (
                len(self.sensor_tsdf_weight) != n
                or any(not 0.0 <= w <= 1.0 for w in self.sensor_tsdf_weight)):
            raise ValueError(f"sensor_tsdf_weight needs one weight in [0, 1] per level, got "
                             f"{self.sensor_tsdf_weight}")
        if self.sensor_tsdf_weight is not None and any(self.sensor_tsdf_weight) \
                and not self.depth_cue:
            raise ValueError("sensor_tsdf_weight needs the depth cue (depth_cue=True)")
        if self.sensor_cue_gain is not None and (
                len(self.sensor_cue_gain) != n
                or any(not (math.isfinite(g) and g >= 0) for g in self.sensor_cue_gain)):
            raise ValueError(f"sensor_cue_gain needs one finite gain >= 0 per level, got "
                             f"{self.sensor_cue_gain}")
        if self.sensor_cue_gain is not None and any(self.sensor_cue_gain) and not self.depth_cue:
            raise ValueError("sensor_cue_gain needs the depth cue (depth_cue=True)")
        if not self.depth_cue_trunc_voxels > 0:
            raise ValueError(f"depth_cue_trunc_voxels must be positive, got "
                             f"{self.depth_cue_trunc_voxels}")
        if self.occupancy_band is not None and (
                len(self.occupancy_band) != n
                or any(not 0.0 < b <= 1.0 for b in self.occupancy_band)):
            raise ValueError(f"occupancy_band needs one value in (0, 1] per level, got "
                             f"{self.occupancy_band}")
        if not math.isfinite(self.occ_threshold):
            raise ValueError(f"occ_threshold must be finite, got {self.occ_threshold}")
        if not math.isfinite(self.fine_occ_threshold):
            raise ValueError(f"fine_occ_threshold must be finite, got "
                             f"{self.fine_occ_threshold}")
        if self.child_thresholds is not None and (
                len(self.child_thresholds) != n - 1
                or not all(math.isfinite(t) for t in self.child_thresholds)):
            raise ValueError(f"child_thresholds needs one finite logit per level but the "
                             f"last ({n - 1}), got {self.child_thresholds}")
        if self.child_max_abs_tsdf is not None and (
                len(self.child_max_abs_tsdf) != n - 1
                or any(t is not None and not (0 < t <= 1) for t in self.child_max_abs_tsdf)):
            raise ValueError(f"child_max_abs_tsdf needs one limit in (0, 1] (or None) per "
                             f"level but the last ({n - 1}), got {self.child_max_abs_tsdf}")
        if self.train_max_voxels is not None and (
                len(self.train_max_voxels) != n
                or any(c is not None and c < 1 for c in self.train_max_voxels)):
            raise ValueError(f"train_max_voxels needs one positive cap (or None) per "
                             f"level, got {self.train_max_voxels}")
        if n == 0 or len(self.feature_strides) != n or len(self.channels) != n:
            raise ValueError("level_factors, feature_strides and channels need one entry "
                             "per level")
        if any(f < 1 for f in self.level_factors):
            raise ValueError(f"level_factors must be positive, got {self.level_factors}")
        for a, b in zip(self.level_factors, self.level_factors[1:]):
            if a <= b or a % b:
                raise ValueError(f"each level factor must be a multiple of the next, got "
                                 f"{self.level_factors}")
        if any(s not in BACKBONE_STRIDES for s in self.feature_strides):
            raise ValueError(f"feature_strides must be in {BACKBONE_STRIDES}, got "
                             f"{self.feature_strides}")
        if any(c < 1 for c in self.channels) or self.num_blocks < 0:
            raise ValueError("channels must be positive and num_blocks >= 0")

    @property
    def num_levels(self) -> int:
        return len(self.level_factors)

    @property
    def bands(self) -> tuple[float, ...]:
        """The occupancy band of every level (see `occupancy_band`)."""
        return self.resolved().occupancy_band

    def resolved(self) -> ReconConfig:
        """This config with every per-level field that None leaves to the others spelled
        out, one entry per level (`child_thresholds` and `child_max_abs_tsdf`: per
        level but the last): `child_thresholds` `occ_threshold` at every level,
        `child_max_abs_tsdf` and `train_max_voxels` None (no limit, no cap) at every
        level, `occupancy_band` 1.0, `sensor_cue_gain` and `sensor_tsdf_weight` 0.
        The reconstruction computes the same with either; a resolved config resolves
        to itself."""
        n = self.num_levels
        return dataclasses.replace(
            self,
            child_thresholds=(self.child_thresholds if self.child_thresholds is not None
                              else (self.occ_threshold,) * (n - 1)),
            child_max_abs_tsdf=(self.child_max_abs_tsdf if self.child_max_abs_tsdf
                                is not None else (None,) * (n - 1)),
            occupancy_band=(self.occupancy_band if self.occupancy_band is not None
                            else (1.0,) * n),
            train_max_voxels=(self.train_max_voxels if self.train_max_voxels is not None
                              else (None,) * n),
            sensor_cue_gain=(self.sensor_cue_gain if self.sensor_cue_gain is not None
                             else (0.0,) * n),
            sensor_tsdf_weight=(self.sensor_tsdf_weight if self.sensor_tsdf_weight
                                is not None else (0.0,) * n))


# ----------------------------------------------------------------------------- functions


def backproject_features(grid: VoxelGrid, coords: Tensor, feats: Tensor,
                         world_from_cam: Tensor, intrinsics: Tensor, stride: int,
                         max_depth_m: float | None, depth_m: Tensor | None = None,
                         trunc_m: float = 0.0) -> Tensor:
    """Mean image features of voxels over the views that see them, and the view count
    (and, with `depth_m`, the depth cue).

    Args:
        grid: the level's grid; coords: (N, 3) int64 local voxel indices of it.
        feats: (V, C, h, w) float feature maps at `stride`.
        world_from_cam: (V, 4, 4) float poses (metres, OpenCV axes).
        intrinsics: (V, 3, 3) float matrices of the full-resolution images.
        stride: image pixels per feature pixel.
        max_depth_m: views do not see voxels farther than this along +z (None: no limit).
        depth_m: (V, 1, h', w') float per-view depth maps, metres (`DepthHead`), or None.
        trunc_m: the level's truncation, metres (with `depth_m`).
    Returns:
        (N, C + 1) float: the masked mean over views (0 where no view sees the voxel),
        then log1p(number of views that see it); with `depth_m`, (N, C + 3): then the
        `depth_cue_features` (mean and spread of the TSDF the views' depths imply).
    """
    centres = grid.centers(coords).to(device=feats.device, dtype=feats.dtype)
    views = project_to_views(centres, world_from_cam, intrinsics, tuple(feats.shape[-2:]),
                             stride, max_depth_m)
    # The mean only, not `masked_mean_var`: its variance is not used here and would cost
    # 2.5x the mean at the fine level (9 views x ~140k voxels).
    m = views.valid.to(feats.dtype)
    count = m.sum(0)
    mean = (sample_features(feats, views.grid) * m.unsqueeze(-1)).sum(0)
    mean = mean / count.clamp_min(1.0).unsqueeze(1)
    out = [mean, torch.log1p(count).unsqueeze(1)]
    if depth_m is not None:
        out.append(depth_cue_features(depth_m.to(feats.dtype), views, trunc_m))
    return torch.cat(out, dim=1)


def cue_vote(image_feats: Tensor, band: float) -> Tensor:
    """The depth cue's occupancy vote: band - |m| where some view knows the voxel's depth
    (`depth_cue_features`' spread > 0), else 0.

    Args:
        image_feats: (N, C + 1 + CUE_CHANNELS) `backproject_features` with a depth cue
            (the view count's log1p, then the cue's mean and spread, are its last three
            columns).
        band: the level's occupancy band, in its truncation.
    Returns:
        (N,) float in [band - 1, band].
    """
    if image_feats.dim() != 2 or image_feats.shape[1] < 1 + CUE_CHANNELS:
        raise ValueError(f"image_feats must be (N, C + 3) with the depth cue, got "
                         f"{tuple(image_feats.shape)}")
    seen = image_feats[:, -1] > 0
    mean = image_feats[:, -CUE_CHANNELS]
    return torch.where(seen, band - mean.abs(), torch.zeros_like(mean))


def blend_cue_tsdf(tsdf: Tensor, image_feats: Tensor, weight: float) -> Tensor:
    """The level's TSDF moved towards the one the views' depths imply where some view
    knows it: (1 - weight) * tsdf + weight * m (`depth_cue_features`' mean m, in the
    same truncation units).

    Args:
        tsdf: (N,) float predicted TSDF; image_feats: (N, C + 1 + CUE_CHANNELS)
            `backproject_features` with a depth cue; weight: in [0, 1].
    Returns:
        (N,) float.
    """
    if image_feats.dim() != 2 or image_feats.shape[0] != tsdf.shape[0]:
        raise ValueError(f"image_feats must be ({tsdf.shape[0]}, C + 3), got "
                         f"{tuple(image_feats.shape)}")
    seen = image_feats[:, -1] > 0
    mean = image_feats[:, -CUE_CHANNELS].to(tsdf.dtype)
    return torch.where(seen, (1.0 - weight) * tsdf + weight * mean, tsdf)


def clean_coords(coords: Tensor, grid: VoxelGrid) -> Tensor:
    """(M, 3) int64 unique voxels of (N, 3) integer `coords` inside `grid`, sorted (x, y, z)."""
    if coords.dim() != 2 or coords.shape[1] != 3:
        raise ValueError(f"coords must be (N, 3), got {tuple(coords.shape)}")
    coords = coords.long()
    coords = coords[grid.contains(coords)]
    return decode_keys(torch.unique(encode_coords(coords)))


def select_children(coords: Tensor, keep: Tensor, factor: int, grid: VoxelGrid
                    ) -> tuple[Tensor, Tensor]:
    """The next level's voxels: the children of the kept voxels, inside the next grid.

    Args:
        coords: (N, 3) int64 local voxels of the coarser level, unique.
        keep: (N,) bool, the voxels whose children go on.
        factor: size ratio between the levels.
        grid: the finer level's grid.
    Returns:
        children: (M, 3) int64 local voxels of `grid`, unique (parent-major order).
        parent: (M,) int64 row of `coords` each child came from.
    """
    rows = torch.nonzero(keep).squeeze(1)
    children, parent = child_coords(coords[rows], factor)
    inside = grid.contains(children)
    return children[inside], rows[parent[inside]]


def _coord_hash(coords: Tensor) -> Tensor:
    """(N,) int64 well-mixed hash of (N, 3) int64 coordinates (splitmix-style), for a
    deterministic order that looks random."""
    h = encode_coords(coords) * 0x9E3779B1 + 0x7F4A7C15
    h = (h ^ (h >> 29)) * 0xBF58476D
    h = h ^ (h >> 31)
    return h & 0x7FFFFFFFFFFF


def cap_parents(keep: Tensor, gt: Tensor, logits: Tensor, global_coords: Tensor,
                max_parents: int) -> Tensor:
    """Training-time cap on the parents whose children go to the next level.

    Args:
        keep: (N,) bool parents selected (predicted or ground-truth occupied).
        gt: (N,) bool ground-truth occupied parents (a subset of `keep` under teacher
            forcing; may be all False).
        logits: (N,) float occupancy logits.
        global_coords: (N, 3) int64 global voxel coordinates (for the hashed order).
        max_parents: the most parents to keep.
    Returns:
        (N,) bool: `keep` itself when it holds at most `max_parents`, else a subset of
        that many: up to a quarter false positives (kept, not `gt`) by descending logit,
        then `gt` voxels in hashed order, then more false positives if `gt` runs out.
    """
    n = int(keep.sum())
    if n <= max_parents:
        return keep
    fp = torch.nonzero(keep & ~gt).squeeze(1)
    tp = torch.nonzero(keep & gt).squeeze(1)
    fp = fp[torch.argsort(logits[fp].detach(), descending=True, stable=True)]
    tp = tp[torch.argsort(_coord_hash(global_coords[tp]), stable=True)]
    n_fp = min(fp.numel(), max_parents // 4)
    n_tp = min(tp.numel(), max_parents - n_fp)
    n_fp = min(fp.numel(), max_parents - n_tp)
    out = torch.zeros_like(keep)
    out[fp[:n_fp]] = True
    out[tp[:n_tp]] = True
    return out


@dataclass(frozen=True)
class IndexedState:
    """A level's scene state in key order, ready for lookups and merges.

    Attributes:
        keys: (S,) int64 `encode_coords` keys, strictly increasing.
        coords: (S, 3) int64 global voxels in key order.
        feats: (S, C) float features in key order.
    """

    keys: Tensor
    coords: Tensor
    feats: Tensor

    @classmethod
    def of(cls, state: SparseState) -> IndexedState:
        """Index `state`: one pass to encode its keys; sorted once only if it is not in key
        order already (every state `update_state` writes is)."""
        keys = encode_coords(state.coords)
        if keys.numel() > 1 and not bool((keys[1:] > keys[:-1]).all()):
            keys, perm = torch.sort(keys)
            return cls(keys, state.coords[perm], state.feats[perm])
        return cls(keys, state.coords, state.feats)

    def find(self, query: Tensor) -> Tensor:
        """(M,) int64 row of each (M,) query key, -1 where absent."""
        n = self.keys.numel()
        if n == 0 or query.numel() == 0:
            return torch.full_like(query, -1)
        pos = torch.searchsorted(self.keys, query).clamp_(max=n - 1)
        return torch.where(self.keys[pos] == query, pos, -1)

    def gather(self, coords: Tensor) -> tuple[Tensor, Tensor]:
        """Features at (N, 3) int64 global voxels: (N, C), zeros where absent; found (N,)."""
        row = self.find(encode_coords(coords))
        found = row >= 0
        if self.keys.numel() == 0:
            return self.feats.new_zeros((coords.shape[0], self.feats.shape[1])), found
        out = self.feats[row.clamp(min=0)]
        return torch.where(found.unsqueeze(1), out, torch.zeros_like(out)), found

    def merge(self, coords: Tensor, feats: Tensor) -> SparseState:
        """The state with (N, 3) unique global `coords` set to (N, C) `feats` (inserted or
        replaced), in key order; feats in `feats`' dtype, autograd history kept.

        One gather of the old rows and one scatter of the new, no sort of the state: a new
        key lands after the old keys below it and the new keys before it; every other
        output row takes the old row its index minus the insertions so far points at.
        """
        if coords.shape[0] == 0:
            return SparseState(self.coords, self.feats)
        new_keys, order = torch.sort(encode_coords(coords))
        new_coords, new_feats = coords[order], feats[order]
        s = self.keys.numel()
        if s == 0:
            return SparseState(new_coords, new_feats)
        pos = torch.searchsorted(self.keys, new_keys)  # old keys below each new key
        inserted = self.keys[pos.clamp(max=s - 1)] != new_keys
        ins = inserted.long()
        place_new = pos + torch.cumsum(ins, 0) - ins
        total = s + int(ins.sum())
        slot_inserted = torch.zeros(total, dtype=torch.long, device=pos.device)
        slot_inserted[place_new[inserted]] = 1
        src = (torch.arange(total, device=pos.device) - torch.cumsum(slot_inserted, 0))
        src = src.clamp_(0, s - 1)  # inserted slots get overwritten below
        out_feats = self.feats.index_select(0, src).to(new_feats.dtype)
        out_coords = self.coords.index_select(0, src)
        out_feats.index_copy_(0, place_new, new_feats)
        out_coords.index_copy_(0, place_new, new_coords)
        return SparseState(out_coords, out_feats)


def gather_state(state: SparseState, coords: Tensor) -> tuple[Tensor, Tensor]:
    """The state's features at given global voxels.

    Args:
        state: a level's scene state (global coords, unique).
        coords: (N, 3) int64 global voxels.
    Returns:
        feats: (N, C) the state's features, zeros where the state has no such voxel.
        found: (N,) bool.
    """
    return IndexedState.of(state).gather(coords)


def update_state(state: SparseState, coords: Tensor, feats: Tensor) -> SparseState:
    """The state with the features of `coords` inserted or replaced, all others kept.

    Args:
        state: a level's scene state (global coords, unique).
        coords: (N, 3) int64 global voxels, unique.
        feats: (N, C) float new features (autograd history kept).
    Returns:
        A new state (`state` itself when N = 0), coords unique and in `encode_coords` key
        order; feats in `feats`' dtype. Linear in the state's size plus binary searches for
        the N voxels; no sort of the state, no pairwise comparisons.
    """
    if coords.shape[0] == 0:
        return state
    return IndexedState.of(state).merge(coords, feats)


def _signed_log(x: Tensor) -> Tensor:
    return torch.sign(x) * torch.log1p(x.abs())


def recon_losses(output: ReconOutput, targets: list[LevelTargets],
                 pos_weight: float | None = None, *, pos_weight_scale: float = 1.5,
                 pos_weight_range: tuple[float, float] = (1.0, 5.0),
                 bands: tuple[float, ...] | None = None,
                 unobserved_as_empty: bool = False) -> dict[str, Tensor]:
    """Occupancy BCE and log-L1 TSDF losses per level (EPRecon eq. 5-6), over the voxels
    each level worked on whose ground truth is observed.

    Args:
        output: the reconstruction of a fragment, coarse first.
        targets: one `LevelTargets` per level, dense over that level's grid.
        pos_weight: BCE weight of occupied voxels; None: per level and batch,
            `pos_weight_scale * negatives / positives` clamped to `pos_weight_range`
            (computed without gradient; the voxel sets are mostly near the surface, yet
            free space still outnumbers it). The upper clamp is kept low: a large weight
            makes an untrained net call everything occupied, and the next level's voxel
            count (and step time) explodes.
        bands: per level, |TSDF| below which the ground truth is occupied
            (`ReconConfig.bands`); None: 1.0.
        unobserved_as_empty: the occupancy BCE also covers the voxels whose ground truth
            is unobserved, as empty (`ReconConfig.unobserved_as_empty`); the positive
            weight then counts them among the negatives. The TSDF loss stays on the
            observed voxels.
    Returns:
        `occ_l{i}`, `tsdf_l{i}` per level and their sums `occ`, `tsdf`: () float tensors;
        0 (with a gradient path to the outputs) for levels without observed voxels.
    """
    if len(targets) != len(output.levels):
        raise ValueError(f"{len(output.levels)} levels but {len(targets)} targets")
    if bands is not None and len(bands) != len(targets):
        raise ValueError(f"{len(bands)} occupancy bands for {len(targets)} levels")
    losses: dict[str, Tensor] = {}
    occ_total: Tensor | None = None
    tsdf_total: Tensor | None = None
    for i, (lvl, tgt) in enumerate(zip(output.levels, targets)):
        if tuple(tgt.tsdf.shape) != lvl.grid.dims:
            raise ValueError(f"level {i}: targets of shape {tuple(tgt.tsdf.shape)} for a grid "
                             f"of {lvl.grid.dims}")
        logits, tsdf = lvl.occ_logits.float(), lvl.tsdf.float()
        # Zero that still depends on the outputs, so that backward always runs.
        zero = logits.sum() * 0.0 + tsdf.sum() * 0.0
        c = lvl.coords.to(tgt.tsdf.device)
        obs = tgt.observed[c[:, 0], c[:, 1], c[:, 2]].to(logits.device)
        if not bool(obs.any()):
            occ, tsd = zero, zero
        else:
            band = 1.0 if bands is None else bands[i]
            gt_occ = tgt.occupied_within(band)[c[:, 0], c[:, 1], c[:, 2]]
            gt_occ = gt_occ.to(logits.device)[obs].float()
            gt_tsdf = tgt.tsdf[c[:, 0], c[:, 1], c[:, 2]].to(logits.device)[obs].float()
            with torch.no_grad():
                if pos_weight is None:
                    pos = gt_occ.sum()
                    # The negatives the BCE sees: with unobserved voxels as empty, those
                    # too (counting only the observed ones under-weighted the occupied
                    # voxels, and trained nets ended conservative: val recall 0.05).
                    seen = logits.numel() if unobserved_as_empty else gt_occ.numel()
                    w = (pos_weight_scale * (seen - pos) / pos.clamp_min(1.0))
                    w = w.clamp(*pos_weight_range).reshape(1)
                else:
                    w = torch.tensor([float(pos_weight)], device=logits.device)
            if unobserved_as_empty:
                full = torch.zeros_like(logits)
                full[obs] = gt_occ
                occ = F.binary_cross_entropy_with_logits(logits, full, pos_weight=w)
            else:
                occ = F.binary_cross_entropy_with_logits(logits[obs], gt_occ, pos_weight=w)
            tsd = (_signed_log(tsdf[obs]) - _signed_log(gt_tsdf.clamp(-1.0, 1.0))).abs().mean()
        losses[f"occ_l{i}"] = occ
        losses[f"tsdf_l{i}"] = tsd
        occ_total = occ if occ_total is None else occ_total + occ
        tsdf_total = tsd if tsdf_total is None else tsdf_total + tsd
    assert occ_total is not None and tsdf_total is not None
    losses["occ"] = occ_total
    losses["tsdf"] = tsdf_total
    return losses


# ----------------------------------------------------------------------------- modules


class VoxelBatchNorm(nn.BatchNorm1d):
    """BatchNorm1d over voxels that falls back to the running statistics when a training
    batch has fewer than 2 voxels (a level can hold a single voxel; plain BatchNorm1d then
    raises, and with 0 voxels it would write NaN into the running statistics)."""

    def forward(self, x: Tensor) -> Tensor:
        if self.training and x.shape[0] < 2:
            return F.batch_norm(x, self.running_mean, self.running_var, self.weight,
                                self.bias, False, 0.0, self.eps)
        return super().forward(x)


class SparseResBlock(SparseModule):
    """x + BN(conv(ReLU(BN(conv(x))))), then ReLU; two 3^3 submanifold convs."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.conv1 = SubmanifoldConv3d(channels, channels, 3, bias=False)
        self.bn1 = VoxelBatchNorm(channels)
        self.conv2 = SubmanifoldConv3d(channels, channels, 3, bias=False)
        self.bn2 = VoxelBatchNorm(channels)

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        y = F.relu(self.bn1(self.conv1(x).feats))
        y = self.bn2(self.conv2(x.replace_feats(y)).feats)
        return x.replace_feats(F.relu(x.feats + y))


class SparseUStage(SparseModule):
    """One U-Net stage: stride-2 down, a residual block at half resolution, transposed up
    back onto the input voxels (the down map is reused transposed), added to the input."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        inner = 2 * channels
        self.down = SparseConvDown3d(channels, inner, 2, 2, bias=False)
        self.bn_down = VoxelBatchNorm(inner)
        self.block = SparseResBlock(inner)
        self.up = SparseConvTransposeUp3d(inner, channels, 2, 2, bias=False)
        self.bn_up = VoxelBatchNorm(channels)

    def forward(self, x: SparseVoxelTensor) -> SparseVoxelTensor:
        d = self.down(x)
        d = self.block(d.replace_feats(F.relu(self.bn_down(d.feats))))
        u = self.up(d, out_coords=x)
        return x.replace_feats(F.relu(x.feats + self.bn_up(u.feats)))


class SparseConvGRU(nn.Module):
    """A convolutional GRU on sparse voxels: z, r = sigmoid(conv([h, x])),
    q = tanh(conv([r * h, x])), h' = (1 - z) * h + z * q, every conv a 3^3 submanifold conv
    on the current voxels (hidden and input share them).

    forward(x: SparseVoxelTensor (N, C_in), h: (N, C) float) -> (N, C) h'.
    """

    def __init__(self, in_channels: int, hidden_channels: int) -> None:
        super().__init__()
        self.hidden_channels = hidden_channels
        self.gates = SubmanifoldConv3d(hidden_channels + in_channels, 2 * hidden_channels, 3)
        self.candidate = SubmanifoldConv3d(hidden_channels + in_channels, hidden_channels, 3)

    def forward(self, x: SparseVoxelTensor, h: Tensor) -> Tensor:
        zr = torch.sigmoid(self.gates(x.replace_feats(torch.cat([h, x.feats], 1))).feats)
        z, r = zr.split(self.hidden_channels, dim=1)
        q = torch.tanh(self.candidate(x.replace_feats(torch.cat([r * h, x.feats], 1))).feats)
        return (1.0 - z) * h + z * q


def _mlp(channels: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(channels, channels), nn.ReLU(inplace=True),
                         nn.Linear(channels, 1))


class ReconLevel(nn.Module):
    """One level: input projection, sparse 3D network, GRU fusion, heads.

    forward(coords, image_feats, parent, hidden) -> (feats h', occ_logits, tsdf)
        coords: (N, 3) int64 global voxels (global, so that the U-Net's stride-2 cells
            are the same world cells in every fragment, whatever the FBV's origin).
        image_feats: (N, C_img + 1 [+ cue]) from `backproject_features`.
        parent: (N, C_prev + 2) the parent's features, tsdf and logit; None at level 0.
        hidden: (N, C) the scene state at the voxels (zeros where it has none).
    """

    def __init__(self, image_channels: int, parent_channels: int, channels: int,
                 num_blocks: int, unet: bool, cue_channels: int = 0) -> None:
        super().__init__()
        self.channels = channels
        self.parent_channels = parent_channels
        in_ch = (image_channels + 1 + cue_channels
                 + (parent_channels + 2 if parent_channels else 0))
        self.inp = nn.Linear(in_ch, channels)
        self.inp_bn = VoxelBatchNorm(channels)
        self.blocks = nn.ModuleList(SparseResBlock(channels) for _ in range(num_blocks))
        self.ustage = SparseUStage(channels) if unet else None
        self.gru = SparseConvGRU(channels, channels)
        self.occ_head = _mlp(channels)
        self.tsdf_head = _mlp(channels)

    def forward(self, coords: Tensor, image_feats: Tensor, parent: Tensor | None,
                hidden: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x_in = image_feats if parent is None else torch.cat([image_feats, parent], 1)
        x = self.inp(x_in)
        if coords.shape[0] == 0:
            # Nothing to convolve; the heads still run so that the (empty) outputs have a
            # gradient path and the losses can always backprop.
            return x, self.occ_head(x).squeeze(1), torch.tanh(self.tsdf_head(x)).squeeze(1)
        t = SparseVoxelTensor(coords, F.relu(self.inp_bn(x)))
        for block in self.blocks:
            t = block(t)
        if self.ustage is not None:
            t = self.ustage(t)
        h = self.gru(t, hidden.to(t.dtype))
        return h, self.occ_head(h).squeeze(1), torch.tanh(self.tsdf_head(h)).squeeze(1)


class CoarseToFineRecon(nn.Module):
    """Coarse-to-fine sparse reconstruction of one fragment, fused into the scene state.

    forward(inp, features, init_coords, state, targets=None) -> (ReconOutput, ReconState)
        inp: the fragment (poses, intrinsics, FBV).
        features: backbone outputs [(V, C4, ., .), (V, C8, ., .), (V, C16, ., .)] at
            strides 4 / 8 / 16.
        init_coords: (M, 3) integer local voxels of the coarse level (the depth prior's
            `coarse_coords`); repeats and voxels outside the grid are dropped.
        state: the scene state from earlier fragments; `ReconState()` for a new scene.
        targets: one `LevelTargets` per level, only for teacher forcing (see
            `ReconConfig.train_with_gt_occupancy`); the losses are `recon_losses`.
        depth_m: (V, 1, h, w) per-view depth maps, metres, when `ReconConfig.depth_cue`
            (ignored otherwise).
        depth_from_sensor: `depth_m` is (mostly) a depth sensor's: the levels add
            `ReconConfig.sensor_cue_gain` times the cue's vote to their logits.

    Pure: neither `state` nor the module is changed (BatchNorm's running statistics aside,
    in training mode). Deterministic. A level without voxels gives empty outputs (N = 0)
    and leaves its state as it was, and so do the levels after it.
    """

    def __init__(self, in_channels: tuple[int, int, int],
                 config: ReconConfig = ReconConfig()) -> None:
        super().__init__()
        if len(in_channels) != len(BACKBONE_STRIDES):
            raise ValueError(f"in_channels must list the channels at strides "
                             f"{BACKBONE_STRIDES}, got {in_channels}")
        self.config = config
        self.in_channels = tuple(in_channels)
        levels = []
        for i, (s, c) in enumerate(zip(config.feature_strides, config.channels)):
            c_img = in_channels[BACKBONE_STRIDES.index(s)]
            c_prev = config.channels[i - 1] if i else 0
            levels.append(ReconLevel(c_img, c_prev, c, config.num_blocks, config.unet,
                                     CUE_CHANNELS if config.depth_cue else 0))
        self.levels = nn.ModuleList(levels)

    def forward(self, inp: FragmentInput, features: list[Tensor], init_coords: Tensor,
                state: ReconState, targets: list[LevelTargets] | None = None,
                depth_m: Tensor | None = None, depth_from_sensor: bool = False
                ) -> tuple[ReconOutput, ReconState]:
        cfg = self.config.resolved()
        if cfg.depth_cue and depth_m is None:
            raise ValueError("this reconstruction takes a depth cue (ReconConfig.depth_cue): "
                             "pass depth_m")
        if not cfg.depth_cue:
            depth_m = None
        if len(features) != len(BACKBONE_STRIDES):
            raise ValueError(f"expected features at strides {BACKBONE_STRIDES}, got "
                             f"{len(features)} maps")
        if state.levels and len(state.levels) != cfg.num_levels:
            raise ValueError(f"state has {len(state.levels)} levels, the model "
                             f"{cfg.num_levels}")
        if targets is not None and len(targets) != cfg.num_levels:
            raise ValueError(f"{len(targets)} targets for {cfg.num_levels} levels")
        teacher = targets is not None and cfg.train_with_gt_occupancy and self.training
        device = features[0].device
        grids = level_grids(inp.fbv, cfg.level_factors)
        outputs: list[LevelOutput] = []
        new_levels: list[SparseState] = []
        prev: LevelOutput | None = None
        for i, (grid, level) in enumerate(zip(grids, self.levels)):
            if prev is None:
                coords = clean_coords(init_coords.to(device), grid)
                parent = None
            else:
                factor = cfg.level_factors[i - 1] // cfg.level_factors[i]
                with torch.no_grad():
                    keep = prev.occ_logits > cfg.child_thresholds[i - 1]
                    limit = cfg.child_max_abs_tsdf[i - 1]
                    if limit is not None and not self.training:
                        keep = keep & (prev.tsdf.abs() < limit)
                    c = prev.coords
                    gt = torch.zeros_like(keep)
                    if targets is not None and self.training:
                        gt = targets[i - 1].occupied_within(
                            cfg.occupancy_band[i - 1]).to(device)
                        gt = gt[c[:, 0], c[:, 1], c[:, 2]]
                    if teacher:
                        keep = keep | gt
                    cap = cfg.train_max_voxels[i]
                    if cap is not None and self.training:
                        keep = cap_parents(keep, gt, prev.occ_logits, c + lattice_offset(
                            prev.grid).to(device), max(1, cap // factor ** 3))
                coords, rows = select_children(prev.coords, keep, factor, grid)
                parent = torch.cat([prev.feats[rows], prev.tsdf[rows, None],
                                    prev.occ_logits[rows, None]], dim=1)
            fmap = features[BACKBONE_STRIDES.index(cfg.feature_strides[i])]
            img = backproject_features(grid, coords, fmap, inp.world_from_cam, inp.intrinsics,
                                       cfg.feature_strides[i], cfg.max_depth_m, depth_m,
                                       cfg.depth_cue_trunc_voxels * grid.voxel_size_m)
            old = (state.levels[i] if state.levels
                   else SparseState.empty(level.channels, device, fmap.dtype))
            if old.feats.shape[1] != level.channels:
                raise ValueError(f"state level {i} has {old.feats.shape[1]} channels, the "
                                 f"model {level.channels}")
            global_coords = coords + lattice_offset(grid).to(device)
            gain = cfg.sensor_cue_gain[i] if depth_from_sensor else 0.0
            if coords.shape[0] == 0:
                h, logits, tsdf = level(global_coords, img, parent, old.feats[:0])
                new_levels.append(old)
            else:
                indexed = IndexedState.of(old)  # encoded once for lookup and merge
                hidden, _ = indexed.gather(global_coords)
                h, logits, tsdf = level(global_coords, img, parent, hidden)
                new_levels.append(indexed.merge(global_coords, h))
                if gain:
                    logits = logits + gain * cue_vote(img, cfg.occupancy_band[i])
                blend = cfg.sensor_tsdf_weight[i] if depth_from_sensor else 0.0
                if blend:
                    tsdf = blend_cue_tsdf(tsdf, img, blend)
            if i == len(self.levels) - 1 and cfg.fine_occ_threshold and not self.training:
                logits = logits - cfg.fine_occ_threshold
            prev = LevelOutput(grid, coords, h, logits, tsdf)
            outputs.append(prev)
        return ReconOutput(outputs, depth_m), ReconState(tuple(new_levels))
