"""The files a run writes into its output folder, staged then moved into place, and the
checksum it records of its weights."""

from __future__ import annotations

import hashlib
import logging
import os
import secrets
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from eprecon.data.annotations import find_label_files
from eprecon.eval.scannet_export import write_scannet_submission
from eprecon.geometry.ply import PlyError, read_ply

log = logging.getLogger(__name__)


def write_synced(path: Path, text: str) -> None:
    """Write `text` to `path` and sync it to the disk."""
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, hex (the run's checkpoint, in its recording)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def poses_text(poses: Sequence[tuple[int, np.ndarray]]) -> str:
    """poses.txt: one line per frame, its index then its 4x4 world_from_cam row-major."""
    # repr() of a float is its shortest exact decimal: the file round-trips bit for bit.
    lines = [f"{index} " + " ".join(repr(float(v)) for v in np.asarray(m).reshape(16))
             for index, m in sorted(poses, key=lambda p: p[0])]
    return "".join(line + "\n" for line in lines)


def scannet_export(staging: Path, input_path: Path, mesh: Any,
                    instances: dict[int, tuple[int, float]]) -> Path | None:
    """The ScanNet benchmark files of a ScanNet-layout input (`scannet/`: each ground-truth
    vertex takes the class and instance of the nearest predicted vertex), or None when
    the input has no labelled mesh."""
    from eprecon.eval.transfer import mesh_vertex_normals, nearest_vertex

    labels_ply = find_label_files(input_path).labels_ply
    if labels_ply is None:
        return None
    try:
        gt = read_ply(labels_ply)
    except PlyError as err:
        log.warning("no ScanNet export: %s", err)
        return None
    n = gt.num_vertices
    if mesh.num_vertices == 0 or n == 0:
        sem, ins = np.zeros(n, np.int64), np.zeros(n, np.int64)
    else:
        idx = nearest_vertex(mesh.vertices, gt.vertices, mesh_vertex_normals(mesh),
                             mesh_vertex_normals(gt))
        sem = mesh.labels.astype(np.int64)[idx]
        ins = mesh.instances.astype(np.int64)[idx]
        ins[~np.isin(ins, np.array(sorted(instances), dtype=np.int64))] = 0
    folder = staging / "scannet"
    write_scannet_submission(folder, input_path.name, sem, ins, instances)
    return folder


def move_into_place(staging: Path, out: Path, names: Sequence[str]) -> dict[str, Path]:
    """Move the staged outputs into `out`: files by `os.replace` (atomic each), folders
    by renaming the old one aside first."""
    placed = {}
    for name in names:
        src, dst = staging / name, out / name
        if src.is_dir():
            old = out / f".{name}.old-{secrets.token_hex(4)}"
            if dst.exists():
                dst.rename(old)
            src.rename(dst)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(src, dst)
        placed[name] = dst
    return placed
