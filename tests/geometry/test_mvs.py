"""Plane-sweep depth: source choice, bad input, shapes, known answers on a textured plane."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.mvs import (
    MvsConfig,
    PlaneSweep,
    decided_sources,
    grey,
    pick_sources,
    plane_sweep_depth,
    view_depth,
)

K = Intrinsics(72.0, 72.0, 39.5, 29.5, 80, 60)
CFG = MvsConfig(size=(60, 80), num_planes=48)


def _pose(x: float, yaw_deg: float = 0.0) -> np.ndarray:
    """world_from_cam: camera at (x, 0, 0) looking down +z, turned about its y axis."""
    t = math.radians(yaw_deg)
    p = np.eye(4)
    p[:3, :3] = [[math.cos(t), 0, math.sin(t)], [0, 1, 0], [-math.sin(t), 0, math.cos(t)]]
    p[0, 3] = x
    return p


def _texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    # A smooth, non-repeating pattern in plane coordinates (metres).
    return 0.5 + 0.2 * np.sin(23 * x + 3 * np.sin(11 * y)) + 0.2 * np.cos(17 * y + 5 * x * x)


def _render_plane(pose: np.ndarray, depth_m: float) -> np.ndarray:
    """(60, 80) grey image of the plane z = depth_m (world) seen by a camera at `pose`."""
    v, u = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1)
    d = rays @ pose[:3, :3].T
    s = (depth_m - pose[2, 3]) / d[..., 2]
    pts = pose[:3, 3] + d * s[..., None]
    return _texture(pts[..., 0], pts[..., 1]).astype(np.float32)


def _sweep(ref_pose, src_poses, depth_m=2.0, config=CFG):
    ref = torch.from_numpy(_render_plane(ref_pose, depth_m))
    src = torch.stack([torch.from_numpy(_render_plane(p, depth_m)) for p in src_poses])
    k = K.matrix(torch.float32)
    return plane_sweep_depth(ref, src, k, k.expand(len(src_poses), 3, 3),
                             torch.from_numpy(ref_pose),
                             torch.from_numpy(np.stack(src_poses)), config)


def test_known_plane_depth():
    depth, cost = _sweep(_pose(0.0), [_pose(-0.1), _pose(0.1)], depth_m=2.0)
    assert depth.shape == (60, 80) and depth.dtype == torch.float32
    assert cost.shape == (60, 80)
    inner = depth[8:-8, 8:-8]
    known = inner > 0
    assert known.float().mean() > 0.9
    rel = (inner[known] / 2.0 - 1.0).abs()
    assert float(rel.median()) < 0.02
    assert float((rel < 0.05).float().mean()) > 0.9


def test_known_depth_other_distance():
    depth, _ = _sweep(_pose(0.0), [_pose(-0.08), _pose(0.08)], depth_m=1.2)
    inner = depth[8:-8, 8:-8]
    assert float((inner[inner > 0] / 1.2 - 1.0).abs().median()) < 0.02


def test_no_overlap_gives_unknown():
    # A source looking the other way sees none of the reference's pixels.
    ref = torch.rand(60, 80)
    k = K.matrix(torch.float32)
    away = torch.from_numpy(_pose(0.1, yaw_deg=180.0))[None]
    depth, cost = plane_sweep_depth(ref, torch.rand(1, 60, 80), k, k[None],
                                    torch.from_numpy(_pose(0.0)), away, CFG)
    assert bool((depth == 0).all())
    assert bool((cost == 2.0).all())


def test_max_cost_rejects_noise():
    # Independent noise matches at no depth: most pixels are rejected.
    torch.manual_seed(0)
    k = K.matrix(torch.float32)
    depth, _ = plane_sweep_depth(torch.rand(60, 80), torch.rand(2, 60, 80), k,
                                 k.expand(2, 3, 3), torch.from_numpy(_pose(0.0)),
                                 torch.from_numpy(np.stack([_pose(-0.1), _pose(0.1)])),
                                 MvsConfig(size=(60, 80), max_cost=0.3))
    assert float((depth > 0).float().mean()) < 0.2


def test_bad_input():
    k = K.matrix(torch.float32)
    p = torch.eye(4)
    with pytest.raises(ValueError, match="ref must be"):
        plane_sweep_depth(torch.rand(1, 60, 80), torch.rand(1, 60, 80), k, k[None], p, p[None])
    with pytest.raises(ValueError, match="sources must be"):
        plane_sweep_depth(torch.rand(60, 80), torch.rand(1, 60, 70), k, k[None], p, p[None])
    with pytest.raises(ValueError, match="at least one source"):
        plane_sweep_depth(torch.rand(60, 80), torch.rand(0, 60, 80), k, k[:0], p, p[:0])
    with pytest.raises(ValueError, match="intrinsics"):
        plane_sweep_depth(torch.rand(60, 80), torch.rand(2, 60, 80), k, k[None], p, p[None])
    with pytest.raises(ValueError, match="poses"):
        plane_sweep_depth(torch.rand(60, 80), torch.rand(1, 60, 80), k, k[None], p, p)
    with pytest.raises(ValueError, match="min_depth_m"):
        MvsConfig(min_depth_m=2.0, max_depth_m=1.0)
    with pytest.raises(ValueError, match="size"):
        MvsConfig(size=(4, 80))
    with pytest.raises(ValueError, match="baseline"):
        MvsConfig(min_baseline_m=0.5, max_baseline_m=0.4)
    with pytest.raises(ValueError, match="must be"):
        grey(np.zeros((60, 80), np.uint8), (30, 40))


def test_pick_sources_by_baseline():
    poses = np.stack([_pose(0.03 * i) for i in range(20)])
    cfg = MvsConfig(min_baseline_m=0.05, target_baseline_m=0.05, max_baseline_m=0.2,
                    sources_per_side=2)
    # Frames 2 apart (0.06 m) and 3 apart qualify; 1 apart (0.03 m) is too short.
    assert pick_sources(poses, 10, cfg) == [7, 8, 12, 13]
    # At the start of the sequence only the later side exists.
    assert pick_sources(poses, 0, cfg) == [2, 3]
    # A limit on the search: nothing within one frame qualifies.
    assert pick_sources(poses, 10, MvsConfig(min_baseline_m=0.05, max_frame_gap=1)) == []
    with pytest.raises(ValueError, match="not a frame"):
        pick_sources(poses, 20, cfg)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        pick_sources(poses[:, :3], 0, cfg)


def test_pick_sources_stops_at_large_rotation():
    poses = np.stack([_pose(0.06 * i, yaw_deg=0.0 if i < 3 else 40.0) for i in range(6)])
    assert pick_sources(poses, 1, MvsConfig(min_baseline_m=0.04, max_rotation_deg=25.0)) == [0, 2]


def test_view_depth_of_a_sequence():
    poses = np.stack([_pose(0.05 * (i - 2)) for i in range(5)])
    images = []
    for p in poses:
        g = _render_plane(p, 2.0)
        images.append(np.repeat((g * 255).round().astype(np.uint8)[..., None], 3, -1))
    ks = [K] * 5
    got = view_depth(images, ks, poses, 2, CFG)
    assert got is not None
    depth, k = got
    assert depth.shape == CFG.size and (k.width, k.height) == (80, 60)
    inner = depth[8:-8, 8:-8]
    assert float(np.median(inner[inner > 0])) == pytest.approx(2.0, rel=0.03)
    # A lone frame has no neighbour: no depth.
    assert view_depth(images[:1], ks[:1], poses[:1], 0, CFG) is None


def test_pick_sources_prefers_the_target_baseline():
    poses = np.stack([_pose(0.03 * i) for i in range(20)])
    cfg = MvsConfig(min_baseline_m=0.05, target_baseline_m=0.1, max_baseline_m=0.3,
                    sources_per_side=2)
    # 6 and 9 cm are usable, 12 and 15 cm are preferred.
    assert pick_sources(poses, 10, cfg) == [5, 6, 14, 15]
    # A stream waits for the preferred ones while the sequence may still bring them:
    # until then the short ones are not decided (a 12 cm frame may displace them).
    assert decided_sources(poses[:15], 10, cfg) == ([5, 6, 14], True)
    assert decided_sources(poses[:13], 10, cfg) == ([5, 6], True)
    assert decided_sources(poses[:16], 10, cfg) == ([5, 6, 14, 15], False)
    # Where the long baselines run out (the camera turns away after frame 4), the
    # short ones stand in, the longest first.
    turned = np.stack([_pose(0.03 * i, yaw_deg=0.0 if i < 5 else 40.0) for i in range(8)])
    assert pick_sources(turned, 2, cfg) == [0, 4]
    with pytest.raises(ValueError, match="target_baseline_m"):
        MvsConfig(min_baseline_m=0.05, target_baseline_m=0.02)


def test_decided_sources_are_a_prefix_of_the_final_sources():
    rng = np.random.default_rng(3)
    steps = rng.uniform(0.0, 0.06, 40).cumsum()
    poses = np.stack([_pose(float(x), yaw_deg=float(2 * i % 50)) for i, x in enumerate(steps)])
    cfg = MvsConfig()
    for ref in range(0, 40, 3):
        final = pick_sources(poses, ref, cfg)
        for end in range(ref + 1, 41):
            got, pending = decided_sources(poses[:end], ref, cfg)
            assert got == final[:len(got)], (ref, end)
            if not pending:
                assert got == final, (ref, end)
                break


def test_sources_pending_until_the_later_side_is_decided():
    poses = np.stack([_pose(0.03 * i) for i in range(20)])
    cfg = MvsConfig(min_baseline_m=0.05, target_baseline_m=0.05, max_baseline_m=0.2,
                    sources_per_side=2)
    # Sources of 10 are 7, 8, 12, 13: with frames up to 12 only, 13 may still come.
    assert decided_sources(poses[:13], 10, cfg) == ([7, 8, 12], True)
    assert decided_sources(poses[:14], 10, cfg) == ([7, 8, 12, 13], False)
    assert pick_sources(poses[:14], 10, cfg) == pick_sources(poses, 10, cfg)
    # A frame beyond the baseline limit decides the side too.
    far = np.concatenate([poses[:12], [_pose(5.0)]])
    assert decided_sources(far, 10, cfg) == ([7, 8], False)
    assert pick_sources(far, 10, cfg) == [7, 8]


def test_planes_swept_in_chunks_equal_one_pass(monkeypatch):
    # The sweep takes a few planes at a time for speed; the depth and cost must be bit
    # for bit those of one pass over every plane, chunks of any size, a short last one.
    import eprecon.geometry.mvs as mvs

    pose_list = [_pose(0.06 * i, yaw_deg=2 * i) for i in (-1, 0, 1)]
    ref = torch.from_numpy(_render_plane(pose_list[1], 2.0))
    src = torch.stack([torch.from_numpy(_render_plane(pose_list[i], 2.0)) for i in (0, 2)])
    k = K.matrix(torch.float32)
    poses = torch.from_numpy(np.stack(pose_list))
    got = {}
    for chunk in (CFG.num_planes, 8, 5):
        monkeypatch.setattr(mvs, "_PLANE_CHUNK", chunk)
        got[chunk] = plane_sweep_depth(ref, src, k, k.expand(2, 3, 3), poses[1],
                                       poses[[0, 2]], CFG)
    for chunk in (8, 5):
        assert torch.equal(got[chunk][0], got[CFG.num_planes][0])
        assert torch.equal(got[chunk][1], got[CFG.num_planes][1])
    assert (got[8][0] > 0).float().mean() > 0.5


def test_plane_sweep_added_over_time_equals_one_call():
    torch.manual_seed(0)
    ref, src = torch.rand(60, 80), torch.rand(3, 60, 80)
    k = K.matrix(torch.float32)
    poses = torch.from_numpy(np.stack([_pose(0.05 * i, yaw_deg=i) for i in range(-1, 3)]))
    want = plane_sweep_depth(ref, src, k, k.expand(3, 3, 3), poses[1], poses[[0, 2, 3]], CFG)
    sweep = PlaneSweep(ref, k, poses[1], CFG)
    with pytest.raises(ValueError, match="at least one source"):
        sweep.result()
    for i, j in enumerate([0, 2, 3]):
        sweep.add(src[i], k, poses[j])
    got = sweep.result()
    assert sweep.sources == 3
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    with pytest.raises(ValueError, match="a source must be"):
        sweep.add(torch.rand(60, 70), k, poses[0])
