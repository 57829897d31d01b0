"""Triangle meshes: extraction from TSDFs and per-vertex attributes from voxels.

Meshes are numpy (they go to skimage, plyfile, trimesh and the evaluation code); vertex
positions are world metres. Attribute transfer works on numpy or torch inputs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from skimage.measure import marching_cubes

from eprecon.geometry.volume import VoxelGrid

# The 8 corners of a marching cube, as offsets from its minimum voxel.
_CUBE_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)],
                         dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh with optional per-vertex attributes.

    Inputs are validated and converted on construction (ranges are checked before any
    narrowing cast, so e.g. a label of 70000 raises instead of wrapping).

    Attributes:
        vertices: (V, 3) float32, world metres, finite.
        faces: (F, 3) int64 vertex indices in [0, V); counter-clockwise seen from the side
            the face normal points to (for extracted meshes: free space, positive TSDF).
        colors: optional (V, 3) uint8 RGB.
        labels: optional (V,) uint16 semantic class (NYU40 id; 0 = unlabelled).
        instances: optional (V,) int32 instance id (0 = none).
        normals: optional (V, 3) float32 unit vertex normals.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    labels: np.ndarray | None = None
    instances: np.ndarray | None = None
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        vertices = _as_real(self.vertices, "vertices", np.float32)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"Mesh.vertices must be (V, 3), got {vertices.shape}")
        if not np.isfinite(vertices).all():
            raise ValueError("Mesh.vertices must be finite")
        n = vertices.shape[0]
        faces = _to_numpy(self.faces)
        # An empty face list often arrives as float (np.array([])) or as shape (0,).
        faces = np.zeros((0, 3), np.int64) if faces.size == 0 else _as_int(faces, "faces",
                                                                             np.int64)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"Mesh.faces must be (F, 3), got {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise ValueError(f"Mesh.faces index vertices outside [0, {n})")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        for name, dtype, shape in (("colors", np.uint8, (n, 3)), ("labels", np.uint16, (n,)),
                                   ("instances", np.int32, (n,)),
                                   ("normals", np.float32, (n, 3))):
            value = getattr(self, name)
            if value is None:
                continue
            if np.dtype(dtype).kind == "f":
                value = _as_real(value, name, dtype)
            else:
                value = _as_int(value, name, dtype)
            if value.shape != shape:
                raise ValueError(f"Mesh.{name} must be {shape} for {n} vertices, "
                                 f"got {value.shape}")
            object.__setattr__(self, name, value)

    @classmethod
    def empty(cls) -> Mesh:
        """A mesh with no vertices and no faces."""
        return cls(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64))

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def is_empty(self) -> bool:
        return self.num_faces == 0

    def replace(self, **changes: np.ndarray | None) -> Mesh:
        """A copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)

    def face_normals(self) -> np.ndarray:
        """(F, 3) float32 unit face normals (right-hand rule; zero for degenerate faces)."""
        return _unit(_face_cross(self.vertices, self.faces))

    def face_areas(self) -> np.ndarray:
        """(F,) float64 triangle areas, square metres."""
        return 0.5 * np.linalg.norm(_face_cross(self.vertices, self.faces), axis=1)

    def area(self) -> float:
        """Total surface area, square metres."""
        return float(self.face_areas().sum())

    def select_faces(self, keep: np.ndarray) -> Mesh:
        """The faces where `keep` ((F,) bool) holds, without vertices no face uses.

        Vertex attributes follow their vertices; the order of kept faces and vertices is
        preserved.
        """
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.num_faces,):
            raise ValueError(f"keep must be ({self.num_faces},) bool, got {keep.shape}")
        faces = self.faces[keep]
        used = np.zeros(self.num_vertices, dtype=bool)
        used[faces.reshape(-1)] = True
        remap = np.cumsum(used) - 1
        changes: dict[str, np.ndarray | None] = {"vertices": self.vertices[used],
                                                 "faces": remap[faces]}
        for name in ("colors", "labels", "instances", "normals"):
            value = getattr(self, name)
            changes[name] = None if value is None else value[used]
        return Mesh(**changes)  # type: ignore[arg-type]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals.

    Args:
        vertices: (V, 3) float, metres.
        faces: (F, 3) int vertex indices.
    Returns:
        (V, 3) float32 unit normals (zero for vertices no non-degenerate face uses).
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    # The cross product's length is twice the area: summing it weights by area.
    cross = _face_cross(vertices, faces)
    corners = faces.reshape(-1)
    # bincount rather than np.add.at: the same sums, an order of magnitude faster.
    acc = np.stack([np.bincount(corners, weights=np.repeat(cross[:, a], 3),
                                minlength=vertices.shape[0]) for a in range(3)], axis=1)
    return _unit(acc)


