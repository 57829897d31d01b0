"""The readers on a real sequence: Augmented ICL-NUIM livingroom1 (211 frames, exact poses,
noise-free depth). Skipped where the shared data is absent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from eprecon.data.frames import Frame
from eprecon.data.readers import RedwoodReader, open_sequence, parse_log
from eprecon.geometry.camera import check_rigid

ICL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "icl_nuim_livingroom1"
STRIDE = 5

pytestmark = pytest.mark.skipif(not ICL.is_dir(), reason=f"{ICL} is absent")


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return list(open_sequence(ICL, stride=STRIDE))


def camera_points(frame: Frame, step: int = 4) -> np.ndarray:
    """(N, 3) camera-frame points of every `step`-th pixel with depth, metres."""
    k = frame.depth_intrinsics
    d = frame.depth_m[::step, ::step].astype(np.float64)
    v, u = np.mgrid[0: k.height: step, 0: k.width: step]
    ok = d > 0
    z = d[ok]
    return np.stack([(u[ok] - k.cx) / k.fx * z, (v[ok] - k.cy) / k.fy * z, z], axis=1)


def reprojection_errors(a: Frame, b: Frame) -> np.ndarray:
    """|depth of a's points seen from b - b's depth at their pixels|, metres, where both
    exist (nearest pixel)."""
    p = camera_points(a)
    b_from_a = np.linalg.inv(b.world_from_cam) @ a.world_from_cam
    q = p @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    k = b.depth_intrinsics
    z = q[:, 2]
    front = z > 0.1
    u = np.rint(k.fx * q[front, 0] / z[front] + k.cx).astype(int)
    v = np.rint(k.fy * q[front, 1] / z[front] + k.cy).astype(int)
    inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    seen = b.depth_m[v[inside], u[inside]].astype(np.float64)
    has = seen > 0
    return np.abs(z[front][inside][has] - seen[has])


def test_reads_every_frame_with_rigid_poses():
    reader = open_sequence(ICL, load_depth=False)
    assert isinstance(reader, RedwoodReader) and len(reader) == 211
    assert reader.up_axis == "+y"
    poses = reader.poses
    assert bool(check_rigid(torch.from_numpy(poses)).all())
    # The file's own matrices (not the reader's snapped copies) are proper rotations.
    _, raw = parse_log(reader.trajectory_path)
    np.testing.assert_allclose(np.linalg.det(raw[:, :3, :3]), 1.0, atol=1e-9)
    first = next(iter(reader))
    assert first.image.shape == (480, 640, 3) and first.intrinsics.fx == 525.0


@pytest.mark.parametrize("a, b", [(0, 1), (10, 12), (20, 23), (30, 34)])
def test_depth_reprojects_between_frames(frames, a, b):
    errors = reprojection_errors(frames[a], frames[b])
    assert errors.size > 2000
    median = float(np.median(errors))
    print(f"frames {a * STRIDE}->{b * STRIDE}: median |depth diff| = {median * 1000:.2f} mm "
          f"over {errors.size} points")
    assert median < 0.01


def test_z_up_puts_the_floor_below_upright_cameras(frames):
    reader = open_sequence(ICL, load_depth=False)
    r = reader.z_up_from_world
    poses = r @ reader.poses
    points = []
    for f in frames[::8]:
        p = camera_points(f)
        world = p @ f.world_from_cam[:3, :3].T + f.world_from_cam[:3, 3]
        points.append(world @ r[:3, :3].T)
    pts = np.concatenate(points)
    floor_z = np.percentile(pts[:, 2], 1.0)
    floor = pts[np.abs(pts[:, 2] - floor_z) < 0.03]
    assert len(floor) > 0.05 * len(pts)  # the lowest level is a large plane: the floor
    centred = floor - floor.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    assert abs(normal[2]) > 0.99
    heights = poses[:, 2, 3] - floor_z
    assert heights.min() > 0.2 and heights.max() < 2.0
    # Image up (camera -y) points up for every camera: nobody filmed upside down.
    assert (-poses[:, 2, 1]).min() > 0.5
