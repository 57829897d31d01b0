"""Meshes: the Mesh container, extraction from TSDFs, attribute transfer from voxels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from eprecon.geometry.mesh import (
    Mesh,
    extract_mesh,
    transfer_looked_up_attributes,
    transfer_sparse_voxel_attributes,
    transfer_voxel_attributes,
    vertex_normals,
)
from eprecon.geometry.volume import VoxelGrid


def _triangle() -> Mesh:
    return Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5]], np.float32),
                np.array([[0, 1, 2]]), labels=np.array([1, 2, 3, 4]),
                instances=np.array([-1, 0, 7, 9]))


def _sphere_sdf(grid: VoxelGrid, centre, radius: float) -> np.ndarray:
    """(X, Y, Z) float32 signed distance, positive outside."""
    c = grid.centers().numpy().reshape(*grid.dims, 3)
    return (np.linalg.norm(c - np.asarray(centre), axis=-1) - radius).astype(np.float32)


# -- Mesh ---------------------------------------------------------------------------------

def test_mesh_smoke_and_conversion():
    m = _triangle()
    assert m.vertices.dtype == np.float32 and m.faces.dtype == np.int64
    assert m.labels.dtype == np.uint16 and m.instances.dtype == np.int32
    assert m.num_vertices == 4 and m.num_faces == 1 and not m.is_empty
    assert m.area() == pytest.approx(0.5)
    assert np.allclose(m.face_normals(), [[0, 0, 1]])
    e = Mesh.empty()
    assert e.is_empty and e.num_vertices == 0 and e.area() == 0.0
    assert Mesh(np.zeros((2, 3)), np.array([])).faces.shape == (0, 3)
    t = Mesh(torch.zeros(3, 3), torch.tensor([[0, 1, 2]]))
    assert t.faces.dtype == np.int64


@pytest.mark.parametrize("kwargs, match", [
    ({"vertices": np.zeros((3, 2))}, "vertices"),
    ({"vertices": np.array([[0, 0, np.nan]] * 3)}, "finite"),
    ({"faces": np.array([[0, 1, 3]])}, "outside"),
    ({"faces": np.array([[0, -1, 2]])}, "outside"),
    ({"faces": np.array([[0.0, 1.0, 2.0]])}, "integer"),
    ({"faces": np.array([[0, 1]])}, "faces"),
    ({"labels": np.array([0, 1, 70000])}, "uint16"),
    ({"labels": np.array([0, -1, 2])}, "uint16"),
    ({"labels": np.array([0, 1])}, "labels"),
    ({"instances": np.array([0, 1, 2 ** 31])}, "int32"),
    ({"colors": np.array([[0, 0, 256]] * 3)}, "uint8"),
    ({"colors": np.zeros((3, 4), np.uint8)}, "colors"),
    ({"normals": np.zeros((3, 2))}, "normals"),
])
def test_mesh_bad_input(kwargs, match):
    args = {"vertices": np.zeros((3, 3)), "faces": np.array([[0, 1, 2]])}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Mesh(**args)


def test_select_faces_drops_unreferenced_vertices():
    m = Mesh(np.arange(15, dtype=np.float32).reshape(5, 3), np.array([[0, 1, 2], [2, 3, 4]]),
             colors=np.arange(15).reshape(5, 3), labels=np.arange(5),
             instances=np.arange(5) - 2)
    sub = m.select_faces(np.array([False, True]))
    assert sub.num_vertices == 3
    assert sub.faces.tolist() == [[0, 1, 2]]
    assert np.array_equal(sub.vertices, m.vertices[2:])
    assert sub.labels.tolist() == [2, 3, 4] and sub.instances.tolist() == [0, 1, 2]
    assert np.array_equal(sub.colors, m.colors[2:])
    assert sub.normals is None
    assert m.select_faces(np.zeros(2, bool)).num_vertices == 0
    with pytest.raises(ValueError, match="keep"):
        m.select_faces(np.zeros(3, bool))


def test_vertex_normals_known_answer():
    # Two triangles of the unit square in z = 0, plus a vertex no face uses.
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [3, 3, 3]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    n = vertex_normals(v, f)
    assert n.dtype == np.float32
    assert np.allclose(n[:4], [[0, 0, 1]] * 4) and np.allclose(n[4], 0)


# -- extract_mesh ---------------------------------------------------------------------------

def test_extract_sphere_known_answer_and_orientation():
    grid = VoxelGrid((-0.6, -0.5, 0.3), 0.04, (30, 26, 28))
    centre = np.array([0.0, 0.02, 0.85])
    sdf = _sphere_sdf(grid, centre, 0.37)
    mesh = extract_mesh(sdf, np.ones(grid.dims, bool), grid)
    assert mesh.vertices.dtype == np.float32 and mesh.faces.dtype == np.int64
    assert mesh.normals is not None and mesh.normals.shape == mesh.vertices.shape
    r = np.linalg.norm(mesh.vertices - centre, axis=1)
    # Linear interpolation of an exact distance field: error well under a millimetre.
    assert np.abs(r - 0.37).max() < 2e-3
    assert mesh.area() == pytest.approx(4 * np.pi * 0.37 ** 2, rel=0.02)
    out = mesh.vertices[mesh.faces].mean(1) - centre
    # Normals point toward positive values: here, out of the sphere.
    assert (np.einsum("ij,ij->i", mesh.face_normals(), out) > 0).all()
    assert (np.einsum("ij,ij->i", mesh.normals, mesh.vertices - centre) > 0).all()
    # Every vertex is used; the mesh is closed (each edge shared by two faces).
    assert np.unique(mesh.faces).size == mesh.num_vertices
    edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()
    # Flipping the sign flips the orientation: normals follow increasing values.
    inner = extract_mesh(-sdf, None, grid)
    out = inner.vertices[inner.faces].mean(1) - centre
    assert (np.einsum("ij,ij->i", inner.face_normals(), out) < 0).all()


def test_extract_plane_world_coordinates():
    # tsdf = x - 0.5 on a grid with an offset corner: the surface is exactly x = 0.5.
    grid = VoxelGrid((0.1, -0.2, 0.3), 0.05, (16, 6, 7))
    x = grid.centers().numpy().reshape(*grid.dims, 3)[..., 0]
    mesh = extract_mesh(torch.from_numpy(x - 0.5), torch.ones(grid.dims, dtype=torch.bool), grid)
    assert np.allclose(mesh.vertices[:, 0], 0.5, atol=1e-6)
    # It spans the voxel centres: y from -0.175 to 0.075, z from 0.325 to 0.625.
    assert np.allclose(mesh.vertices[:, 1:].min(0), [-0.175, 0.325], atol=1e-6)
    assert np.allclose(mesh.vertices[:, 1:].max(0), [0.075, 0.625], atol=1e-6)
    assert mesh.area() == pytest.approx(0.25 * 0.30, rel=1e-5)
    assert np.allclose(mesh.face_normals(), [1, 0, 0], atol=1e-6)
    # The level moves the surface.
    moved = extract_mesh(x - 0.5, None, grid, level=0.1)
    assert np.allclose(moved.vertices[:, 0], 0.6, atol=1e-6)


def test_unobserved_corners_drop_triangles():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (20, 10, 10))
    x = grid.centers().numpy().reshape(*grid.dims, 3)[..., 0]
    tsdf = np.clip((1.0 - x) / 0.3, -1, 1).astype(np.float32)  # surface at x = 1
    seen = np.ones(grid.dims, bool)
    seen[:, 5:, :] = False  # half of the wall (y > ~0.5) never observed
    tsdf[~seen] = np.nan  # garbage that must not matter
    mesh = extract_mesh(tsdf, seen, grid)
    assert mesh.num_faces > 0
    # Vertices only where all 8 corners of their cube are observed: y up to centre 4.
    assert mesh.vertices[:, 1].max() <= 0.45 + 1e-6
    assert np.allclose(mesh.vertices[:, 0], 1.0, atol=1e-6)
    assert np.unique(mesh.faces).size == mesh.num_vertices  # no unreferenced vertices
    # Same mesh whatever unobserved voxels hold.
    for fill in (-1.0, 1.0, 0.0):
        other = extract_mesh(np.where(seen, tsdf, fill), seen, grid)
        assert np.array_equal(other.vertices, mesh.vertices)
        assert np.array_equal(other.faces, mesh.faces)


def test_no_surface_behind_observed_band():
    # A wall at x = 1 seen from x < 1: the band behind it (x < 1.3) is observed at -1, the
    # rest unobserved. Filling unobserved with +1 would put a second wall at x ~ 1.3.
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (24, 8, 8))
    x = grid.centers().numpy().reshape(*grid.dims, 3)[..., 0]
    tsdf = np.clip((1.0 - x) / 0.3, -1, 1).astype(np.float32)
    seen = x < 1.3
    mesh = extract_mesh(np.where(seen, tsdf, 1.0), seen, grid)
    assert np.allclose(mesh.vertices[:, 0], 1.0, atol=1e-6)
    naive = extract_mesh(np.where(seen, tsdf, 1.0), None, grid)
    assert naive.vertices[:, 0].max() > 1.2  # what the drop prevents


def test_extract_empty_cases():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (6, 7, 8))
    ones = np.ones(grid.dims, np.float32)
    seen = np.ones(grid.dims, bool)
    assert extract_mesh(ones, seen, grid).is_empty
    assert extract_mesh(-ones, seen, grid).is_empty
    assert extract_mesh(ones, np.zeros(grid.dims, bool), grid).is_empty
    assert extract_mesh(np.full(grid.dims, np.nan, np.float32), seen, grid).is_empty
    flat = VoxelGrid((0.0, 0.0, 0.0), 0.1, (6, 1, 8))
    assert extract_mesh(np.zeros(flat.dims), None, flat).is_empty
    # A crossing, but every cube that holds it has an unobserved corner.
    x = np.arange(6)[:, None, None] * np.ones(grid.dims) - 2.5
    seen_checker = np.indices(grid.dims).sum(0) % 2 == 0
    empty = extract_mesh(x, seen_checker, grid)
    assert empty.is_empty and empty.num_vertices == 0


@pytest.mark.parametrize("args, match", [
    ((np.zeros((3, 3, 3)), None), "shape"),
    ((np.zeros((4, 4, 4), np.int32), None), "floating"),
    ((np.zeros((4, 4, 4)), np.ones((4, 4, 3), bool)), "observed"),
    ((np.zeros((4, 4, 4)), np.ones((4, 4, 4), np.uint8)), "bool"),
])
def test_extract_bad_input(args, match):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.1, (4, 4, 4))
    with pytest.raises(ValueError, match=match):
        extract_mesh(*args, grid)
    with pytest.raises(ValueError, match="level"):
        extract_mesh(np.zeros((4, 4, 4)), None, grid, level=float("nan"))


# -- attribute transfer -------------------------------------------------------------------

def _small_grid() -> VoxelGrid:
    # Voxel (i, j, k) is centred at ((i, j, k) + 0.5) * 0.1 metres.
    return VoxelGrid((0.0, 0.0, 0.0), 0.1, (3, 3, 3))


def test_transfer_nearest_known_answer():
    grid = _small_grid()
    labels = np.arange(1, 28, dtype=np.uint16).reshape(3, 3, 3)
    # Voxel centres at 0.05, 0.15, 0.25: a point at 0.06 is nearest centre 0.05 (index 0).
    verts = np.array([[0.06, 0.06, 0.06], [0.24, 0.16, 0.04], [0.149, 0.151, 0.26]], np.float32)
    got = transfer_voxel_attributes(verts, grid, labels)
    assert isinstance(got, np.ndarray) and got.dtype == np.uint16
    assert got.tolist() == [labels[0, 0, 0], labels[2, 1, 0], labels[1, 1, 2]]
    t = transfer_voxel_attributes(torch.from_numpy(verts), grid, torch.from_numpy(labels.astype(
        np.int32)))
    assert isinstance(t, torch.Tensor) and t.dtype == torch.int32
    assert t.tolist() == got.tolist()


def test_transfer_fallback_for_unlabelled_nearest():
    grid = _small_grid()
    labels = np.zeros((3, 3, 3), np.int64)
    # The vertex sits at index coordinates (0.4, 0.4, 0.4): nearest voxel (0, 0, 0),
    # unlabelled. Its 8 surrounding voxels are {0, 1}^3.
    v = np.array([[0.09, 0.09, 0.09]])
    assert transfer_voxel_attributes(v, grid, labels).tolist() == [0]  # nothing anywhere
    labels[1, 1, 1] = 5
    labels[1, 0, 0] = 7
    labels[0, 1, 0] = 7
    assert transfer_voxel_attributes(v, grid, labels).tolist() == [7]  # majority
    labels[0, 1, 0] = 0
    # Tie 5 vs 7 (one each): the nearer voxel wins; (1, 0, 0) is nearer than (1, 1, 1).
    assert transfer_voxel_attributes(v, grid, labels).tolist() == [7]
    # Equidistant tie (1, 0, 0) vs (0, 1, 0): the smaller value.
    labels[1, 1, 1] = 0
    labels[0, 1, 0] = 3
    assert transfer_voxel_attributes(v, grid, labels).tolist() == [3]
    # A labelled nearest voxel is kept even if outvoted around it.
    labels[0, 0, 0] = 9
    assert transfer_voxel_attributes(v, grid, labels).tolist() == [9]
    # Labels outside the 8 voxels do not count.
    labels[:] = 0
    labels[2, 2, 2] = 4
    assert transfer_voxel_attributes(v, grid, labels).tolist() == [0]
    # A custom ignore value.
    labels[:] = -1
    labels[1, 1, 1] = 2
    assert transfer_voxel_attributes(v, grid, labels, ignore=-1).tolist() == [2]


def test_transfer_outside_grid_is_ignore():
    grid = _small_grid()
    labels = np.full((3, 3, 3), 8)
    verts = np.array([[-0.5, 0.1, 0.1], [0.1, 0.1, 0.31], [0.1, 0.1, 0.299],
                      [0.1, 0.1, -0.04], [0.1, 0.1, 0.36]])
    # Centres lie at 0.05, 0.15, 0.25. Up to a voxel beyond the last centre, some of the 8
    # voxels around a point are in the grid (z = 0.31: index 2.6, nearest 3 is outside, the
    # 8 around it are 2 and 3); farther out none is (z = 0.36: 3 and 4).
    got = transfer_voxel_attributes(verts, grid, labels)
    assert got.tolist() == [0, 8, 8, 8, 0]


def test_sparse_equals_dense():
    rng = np.random.default_rng(0)
    grid = VoxelGrid((-0.3, 0.2, 0.0), 0.05, (9, 7, 8))
    dense = rng.integers(0, 4, size=grid.dims).astype(np.uint16)
    dense[rng.random(grid.dims) < 0.5] = 0
    lo = np.array(grid.origin_m)
    verts = lo + rng.random((500, 3)) * np.array(grid.extent_m)
    want = transfer_voxel_attributes(verts, grid, dense)
    coords = np.argwhere(dense != 0)
    perm = rng.permutation(len(coords))
    coords = coords[perm]
    values = dense[tuple(coords.T)]
    got = transfer_sparse_voxel_attributes(verts, grid, coords, values)
    assert got.dtype == np.uint16
    assert np.array_equal(got, want)
    assert (want == 0).any() and (want != 0).any()
    t = transfer_sparse_voxel_attributes(torch.from_numpy(verts), grid, torch.from_numpy(coords),
                                         torch.from_numpy(values.astype(np.int64)))
    assert isinstance(t, torch.Tensor) and t.tolist() == want.tolist()
    # Sparse voxels may lie outside the grid's box.
    far = transfer_sparse_voxel_attributes(np.array([[2.0, 2.0, 2.0]]), grid,
                                           np.array([[46, 36, 39]]), np.array([5]))
    assert far.tolist() == [5]
    empty = transfer_sparse_voxel_attributes(verts[:3], grid, np.zeros((0, 3), np.int64),
                                             np.zeros(0, np.int32))
    assert empty.tolist() == [0, 0, 0] and empty.dtype == np.int32
    # The same rule over voxels that a lookup function finds.
    table = {tuple(c): int(v) for c, v in zip(coords.tolist(), values.tolist())}

    def lookup(ijk):
        return torch.tensor([table.get(tuple(c), 0) for c in ijk.tolist()], dtype=torch.int64)

    looked = transfer_looked_up_attributes(verts, grid, lookup)
    assert looked.dtype == torch.int64 and looked.tolist() == want.tolist()


@pytest.mark.parametrize("call, match", [
    (lambda g: transfer_voxel_attributes(np.zeros((2, 3)), g, np.zeros((3, 3, 2), int)),
     "shape"),
    (lambda g: transfer_voxel_attributes(np.zeros((2, 3)), g, np.zeros((3, 3, 3))), "integer"),
    (lambda g: transfer_voxel_attributes(np.zeros((2, 2)), g, np.zeros((3, 3, 3), int)),
     "vertices_world"),
    (lambda g: transfer_voxel_attributes(np.zeros((2, 3), int), g, np.zeros((3, 3, 3), int)),
     "floating"),
    (lambda g: transfer_sparse_voxel_attributes(np.zeros((2, 3)), g, np.zeros((2, 2), int),
                                                np.zeros(2, int)), "coords"),
    (lambda g: transfer_sparse_voxel_attributes(np.zeros((2, 3)), g, np.zeros((2, 3), int),
                                                np.zeros(3, int)), "values"),
    (lambda g: transfer_sparse_voxel_attributes(np.zeros((2, 3)), g, np.zeros((2, 3), int),
                                                np.zeros(2, int)), "duplicates"),
    (lambda g: transfer_sparse_voxel_attributes(np.zeros((2, 3)), g, np.zeros((2, 3)),
                                                np.zeros(2, int)), "integer"),
])
def test_transfer_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call(_small_grid())


def test_transfer_on_extracted_mesh():
    # Labels by half-space on a sphere: vertices get the label of their side.
    grid = VoxelGrid((-0.5, -0.5, -0.5), 0.05, (20, 20, 20))
    mesh = extract_mesh(_sphere_sdf(grid, [0, 0, 0], 0.3), None, grid)
    x = grid.centers().numpy().reshape(*grid.dims, 3)[..., 0]
    labels = np.where(x < 0, 3, 12).astype(np.uint16)
    got = transfer_voxel_attributes(mesh.vertices, grid, labels)
    far = np.abs(mesh.vertices[:, 0]) > 0.03
    assert np.array_equal(got[far], np.where(mesh.vertices[far, 0] < 0, 3, 12))
    labelled = mesh.replace(labels=got)
    assert labelled.labels.dtype == np.uint16
