"""PLY I/O: exact round trips, other readers, foreign files, atomic writes, clear errors."""

from __future__ import annotations

import os

import numpy as np
import plyfile
import pytest
import trimesh

from eprecon.geometry import ply as ply_module
from eprecon.geometry.mesh import Mesh
from eprecon.geometry.ply import PlyError, PlyNotFoundError, read_ply, write_ply


def _full_mesh(n: int = 50, seed: int = 0) -> Mesh:
    rng = np.random.default_rng(seed)
    vertices = (rng.standard_normal((n, 3)) * 3).astype(np.float32)
    vertices[0] = [1e-8, -123456.7, 3.4028235e38]  # awkward floats must survive exactly
    faces = rng.integers(0, n, size=(2 * n, 3))
    colors = rng.integers(0, 256, size=(n, 3))
    labels = rng.integers(0, 41, size=n)
    labels[:2] = [0, 65535]
    instances = rng.integers(-5, 1000, size=n)
    instances[:3] = [-(2 ** 31), 2 ** 31 - 1, -1]
    normals = rng.standard_normal((n, 3))
    return Mesh(vertices, faces, colors=colors, labels=labels, instances=instances,
                normals=normals)


def _assert_same(a: Mesh, b: Mesh) -> None:
    assert np.array_equal(a.vertices, b.vertices)
    assert np.array_equal(a.faces, b.faces)
    for name in ("colors", "labels", "instances", "normals"):
        va, vb = getattr(a, name), getattr(b, name)
        assert (va is None) == (vb is None), name
        if va is not None:
            assert va.dtype == vb.dtype and np.array_equal(va, vb), name


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip_exact(tmp_path, binary):
    mesh = _full_mesh()
    path = tmp_path / "mesh.ply"
    write_ply(path, mesh, binary=binary)
    back = read_ply(path)
    _assert_same(mesh, back)
    assert back.labels.dtype == np.uint16 and back.instances.dtype == np.int32
    assert back.colors.dtype == np.uint8 and back.faces.dtype == np.int64


@pytest.mark.parametrize("binary", [True, False])
def test_plyfile_reads_our_types(tmp_path, binary):
    mesh = _full_mesh()
    path = tmp_path / "mesh.ply"
    write_ply(str(path), mesh, binary=binary)
    data = plyfile.PlyData.read(str(path))
    assert data.text is (not binary)
    vertex = data["vertex"]
    types = {p.name: p.val_dtype.lstrip("<>=|") for p in vertex.properties}
    assert types == {"x": "f4", "y": "f4", "z": "f4", "nx": "f4", "ny": "f4", "nz": "f4",
                     "red": "u1", "green": "u1", "blue": "u1", "label": "u2", "instance": "i4"}
    assert np.array_equal(vertex["label"], mesh.labels)
    assert np.array_equal(vertex["instance"], mesh.instances)
    assert np.array_equal(vertex["x"], mesh.vertices[:, 0])
    face_prop = data["face"].properties[0]
    assert face_prop.name == "vertex_indices"
    assert face_prop.len_dtype.lstrip("<>=|") == "u1"
    assert face_prop.val_dtype.lstrip("<>=|") == "i4"
    faces = np.stack(data["face"]["vertex_indices"])
    assert np.array_equal(faces, mesh.faces)
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "property ushort label" in header and "property int instance" in header
    assert "property list uchar int vertex_indices" in header
    if binary:
        assert "binary_little_endian" in header


@pytest.mark.parametrize("binary", [True, False])
def test_trimesh_reads_the_same_geometry(tmp_path, binary):
    mesh = _full_mesh()
    mesh = mesh.replace(vertices=mesh.vertices.clip(-100, 100))
    path = tmp_path / "mesh.ply"
    write_ply(path, mesh, binary=binary)
    loaded = trimesh.load(path, process=False)
    assert np.array_equal(np.asarray(loaded.vertices, np.float32), mesh.vertices)
    assert np.array_equal(np.asarray(loaded.faces), mesh.faces)


def test_minimal_and_empty_meshes(tmp_path):
    plain = Mesh(np.eye(3, dtype=np.float32), np.array([[0, 1, 2]]))
    path = tmp_path / "plain.ply"
    write_ply(path, plain)
    back = read_ply(path)
    _assert_same(plain, back)
    assert back.colors is None and back.labels is None and back.instances is None
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "red" not in header and "label" not in header
    for binary in (True, False):
        write_ply(tmp_path / "empty.ply", Mesh.empty(), binary=binary)
        _assert_same(Mesh.empty(), read_ply(tmp_path / "empty.ply"))
    cloud = Mesh(np.ones((4, 3), np.float32), np.zeros((0, 3), np.int64), labels=np.arange(4))
    write_ply(tmp_path / "cloud.ply", cloud, binary=False)
    _assert_same(cloud, read_ply(tmp_path / "cloud.ply"))


def test_write_replaces_existing_and_keeps_mode(tmp_path):
    path = tmp_path / "m.ply"
    write_ply(path, _full_mesh(seed=1))
    assert (path.stat().st_mode & 0o777) == 0o644
    os.chmod(path, 0o600)
    write_ply(path, _full_mesh(seed=2))
    _assert_same(read_ply(path), _full_mesh(seed=2))
    assert (path.stat().st_mode & 0o777) == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]


