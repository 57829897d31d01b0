"""Keyframe rule and fragments: known answers."""

import math

import numpy as np
import pytest

from eprecon.data.keyframes import make_fragments, rotation_angle_deg, select_keyframes
from eprecon.data.synthetic.trajectory import keyframes as synthetic_keyframes


def _yaw(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _path(n: int, step_m: float = 0.0, step_deg: float = 0.0) -> np.ndarray:
    """(n, 4, 4) poses moving `step_m` along x and turning `step_deg` about z per frame."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(n):
        poses[i, :3, :3] = _yaw(i * step_deg)
        poses[i, 0, 3] = i * step_m
    return poses


def test_translation_steps_of_5cm_make_every_second_frame_a_keyframe():
    np.testing.assert_array_equal(select_keyframes(_path(21, step_m=0.05)), np.arange(0, 21, 2))


def test_rotation_steps_of_10deg_make_every_second_frame_a_keyframe():
    np.testing.assert_array_equal(select_keyframes(_path(13, step_deg=10.0)),
                                  np.arange(0, 13, 2))


def test_motion_is_measured_from_the_last_keyframe_not_the_last_frame():
    # 3 cm per frame: 9 cm after 3 frames (not yet), 12 cm after 4.
    np.testing.assert_array_equal(select_keyframes(_path(13, step_m=0.03)), [0, 4, 8, 12])


def test_or_and_rules_differ():
    walk = _path(5, step_m=0.2)  # walking straight ahead, never turning
    np.testing.assert_array_equal(select_keyframes(walk, rule="or"), np.arange(5))
    np.testing.assert_array_equal(select_keyframes(walk, rule="and"), [0])
    spin = _path(5, step_deg=20.0)  # turning on the spot
    np.testing.assert_array_equal(select_keyframes(spin, rule="and"), [0])
    both = _path(7, step_m=0.05, step_deg=10.0)
    np.testing.assert_array_equal(select_keyframes(both, rule="and"), [0, 2, 4, 6])
    # Translation reaches its threshold every 2 frames, rotation only every 3 (10 vs 25 deg).
    mixed = _path(7, step_m=0.05, step_deg=8.0)
    np.testing.assert_array_equal(select_keyframes(mixed, min_rotation_deg=20.0, rule="or"),
                                  [0, 2, 4, 6])
    np.testing.assert_array_equal(select_keyframes(mixed, min_rotation_deg=20.0, rule="and"),
                                  [0, 3, 6])


def test_first_frame_empty_input_and_bad_arguments():
    np.testing.assert_array_equal(select_keyframes(_path(4)), [0])  # a camera standing still
    out = select_keyframes(np.zeros((0, 4, 4)))
    assert out.shape == (0,) and out.dtype == np.int64
    with pytest.raises(ValueError, match="N, 4, 4"):
        select_keyframes(np.eye(4))
    with pytest.raises(ValueError, match="rule"):
        select_keyframes(_path(3), rule="xor")
    with pytest.raises(ValueError, match="min_translation_m"):
        select_keyframes(_path(3), min_translation_m=-1)
    bad = _path(3)
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        select_keyframes(bad)


def test_rotation_angle_is_accurate_for_small_and_large_angles():
    for deg in (1e-5, 0.5, 15.0, 90.0, 179.0):
        assert rotation_angle_deg(_yaw(deg)) == pytest.approx(deg, rel=1e-9, abs=1e-9)


def test_generator_uses_the_same_rule():
    rng = np.random.default_rng(0)
    poses = _path(60, step_m=0.02, step_deg=3.0)
    poses[:, :3, 3] += rng.normal(0, 0.01, (60, 3))
    np.testing.assert_array_equal(synthetic_keyframes(poses), select_keyframes(poses))


def test_fragments_sizes_order_and_tail():
    ids = np.arange(100, 121)  # 21 keyframes
    frags = make_fragments(ids, size=9, min_size=3)
    assert [len(f) for f in frags] == [9, 9, 3]  # a tail of 3 is kept
    np.testing.assert_array_equal(np.concatenate(frags), ids)  # in order, no overlap
    frags = make_fragments(ids[:20], size=9, min_size=3)
    assert [len(f) for f in frags] == [9, 9]  # a tail of 2 is dropped
    np.testing.assert_array_equal(np.concatenate(frags), ids[:18])
    assert [len(f) for f in make_fragments(ids[:18])] == [9, 9]
    assert make_fragments(ids[:2]) == []  # too few keyframes for any fragment
    assert [len(f) for f in make_fragments(ids[:5], size=9, min_size=1)] == [5]
    assert make_fragments(np.zeros(0, np.int64)) == []
    assert all(f.dtype == np.int64 for f in make_fragments(ids.astype(np.int32)))
    with pytest.raises(ValueError, match="min_size"):
        make_fragments(ids, size=3, min_size=4)
    with pytest.raises(ValueError, match="size"):
        make_fragments(ids, size=0)


def test_the_rule_is_idempotent_on_its_own_keyframes():
    # Datasets written as keyframes only (the generator's keyframes_only) keep every frame.
    rng = np.random.default_rng(3)
    poses = _path(80, step_m=0.02, step_deg=2.5)
    poses[:, :3, 3] += rng.normal(0, 0.01, (80, 3))
    for rule in ("or", "and"):
        kept = select_keyframes(poses, rule=rule)
        np.testing.assert_array_equal(select_keyframes(poses[kept], rule=rule),
                                      np.arange(len(kept)))
