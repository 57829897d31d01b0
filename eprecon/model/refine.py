"""Scene-context refinement of the per-voxel classes (beyond the paper).

The panoptic head's per-voxel classes come mostly from the semantic cue: the views' class
distributions at the pixels a voxel projects to. Views do not know geometry, so a floor
next to a cabinet is called "cabinet" where the cabinet's pixels bleed over it, and a wall
behind a sofa "sofa" (measured on held-out rooms: 15 % of the floor's vertices were called
cabinet, 9 % of the wall's sofa). What tells them apart is plain 3D context: which way the
surface faces, how high it is, and what the voxels around it are called. The refiner is a
small MLP over exactly that, whose output is added to the head's logits:

    feats = refine_features(coords, probs, level, cam_z_m)   # (N, F)
    logits = refiner(feats, logits)                           # (N, C)

Its last layer starts at zero, so a network without refiner weights computes what it did.

Features of a fine voxel (`refine_features`, F = 3 C + 7):
- its class distribution (C) and the mean distribution over the occupied voxels of its
  16 cm and 32 cm cell (2 C): context the cue's pixel-sized footprint lacks;
- the unit normal of the fine level's TSDF at the voxel (3; the TSDF grows towards free
  space, so a floor's normal is +z) and |n_z| averaged over its 16 cm cell (1);
- its height relative to the fragment's cameras (mean camera z), to the fragment's
  lowest occupied voxels (2nd percentile of z) and to the lowest occupied voxel of its
  32 cm column, metres, clamped to +-3 m (3): the last tells a table top (something
  below it) from a floor (nothing below). World z is up (ScanNet's convention); no
  absolute height is used, since a scene's floor need not be at z = 0.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from eprecon.geometry.sparse import encode_coords
from eprecon.model.types import LevelOutput

# Cells (in fine voxels per axis) whose mean class distribution a voxel sees.
CELL_FACTORS: tuple[int, int] = (4, 8)
# Heights are clamped to this, metres: beyond it the value says nothing more.
MAX_HEIGHT_M = 3.0
# Quantile of the occupied voxels' z taken as the fragment's lowest surface: robust to a
# few stray voxels below the floor.
LOW_QUANTILE = 0.02


def num_refine_features(num_classes: int) -> int:
    """Width F of `refine_features` for C classes."""
    return 3 * num_classes + 7


def _lookup(keys_sorted: Tensor, query: Tensor) -> tuple[Tensor, Tensor]:
    """Positions of `query` keys in the sorted `keys_sorted` and whether each was found."""
    if keys_sorted.numel() == 0:
        z = torch.zeros_like(query)
        return z, torch.zeros_like(query, dtype=torch.bool)
    pos = torch.searchsorted(keys_sorted, query).clamp_max(keys_sorted.numel() - 1)
    return pos, keys_sorted[pos] == query


def tsdf_normals(coords: Tensor, tsdf: Tensor, query: Tensor) -> Tensor:
    """Unit normals of a sparse TSDF at some of its voxels (central differences where
    both neighbours exist, one-sided where one does).

    Args:
        coords: (M, 3) int64 voxel indices, unique. tsdf: (M,) float values there.
        query: (N, 3) int64 voxels to evaluate at (normally a subset of `coords`).
    Returns:
        (N, 3) float32, unit length along the TSDF's gradient (towards free space); zero
        where no neighbour along any axis is known or the gradient vanishes.
    """
    if coords.dim() != 2 or coords.shape[-1] != 3 or tsdf.shape != coords.shape[:1]:
        raise ValueError(f"coords must be (M, 3) and tsdf (M,), got {tuple(coords.shape)} "
                         f"and {tuple(tsdf.shape)}")
    if query.dim() != 2 or query.shape[-1] != 3:
        raise ValueError(f"query must be (N, 3), got {tuple(query.shape)}")
    values = tsdf.float()
    keys, order = torch.sort(encode_coords(coords.long()))
    vals = values[order] if values.numel() else values

    def at(c: Tensor) -> tuple[Tensor, Tensor]:
        pos, hit = _lookup(keys, encode_coords(c))
        v = vals[pos] if vals.numel() else torch.zeros(c.shape[0], device=c.device)
        return torch.where(hit, v, torch.zeros_like(v)), hit

    q = query.long()
    centre, has_c = at(q)
    grads = []
    for axis in range(3):
        step = torch.zeros(3, dtype=torch.int64, device=q.device)
        step[axis] = 1
        plus, has_p = at(q + step)
        minus, has_m = at(q - step)
        g = torch.where(has_p & has_m, 0.5 * (plus - minus),
                        torch.where(has_p & has_c, plus - centre,
                                    torch.where(has_m & has_c, centre - minus,
                                                torch.zeros_like(centre))))
        grads.append(g)
    g = torch.stack(grads, dim=-1)
    norm = g.norm(dim=-1, keepdim=True)
    return torch.where(norm > 1e-6, g / norm.clamp_min(1e-6), torch.zeros_like(g))


def cell_mean(coords: Tensor, values: Tensor, factor: int) -> Tensor:
    """Each voxel's mean of `values` over the voxels of its cell (`coords // factor`).

    Args:
        coords: (N, 3) int64. values: (N, F) float. factor: cell size in voxels, >= 1.
    Returns:
        (N, F) float.
    """
    if factor < 1:
        raise ValueError(f"factor must be >= 1, got {factor}")
    if values.dim() != 2 or values.shape[0] != coords.shape[0]:
        raise ValueError(f"values must be ({coords.shape[0]}, F), got {tuple(values.shape)}")
    if coords.shape[0] == 0:
        return values.clone()
    _, inverse = torch.unique(encode_coords(torch.div(coords.long(), factor,
                                                      rounding_mode="floor")),
                              return_inverse=True)
    m = int(inverse.max()) + 1
    sums = values.new_zeros(m, values.shape[1]).index_add_(0, inverse, values)
    counts = values.new_zeros(m).index_add_(0, inverse, torch.ones_like(values[:, 0]))
    return (sums / counts.unsqueeze(-1))[inverse]


def column_low(coords: Tensor, z_m: Tensor, factor: int) -> Tensor:
    """(N,) float: the lowest z among the voxels of each voxel's vertical column of
    `factor` x `factor` fine voxels (x, y cells, all z)."""
    if coords.shape[0] == 0:
        return z_m.clone()
    col = torch.div(coords[:, :2].long(), factor, rounding_mode="floor")
    col3 = torch.cat([col, torch.zeros_like(col[:, :1])], dim=-1)
    _, inverse = torch.unique(encode_coords(col3), return_inverse=True)
    m = int(inverse.max()) + 1
    low = z_m.new_full((m,), float("inf")).scatter_reduce_(0, inverse, z_m, reduce="amin")
    return low[inverse]


def refine_features(coords: Tensor, probs: Tensor, level: LevelOutput, cam_z_m: Tensor
                    ) -> Tensor:
    """The refiner's input for the fine level's occupied voxels (see the module doc).

    Args:
        coords: (N, 3) int64 local fine voxel indices (the panoptic head's voxels).
        probs: (N, C) float class distribution of each voxel.
        level: the fine level (its coords, tsdf and grid give normals and heights).
        cam_z_m: (V,) float world z of the fragment's cameras, metres.
    Returns:
        (N, 3 C + 7) float32.
    """
    n, c = probs.shape
    if coords.shape != (n, 3):
        raise ValueError(f"coords must be ({n}, 3), got {tuple(coords.shape)}")
    if cam_z_m.dim() != 1 or cam_z_m.numel() == 0:
        raise ValueError(f"cam_z_m must be (V,) with V >= 1, got {tuple(cam_z_m.shape)}")
    p = probs.float()
    if n == 0:
        return p.new_zeros(0, num_refine_features(c))
    normals = tsdf_normals(level.coords, level.tsdf, coords)
    z = level.grid.centers(coords).to(p.device)[:, 2].float()
    cam = cam_z_m.to(p.device).float().mean()
    low = torch.quantile(z, LOW_QUANTILE) if n > 1 else z[0]
    heights = torch.stack([z - cam, z - low, z - column_low(coords, z, CELL_FACTORS[1])],
                          dim=-1).clamp(-MAX_HEIGHT_M, MAX_HEIGHT_M)
    ctx = [cell_mean(coords, p, f) for f in CELL_FACTORS]
    nz = cell_mean(coords, normals[:, 2:].abs(), CELL_FACTORS[0])
    return torch.cat([p, *ctx, normals, nz, heights], dim=-1)


class SemanticRefiner(nn.Module):
    """A residual MLP on `refine_features`: logits + MLP(features).

    forward(feats: (N, F) float, logits: (N, C) float) -> (N, C) float.
    """

    def __init__(self, num_classes: int = 20, hidden: int = 64) -> None:
        super().__init__()
        if num_classes < 2 or hidden < 1:
            raise ValueError("num_classes must be >= 2 and hidden >= 1")
        self.num_classes = num_classes
        self.net = nn.Sequential(
            nn.Linear(num_refine_features(num_classes), hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, num_classes))
        # Zero residual at first: loading weights without a refiner changes nothing.
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feats: Tensor, logits: Tensor) -> Tensor:
        if feats.dim() != 2 or feats.shape[1] != num_refine_features(self.num_classes):
            raise ValueError(f"feats must be (N, {num_refine_features(self.num_classes)}), "
                             f"got {tuple(feats.shape)}")
        if logits.shape != (feats.shape[0], self.num_classes):
            raise ValueError(f"logits must be ({feats.shape[0]}, {self.num_classes}), got "
                             f"{tuple(logits.shape)}")
        return logits + self.net(feats.to(logits.dtype))
