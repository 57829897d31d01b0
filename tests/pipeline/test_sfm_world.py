"""Where the SfM map sits in the world (`pipeline.stages.sfm.world`)."""

import cv2
import numpy as np
import pytest

from pipeline.stages.sfm.world import fix_world, window_similarity


def _look(center: np.ndarray, pitch_deg: float) -> np.ndarray:
    """world_from_cam (z up world, OpenCV camera) looking along +y, pitched down."""
    p = np.radians(pitch_deg)
    fwd = np.array([0.0, np.cos(p), -np.sin(p)])
    right = np.array([1.0, 0.0, 0.0])
    down = np.cross(fwd, right)
    out = np.eye(4)
    out[:3, :3] = np.stack([right, down, fwd], 1)
    out[:3, 3] = center
    return out


def _to_sfm(world_from_cam: np.ndarray, s: float, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses in an SfM frame: x_sfm = s R x_world + t."""
    out = world_from_cam.copy()
    out[:, :3, :3] = r @ world_from_cam[:, :3, :3]
    out[:, :3, 3] = s * world_from_cam[:, :3, 3] @ r.T + t
    return out


def _rot(axis, deg):
    return cv2.Rodrigues(np.radians(deg) * np.asarray(axis, float) /
                         np.linalg.norm(axis))[0]


def test_the_floor_gives_up_and_the_scale():
    rng = np.random.default_rng(2)
    floor = np.c_[rng.uniform(-3, 3, 800), rng.uniform(-3, 3, 800), rng.normal(0, 0.005, 800)]
    wall = np.c_[rng.uniform(-3, 3, 400), np.full(400, 3.0), rng.uniform(0, 2.5, 400)]
    # A camera that pans (its x axes span the horizontal plane, which fixes up).
    poses = np.stack([_look(np.array([0.2 * i - 1, -1.0, 1.6]), 10.0) for i in range(10)])
    for i, p in enumerate(poses):
        p[:3, :3] = _rot([0, 0, 1], 8.0 * i - 40) @ p[:3, :3]
    s, r, t = 2.0, _rot([0, 1, 1], 30), np.array([1.0, 2.0, 3.0])
    pts = s * np.concatenate([floor, wall]) @ r.T + t
    world = fix_world(pts, _to_sfm(poses, s, r, t), camera_height_m=1.6)
    assert world.scale == pytest.approx(1 / s, rel=0.02)
    assert "floor plane" in world.scale_from
    # Cameras back at their height above a z = 0 floor.
    c = world.scale * (_to_sfm(poses, s, r, t)[:, :3, 3] @ world.rotation.T) + world.shift
    assert np.allclose(c[:, 2], 1.6, atol=0.03)
    given = fix_world(pts, _to_sfm(poses, s, r, t), camera_height_m=1.6, user_scale=0.25)
    assert given.scale == 0.25 and given.scale_from == "--scale"


def test_a_window_that_disagrees_is_refused():
    poses = np.stack([_look(np.array([0.1 * i, 0.02 * i, 1.5]), 5.0) for i in range(10)])
    s, r, t = 1.7, _rot([0, 0, 1], 20), np.array([0.3, 0.0, 0.1])
    moved = _to_sfm(poses, s, r, t)
    got = window_similarity(moved, poses)
    assert got is not None
    assert got[0] == pytest.approx(1 / s, rel=1e-6)
    turned = moved.copy()
    # Half of the cameras turned by 8 deg against the other half: no similarity fits.
    turned[5:, :3, :3] = _rot([1, 0, 0], 8) @ turned[5:, :3, :3]
    assert window_similarity(turned, poses) is None
    assert window_similarity(np.repeat(poses[:1], 5, 0), np.repeat(poses[:1], 5, 0)) is None