def extract_mesh(
    tsdf: np.ndarray | torch.Tensor,
    observed: np.ndarray | torch.Tensor | None,
    grid: VoxelGrid,
    level: float = 0.0,
) -> Mesh:
    """The `level` isosurface of a TSDF, restricted to fully observed marching cubes.

    Marching cubes (skimage, Lewiner) runs on the whole volume, unmasked; then every
    triangle whose cube (8 neighbouring voxel centres) has an unobserved corner is dropped.
    A triangle of a fully observed cube depends only on its 8 observed values, so the
    value that unobserved voxels hold does not matter for what is kept; it is set to
    `level + 1` only to keep the input finite. Dropping is what is correct at the
    boundary: any fill value would invent surfaces somewhere (+1 behind the observed band
    of a surface, where observed -1 meets unobserved; -1 at the edge of carved free space),
    and skimage's `mask=` keeps cubes with some masked corners.

    Faces are oriented so that their normals (right-hand rule) point toward increasing
    TSDF, i.e. toward free space and the cameras. The result carries area-weighted vertex
    normals.

    Args:
        tsdf: (X, Y, Z) float TSDF on `grid` (any unit; numpy or torch, any device).
        observed: (X, Y, Z) bool, voxels with at least one observation; None = all.
            Non-finite tsdf values count as unobserved.
        grid: the voxel grid of `tsdf` (voxel i's centre at origin + (i + 0.5) * size).
        level: the isovalue, in the unit of `tsdf`.
    Returns:
        A `Mesh` in world metres with `normals`; empty (no vertices, no faces) when the
        observed part of the volume does not cross `level`.
    """
    values = _to_numpy(tsdf)
    if values.shape != grid.dims:
        raise ValueError(f"tsdf must have the grid's shape {grid.dims}, got {values.shape}")
    if not np.issubdtype(values.dtype, np.floating):
        raise ValueError(f"tsdf must be floating point, got {values.dtype}")
    if not np.isfinite(level):
        raise ValueError(f"level must be finite, got {level}")
    if observed is None:
        seen = np.ones(grid.dims, dtype=bool)
    else:
        seen = _to_numpy(observed)
        if seen.shape != grid.dims:
            raise ValueError(f"observed must have the grid's shape {grid.dims}, "
                             f"got {seen.shape}")
        if seen.dtype != np.bool_:
            raise ValueError(f"observed must be bool, got {seen.dtype}")
    seen = seen & np.isfinite(values)
    if min(grid.dims) < 2 or not seen.any():
        return Mesh.empty()

    # Marching cubes only needs the observed box; cropping to it saves most of the work
    # on sparsely observed grids.
    occupied = np.nonzero(seen)
    lo = np.array([int(a.min()) for a in occupied])
    hi = np.array([int(a.max()) for a in occupied]) + 1
    if np.any(hi - lo < 2):
        return Mesh.empty()
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    seen = seen[box]
    vals = np.where(seen, values[box], level + 1.0).astype(np.float32)
    observed_vals = vals[seen]
    if not (observed_vals.min() < level < observed_vals.max()):
        return Mesh.empty()

    # Default gradient_direction ("descent") winds faces so that their normals point toward
    # larger values, which is the orientation promised above.
    verts, faces, _, _ = marching_cubes(vals, level=level, allow_degenerate=False)
    if faces.shape[0] == 0:
        return Mesh.empty()
    faces = faces.astype(np.int64)

    shape = np.array(vals.shape)
    cube_ok = np.ones(tuple(shape - 1), dtype=bool)
    for di, dj, dk in _CUBE_CORNERS:
        cube_ok &= seen[di:di + shape[0] - 1, dj:dj + shape[1] - 1, dk:dk + shape[2] - 1]
    # A triangle lies in one cube; its centroid is strictly inside it unless the triangle
    # lies in a face shared by two cubes, whose 4 corners (all the triangle depends on) the
    # two cubes share, so either choice is right.
    centroid = verts[faces].astype(np.float64).mean(axis=1)
    cube = np.clip(np.floor(centroid).astype(np.int64), 0, shape - 2)
    keep = cube_ok[cube[:, 0], cube[:, 1], cube[:, 2]]
    if not keep.any():
        return Mesh.empty()

    world = (verts.astype(np.float64) + lo + 0.5) * grid.voxel_size_m + np.array(grid.origin_m)
    mesh = Mesh(world.astype(np.float32), faces).select_faces(keep)
    return mesh.replace(normals=vertex_normals(mesh.vertices, mesh.faces))


