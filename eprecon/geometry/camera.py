"""Pinhole cameras and rigid poses: projection and back-projection, batched over views.

Conventions (used everywhere in eprecon):
- Camera axes are OpenCV's: +x right, +y down, +z forward (the viewing direction).
- A pose is `world_from_cam`: a (4, 4) rigid transform taking camera coordinates to world
  coordinates, metres. `cam_from_world` is its inverse.
- Pixel coordinates `uv` are continuous with the centre of the top-left pixel at (0, 0)
  (OpenCV's convention), so pixel (u, v) covers [u - 0.5, u + 0.5) x [v - 0.5, v + 0.5).
  An image of width W holds u in [-0.5, W - 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

# Poses that drift this far from a rotation are rejected rather than silently used:
# readers report them as bad input.
RIGID_ATOL = 1e-3


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one image, in pixels, for an image of `width` x `height`."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"Intrinsics.{name} must be finite, got {value}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_matrix(cls, k: torch.Tensor | list, width: int, height: int) -> Intrinsics:
        """From a (3, 3) (or the top-left of a (4, 4)) camera matrix."""
        k = torch.as_tensor(k, dtype=torch.float64)
        if k.shape not in ((3, 3), (4, 4)):
            raise ValueError(f"intrinsic matrix must be 3x3 or 4x4, got {tuple(k.shape)}")
        if abs(float(k[0, 1])) > 1e-6:
            raise ValueError("intrinsic matrices with skew are not supported")
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                   int(width), int(height))

    def matrix(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(3, 3) camera matrix K."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype
        )

    def resized(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the same camera after resizing the image to `width` x `height`.

        The image plane is scaled about its corner (-0.5, -0.5), not about pixel (0, 0),
        so that a point keeps its place relative to the image's edges at any resolution.
        """
        sx = width / self.width
        sy = height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy,
            (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
            int(width), int(height),
        )

    def rotated(self, cw_deg: int) -> Intrinsics:
        """Intrinsics of the same camera after turning its image `cw_deg` (0, 90, 180 or
        270) degrees clockwise, as a phone video's rotation flag does (`cv2.rotate`).

        Pixel (u, v) of a W x H image goes to (H - 1 - v, u) at 90 degrees, to
        (W - 1 - u, H - 1 - v) at 180 and to (v, W - 1 - u) at 270; the camera's axes
        turn with it (`image_rotation`).
        """
        w, h = self.width, self.height
        turns = _quarter_turns(cw_deg)
        if turns == 0:
            return self
        if turns == 1:
            return Intrinsics(self.fy, self.fx, h - 1 - self.cy, self.cx, h, w)
        if turns == 2:
            return Intrinsics(self.fx, self.fy, w - 1 - self.cx, h - 1 - self.cy, w, h)
        return Intrinsics(self.fy, self.fx, self.cy, w - 1 - self.cx, h, w)

    def at_stride(self, stride: int) -> Intrinsics:
        """Intrinsics of a feature map at `stride` (e.g. 4, 8, 16) of this image.

        The feature map is `ceil(width / stride)` wide, as a stride-s convolution with
        padding gives; its pixel i covers image pixels [i*s, (i+1)*s).
        """
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        s = float(stride)
        return Intrinsics(
            self.fx / s, self.fy / s, (self.cx + 0.5) / s - 0.5, (self.cy + 0.5) / s - 0.5,
            math.ceil(self.width / stride), math.ceil(self.height / stride),
        )

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))


