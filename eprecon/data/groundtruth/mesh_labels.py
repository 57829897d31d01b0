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

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from eprecon.data.frames import DataError
from eprecon.geometry.ply import PlyError, read_ply
from eprecon.geometry.volume import VoxelGrid

# (semantic, instance) pairs are voted on as one int64 key: instance << 16 | semantic.
_SEMANTIC_BITS = 16


@dataclass(frozen=True)
class MeshLabelFiles:
    """The annotation files of a scene; None where absent."""

    labels_ply: Path | None
    aggregation: Path | None
    segments: Path | None

    def to_dict(self) -> dict:
        return {k: (None if v is None else v.name) for k, v in
                (("labels_ply", self.labels_ply), ("aggregation", self.aggregation),
                 ("segments", self.segments))}


def find_label_files(scene_dir: Path) -> MeshLabelFiles:
    """ScanNet's annotation files in `scene_dir`, preferring those named after the scene.

    `{name}_vh_clean.aggregation.json` belongs to the high-resolution mesh, whose segments
    do not index the vertices of `_vh_clean_2`, so it is never used.
    """
    scene_dir = Path(scene_dir)
    name = scene_dir.name

    def pick(preferred: str, pattern: str, exclude: str | None = None) -> Path | None:
        if (scene_dir / preferred).is_file():
            return scene_dir / preferred
        hits = sorted(p for p in scene_dir.glob(pattern)
                      if p.is_file() and not (exclude and p.name.endswith(exclude)))
        return hits[0] if hits else None

    return MeshLabelFiles(
        pick(f"{name}_vh_clean_2.labels.ply", "*_vh_clean_2.labels.ply"),
        pick(f"{name}.aggregation.json", "*.aggregation.json", "_vh_clean.aggregation.json"),
        pick(f"{name}_vh_clean_2.0.010000.segs.json", "*_vh_clean_2*.segs.json"),
    )


def read_vertex_labels(files: MeshLabelFiles, thing_ids: tuple[int, ...]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vertex labels of the labelled mesh.

    Args:
        files: from `find_label_files`; `labels_ply` must be set.
        thing_ids: NYU40 ids that carry instances.
    Returns:
        vertices (V, 3) float64 metres; semantic (V,) uint16 NYU40 (0 = unannotated);
        instance (V,) int32 (objectId + 1 for things, else 0; all 0 without the
        aggregation and segment files).
    Raises:
        DataError: an unreadable file, a mesh without per-vertex labels, or segments
            that do not match the mesh.
    """
    if files.labels_ply is None:
        raise ValueError("no labels.ply")
    try:
        mesh = read_ply(files.labels_ply)
    except PlyError as err:
        raise DataError(files.labels_ply, str(err)) from None
    if mesh.labels is None:
        raise DataError(files.labels_ply, "the vertices have no 'label' property")
    vertices = mesh.vertices.astype(np.float64)
    semantic = mesh.labels.astype(np.uint16)
    instance = np.zeros(len(vertices), dtype=np.int32)
    if files.aggregation is None or files.segments is None:
        return vertices, semantic, instance
    seg_of_vertex = np.asarray(_read_json(files.segments).get("segIndices", []))
    if seg_of_vertex.shape != (len(vertices),) or (
            seg_of_vertex.size and not np.issubdtype(seg_of_vertex.dtype, np.integer)):
        raise DataError(files.segments, f"segIndices must list one integer segment per "
                                        f"vertex of {files.labels_ply.name} "
                                        f"({len(vertices)}), got {seg_of_vertex.shape}")
    groups = _read_json(files.aggregation).get("segGroups")
    if not isinstance(groups, list):
        raise DataError(files.aggregation, "no segGroups list")
    object_of_segment: dict[int, int] = {}
    for g in groups:
        try:
            oid = int(g["objectId"] if "objectId" in g else g["id"])
            segments = [int(s) for s in g["segments"]]
        except (KeyError, TypeError, ValueError):
            raise DataError(files.aggregation, f"malformed segGroup {str(g)[:80]}") from None
        for s in segments:
            # A segment claimed by two groups (rare in ScanNet) stays with the first.
            object_of_segment.setdefault(s, oid)
    if object_of_segment and seg_of_vertex.size:
        keys = np.fromiter(object_of_segment, dtype=np.int64, count=len(object_of_segment))
        vals = np.fromiter(object_of_segment.values(), dtype=np.int64, count=len(keys))
        order = np.argsort(keys)
        keys, vals = keys[order], vals[order]
        pos = np.clip(np.searchsorted(keys, seg_of_vertex), 0, len(keys) - 1)
        grouped = keys[pos] == seg_of_vertex
        is_thing = np.isin(semantic, np.asarray(thing_ids, dtype=np.int64))
        instance = np.where(grouped & is_thing, vals[pos] + 1, 0).astype(np.int32)
    return vertices, semantic, instance


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(path, "file is missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DataError(path, f"not valid JSON: {err}") from None
    if not isinstance(data, dict):
        raise DataError(path, "expected a JSON object")
    return data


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
