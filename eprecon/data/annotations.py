"""ScanNet's annotation files: the labelled mesh, its segments and instance aggregation.

Per vertex: the NYU40 label of `*_vh_clean_2.labels.ply` and the instance of
`*.aggregation.json` + `*_vh_clean_2.0.010000.segs.json` (vertex -> segment -> group;
instance = objectId + 1, 0 where the vertex's class is not a thing or no group holds its
segment). Generated scenes are written in the same form. Used by ground truth and by
evaluation, so both read a scene the same way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprecon.data.frames import DataError
from eprecon.data.labels import THING_IDS
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.ply import PlyError, read_ply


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


def read_labelled_mesh(files: MeshLabelFiles, thing_ids: tuple[int, ...] = THING_IDS
                       ) -> Mesh:
    """The labelled mesh with per-vertex `labels` and `instances`.

    Args:
        files: from `find_label_files`; `labels_ply` must be set.
        thing_ids: NYU40 ids that carry instances.
    Returns:
        The mesh (metres) with labels (V,) uint16 NYU40 (0 = unannotated) and instances
        (V,) int32 (objectId + 1 for things, else 0; all 0 without the aggregation and
        segment files).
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
        return mesh.replace(labels=semantic, instances=instance)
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
    return mesh.replace(labels=semantic, instances=instance)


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
