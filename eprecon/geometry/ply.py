"""PLY reading and writing of `Mesh`es (plyfile), with labels and instances per vertex.

Written layout (what ScanNet-style evaluation and most viewers read):

    element vertex V: float x, y, z; [float nx, ny, nz]; [uchar red, green, blue];
                      [ushort label]; [int instance]
    element face F:   list uchar int vertex_indices

Writes are atomic: the file is written next to its destination under a temporary name
and moved over it only once complete, so a crash never leaves a truncated file in place
of a good one. Reading accepts other tools' meshes: missing attributes, colours with
alpha (ScanNet's `_vh_clean_2.labels.ply`), any integer types, `vertex_index` as the face
list name, and polygons (fan-triangulated).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import BinaryIO

import numpy as np
import plyfile

from eprecon.geometry.mesh import Mesh

# Files that did not exist before get these permissions (mkstemp's 0600 would make meshes
# unreadable to other users and tools such as web viewers).
_NEW_FILE_MODE = 0o644


class PlyError(ValueError):
    """A PLY file is malformed, unreadable as a mesh, or a mesh cannot be written."""


class PlyNotFoundError(PlyError, FileNotFoundError):
    """A PLY file does not exist."""


def write_ply(path: str | os.PathLike, mesh: Mesh, binary: bool = True) -> None:
    """Write `mesh` to `path` atomically (temporary file in the same folder, then rename).

    Vertex attributes that are None are not written. Binary files are little-endian.

    Args:
        path: destination file; its folder must exist. An existing file is replaced only
            once the new one is complete, and keeps its permissions.
        mesh: the mesh (vertices float32 metres; faces written as int32).
        binary: binary (default, compact and fast) or ASCII.
    """
    if not isinstance(mesh, Mesh):
        raise ValueError(f"write_ply expects a Mesh, got {type(mesh)}")
    path = Path(path)
    if mesh.num_vertices > np.iinfo(np.int32).max:
        raise PlyError(f"{path}: too many vertices for int32 face indices")
    vertex = _vertex_table(mesh)
    elements = [
        plyfile.PlyElement.describe(vertex, "vertex"),
        plyfile.PlyElement.describe(
            np.zeros(mesh.num_faces, dtype=[("vertex_indices", "i4", (3,))]), "face",
            len_types={"vertex_indices": "u1"}, val_types={"vertex_indices": "i4"}),
    ]
    ply = plyfile.PlyData(elements, text=not binary, byte_order="<")
    header = (ply.header + "\n").encode("ascii")
    folder = path.parent if str(path.parent) else Path(".")
    try:
        mode = path.stat().st_mode & 0o7777
    except FileNotFoundError:
        mode = _NEW_FILE_MODE
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as stream:
            stream.write(header)
            if binary:
                _write_binary_body(stream, vertex, mesh.faces)
            else:
                _write_ascii_body(stream, vertex, mesh.faces)
            stream.flush()
            os.fsync(stream.fileno())
        os.chmod(tmp_name, mode)
        os.replace(tmp_name, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise


def read_ply(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh (or point cloud) from a PLY file.

    Vertex `x, y, z` are required; `red, green, blue` (any alpha is dropped), `label`,
    `instance` and `nx, ny, nz` are read when present. A file without a face element
    gives a mesh with no faces; polygons with more than 3 corners are split into fans.

    Args:
        path: the PLY file (ASCII or binary).
    Returns:
        The `Mesh`: vertices float32, faces int64, colours uint8, labels uint16,
        instances int32, normals float32.
    Raises:
        PlyNotFoundError: the file does not exist.
        PlyError: the file is not a valid PLY mesh (the message names the file).
        Other OS errors (e.g. permissions) propagate unchanged.
    """
    path = Path(path)
    if not path.exists():
        raise PlyNotFoundError(f"{path}: no such PLY file")
    if path.is_dir():
        raise PlyError(f"{path}: is a directory, not a PLY file")
    try:
        ply = _read_plydata(path)
        return _mesh_from_plydata(ply)
    except PlyError as err:
        raise PlyError(f"{path}: {err}") from None
    except (plyfile.PlyParseError, ValueError, TypeError, IndexError, KeyError,
            UnicodeDecodeError, EOFError) as err:
        # One line: plyfile's messages can carry header lines with newlines.
        message = " ".join(str(err).split()) or type(err).__name__
        raise PlyError(f"{path}: malformed PLY file: {message}") from err


def _read_plydata(path: Path) -> plyfile.PlyData:
    # Triangle meshes map straight into memory when every face list is declared to have 3
    # entries; plyfile checks that and raises otherwise, and then the general (slow,
    # row-by-row) reader handles polygons.
    fixed = {"face": {"vertex_indices": 3, "vertex_index": 3}}
    try:
        ply = plyfile.PlyData.read(str(path), known_list_len=fixed)
    except plyfile.PlyElementParseError as err:
        if "unexpected list length" not in str(err):
            raise
        ply = plyfile.PlyData.read(str(path), mmap=False)
    return ply


