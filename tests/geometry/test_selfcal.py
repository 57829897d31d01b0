"""The focal length from photo-consistency: a known answer on a textured plane filmed by a
camera that moves and turns, the given focal length kept when right, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.geometry.mvs import MvsConfig
from eprecon.geometry.selfcal import FocalSearch, estimate_focal_scale, scaled_focal

K = Intrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)
CFG = MvsConfig()
ROOM_M = np.array([4.0, 3.5, 2.6])


def _render(pose: np.ndarray) -> np.ndarray:
    """(120, 160, 3) uint8 view from inside a textured box room [0, ROOM_M] (rays cast
    analytically to the walls, floor and ceiling)."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    d = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1) @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (ROOM_M - o) / d, np.where(d < 0, -o / d, np.inf))
    p = o + d * t.min(-1, keepdims=True)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    g = (0.5 + 0.15 * np.sin(9 * x + 4 * np.sin(5 * z)) + 0.15 * np.cos(8 * y + 3 * x * z)
         + 0.1 * np.sin(13 * z + 6 * np.cos(3 * y)))
    return np.repeat(np.clip(g * 255, 0, 255).round().astype(np.uint8)[..., None], 3, -1)


def _walk(n: int = 9):
    """A camera crossing the room and turning 4 deg a frame towards a corner: depth varies
    across each view, and the rotation makes a wrong focal length inconsistent."""
    poses = []
    for i in range(n):
        a = np.radians(20 + 4 * i)
        eye = np.array([1.0 + 0.06 * i, 1.0, 1.4])
        poses.append(look_at(eye, eye + np.array([np.cos(a), np.sin(a), -0.15])).numpy())
    poses = np.stack(poses)
    return [_render(p) for p in poses], poses


def test_a_wrong_focal_length_is_found_and_a_right_one_kept():
    images, poses = _walk()
    refs = [2, 4, 6]
    right = estimate_focal_scale(images, [K] * len(images), poses, refs, CFG)
    assert not right.used and right.scale == 1.0 and right.refs == (2, 4, 6)
    # Told a focal length 12 % too long, the search finds the true one within 2 %.
    wrong = estimate_focal_scale(images, [scaled_focal(K, 1.12)] * len(images), poses, refs,
                                 CFG)
    assert wrong.used and wrong.scale == pytest.approx(1 / 1.12, rel=0.02)
    assert wrong.cost_best < wrong.cost_given * 0.97
    tried = dict(wrong.tried)
    assert min(tried, key=tried.get) == pytest.approx(1 / 1.12, abs=0.02)
    # The coarse pass walks downhill (1, 0.95, 1.05, 0.90, 0.85) instead of trying all
    # nine coarse scales, and stops where the cost rises again; then four fine ones.
    coarse = sorted(x for x in tried if abs(x / 0.05 - round(x / 0.05)) < 1e-6)
    assert coarse == pytest.approx([0.85, 0.9, 0.95, 1.0, 1.05]) and len(tried) == 9
    assert tried[0.85] > tried[0.9] < tried[0.95] < tried[1.0]


def test_references_swept_at_once_give_the_same_estimate():
    import torch

    images, poses = _walk()
    ks = [scaled_focal(K, 1.12)] * len(images)
    threads = torch.get_num_threads()
    one = estimate_focal_scale(images, ks, poses, [2, 4, 6], CFG)
    two = estimate_focal_scale(images, ks, poses, [2, 4, 6], CFG, workers=2)
    assert two == one  # every cost tried, bit for bit
    assert torch.get_num_threads() == threads  # the workers' one thread stays theirs
    with pytest.raises(ValueError, match="workers"):
        estimate_focal_scale(images, ks, poses, [2], CFG, workers=0)


def test_nothing_to_compare_keeps_the_focal_length():
    images, poses = _walk()
    lone = estimate_focal_scale(images[:1], [K], poses[:1], [0], CFG)
    assert not lone.used and lone.scale == 1.0 and lone.refs == () and lone.tried == ()


def test_search_settings_are_checked():
    with pytest.raises(ValueError, match="fine_step"):
        FocalSearch(coarse_step=0.01, fine_step=0.02)
    with pytest.raises(ValueError, match="max_refs"):
        FocalSearch(max_refs=0)
    k = scaled_focal(K, 2.0)
    assert (k.fx, k.fy, k.cx, k.cy) == (2 * K.fx, 2 * K.fy, K.cx, K.cy)
