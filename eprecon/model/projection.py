"""Image features at voxels: projection into the views and per-view sampling.

These are the model's link between 2D and 3D. Every function takes voxel centres in world
metres and views as (V, 4, 4) `world_from_cam` poses with (V, 3, 3) intrinsics of the
full-resolution image; feature maps at a stride s are sampled through
`Intrinsics.at_stride`-equivalent matrices (`intrinsics_at_stride`).
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor
from torch.nn import functional as F

from eprecon.geometry.camera import project_points, uv_to_grid_sample


def intrinsics_at_stride(intrinsics: Tensor, stride: int) -> Tensor:
    """(V, 3, 3) camera matrices of feature maps at `stride` of (V, 3, 3) image matrices.

    The same rule as `Intrinsics.at_stride`: the image plane scales about its corner.
    """
    k = intrinsics.clone()
    s = float(stride)
    k[..., 0, 0] = intrinsics[..., 0, 0] / s
    k[..., 1, 1] = intrinsics[..., 1, 1] / s
    k[..., 0, 2] = (intrinsics[..., 0, 2] + 0.5) / s - 0.5
    k[..., 1, 2] = (intrinsics[..., 1, 2] + 0.5) / s - 0.5
    return k


@dataclass(frozen=True)
class ViewSamples:
    """Where voxels fall in each view.

    Attributes:
        uv: (V, N, 2) float pixel coordinates at the feature map's resolution.
        grid: (V, N, 2) the same as `grid_sample` coordinates in [-1, 1].
        valid: (V, N) bool, in front of the camera, inside the map, within max depth.
        depth: (V, N) float metres.
    """

    uv: Tensor
    grid: Tensor
    valid: Tensor
    depth: Tensor


def project_to_views(points_world: Tensor, world_from_cam: Tensor, intrinsics: Tensor,
                     feature_size: tuple[int, int], stride: int,
                     max_depth_m: float | None = None) -> ViewSamples:
    """Project (N, 3) world points into V feature maps of `feature_size` = (h, w) at `stride`.

    Args:
        points_world: (N, 3) float32, metres.
        world_from_cam: (V, 4, 4) poses.
        intrinsics: (V, 3, 3) matrices of the full-resolution images.
        feature_size: (h, w) of the feature maps.
        stride: image pixels per feature pixel.
        max_depth_m: points farther along +z count as not seen (None: no limit).
    """
    k = intrinsics_at_stride(intrinsics.to(points_world.dtype), stride)
    proj = project_points(points_world, world_from_cam.to(points_world.dtype), k, feature_size)
    valid = proj.valid
    if max_depth_m is not None:
        valid = valid & (proj.depth <= max_depth_m)
    grid = uv_to_grid_sample(proj.uv, feature_size)
    return ViewSamples(proj.uv, grid, valid, proj.depth)


def sample_features(feats: Tensor, grid: Tensor) -> Tensor:
    """Bilinear samples of V feature maps.

    Args:
        feats: (V, C, h, w) float.
        grid: (V, N, 2) or (V, N, P, 2) `grid_sample` coordinates (see `ViewSamples.grid`).
    Returns:
        (V, N, C) or (V, N, P, C); zero outside the maps.
    """
    squeeze = grid.dim() == 3
    g = grid.unsqueeze(2) if squeeze else grid
    out = F.grid_sample(feats, g.to(feats.dtype), mode="bilinear", padding_mode="zeros",
                        align_corners=False)  # (V, C, N, P)
    out = out.permute(0, 2, 3, 1)
    return out.squeeze(2) if squeeze else out


def masked_mean_var(values: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Mean and variance over views where `mask` holds (EPRecon eq. 1-2).

    Args:
        values: (V, N, C) per-view features.
        mask: (V, N) bool, the view sees the voxel.
    Returns:
        mean (N, C), var (N, C), count (N,) float: views that see each voxel; mean and var
        are 0 where count is 0.
    """
    m = mask.to(values.dtype).unsqueeze(-1)
    count = m.sum(0)  # (N, 1)
    denom = count.clamp_min(1.0)
    mean = (values * m).sum(0) / denom
    var = ((values - mean.unsqueeze(0)).square() * m).sum(0) / denom
    return mean, var, count.squeeze(-1)
