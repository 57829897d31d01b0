import numpy as np
import pytest
import torch

from eprecon.eval.geometry import (
    mesh_metrics,
    sample_surface,
    surface_metrics,
    voxel_downsample,
)
from eprecon.geometry.mesh import Mesh


def square(size_m: float = 2.0, z: float = 0.0, n: int = 4) -> Mesh:
    """A flat square of 2 n^2 triangles in the plane z."""
    t = np.linspace(0.0, size_m, n + 1)
    xx, yy = np.meshgrid(t, t, indexing="ij")
    verts = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1).astype(np.float32)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([a, c, d], -1).reshape(-1, 3)])
    return Mesh(verts, faces.astype(np.int64))


def test_sampling_density_and_bounds():
    pts = sample_surface(square(2.0), spacing_m=0.02)
    # A 2 m x 2 m square at 2 cm: about 100 x 100 occupied cells.
    assert 9000 < pts.shape[0] <= 101 * 101 + 1000
    assert np.allclose(pts[:, 2], 0.0)
    assert pts[:, :2].min() >= 0.0 and pts[:, :2].max() <= 2.0
    np.testing.assert_array_equal(sample_surface(square(), seed=3), sample_surface(square(),
                                                                                   seed=3))
    assert sample_surface(Mesh.empty()).shape == (0, 3)
    with pytest.raises(ValueError):
        sample_surface(square(), spacing_m=0.0)


def test_voxel_downsample_known_answer():
    pts = np.array([[0.001, 0.0, 0.0], [0.003, 0.0, 0.0], [0.05, 0.0, 0.0]])
    out = voxel_downsample(pts, 0.02)
    np.testing.assert_allclose(out, [[0.002, 0.0, 0.0], [0.05, 0.0, 0.0]])
    with pytest.raises(ValueError):
        voxel_downsample(np.zeros((3, 2)), 0.02)


def test_self_scores_perfectly():
    m = mesh_metrics(square(), square())
    assert m.fscore == pytest.approx(1.0) and m.precision == 1.0 and m.recall == 1.0
    assert m.acc_cm < 1.0 and m.comp_cm < 1.0


def test_shift_of_10cm_fails_at_5cm():
    m = mesh_metrics(square(z=0.1), square())
    assert m.precision < 0.01 and m.recall < 0.01
    assert m.acc_cm == pytest.approx(10.0, abs=0.5)


def test_partial_prediction_lowers_recall_only():
    m = mesh_metrics(square(1.0), square(2.0))
    assert m.precision == pytest.approx(1.0)
    assert m.recall == pytest.approx(0.25, abs=0.03)
    assert m.fscore == pytest.approx(2 * 0.25 / 1.25, abs=0.03)


def test_empty_inputs():
    m = surface_metrics(np.zeros((0, 3)), np.ones((3, 3)))
    assert m.fscore == 0.0 and m.acc_cm == float("inf")
    with pytest.raises(ValueError):
        surface_metrics(np.ones((3, 3)), np.zeros((0, 3)))


def test_visibility_known_answer():
    from eprecon.eval.geometry import visible_points
    from eprecon.geometry.camera import Intrinsics, look_at

    k = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48).matrix(torch.float64).numpy()
    pose = look_at([0.0, 0.0, 2.0], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0]).numpy()
    depth = np.full((1, 48, 64), 2.0)  # a floor at z = 0 seen from 2 m above
    pts = np.array([
        [0.0, 0.0, 0.0],    # on the floor: seen
        [0.3, -0.2, 0.02],  # 2 cm off the floor: within tolerance
        [0.0, 0.0, -0.5],   # under the floor: hidden
        [5.0, 0.0, 0.0],    # outside the image
        [0.0, 0.0, 1.0],    # in front of the measured surface: not on it
    ])
    seen = visible_points(pts, depth, k, pose[None], max_depth_m=3.0, tolerance_m=0.05)
    assert seen.tolist() == [True, True, False, False, False]
    assert not visible_points(pts[:1], depth, k, pose[None], max_depth_m=1.5)[0]