def _quarter_turns(cw_deg: int) -> int:
    if int(cw_deg) % 90 != 0:
        raise ValueError(f"an image turns by a multiple of 90 degrees, got {cw_deg}")
    return (int(cw_deg) // 90) % 4


def image_rotation(cw_deg: int) -> np.ndarray:
    """(3, 3) float64 rotation `turned_from_cam`: a camera's axes (OpenCV: x right, y down,
    z forward) to those of its image turned `cw_deg` degrees clockwise (x, y, z) ->
    (-y, x, z) at 90, (-x, -y, z) at 180, (y, -x, z) at 270. A pose of the unturned
    camera becomes `world_from_cam @ R.T` as a (4, 4) with R in its top-left."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][_quarter_turns(cw_deg)]
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def stack_intrinsics(intrinsics: list[Intrinsics], dtype: torch.dtype = torch.float32
                     ) -> torch.Tensor:
    """(V, 3, 3) camera matrices of V views."""
    if not intrinsics:
        return torch.zeros((0, 3, 3), dtype=dtype)
    return torch.stack([k.matrix(dtype) for k in intrinsics])


def check_rigid(world_from_cam: torch.Tensor, atol: float = RIGID_ATOL) -> torch.Tensor:
    """Per-pose validity of rigid transforms.

    Args:
        world_from_cam: (..., 4, 4) float poses.
    Returns:
        (...,) bool: True where the pose is finite, its rotation orthonormal with
        determinant +1 (within `atol`) and its last row (0, 0, 0, 1).
    """
    if world_from_cam.shape[-2:] != (4, 4):
        raise ValueError(f"poses must be (..., 4, 4), got {tuple(world_from_cam.shape)}")
    t = world_from_cam.double()
    finite = torch.isfinite(t).flatten(-2).all(-1)
    t = torch.where(torch.isfinite(t), t, torch.zeros_like(t))
    r = t[..., :3, :3]
    eye = torch.eye(3, dtype=t.dtype, device=t.device)
    ortho = (r @ r.transpose(-1, -2) - eye).abs().flatten(-2).amax(-1) <= atol
    det_ok = (torch.linalg.det(r) - 1.0).abs() <= atol
    last = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=t.dtype, device=t.device)
    last_ok = (t[..., 3, :] - last).abs().amax(-1) <= atol
    return finite & ortho & det_ok & last_ok


def invert_rigid(transform: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms, exact for rotations (R^T, -R^T t).

    Args:
        transform: (..., 4, 4) rigid transforms, e.g. `world_from_cam`.
    Returns:
        (..., 4, 4) inverses, e.g. `cam_from_world`.
    """
    if transform.shape[-2:] != (4, 4):
        raise ValueError(f"transforms must be (..., 4, 4), got {tuple(transform.shape)}")
    r = transform[..., :3, :3]
    t = transform[..., :3, 3:]
    out = torch.zeros_like(transform)
    rt = r.transpose(-1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3:] = -rt @ t
    out[..., 3, 3] = 1.0
    return out


def transform_points(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid/affine transforms to points.

    Args:
        transform: (4, 4) or (V, 4, 4).
        points: (N, 3) or (V, N, 3), same dtype as `transform`.
    Returns:
        (N, 3) for a single transform and (N, 3) points, else (V, N, 3).
    """
    if transform.shape[-2:] != (4, 4):
        raise ValueError(f"transform must be (..., 4, 4), got {tuple(transform.shape)}")
    if points.shape[-1] != 3:
        raise ValueError(f"points must be (..., 3), got {tuple(points.shape)}")
    r = transform[..., :3, :3]
    t = transform[..., :3, 3]
    if transform.dim() == 2:
        return points @ r.transpose(-1, -2) + t
    if points.dim() == 2:
        points = points.unsqueeze(0)
    return points @ r.transpose(-1, -2) + t.unsqueeze(-2)


@dataclass(frozen=True)
class Projection:
    """Points projected into V views.

    Attributes:
        uv: (V, N, 2) float pixel coordinates (garbage where `depth <= 0`).
        depth: (V, N) float, metres along the camera's +z axis.
        in_front: (V, N) bool, depth > `min_depth_m`.
        in_image: (V, N) bool, in front and the projection falls inside the image.
    """

    uv: torch.Tensor
    depth: torch.Tensor
    in_front: torch.Tensor
    in_image: torch.Tensor

    @property
    def valid(self) -> torch.Tensor:
        """(V, N) bool: in front of the camera and inside the image."""
        return self.in_front & self.in_image


def project_points(
    points_world: torch.Tensor,
    world_from_cam: torch.Tensor,
    intrinsics: torch.Tensor,
    image_size: tuple[int, int],
    min_depth_m: float = 1e-3,
) -> Projection:
    """Project world points into V pinhole views.

    Args:
        points_world: (N, 3) float, metres.
        world_from_cam: (V, 4, 4) or (4, 4) float poses, OpenCV axes.
        intrinsics: (V, 3, 3) or (3, 3) camera matrices, pixels.
        image_size: (height, width) in pixels of the images `intrinsics` refer to.
        min_depth_m: points closer than this to the camera plane count as behind it.
    Returns:
        A `Projection` with (V, N) fields (V = 1 for unbatched poses).
    """
    if points_world.dim() != 2 or points_world.shape[-1] != 3:
        raise ValueError(f"points_world must be (N, 3), got {tuple(points_world.shape)}")
    if world_from_cam.dim() == 2:
        world_from_cam = world_from_cam.unsqueeze(0)
    if intrinsics.dim() == 2:
        intrinsics = intrinsics.unsqueeze(0).expand(world_from_cam.shape[0], 3, 3)
    if intrinsics.shape[-2:] != (3, 3) or intrinsics.shape[0] != world_from_cam.shape[0]:
        raise ValueError(
            f"intrinsics must be (V, 3, 3) matching {world_from_cam.shape[0]} poses, "
            f"got {tuple(intrinsics.shape)}"
        )
    height, width = image_size
    cam_from_world = invert_rigid(world_from_cam.to(dtype=points_world.dtype,
                                                    device=points_world.device))
    p_cam = transform_points(cam_from_world, points_world)  # (V, N, 3)
    depth = p_cam[..., 2]
    in_front = depth > min_depth_m
    # Dividing by a clamped depth keeps uv finite behind the camera; those are masked out.
    z = torch.where(in_front, depth, torch.ones_like(depth))
    k = intrinsics.to(dtype=points_world.dtype, device=points_world.device)
    u = k[:, 0, 0, None] * p_cam[..., 0] / z + k[:, 0, 2, None]
    v = k[:, 1, 1, None] * p_cam[..., 1] / z + k[:, 1, 2, None]
    uv = torch.stack([u, v], dim=-1)
    in_image = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    return Projection(uv=uv, depth=depth, in_front=in_front, in_image=in_image & in_front)


def unproject_pixels(uv: torch.Tensor, depth: torch.Tensor, intrinsics: torch.Tensor
                     ) -> torch.Tensor:
    """Camera-frame points of pixels at given depths.

    Args:
        uv: (..., N, 2) pixel coordinates.
        depth: (..., N) metres along +z.
        intrinsics: (3, 3) or (..., 3, 3) camera matrices matching the batch dims of `uv`.
    Returns:
        (..., N, 3) points in camera coordinates, metres.
    """
    if uv.shape[-1] != 2 or uv.shape[:-1] != depth.shape:
        raise ValueError(f"uv (..., N, 2) and depth (..., N) disagree: "
                         f"{tuple(uv.shape)} vs {tuple(depth.shape)}")
    k = intrinsics.to(uv.dtype)
    fx, fy = k[..., 0, 0, None], k[..., 1, 1, None]
    cx, cy = k[..., 0, 2, None], k[..., 1, 2, None]
    x = (uv[..., 0] - cx) / fx * depth
    y = (uv[..., 1] - cy) / fy * depth
    return torch.stack([x, y, depth], dim=-1)


def pixel_grid(height: int, width: int, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> torch.Tensor:
    """(H, W, 2) pixel centres (u, v)."""
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v], dim=-1)


def backproject_depth(
    depth: torch.Tensor, intrinsics: torch.Tensor, world_from_cam: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World points of every pixel of V depth maps.

    Args:
        depth: (V, H, W) float metres; 0 (or non-finite) means no measurement.
        intrinsics: (V, 3, 3) camera matrices for H x W images.
        world_from_cam: (V, 4, 4) poses.
    Returns:
        points: (V, H, W, 3) world points, metres (zeros where invalid).
        valid: (V, H, W) bool, depth > 0 and finite.
    """
    if depth.dim() != 3:
        raise ValueError(f"depth must be (V, H, W), got {tuple(depth.shape)}")
    v_count, height, width = depth.shape
    valid = torch.isfinite(depth) & (depth > 0)
    d = torch.where(valid, depth, torch.zeros_like(depth))
    uv = pixel_grid(height, width, depth.dtype, depth.device).reshape(1, -1, 2)
    uv = uv.expand(v_count, -1, -1)
    p_cam = unproject_pixels(uv, d.reshape(v_count, -1), intrinsics)
    p_world = transform_points(world_from_cam.to(dtype=depth.dtype, device=depth.device), p_cam)
    return p_world.reshape(v_count, height, width, 3), valid


def uv_to_grid_sample(uv: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Pixel coordinates to `torch.nn.functional.grid_sample` coordinates.

    With `align_corners=False`, -1 and +1 are the outer edges of the corner pixels,
    which matches this module's pixel convention exactly.

    Args:
        uv: (..., 2) pixel coordinates of an image of `image_size` = (height, width).
    Returns:
        (..., 2) normalised coordinates in [-1, 1] for in-image points.
    """
    height, width = image_size
    scale = torch.tensor([2.0 / width, 2.0 / height], dtype=uv.dtype, device=uv.device)
    return (uv + 0.5) * scale - 1.0


def frustum_corners(
    world_from_cam: torch.Tensor, intrinsics: torch.Tensor, image_size: tuple[int, int],
    max_depth_m: float, min_depth_m: float = 0.0,
) -> torch.Tensor:
    """The 8 corners of each view's frustum between `min_depth_m` and `max_depth_m`.

    Args:
        world_from_cam: (V, 4, 4) poses.
        intrinsics: (V, 3, 3) camera matrices.
        image_size: (height, width).
    Returns:
        (V, 8, 3) world points, metres; with min_depth_m = 0 the 4 near corners coincide
        with the camera centre.
    """
    height, width = image_size
    dtype, device = world_from_cam.dtype, world_from_cam.device
    corners_uv = torch.tensor(
        [[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]],
        dtype=dtype, device=device,
    )
    v_count = world_from_cam.shape[0]
    uv = corners_uv.repeat(2, 1).unsqueeze(0).expand(v_count, 8, 2)
    depth = torch.tensor([min_depth_m] * 4 + [max_depth_m] * 4, dtype=dtype,
                         device=device).expand(v_count, 8)
    p_cam = unproject_pixels(uv, depth, intrinsics.to(dtype=dtype, device=device))
    return transform_points(world_from_cam, p_cam)


def look_at(eye: torch.Tensor | list, target: torch.Tensor | list,
            up: torch.Tensor | list = (0.0, 0.0, 1.0)) -> torch.Tensor:
    """`world_from_cam` (4, 4) float64 of a camera at `eye` looking at `target`.

    OpenCV axes: the camera's +z points at the target and its +y points away from `up`
    (image rows go down). Useful for tests and synthetic trajectories.
    """
    eye = torch.as_tensor(eye, dtype=torch.float64)
    target = torch.as_tensor(target, dtype=torch.float64)
    up = torch.as_tensor(up, dtype=torch.float64)
    z = target - eye
    if float(z.norm()) < 1e-9:
        raise ValueError("eye and target coincide")
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if float(x.norm()) < 1e-9:
        raise ValueError("viewing direction is parallel to up")
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    out = torch.eye(4, dtype=torch.float64)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x, y, z, eye
    return out
