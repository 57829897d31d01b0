"""Measured depth for training fragments: disturbed poses, the keyframes' plane sweep, and
the dataset and config that carry them."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from eprecon.data.readers.scannet import read_scannet_pose
from eprecon.geometry.mvs import MvsConfig, view_depth
from eprecon.train.dataset import FragmentDataset
from eprecon.train.fragments import TrainConfig
from eprecon.train.sweep_input import SweepInput, disturb_poses
from tests.train import tiny_dataset

SIZE = (48, 64)
# The tiny rooms' walks are short: let every neighbour within the walk serve as a source.
MVS = MvsConfig(size=(24, 32), min_baseline_m=0.0, target_baseline_m=0.0,
                max_rotation_deg=90.0, max_baseline_m=5.0)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


def _poses(n: int) -> np.ndarray:
    p = np.tile(np.eye(4), (n, 1, 1))
    p[:, 0, 3] = np.linspace(0, 1, n)
    return p


def test_disturb_poses_spreads_as_asked_and_keeps_rotations_proper():
    rng = np.random.default_rng(0)
    p = _poses(4000)
    q = disturb_poses(p, 0.5, 0.01, rng)
    assert q.shape == p.shape and q.dtype == np.float64
    shift = q[:, :3, 3] - p[:, :3, 3]
    assert np.std(shift) == pytest.approx(0.01, rel=0.05)
    r = q[:, :3, :3]
    np.testing.assert_allclose(r @ r.transpose(0, 2, 1), np.broadcast_to(np.eye(3), r.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)
    # Per-axis spread 0.5 deg: the angle of a rotation vector of three such axes has
    # mean sqrt(8 / pi) * 0.5 deg (a chi distribution of 3 degrees of freedom).
    angle = np.degrees(np.arccos(np.clip((np.trace(r, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert angle.mean() == pytest.approx(math.sqrt(8 / math.pi) * 0.5, rel=0.05)
    np.testing.assert_array_equal(disturb_poses(p, 0.0, 0.0, rng), p)


def test_disturb_poses_rejects_bad_input():
    with pytest.raises(ValueError, match="world_from_cam"):
        disturb_poses(np.eye(4), 0.1, 0.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="pose_noise_deg"):
        SweepInput(pose_noise_deg=-1.0)
    with pytest.raises(ValueError, match="pose_noise_m"):
        SweepInput(pose_noise_m=float("nan"))


def test_dataset_gives_the_sweep_depth_on_the_disturbed_poses(data):
    plain = FragmentDataset(data, "train", SIZE, None)
    true_poses = FragmentDataset(data, "train", SIZE, None,
                                 sweep_input=SweepInput(MVS, 0.0, 0.0))
    noisy = FragmentDataset(data, "train", SIZE, None, sweep_input=SweepInput(MVS, 0.2, 0.01))
    scene, frags = plain.scene_sequences()[0]
    a, b, c = (d.load(scene, frags[0]) for d in (plain, true_poses, noisy))
    v = len(a.frame_ids)
    assert a.input.depth_m is None
    assert b.input.depth_m.shape == (v, 1, SIZE[0] // 4, SIZE[1] // 4)
    assert b.input.depth_m.dtype == torch.float32 and float(b.input.depth_m.max()) > 0.1
    # Without noise the poses are the stored ones and the depth is the runtime's sweep.
    torch.testing.assert_close(b.input.world_from_cam, a.input.world_from_cam)
    ids = sorted(int(p.stem) for p in (data / scene / "pose").glob("*.txt"))
    poses = np.stack([read_scannet_pose(data / scene / "pose" / f"{i}.txt") for i in ids])
    from eprecon.data.readers import open_sequence
    from eprecon.data.readers.common import read_rgb

    k = open_sequence(data / scene).intrinsics
    images = [read_rgb(data / scene / "color" / f"{i}.jpg") for i in ids]
    ref = ids.index(int(a.frame_ids[0]))
    got = view_depth(images, [k] * len(ids), poses, ref, MVS)
    assert got is not None
    from eprecon.data.frames import on_colour_grid

    want = on_colour_grid(got[0], k, got[1], (SIZE[0] // 4, SIZE[1] // 4))
    np.testing.assert_allclose(b.input.depth_m[0, 0].numpy(), want, rtol=1e-6)
    # With noise: the poses move by about what was asked, the targets do not.
    moved = (c.input.world_from_cam[:, :3, 3] - a.input.world_from_cam[:, :3, 3]).norm(dim=1)
    assert 0 < float(moved.max()) < 0.1
    for t, u in zip(a.targets, c.targets):
        assert torch.equal(t.tsdf, u.tsdf)
    # The same seed and scene: the same errors, in another dataset object too.
    again = FragmentDataset(data, "train", SIZE, None, sweep_input=SweepInput(MVS, 0.2, 0.01))
    torch.testing.assert_close(again.load(scene, frags[0]).input.world_from_cam,
                               c.input.world_from_cam)


def test_train_config_round_trips_the_sweep_input():
    cfg = TrainConfig("d", "o", preset="tiny", max_steps=3,
                      sweep_input=SweepInput(dataclasses.replace(MVS, num_planes=16), 0.1,
                                             0.003))
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_stage_all_from_a_finished_network_keeps_its_other_parts(tmp_path):
    from eprecon.model.checkpoint import save_checkpoint
    from eprecon.model.mono import MonoConfig
    from eprecon.model.network import EPRecon
    from eprecon.model.presets import get_preset

    tiny = get_preset("tiny")
    assert tiny.mono is None
    whole = dataclasses.replace(tiny, mono=MonoConfig(width_mult=0.25, depth=False))
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "whole.safetensors", EPRecon(whole).eval(), whole)
    assert TrainConfig("d", "o", preset="tiny", max_steps=1, init=str(path)).model_config() \
        == whole
    bare = save_checkpoint(tmp_path / "bare.safetensors", EPRecon(tiny).eval(), tiny)
    assert TrainConfig("d", "o", preset="tiny", max_steps=1, init=str(bare),
                       stage="depth_prior").model_config() == tiny


def test_cli_trains_with_sweep_depth_and_refuses_bad_values(data, tmp_path, capsys):
    from pipeline.cli import main

    out = tmp_path / "run"
    assert main(["train", "--data", str(data), "--out", str(out), "--preset", "tiny",
                 "--steps", "2", "--threads", "1", "--sweep-depth", "0.1,0.003",
                 "--val-scenes", "0"]) == 0
    recorded = json.loads((out / "train_config.json").read_text())
    assert recorded["sweep_input"]["pose_noise_deg"] == 0.1
    assert (out / "last.safetensors").is_file()
    capsys.readouterr()
    for value in ("0.1", "a,b", "-1,0"):
        code = main(["train", "--data", str(data), "--out", str(tmp_path / "x"), "--preset",
                     "tiny", "--steps", "2", f"--sweep-depth={value}"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and "--sweep-depth" in err and "\n" not in err, err
    code = main(["train", "--data", str(data), "--out", str(tmp_path / "y"), "--stage",
                 "mono", "--steps", "2", "--sweep-depth", "0.1,0.003"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "is an option of --stage" in err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
