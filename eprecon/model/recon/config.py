"""`ReconConfig`: sizes and thresholds of the coarse-to-fine reconstruction."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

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
