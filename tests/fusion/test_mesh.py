"""The scene's mesh: block-wise incremental extraction equals one full extraction."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import eprecon.fusion.mesh as fusion_mesh
from eprecon.fusion import (
    MeshCache,
    SceneConfig,
    empty_mesh_cache,
    empty_scene,
    extract_scene_mesh,
    fuse,
    scene_blocks,
    scene_mesh,
    update_mesh,
)
from eprecon.geometry.mesh import Mesh, transfer_sparse_voxel_attributes
from eprecon.geometry.sparse import encode_coords
from tests.fusion import (
    CHAIR,
    FLOOR,
    TABLE,
    box_sdf,
    box_voxels,
    grid_at,
    plane_sdf,
    sdf_fragment,
    voxel_fragment,
)

FLOOR_Z = 0.305
CHAIR_BOX = ([0.50, 0.30, FLOOR_Z], [1.10, 0.62, 0.70])
TABLE_BOX = ([1.21, 0.70, FLOOR_Z], [1.53, 1.13, 0.79])


def fragments():
    floor = (plane_sdf(FLOOR_Z), FLOOR, 0)
    a = sdf_fragment(grid_at((0, 0, 0)), [floor, (box_sdf(*CHAIR_BOX), CHAIR, 1)], 0)
    b = sdf_fragment(grid_at((16, 8, 0)), [floor, (box_sdf(*CHAIR_BOX), CHAIR, 2),
                                           (box_sdf(*TABLE_BOX), TABLE, 1)], 1)
    return a, b


def assert_same_mesh(a: Mesh, b: Mesh, tol_m: float = 1e-6) -> None:
    """Same vertices (matched one to one within `tol_m`), same oriented triangles, same
    vertex labels and instances."""
    assert a.num_vertices == b.num_vertices and a.num_faces == b.num_faces
    if a.num_vertices == 0:
        return
    dist, match = cKDTree(b.vertices.astype(np.float64)).query(a.vertices.astype(np.float64))
    assert dist.max() < tol_m
    assert np.unique(match).size == a.num_vertices  # a bijection
    assert np.array_equal(a.labels, b.labels[match])
    assert np.array_equal(a.instances, b.instances[match])

    def canon(faces: np.ndarray) -> np.ndarray:
        # Rotate each triangle to start at its smallest index (keeps orientation), sort.
        roll = np.argmin(faces, axis=1)
        idx = (roll[:, None] + np.arange(3)[None]) % 3
        f = np.take_along_axis(faces, idx, axis=1)
        return f[np.lexsort(f.T[::-1])]

    assert np.array_equal(canon(match[a.faces]), canon(b.faces))
    assert a.area() == pytest.approx(b.area(), rel=1e-6)


def test_incremental_mesh_equals_full_extraction():
    a, b = fragments()
    s = empty_scene()
    cache = empty_mesh_cache(s.config)
    for fr in (a, b):
        s, d = fuse(s, fr)
        cache = update_mesh(cache, s, d.dirty_blocks)
        full = extract_scene_mesh(s)
        assert not full.is_empty
        assert_same_mesh(scene_mesh(cache), full)
    # Labels made it onto the surface: chair, table and floor vertices, two instances.
    m = scene_mesh(cache)
    assert set(np.unique(m.labels).tolist()) == {FLOOR, CHAIR, TABLE}
    assert set(np.unique(m.instances).tolist()) == {0, 1, 2}
    assert set(np.unique(m.instances[m.labels == FLOOR]).tolist()) == {0}
    assert m.normals is not None and m.normals.shape == m.vertices.shape
    # A cache built from scratch on the final scene is the same mesh too.
    fresh = update_mesh(empty_mesh_cache(s.config), s, scene_blocks(s))
    assert_same_mesh(scene_mesh(fresh), m)
    # The block-wise fallback of the full extraction agrees.
    assert_same_mesh(extract_scene_mesh(s, max_dense_voxels=1000), m)
    # The vertices' classes and instances follow the sparse transfer over the scene's voxels.
    full = extract_scene_mesh(s)
    lattice, coords = s.config.lattice(), s.coords()
    want_labels = transfer_sparse_voxel_attributes(full.vertices, lattice, coords, s.semantic)
    want_instances = transfer_sparse_voxel_attributes(full.vertices, lattice, coords,
                                                      s.instance, ignore=-1)
    assert np.array_equal(full.labels, want_labels.numpy())
    assert np.array_equal(full.instances, want_instances.numpy())


def test_unwelded_blocks_duplicate_seam_vertices_only():
    a, _ = fragments()
    s, _ = fuse(empty_scene(SceneConfig(block_voxels=8)), a)
    cache = update_mesh(empty_mesh_cache(s.config), s, scene_blocks(s))
    welded, raw = scene_mesh(cache), scene_mesh(cache, weld=False)
    assert raw.num_faces == welded.num_faces and raw.num_vertices > welded.num_vertices
    assert raw.area() == pytest.approx(welded.area(), rel=1e-9)
    # Every extra vertex lies on a block face (a multiple of 8 voxels: x / 0.32 m integer).
    p = raw.vertices.astype(np.float64) / 0.04 - 0.5
    on_face = (np.abs(p / 8 - np.round(p / 8)) < 1e-6).any(axis=1)
    assert raw.num_vertices - welded.num_vertices <= int(on_face.sum())
    assert_same_mesh(welded, extract_scene_mesh(s))


def test_only_dirty_blocks_are_re_extracted(monkeypatch):
    a, b = fragments()
    s, da = fuse(empty_scene(), a)
    cache = update_mesh(empty_mesh_cache(s.config), s, da.dirty_blocks)
    assert cache.extracted == da.dirty_blocks.shape[0]
    calls = []
    real = fusion_mesh.extract_mesh

    def counting(tsdf, observed, grid, *args, **kwargs):
        calls.append(grid.origin_m)
        return real(tsdf, observed, grid, *args, **kwargs)

    monkeypatch.setattr(fusion_mesh, "extract_mesh", counting)
    # A one-voxel change dirties at most 8 blocks; only those are looked at again.
    key = s.keys[s.num_voxels // 2 : s.num_voxels // 2 + 1]
    v = s.coords()[s.num_voxels // 2 : s.num_voxels // 2 + 1]
    s1, d1 = fuse(s, voxel_fragment(v, CHAIR, 0, [], tsdf=-0.3, index=1))
    assert torch.equal(d1.changed_keys, key)
    assert 1 <= d1.dirty_blocks.shape[0] <= 8
    c1 = update_mesh(cache, s1, d1.dirty_blocks)
    assert len(calls) <= d1.dirty_blocks.shape[0]
    assert c1.extracted == cache.extracted + d1.dirty_blocks.shape[0]
    dirty = set(encode_coords(d1.dirty_blocks).tolist())
    for k, mesh in c1.blocks.items():
        if k not in dirty:
            assert mesh is cache.blocks[k]  # untouched blocks are the same objects
    assert_same_mesh(scene_mesh(c1), extract_scene_mesh(s1))
    # The second fragment re-extracts its dirty blocks only.
    calls.clear()
    s2, d2 = fuse(s1, b)
    c2 = update_mesh(c1, s2, d2.dirty_blocks)
    assert 0 < len(calls) <= d2.dirty_blocks.shape[0] < len(scene_blocks(s2))
    assert_same_mesh(scene_mesh(c2), extract_scene_mesh(s2))
    # No dirty blocks: the same cache back.
    assert update_mesh(c2, s2, d2.dirty_blocks[:0]) is c2


def test_removed_surfaces_leave_the_mesh():
    a, _ = fragments()
    s, d = fuse(empty_scene(), a)
    cache = update_mesh(empty_mesh_cache(s.config), s, d.dirty_blocks)
    # A fragment that predicts the chair's voxels free (the chair was carried away).
    chair = s.coords()[s.semantic == CHAIR]
    n = chair.shape[0]
    s2, d2 = fuse(s, voxel_fragment(chair, 0, 0, [], tsdf=1.0, index=1,
                                    occupied=torch.zeros(n, dtype=torch.bool)))
    assert d2.removed_keys.numel() == n and len(s2.instances) == 0
    c2 = update_mesh(cache, s2, d2.dirty_blocks)
    m2 = scene_mesh(c2)
    assert len(c2.blocks) <= len(cache.blocks) and CHAIR not in set(m2.labels.tolist())
    assert_same_mesh(m2, extract_scene_mesh(s2))


def test_empty_scene_and_cache():
    s = empty_scene()
    assert extract_scene_mesh(s).is_empty
    cache = empty_mesh_cache(s.config)
    assert scene_mesh(cache).is_empty
    c = update_mesh(cache, s, torch.tensor([[0, 0, 0]]))
    assert c.blocks == {} and c.extracted == 1
    with pytest.raises(ValueError, match="disagree"):
        update_mesh(MeshCache(8, 0.04), s, torch.tensor([[0, 0, 0]]))
    # A flat slab of voxels with no sign change has no surface.
    s, d = fuse(s, voxel_fragment(box_voxels((0, 0, 0), (4, 4, 4)), CHAIR, 1, [CHAIR],
                                  tsdf=0.5))
    assert scene_mesh(update_mesh(cache, s, d.dirty_blocks)).is_empty
    assert extract_scene_mesh(s).is_empty


def test_incremental_mesh_matches_full_on_random_tsdf():
    # Noise exercises every marching cubes case, Lewiner's interior vertices included, at
    # many seams (8-voxel blocks). Welding may merge vertices that coincide within 1e-6 m
    # in the full mesh (a voxel with TSDF ~ 0): the surfaces agree within that.
    gen = torch.Generator().manual_seed(3)
    s = empty_scene(SceneConfig(block_voxels=8))
    cache = empty_mesh_cache(s.config)
    for step in range(2):
        c = box_voxels((4 * step, 0, 0), (4 * step + 18, 18, 18))
        t = torch.rand(c.shape[0], generator=gen) * 2 - 1
        occ = torch.rand(c.shape[0], generator=gen) < 0.97
        sem = torch.randint(0, 8, (c.shape[0],), generator=gen)
        s, d = fuse(s, voxel_fragment(c, sem, 0, [], tsdf=t, occupied=occ, index=step))
        cache = update_mesh(cache, s, d.dirty_blocks)
    inc, full = scene_mesh(cache), extract_scene_mesh(s)
    assert full.num_faces > 5000
    assert abs(inc.num_vertices - full.num_vertices) <= 2
    d_if, m_if = cKDTree(full.vertices).query(inc.vertices)
    d_fi, _ = cKDTree(inc.vertices).query(full.vertices)
    assert max(d_if.max(), d_fi.max()) < 1e-6
    assert inc.area() == pytest.approx(full.area(), rel=1e-6)
    assert np.mean(inc.labels == full.labels[m_if]) > 0.999
