"""Stage refiner: the scene refiner trains on the scenes the network reconstructs;
everything else stays as it was; the scene cache is reused; a stopped run resumes to the
same weights."""

from __future__ import annotations

import csv
import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from eprecon.data.frames import DataError
from eprecon.model.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.model.refiner import RefinerConfig
from eprecon.train import refiner as stage
from eprecon.train.refiner import (
    RefinerTrainConfig,
    train_refiner,
    voxel_miou,
    voxel_targets,
)
from tests.train import tiny_dataset

REFINER = RefinerConfig(hidden=16, box_cells=(1, 3), column_cells=3, column_height_cells=2)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def init(tmp_path_factory):
    torch.manual_seed(0)
    tiny = get_preset("tiny")
    # Every voxel passes its children on and every fine voxel is called occupied, so
    # that the untrained network's scenes hold voxels to learn from.
    recon = dataclasses.replace(tiny.recon, fine_occ_threshold=-1e9,
                                child_thresholds=(-1e9,) * (len(tiny.recon.level_factors) - 1))
    cfg = dataclasses.replace(tiny, use_depth_prior=False, recon=recon)
    net = EPRecon(cfg).eval()
    path = tmp_path_factory.mktemp("init") / "tiny.safetensors"
    return save_checkpoint(path, net, cfg)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One run folder's scene cache, shared by the tests (reconstruction is the slow
    part)."""
    return tmp_path_factory.mktemp("refiner_cache")


def _cfg(data, out, init, **kw):
    base = dict(refiner=REFINER, max_steps=4, batch_size=64, warmup_steps=1, val_every=2,
                log_every=1, checkpoint_every=2, threads=1, max_frames=12,
                # The tiny scenes' 64 cm FBVs hold few voxels near a surface: every
                # voxel gets the class of its nearest vertex.
                label_radius_m=5.0)
    base.update(kw)
    return RefinerTrainConfig(str(data), str(out), str(init), **base)


def _with_cache(out, cache):
    """Point a run folder's scene cache at the shared one."""
    out.mkdir(parents=True, exist_ok=True)
    link = out / stage.SCENES
    if not link.exists():
        link.symlink_to(cache, target_is_directory=True)


def test_voxel_targets_and_miou_known_answers():
    coords = torch.tensor([[0, 0, 0], [10, 0, 0], [0, 0, 5]])
    verts = np.array([[0.02, 0.02, 0.02], [0.42, 0.02, 0.02]])
    labels = np.array([2, 40])  # floor; 40 is not one of the 20
    t = voxel_targets(coords, 0.04, verts, labels, radius_m=0.05)
    assert t.tolist() == [1, -1, -1]  # floor = training id 1; not one of 20; too far
    pred = torch.tensor([0, 0, 1, 1, 2])
    target = torch.tensor([0, 1, 1, 1, -1])
    # class 0: 1 / 2; class 1: 2 / 3 (the ignored voxel plays no part).
    assert voxel_miou(pred, target, 20) == pytest.approx(100 * (0.5 + 2 / 3) / 2)


