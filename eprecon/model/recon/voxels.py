"""Per-level voxel work of the reconstruction: the voxels' image features (and depth cue),
the cue's vote and TSDF blend, and the choice of the next level's voxels."""

from __future__ import annotations

import torch
from torch import Tensor

from eprecon.geometry.sparse import decode_keys, encode_coords
from eprecon.geometry.volume import VoxelGrid, child_coords
from eprecon.model.depth_cue import CUE_CHANNELS, depth_cue_features
from eprecon.model.projection import project_to_views, sample_features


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
    # 2.5x the mean at the fine level (9 views x ~140k voxels). Summed a view at a time:
    # the (V, N, C) samples of every view at once held ~120 MB at the fine level of a
    # large fragment, for one sum (the adds are in view order either way).
    m = views.valid.to(feats.dtype)
    count = m.sum(0)
    total = None
    for v in range(feats.shape[0]):
        part = sample_features(feats[v:v + 1], views.grid[v:v + 1])[0] * m[v].unsqueeze(-1)
        total = part if total is None else total + part
    if total is None:  # no views
        total = feats.new_zeros((centres.shape[0], feats.shape[1]))
    mean = total / count.clamp_min(1.0).unsqueeze(1)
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
