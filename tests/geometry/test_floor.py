"""Gravity and the floor of a map: the cameras' up, sequential RANSAC planes, the floor
under a table."""

from __future__ import annotations

import numpy as np

from eprecon.data.readers import z_up_from_axis
from eprecon.geometry.camera import look_at
from eprecon.geometry.floor import camera_up_estimate, detect_planes, fit_floor


def test_camera_up_estimate_is_the_mean_image_up():
    # Level cameras looking around a room: image up (camera -y) is world +z.
    cams = np.stack([look_at([np.cos(a), np.sin(a), 1.5], [0.0, 0.0, 1.5]).numpy()
                     for a in np.linspace(0.0, 5.0, 8)])
    np.testing.assert_allclose(camera_up_estimate(cams), [0.0, 0.0, 1.0], atol=1e-6)


def test_detect_planes_finds_the_larger_plane_first():
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(0, 4, (400, 2)), np.zeros(400)]
    wall = np.c_[np.zeros(200), rng.uniform(0, 4, 200), rng.uniform(0, 2.5, 200)]
    planes = detect_planes(np.concatenate([floor, wall]), 0.01)
    assert len(planes) == 2
    (n0, d0, c0), (n1, d1, c1) = planes
    assert c0 >= 400 and 190 <= c1 <= 200  # points where the two meet go to the first
    # Each plane is refit to its inliers (a wall point by the floor tilts it a little).
    assert abs(abs(n0[2]) - 1.0) < 1e-6 and abs(d0) < 1e-3
    assert abs(abs(n1[0]) - 1.0) < 1e-6 and abs(d1) < 1e-3


def test_fit_floor_finds_gravity_and_the_floor_under_a_table():
    rng = np.random.default_rng(1)
    tilt = z_up_from_axis("+z")[:3, :3]
    # A room in a tilted, scaled SfM frame: floor z=0, walls x=0 / y=0, a table top at
    # 0.7 m with more points than the floor.
    floor = np.c_[rng.uniform(0, 4, (150, 2)), np.zeros(150)]
    table = np.c_[rng.uniform(1, 2, (400, 2)), np.full(400, 0.7)]
    wall_x = np.c_[np.zeros(300), rng.uniform(0, 4, 300), rng.uniform(0, 2.5, 300)]
    wall_y = np.c_[rng.uniform(0, 4, 300), np.zeros(300), rng.uniform(0, 2.5, 300)]
    pts = np.concatenate([floor, table, wall_x, wall_y]) + rng.normal(0, 0.003, (1150, 3))
    # Cameras 1.5 m up looking at the walls, slightly down, no roll.
    cams = np.stack([look_at([2 + np.cos(a), 2 + np.sin(a), 1.5], [0.5, 0.5, 1.0]).numpy()
                     for a in np.linspace(3.3, 4.6, 10)])
    angle = np.radians(20.0)
    rot = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)],
                    [0, np.sin(angle), np.cos(angle)]]) @ tilt
    scale = 0.37
    pts_sfm = scale * pts @ rot.T
    cams_sfm = cams.copy()
    cams_sfm[:, :3, :3] = rot @ cams[:, :3, :3]
    cams_sfm[:, :3, 3] = scale * cams[:, :3, 3] @ rot.T
    fit = fit_floor(pts_sfm, cams_sfm)
    true_up = rot @ np.array([0.0, 0.0, 1.0])
    assert np.degrees(np.arccos(fit.normal @ true_up)) < 1.0
    assert fit.found and fit.walls >= 2
    assert abs(fit.offset / scale) < 0.02  # the floor, not the table top


def test_level_camera_up_ignores_a_camera_that_keeps_looking_down():
    from eprecon.geometry.floor import level_camera_up

    # Cameras pitched 25 deg down at a counter, turning about +z: the mean image up tilts
    # with the pitch, the level estimate does not.
    cams = np.stack([look_at([np.cos(a), np.sin(a), 1.5],
                             [np.cos(a) + 0.9 * np.cos(a + 2), np.sin(a) + 0.9 * np.sin(a + 2),
                              1.5 - 0.9 * np.tan(np.radians(25))]).numpy()
                     for a in np.linspace(0.0, 1.5, 12)])
    mean_off = np.degrees(np.arccos(camera_up_estimate(cams)[2]))
    assert 20 < mean_off < 30
    level = level_camera_up(cams)
    np.testing.assert_allclose(level.up, [0.0, 0.0, 1.0], atol=1e-6)
    assert level.axis == "+z" and level.reliable and level.off_axis_deg < 1e-3
    # The same walk in a +y-up world.
    rot = np.linalg.inv(z_up_from_axis("+y"))
    level = level_camera_up(rot @ cams)
    assert level.axis == "+y" and level.reliable
    # Cameras that all face one way leave up free to turn about their x axis.
    slide = np.stack([look_at([0.1 * i, -2.0, 1.5], [0.1 * i, 0.0, 1.0]).numpy()
                      for i in range(6)])
    assert not level_camera_up(slide).reliable
    # A world tilted 30 deg: up is found, but no axis is named.
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    tilt = np.eye(4)
    tilt[:3, :3] = [[1, 0, 0], [0, c, -s], [0, s, c]]
    level = level_camera_up(tilt @ cams)
    assert level.axis is None and abs(level.off_axis_deg - 30) < 1e-3
