"""Regular voxel grids: the fragment bounding volume (FBV) and its coarse-to-fine levels.

A `VoxelGrid` is an axis-aligned box of `dims` voxels of edge `voxel_size_m` whose minimum
corner is `origin_m` (world frame, metres). Voxel (i, j, k) is the cube
`origin_m + [i, i+1) x [j, j+1) x [k, k+1) * voxel_size_m`; its centre is at
`origin_m + (ijk + 0.5) * voxel_size_m`. Because levels share the corner, the 8 fine voxels
2c + {0, 1}^3 tile coarse voxel c exactly, and coordinate maps between levels are integer
shifts and floor divisions.

FBV origins are snapped to a world lattice of `snap_voxels * voxel_size_m` (32 cm in the
paper's setting), so the voxels of every fragment, at every level, coincide with one global
grid: fusion across fragments then adds integer offsets and never resamples.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

from eprecon.geometry.camera import frustum_corners


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel grid in the world frame.

    Attributes:
        origin_m: world coordinates of the grid's minimum corner, metres.
        voxel_size_m: voxel edge length, metres.
        dims: number of voxels along x, y, z.
    """

    origin_m: tuple[float, float, float]
    voxel_size_m: float
    dims: tuple[int, int, int]

    def __post_init__(self) -> None:
        if len(self.origin_m) != 3 or len(self.dims) != 3:
            raise ValueError("origin_m and dims must have 3 entries")
        if not all(math.isfinite(float(o)) for o in self.origin_m):
            raise ValueError(f"origin_m must be finite, got {self.origin_m}")
        if not (self.voxel_size_m > 0 and math.isfinite(self.voxel_size_m)):
            raise ValueError(f"voxel_size_m must be positive, got {self.voxel_size_m}")
        if any(int(d) <= 0 for d in self.dims):
            raise ValueError(f"dims must be positive, got {self.dims}")
        object.__setattr__(self, "origin_m", tuple(float(o) for o in self.origin_m))
        object.__setattr__(self, "dims", tuple(int(d) for d in self.dims))
        object.__setattr__(self, "voxel_size_m", float(self.voxel_size_m))

    # -- size -------------------------------------------------------------------------
    @property
    def num_voxels(self) -> int:
        return self.dims[0] * self.dims[1] * self.dims[2]

    @property
    def extent_m(self) -> tuple[float, float, float]:
        return tuple(d * self.voxel_size_m for d in self.dims)  # type: ignore[return-value]

    def bounds_m(self) -> torch.Tensor:
        """(2, 3) float64: minimum and maximum corner, metres."""
        lo = torch.tensor(self.origin_m, dtype=torch.float64)
        return torch.stack([lo, lo + torch.tensor(self.extent_m, dtype=torch.float64)])

    # -- transforms -------------------------------------------------------------------
    def world_from_voxel(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """(4, 4) affine map from voxel index coordinates (centre of voxel i at i) to world."""
        s = self.voxel_size_m
        out = torch.eye(4, dtype=dtype) * s
        out[3, 3] = 1.0
        out[:3, 3] = torch.tensor(self.origin_m, dtype=dtype) + 0.5 * s
        return out

    def voxel_from_world(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """(4, 4) inverse of `world_from_voxel`."""
        s = self.voxel_size_m
        out = torch.eye(4, dtype=dtype) / s
        out[3, 3] = 1.0
        out[:3, 3] = -(torch.tensor(self.origin_m, dtype=dtype) + 0.5 * s) / s
        return out

    def world_to_index(self, points_world: torch.Tensor) -> torch.Tensor:
        """Continuous voxel coordinates of world points.

        Args:
            points_world: (N, 3) float, metres.
        Returns:
            (N, 3) same dtype; the centre of voxel (i, j, k) maps to (i, j, k).
        """
        _check_points(points_world)
        origin = torch.tensor(self.origin_m, dtype=points_world.dtype, device=points_world.device)
        return (points_world - origin) / self.voxel_size_m - 0.5

    def index_of(self, points_world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The voxel that holds each point.

        Args:
            points_world: (N, 3) float, metres.
        Returns:
            ijk: (N, 3) int64 voxel indices (may lie outside the grid).
            inside: (N,) bool, the voxel is inside the grid.
        """
        ijk = torch.floor(self.world_to_index(points_world) + 0.5).long()
        return ijk, self.contains(ijk)

    def centers(self, ijk: torch.Tensor | None = None, dtype: torch.dtype = torch.float32
                ) -> torch.Tensor:
        """World coordinates of voxel centres.

        Args:
            ijk: (N, 3) integer voxel indices; all voxels of the grid (x-major, z fastest,
                matching `linear_index`) when None.
        Returns:
            (N, 3) `dtype`, metres.
        """
        if ijk is None:
            ijk = self.all_indices()
        if ijk.dim() != 2 or ijk.shape[-1] != 3:
            raise ValueError(f"ijk must be (N, 3), got {tuple(ijk.shape)}")
        origin = torch.tensor(self.origin_m, dtype=torch.float64, device=ijk.device)
        return (origin + (ijk.double() + 0.5) * self.voxel_size_m).to(dtype)

    def all_indices(self, device: torch.device | str | None = None) -> torch.Tensor:
        """(X*Y*Z, 3) int64 indices of every voxel, in `linear_index` order."""
        axes = [torch.arange(d, device=device) for d in self.dims]
        grid = torch.meshgrid(*axes, indexing="ij")
        return torch.stack(grid, dim=-1).reshape(-1, 3)

    def contains(self, ijk: torch.Tensor) -> torch.Tensor:
        """(N,) bool: the (N, 3) integer indices lie inside the grid."""
        dims = torch.tensor(self.dims, device=ijk.device)
        return ((ijk >= 0) & (ijk < dims)).all(dim=-1)

    def linear_index(self, ijk: torch.Tensor) -> torch.Tensor:
        """(N,) int64 row-major index (x slowest, z fastest) of (N, 3) in-grid indices."""
        _, ny, nz = self.dims
        ijk = ijk.long()
        return (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]

    def unravel(self, linear: torch.Tensor) -> torch.Tensor:
        """(N, 3) int64 indices of (N,) linear indices; inverse of `linear_index`."""
        _, ny, nz = self.dims
        linear = linear.long()
        return torch.stack([linear // (ny * nz), (linear // nz) % ny, linear % nz], dim=-1)

    # -- levels -----------------------------------------------------------------------
    def coarser(self, factor: int) -> VoxelGrid:
        """The grid with voxels `factor` times larger over the same box (same corner)."""
        if factor < 1 or any(d % factor for d in self.dims):
            raise ValueError(f"dims {self.dims} are not divisible by factor {factor}")
        return VoxelGrid(self.origin_m, self.voxel_size_m * factor,
                         tuple(d // factor for d in self.dims))  # type: ignore[arg-type]

    def finer(self, factor: int) -> VoxelGrid:
        """The grid with voxels `factor` times smaller over the same box (same corner)."""
        if factor < 1:
            raise ValueError(f"factor must be >= 1, got {factor}")
        return VoxelGrid(self.origin_m, self.voxel_size_m / factor,
                         tuple(d * factor for d in self.dims))  # type: ignore[arg-type]

    def offset_in(self, other: VoxelGrid) -> tuple[int, int, int]:
        """Integer index of this grid's voxel 0 in `other` (same voxel size, aligned).

        Raises ValueError when the grids are not on one lattice, i.e. when voxels would
        have to be resampled to move between them.
        """
        if not math.isclose(self.voxel_size_m, other.voxel_size_m, rel_tol=1e-9):
            raise ValueError(f"voxel sizes differ: {self.voxel_size_m} vs {other.voxel_size_m}")
        shift = [(a - b) / self.voxel_size_m for a, b in zip(self.origin_m, other.origin_m)]
        rounded = [round(s) for s in shift]
        if any(abs(s - r) > 1e-4 for s, r in zip(shift, rounded)):
            raise ValueError(f"grids are not aligned: offset {shift} voxels is not integer")
        return tuple(rounded)  # type: ignore[return-value]

    # -- serialisation ----------------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> VoxelGrid:
        try:
            return cls(tuple(data["origin_m"]), float(data["voxel_size_m"]),
                       tuple(data["dims"]))
        except (KeyError, TypeError) as err:
            raise ValueError(f"not a VoxelGrid description: {data!r}") from err


def _check_points(points: torch.Tensor) -> None:
    if points.dim() != 2 or points.shape[-1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"points must be floating point, got {points.dtype}")


def snap_origin(origin_m: torch.Tensor, pitch_m: float) -> torch.Tensor:
    """Round (3,) origins to the nearest point of the world lattice of `pitch_m`."""
    return torch.round(origin_m / pitch_m) * pitch_m


def fragment_volume(
    world_from_cam: torch.Tensor,
    intrinsics: torch.Tensor,
    image_size: tuple[int, int],
    max_depth_m: float = 3.0,
    voxel_size_m: float = 0.04,
    dims: tuple[int, int, int] | None = (96, 96, 96),
    snap_voxels: int = 8,
    z_min_m: float | None = None,
) -> VoxelGrid:
    """The fragment bounding volume (FBV) of a window of views.

    The box of the union of the view frusta (camera centre to `max_depth_m`) is computed;
    a grid of `dims` voxels is centred on it (or, with `dims=None`, made just large enough
    to cover it), and its origin snapped to the world lattice of `snap_voxels` voxels so
    that consecutive fragments and all levels share one global grid.

    A fixed size (the paper's 96^3 at 4 cm, 3.84 m) keeps the network's cost constant;
    with it, parts of frusta beyond the cube are cut off, as in the paper. With
    `z_min_m` (e.g. a little below the floor when +z is up) the grid starts there instead
    of being centred vertically, which keeps the floor in view for tall frusta.

    Args:
        world_from_cam: (V, 4, 4) float poses of the window's views, OpenCV axes.
        intrinsics: (V, 3, 3) camera matrices for images of `image_size` (height, width).
        max_depth_m: far end of each frustum, metres.
        voxel_size_m: edge of the finest voxels, metres.
        dims: voxels along x, y, z (each a multiple of `snap_voxels`), or None to cover.
        snap_voxels: origin lattice pitch and the multiple that `dims` must be of.
        z_min_m: optional fixed world height of the grid's floor.
    Returns:
        The FBV as a `VoxelGrid` at `voxel_size_m`.
    """
    if world_from_cam.dim() != 3 or world_from_cam.shape[-2:] != (4, 4):
        raise ValueError(f"world_from_cam must be (V, 4, 4), got {tuple(world_from_cam.shape)}")
    if world_from_cam.shape[0] == 0:
        raise ValueError("a fragment needs at least one view")
    if max_depth_m <= 0:
        raise ValueError(f"max_depth_m must be positive, got {max_depth_m}")
    if snap_voxels < 1:
        raise ValueError(f"snap_voxels must be >= 1, got {snap_voxels}")
    corners = frustum_corners(world_from_cam.double(), intrinsics.double(), image_size,
                              max_depth_m).reshape(-1, 3)
    if not torch.isfinite(corners).all():
        raise ValueError("poses or intrinsics are not finite")
    lo = corners.amin(0)
    hi = corners.amax(0)
    pitch = snap_voxels * voxel_size_m
    if dims is None:
        # One extra lattice step absorbs the shift that snapping the origin introduces.
        n = torch.ceil((hi - lo) / pitch).long() + 1
        dims_t = n * snap_voxels
    else:
        if len(dims) != 3 or any(int(d) <= 0 or int(d) % snap_voxels for d in dims):
            raise ValueError(f"dims {dims} must be 3 positive multiples of {snap_voxels}")
        dims_t = torch.tensor([int(d) for d in dims])
    size = dims_t.double() * voxel_size_m
    origin = (lo + hi) / 2.0 - size / 2.0
    if z_min_m is not None:
        origin[2] = z_min_m
    origin = snap_origin(origin, pitch)
    return VoxelGrid(tuple(origin.tolist()), voxel_size_m, tuple(int(d) for d in dims_t))


def level_grids(fine: VoxelGrid, factors: tuple[int, ...] = (4, 2, 1)) -> tuple[VoxelGrid, ...]:
    """The coarse-to-fine levels over one FBV (paper: 16 / 8 / 4 cm for a 4 cm grid).

    Args:
        fine: the finest grid (the FBV).
        factors: voxel size of each level relative to `fine`, coarse first.
    Returns:
        One `VoxelGrid` per factor, all with the same corner and box.
    """
    if not factors or any(f < 1 for f in factors):
        raise ValueError(f"factors must be positive, got {factors}")
    return tuple(fine.coarser(f) for f in factors)


def parent_coords(coords: torch.Tensor, factor: int = 2) -> torch.Tensor:
    """(N, 3) int64 index of the coarser voxel that holds each (N, 3) integer index.

    Floor division, so negative indices (outside the grid) map consistently.
    """
    _check_coords(coords)
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    return torch.div(coords.long(), factor, rounding_mode="floor")


def child_offsets(factor: int = 2, device: torch.device | str | None = None) -> torch.Tensor:
    """(factor^3, 3) int64 offsets of the children of a voxel, z fastest."""
    r = torch.arange(factor, device=device)
    return torch.stack(torch.meshgrid(r, r, r, indexing="ij"), dim=-1).reshape(-1, 3)


def child_coords(coords: torch.Tensor, factor: int = 2) -> tuple[torch.Tensor, torch.Tensor]:
    """The finer voxels that tile each coarse voxel.

    Args:
        coords: (N, 3) integer indices at the coarse level.
        factor: size ratio between the levels.
    Returns:
        children: (N * factor^3, 3) int64 fine indices, parent-major.
        parent: (N * factor^3,) int64 row of `coords` each child came from.
    """
    _check_coords(coords)
    offs = child_offsets(factor, coords.device)
    children = (coords.long().unsqueeze(1) * factor + offs.unsqueeze(0)).reshape(-1, 3)
    parent = torch.arange(coords.shape[0], device=coords.device).repeat_interleave(offs.shape[0])
    return children, parent


def parent_index_map(fine: VoxelGrid, coarse: VoxelGrid) -> torch.Tensor:
    """Dense map from every fine voxel to the coarse voxel that holds it.

    Args:
        fine, coarse: two levels of one FBV (same box, coarse voxels an integer multiple).
    Returns:
        (fine.num_voxels,) int64: `coarse.linear_index` of the parent of each fine voxel,
        in `fine.linear_index` order.
    """
    ratio = coarse.voxel_size_m / fine.voxel_size_m
    factor = round(ratio)
    if abs(ratio - factor) > 1e-6 or factor < 1:
        raise ValueError(f"voxel sizes {fine.voxel_size_m} and {coarse.voxel_size_m} do not nest")
    if fine.coarser(factor).dims != coarse.dims:
        raise ValueError("grids do not cover the same box")
    if any(abs(a - b) > 1e-6 for a, b in zip(fine.origin_m, coarse.origin_m)):
        raise ValueError("grids do not share a corner")
    return coarse.linear_index(parent_coords(fine.all_indices(), factor))


def _check_coords(coords: torch.Tensor) -> None:
    if coords.dim() != 2 or coords.shape[-1] != 3:
        raise ValueError(f"coords must be (N, 3), got {tuple(coords.shape)}")
    if coords.is_floating_point() or coords.is_complex():
        raise TypeError(f"coords must be integer, got {coords.dtype}")
