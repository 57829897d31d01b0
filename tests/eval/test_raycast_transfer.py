"""Mesh depth rendering, nearest-vertex transfer, depth metrics and the benchmark export."""

import numpy as np
import pytest

from eprecon.eval.depth import DepthAccumulator, frame_depth_metrics
from eprecon.eval.raycast import MeshRaycaster, RaycastUnavailable
from eprecon.eval.scannet_export import write_scannet_submission
from eprecon.eval.transfer import nearest_vertex
from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.geometry.mesh import Mesh


def wall(z_up: bool = False, x: float = 2.0) -> Mesh:
    """A 4 m square in the plane x = `x`, facing -x."""
    v = np.array([[x, -2, -2], [x, 2, -2], [x, 2, 2], [x, -2, 2]], np.float32)
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))


def camera_looking_along_x() -> np.ndarray:
    return look_at(eye=[0.0, 0.0, 0.0], target=[1.0, 0.0, 0.0], up=[0.0, 0.0, 1.0]).numpy()


def _backend(name: str) -> str:
    if name == "trimesh":
        pytest.importorskip("rtree", reason="trimesh's ray test needs rtree")
    return name


@pytest.mark.parametrize("backend", ["embree", "trimesh"])
def test_render_depth_of_a_plane_is_its_distance(backend):
    backend = _backend(backend)
    k = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12)
    pose = camera_looking_along_x()
    depth = MeshRaycaster(wall(), backend=backend).render_depth(
        k.matrix().numpy(), pose, 12, 16)
    # z-depth (not ray length) of a fronto-parallel plane is constant.
    np.testing.assert_allclose(depth, 2.0, atol=1e-5)
    # Beyond max depth: no hit.
    far = MeshRaycaster(wall(x=5.0), backend=backend).render_depth(
        k.matrix().numpy(), pose, 12, 16, max_depth_m=3.0)
    assert (far == 0).all()


def test_render_empty_mesh_and_missing_backends(monkeypatch):
    k = Intrinsics(30.0, 30.0, 15.5, 11.5, 32, 24)
    assert (MeshRaycaster(Mesh.empty()).render_depth(k.matrix().numpy(), np.eye(4), 24, 32)
            == 0).all()
    for name in ("embreex", "embreex.rtcore_scene", "rtree"):
        monkeypatch.setitem(__import__("sys").modules, name, None)
    with pytest.raises(RaycastUnavailable, match="embreex"):
        MeshRaycaster(wall())


def test_backends_agree_on_a_box():
    _backend("trimesh")
    k = Intrinsics(30.0, 30.0, 15.5, 11.5, 32, 24)
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    box.apply_translation([2.0, 0.2, 0.1])
    mesh = Mesh(box.vertices.astype(np.float32), box.faces)
    pose = camera_looking_along_x()
    a = MeshRaycaster(mesh, "embree").render_depth(k.matrix().numpy(), pose, 24, 32)
    b = MeshRaycaster(mesh, "trimesh").render_depth(k.matrix().numpy(), pose, 24, 32)
    assert (a > 0).sum() > 100
    np.testing.assert_array_equal(a > 0, b > 0)
    np.testing.assert_allclose(a, b, atol=1e-4)
    assert np.allclose(a[a > 0], 1.5, atol=1e-4)  # the box's front face at x = 1.5


def test_nearest_vertex_breaks_ties_by_normal():
    # Two coincident vertices (a wall/floor crease), told apart by their normals.
    src = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0]], float)
    src_n = np.array([[0, 0, 1], [1, 0, 0], [0, 0, 1]], float)
    qry = np.array([[0, 0, 0], [0, 0, 0], [0.9, 0, 0]], float)
    qry_n = np.array([[1, 0, 0], [0, 0, 1], [0, 0, 1]], float)
    np.testing.assert_array_equal(nearest_vertex(src, qry, src_n, qry_n), [1, 0, 2])
    np.testing.assert_array_equal(nearest_vertex(src, qry), [0, 0, 2])
    with pytest.raises(ValueError):
        nearest_vertex(np.zeros((0, 3)), qry)


def test_depth_metrics_known_answer():
    gt = np.array([[2.0, 2.0], [4.0, 0.0]])
    pred = np.array([[2.0, 2.5], [0.0, 3.0]])  # one pixel missing, one gt-less
    m = frame_depth_metrics(pred, gt)
    assert m["abs_diff"] == pytest.approx(0.25)
    assert m["abs_rel"] == pytest.approx(0.125)
    assert m["sq_rel"] == pytest.approx(0.0625)
    assert m["rmse"] == pytest.approx(np.sqrt(0.125))
    assert m["delta_1_25"] == 0.5  # 2.5 / 2 = 1.25 is not < 1.25
    assert m["depth_complete"] == pytest.approx(2 / 3)
    acc = DepthAccumulator()
    acc.add(pred, gt)
    acc.add(np.zeros_like(gt), gt)  # rendered nothing: counts for completeness only
    acc.add(pred, np.zeros_like(gt))  # no ground truth: not counted
    r = acc.result()
    assert r["abs_diff"] == pytest.approx(0.25)
    assert r["depth_complete"] == pytest.approx(1 / 3)


def test_scannet_export_layout(tmp_path):
    sem = np.array([1, 5, 5, 7, 0])
    ins = np.array([0, 3, 3, 4, 9])
    info = {3: (5, 0.75), 4: (7, 0.5), 9: (1, 0.9)}  # 9 is a wall instance: not written
    # A mask left from an earlier run with more instances goes.
    (tmp_path / "instance" / "predicted_masks").mkdir(parents=True)
    (tmp_path / "instance" / "predicted_masks" / "scene0001_00_007.txt").write_text("1\n")
    write_scannet_submission(tmp_path, "scene0001_00", sem, ins, info)
    assert (tmp_path / "semantic" / "scene0001_00.txt").read_text().split() == \
        ["1", "5", "5", "7", "0"]
    lines = (tmp_path / "instance" / "scene0001_00.txt").read_text().splitlines()
    assert lines == ["predicted_masks/scene0001_00_000.txt 5 0.750000",
                     "predicted_masks/scene0001_00_001.txt 7 0.500000"]
    mask = (tmp_path / "instance" / "predicted_masks" / "scene0001_00_000.txt").read_text()
    assert mask.split() == ["0", "1", "1", "0", "0"]
    masks = sorted(p.name for p in (tmp_path / "instance" / "predicted_masks").iterdir())
    assert masks == ["scene0001_00_000.txt", "scene0001_00_001.txt"]
