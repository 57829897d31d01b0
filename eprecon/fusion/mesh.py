"""The scene's mesh: extracted block by block as fragments arrive, or all at once at the end.

The global lattice is cut into blocks of B^3 marching cubes (B = `SceneConfig.block_voxels`):
block b holds the cubes whose minimum voxel lies in [b * B, (b + 1) * B), so it reads the
voxels [b * B, (b + 1) * B] (one voxel of overlap with its upper neighbours) and every cube
belongs to exactly one block. `fuse` reports the blocks a change can affect
(`SceneDelta.dirty_blocks`); `update_mesh` re-runs marching cubes on those blocks only and
keeps every other block's mesh as it was (the very same object).

Seams: a vertex on a face shared by two blocks is computed by both, from the same two voxel
values. `scene_mesh` welds such copies (see `_weld`), so the joined mesh is the same surface,
with the same vertices and faces, as one marching cubes run over the whole scene
(`extract_scene_mesh`), up to vertices that coincide within float32 noise there (a voxel
whose TSDF is ~0 puts several edges' vertices on its centre; welding merges them and drops
the faces that degenerate). `weld=False` keeps the seam duplicates (cheaper, the same
triangles, but the blocks are not connected as a graph).

Vertex labels and instances come from the scene's voxels by `transfer_sparse_voxel_attributes`'
rule on the global lattice: a vertex takes its nearest voxel's values. For labels 0 (unlabelled)
defers to the neighbours' majority; for instances 0 is a value like any other (stuff and
unlabelled voxels have instance 0), else every floor vertex next to a chair would join the
chair. A block reads the labels of [b * B - 1, (b + 1) * B + 1] (the 8-voxel
neighbourhood a seam vertex may fall back to), so a block's labels equal what the
whole-scene transfer gives.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from eprecon.fusion.scene import SceneConfig, SceneState, block_of_keys
from eprecon.geometry.mesh import (
    Mesh,
    extract_mesh,
    transfer_looked_up_attributes,
    vertex_normals,
)
from eprecon.geometry.sparse import decode_keys, encode_coords
from eprecon.geometry.volume import VoxelGrid

__all__ = [
    "MeshCache",
    "empty_mesh_cache",
    "extract_scene_mesh",
    "scene_blocks",
    "scene_mesh",
    "update_mesh",
]

@dataclass(frozen=True, eq=False)
class MeshCache:
    """The scene's mesh, one piece per block. Never changed in place.

    Attributes:
        block_voxels: B, the block edge in voxels (the scene's `block_voxels`).
        voxel_size_m: the scene's voxel edge, metres.
        blocks: block key (`encode_coords` of the (3,) block coordinates) -> the mesh of
            its cubes (world metres, with labels and instances); blocks without triangles
            are absent.
        extracted: blocks re-extracted over the cache's history (for tests and profiling).
    """

    block_voxels: int
    voxel_size_m: float
    blocks: Mapping[int, Mesh] = field(default_factory=dict)
    extracted: int = 0

    @property
    def num_faces(self) -> int:
        return sum(m.num_faces for m in self.blocks.values())


def empty_mesh_cache(config: SceneConfig) -> MeshCache:
    """A cache with no blocks, for a scene with `config`."""
    return MeshCache(config.block_voxels, config.voxel_size_m, {}, 0)


def scene_blocks(state: SceneState) -> Tensor:
    """(K, 3) int64 every block whose mesh can be nonempty: to build a cache from scratch."""
    return block_of_keys(state.keys, state.config.block_voxels)


def update_mesh(cache: MeshCache, state: SceneState, dirty_blocks: Tensor,
                chunk_blocks: int = 64) -> MeshCache:
    """The cache with the `dirty_blocks` re-extracted from `state`, all others kept.

    Args:
        cache: the mesh so far (not modified).
        state: the scene after the changes.
        dirty_blocks: (K, 3) int64 block coordinates (e.g. `SceneDelta.dirty_blocks`, or
            the union of several deltas' blocks).
        chunk_blocks: blocks whose voxels are looked up together (bounds memory: each
            block reads (B + 3)^3 voxels).
    Returns:
        A new cache (`cache` itself when no block is dirty).
    """
    cfg = state.config
    if cache.block_voxels != cfg.block_voxels or \
            not math.isclose(cache.voxel_size_m, cfg.voxel_size_m, rel_tol=1e-9):
        raise ValueError("the cache and the scene disagree on block or voxel size")
    dirty = torch.as_tensor(dirty_blocks, dtype=torch.int64).reshape(-1, 3)
    if dirty.shape[0] == 0:
        return cache
    keys = torch.unique(encode_coords(dirty))
    dirty = decode_keys(keys)
    blocks = dict(cache.blocks)
    for start in range(0, dirty.shape[0], chunk_blocks):
        chunk = dirty[start:start + chunk_blocks]
        for key, mesh in zip(keys[start:start + chunk_blocks].tolist(),
                             _extract_blocks(state, chunk)):
            if mesh is None:
                blocks.pop(key, None)
            else:
                blocks[key] = mesh
    return MeshCache(cache.block_voxels, cache.voxel_size_m, blocks,
                     cache.extracted + int(dirty.shape[0]))


def scene_mesh(cache: MeshCache, weld: bool = True) -> Mesh:
    """All blocks' meshes as one, with labels, instances and vertex normals.

    Args:
        cache: the block meshes.
        weld: merge the copies of seam vertices (see the module docstring).
    Returns:
        The mesh, world metres; blocks in key order.
    """
    meshes = [cache.blocks[k] for k in sorted(cache.blocks)]
    if not meshes:
        return Mesh.empty()
    offsets = np.cumsum([0] + [m.num_vertices for m in meshes])
    vertices = np.concatenate([m.vertices for m in meshes])
    faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets[:-1])])
    labels = np.concatenate([m.labels for m in meshes])
    instances = np.concatenate([m.instances for m in meshes])
    mesh = Mesh(vertices, faces, labels=labels, instances=instances)
    if weld:
        mesh = _weld(mesh, cache.voxel_size_m)
    return mesh.replace(normals=vertex_normals(mesh.vertices, mesh.faces))


def extract_scene_mesh(state: SceneState, max_dense_voxels: int = 1 << 27) -> Mesh:
    """The whole scene's mesh in one marching cubes run (for the end of a run).

    The scene's voxels are written into a dense box over their bounds; cubes with a voxel
    the scene does not hold are dropped (`extract_mesh`). Where the box would exceed
    `max_dense_voxels` (4 bytes + 1 byte each, plus marching cubes' copies), the mesh is
    built block by block instead (the same surface, see `scene_mesh`).

    Returns:
        A `Mesh` in world metres with labels, instances and normals.
    """
    cfg = state.config
    if state.num_voxels == 0:
        return Mesh.empty()
    c = state.coords()
    lo = c.amin(0)
    dims = c.amax(0) + 1 - lo
    if float(dims.double().prod()) > max_dense_voxels:
        cache = update_mesh(empty_mesh_cache(cfg), state, scene_blocks(state))
        return scene_mesh(cache)
    shape = tuple(int(d) for d in dims)
    tsdf = np.ones(shape, dtype=np.float32)
    seen = np.zeros(shape, dtype=bool)
    idx = (c - lo).numpy()
    tsdf[idx[:, 0], idx[:, 1], idx[:, 2]] = state.tsdf.numpy()
    seen[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    grid = VoxelGrid(tuple((lo.double() * cfg.voxel_size_m).tolist()), cfg.voxel_size_m,
                     shape)
    mesh = extract_mesh(tsdf, seen, grid)
    if mesh.is_empty:
        return Mesh.empty()
    labels, instances = _vertex_attributes(state, torch.from_numpy(mesh.vertices))
    return mesh.replace(labels=labels, instances=instances)


# -- internals ------------------------------------------------------------------------------

def _extract_blocks(state: SceneState, blocks: Tensor) -> list[Mesh | None]:
    """The mesh of each of the (k, 3) blocks (None where it has no triangles)."""
    cfg = state.config
    b, vs = cfg.block_voxels, cfg.voxel_size_m
    w = b + 3  # label window [b * B - 1, (b + 1) * B + 1]
    r = torch.arange(w, dtype=torch.int64)
    off = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    query = (blocks * b - 1)[:, None, :] + off[None]  # (k, W^3, 3)
    k = blocks.shape[0]
    if state.num_voxels == 0:
        return [None] * k
    qkeys = encode_coords(query.reshape(-1, 3))
    pos = torch.searchsorted(state.keys, qkeys).clamp_(max=state.num_voxels - 1)
    found = (state.keys[pos] == qkeys).view(k, w, w, w)
    rows = pos.view(k, w, w, w)
    tsdf = torch.where(found, state.tsdf[rows], 1.0)
    inner = slice(1, b + 2)  # the block's own voxels [b * B, (b + 1) * B]
    t_in, f_in = tsdf[:, inner, inner, inner], found[:, inner, inner, inner]
    # Cheap test first: no sign change among the observed voxels means no triangles.
    lo = torch.where(f_in, t_in, math.inf).amin(dim=(1, 2, 3))
    hi = torch.where(f_in, t_in, -math.inf).amax(dim=(1, 2, 3))
    out: list[Mesh | None] = [None] * k
    for i in torch.nonzero((lo < 0) & (hi > 0)).squeeze(1).tolist():
        origin = tuple((blocks[i].double() * b * vs).tolist())
        mesh = extract_mesh(t_in[i].numpy(), f_in[i].numpy(),
                            VoxelGrid(origin, vs, (b + 1, b + 1, b + 1)))
        if not mesh.is_empty:
            out[i] = mesh
    return _with_attributes(state, out)


def _vertex_attributes(state: SceneState, vertices: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The class and instance of each of the (V, 3) float vertices (world metres) from the
    scene's voxels, by `transfer_sparse_voxel_attributes`' rule, looked up in the scene's
    sorted keys: (V,) labels and (V,) instances in the scene's dtypes."""
    keys = state.keys

    def lookup_in(values: Tensor, ignore: int) -> Callable[[Tensor], Tensor]:
        def lookup(ijk: Tensor) -> Tensor:
            q = encode_coords(ijk)
            pos = torch.searchsorted(keys, q).clamp_(max=keys.shape[0] - 1)
            hit = keys[pos] == q
            return torch.where(hit, values[pos].to(torch.int64), torch.full_like(q, ignore))
        return lookup

    lattice = state.config.lattice()
    labels = transfer_looked_up_attributes(vertices, lattice, lookup_in(state.semantic, 0), 0)
    instances = transfer_looked_up_attributes(vertices, lattice,
                                              lookup_in(state.instance, -1), -1)
    return (labels.to(state.semantic.dtype).numpy(),
            instances.to(state.instance.dtype).numpy())


def _with_attributes(state: SceneState, meshes: list[Mesh | None]) -> list[Mesh | None]:
    """The block meshes with each vertex's class and instance (`_vertex_attributes`), for
    all blocks in one pass.

    Every voxel the rule reads for a vertex of a block (the nearest and the 8 around it)
    lies in the block's voxels and the one-voxel border around them, so looking them up
    in the whole scene gives what a lookup in that window gives; one pass over every
    vertex costs a fraction of one per block (measured 2026-12-24, AMD EPYC, 2 threads:
    ~80 blocks a fragment, 63 ms of the mesh update in two calls per block).
    """
    kept = [m for m in meshes if m is not None]
    if not kept:
        return meshes
    labels, instances = _vertex_attributes(
        state, torch.from_numpy(np.concatenate([m.vertices for m in kept])))
    out: list[Mesh | None] = []
    start = 0
    for m in meshes:
        if m is None:
            out.append(None)
            continue
        stop = start + m.num_vertices
        out.append(m.replace(labels=labels[start:stop], instances=instances[start:stop]))
        start = stop
    return out


def _weld(mesh: Mesh, voxel_size_m: float) -> Mesh:
    """Merge the copies of vertices that two blocks computed on their shared face.

    Every marching cubes vertex lies on a lattice edge between two voxel centres: two of
    its coordinates (in voxel-centre units) are integers up to float32 noise, the third is
    the fractional one, the one farthest from an integer. The edge names the vertex:
    integer coordinates x as 2x, the fractional one as 2 round(x) +- 1 (the side it lies
    on), all three as 2x when no coordinate is off an integer by more than the noise (a
    vertex at a voxel centre). One marching cubes run puts at most one vertex on an edge,
    so equal names mean copies; the only other merges are of vertices that coincide within
    the noise (several edges' vertices at one voxel centre whose TSDF is ~0), after which
    the faces that lost a corner are dropped. The noise allowed is float32's resolution of
    the positions plus that of marching cubes' block-local coordinates. Lewiner's marching
    cubes also puts vertices inside some ambiguous cubes (two coordinates off an integer);
    those belong to one cube, hence one block, and are kept as they are.
    """
    if mesh.num_vertices == 0:
        return mesh
    v = mesh.vertices
    p = v.astype(np.float64) / voxel_size_m - 0.5
    r = np.round(p)
    dev = p - r
    tol = 1e-6 + 8.0 * np.spacing(np.abs(v)).max(axis=1).astype(np.float64) / voxel_size_m
    order = np.argsort(np.abs(dev), axis=1)
    rows = np.arange(p.shape[0])
    axis = order[:, 2]
    on_edge = np.abs(dev[rows, order[:, 1]]) <= tol
    frac = np.abs(dev[rows, axis]) > tol
    name = 2 * r.astype(np.int64)
    name[rows[frac], axis[frac]] += np.sign(dev[rows[frac], axis[frac]]).astype(np.int64)
    lo = name.min(0)
    ext = name.max(0) - lo + 1
    if float(np.prod(ext.astype(np.float64))) >= 2.0 ** 62:
        raise ValueError("mesh spans too large a range to weld")
    rel = name - lo
    key = (rel[:, 0] * ext[1] + rel[:, 1]) * ext[2] + rel[:, 2]
    # Vertices inside a cube: a key of their own each (negative, below every edge's).
    key = np.where(on_edge, key, -1 - rows)
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    faces = inv.reshape(-1)[mesh.faces]
    welded = Mesh(v[first], faces,
                  labels=None if mesh.labels is None else mesh.labels[first],
                  instances=None if mesh.instances is None else mesh.instances[first])
    keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & \
        (faces[:, 0] != faces[:, 2])
    return welded if bool(keep.all()) else welded.select_faces(keep)
