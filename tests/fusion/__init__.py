"""Tests of the global scene and its mesh, with builders of hand-made fragments.

Fragments are built from analytic signed distances (a floor plane and boxes) or from
explicit voxel sets, on FBVs whose origins lie on the 32 cm lattice, so that the expected
TSDF, occupancy and labels of every voxel are known.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from eprecon.fusion import FragmentResult
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.types import LevelOutput, PanopticOutput

VOXEL = 0.04
TRUNC_VOXELS = 3.0
TRUNC = VOXEL * TRUNC_VOXELS
FLOOR, WALL, CHAIR, TABLE = 2, 1, 5, 7  # NYU40 ids

SdfFn = Callable[[Tensor], Tensor]


def grid_at(origin_vox: Sequence[int], dims: Sequence[int] = (24, 24, 24)) -> VoxelGrid:
    """A fine grid whose origin is `origin_vox` voxels from the world origin."""
    return VoxelGrid(tuple(o * VOXEL for o in origin_vox), VOXEL, tuple(dims))


def plane_sdf(z: float) -> SdfFn:
    """Signed distance to the floor z = `z` (positive above), metres."""
    return lambda p: p[:, 2] - z


def box_sdf(lo: Sequence[float], hi: Sequence[float]) -> SdfFn:
    """Signed distance to an axis-aligned box (positive outside), metres."""
    lo_t, hi_t = torch.tensor(lo, dtype=torch.float64), torch.tensor(hi, dtype=torch.float64)

    def sdf(p: Tensor) -> Tensor:
        d = torch.maximum(lo_t - p, p - hi_t)
        outside = d.clamp(min=0).norm(dim=1)
        inside = d.amax(dim=1).clamp(max=0)
        return outside + inside

    return sdf


def sdf_fragment(grid: VoxelGrid, parts: Sequence[tuple[SdfFn, int, int]],
                 index: int = 0, band: float = 2.0,
                 scores: Sequence[float] | None = None) -> FragmentResult:
    """A fragment that predicts the union of `parts` exactly.

    Args:
        grid: the fine grid.
        parts: (signed distance, NYU40 label, local instance id or 0) per shape; each
            occupied voxel takes the label of the shape nearest to it.
        index: fragment index.
        band: voxels with |sdf| < band * TRUNC are predicted; occupied where |sdf| < TRUNC.
        scores: per local instance id 1..I (default 0.9 each).
    """
    centres = grid.centers(dtype=torch.float64)
    dists = torch.stack([fn(centres) for fn, _, _ in parts], dim=1)  # (V, P)
    sdf = dists.amin(dim=1)
    nearest = dists.abs().argmin(dim=1)
    keep = sdf.abs() < band * TRUNC
    coords = grid.all_indices()[keep]
    sdf, nearest = sdf[keep], nearest[keep]
    occupied = sdf.abs() < TRUNC
    level = LevelOutput(grid, coords, torch.zeros(coords.shape[0], 0),
                        torch.where(occupied, 4.0, -4.0),
                        (sdf / TRUNC).clamp(-1, 1).float())
    labels_of = torch.tensor([lab for _, lab, _ in parts])
    inst_of = torch.tensor([ins for _, _, ins in parts])
    n_inst = int(inst_of.max()) if inst_of.numel() else 0
    inst_labels = torch.zeros(n_inst, dtype=torch.int64)
    for _, lab, ins in parts:
        if ins > 0:
            inst_labels[ins - 1] = lab
    sc = torch.tensor(scores if scores is not None else [0.9] * n_inst, dtype=torch.float32)
    pan = PanopticOutput(coords[occupied], labels_of[nearest[occupied]],
                         inst_of[nearest[occupied]], inst_labels, sc)
    return FragmentResult(grid, level, pan, index)


def voxel_fragment(global_coords: Tensor, semantic: Tensor | int, instance: Tensor | int,
                   labels: Sequence[int], index: int = 0, tsdf: Tensor | float = 0.0,
                   occupied: Tensor | None = None, origin_vox: Sequence[int] = (0, 0, 0),
                   dims: Sequence[int] = (64, 64, 64), scores: Sequence[float] | None = None
                   ) -> FragmentResult:
    """A fragment holding exactly `global_coords` (all occupied unless `occupied` says)."""
    grid = grid_at(origin_vox, dims)
    n = global_coords.shape[0]
    local = global_coords.long() - torch.tensor(origin_vox)
    occ = torch.ones(n, dtype=torch.bool) if occupied is None else occupied
    tsdf_t = torch.as_tensor(tsdf, dtype=torch.float32).expand(n).clone()
    sem = torch.as_tensor(semantic, dtype=torch.int64).expand(n).clone()
    ins = torch.as_tensor(instance, dtype=torch.int64).expand(n).clone()
    level = LevelOutput(grid, local, torch.zeros(n, 0), torch.where(occ, 4.0, -4.0), tsdf_t)
    sc = torch.tensor(scores if scores is not None else [0.9] * len(labels),
                      dtype=torch.float32)
    pan = PanopticOutput(local[occ], sem[occ], ins[occ],
                         torch.tensor(list(labels), dtype=torch.int64), sc)
    return FragmentResult(grid, level, pan, index)


def box_voxels(lo: Sequence[int], hi: Sequence[int]) -> Tensor:
    """(N, 3) int64 voxels of the box [lo, hi) (z fastest)."""
    axes = [torch.arange(a, b) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