def transfer_voxel_attributes(
    vertices_world: np.ndarray | torch.Tensor,
    grid: VoxelGrid,
    values: np.ndarray | torch.Tensor,
    ignore: int = 0,
) -> np.ndarray | torch.Tensor:
    """Per-vertex values (labels, instances) from a dense voxel volume.

    Each vertex takes the value of its nearest voxel centre. Where that voxel holds
    `ignore` (or lies outside the grid), the vertex takes the most frequent non-`ignore`
    value among the (up to) 8 in-grid voxel centres around it; ties go to the value
    whose voxel is nearest to the vertex, then to the smallest value. With none, `ignore`.

    Args:
        vertices_world: (V, 3) float, world metres.
        grid: the voxel grid of `values`.
        values: (X, Y, Z) integer per-voxel values (e.g. NYU40 labels, instance ids).
        ignore: the "no value" marker.
    Returns:
        (V,) values with `values`' dtype; numpy if `values` is numpy, else a torch tensor
        on `values`' device.
    """
    vals = torch.as_tensor(values)
    if tuple(vals.shape) != grid.dims:
        raise ValueError(f"values must have the grid's shape {grid.dims}, "
                         f"got {tuple(vals.shape)}")
    _check_integer(vals, "values")
    flat = vals.reshape(-1).to(torch.int64)
    dims = torch.tensor(grid.dims, device=flat.device)

    def lookup(ijk: torch.Tensor) -> torch.Tensor:
        inside = ((ijk >= 0) & (ijk < dims)).all(dim=-1)
        lin = grid.linear_index(torch.where(inside[:, None], ijk, torch.zeros_like(ijk)))
        return torch.where(inside, flat[lin], torch.full_like(lin, ignore))

    out = _transfer(vertices_world, grid, lookup, ignore, flat.device)
    return _like(out, values, vals.dtype)


def transfer_sparse_voxel_attributes(
    vertices_world: np.ndarray | torch.Tensor,
    grid: VoxelGrid,
    coords: np.ndarray | torch.Tensor,
    values: np.ndarray | torch.Tensor,
    ignore: int = 0,
) -> np.ndarray | torch.Tensor:
    """`transfer_voxel_attributes` for sparse voxels; voxels not listed hold `ignore`.

    Args:
        vertices_world: (V, 3) float, world metres.
        grid: the lattice of `coords` (origin and voxel size; `coords` may lie outside
            `grid.dims`).
        coords: (N, 3) integer voxel indices, without duplicates.
        values: (N,) integer value of each voxel.
        ignore: the "no value" marker.
    Returns:
        (V,) values with `values`' dtype; numpy if `values` is numpy, else torch.
    """
    c = torch.as_tensor(coords)
    vals = torch.as_tensor(values)
    if c.dim() != 2 or c.shape[1] != 3:
        raise ValueError(f"coords must be (N, 3), got {tuple(c.shape)}")
    if vals.shape != (c.shape[0],):
        raise ValueError(f"values must be ({c.shape[0]},) to match coords, "
                         f"got {tuple(vals.shape)}")
    _check_integer(c, "coords")
    _check_integer(vals, "values")
    c = c.to(torch.int64)
    device = vals.device
    c = c.to(device)
    flat = vals.to(torch.int64)
    if c.shape[0] == 0:
        n = int(torch.as_tensor(vertices_world).shape[0])
        return _like(torch.full((n,), ignore, dtype=torch.int64), values, vals.dtype)
    # Keys linearise coords over their bounding box grown by one voxel on each side, so the
    # 8 neighbours of any vertex inside it have distinct keys; queries outside are misses.
    lo = c.amin(0) - 1
    ext = c.amax(0) + 2 - lo
    if float(ext.double().prod()) >= 2.0 ** 62:
        raise ValueError("coords span too large a range to index")

    def key(ijk: torch.Tensor) -> torch.Tensor:
        rel = ijk - lo
        return (rel[:, 0] * ext[1] + rel[:, 1]) * ext[2] + rel[:, 2]

    keys = key(c)
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    sorted_vals = flat[order]
    if bool((sorted_keys[1:] == sorted_keys[:-1]).any()):
        raise ValueError("coords contain duplicates")

    def lookup(ijk: torch.Tensor) -> torch.Tensor:
        inside = ((ijk >= lo) & (ijk < lo + ext)).all(dim=-1)
        q = key(torch.where(inside[:, None], ijk, lo.expand_as(ijk)))
        pos = torch.searchsorted(sorted_keys, q).clamp_(max=sorted_keys.shape[0] - 1)
        hit = inside & (sorted_keys[pos] == q)
        return torch.where(hit, sorted_vals[pos], torch.full_like(q, ignore))

    out = _transfer(vertices_world, grid, lookup, ignore, device)
    return _like(out, values, vals.dtype)


