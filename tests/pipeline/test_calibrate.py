"""The focal check before a run: a dataset whose intrinsics file overstates the focal
length gets the true one back, a right one is kept, inputs it does not apply to are left
alone, and the capture stage scales every frame it reads."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from eprecon.geometry.mvs import MvsConfig
from pipeline.calibrate import check_focal
from pipeline.graph import Graph
from pipeline.stages.capture import CaptureStage
from tests.pipeline.test_model_stages import make_scene


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """The generated room, and a copy whose intrinsics say fx, fy are 12 % longer."""
    right = make_scene(tmp_path_factory.mktemp("right"))
    wrong = tmp_path_factory.mktemp("wrong") / right.name
    shutil.copytree(right, wrong)
    for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        path = wrong / "intrinsic" / name
        k = np.loadtxt(path)
        k[0, 0] *= 1.12
        k[1, 1] *= 1.12
        np.savetxt(path, k)
    return right, wrong


def test_check_focal_finds_the_true_focal_length(scenes):
    right, wrong = scenes
    kept = check_focal(right, poses=None, scale=None, mvs=MvsConfig())
    assert kept is not None and not kept.estimate.used and kept.estimate.scale == 1.0
    assert "kept" in kept.describe() and kept.as_dict()["changed"] is False
    found = check_focal(wrong, poses=None, scale=None, mvs=MvsConfig())
    assert found is not None and found.estimate.used
    assert found.estimate.scale == pytest.approx(1 / 1.12, rel=0.03)
    d = found.as_dict()
    assert d["fx_used"] == pytest.approx(d["fx_given"] / 1.12, rel=0.03)
    assert "->" in found.describe()


def test_check_focal_does_not_apply_to_recordings_or_sfm(tmp_path, scenes):
    right, _ = scenes
    assert check_focal(tmp_path / "run.mcap", poses=None, scale=None, mvs=MvsConfig()) is None
    # A video without poses gets structure-from-motion poses: not metric, no check.
    assert check_focal(right / "video.mp4", poses=None, scale=None, mvs=MvsConfig()) is None


def test_capture_scales_the_focal_length_of_every_frame(scenes):
    right, _ = scenes
    plain = Graph([CaptureStage(right, max_frames=3)]).run(sync=True).outputs
    cap = CaptureStage(right, max_frames=3)
    cap.focal_scale = 0.9
    scaled = Graph([cap]).run(sync=True).outputs
    for a, b in zip(plain, scaled):
        assert b.intrinsics.fx == pytest.approx(0.9 * a.intrinsics.fx)
        assert b.intrinsics.fy == pytest.approx(0.9 * a.intrinsics.fy)
        assert (b.intrinsics.cx, b.intrinsics.cy) == (a.intrinsics.cx, a.intrinsics.cy)


def test_images_smaller_than_the_sweep_are_not_checked(tmp_path):
    import dataclasses

    from eprecon.data.synthetic import generate_scene, get_preset

    preset = dataclasses.replace(get_preset("tiny"), width=64, height=48, video=False)
    scene = generate_scene(tmp_path, 0, frames=12, seed=3, preset=preset)
    assert check_focal(scene, poses=None, scale=None, mvs=MvsConfig()) is None
