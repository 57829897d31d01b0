"""Sequence readers on tiny datasets written into tmp_path: one test group per format."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from eprecon.data.frames import DataError
from eprecon.data.readers import (
    ColmapReader,
    RedwoodReader,
    ScanNetReader,
    SevenScenesReader,
    TumReader,
    VideoReader,
    detect_format,
    open_sequence,
    parse_intrinsics,
    read_label_map,
    tum_camera,
    z_up_from_axis,
)
from eprecon.data.readers.common import natural_key, non_rigid_reason, validated_pose
from eprecon.data.readers.seven_scenes import seven_scenes_intrinsics
from eprecon.data.readers.tum import interpolate_poses, quat_to_matrix, slerp
from eprecon.geometry.camera import Intrinsics, check_rigid
from tests.data import fixtures as fx
from tests.data.fixtures import DH, DW, H, W


def assert_color(image: np.ndarray, i: int, atol: int = 4) -> None:
    assert image.dtype == np.uint8 and image.shape == (H, W, 3)
    mean = image.reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(mean, fx.frame_color(i), atol=atol)


def corrupt(path: Path, truncate: bool = False) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if truncate else b"not an image at all")


# =========================================================================== pure helpers


def test_natural_sort_orders_numbers_numerically():
    names = ["10.jpg", "9.jpg", "100.jpg", "2.jpg"]
    assert sorted(names, key=natural_key) == ["2.jpg", "9.jpg", "10.jpg", "100.jpg"]


@pytest.mark.parametrize("axis", ["+x", "-x", "+y", "-y", "+z", "-z"])
def test_z_up_from_axis_takes_the_axis_to_plus_z(axis):
    r = z_up_from_axis(axis)
    up = np.zeros(4)
    up["xyz".index(axis[1])] = 1.0 if axis[0] == "+" else -1.0
    np.testing.assert_allclose(r @ up, [0, 0, 1, 0], atol=1e-12)
    assert bool(check_rigid(torch.from_numpy(r)))
    np.testing.assert_array_equal(z_up_from_axis("unknown"), np.eye(4))


def test_quaternions_match_opencv_rodrigues_and_slerp_halves_the_angle():
    rng = np.random.default_rng(0)
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, math.pi)
        q = np.array([*(axis * math.sin(angle / 2)), math.cos(angle / 2)])
        expected, _ = cv2.Rodrigues(axis * angle)
        np.testing.assert_allclose(quat_to_matrix(q), expected, atol=1e-12)
    q0 = np.array([[0.0, 0.0, 0.0, 1.0]])
    q1 = np.array([[0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)]])  # 90 deg
    mid = slerp(q0, q1, np.array([0.5]))
    np.testing.assert_allclose(mid[0], [0, 0, math.sin(math.pi / 8), math.cos(math.pi / 8)])
    # -q1 is the same rotation: slerp must take the short way and give the same result.
    np.testing.assert_allclose(np.abs(slerp(q0, -q1, np.array([0.5]))), np.abs(mid))


def test_interpolate_poses_is_exact_for_uniform_motion_and_honours_tolerance():
    stamps = fx.T0 + np.arange(50) / 100.0
    pos, quat = fx.tum_motion(stamps)
    query = fx.T0 + np.array([0.013, 0.2, 0.4567, 0.495, 0.52, -0.03])
    poses, ok = interpolate_poses(stamps, pos, quat, query, 0.02)
    np.testing.assert_array_equal(ok, [True, True, True, True, False, False])
    # Epoch timestamps resolve ~2e-7 s, which bounds the agreement.
    for i in range(3):
        np.testing.assert_allclose(poses[i], fx.tum_matrix(query[i]), atol=1e-6)
    # Past the last stamp (0.49) but within tolerance: the last pose, not extrapolated.
    np.testing.assert_allclose(poses[3], fx.tum_matrix(fx.T0 + 0.49), atol=1e-6)


def test_non_rigid_poses_are_described():
    good = fx.pose(3)
    assert non_rigid_reason(good) is None
    mirror = good.copy()
    mirror[:3, 0] *= -1
    assert "determinant -1" in non_rigid_reason(mirror)
    scaled = good.copy()
    scaled[:3, :3] *= 1.1
    assert "not orthonormal" in non_rigid_reason(scaled)
    nan = good.copy()
    nan[1, 2] = np.nan
    assert "non-finite" in non_rigid_reason(nan)
    bottom = good.copy()
    bottom[3, 0] = 0.5
    assert "last row" in non_rigid_reason(bottom)
    with pytest.raises(DataError, match=r"^f\.txt:7: pose is not a rigid transform: .*refl"):
        validated_pose(mirror, "f.txt", 7)
    # Within tolerance: accepted and snapped to an exact rotation.
    noisy = good.copy()
    noisy[:3, :3] += 2e-4
    snapped = validated_pose(noisy, "f.txt", 1)
    np.testing.assert_allclose(snapped[:3, :3] @ snapped[:3, :3].T, np.eye(3), atol=1e-12)


def test_the_rigid_verdict_is_check_rigids_on_both_sides_of_its_tolerance():
    import torch

    from eprecon.geometry.camera import RIGID_ATOL, check_rigid

    good = fx.pose(3)
    rng = np.random.default_rng(0)
    for scale in (0.2, 0.9, 0.9995, 1.0005, 1.5, 4.0):  # in units of the tolerance
        for _ in range(20):
            m = good.copy()
            m[:3, :3] += rng.normal(0.0, 1.0, (3, 3)) * scale * RIGID_ATOL / 3.0
            m[3, :3] = rng.normal(0.0, 1.0, 3) * scale * RIGID_ATOL / 3.0
            want = bool(check_rigid(torch.from_numpy(m.copy())))
            assert (non_rigid_reason(m) is None) == want


def test_parse_intrinsics_accepts_strings_matrices_and_open3d_json(tmp_path):
    expected = Intrinsics(500.0, 510.0, 30.5, 20.5, W, H)
    assert parse_intrinsics("500,510,30.5,20.5", W, H) == expected
    assert parse_intrinsics([500, 510, 30.5, 20.5], W, H) == expected
    fx.write_matrix(tmp_path / "k3.txt", fx.k4(500, 510, 30.5, 20.5)[:3, :3])
    fx.write_matrix(tmp_path / "k4.txt", fx.k4(500, 510, 30.5, 20.5))
    assert parse_intrinsics(tmp_path / "k3.txt", W, H) == expected
    assert parse_intrinsics(str(tmp_path / "k4.txt"), W, H) == expected
    fx.write_open3d_json(tmp_path / "cam.json", 500, 510, 30.5, 20.5, W, H)
    assert parse_intrinsics(tmp_path / "cam.json", W, H) == expected
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(DataError, match=r"bad\.txt: intrinsics need 4 numbers"):
        parse_intrinsics(tmp_path / "bad.txt", W, H)
    with pytest.raises(DataError, match=r"fx,fy,cx,cy"):
        parse_intrinsics("five hundred", W, H)


def test_intrinsics_of_another_image_size_are_scaled_or_refused(tmp_path, caplog):
    # A 640 x 480 calibration (principal point at its centre) for 320 x 240 images.
    fx.write_matrix(tmp_path / "big.txt", fx.k4(520.0, 522.0, 319.5, 239.5)[:3, :3])
    with caplog.at_level("WARNING"):
        k = parse_intrinsics(tmp_path / "big.txt", 320, 240)
    assert "640x480" in caplog.text and "big.txt" in caplog.text
    assert k == Intrinsics(520.0, 522.0, 319.5, 239.5, 640, 480).resized(320, 240)
    assert (k.fx, k.cx) == pytest.approx((260.0, 159.5))
    # A 1280 x 720 one for 1920 x 1080 images: scaled up.
    k = parse_intrinsics("1000,1000,639.5,359.5", 1920, 1080)
    assert (k.width, k.fx, k.cx) == (1920, pytest.approx(1500.0), pytest.approx(959.5))
    # An off-centre principal point inside the image is kept as given.
    assert parse_intrinsics("500,500,400,240", 640, 480).cx == 400
    # Outside the image, and no scale explains it: one line.
    with pytest.raises(DataError, match=r"principal point \(900, 100\) is outside the "
                                        r"640x480 images"):
        parse_intrinsics("500,500,900,100", 640, 480)


# =========================================================================== ScanNet


def test_scannet_reads_frames_in_numeric_order_with_both_intrinsics(tmp_path):
    scene = fx.make_scannet(tmp_path, n=12)
    reader = open_sequence(scene)
    assert isinstance(reader, ScanNetReader) and len(reader) == 12
    assert reader.up_axis == "+z"
    np.testing.assert_array_equal(reader.z_up_from_world, np.eye(4))
    frames = list(reader)
    assert [f.extras["frame_id"] for f in frames] == list(range(12))  # 10 after 9, not 1
    assert [f.index for f in frames] == list(range(12))
    assert reader.intrinsics == Intrinsics(*fx.SCANNET_K, W, H)
    for f in frames:
        i = f.extras["frame_id"]
        assert_color(f.image, i)
        assert f.intrinsics == Intrinsics(*fx.SCANNET_K, W, H)
        assert f.depth_intrinsics == Intrinsics(*fx.SCANNET_DK, DW, DH)
        assert f.depth_m.dtype == np.float32 and f.depth_m.shape == (DH, DW)
        assert f.depth_m[0].max() == 0.0
        np.testing.assert_allclose(f.depth_m[1:], (1000 + 10 * i) / 1000.0)
        np.testing.assert_allclose(f.world_from_cam, fx.pose(i), atol=1e-8)
        assert f.timestamp_s == pytest.approx(i / 30.0)
        assert f.semantic is None and f.instance is None
    np.testing.assert_allclose(reader.timestamps, np.arange(12) / 30.0)
    s = reader.summary()
    assert (s.frames_listed, s.frames_read, s.frames_skipped) == (12, 12, 0)


def test_scannet_stride_and_max_frames(tmp_path):
    scene = fx.make_scannet(tmp_path, n=12)
    reader = ScanNetReader(scene, stride=3, load_depth=False)
    frames = list(reader)
    assert [f.extras["frame_id"] for f in frames] == [0, 3, 6, 9]
    assert [f.index for f in frames] == [0, 1, 2, 3]
    assert all(f.depth_m is None and f.depth_intrinsics is None for f in frames)
    reader = ScanNetReader(scene, stride=5, max_frames=2)
    assert len(reader) == 2
    assert [f.extras["frame_id"] for f in reader] == [0, 5]
    with pytest.raises(ValueError, match=r"stride"):
        ScanNetReader(scene, stride=0)


@pytest.mark.parametrize("layout", ["flat", "underscore"])
def test_scannet_single_folder_layouts(tmp_path, layout):
    scene = fx.make_scannet(tmp_path, n=11, layout=layout)
    assert detect_format(scene) == "scannet"
    frames = list(open_sequence(scene))
    assert [f.extras["frame_id"] for f in frames] == list(range(11))
    assert_color(frames[10].image, 10)
    np.testing.assert_allclose(frames[10].world_from_cam, fx.pose(10), atol=1e-8)


def test_scannet_flat_png_layout_is_not_mistaken_for_seven_scenes(tmp_path):
    # Same frame-XXXXXX.color.png names as 7-Scenes; ScanNet's intrinsics files tell them apart.
    scene = fx.make_scannet(tmp_path, n=3, layout="flat", color_ext="png")
    assert detect_format(scene) == "scannet"
    assert_color(next(iter(open_sequence(scene))).image, 0, atol=0)


def test_scannet_skips_untracked_poses_with_a_warning(tmp_path, caplog):
    scene = fx.make_scannet(tmp_path, n=6)
    (scene / "pose" / "2.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4) + "\n")
    (scene / "pose" / "4.txt").write_text("\n".join(["nan nan nan nan"] * 4) + "\n")
    with caplog.at_level(logging.WARNING):
        reader = ScanNetReader(scene)
    assert "pose/2.txt" in caplog.text
    assert [f.extras["frame_id"] for f in reader] == [0, 1, 3, 5]
    s = reader.summary()
    assert s.frames_read == 4 and s.frames_skipped == 2
    assert s.skipped == {"pose is -inf/nan (ScanNet: tracking lost)": 2}
    assert "2 skipped" in str(s)


def test_scannet_non_rigid_pose_names_file_and_line(tmp_path):
    scene = fx.make_scannet(tmp_path, n=4)
    bad = fx.pose(1)
    bad[:3, 1] *= -1  # a reflection
    (scene / "pose" / "1.txt").write_text("\n" + "\n".join(" ".join(map(str, r)) for r in bad))
    with pytest.raises(DataError) as err:
        ScanNetReader(scene)
    assert str(err.value).startswith(f"{scene / 'pose' / '1.txt'}:2: pose is not a rigid")
    assert "determinant" in str(err.value) and "\n" not in str(err.value)
    # Checked even when stride would leave the frame out: pose errors surface at open.
    with pytest.raises(DataError, match=r"1\.txt:2"):
        ScanNetReader(scene, stride=2)


def test_scannet_layout_errors_name_what_is_missing(tmp_path):
    scene = fx.make_scannet(tmp_path, n=5)
    (scene / "pose" / "3.txt").unlink()
    with pytest.raises(DataError, match=r"5 colour images but 4 pose files"):
        ScanNetReader(scene)
    scene = fx.make_scannet(tmp_path / "b", n=3)
    (scene / "intrinsic" / "intrinsic_color.txt").unlink()
    with pytest.raises(DataError, match=r"intrinsic_color\.txt"):
        ScanNetReader(scene)
    scene = fx.make_scannet(tmp_path / "c", n=3)
    for p in (scene / "depth").iterdir():
        p.unlink()
    with pytest.raises(DataError, match=r"no depth images.*load_depth=False"):
        ScanNetReader(scene)
    assert len(list(ScanNetReader(scene, load_depth=False))) == 3
    (scene / "pose" / "1.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(DataError, match=r"1\.txt:1: expected 4 lines of 4 numbers"):
        ScanNetReader(scene, load_depth=False)
    with pytest.raises(DataError, match=r"does not exist"):
        ScanNetReader(tmp_path / "nope")


@pytest.mark.parametrize("truncate", [False, True])
def test_scannet_corrupt_images_are_skipped_and_counted(tmp_path, caplog, truncate):
    scene = fx.make_scannet(tmp_path, n=6)
    corrupt(scene / "color" / "2.jpg", truncate)
    corrupt(scene / "depth" / "4.png", truncate)
    reader = ScanNetReader(scene)
    assert len(reader) == 6  # unreadable images are only found while iterating
    with caplog.at_level(logging.WARNING):
        ids = [f.extras["frame_id"] for f in reader]
    assert ids == [0, 1, 3, 5]
    assert "2.jpg" in caplog.text
    assert reader.summary().skipped == {"unreadable colour image": 1,
                                        "unreadable depth image": 1}
    # max_frames counts frames yielded: a bad one is replaced by the next good one.
    assert [f.extras["frame_id"] for f in ScanNetReader(scene, max_frames=3)] == [0, 1, 3]


def test_scannet_labels_are_mapped_to_nyu40_at_depth_resolution(tmp_path):
    scene = fx.make_scannet(tmp_path, n=3, labels=True)
    reader = ScanNetReader(scene)
    assert reader.label_map is not None and reader.label_map.nyu40_of("chair") == 5
    for f in reader:
        i = f.extras["frame_id"]
        assert f.semantic.dtype == np.uint16 and f.semantic.shape == (DH, DW)
        assert f.semantic[0, 0] == 0  # id 999 is not in the table
        assert f.semantic[5, 0] == 5 and f.semantic[5, DW - 1] == 1
        assert f.instance.dtype == np.int32 and f.instance.shape == (DH, DW)
        assert f.instance[3, 0] == i + 1 and f.instance[3, DW - 1] == 0
    passthrough = next(iter(ScanNetReader(scene, semantic_ids="nyu40")))
    assert passthrough.semantic[5, 0] == 2
    assert next(iter(ScanNetReader(scene, load_labels=False))).semantic is None


def test_scannet_label_table(tmp_path):
    path = tmp_path / "labels.tsv"
    path.write_text("\n".join([fx.TSV_HEADER, *fx.TSV_ROWS]) + "\n")
    table = read_label_map(path)
    assert table.raw_to_nyu40 == {"wall": 1, "chair": 5, "tv": 25}
    assert table.id_to_nyu40 == {1: 1, 2: 5, 22: 25}
    assert table.nyu40_names[25] == "television"
    assert table.nyu40_of("unicorn") == 0
    lut = table.id_lut()
    assert lut.shape == (65536,) and lut[22] == 25 and lut[3] == 0
    path.write_text("\n".join([fx.TSV_HEADER, fx.TSV_ROWS[0], "x\tlamp\tlamp\t1\t35"]) + "\n")
    with pytest.raises(DataError, match=r"labels.tsv:3: id columns must be integers"):
        read_label_map(path)
    path.write_text("id\tname\n1\twall\n")
    with pytest.raises(DataError, match=r"labels.tsv:1: .*raw_category"):
        read_label_map(path)


# =========================================================================== Redwood


def test_redwood_reads_log_and_column_major_camera_json(tmp_path):
    seq = fx.make_redwood(tmp_path, n=6)
    reader = open_sequence(seq)
    assert isinstance(reader, RedwoodReader) and len(reader) == 6
    assert reader.up_axis == "+y"
    # The json's matrix is column-major: transposing it would swap fy and cx.
    assert reader.intrinsics == Intrinsics(*fx.REDWOOD_K, W, H)
    for f in reader:
        i = f.extras["frame_id"]
        assert_color(f.image, i)
        np.testing.assert_allclose(f.world_from_cam, fx.pose(i), atol=1e-10)
        np.testing.assert_allclose(f.depth_m[1:], (1000 + 10 * i) / 1000.0)
    assert [f.extras["frame_id"] for f in RedwoodReader(seq, stride=2, max_frames=2)] == [0, 2]


def test_redwood_defaults_to_primesense_intrinsics(tmp_path, caplog):
    seq = fx.make_redwood(tmp_path, n=2, camera_json=False)
    with caplog.at_level(logging.WARNING):
        reader = RedwoodReader(seq)
    assert "PrimeSense" in caplog.text
    assert reader.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480).resized(W, H)
    given = RedwoodReader(seq, intrinsics="40,41,31.5,23.5")
    assert given.intrinsics == Intrinsics(40, 41, 31.5, 23.5, W, H)


def test_redwood_bad_matrix_names_the_line_where_it_starts(tmp_path):
    seq = fx.make_redwood(tmp_path, n=4)
    log = seq / "traj.log"
    lines = log.read_text().splitlines()
    lines[11] = "0.5 0 0 0"  # block 2 (lines 11-15) has its matrix from line 12
    log.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as err:
        RedwoodReader(seq)
    assert str(err.value).startswith(f"{log}:12: pose is not a rigid transform")


def test_redwood_pose_count_mismatch_and_missing_parts(tmp_path):
    seq = fx.make_redwood(tmp_path, n=4)
    fx.write_log(seq / "traj.log", [fx.pose(i) for i in range(3)])
    with pytest.raises(DataError, match=r"traj\.log: 3 poses but 4 colour images"):
        RedwoodReader(seq)
    (seq / "traj.log").write_text("0 0 1\n1 0 0 0\n")
    with pytest.raises(DataError, match=r"traj\.log: 2 non-empty lines"):
        RedwoodReader(seq)
    (seq / "traj.log").unlink()
    with pytest.raises(DataError, match=r"missing trajectory"):
        RedwoodReader(seq)


def test_redwood_warns_when_cameras_disagree_with_up_axis(tmp_path, caplog):
    seq = fx.make_redwood(tmp_path, n=3)  # fixture cameras are upright in a z-up world
    with caplog.at_level(logging.WARNING):
        RedwoodReader(seq)
    assert "disagrees with up_axis='+y'" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        reader = RedwoodReader(seq, up_axis="+z")
    assert "disagrees" not in caplog.text
    np.testing.assert_array_equal(reader.z_up_from_world, np.eye(4))


# =========================================================================== TUM


def test_tum_associates_depth_and_interpolates_ground_truth(tmp_path):
    seq = fx.make_tum(tmp_path, n=10)
    reader = open_sequence(seq)
    assert isinstance(reader, TumReader)
    assert reader.up_axis == "unknown"
    np.testing.assert_array_equal(reader.z_up_from_world, np.eye(4))
    k, dist = tum_camera("rgbd_dataset_freiburg1_xyz")
    assert reader.intrinsics == k.resized(W, H) and dist[0] == pytest.approx(0.262383)
    assert reader.fps == pytest.approx(30.0, rel=1e-3)
    frames = list(reader)
    ids = [f.extras["frame_id"] for f in frames]
    assert 4 not in ids  # its depth is 63 ms off
    assert 7 not in ids  # the ground truth has a hole there
    s = reader.summary()
    assert s.skipped == {"no depth image within 20 ms": 1,
                         "no ground-truth pose within 20 ms": 1}
    gt = np.loadtxt(seq / "groundtruth.txt")[:, 0]
    nearest_only = set()
    for f in frames:
        i = f.extras["frame_id"]
        assert_color(f.image, i)
        np.testing.assert_allclose(f.depth_m, (5000 + 100 * i) / 5000.0)
        t = f.timestamp_s
        before, after = gt[gt < t], gt[gt >= t]
        on_stamp = np.abs(gt - t).min() < 1e-6
        if on_stamp or (len(before) and t - before[-1] <= 0.02 and len(after)
                        and after[0] - t <= 0.02):
            expected = fx.tum_matrix(t)  # interpolated: exact for uniform motion
        else:
            near = gt[np.argmin(np.abs(gt - t))]
            expected = fx.tum_matrix(near)
            nearest_only.add(i)
        np.testing.assert_allclose(f.world_from_cam, expected, atol=1e-6)
    assert nearest_only == {6, 8}  # beside the hole only one stamp is within tolerance


def test_tum_ground_truth_errors_name_the_line(tmp_path):
    seq = fx.make_tum(tmp_path, n=4)
    gt = seq / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    good = lines[5]
    lines[5] = " ".join(good.split()[:-1])
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt:6: expected 8 numbers"):
        TumReader(seq)
    parts = good.split()
    parts[4:8] = ["0", "0", "0.5", "0"]
    lines[5] = " ".join(parts)
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt:6: pose is not a rigid transform: "
                                        r"its quaternion has norm 0.5000"):
        TumReader(seq)
    parts[4:8] = ["nan", "0", "0", "1"]
    lines[5] = " ".join(parts)
    gt.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"groundtruth.txt:6: pose is not a rigid.*non-finite"):
        TumReader(seq)


def test_tum_needs_a_known_camera_or_given_intrinsics(tmp_path):
    seq = fx.make_tum(tmp_path, n=3, name="my_kitchen")
    with pytest.raises(DataError, match=r"freiburg1/2/3; pass intrinsics="):
        TumReader(seq)
    reader = TumReader(seq, intrinsics=Intrinsics(525, 525, 319.5, 239.5, 640, 480))
    assert reader.intrinsics.fx == pytest.approx(525 * W / 640)
    (seq / "depth.txt").unlink()
    with pytest.raises(DataError, match=r"depth\.txt: file is missing"):
        TumReader(seq, intrinsics="50,50,32,24")
    assert len(TumReader(seq, intrinsics="50,50,32,24", load_depth=False)) == 3
    (seq / "groundtruth.txt").unlink()
    reader = TumReader(seq, intrinsics="50,50,32,24", load_depth=False)
    assert not reader.has_poses and len(reader) == 3
    assert next(iter(reader)).world_from_cam is None


def test_tum_missing_listed_image_and_corrupt_image(tmp_path):
    seq = fx.make_tum(tmp_path, n=5)
    first = sorted((seq / "rgb").iterdir())
    corrupt(first[1])
    reader = TumReader(seq)
    assert len(list(reader)) == len(reader) - 1
    assert reader.summary().skipped["unreadable colour image"] == 1
    first[2].unlink()
    with pytest.raises(DataError, match=r"listed in rgb\.txt but missing"):
        TumReader(seq)


# =========================================================================== 7-Scenes


def test_seven_scenes_reads_a_sequence(tmp_path):
    scene = fx.make_seven_scenes(tmp_path, n=4)
    assert detect_format(scene) == "7scenes"
    assert detect_format(scene / "seq-01") == "7scenes"
    reader = open_sequence(scene)
    assert isinstance(reader, SevenScenesReader) and reader.name == "chess/seq-01"
    assert reader.up_axis == "unknown"
    assert reader.intrinsics == seven_scenes_intrinsics().resized(W, H)
    assert seven_scenes_intrinsics() == Intrinsics(585, 585, 320, 240, 640, 480)
    for f in reader:
        i = f.extras["frame_id"]
        assert_color(f.image, i, atol=0)
        np.testing.assert_allclose(f.world_from_cam, fx.pose(i), atol=1e-8)
        assert f.depth_m[0].max() == 0 and f.depth_m[1].max() == 0  # 0 and 65535: invalid
        np.testing.assert_allclose(f.depth_m[2:], (1000 + 10 * i) / 1000.0)


def test_seven_scenes_scene_with_several_sequences(tmp_path):
    scene = fx.make_seven_scenes(tmp_path, seqs=("seq-01", "seq-02"), n=3)
    with pytest.raises(DataError, match=r"several sequences \(seq-01, seq-02\); pass sequence="):
        SevenScenesReader(scene)
    frames = list(SevenScenesReader(scene, sequence="seq-02", stride=2))
    assert [f.extras["frame_id"] for f in frames] == [0, 2]
    assert_color(frames[1].image, 12, atol=0)


def test_seven_scenes_errors(tmp_path):
    scene = fx.make_seven_scenes(tmp_path, n=3)
    seq = scene / "seq-01"
    bad = seq / "frame-000001.pose.txt"
    bad.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 2\n")
    with pytest.raises(DataError, match=r"frame-000001.pose.txt:1: pose is not a rigid.*last row"):
        SevenScenesReader(seq)
    bad.unlink()
    with pytest.raises(DataError, match=r"3 colour images but 2 frame-\*.pose\.txt files"):
        SevenScenesReader(seq)


# =========================================================================== COLMAP


def _colmap_project(tmp_path: Path, cameras, binary: bool = False) -> Path:
    """A COLMAP project: images named img{i}.png with poses `fx.pose(i)`."""
    import pycolmap

    root = tmp_path / "colmap"
    model = root / "sparse" / "0"
    model.mkdir(parents=True)
    rec = pycolmap.Reconstruction()
    for cam_id, (model_name, params) in enumerate(cameras, start=1):
        cam = pycolmap.Camera.create_from_model_name(cam_id, model_name, 1.0, W, H)
        cam.params = np.asarray(params, dtype=np.float64)
        rec.add_camera_with_trivial_rig(cam)
    for i in (0, 1, 2, 10):
        cam_from_world = np.linalg.inv(fx.pose(i))[:3]
        image = pycolmap.Image(name=f"img{i}.png", camera_id=1 + i % len(cameras),
                               image_id=100 - i)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world))
        fx.write_rgb(root / "images" / f"img{i}.png", fx.flat_image(i))
    if binary:
        rec.write_binary(str(model))
    else:
        rec.write_text(str(model))
    return root


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_poses_order_and_pixel_convention(tmp_path, binary):
    import pycolmap

    root = _colmap_project(tmp_path, [("PINHOLE", [50.0, 52.0, 32.0, 24.0]),
                                      ("SIMPLE_PINHOLE", [40.0, 31.0, 25.0])], binary)
    assert detect_format(root) == "colmap"
    reader = open_sequence(root)
    assert isinstance(reader, ColmapReader)
    assert not reader.metric_scale and reader.up_axis == "unknown"
    assert "metric scale unknown" in str(reader.summary())
    frames = list(reader)
    names = [Path(f.source).name for f in frames]
    assert names == ["img0.png", "img1.png", "img2.png", "img10.png"]
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    point = np.array([0.3, 1.0, 1.2])
    for f, i in zip(frames, (0, 1, 2, 10)):
        assert_color(f.image, i, atol=0)
        np.testing.assert_allclose(f.world_from_cam, fx.pose(i), atol=1e-9)
        # pycolmap projects into COLMAP pixels (origin at the image corner); ours are
        # OpenCV's (origin at the first pixel's centre): exactly half a pixel less.
        im = rec.find_image_with_name(f"img{i}.png")
        uv_colmap = np.asarray(im.project_point(point)).reshape(2)
        p = np.linalg.inv(f.world_from_cam) @ np.append(point, 1.0)
        k = f.intrinsics
        uv = np.array([k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy])
        np.testing.assert_allclose(uv, uv_colmap - 0.5, atol=1e-9)
    assert frames[1].intrinsics == Intrinsics(40.0, 40.0, 30.5, 24.5, W, H)


def test_colmap_undistorts_radial_cameras(tmp_path):
    import pycolmap

    root = _colmap_project(tmp_path, [("SIMPLE_RADIAL", [40.0, 32.0, 24.0, 0.4])])
    k_colmap = pycolmap.Reconstruction(str(root / "sparse" / "0")).cameras[1]
    # Draw a dot where the distorted camera images the ray through our pixel (50, 36).
    target = np.array([50.0, 36.0])
    ray = np.array([(target[0] - 31.5) / 40.0, (target[1] - 23.5) / 40.0, 1.0])
    uv_dist = np.asarray(k_colmap.img_from_cam(ray)).reshape(2) - 0.5
    image = np.zeros((H, W, 3), np.uint8)
    cv2.circle(image, (round(uv_dist[0] * 16), round(uv_dist[1] * 16)), 24,
               (255, 255, 255), -1, lineType=cv2.LINE_AA, shift=4)
    fx.write_rgb(root / "images" / "img0.png", image)
    frame = next(iter(ColmapReader(root)))
    assert frame.intrinsics == Intrinsics(40.0, 40.0, 31.5, 23.5, W, H)
    weight = frame.image[..., 0].astype(np.float64)
    v, u = np.mgrid[0:H, 0:W]
    centroid = np.array([(u * weight).sum(), (v * weight).sum()]) / weight.sum()
    assert np.linalg.norm(uv_dist - target) > 2.0  # the distortion moves it visibly
    np.testing.assert_allclose(centroid, target, atol=0.3)


def test_colmap_rejects_fisheye_and_missing_images(tmp_path):
    root = _colmap_project(tmp_path, [("OPENCV_FISHEYE", [40, 40, 32, 24, 0.1, 0, 0, 0])])
    with pytest.raises(DataError, match=r"cameras.txt: camera 1 uses the OPENCV_FISHEYE model"
                                        r".*image_undistorter"):
        ColmapReader(root)
    root = _colmap_project(tmp_path / "b", [("PINHOLE", [50.0, 52.0, 32.0, 24.0])])
    (root / "images" / "img2.png").unlink()
    with pytest.raises(DataError, match=r"img2\.png: image 'img2\.png' of the model is missing"):
        ColmapReader(root)
    with pytest.raises(DataError, match=r"missing COLMAP model"):
        ColmapReader(root / "images")


# =========================================================================== video


def test_video_streams_frames_with_guessed_intrinsics(tmp_path, caplog):
    video = fx.make_video(tmp_path / "walk.avi", n=8, fps=10.0)
    assert detect_format(video) == "video"
    with caplog.at_level(logging.WARNING):
        reader = open_sequence(video)
    assert "no intrinsics given" in caplog.text
    assert isinstance(reader, VideoReader) and len(reader) == 8 and not reader.has_poses
    assert reader.intrinsics.hfov_deg == pytest.approx(60.0)
    assert reader.fps == pytest.approx(10.0)
    frames = list(reader)
    for k, f in enumerate(frames):
        assert_color(f.image, k, atol=6)
        assert f.timestamp_s == pytest.approx(k / 10.0) and f.world_from_cam is None
    strided = VideoReader(video, stride=3, max_frames=2, intrinsics="50,50,31.5,23.5")
    assert strided.intrinsics == Intrinsics(50, 50, 31.5, 23.5, W, H)
    assert [f.extras["frame_id"] for f in strided] == [0, 3]


def test_video_with_log_and_pose_folder(tmp_path):
    video = fx.make_video(tmp_path / "walk.avi", n=6)
    fx.write_log(tmp_path / "traj.log", [fx.pose(i) for i in range(6)])
    reader = VideoReader(video, poses=tmp_path / "traj.log", intrinsics="50,50,31.5,23.5")
    for f in reader:
        np.testing.assert_allclose(f.world_from_cam, fx.pose(f.extras["frame_id"]), atol=1e-10)
    fx.write_log(tmp_path / "short.log", [fx.pose(i) for i in range(5)])
    with pytest.raises(DataError, match=r"short\.log: 5 poses but the video has 6 frames"):
        VideoReader(video, poses=tmp_path / "short.log")
    folder = tmp_path / "pose"
    for i in range(6):
        fx.write_matrix(folder / f"{i}.txt", fx.pose(i))
    (folder / "3.txt").write_text("\n".join(["-inf -inf -inf -inf"] * 4))
    reader = VideoReader(video, poses=folder, stride=1)
    assert [f.extras["frame_id"] for f in reader] == [0, 1, 2, 4, 5]
    assert reader.summary().skipped == {"pose is -inf/nan": 1}


def test_video_with_tum_trajectory_matches_frame_times(tmp_path):
    video = fx.make_video(tmp_path / "walk.avi", n=6, fps=10.0)
    stamps = fx.T0 + np.arange(0, 35) / 100.0  # covers frames 0..3 only
    pos, quat = fx.tum_motion(stamps)
    (tmp_path / "traj.txt").write_text("\n".join(
        f"{t:.4f} " + " ".join(f"{v:.9f}" for v in (*p, *q)) for t, p, q in
        zip(stamps, pos, quat)) + "\n")
    with pytest.raises(DataError, match=r"traj\.txt: no trajectory stamp.*time_offset_s="):
        VideoReader(video, poses=tmp_path / "traj.txt")
    reader = VideoReader(video, poses=tmp_path / "traj.txt", time_offset_s=fx.T0)
    frames = list(reader)
    assert [f.extras["frame_id"] for f in frames] == [0, 1, 2, 3]
    assert reader.summary().skipped == {"no trajectory pose within 20 ms": 2}
    for f in frames:
        np.testing.assert_allclose(f.world_from_cam, fx.tum_matrix(fx.T0 + f.timestamp_s),
                                   atol=1e-7)


class _FakeCapture:
    """Stands in for cv2.VideoCapture: `n` frames, of which `bad` fail to decode and the
    stream stops after `real` frames although it reports `n`."""

    def __init__(self, n: int, bad: set[int], real: int | None = None) -> None:
        self.n, self.bad, self.real = n, bad, n if real is None else real
        self.k = -1

    def isOpened(self) -> bool:
        return True

    def get(self, prop: int) -> float:
        return {cv2.CAP_PROP_FRAME_WIDTH: W, cv2.CAP_PROP_FRAME_HEIGHT: H,
                cv2.CAP_PROP_FPS: 25.0, cv2.CAP_PROP_FRAME_COUNT: self.n}.get(prop, 0.0)

    def grab(self) -> bool:
        self.k += 1
        return self.k < self.real

    def retrieve(self):
        if self.k in self.bad:
            return False, None
        return True, cv2.cvtColor(fx.flat_image(self.k), cv2.COLOR_RGB2BGR)

    def release(self) -> None:
        pass


def test_video_skips_undecodable_frames_and_counts_a_short_stream(tmp_path):
    video = tmp_path / "fake.mp4"
    video.write_bytes(b"")

    class Reader(VideoReader):
        def _open_capture(self):
            return _FakeCapture(10, bad={2, 5}, real=8)

    reader = Reader(video, intrinsics="50,50,31.5,23.5")
    assert len(reader) == 10
    frames = list(reader)
    assert [f.extras["frame_id"] for f in frames] == [0, 1, 3, 4, 6, 7]
    assert [f.index for f in frames] == list(range(6))
    assert_color(frames[2].image, 3, atol=0)
    assert reader.summary().skipped == {"unreadable video frame": 2,
                                        "video ended before its reported frame count": 2}
    assert reader.summary().frames_read == 6


def test_video_errors(tmp_path):
    bogus = tmp_path / "clip.mp4"
    bogus.write_bytes(b"this is not a video")
    with pytest.raises(DataError, match=r"clip\.mp4: OpenCV cannot open this video"):
        VideoReader(bogus)
    video = fx.make_video(tmp_path / "walk.avi", n=3)
    with pytest.raises(DataError, match=r"nope\.log: pose file/folder is missing"):
        VideoReader(video, poses=tmp_path / "nope.log")


# =========================================================================== detection


def test_detection_picks_each_format_and_rejects_unknown_folders(tmp_path):
    assert detect_format(fx.make_scannet(tmp_path / "s", n=2)) == "scannet"
    assert detect_format(fx.make_redwood(tmp_path / "r", n=2)) == "redwood"
    assert detect_format(fx.make_tum(tmp_path / "t", n=2)) == "tum"
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty: cannot tell the sequence format"):
        open_sequence(tmp_path / "empty")
    with pytest.raises(DataError, match=r"does not exist"):
        open_sequence(tmp_path / "missing")
    with pytest.raises(ValueError, match=r"format must be one of"):
        open_sequence(tmp_path / "empty", format="kitti")
    reader = open_sequence(tmp_path / "s" / "scene0000_00", format="scannet", stride=2)
    assert isinstance(reader, ScanNetReader) and len(reader) == 1


def test_scannet_full_resolution_intrinsics_on_resized_images(tmp_path, caplog):
    # An export that resized colour to 64x48 but kept the matrix of 128x96 images.
    from tests.data.fixtures import k4, make_scannet, write_matrix

    scene = make_scannet(tmp_path, n=2)
    write_matrix(scene / "intrinsic" / "intrinsic_color.txt", k4(120.0, 122.0, 63.5, 47.5))
    with caplog.at_level("WARNING"):
        reader = open_sequence(scene)
    k = reader.intrinsics
    assert (k.width, k.height) == (64, 48)
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((60.0, 61.0, 31.5, 23.5))
    assert "outside" in caplog.text