def transfer_looked_up_attributes(
    vertices_world: np.ndarray | torch.Tensor,
    grid: VoxelGrid,
    lookup: Callable[[torch.Tensor], torch.Tensor],
    ignore: int = 0,
) -> torch.Tensor:
    """`transfer_voxel_attributes` over voxels that `lookup` finds: for voxels held in
    some other structure (a scene's sorted keys), without copying them into a grid.

    Args:
        vertices_world: (V, 3) float, world metres.
        grid: the lattice the voxel indices refer to.
        lookup: (M, 3) int64 voxel indices -> (M,) int64 values, `ignore` for voxels
            that hold none.
        ignore: the "no value" marker.
    Returns:
        (V,) int64 values.
    """
    return _transfer(vertices_world, grid, lookup, ignore, torch.device("cpu"))


def _transfer(vertices_world: np.ndarray | torch.Tensor, grid: VoxelGrid,
              lookup: Callable[[torch.Tensor], torch.Tensor], ignore: int,
              device: torch.device) -> torch.Tensor:
    """(V,) int64 nearest-voxel value with the 8-neighbour majority fallback."""
    verts = torch.as_tensor(vertices_world)
    if verts.dim() != 2 or verts.shape[1] != 3:
        raise ValueError(f"vertices_world must be (V, 3), got {tuple(verts.shape)}")
    if not verts.is_floating_point():
        raise ValueError(f"vertices_world must be floating point, got {verts.dtype}")
    if verts.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=device)
    idx = grid.world_to_index(verts.to(device=device, dtype=torch.float64))
    nearest = lookup(torch.floor(idx + 0.5).long())
    missing = nearest == ignore
    if not bool(missing.any()):
        return nearest
    q = idx[missing]
    base = torch.floor(q).long()
    corners = torch.as_tensor(_CUBE_CORNERS, device=device)
    ijk = base[:, None, :] + corners[None, :, :]  # (M, 8, 3)
    cand = lookup(ijk.reshape(-1, 3)).reshape(-1, 8)
    ok = cand != ignore
    same = (cand[:, :, None] == cand[:, None, :]) & ok[:, None, :]
    count = torch.where(ok, same.sum(-1), torch.full_like(cand, -1))
    best = count == count.amax(-1, keepdim=True)
    dist = ((ijk.double() - q[:, None, :]) ** 2).sum(-1)
    dist = torch.where(best, dist, torch.full_like(dist, float("inf")))
    best &= dist == dist.amin(-1, keepdim=True)
    big = torch.iinfo(torch.int64).max
    choice = torch.where(best, cand, torch.full_like(cand, big)).amin(-1)
    fallback = torch.where(ok.any(-1), choice, torch.full_like(choice, ignore))
    out = nearest.clone()
    out[missing] = fallback
    return out


def _like(out: torch.Tensor, template: np.ndarray | torch.Tensor, dtype: torch.dtype
          ) -> np.ndarray | torch.Tensor:
    """`out` cast to `dtype`, as numpy if `template` is numpy."""
    if isinstance(template, torch.Tensor):
        return out.to(dtype)
    return out.cpu().numpy().astype(np.asarray(template).dtype)


def _check_integer(t: torch.Tensor, name: str) -> None:
    if t.is_floating_point() or t.is_complex() or t.dtype == torch.bool:
        raise ValueError(f"{name} must be integer, got {t.dtype}")


def _to_numpy(a: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        return a.detach().cpu().numpy()
    return np.asarray(a)


def _as_real(value: np.ndarray, name: str, dtype: type) -> np.ndarray:
    arr = _to_numpy(value)
    if arr.dtype.kind not in "fiu":
        raise ValueError(f"Mesh.{name} must be real numbers, got {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=dtype)


def _as_int(value: np.ndarray, name: str, dtype: type) -> np.ndarray:
    arr = _to_numpy(value)
    if arr.dtype.kind not in "iu":
        raise ValueError(f"Mesh.{name} must be integer, got {arr.dtype}")
    info = np.iinfo(dtype)
    if arr.size and (int(arr.min()) < info.min or int(arr.max()) > info.max):
        raise ValueError(f"Mesh.{name} values must lie in [{info.min}, {info.max}] to fit "
                         f"{np.dtype(dtype).name}, got [{int(arr.min())}, {int(arr.max())}]")
    return np.ascontiguousarray(arr, dtype=dtype)


def _face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    v = np.asarray(vertices, dtype=np.float64)
    if faces.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.float64)
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    return np.cross(b - a, c - a)


def _unit(vectors: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(vectors, axis=-1, keepdims=True)
    out = np.divide(vectors, norm, out=np.zeros_like(vectors), where=norm > 0)
    return out.astype(np.float32)
