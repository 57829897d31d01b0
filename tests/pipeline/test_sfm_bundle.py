"""The streaming SfM's local bundle adjustment (`pipeline.stages.sfm.bundle`)."""

import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from pipeline.stages.sfm.bundle import local_bundle_adjust  # noqa: E402

F_PX = 500.0


def _camera(f_px: float = F_PX):
    return pycolmap.Camera(model="PINHOLE", width=640, height=480,
                           params=[f_px, f_px, 320.0, 240.0])


def _rot_y(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def _scene(n_frames: int = 8, n_points: int = 400, seed: int = 0):
    """Cameras walking along x and turning a little, points 3-6 m in front; exact
    keypoints (COLMAP pixels)."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-2.5, -1.5, 3.0], [2.5, 1.5, 6.0], (n_points, 3))
    poses, frames = [], {}
    for i in range(n_frames):
        cfw = np.eye(4)
        cfw[:3, :3] = _rot_y(1.5 * i)
        cfw[:3, 3] = -cfw[:3, :3] @ np.array([0.06 * i, 0.01 * i, 0.0])
        x = xyz @ cfw[:3, :3].T + cfw[:3, 3]
        uv = x[:, :2] / x[:, 2:] * F_PX + [320.0, 240.0]
        poses.append(cfw)
        frames[i] = (cfw, uv, np.arange(n_points, dtype=np.int64))
    return xyz, poses, frames


def _perturbed(frames, xyz, variable, rng):
    out = {}
    for i, (cfw, uv, pid) in frames.items():
        if i in variable:
            cfw = cfw.copy()
            cfw[:3, :3] = _rot_y(rng.normal(0, 0.3)) @ cfw[:3, :3]
            cfw[:3, 3] += rng.normal(0, 0.02, 3)
        out[i] = (cfw, uv, pid)
    return out, xyz + rng.normal(0, 0.02, xyz.shape)


def test_fixed_frames_stay_and_the_variable_ones_return_to_the_truth():
    xyz, poses, frames = _scene()
    rng = np.random.default_rng(1)
    variable = {4, 5, 6, 7}
    noisy, noisy_xyz = _perturbed(frames, xyz, variable, rng)
    result = local_bundle_adjust(_camera(), noisy, {0, 1, 2, 3}, noisy_xyz)
    assert result is not None
    assert set(result.cam_from_world) == variable  # fixed frames are not returned
    for i in variable:
        before = np.linalg.norm(noisy[i][0][:3, 3] - poses[i][:3, 3])
        after = np.linalg.norm(result.cam_from_world[i][:3, 3] - poses[i][:3, 3])
        assert after < 1e-3 < before
    assert np.abs(result.xyz - xyz[result.point_ids]).max() < 1e-2
    assert result.final_px < 0.05 < result.initial_px
    assert not result.outliers


def test_a_wrong_observation_is_named_an_outlier():
    xyz, poses, frames = _scene()
    cfw, uv, pid = frames[6]
    uv = uv.copy()
    uv[17] += [40.0, -30.0]  # a track that slid onto another corner
    frames[6] = (cfw, uv, pid)
    result = local_bundle_adjust(_camera(), frames, {0, 1, 2, 3}, xyz.copy())
    assert result is not None
    assert 17 in result.outliers[6]
    assert sum(len(v) for v in result.outliers.values()) <= 3
    # The robust loss keeps the frame where it was.
    assert np.linalg.norm(result.cam_from_world[6][:3, 3] - poses[6][:3, 3]) < 5e-3


def test_too_few_fixed_frames_or_no_variable_frame_is_nothing_to_do():
    xyz, _, frames = _scene()
    assert local_bundle_adjust(_camera(), frames, {0}, xyz) is None
    assert local_bundle_adjust(_camera(), frames, set(frames), xyz) is None
    blind = {i: (c, uv, np.full_like(p, -1)) for i, (c, uv, p) in frames.items()}
    assert local_bundle_adjust(_camera(), blind, {0, 1}, xyz) is None


def test_an_adjustment_of_everything_fixes_its_own_gauge_and_the_focal_length():
    xyz, _, frames = _scene(n_frames=10)
    rng = np.random.default_rng(2)
    noisy, noisy_xyz = _perturbed(frames, xyz, set(range(2, 10)), rng)
    camera = _camera(F_PX * 1.04)
    result = local_bundle_adjust(camera, noisy, set(), noisy_xyz, min_constant=0,
                                 refine_focal=True, max_iterations=100)
    assert result is not None
    assert set(result.cam_from_world) == set(frames)
    assert abs(camera.params[0] / F_PX - 1) < 0.005
    assert result.final_px < 0.05


def test_the_caller_arrays_are_not_changed():
    xyz, _, frames = _scene()
    rng = np.random.default_rng(3)
    noisy, noisy_xyz = _perturbed(frames, xyz, {5, 6, 7}, rng)
    keep = noisy_xyz.copy()
    poses = {i: c.copy() for i, (c, _, _) in noisy.items()}
    local_bundle_adjust(_camera(), noisy, {0, 1, 2, 3, 4}, noisy_xyz)
    assert np.array_equal(noisy_xyz, keep)
    assert all(np.array_equal(noisy[i][0], poses[i]) for i in noisy)
