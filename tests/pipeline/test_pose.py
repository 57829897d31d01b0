"""The pose stage: pose files of every format, bad files, given poses, floor fitting, and
incremental SfM on a generated video (trajectory and scale error)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eprecon.data.frames import DataError
from eprecon.data.readers import z_up_from_axis
from eprecon.geometry.camera import Intrinsics, look_at
from pipeline.graph import Graph
from pipeline.messages import FrameMsg
from pipeline.stages.capture import CaptureStage
from pipeline.stages.pose import (
    GivenPoseStage,
    IncrementalSfm,
    SfmPoseStage,
    align_sim3,
    fit_floor,
    load_poses,
    make_pose_stage,
    trajectory_error,
)
from tests.data import fixtures as fx

N = 6


def _poses(n: int = N) -> np.ndarray:
    return np.stack([fx.pose(i) for i in range(n)])


def _row(m: np.ndarray) -> str:
    return " ".join(f"{v:.12g}" for v in m.reshape(-1))


def _frame(i: int, pose=None, t: float | None = None) -> FrameMsg:
    k = Intrinsics(50.0, 50.0, 3.5, 2.5, 8, 6)
    return FrameMsg(i, i / 30.0 if t is None else t, np.zeros((6, 8, 3), np.uint8), k, pose,
                    f"frame {i}", i)


# --------------------------------------------------------------------------- formats


def test_matrix_lines(tmp_path):
    p = tmp_path / "poses.txt"
    poses = _poses()
    lines = ["# camera-to-world, one per line"] + [_row(m) for m in poses]
    lines[3] = " ".join(["-inf"] * 16)  # frame 2 untracked
    p.write_text("\n".join(lines) + "\n")
    track = load_poses(p, N)
    assert track.format == "matrix-lines" and len(track) == N
    np.testing.assert_allclose(track.pose_for(4, 0.0), poses[4], atol=1e-9)
    assert track.pose_for(2, 0.0) is None and track.pose_for(N, 0.0) is None


def test_scannet_pose_folder(tmp_path):
    folder = tmp_path / "pose"
    for i, m in enumerate(_poses()):
        fx.write_matrix(folder / f"{i}.txt", m)
    track = load_poses(folder, N)
    assert track.format == "scannet-folder"
    np.testing.assert_allclose(track.pose_for(5, 0.0), fx.pose(5), atol=1e-7)


def test_redwood_log(tmp_path):
    p = tmp_path / "traj.log"
    fx.write_log(p, list(_poses()))
    track = load_poses(p, N)
    assert track.format == "redwood-log"
    np.testing.assert_allclose(track.pose_for(3, 0.0), fx.pose(3), atol=1e-9)


def test_tum_trajectory_by_time(tmp_path):
    root = fx.make_tum(tmp_path, n=10)
    track = load_poses(root / "groundtruth.txt")
    assert track.format == "tum"
    stamps = np.loadtxt(root / "rgb.txt", usecols=0, comments="#")
    pose = track.pose_for(-1, float(stamps[3]))
    np.testing.assert_allclose(pose, fx.tum_matrix(float(stamps[3])), atol=1e-6)
    assert track.pose_for(-1, 1e12) is None


def test_colmap_model(tmp_path):
    import pycolmap

    model = tmp_path / "colmap" / "sparse" / "0"
    model.mkdir(parents=True)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 50.0, fx.W, fx.H)
    rec.add_camera_with_trivial_rig(cam)
    for i in range(N):
        image = pycolmap.Image(name=f"img{i}.png", camera_id=1, image_id=10 + i)
        rec.add_image_with_trivial_frame(image,
                                         pycolmap.Rigid3d(np.linalg.inv(fx.pose(i))[:3]))
    rec.write_text(str(model))
    track = load_poses(tmp_path / "colmap", N)
    assert track.format == "colmap" and not track.metric
    np.testing.assert_allclose(track.pose_for(4, 0.0), fx.pose(4), atol=1e-6)


def test_dataset_folder_as_pose_source(tmp_path):
    scene = fx.make_scannet(tmp_path, n=N)
    track = load_poses(scene, N)
    assert track.format == "dataset:scannet" and track.up_axis == "+z"
    np.testing.assert_allclose(track.pose_for(1, 0.0), fx.pose(1), atol=1e-7)


# --------------------------------------------------------------------------- bad files


def _write(tmp_path, lines: list[str]):
    p = tmp_path / "poses.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_short_line_names_its_line(tmp_path):
    rows = [_row(m) for m in _poses()]
    rows[2] = " ".join(rows[2].split()[:15])
    p = _write(tmp_path, ["# header", *rows])
    with pytest.raises(DataError, match=r"poses.txt:4: expected 16 numbers") as info:
        load_poses(p, N)
    assert info.value.line == 4


def test_non_rigid_matrix_names_its_line(tmp_path):
    poses = _poses()
    poses[3][:3, :3] *= 2.0
    p = _write(tmp_path, [_row(m) for m in poses])
    with pytest.raises(DataError, match=r"poses.txt:4: pose is not a rigid transform"):
        load_poses(p, N)


def test_not_a_number_names_its_line(tmp_path):
    rows = [_row(m) for m in _poses()]
    rows[1] = rows[1].replace(rows[1].split()[5], "abc", 1)
    p = _write(tmp_path, rows)
    with pytest.raises(DataError, match=r"poses.txt:2: expected numbers"):
        load_poses(p, N)


def test_count_mismatch(tmp_path):
    p = _write(tmp_path, [_row(m) for m in _poses()])
    with pytest.raises(DataError, match=r"6 poses but the input has 8 frames"):
        load_poses(p, 8)
    log = tmp_path / "t.log"
    fx.write_log(log, list(_poses(4)))
    with pytest.raises(DataError, match=r"4 poses but the input has 6 frames"):
        load_poses(log, N)


def test_unknown_layouts(tmp_path):
    p = _write(tmp_path, ["1 2 3 4", "5 6 7 8"])
    with pytest.raises(DataError, match="cannot tell the pose format"):
        load_poses(p)
    with pytest.raises(DataError, match="pose file is missing"):
        load_poses(tmp_path / "nope.txt")
    with pytest.raises(DataError, match="holds no poses"):
        load_poses(_write(tmp_path, ["# nothing"]))
    gap = tmp_path / "gap"
    for i in (0, 1, 3):
        fx.write_matrix(gap / f"{i}.txt", fx.pose(i))
    with pytest.raises(DataError, match="missing"):
        load_poses(gap)


# --------------------------------------------------------------------------- given poses


def test_given_poses_are_turned_up_and_scaled():
    up = z_up_from_axis("+y")
    stage = GivenPoseStage(None, up_from_world=up, scale=2.0, z_up=True,
                           up_from="source up axis +y")
    pose = fx.pose(3)
    out = stage.process(_frame(3, pose))[0]
    expected = pose.copy()
    expected[:3, 3] *= 2.0
    np.testing.assert_allclose(out.world_from_cam, up @ expected)
    assert stage.process(_frame(4, None))[0].world_from_cam is None
    s = stage.summary()
    assert s.posed == 1 and s.unposed == {"no pose in the dataset": 1} and s.scale == 2.0
    assert stage.z_up


def test_make_pose_stage_picks_file_then_dataset_then_sfm(tmp_path):
    scene = fx.make_scannet(tmp_path, n=N)
    cap = CaptureStage(scene)
    stage = make_pose_stage(cap)
    assert isinstance(stage, GivenPoseStage) and stage.summary().method == "dataset"
    assert stage.z_up
    # A pose file wins over the dataset's: here, the same poses shifted by 1 m in x.
    shifted = _poses()
    shifted[:, 0, 3] += 1.0
    p = _write(tmp_path, [_row(m) for m in shifted])
    stage = make_pose_stage(cap, poses=p)
    frames = Graph([cap, stage]).run().outputs
    np.testing.assert_allclose(frames[2].world_from_cam, shifted[2], atol=1e-7)
    assert "matrix-lines" in stage.summary().source
    assert not stage.z_up  # a bare pose file does not say where up is
    video = CaptureStage(fx.make_video(tmp_path / "v.avi", n=3))
    sfm = make_pose_stage(video)
    assert isinstance(sfm, SfmPoseStage) and sfm.sfm.refine_focal
    sfm.close()


# --------------------------------------------------------------------------- geometry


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


# --------------------------------------------------------------------------- SfM


@pytest.fixture(scope="module")
def generated_video(tmp_path_factory):
    """A generated 640x480 room walk (30 frames), its video and its true poses."""
    from eprecon.data.readers import open_sequence
    from eprecon.data.synthetic import generate_scene, get_preset

    # No mesh detail beyond what rendering needs: the test only reads video and poses.
    cfg = dataclasses.replace(get_preset("tiny"), mesh_max_edge_m=0.5)
    scene = generate_scene(tmp_path_factory.mktemp("sfm"), 0, frames=30, seed=0, preset=cfg)
    reader = open_sequence(scene, load_depth=False, load_labels=False)
    return scene / "video.mp4", reader.poses, reader.intrinsics


@pytest.mark.slow
def test_sfm_on_a_generated_video(generated_video, tmp_path):
    video, truth, k = generated_video
    cap = CaptureStage(video, intrinsics=k)
    height = float(np.median(truth[:, 2, 3]))  # the generator's floor is z = 0
    stage = SfmPoseStage(IncrementalSfm(camera_height_m=height, work_dir=tmp_path / "sfm"),
                         source=str(video))
    frames = Graph([cap, stage]).run(sync=True).outputs
    assert [f.index for f in frames] == list(range(len(truth)))
    posed = [f for f in frames if f.world_from_cam is not None]
    assert len(posed) >= 0.8 * len(truth)
    est = np.stack([f.world_from_cam for f in posed])
    err = trajectory_error(est, truth[[f.index for f in posed]])
    summary = stage.summary()
    print(f"\nSfM on a generated 640x480 video: {summary}\n  {err}")
    assert summary.method == "sfm" and "camera height" in summary.scale_from
    assert err["ate_rmse_m"] < 0.08
    assert err["scale_error"] < 0.2
    assert err["up_error_deg"] < 10.0
    # Metric, +z up: heights above the floor come out near the truth.
    assert abs(float(np.median(est[:, 2, 3])) - height) < 0.15
