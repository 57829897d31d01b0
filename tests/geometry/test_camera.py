import math

import pytest
import torch

from eprecon.geometry.camera import (
    Intrinsics,
    backproject_depth,
    check_rigid,
    frustum_corners,
    image_rotation,
    invert_rigid,
    look_at,
    pixel_grid,
    project_points,
    stack_intrinsics,
    transform_points,
    unproject_pixels,
    uv_to_grid_sample,
)

K = Intrinsics(fx=500.0, fy=400.0, cx=320.0, cy=240.0, width=640, height=480)


def random_pose(gen: torch.Generator) -> torch.Tensor:
    q = torch.randn(4, generator=gen, dtype=torch.float64)
    q = q / q.norm()
    w, x, y, z = q
    r = torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)
    t = torch.eye(4, dtype=torch.float64)
    t[:3, :3] = r
    t[:3, 3] = torch.randn(3, generator=gen, dtype=torch.float64)
    return t


def test_intrinsics_validation():
    with pytest.raises(ValueError, match="focal"):
        Intrinsics(0.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError, match="size"):
        Intrinsics(1.0, 1.0, 0.0, 0.0, 0, 10)
    with pytest.raises(ValueError, match="finite"):
        Intrinsics(float("nan"), 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(ValueError, match="3x3"):
        Intrinsics.from_matrix(torch.eye(2), 10, 10)


def test_intrinsics_matrix_round_trip():
    k = K.matrix()
    assert k.shape == (3, 3)
    assert Intrinsics.from_matrix(k, 640, 480) == K
    four = torch.eye(4)
    four[:3, :3] = k
    assert Intrinsics.from_matrix(four, 640, 480) == K
    assert stack_intrinsics([K, K]).shape == (2, 3, 3)


def test_at_stride_keeps_image_edges():
    k4 = K.at_stride(4)
    assert (k4.width, k4.height) == (160, 120)
    assert k4.fx == pytest.approx(125.0)
    # The image's left edge u = -0.5 maps to the feature map's left edge.
    assert (-0.5 - K.cx) / K.fx == pytest.approx((-0.5 - k4.cx) / k4.fx)
    # A point seen at image pixel centre (4i + 1.5) lies at feature pixel centre i.
    u_img = 4 * 10 + 1.5
    x = (u_img - K.cx) / K.fx
    assert k4.fx * x + k4.cx == pytest.approx(10.0)
    assert K.at_stride(3).width == math.ceil(640 / 3)
    with pytest.raises(ValueError):
        K.at_stride(0)
    assert K.resized(320, 240) == K.at_stride(2)


def test_project_known_pixel():
    # Camera at (0, 0, 1) looking along world +x with +z up: camera x = -world y,
    # camera y = -world z. World point (3, -0.5, 1.4) is camera (0.5, -0.4, 3).
    pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0])
    p = torch.tensor([[3.0, -0.5, 1.4]], dtype=torch.float64)
    proj = project_points(p, pose, K.matrix(torch.float64), (480, 640))
    assert proj.uv.shape == (1, 1, 2)
    assert proj.uv[0, 0, 0].item() == pytest.approx(500 * 0.5 / 3 + 320)  # 403.333
    assert proj.uv[0, 0, 1].item() == pytest.approx(400 * -0.4 / 3 + 240)  # 186.667
    assert proj.depth[0, 0].item() == pytest.approx(3.0)
    assert bool(proj.valid[0, 0])


def test_project_masks():
    pose = torch.eye(4, dtype=torch.float64)
    pts = torch.tensor([
        [0.0, 0.0, 1.0],      # centre
        [0.0, 0.0, -1.0],     # behind
        [10.0, 0.0, 1.0],     # far right, outside
        [0.0, 0.0, 0.0],      # on the camera plane
        [(-0.5 - 320) / 500 * 2, 0.0, 2.0],  # exactly on the left edge: inside
        [(639.5 - 320) / 500 * 2, 0.0, 2.0],  # exactly on the right edge: outside
    ], dtype=torch.float64)
    proj = project_points(pts, pose, K.matrix(torch.float64), (480, 640))
    assert proj.in_front[0].tolist() == [True, False, True, False, True, True]
    assert proj.in_image[0].tolist() == [True, False, False, False, True, False]
    assert proj.valid[0].tolist() == [True, False, False, False, True, False]
    assert torch.isfinite(proj.uv).all()


def test_project_batched_over_views_and_bad_input():
    gen = torch.Generator().manual_seed(0)
    poses = torch.stack([random_pose(gen) for _ in range(5)])
    pts = torch.randn(100, 3, generator=gen, dtype=torch.float64)
    ks = stack_intrinsics([K] * 5, torch.float64)
    proj = project_points(pts, poses, ks, (480, 640))
    assert proj.uv.shape == (5, 100, 2) and proj.depth.shape == (5, 100)
    for v in range(5):
        single = project_points(pts, poses[v], ks[v], (480, 640))
        torch.testing.assert_close(single.uv[0], proj.uv[v])
    with pytest.raises(ValueError, match="points_world"):
        project_points(pts[:, :2], poses, ks, (480, 640))
    with pytest.raises(ValueError, match="intrinsics"):
        project_points(pts, poses, ks[:3], (480, 640))


