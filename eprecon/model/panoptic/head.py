"""`PanopticHead`: the scales, the panoptic features and the decoder loop over them."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from eprecon.geometry.volume import VoxelGrid, parent_coords
from eprecon.model.panoptic.config import PanopticConfig
from eprecon.model.panoptic.decoder import (
    DecoderBlock,
    VoxelImageAttention,
    fourier_encode,
    gaussian_fourier_matrix,
    pooled_attention_mask,
)
from eprecon.model.panoptic.inference import (
    component_instances,
    panoptic_inference,
    voxel_semantic_panoptic,
)
from eprecon.model.projection import project_to_views
from eprecon.model.semantic_cue import SemanticHead2D, semantic_cue_probs
from eprecon.model.types import FragmentInput, LevelOutput, PanopticOutput, ReconOutput

# Backbone strides the coarse / medium / fine scales read image features from.
SCALE_STRIDES: tuple[int, int, int] = (16, 8, 4)
_BACKBONE_STRIDES: tuple[int, int, int] = (4, 8, 16)
# The default config, built once: a frozen dataclass, so one instance serves every head.
_DEFAULT_CONFIG = PanopticConfig()


def unique_coords(coords: Tensor) -> tuple[Tensor, Tensor]:
    """Unique rows of (N, 3) int64 coordinates, as `torch.unique(dim=0)` gives them.

    Returns:
        unique (M, 3) int64 in lexicographic order and inverse (N,) int64 with
        coords == unique[inverse].
    """
    if coords.shape[0] == 0:
        return coords.reshape(0, 3).long(), torch.zeros(0, dtype=torch.int64,
                                                        device=coords.device)
    # One int64 key per row over the rows' own bounding box: 1-D unique is a sort,
    # while unique(dim=0) compares rows one by one (~75 ms for 20k rows).
    c = coords.long()
    lo = c.amin(0)
    span = c.amax(0) - lo + 1
    rel = c - lo
    keys = (rel[:, 0] * span[1] + rel[:, 1]) * span[2] + rel[:, 2]
    uniq, inverse = torch.unique(keys, sorted=True, return_inverse=True)
    out = torch.stack([uniq // (span[1] * span[2]), (uniq // span[2]) % span[1],
                       uniq % span[2]], dim=-1) + lo
    return out, inverse


def gather_level_features(level: LevelOutput, coords: Tensor) -> Tensor:
    """A level's voxel features at given voxels of its grid.

    Args:
        level: the level's output (coords (M, 3) local, feats (M, C)).
        coords: (N, 3) int64 local indices of `level.grid`.
    Returns:
        (N, C) features; zeros where the level has no such voxel.
    """
    grid = level.grid
    inside = grid.contains(level.coords)
    keys = grid.linear_index(level.coords[inside])
    feats = level.feats[inside]
    out_shape = (coords.shape[0], level.feats.shape[1])
    if keys.numel() == 0 or coords.shape[0] == 0:
        return level.feats.new_zeros(out_shape)
    sorted_keys, order = torch.sort(keys)
    q_inside = grid.contains(coords)
    q = torch.where(q_inside, grid.linear_index(coords.clamp_min(0)), -1)
    pos = torch.searchsorted(sorted_keys, q).clamp_max(sorted_keys.numel() - 1)
    hit = (sorted_keys[pos] == q) & q_inside
    picked = feats[order[pos]]
    return torch.where(hit.unsqueeze(-1), picked, torch.zeros_like(picked))


@dataclass
class _Scale:
    """One scale's voxels: coordinates at the level, the fine voxels' parent rows, the
    panoptic features and their positional encoding."""

    coords: Tensor  # (N_s, 3) int64 local indices of the level
    parent: Tensor | None  # (N_fine,) int64 row of each fine voxel; None at the fine scale
    feats: Tensor  # (N_s, D)
    pos: Tensor  # (N_s, D)


class PanopticHead(nn.Module):
    """Panoptic segmentation of a fragment's occupied fine voxels.

    Args:
        voxel_channels: feature channels of the recon levels, coarse / medium / fine.
        image_channels: backbone channels at strides 4 / 8 / 16 (the backbone's order).
        config: sizes, thresholds and loss weights.

    forward(inp, features, recon) -> PanopticOutput
        inp: the fragment (poses, intrinsics of the full images, FBV).
        features: backbone maps [(V, C4, H/4, W/4), (V, C8, ., .), (V, C16, ., .)]; not
            read when `features_from == "voxels"`.
        recon: the three levels, coarse first; segments `recon.fine`'s occupied voxels.
        Returns coords, the segmentation of the final decoder output (always computed,
        without gradient, by `panoptic_inference`) and every decoder output's class /
        mask logits (L + 1 of each) for `panoptic_loss`.
    """

    def __init__(self, voxel_channels: tuple[int, int, int],
                 image_channels: tuple[int, int, int],
                 config: PanopticConfig = _DEFAULT_CONFIG,
                 external_view_logits: bool = False) -> None:
        """`external_view_logits`: the semantic cue's per-view logits come from outside
        (the cue network, `eprecon.model.mono`), given to `forward`; no image head of
        its own is built."""
        super().__init__()
        if len(voxel_channels) != 3 or len(image_channels) != 3:
            raise ValueError("voxel_channels and image_channels need 3 entries each")
        self.config = config
        cfg = config
        d = cfg.hidden
        self.use_voxels = cfg.features_from in ("both", "voxels")
        self.use_images = cfg.features_from in ("both", "images")
        # Only the scales some block attends, plus the fine one (mask features), are built
        # and computed.
        self.scales = tuple(sorted({b % 3 for b in range(cfg.num_blocks)} | {2}))
        self.register_buffer("pe_matrix",
                             gaussian_fourier_matrix(cfg.pe_dims, cfg.pe_scale, cfg.pe_seed))
        self.pe_proj = nn.Linear(cfg.pe_dims, d)
        self.voxel_proj = nn.ModuleDict()
        self.image_attn = nn.ModuleDict()
        self.fuse = nn.ModuleDict()
        self.fuse_norm = nn.ModuleDict()
        parts = int(self.use_voxels) + int(self.use_images)
        for s in self.scales:
            key = str(s)
            if self.use_voxels:
                self.voxel_proj[key] = nn.Linear(voxel_channels[s], d)
            if self.use_images:
                stride = SCALE_STRIDES[s]
                c_img = image_channels[_BACKBONE_STRIDES.index(stride)]
                self.image_attn[key] = VoxelImageAttention(
                    c_img, d, cfg.heads, cfg.num_points, cfg.max_offset_px, stride,
                    cfg.max_depth_m)
            self.fuse[key] = nn.Linear(parts * d, d)
            self.fuse_norm[key] = nn.LayerNorm(d)
        self.level_embed = nn.Parameter(torch.zeros(3, d))
        nn.init.normal_(self.level_embed, std=0.02)
        self.query_feat = nn.Embedding(cfg.num_queries, d)
        self.query_pos = nn.Embedding(cfg.num_queries, d)
        self.blocks = nn.ModuleList([DecoderBlock(d, cfg.heads, cfg.ffn)
                                     for _ in range(cfg.num_blocks)])
        self.mask_features = nn.Linear(d, d)
        self.semantic_head = (nn.Linear(d, cfg.num_classes) if cfg.semantic_weight > 0
                              else None)
        self.view_head: SemanticHead2D | None = None
        self.external_view_logits = bool(external_view_logits)
        self.uses_semantic_cue = bool(cfg.semantic_cue and self.use_images)
        if self.uses_semantic_cue:
            if not self.external_view_logits:
                self.view_head = SemanticHead2D(
                    image_channels[0], cfg.num_classes,
                    context_channels=image_channels[2] if cfg.semantic_cue_context else 0)
            # Weight of the views' log-probabilities in the voxel logits; starts at 1 so
            # that a head trained on images alone (stage 1) labels voxels by itself.
            self.cue_gain = nn.Parameter(torch.ones(()))
        self.decoder_norm = nn.LayerNorm(d)
        # (the query decoder's parts: `query_parameters`)
        self.class_head = nn.Linear(d, cfg.num_classes + 1)
        self.mask_embed = nn.Sequential(nn.Linear(d, d), nn.ReLU(inplace=True),
                                        nn.Linear(d, d), nn.ReLU(inplace=True),
                                        nn.Linear(d, d))

    # -- features -----------------------------------------------------------------------
    def query_parameters(self) -> list[nn.Parameter]:
        """The parameters only the mask-transformer queries use (their embeddings, the
        level embeddings, the decoder blocks, the mask features and the class and mask
        heads); the per-voxel semantic head and the shared voxel / image feature layers
        are not among them."""
        parts = (self.query_feat, self.query_pos, self.blocks, self.mask_features,
                 self.decoder_norm, self.class_head, self.mask_embed)
        return [self.level_embed] + [p for part in parts for p in part.parameters()]

    def positional_encoding(self, coords: Tensor, grid: VoxelGrid, fbv: VoxelGrid) -> Tensor:
        """(N, D) encoding of (N, 3) voxel indices of `grid` (a level over `fbv`)."""
        origin = torch.tensor(grid.origin_m, dtype=torch.float64, device=coords.device)
        fbv_origin = torch.tensor(fbv.origin_m, dtype=torch.float64, device=coords.device)
        extent = torch.tensor(fbv.extent_m, dtype=torch.float64, device=coords.device)
        # Voxel centres in FBV-frame metres over the FBV extent: [0, 1] inside the FBV.
        centres = origin - fbv_origin + (coords.double() + 0.5) * grid.voxel_size_m
        return self.pe_proj(fourier_encode((centres / extent).float(), self.pe_matrix))

    def _scale(self, s: int, coords: Tensor, parent: Tensor | None, voxel_feats: Tensor,
               level: LevelOutput, inp: FragmentInput, features: list[Tensor]) -> _Scale:
        key = str(s)
        pos = self.positional_encoding(coords, level.grid, inp.fbv)
        parts: list[Tensor] = []
        voxel_part = None
        if self.use_voxels:
            voxel_part = self.voxel_proj[key](voxel_feats)
            parts.append(voxel_part)
        if self.use_images:
            query = pos if voxel_part is None else voxel_part + pos
            stride = SCALE_STRIDES[s]
            maps = features[_BACKBONE_STRIDES.index(stride)]
            centres = level.grid.centers(coords).to(query.device)
            parts.append(self.image_attn[key](query, centres, maps, inp))
        fused = self.fuse_norm[key](self.fuse[key](torch.cat(parts, dim=-1)))
        return _Scale(coords, parent, fused, pos)

    def _predict(self, x: Tensor, mask_feats: Tensor) -> tuple[Tensor, Tensor]:
        h = self.decoder_norm(x)
        return self.class_head(h), self.mask_embed(h) @ mask_feats.T

    # -- forward --------------------------------------------------------------------------
    def view_semantics(self, features: list[Tensor]) -> Tensor | None:
        """(V, C, h, w) per-pixel class logits at stride 4, or None without the cue."""
        if self.view_head is None:
            return None
        return self.view_head(features[0], features[2] if self.view_head.context else None)

    def forward(self, inp: FragmentInput, features: list[Tensor], recon: ReconOutput,
                view_logits: Tensor | None = None) -> PanopticOutput:
        """`view_logits`: `view_semantics(features)`, computed here when not given."""
        cfg = self.config
        if len(recon.levels) != 3:
            raise ValueError(f"the panoptic head needs 3 levels, got {len(recon.levels)}")
        if self.use_images and len(features) != 3:
            raise ValueError("features must be the backbone's maps at strides 4 / 8 / 16")
        fine = recon.fine
        occ = torch.nonzero(fine.occupied).squeeze(1)
        coords_f = fine.coords[occ]
        # Without the queries (eval mode, `run_queries` off) only the fine scale feeds
        # the semantic head.
        queries = self.training or cfg.run_queries
        scales: dict[int, _Scale] = {}
        for s in (self.scales if queries else (2,)):
            level = recon.levels[s]
            if s == 2:
                coords, parent, feats = coords_f, None, fine.feats[occ]
            else:
                ratio = level.grid.voxel_size_m / fine.grid.voxel_size_m
                factor = round(ratio)
                if factor < 1 or abs(ratio - factor) > 1e-6:
                    raise ValueError(f"level {s} does not nest over the fine level")
                coords, parent = unique_coords(parent_coords(coords_f, factor))
                feats = gather_level_features(level, coords)
            scales[s] = self._scale(s, coords, parent, feats, level, inp, features)
        class_logits, mask_logits = [], []
        if queries:
            mask_feats = self.mask_features(scales[2].feats)
            x = self.query_feat.weight
            query_pos = self.query_pos.weight
            cls, masks = self._predict(x, mask_feats)
            class_logits.append(cls)
            mask_logits.append(masks)
            for b, block in enumerate(self.blocks):
                sc = scales[b % 3]
                allowed = pooled_attention_mask(masks, sc.parent, sc.coords.shape[0],
                                                cfg.mask_threshold)
                x = block(x, query_pos, sc.feats + self.level_embed[b % 3], sc.pos, allowed)
                cls, masks = self._predict(x, mask_feats)
                class_logits.append(cls)
                mask_logits.append(masks)
            semantic, instance, labels, scores = panoptic_inference(cls, masks, cfg)
        else:
            n = coords_f.shape[0]
            semantic = instance = torch.zeros(n, dtype=torch.int64, device=coords_f.device)
            labels = torch.zeros(0, dtype=torch.int64, device=coords_f.device)
            scores = torch.zeros(0, device=coords_f.device)
        sem_logits = (self.semantic_head(scales[2].feats) if self.semantic_head is not None
                      else None)
        if sem_logits is not None and self.uses_semantic_cue:
            if view_logits is None:
                if self.external_view_logits:
                    raise ValueError("this head's semantic cue takes the views' logits from "
                                     "the cue network: pass view_logits")
                view_logits = self.view_semantics(features)
            assert view_logits is not None
            views = project_to_views(fine.grid.centers(coords_f).to(view_logits.device),
                                     inp.world_from_cam, inp.intrinsics,
                                     tuple(view_logits.shape[-2:]), _BACKBONE_STRIDES[0],
                                     cfg.max_depth_m)
            probs = semantic_cue_probs(view_logits, views, recon.depth_m)
            sem_logits = sem_logits + self.cue_gain * torch.log(probs + 1e-4)
        if cfg.semantic_from == "voxels" and sem_logits is not None:
            semantic, instance, labels, scores = voxel_semantic_panoptic(
                sem_logits, instance, scores)
            if cfg.component_min_voxels > 0:
                conf = torch.softmax(sem_logits.detach().float(), -1).amax(-1)
                semantic, instance, labels, scores = component_instances(
                    coords_f, semantic, instance, labels, scores, conf,
                    cfg.component_min_voxels, cfg.component_by_class)
        return PanopticOutput(coords_f, semantic, instance, labels, scores,
                              class_logits, mask_logits, sem_logits)
