"""Truncated signed distance fusion (TSDF) of depth maps into a dense voxel grid.

The state is explicit: a `TSDFVolume` goes into `integrate` and a new one comes out.

Conventions:
- `tsdf` is the projective signed distance `depth - z_cam` of each voxel centre, divided by
  the truncation distance `trunc_m` and clamped to [-1, 1]: positive in front of the
  observed surface (free space, the camera side), negative behind it, 0 on it.
- `weight` is the summed observation weight; a voxel is observed iff its weight is > 0.
  Unobserved voxels hold tsdf = +1 (an arbitrary but finite value; consumers must look at
  `observed`, not at the value).
- A voxel is updated by a view only where its centre projects into the image (in front
  of the camera), the depth at that pixel is a measurement (finite, 0 < depth <=
  `max_depth_m`) and the voxel is not more than `trunc_m` behind the surface. Voxels
  farther behind the surface are occluded: they stay as they were (unobserved if never
  seen), so the back of an object seen from one side does not become a surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from eprecon.geometry.camera import (
    Intrinsics,
    check_rigid,
    project_points,
    stack_intrinsics,
    transform_points,
    unproject_pixels,
)
from eprecon.geometry.volume import VoxelGrid

# Bilinear depth sampling falls back to the nearest pixel when the 4 neighbours span more
# than this fraction of `trunc_m`: interpolating across an occlusion edge would invent
# surfaces floating between the foreground and the background.
_BILINEAR_MAX_SPAN_OF_TRUNC = 0.5

# Pixels beyond a pixel's own edges within which a voxel centre may project and still
# sample it: 0 for nearest, up to 1 for bilinear (a neighbour of the 4); 1.5 for safety.
_FOOTPRINT_MARGIN_PX = 1.5

# Side of the pixel blocks whose largest depths bound the voxels a view can reach: small
# enough to follow the depth map, large enough that bounding costs nothing.
_BOX_BLOCK_PX = 16


@dataclass(frozen=True, eq=False)
class TSDFVolume:
    """A dense TSDF over a `VoxelGrid`.

    Attributes:
        grid: the voxel grid (corner origin, voxel size, dims).
        tsdf: (X, Y, Z) float32, signed distance in units of `trunc_m`, in [-1, 1];
            +1 where unobserved.
        weight: (X, Y, Z) float32, summed observation weight, 0 where unobserved; same
            dtype and device as `tsdf`.
        trunc_m: truncation distance, metres (> 0); typically 3 to 5 voxels.
    """

    grid: VoxelGrid
    tsdf: torch.Tensor
    weight: torch.Tensor
    trunc_m: float

    def __post_init__(self) -> None:
        _check_trunc(self.trunc_m)
        object.__setattr__(self, "trunc_m", float(self.trunc_m))
        for name in ("tsdf", "weight"):
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"TSDFVolume.{name} must be a torch.Tensor, got {type(value)}")
            if tuple(value.shape) != self.grid.dims:
                raise ValueError(f"TSDFVolume.{name} must have the grid's shape {self.grid.dims}, "
                                 f"got {tuple(value.shape)}")
            if not value.is_floating_point():
                raise ValueError(f"TSDFVolume.{name} must be floating point, got {value.dtype}")
        if self.tsdf.dtype != self.weight.dtype or self.tsdf.device != self.weight.device:
            raise ValueError(f"tsdf and weight disagree: {self.tsdf.dtype} on {self.tsdf.device}"
                             f" vs {self.weight.dtype} on {self.weight.device}")

    @classmethod
    def empty(cls, grid: VoxelGrid, trunc_m: float, dtype: torch.dtype = torch.float32,
              device: torch.device | str | None = None) -> TSDFVolume:
        """A volume with nothing observed: tsdf = +1, weight = 0 everywhere."""
        _check_trunc(trunc_m)
        return cls(grid, torch.ones(grid.dims, dtype=dtype, device=device),
                   torch.zeros(grid.dims, dtype=dtype, device=device), float(trunc_m))

    @property
    def observed(self) -> torch.Tensor:
        """(X, Y, Z) bool: voxels with weight > 0."""
        return self.weight > 0

    @property
    def sdf_m(self) -> torch.Tensor:
        """(X, Y, Z) float: truncated signed distance in metres (`tsdf * trunc_m`)."""
        return self.tsdf * self.trunc_m

    @property
    def device(self) -> torch.device:
        return self.tsdf.device

    def clone(self) -> TSDFVolume:
        """A deep copy (tensors copied)."""
        return TSDFVolume(self.grid, self.tsdf.clone(), self.weight.clone(), self.trunc_m)


def integrate(
    volume: TSDFVolume,
    depth: torch.Tensor,
    intrinsics: torch.Tensor | Intrinsics | list[Intrinsics],
    world_from_cam: torch.Tensor,
    max_depth_m: float = 3.0,
    *,
    obs_weight: float = 1.0,
    max_weight: float | None = None,
    sampling: str = "nearest",
    chunk_voxels: int = 1 << 19,
    inplace: bool = False,
) -> TSDFVolume:
    """Fuse depth maps into a TSDF, one view after the other.

    Each voxel centre is projected into the view (`camera.project_points`) and the depth
    is sampled at the pixel whose centre is nearest to the projection (`sampling="nearest"`,
    the default: no depth is ever invented), or bilinearly between the 4 surrounding pixels
    when all 4 are measurements within `0.5 * trunc_m` of each other, else nearest
    (`sampling="bilinear"`: smoother on planes, no mixing across depth discontinuities).
    The observation `sdf = depth - z_cam` updates the voxel where the depth is a
    measurement and `sdf >= -trunc_m`: `tsdf <- (tsdf * w + clamp(sdf / trunc_m, -1, 1) *
    obs_weight) / (w + obs_weight)`, `w <- min(w + obs_weight, max_weight)`.

    Only the voxels inside the bounding box of what the view can reach (the camera centre
    and its valid depths pushed `trunc_m` further) are visited, in chunks of at most
    about `chunk_voxels`, so memory stays bounded and the cost scales with the view's
    footprint rather than with the grid. Without `inplace`, each call copies the volume
    once (not once per view): for long sequences pass many views per call or use `inplace`.

    Args:
        volume: the state to fuse into; not modified unless `inplace`.
        depth: (H, W) or (V, H, W) float depth maps, metres along the camera's +z axis;
            0, negative or non-finite = no measurement; values beyond `max_depth_m` are
            ignored.
        intrinsics: (3, 3) or (V, 3, 3) float camera matrices for H x W images, pixels;
            or one `Intrinsics` (shared by all views) or a list of V.
        world_from_cam: (4, 4) or (V, 4, 4) float rigid poses, OpenCV axes, metres.
        max_depth_m: largest depth taken as a measurement, metres.
        obs_weight: weight of one observation (> 0).
        max_weight: optional cap on the accumulated weight (>= obs_weight); with it, older
            observations fade out, which lets a volume adapt to pose corrections.
        sampling: "nearest" or "bilinear".
        chunk_voxels: voxels processed per vectorised step (memory ~ 100 bytes each).
        inplace: update `volume`'s tensors in place and return `volume` itself.
    Returns:
        The updated `TSDFVolume` (same grid, trunc, dtype and device as `volume`).
    """
    if not isinstance(volume, TSDFVolume):
        raise ValueError(f"volume must be a TSDFVolume, got {type(volume)}")
    if sampling not in ("nearest", "bilinear"):
        raise ValueError(f"sampling must be 'nearest' or 'bilinear', got {sampling!r}")
    if not (math.isfinite(max_depth_m) and max_depth_m > 0):
        raise ValueError(f"max_depth_m must be positive and finite, got {max_depth_m}")
    if not (math.isfinite(obs_weight) and obs_weight > 0):
        raise ValueError(f"obs_weight must be positive and finite, got {obs_weight}")
    if max_weight is not None and not (math.isfinite(max_weight) and max_weight >= obs_weight):
        raise ValueError(f"max_weight must be finite and >= obs_weight ({obs_weight}), "
                         f"got {max_weight}")
    if int(chunk_voxels) < 1:
        raise ValueError(f"chunk_voxels must be >= 1, got {chunk_voxels}")

    device, dtype = volume.device, volume.tsdf.dtype
    depth = _as_depth_batch(depth).to(device=device, dtype=dtype)
    v_count, height, width = depth.shape
    k = _as_intrinsics_batch(intrinsics, v_count, (height, width))
    poses = _as_pose_batch(world_from_cam, v_count)

    if inplace:
        out = volume
    else:
        out = volume.clone()
    for view in range(v_count):
        _integrate_view(out, depth[view], k[view], poses[view], float(max_depth_m),
                        float(obs_weight), max_weight, sampling, int(chunk_voxels))
    return out


def _integrate_view(vol: TSDFVolume, depth: torch.Tensor, k64: torch.Tensor,
                    pose64: torch.Tensor, max_depth_m: float, obs_weight: float,
                    max_weight: float | None, sampling: str, chunk_voxels: int) -> None:
    """Fuse one (H, W) depth map into `vol`'s tensors in place.

    `k64` (3, 3) and `pose64` (4, 4) are CPU float64.
    """
    height, width = depth.shape
    valid = torch.isfinite(depth) & (depth > 0) & (depth <= max_depth_m)
    if not bool(valid.any()):
        return
    depth = torch.where(valid, depth, torch.zeros_like(depth))
    box = _view_box(vol, depth, k64, pose64)
    if box is None:
        return
    lo, hi = box
    grid = vol.grid
    device, dtype = vol.device, vol.tsdf.dtype
    trunc = vol.trunc_m
    pose = pose64.to(device=device, dtype=dtype)
    k = k64.to(device=device, dtype=dtype)
    depth_flat = depth.reshape(-1)
    # Centres along each axis computed in float64: world coordinates of a large grid lose
    # sub-millimetre precision if accumulated in float32.
    axes = [
        (grid.origin_m[a] + (torch.arange(lo[a], hi[a] + 1, dtype=torch.float64) + 0.5)
         * grid.voxel_size_m).to(device=device, dtype=dtype)
        for a in range(3)
    ]
    nx, ny, nz = (len(ax) for ax in axes)
    rows_x = max(1, chunk_voxels // (ny * nz))
    rows_y = ny if rows_x > 1 else max(1, min(ny, chunk_voxels // nz))
    for xa in range(0, nx, rows_x):
        xb = min(nx, xa + rows_x)
        for ya in range(0, ny, rows_y):
            yb = min(ny, ya + rows_y)
            cx, cy, cz = axes[0][xa:xb], axes[1][ya:yb], axes[2]
            shape = (len(cx), len(cy), len(cz))
            points = torch.stack(torch.broadcast_tensors(
                cx[:, None, None], cy[None, :, None], cz[None, None, :]), dim=-1).reshape(-1, 3)
            proj = project_points(points, pose, k, (height, width))
            uv, z, inside = proj.uv[0], proj.depth[0], proj.in_image[0]
            if sampling == "nearest":
                d = _sample_nearest(depth_flat, uv, inside, width, height)
            else:
                d = _sample_bilinear(depth, uv, inside, _BILINEAR_MAX_SPAN_OF_TRUNC * trunc)
            sdf = d - z
            update = inside & (d > 0) & (sdf >= -trunc)
            if not bool(update.any()):
                continue
            x0, y0, z0 = lo[0] + xa, lo[1] + ya, lo[2]
            region = (slice(x0, x0 + shape[0]), slice(y0, y0 + shape[1]),
                      slice(z0, z0 + shape[2]))
            t_old = vol.tsdf[region].reshape(-1)
            w_old = vol.weight[region].reshape(-1)
            obs = torch.clamp(sdf / trunc, -1.0, 1.0)
            w_sum = w_old + obs_weight
            t_new = torch.where(update, (t_old * w_old + obs * obs_weight) / w_sum, t_old)
            if max_weight is not None:
                w_sum = torch.clamp(w_sum, max=max_weight)
            w_new = torch.where(update, w_sum, w_old)
            vol.tsdf[region] = t_new.reshape(shape)
            vol.weight[region] = w_new.reshape(shape)


def _sample_nearest(depth_flat: torch.Tensor, uv: torch.Tensor, inside: torch.Tensor,
                    width: int, height: int) -> torch.Tensor:
    """(N,) depth at the pixel nearest to each (N, 2) uv; 0 where not `inside`."""
    # Pixel (i, j) covers [i - 0.5, i + 0.5): the nearest pixel is floor(uv + 0.5). The clamp
    # only guards the garbage uv of points outside the image, which are masked anyway.
    u = torch.floor(uv[:, 0] + 0.5).clamp_(0, width - 1).long()
    v = torch.floor(uv[:, 1] + 0.5).clamp_(0, height - 1).long()
    d = depth_flat[v * width + u]
    return torch.where(inside, d, torch.zeros_like(d))


def _sample_bilinear(depth: torch.Tensor, uv: torch.Tensor, inside: torch.Tensor,
                     max_span_m: float) -> torch.Tensor:
    """(N,) bilinear depth of (H, W) `depth` at (N, 2) uv, nearest across discontinuities."""
    height, width = depth.shape
    flat = depth.reshape(-1)
    u = uv[:, 0].clamp(0, width - 1)
    v = uv[:, 1].clamp(0, height - 1)
    u0 = torch.floor(u).long().clamp_(0, max(width - 2, 0))
    v0 = torch.floor(v).long().clamp_(0, max(height - 2, 0))
    u1 = (u0 + 1).clamp_(max=width - 1)
    v1 = (v0 + 1).clamp_(max=height - 1)
    fu = (u - u0.to(u.dtype)).clamp_(0, 1)
    fv = (v - v0.to(v.dtype)).clamp_(0, 1)
    d00, d01 = flat[v0 * width + u0], flat[v0 * width + u1]
    d10, d11 = flat[v1 * width + u0], flat[v1 * width + u1]
    quad = torch.stack([d00, d01, d10, d11])
    smooth = (quad > 0).all(0) & ((quad.amax(0) - quad.amin(0)) <= max_span_m)
    bilinear = (d00 * (1 - fu) + d01 * fu) * (1 - fv) + (d10 * (1 - fu) + d11 * fu) * fv
    nearest = _sample_nearest(flat, uv, inside, width, height)
    d = torch.where(smooth, bilinear, nearest)
    return torch.where(inside, d, torch.zeros_like(d))


def _view_box(vol: TSDFVolume, depth: torch.Tensor, k64: torch.Tensor, pose64: torch.Tensor
              ) -> tuple[list[int], list[int]] | None:
    """Inclusive voxel index range [lo, hi] that one view can update, or None if empty.

    `depth` is (H, W) with 0 wherever there is no measurement. A voxel is updated only if
    it samples a valid pixel near its projection and lies no farther than that pixel's
    depth + trunc. The image is cut into blocks of pixels; the rays through a block's
    corners (widened by the sampling footprint), cut at the block's largest depth + trunc,
    span a pyramid with the camera centre that holds every voxel the block can update.
    The box of those few points is exact to within a block and costs next to nothing.
    """
    height, width = depth.shape
    b = _BOX_BLOCK_PX
    block_max = torch.nn.functional.max_pool2d(depth.detach()[None, None], b, ceil_mode=True)
    block_max = block_max[0, 0].to(device="cpu", dtype=torch.float64)
    rows, cols = torch.nonzero(block_max > 0, as_tuple=True)
    if rows.numel() == 0:
        return None
    far = block_max[rows, cols] + vol.trunc_m
    m = _FOOTPRINT_MARGIN_PX
    u_lo = cols.double() * b - 0.5 - m
    u_hi = torch.clamp((cols.double() + 1) * b, max=width) - 0.5 + m
    v_lo = rows.double() * b - 0.5 - m
    v_hi = torch.clamp((rows.double() + 1) * b, max=height) - 0.5 + m
    corners = torch.stack([torch.stack([u_lo, v_lo], -1), torch.stack([u_hi, v_lo], -1),
                           torch.stack([u_lo, v_hi], -1), torch.stack([u_hi, v_hi], -1)])
    p_cam = unproject_pixels(corners.reshape(-1, 2), far.repeat(4), k64)
    p_world = torch.cat([transform_points(pose64, p_cam), pose64[None, :3, 3]])
    origin = torch.tensor(vol.grid.origin_m, dtype=torch.float64)
    s = vol.grid.voxel_size_m
    lo_i = torch.floor((p_world.amin(0) - origin) / s - 0.5).long().clamp(min=0)
    hi_i = torch.ceil((p_world.amax(0) - origin) / s - 0.5).long()
    hi_i = torch.minimum(hi_i, torch.tensor(vol.grid.dims) - 1)
    if bool((hi_i < lo_i).any()):
        return None
    return lo_i.tolist(), hi_i.tolist()


def _check_trunc(trunc_m: float) -> None:
    try:
        value = float(trunc_m)
    except (TypeError, ValueError) as err:
        raise ValueError(f"trunc_m must be a positive number, got {trunc_m!r}") from err
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"trunc_m must be positive and finite, got {trunc_m}")


def _as_depth_batch(depth: torch.Tensor) -> torch.Tensor:
    depth = torch.as_tensor(depth)
    if depth.dim() == 2:
        depth = depth.unsqueeze(0)
    if depth.dim() != 3:
        raise ValueError(f"depth must be (H, W) or (V, H, W), got {tuple(depth.shape)}")
    if not depth.is_floating_point():
        raise ValueError(f"depth must be floating point metres, got {depth.dtype} "
                         "(convert integer millimetres to metres first)")
    if depth.shape[1] == 0 or depth.shape[2] == 0:
        raise ValueError(f"depth maps must be non-empty, got {tuple(depth.shape)}")
    return depth


def _as_intrinsics_batch(intrinsics: torch.Tensor | Intrinsics | list[Intrinsics],
                         v_count: int, image_size: tuple[int, int]) -> torch.Tensor:
    """(V, 3, 3) CPU float64 camera matrices, checked."""
    height, width = image_size
    if isinstance(intrinsics, Intrinsics):
        intrinsics = [intrinsics] * v_count
    if isinstance(intrinsics, (list, tuple)) and all(isinstance(i, Intrinsics)
                                                     for i in intrinsics):
        for i in intrinsics:
            if (i.width, i.height) != (width, height):
                raise ValueError(f"intrinsics are for {i.width}x{i.height} images but the "
                                 f"depth maps are {width}x{height}")
        k = stack_intrinsics(list(intrinsics), torch.float64)
    else:
        k = torch.as_tensor(intrinsics).detach().to(device="cpu", dtype=torch.float64)
    if k.shape == (3, 3):
        k = k.unsqueeze(0).expand(v_count, 3, 3)
    if k.shape != (v_count, 3, 3):
        raise ValueError(f"intrinsics must be (3, 3) or ({v_count}, 3, 3) for {v_count} depth "
                         f"maps, got {tuple(k.shape)}")
    if not bool(torch.isfinite(k).all()):
        raise ValueError("intrinsics must be finite")
    if bool((k[:, 0, 0] <= 0).any() or (k[:, 1, 1] <= 0).any()):
        raise ValueError("intrinsics must have positive focal lengths")
    return k


def _as_pose_batch(world_from_cam: torch.Tensor, v_count: int) -> torch.Tensor:
    """(V, 4, 4) CPU float64 poses, checked to be finite rigid transforms."""
    poses = torch.as_tensor(world_from_cam).detach().to(device="cpu", dtype=torch.float64)
    if poses.dim() == 2:
        poses = poses.unsqueeze(0)
    if poses.shape != (v_count, 4, 4):
        raise ValueError(f"world_from_cam must be (4, 4) or ({v_count}, 4, 4) for {v_count} "
                         f"depth maps, got {tuple(poses.shape)}")
    ok = check_rigid(poses)
    if not bool(ok.all()):
        bad = torch.nonzero(~ok).flatten().tolist()
        raise ValueError(f"world_from_cam of view(s) {bad} is not a finite rigid transform")
    return poses