def test_only_the_refiner_trains_and_logs(data, init, cache, tmp_path):
    _with_cache(tmp_path, cache)
    result = train_refiner(_cfg(data, tmp_path, init))
    assert result.step == 4 and result.final is not None
    start, _, _ = load_checkpoint(init)
    trained, cfg, _ = load_checkpoint(result.final)
    assert cfg.refiner == REFINER and trained.refiner is not None
    sd_start = start.state_dict()
    for k, v in trained.state_dict().items():
        if not k.startswith("refiner."):
            assert torch.equal(v, sd_start[k]), k
    fresh = EPRecon(cfg)
    moved = [k for k, v in trained.refiner.state_dict().items()
             if not torch.equal(v, fresh.refiner.state_dict()[k])]
    assert "feature_mean" in moved and any(k.startswith("mlp.") for k in moved)
    rows = list(csv.DictReader(open(tmp_path / "train.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert all(float(r["loss"]) > 0 for r in rows)
    val = list(csv.DictReader(open(tmp_path / "val.csv")))
    assert [int(r["step"]) for r in val] == [2, 4]
    assert 0 <= float(val[-1]["miou"]) <= 100 and 0 <= float(val[-1]["accuracy"]) <= 1
    best = read_checkpoint(tmp_path / "best.safetensors").extra
    assert best["best_score"] == pytest.approx(max(float(r["miou"]) for r in val), abs=1e-4)
    png = cv2.imread(str(tmp_path / "curves.png"))
    assert png is not None and (png < 250).any()
    assert len(list(cache.glob("*.safetensors"))) >= 2
    # The run records its config resolved: the refiner it trained, torch's threads.
    recorded = json.loads((tmp_path / "train_config.json").read_text())
    assert recorded == _cfg(data, tmp_path, init).to_dict()
    assert read_checkpoint(result.final).extra["train_config"] == recorded


def test_a_killed_run_resumes_to_the_same_weights_without_reconstructing(
        data, init, cache, tmp_path, monkeypatch):
    for name in ("whole", "split"):
        _with_cache(tmp_path / name, cache)
    whole = train_refiner(_cfg(data, tmp_path / "whole", init, checkpoint_every=1))

    def no_reconstruction(*args, **kwargs):
        raise AssertionError("the cached scenes should have been used")

    monkeypatch.setattr(stage, "_reconstruct", no_reconstruction)

    def kill_at_step_3(msg: str) -> None:
        if msg.startswith("step 3/"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train_refiner(_cfg(data, tmp_path / "split", init, checkpoint_every=1),
                      say=kill_at_step_3)
    assert not (tmp_path / "split" / "final.safetensors").exists()
    # Resumed with the refiner left to the run: its own, as a fresh start resolved it.
    second = train_refiner(_cfg(data, tmp_path / "split", init, checkpoint_every=1,
                                refiner=None))
    assert second.step == 4 and second.steps_run == 2
    recorded = json.loads((tmp_path / "split" / "train_config.json").read_text())
    assert recorded["refiner"] == json.loads(json.dumps(dataclasses.asdict(REFINER)))
    a, _, _ = load_checkpoint(whole.final)
    b, _, _ = load_checkpoint(second.final)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k


def test_the_trained_refiner_runs_at_the_end_of_a_sequence(data, init, cache, tmp_path):
    from eprecon.data.readers import open_sequence
    from eprecon.fusion.scene import SceneConfig
    from eprecon.inference import InferenceConfig, reconstruct_sequence, views_of_reader

    _with_cache(tmp_path, cache)
    result = train_refiner(_cfg(data, tmp_path, init, max_steps=2, val_every=0))
    net, _, _ = load_checkpoint(result.final)
    reader = open_sequence(data / "scene0000_00", load_depth=False, load_labels=False)
    views = views_of_reader(reader, 12)
    # Islands off: they would relabel after the refiner in one run and before it in the
    # other.
    scene = SceneConfig(voxel_size_m=net.config.voxel_size_m, regroup_min_voxels=0,
                        floor_band_voxels=0, island_max_voxels=0)
    on = reconstruct_sequence(net, views, InferenceConfig(scene=scene))
    off = reconstruct_sequence(net, views, InferenceConfig(
        scene=dataclasses.replace(scene, refine_classes=False)))
    assert torch.equal(on.scene.keys, off.scene.keys)
    assert on.scene.num_voxels > 0
    with torch.no_grad():
        from eprecon.fusion.regroup import refine_classes
        expected = refine_classes(off.scene, net.refiner).semantic
    assert torch.equal(on.scene.semantic, expected)


def test_bad_data_and_arguments(tmp_path, init):
    with pytest.raises(DataError, match="splits"):
        train_refiner(_cfg(tmp_path, tmp_path / "out", init))
    with pytest.raises(ValueError):
        RefinerTrainConfig(str(tmp_path), str(tmp_path), str(init), max_steps=0)
    with pytest.raises(ValueError):
        RefinerTrainConfig(str(tmp_path), str(tmp_path), str(init), label_radius_m=0)


def test_cli_stage_refiner(data, init, cache, tmp_path, capsys):
    from pipeline.cli import main

    out = tmp_path / "cli"
    _with_cache(out, cache)
    code = main(["train", "--data", str(data), "--out", str(out), "--stage", "refiner",
                 "--init", str(init), "--steps", "2", "--batch-size", "32", "--threads", "1",
                 "--fresh-refiner"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "stage refiner: step 2 of 2" in printed
    assert (out / "train.rrd").is_file() and "train.rrd" in printed
    net, cfg, _ = load_checkpoint(out / "final.safetensors")
    assert net.refiner is not None and cfg.refiner == RefinerConfig()
    for argv in (["--stage", "refiner", "--steps", "2"],  # no --init
                 ["--stage", "refiner", "--epochs", "1", "--init", str(init)],
                 ["--stage", "refiner", "--steps", "2", "--init", str(init),
                  "--batch-size", "0"],
                 ["--stage", "refiner", "--steps", "2", "--init", str(init),
                  "--scenes-by", "scene0000"],  # no =CKPT
                 ["--stage", "refiner", "--steps", "2", "--init", str(init),
                  "--scenes-by", "scene=" + str(tmp_path / "missing.safetensors")]):
        assert main(["train", "--data", str(data), "--out", str(tmp_path / "x"), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("eprecon train: error: ") and "\n" not in err, err


def test_scene_networks_reconstruct_the_training_scenes_they_name(data, init, tmp_path,
                                                                   monkeypatch):
    import json

    splits = json.loads((data / "splits.json").read_text())
    named, val = splits["train"][0], splits["val"]
    torch.manual_seed(1)
    other_net = EPRecon(load_checkpoint(init)[1])
    other = save_checkpoint(tmp_path / "other.safetensors", other_net, other_net.config)
    probe = "backbone."

    def first_weight(net) -> torch.Tensor:
        return next(v for k, v in net.state_dict().items() if k.startswith(probe))

    want_other = first_weight(other_net)
    seen: dict[str, bool] = {}
    real = stage._reconstruct

    def recording(net, scene_dir, *args, **kwargs):
        seen[scene_dir.name] = torch.equal(first_weight(net), want_other)
        return real(net, scene_dir, *args, **kwargs)

    monkeypatch.setattr(stage, "_reconstruct", recording)
    # The prefix is the whole name of one training scene, and of a validation scene:
    # validation scenes are always the init network's.
    cfg = _cfg(data, tmp_path / "run", init, max_steps=1, val_every=0,
               scene_networks=((named, str(other)), *((v, str(other)) for v in val)))
    train_refiner(cfg)
    assert seen[named] is True
    assert all(seen[n] is False for n in splits["train"][1:] + val)
    with pytest.raises(ValueError, match="prefixes"):
        _cfg(data, tmp_path, init, scene_networks=(("", str(other)),))
    from eprecon.model.checkpoint import CheckpointError
    with pytest.raises(CheckpointError):
        train_refiner(_cfg(data, tmp_path / "bad", init,
                           scene_networks=(("scene", str(tmp_path / "missing.safetensors")),)))


def test_a_fresh_refiner_starts_as_from_an_init_without_one(data, init, cache, tmp_path):
    for name in ("first", "plain", "fresh", "cont"):
        _with_cache(tmp_path / name, cache)
    trained = train_refiner(_cfg(data, tmp_path / "first", init, val_every=0, seed=3)).final
    plain = train_refiner(_cfg(data, tmp_path / "plain", init, val_every=0)).final
    fresh = train_refiner(_cfg(data, tmp_path / "fresh", trained, val_every=0,
                               fresh_refiner=True)).final
    cont = train_refiner(_cfg(data, tmp_path / "cont", trained, val_every=0)).final
    a, b, c = (load_checkpoint(p)[0].refiner.state_dict() for p in (plain, fresh, cont))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)
    with pytest.raises(ValueError, match="fresh_refiner"):
        _cfg(data, tmp_path, init, fresh_refiner="yes")


def test_join_init_refiner_ships_the_mean_of_init_and_the_new_refiner(
        data, init, cache, tmp_path):
    from eprecon.model.refiner import SceneRefiner

    for name in ("first", "joined", "again"):
        _with_cache(tmp_path / name, cache)
    trained = train_refiner(_cfg(data, tmp_path / "first", init, val_every=0, seed=3)).final
    run = train_refiner(_cfg(data, tmp_path / "joined", trained, val_every=0,
                             fresh_refiner=True, join_init_refiner=True))
    joined = load_checkpoint(run.final)[0].refiner
    first = load_checkpoint(trained)[0].refiner
    alone = load_checkpoint(run.checkpoint)[0].refiner  # last.safetensors: the new one
    assert joined.config.members == 2 and alone.config.members == 1
    x = torch.randn(7, REFINER.num_features)
    for r in (joined, first, alone):
        r.eval()
    want = (first(x).log_softmax(1) + alone(x).log_softmax(1)) / 2
    assert torch.allclose(joined(x), want, atol=1e-5)
    assert isinstance(joined, SceneRefiner)
    # An ensemble does not train on ...
    with pytest.raises(Exception, match="ensemble"):
        train_refiner(_cfg(data, tmp_path / "again", run.final, val_every=0))
    # ... but a fresh refiner trains from it, and joins its members.
    third = train_refiner(_cfg(data, tmp_path / "again", run.final, val_every=0, seed=5,
                               fresh_refiner=True, join_init_refiner=True))
    three = load_checkpoint(third.final)[0].refiner.eval()
    new = load_checkpoint(third.checkpoint)[0].refiner.eval()
    assert three.config.members == 3 and new.config.members == 1
    want = (first(x).log_softmax(1) + alone(x).log_softmax(1) + new(x).log_softmax(1)) / 3
    assert torch.allclose(three(x), want, atol=1e-5)
    # The rest of the network is the init's.
    a, b = load_checkpoint(run.final)[0], load_checkpoint(third.final)[0]
    sa, sb = a.state_dict(), b.state_dict()
    rest = [k for k in sa if not k.startswith("refiner.")]
    assert rest and all(torch.equal(sa[k], sb[k]) for k in rest)
    with pytest.raises(ValueError, match="single refiner"):
        _cfg(data, tmp_path, init, refiner=dataclasses.replace(REFINER, members=2))
    with pytest.raises(ValueError, match="join_init_refiner needs fresh_refiner"):
        _cfg(data, tmp_path, init, join_init_refiner=True)


def test_distill_learns_the_init_refiners_classes_in_a_smaller_refiner(
        data, init, cache, tmp_path):
    from eprecon.model.checkpoint import CheckpointError

    for name in ("first", "joined", "student", "none"):
        _with_cache(tmp_path / name, cache)
    trained = train_refiner(_cfg(data, tmp_path / "first", init, val_every=0, seed=3)).final
    teacher_run = train_refiner(_cfg(data, tmp_path / "joined", trained, val_every=0,
                                     seed=4, fresh_refiner=True, join_init_refiner=True))
    run = train_refiner(_cfg(data, tmp_path / "student", teacher_run.final, distill=True,
                             refiner_hidden=8, max_steps=60, lr=1e-2, val_every=60,
                             log_every=10))
    student = load_checkpoint(run.final)[0]
    teacher = load_checkpoint(teacher_run.final)[0]
    assert student.refiner.config.members == 1 and student.refiner.config.hidden == 8
    assert teacher.refiner.config.members == 2
    with open(tmp_path / "student" / "train.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert losses[-1] < 0.7 * losses[0]  # the KL divergence to the teacher falls
    with open(tmp_path / "student" / "val.csv") as f:
        row = list(csv.DictReader(f))[-1]
    assert 0.0 <= float(row["agreement"]) <= 1.0 and "miou_teacher" in row
    # The rest of the network is the teacher's.
    sa, sb = student.state_dict(), teacher.state_dict()
    rest = [k for k in sa if not k.startswith("refiner.")]
    assert rest and all(torch.equal(sa[k], sb[k]) for k in rest)
    with pytest.raises(CheckpointError, match="distill"):
        train_refiner(_cfg(data, tmp_path / "none", init, distill=True))
    with pytest.raises(ValueError, match="not to join"):
        _cfg(data, tmp_path, init, distill=True, fresh_refiner=True, join_init_refiner=True)
    with pytest.raises(ValueError, match="refiner_hidden"):
        _cfg(data, tmp_path, init, refiner_hidden=0)