def _mesh_from_plydata(ply: plyfile.PlyData) -> Mesh:
    if "vertex" not in ply:
        raise PlyError("no vertex element")
    vertex = ply["vertex"].data
    names = set(vertex.dtype.names or ())
    if not {"x", "y", "z"} <= names:
        raise PlyError(f"vertex element lacks x, y, z (has {sorted(names)})")
    vertices = np.stack([np.asarray(vertex[a], dtype=np.float32) for a in "xyz"], axis=1)
    if not np.isfinite(vertices).all():
        raise PlyError("vertex coordinates are not finite")
    colors = None
    if {"red", "green", "blue"} <= names:
        colors = np.stack([_colour_channel(vertex[c]) for c in ("red", "green", "blue")], axis=1)
    labels = _int_property(vertex, "label", np.uint16) if "label" in names else None
    instances = _int_property(vertex, "instance", np.int32) if "instance" in names else None
    normals = None
    if {"nx", "ny", "nz"} <= names:
        normals = np.stack([np.asarray(vertex[a], dtype=np.float32) for a in
                            ("nx", "ny", "nz")], axis=1)
    faces = _faces(ply, vertices.shape[0])
    return Mesh(vertices, faces, colors=colors, labels=labels, instances=instances,
                normals=normals)


def _faces(ply: plyfile.PlyData, num_vertices: int) -> np.ndarray:
    if "face" not in ply or ply["face"].count == 0:
        return np.zeros((0, 3), np.int64)
    data = ply["face"].data
    names = data.dtype.names or ()
    field = next((n for n in ("vertex_indices", "vertex_index") if n in names), None)
    if field is None:
        raise PlyError(f"face element lacks vertex_indices (has {list(names)})")
    column = data[field]
    if column.dtype != object:
        faces = np.asarray(column, dtype=np.int64).reshape(len(data), -1)
        if faces.shape[1] != 3:
            faces = _fan([row for row in faces])
    else:
        rows = [np.asarray(row, dtype=np.int64) for row in column]
        if all(r.shape == (3,) for r in rows):
            faces = np.stack(rows) if rows else np.zeros((0, 3), np.int64)
        else:
            faces = _fan(rows)
    if faces.size and (faces.min() < 0 or faces.max() >= num_vertices):
        raise PlyError(f"face indices outside [0, {num_vertices})")
    return faces


def _fan(rows: list[np.ndarray]) -> np.ndarray:
    """Triangles (0, i, i + 1) of each polygon; polygons with < 3 corners are skipped."""
    tris = [np.stack([np.full(len(r) - 2, r[0]), r[1:-1], r[2:]], axis=1)
            for r in rows if len(r) >= 3]
    return np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)


def _colour_channel(values: np.ndarray) -> np.ndarray:
    values = np.asarray(values)
    if values.dtype.kind == "f":
        # Float colours are conventionally in [0, 1].
        return np.clip(np.round(values * 255.0), 0, 255).astype(np.uint8)
    if values.dtype.kind not in "iu":
        raise PlyError(f"colour channel has type {values.dtype}")
    if values.dtype.itemsize > 1 and values.size and values.max() > 255:
        # 16-bit colours: keep the high byte.
        return (values.astype(np.int64) >> 8).clip(0, 255).astype(np.uint8)
    return values.clip(0, 255).astype(np.uint8)


def _int_property(vertex: np.ndarray, name: str, dtype: type) -> np.ndarray:
    values = np.asarray(vertex[name])
    if values.dtype.kind == "f":
        if not np.all(np.isfinite(values)) or np.any(values != np.round(values)):
            raise PlyError(f"vertex property {name!r} holds non-integer values")
        values = values.astype(np.int64)
    if values.dtype.kind not in "iu":
        raise PlyError(f"vertex property {name!r} has type {values.dtype}")
    info = np.iinfo(dtype)
    if values.size and (int(values.min()) < info.min or int(values.max()) > info.max):
        raise PlyError(f"vertex property {name!r} does not fit {np.dtype(dtype).name}")
    return values.astype(dtype)


def _vertex_table(mesh: Mesh) -> np.ndarray:
    """(V,) structured array of the vertex element, little-endian, in the written order."""
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if mesh.normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if mesh.labels is not None:
        fields.append(("label", "<u2"))
    if mesh.instances is not None:
        fields.append(("instance", "<i4"))
    table = np.empty(mesh.num_vertices, dtype=fields)
    for axis, name in enumerate("xyz"):
        table[name] = mesh.vertices[:, axis]
    if mesh.normals is not None:
        for axis, name in enumerate(("nx", "ny", "nz")):
            table[name] = mesh.normals[:, axis]
    if mesh.colors is not None:
        for axis, name in enumerate(("red", "green", "blue")):
            table[name] = mesh.colors[:, axis]
    if mesh.labels is not None:
        table["label"] = mesh.labels
    if mesh.instances is not None:
        table["instance"] = mesh.instances
    return table


def _write_binary_body(stream: BinaryIO, vertex: np.ndarray, faces: np.ndarray) -> None:
    # plyfile writes list properties row by row in Python; one packed record array per
    # element gives the identical bytes in one call.
    stream.write(vertex.tobytes())
    table = np.empty(faces.shape[0], dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    table["n"] = 3
    table["idx"] = faces
    stream.write(table.tobytes())


def _write_ascii_body(stream: BinaryIO, vertex: np.ndarray, faces: np.ndarray) -> None:
    # float32 round-trips through 9 significant digits.
    formats = ["%.9g" if vertex.dtype[name].kind == "f" else "%d"
               for name in vertex.dtype.names]
    if vertex.shape[0]:
        columns = np.stack([vertex[name].astype(np.float64) for name in vertex.dtype.names],
                           axis=1)
        np.savetxt(stream, columns, fmt=formats, delimiter=" ")
    if faces.shape[0]:
        rows = np.concatenate([np.full((faces.shape[0], 1), 3, np.int64), faces], axis=1)
        np.savetxt(stream, rows, fmt="%d", delimiter=" ")
