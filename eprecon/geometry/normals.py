"""Surface normals of a sparse TSDF, from finite differences between neighbouring voxels.

    n = tsdf_normals(coords, tsdf, coords)   # (N, 3) unit, towards free space

A TSDF grows from inside a surface (negative) to the free space in front of it
(positive), so its gradient is the surface's outward normal: +z on a floor seen from
above. Used by the published scene's floor rule (`eprecon.fusion.regroup`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from eprecon.geometry.sparse import KeyTable, encode_coords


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
    q = query.long()
    # The voxel and its six neighbours, against the same voxels: one table.
    steps = torch.tensor([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0],
                          [0, 0, 1], [0, 0, -1]], dtype=torch.int64, device=q.device)
    pos = KeyTable(keys).find_shifted(q, steps)  # (7, N)
    hits = pos >= 0
    got = vals[pos.clamp_min(0)] if vals.numel() else torch.zeros(pos.shape, device=q.device)
    got = torch.where(hits, got, torch.zeros_like(got))
    centre, has_c = got[0], hits[0]
    grads = []
    for axis in range(3):
        plus, has_p = got[1 + 2 * axis], hits[1 + 2 * axis]
        minus, has_m = got[2 + 2 * axis], hits[2 + 2 * axis]
        g = torch.where(has_p & has_m, 0.5 * (plus - minus),
                        torch.where(has_p & has_c, plus - centre,
                                    torch.where(has_m & has_c, centre - minus,
                                                torch.zeros_like(centre))))
        grads.append(g)
    g = torch.stack(grads, dim=-1)
    norm = g.norm(dim=-1, keepdim=True)
    return torch.where(norm > 1e-6, g / norm.clamp_min(1e-6), torch.zeros_like(g))