def test_backproject_inverts_project():
    gen = torch.Generator().manual_seed(1)
    pose = random_pose(gen)
    depth = 1.0 + torch.rand(1, 48, 64, generator=gen, dtype=torch.float64) * 3
    depth[0, 0, 0] = 0.0
    depth[0, 1, 1] = float("nan")
    kk = Intrinsics(50.0, 40.0, 32.0, 24.0, 64, 48).matrix(torch.float64).unsqueeze(0)
    pts, valid = backproject_depth(depth, kk, pose.unsqueeze(0))
    assert pts.shape == (1, 48, 64, 3) and valid.shape == (1, 48, 64)
    assert not valid[0, 0, 0] and not valid[0, 1, 1] and valid.sum() == 48 * 64 - 2
    proj = project_points(pts[valid], pose, kk[0], (48, 64))
    grid = pixel_grid(48, 64, torch.float64)[valid[0]]
    torch.testing.assert_close(proj.uv[0], grid)
    torch.testing.assert_close(proj.depth[0], depth[valid])


def test_unproject_shapes():
    uv = torch.zeros(2, 7, 2)
    d = torch.ones(2, 7)
    assert unproject_pixels(uv, d, K.matrix()).shape == (2, 7, 3)
    with pytest.raises(ValueError):
        unproject_pixels(uv, torch.ones(2, 6), K.matrix())


def test_rigid_helpers():
    gen = torch.Generator().manual_seed(2)
    poses = torch.stack([random_pose(gen) for _ in range(4)])
    inv = invert_rigid(poses)
    torch.testing.assert_close(inv @ poses, torch.eye(4, dtype=torch.float64).expand(4, 4, 4))
    assert check_rigid(poses).all()
    bad = poses.clone()
    bad[0, 0, 0] = float("nan")
    bad[1, :3, :3] *= 2.0  # scaled, not a rotation
    bad[2, :3, 0] *= -1.0  # a reflection: det -1
    assert check_rigid(bad).tolist() == [False, False, False, True]
    pts = torch.randn(10, 3, dtype=torch.float64)
    back = transform_points(inv[0], transform_points(poses[0], pts))
    torch.testing.assert_close(back, pts)
    with pytest.raises(ValueError):
        invert_rigid(torch.eye(3))


def test_projection_gradients():
    pose = look_at([0.0, 0.0, 1.0], [1.0, 0.0, 1.0])
    k = K.matrix(torch.float64)
    pts = torch.tensor([[3.0, -0.5, 1.4], [2.0, 0.3, 0.9]], dtype=torch.float64,
                       requires_grad=True)

    def f(p):
        return project_points(p, pose, k, (480, 640)).uv

    assert torch.autograd.gradcheck(f, (pts,))


def test_grid_sample_coords_match_pixel_convention():
    img = torch.arange(12.0).reshape(1, 1, 3, 4)
    uv = pixel_grid(3, 4).reshape(1, 1, -1, 2)
    grid = uv_to_grid_sample(uv, (3, 4))
    out = torch.nn.functional.grid_sample(img, grid, align_corners=False)
    torch.testing.assert_close(out.reshape(-1), img.reshape(-1))


def test_frustum_corners_depths():
    pose = torch.eye(4, dtype=torch.float64).unsqueeze(0)
    c = frustum_corners(pose, K.matrix(torch.float64).unsqueeze(0), (480, 640), 3.0)
    assert c.shape == (1, 8, 3)
    assert torch.allclose(c[0, :4], torch.zeros(4, 3, dtype=torch.float64))
    assert torch.allclose(c[0, 4:, 2], torch.full((4,), 3.0, dtype=torch.float64))
    # The far top-left corner is the back-projection of the image corner (-0.5, -0.5).
    assert c[0, 4, 0].item() == pytest.approx((-0.5 - 320) / 500 * 3)


def test_look_at_rejects_degenerate():
    with pytest.raises(ValueError):
        look_at([0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError):
        look_at([0, 0, 0], [0, 0, 1])


@pytest.mark.parametrize("cw_deg", [0, 90, 180, 270])
def test_a_turned_image_sees_a_point_where_the_turned_camera_projects_it(cw_deg):
    import cv2
    import numpy as np

    k = Intrinsics(500.0, 480.0, 300.0, 250.0, 640, 480)
    world_from_cam = np.eye(4)
    world_from_cam[:3, 3] = (0.2, -0.1, 0.3)
    point = np.array([0.5, 0.4, 2.5])  # world, in front of the camera
    cam = np.linalg.inv(world_from_cam) @ np.r_[point, 1.0]
    u, v = k.fx * cam[0] / cam[2] + k.cx, k.fy * cam[1] / cam[2] + k.cy
    image = np.zeros((k.height, k.width), np.uint8)
    image[round(v), round(u)] = 255
    codes = {90: cv2.ROTATE_90_CLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_COUNTERCLOCKWISE}
    turned = cv2.rotate(image, codes[cw_deg]) if cw_deg else image
    kt = k.rotated(cw_deg)
    assert (kt.width, kt.height) == (turned.shape[1], turned.shape[0])
    r = np.eye(4)
    r[:3, :3] = image_rotation(cw_deg)
    camt = np.linalg.inv(world_from_cam @ r.T) @ np.r_[point, 1.0]
    ut, vt = kt.fx * camt[0] / camt[2] + kt.cx, kt.fy * camt[1] / camt[2] + kt.cy
    vv, uu = np.argwhere(turned == 255)[0]
    assert (round(ut), round(vt)) == (uu, vv)
    assert np.allclose(image_rotation(cw_deg) @ image_rotation(-cw_deg), np.eye(3))
    with pytest.raises(ValueError, match="multiple of 90"):
        k.rotated(45)
