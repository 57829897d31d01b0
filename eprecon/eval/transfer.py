"""Predicted vertex attributes onto ground-truth vertices: nearest predicted vertex.

Each query (ground-truth) vertex takes the attributes of the nearest predicted vertex,
with no distance limit (as Atlas and the ScanNet benchmark transfer labels). Exact ties
are broken by orientation: among predicted vertices at the same distance (within
`tie_m`), the one whose vertex normal agrees best with the query's normal wins, then the
lowest index. Ties are common where a mesh duplicates vertices along creases (the
generated scenes' meshes give each box face and each wall its own vertices, so a
wall/floor corner holds a wall vertex and a floor vertex at one position); without the
normal a mesh scored against itself would mislabel those vertices at random.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from eprecon.geometry.mesh import Mesh, vertex_normals


def mesh_vertex_normals(mesh: Mesh) -> np.ndarray:
    """The mesh's own normals, or area-weighted ones from its faces (zero if unused)."""
    if mesh.normals is not None:
        return mesh.normals.astype(np.float64)
    return vertex_normals(mesh.vertices, mesh.faces).astype(np.float64)


def nearest_vertex(source_vertices: np.ndarray, query_vertices: np.ndarray,
                   source_normals: np.ndarray | None = None,
                   query_normals: np.ndarray | None = None, k: int = 8,
                   tie_m: float = 1e-6) -> np.ndarray:
    """Index of the nearest source vertex of every query vertex.

    Args:
        source_vertices: (S, 3) float, S >= 1. query_vertices: (Q, 3) float.
        source_normals, query_normals: (S, 3) / (Q, 3) normals for the tie-break (both
            or neither).
        k: candidates examined for ties.
        tie_m: distances within this of the nearest count as equal, metres.
    Returns:
        (Q,) int64 indices into the source.
    """
    src = np.asarray(source_vertices, dtype=np.float64)
    qry = np.asarray(query_vertices, dtype=np.float64)
    if src.shape[0] == 0:
        raise ValueError("no source vertices to transfer from")
    if qry.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    k = min(k, src.shape[0])
    tree = cKDTree(src)
    dist, idx = tree.query(qry, k=k, workers=-1)
    if k == 1:
        return idx.reshape(-1).astype(np.int64)
    dist = dist.reshape(len(qry), k)
    idx = idx.reshape(len(qry), k).astype(np.int64)
    tied = dist <= dist[:, :1] + tie_m
    if source_normals is None or query_normals is None:
        # Lowest index among the tied.
        return np.where(tied, idx, np.iinfo(np.int64).max).min(axis=1)
    multi = tied[:, 1].copy()
    out = idx[:, 0].copy()
    if multi.any():
        sn = np.asarray(source_normals, dtype=np.float64)
        qn = np.asarray(query_normals, dtype=np.float64)[multi]
        cand = idx[multi]
        agree = np.einsum("qkd,qd->qk", sn[cand], qn)
        agree = np.where(tied[multi], agree, -np.inf)
        # Best agreement, then the lowest index.
        best = agree.max(axis=1, keepdims=True)
        pick = np.where(agree >= best - 1e-9, cand, np.iinfo(np.int64).max).min(axis=1)
        out[multi] = pick
    return out
