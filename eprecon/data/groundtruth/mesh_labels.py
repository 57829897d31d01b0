"""Voxel labels from a labelled mesh (ScanNet's annotation files).

Per vertex: the NYU40 label of `*_vh_clean_2.labels.ply` and the instance of
`*.aggregation.json` + `*_vh_clean_2.0.010000.segs.json` (vertex -> segment -> group;
instance = objectId + 1, 0 where the vertex's class is not a thing or no group holds its
segment). Per voxel: the majority of the (label, instance) pairs of the vertices inside it,
voted jointly so that a voxel's class and instance always agree. Voxels of the truncation
band that hold no vertex (meshes are sparser than the voxels, or the fused surface lies a
voxel off the mesh) take the pair of the nearest voxel that holds vertices.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from eprecon.data.annotations import MeshLabelFiles, find_label_files, read_labelled_mesh
from eprecon.geometry.volume import VoxelGrid

__all__ = ["MeshLabelFiles", "fill_band_labels", "find_label_files", "read_vertex_labels",
           "vote_voxel_labels"]

# (semantic, instance) pairs are voted on as one int64 key: instance << 16 | semantic.
_SEMANTIC_BITS = 16


def read_vertex_labels(files: MeshLabelFiles, thing_ids: tuple[int, ...]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vertex labels of the labelled mesh (see `read_labelled_mesh`).

    Returns:
        vertices (V, 3) float64 metres; semantic (V,) uint16 NYU40; instance (V,) int32.
    """
    mesh = read_labelled_mesh(files, thing_ids)
    return mesh.vertices.astype(np.float64), mesh.labels, mesh.instances


def vote_voxel_labels(vertices: np.ndarray, semantic: np.ndarray, instance: np.ndarray,
                      grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The majority (label, instance) pair of the vertices in each voxel.

    Unannotated vertices (label 0) vote too, so that unannotated parts of a scan stay 0
    instead of taking a neighbour's class. Ties go to a labelled pair, then to the
    smallest (instance, label).

    Args:
        vertices: (V, 3) float world points, metres.
        semantic: (V,) integer NYU40 ids in [0, 65535].
        instance: (V,) integer instance ids >= 0.
        grid: the voxel grid.
    Returns:
        linear (M,) int64 `grid.linear_index` of every voxel holding a vertex (sorted),
        semantic (M,) uint16, instance (M,) int32 of its winning pair.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    sem = np.asarray(semantic).astype(np.int64).reshape(-1)
    ins = np.asarray(instance).astype(np.int64).reshape(-1)
    if not (len(v) == len(sem) == len(ins)):
        raise ValueError("vertices, semantic and instance must have one entry per vertex")
    if sem.size and (sem.min() < 0 or sem.max() >= 1 << _SEMANTIC_BITS or ins.min() < 0
                     or ins.max() > np.iinfo(np.int32).max):
        raise ValueError("semantic must be in [0, 65535] and instance in [0, 2^31)")
    ijk = np.floor((v - np.asarray(grid.origin_m)) / grid.voxel_size_m).astype(np.int64)
    inside = ((ijk >= 0) & (ijk < np.asarray(grid.dims))).all(axis=1)
    ijk, sem, ins = ijk[inside], sem[inside], ins[inside]
    empty = (np.zeros(0, np.int64), np.zeros(0, np.uint16), np.zeros(0, np.int32))
    if len(ijk) == 0:
        return empty
    _, ny, nz = grid.dims
    lin = (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]
    key = (ins << _SEMANTIC_BITS) | sem
    order = np.lexsort((key, lin))
    lin, key = lin[order], key[order]
    run = np.ones(len(lin), dtype=bool)
    run[1:] = (lin[1:] != lin[:-1]) | (key[1:] != key[:-1])
    starts = np.flatnonzero(run)
    counts = np.diff(np.append(starts, len(lin)))
    run_lin, run_key = lin[starts], key[starts]
    unlabelled = (run_key & ((1 << _SEMANTIC_BITS) - 1)) == 0
    best = np.lexsort((run_key, unlabelled, -counts, run_lin))
    run_lin, run_key = run_lin[best], run_key[best]
    first = np.ones(len(run_lin), dtype=bool)
    first[1:] = run_lin[1:] != run_lin[:-1]
    win_lin, win_key = run_lin[first], run_key[first]
    return (win_lin, (win_key & ((1 << _SEMANTIC_BITS) - 1)).astype(np.uint16),
            (win_key >> _SEMANTIC_BITS).astype(np.int32))


def fill_band_labels(band: np.ndarray, linear: np.ndarray, semantic: np.ndarray,
                     instance: np.ndarray, chunk: int = 1 << 18
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Dense labels of the truncation band: voted voxels keep their pair, the other band
    voxels take the pair of the nearest voted voxel (Euclidean, in voxels).

    Memory grows with the band and the voted voxels, not with the grid: a k-d tree of the
    voted voxels is queried in chunks of band voxels.

    Args:
        band: (X, Y, Z) bool, the voxels that get labels (|tsdf| < 1).
        linear: (M,) int64 linear indices of voted voxels (`vote_voxel_labels`).
        semantic: (M,) uint16; instance: (M,) int32, their pairs.
        chunk: band voxels per k-d tree query.
    Returns:
        semantic (X, Y, Z) uint16 and instance (X, Y, Z) int32, 0 outside the band
        (everywhere when nothing was voted).
    """
    dims = band.shape
    sem_out = np.zeros(dims, dtype=np.uint16)
    ins_out = np.zeros(dims, dtype=np.int32)
    if len(linear) == 0:
        return sem_out, ins_out
    sem_flat, ins_flat = sem_out.reshape(-1), ins_out.reshape(-1)
    voted = np.zeros(band.size, dtype=bool)
    voted[linear] = True
    band_flat = band.reshape(-1)
    keep = band_flat[linear]
    sem_flat[linear[keep]] = semantic[keep]
    ins_flat[linear[keep]] = instance[keep]
    holes = np.flatnonzero(band_flat & ~voted)
    if len(holes) == 0:
        return sem_out, ins_out
    tree = cKDTree(np.stack(np.unravel_index(linear, dims), axis=1))
    for a in range(0, len(holes), chunk):
        part = holes[a:a + chunk]
        _, nearest = tree.query(np.stack(np.unravel_index(part, dims), axis=1))
        sem_flat[part] = semantic[nearest]
        ins_flat[part] = instance[nearest]
    return sem_out, ins_out
