"""The pose stage: given poses (turned up and scaled), which stage a capture gets, and
incremental SfM on a generated video (trajectory and scale error)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eprecon.data.readers import z_up_from_axis
from eprecon.geometry.alignment import trajectory_error
from eprecon.geometry.camera import Intrinsics, look_at
from pipeline.graph import Graph
from pipeline.messages import FrameMsg
from pipeline.stages.capture import CaptureStage
from pipeline.stages.pose import GivenPoseStage, SfmPoseStage, make_pose_stage
from pipeline.stages.sfm import IncrementalSfm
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


def _write(tmp_path, lines: list[str]):
    p = tmp_path / "poses.txt"
    p.write_text("\n".join(lines) + "\n")
    return p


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
    # A bare pose file does not say where up is, and these cameras all face one way, so
    # their roll cannot tell either.
    assert not stage.z_up and "did not turn" in stage.summary().up_from
    # Cameras that turn about +z, held level: up is +z, as the summary says.
    turning = np.stack([look_at([np.cos(a), np.sin(a), 1.5], [0.0, 0.0, 1.0]).numpy()
                        for a in np.linspace(0.0, 1.0, N)])
    p = _write(tmp_path, [_row(m) for m in turning])
    stage = make_pose_stage(cap, poses=p)
    assert stage.z_up and stage.summary().up_from.startswith("level cameras: +z")
    video = CaptureStage(fx.make_video(tmp_path / "v.avi", n=3))
    sfm = make_pose_stage(video)
    assert isinstance(sfm, SfmPoseStage) and sfm.sfm.refine_focal
    sfm.close()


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
def test_sfm_on_a_generated_video(generated_video, tmp_path, capfd):
    video, truth, k = generated_video
    cap = CaptureStage(video, intrinsics=k)
    height = float(np.median(truth[:, 2, 3]))  # the generator's floor is z = 0
    stage = SfmPoseStage(IncrementalSfm(camera_height_m=height, work_dir=tmp_path / "sfm"),
                         source=str(video))
    frames = Graph([cap, stage]).run(sync=True).outputs
    # pycolmap's own INFO lines (glog, straight to the terminal) stay quiet.
    assert ".cc:" not in capfd.readouterr().err
    assert [f.index for f in frames] == list(range(len(truth)))
    posed = [f for f in frames if f.world_from_cam is not None]
    assert len(posed) >= 0.8 * len(truth)
    est = np.stack([f.world_from_cam for f in posed])
    err = trajectory_error(est, truth[[f.index for f in posed]])
    summary = stage.summary()
    print(f"\nSfM on a generated 640x480 video: {summary}\n  {err}")
    assert summary.method == "sfm" and "camera height" in summary.scale_from
    assert stage.sfm.adjustments > 0  # local bundle adjustments ran
    assert err["ate_rmse_m"] < 0.08
    assert err["scale_error"] < 0.2
    assert err["up_error_deg"] < 10.0
    # Metric, +z up: heights above the floor come out near the truth.
    assert abs(float(np.median(est[:, 2, 3])) - height) < 0.15
