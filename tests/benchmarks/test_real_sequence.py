"""`benchmarks/real_sequence.py`: its scoring on a hand-made mesh (the real sequence itself
is measured by running the script, not in tests)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from eprecon.eval.geometry import sample_surface
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.mesh import Mesh
from tests.benchmarks import load_benchmark


def _script():
    return load_benchmark("real_sequence")


def _floor_and_wall():
    """A 2 x 2 m floor at z = 0 (label floor) and a wall at x = 2 (label wall), 0.1 m grid."""
    g = np.linspace(0, 2, 21)
    a, b = np.meshgrid(g, g, indexing="ij")
    floor = np.stack([a.ravel(), b.ravel(), np.zeros(a.size)], 1)
    wall = np.stack([np.full(a.size, 2.0), a.ravel(), b.ravel() + 0.1], 1)
    idx = np.arange(21 * 21).reshape(21, 21)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    verts = np.concatenate([floor, wall]).astype(np.float32)
    labels = np.array([2] * len(floor) + [1] * len(wall), np.uint16)
    return Mesh(verts, np.concatenate([faces, faces + len(floor)]), labels=labels)


def test_floor_share_known_answer():
    real = _script()
    mesh = _floor_and_wall()
    assert real.floor_share(mesh) == 1.0
    labels = mesh.labels.copy()
    labels[: 21 * 21 // 2] = 5  # the first half of the floor's vertices called chair
    assert real.floor_share(mesh.replace(labels=labels)) == pytest.approx(221 / 441)
    assert np.isnan(real.floor_share(mesh.replace(vertices=mesh.vertices + 1)))


def test_score_mesh_against_its_own_surface():
    real = _script()
    mesh = _floor_and_wall()
    k = Intrinsics(80.0, 80.0, 79.5, 59.5, 160, 120)
    # A camera at (0.5, 1, 1.2) looking along +x, tilted down 30 deg, sees floor and wall.
    pitch = np.radians(30)
    fwd = np.array([np.cos(pitch), 0.0, -np.sin(pitch)])
    right = np.array([0.0, -1.0, 0.0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], 1)
    pose[:3, 3] = [0.5, 1.0, 1.2]
    frames = [SimpleNamespace(intrinsics=k, world_from_cam=pose)]
    gt = sample_surface(mesh, 0.02, seed=0)
    # Against the whole surface: what the camera saw is exact (precision 1), the rest of
    # the surface it did not see lowers recall.
    row = real.score_mesh(mesh, gt, frames)
    assert row["precision"] == 1.0 and 0.1 < row["recall"] < 1.0
    shifted = mesh.replace(vertices=mesh.vertices + np.float32([0.0, 0.0, 0.2]))
    assert real.score_mesh(shifted, gt, frames)["precision"] < row["precision"]


def test_reference_points_and_run_poses(tmp_path):
    from tests.data import fixtures as fx

    real = _script()
    scene = fx.make_scannet(tmp_path, n=3)
    poses = {i: fx.pose(i) for i in range(3)}
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "poses.txt").write_text(
        "".join(f"{i} " + " ".join(repr(float(v)) for v in m.reshape(16)) + "\n"
                for i, m in poses.items()))
    read = real.run_poses(tmp_path / "run")
    assert sorted(read) == [0, 1, 2]
    np.testing.assert_array_equal(read[1], poses[1])
    pts = real.reference_points(scene, read, stride_px=1, cell_m=0.02)
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) > 0
    # Every point is where some frame's depth put it: in front of that camera.
    cams = np.stack([p[:3, 3] for p in poses.values()])
    assert np.min(np.linalg.norm(pts[:, None] - cams[None], axis=2), axis=1).max() < 3.0
    # One point per 2 cm cell.
    cells = np.floor(pts / 0.02).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == len(pts)
