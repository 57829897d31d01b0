"""Rigid and similarity alignment of trajectories: Umeyama, ATE, scale and up errors."""

from __future__ import annotations

import numpy as np
import pytest

from eprecon.data.readers import z_up_from_axis
from eprecon.geometry.alignment import (
    align_sim3,
    align_sim3_poses,
    invert_pose,
    to_4x4,
    trajectory_error,
)
from eprecon.geometry.camera import look_at


def test_align_sim3_and_trajectory_error():
    rng = np.random.default_rng(0)
    truth = np.stack([look_at(rng.normal(size=3) * 2, [0.0, 0.0, 0.0]).numpy()
                      for _ in range(12)])
    assert trajectory_error(truth, truth)["ate_rmse_m"] < 1e-9
    # The same path at half scale, turned and moved: a similarity away.
    r = z_up_from_axis("+x")[:3, :3]
    est = truth.copy()
    est[:, :3, :3] = r @ truth[:, :3, :3]
    est[:, :3, 3] = 0.5 * truth[:, :3, 3] @ r.T + 3.0
    s, r2, _ = align_sim3(est[:, :3, 3], truth[:, :3, 3])
    assert abs(s - 2.0) < 1e-9 and np.allclose(r2, r.T)
    err = trajectory_error(est, truth)
    assert err["ate_rmse_m"] < 1e-9 and abs(err["scale_error"] - 1.0) < 1e-9
    # The estimate's +z is truth's -y: gravity is 90 deg off, whatever the alignment.
    assert abs(err["up_error_deg"] - 90.0) < 1e-6
    yaw = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    est[:, :3, :3] = yaw @ truth[:, :3, :3]
    est[:, :3, 3] = truth[:, :3, 3] @ yaw.T
    assert trajectory_error(est, truth)["up_error_deg"] < 1e-6


def test_invert_pose_and_to_4x4():
    pose = look_at([1.0, 2.0, 0.5], [0.0, 0.0, 0.0]).numpy().astype(np.float64)
    np.testing.assert_allclose(invert_pose(pose) @ pose, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_pose(pose), np.linalg.inv(pose), atol=1e-12)
    full = to_4x4(pose[:3])
    assert full.shape == (4, 4) and full.dtype == np.float64
    np.testing.assert_array_equal(full, pose)


def _rot(axis, deg):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, float)).as_matrix()


def test_align_sim3_poses_recovers_the_similarity_on_a_straight_path():
    rng = np.random.default_rng(0)
    n = 12
    src = np.tile(np.eye(4), (n, 1, 1))
    # Collinear centres (a straight walk): centres alone leave the roll about x free.
    src[:, :3, 3] = np.stack([np.linspace(0, 2, n), np.zeros(n), np.zeros(n)], 1)
    for i in range(n):
        src[i, :3, :3] = _rot(rng.normal(size=3), 20 * rng.random())
    s_true, r_true, t_true = 0.5, _rot([1, 0, 0], 70) @ _rot([0, 0, 1], 30), np.array(
        [1.0, -2.0, 0.5])
    dst = src.copy()
    dst[:, :3, :3] = r_true @ src[:, :3, :3]
    dst[:, :3, 3] = s_true * src[:, :3, 3] @ r_true.T + t_true
    s, r, t = align_sim3_poses(src, dst)
    assert s == pytest.approx(s_true, rel=1e-9)
    np.testing.assert_allclose(r, r_true, atol=1e-9)
    np.testing.assert_allclose(t, t_true, atol=1e-9)
    # One camera, or cameras that did not move: the rotation still, scale 1.
    s1, r1, t1 = align_sim3_poses(src[:1], dst[:1])
    np.testing.assert_allclose(r1, r_true, atol=1e-9)
    assert s1 == 1.0
    np.testing.assert_allclose(t1, dst[0, :3, 3] - r_true @ src[0, :3, 3], atol=1e-9)


def test_align_sim3_poses_bad_input():
    with pytest.raises(ValueError, match="pose stacks"):
        align_sim3_poses(np.zeros((3, 4, 4)), np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="pose stacks"):
        align_sim3_poses(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))
