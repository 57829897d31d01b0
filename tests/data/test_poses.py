"""Pose files (`load_poses`): every format, and bad files named with file and line."""

from __future__ import annotations

import numpy as np
import pytest

from eprecon.data.frames import DataError
from eprecon.data.readers.poses import load_poses, parse_matrix_lines
from tests.data import fixtures as fx

N = 6


def _poses(n: int = N) -> np.ndarray:
    return np.stack([fx.pose(i) for i in range(n)])


def _row(m: np.ndarray) -> str:
    return " ".join(f"{v:.12g}" for v in m.reshape(-1))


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


@pytest.mark.parametrize("header", [
    " ".join(f"r{i}{j}" for i in range(4) for j in range(4)),
    ",".join(f"m{k}" for k in range(16)),
])
def test_a_header_line_and_inline_comments_are_skipped(tmp_path, header):
    poses = _poses()
    rows = [_row(m) + ("  # keyframe" if i % 2 else "") for i, m in enumerate(poses)]
    p = _write(tmp_path, ["# exported by a tool", header, *rows])
    track = load_poses(p, N)
    assert track.format == "matrix-lines" and len(track) == N
    np.testing.assert_allclose(track.pose_for(3, 0.0), poses[3], atol=1e-9)
    # Only a first line may be names: the same line further down is an error on its line.
    p = _write(tmp_path, [_row(poses[0]), header, *[_row(m) for m in poses[1:]]])
    with pytest.raises(DataError, match=r"poses.txt:2: expected numbers"):
        load_poses(p, N)


def test_tum_trajectory_with_a_csv_header(tmp_path):
    root = fx.make_tum(tmp_path, n=10)
    gt = root / "groundtruth.txt"
    gt.write_text("timestamp,tx,ty,tz,qx,qy,qz,qw\n" + gt.read_text())
    stamps = np.loadtxt(root / "rgb.txt", usecols=0, comments="#")
    pose = load_poses(gt).pose_for(-1, float(stamps[3]))
    np.testing.assert_allclose(pose, fx.tum_matrix(float(stamps[3])), atol=1e-6)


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


def test_parse_matrix_lines_marks_non_finite_lines(tmp_path):
    p = tmp_path / "poses.txt"
    p.write_text("\n".join([_row(fx.pose(0)), " ".join(["nan"] * 16)]) + "\n")
    poses, ok = parse_matrix_lines(p)
    assert poses.shape == (2, 4, 4) and ok.tolist() == [True, False]
    np.testing.assert_allclose(poses[0], fx.pose(0), atol=1e-9)
    np.testing.assert_array_equal(poses[1], np.eye(4))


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
