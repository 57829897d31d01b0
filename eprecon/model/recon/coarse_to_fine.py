"""`CoarseToFineRecon`: the levels in turn, each fused into the scene state."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from eprecon.geometry.volume import level_grids
from eprecon.model.depth_cue import CUE_CHANNELS
from eprecon.model.recon.config import BACKBONE_STRIDES, ReconConfig
from eprecon.model.recon.layers import ReconLevel
from eprecon.model.recon.state import IndexedState
from eprecon.model.recon.voxels import (
    backproject_features,
    blend_cue_tsdf,
    cap_parents,
    clean_coords,
    cue_vote,
    select_children,
)
from eprecon.model.types import (
    FragmentInput,
    LevelOutput,
    LevelTargets,
    ReconOutput,
    ReconState,
    SparseState,
    lattice_offset,
)

# The default config, built once: a frozen dataclass, so one instance serves every module.
_DEFAULT_CONFIG = ReconConfig()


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
                 config: ReconConfig = _DEFAULT_CONFIG) -> None:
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