@pytest.mark.parametrize("binary", [True, False])
def test_interrupted_write_leaves_old_file(tmp_path, monkeypatch, binary):
    path = tmp_path / "m.ply"
    write_ply(path, _full_mesh(seed=1))
    before = path.read_bytes()

    def partial_then_fail(stream, vertex, faces):
        stream.write(b"\x00" * 100)
        raise KeyboardInterrupt("simulated crash mid-write")

    name = "_write_binary_body" if binary else "_write_ascii_body"
    monkeypatch.setattr(ply_module, name, partial_then_fail)
    with pytest.raises(KeyboardInterrupt):
        write_ply(path, _full_mesh(seed=2), binary=binary)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.ply"]


def test_failed_rename_leaves_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "new.ply"

    def fail(*_args):
        raise OSError("disk full")

    monkeypatch.setattr(ply_module.os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_ply(path, _full_mesh())
    assert list(tmp_path.iterdir()) == []


def test_write_bad_input(tmp_path):
    with pytest.raises(ValueError, match="Mesh"):
        write_ply(tmp_path / "x.ply", np.zeros((3, 3)))
    with pytest.raises(FileNotFoundError):
        write_ply(tmp_path / "missing_dir" / "x.ply", _full_mesh())


# -- reading other files and bad ones -------------------------------------------------------

def test_missing_file(tmp_path):
    path = tmp_path / "nope.ply"
    with pytest.raises(PlyNotFoundError) as info:
        read_ply(path)
    assert isinstance(info.value, FileNotFoundError) and isinstance(info.value, ValueError)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("content", [
    b"",
    b"not a ply file at all\n",
    b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n1\n",
    b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
    b"property float z\nend_header\n1 2 banana\n",
    b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
    b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
    b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
    b"0 0 0\n3 0 1 2\n",
    b"ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\n"
    b"end_header\n",
])
def test_malformed_files(tmp_path, content):
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(PlyError) as info:
        read_ply(path)
    assert isinstance(info.value, ValueError)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_truncated_binary(tmp_path):
    path = tmp_path / "t.ply"
    write_ply(path, _full_mesh())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 7])
    with pytest.raises(PlyError, match=r"t\.ply"):
        read_ply(path)
    with pytest.raises(PlyError, match="directory"):
        read_ply(tmp_path)


def test_scannet_style_labels_ply(tmp_path):
    # As in ScanNet's *_vh_clean_2.labels.ply: rgba colours, ushort labels, no instances.
    vertex = np.array([(0.0, 0.0, 0.0, 10, 20, 30, 255, 1), (1.0, 0.0, 0.0, 40, 50, 60, 255, 5),
                       (0.0, 1.0, 0.0, 70, 80, 90, 255, 40)],
                      dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"),
                             ("green", "u1"), ("blue", "u1"), ("alpha", "u1"), ("label", "u2")])
    face = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    path = tmp_path / "scene0000_00_vh_clean_2.labels.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"),
                     plyfile.PlyElement.describe(face, "face")]).write(str(path))
    mesh = read_ply(path)
    assert mesh.colors.tolist() == [[10, 20, 30], [40, 50, 60], [70, 80, 90]]
    assert mesh.labels.dtype == np.uint16 and mesh.labels.tolist() == [1, 5, 40]
    assert mesh.instances is None and mesh.normals is None
    assert mesh.faces.tolist() == [[0, 1, 2]]


def test_plain_ascii_with_quads_and_other_names(tmp_path):
    text = (b"ply\nformat ascii 1.0\ncomment from another tool\nelement vertex 5\n"
            b"property double x\nproperty double y\nproperty double z\n"
            b"property int label\nelement face 2\nproperty list uchar uint vertex_index\n"
            b"end_header\n0 0 0 3\n1 0 0 3\n1 1 0 3\n0 1 0 3\n2 2 2 7\n"
            b"4 0 1 2 3\n3 1 2 4\n")
    path = tmp_path / "quads.ply"
    path.write_bytes(text)
    mesh = read_ply(path)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [1, 2, 4]]
    assert mesh.labels.tolist() == [3, 3, 3, 3, 7] and mesh.labels.dtype == np.uint16
    assert mesh.colors is None


def test_binary_polygons_and_no_faces(tmp_path):
    vertex = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)],
                      dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    face = np.empty(2, dtype=[("vertex_indices", "O")])
    face["vertex_indices"] = [np.array([0, 1, 2, 3], np.int32), np.array([0, 1, 2], np.int32)]
    path = tmp_path / "poly.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex"),
                     plyfile.PlyElement.describe(face, "face")]).write(str(path))
    assert read_ply(path).faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2]]
    path = tmp_path / "cloud.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(str(path))
    cloud = read_ply(path)
    assert cloud.num_vertices == 4 and cloud.num_faces == 0


def test_out_of_range_labels_rejected(tmp_path):
    vertex = np.array([(0, 0, 0, -3)], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"),
                                              ("label", "i4")])
    path = tmp_path / "neg.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=True).write(str(path))
    with pytest.raises(PlyError, match="label"):
        read_ply(path)
