"""Stage mono: the cue network trains on single views; everything else stays as it was;
a stopped run resumes to the same weights."""

from __future__ import annotations

import csv
import dataclasses

import cv2
import pytest
import torch

from eprecon.data.frames import DataError
from eprecon.model.checkpoint import load_checkpoint, save_checkpoint
from eprecon.model.mono import MonoConfig
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.train.mono import MonoTrainConfig, load_views, mono_metrics, train_mono
from tests.train import tiny_dataset

MONO = MonoConfig(image_size=(24, 32), width_mult=0.25, repeats=(1, 1, 1), hidden=8)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def init(tmp_path_factory):
    torch.manual_seed(0)
    cfg = get_preset("tiny")
    path = tmp_path_factory.mktemp("init") / "tiny.safetensors"
    return save_checkpoint(path, EPRecon(cfg).eval(), cfg)


def _cfg(data, out, init, **kw):
    base = dict(init=str(init), preset="tiny", mono=MONO, max_steps=4, batch_size=3,
                warmup_steps=1, val_every=2, log_every=1, checkpoint_every=2, threads=1)
    base.update(kw)
    return MonoTrainConfig(str(data), str(out), **base)


def test_views_and_targets_load_on_the_right_grids(data):
    views = load_views(data, ["scene0000_00"], (48, 64), (6, 8))
    n = len(views)
    assert n > 0 and views.images.shape == (n, 3, 48, 64) and views.images.dtype == torch.uint8
    assert views.depth_m.shape == (n, 6, 8) and float(views.depth_m.max()) > 0.1
    assert views.labels.shape == (n, 6, 8) and int(views.labels.max()) >= 0


def test_only_the_cue_network_trains_and_logs(data, init, tmp_path):
    result = train_mono(_cfg(data, tmp_path, init))
    assert result.step == 4 and result.final is not None
    start, _, _ = load_checkpoint(init)
    trained, cfg, _ = load_checkpoint(result.final)
    assert cfg.mono == MONO
    moved = 0
    for k, v in trained.state_dict().items():
        if k.startswith("mono."):
            continue
        assert torch.equal(v, start.state_dict()[k]), k
    fresh = EPRecon(cfg)  # the cue network's initial values (same seed as the run)
    for k, v in trained.mono.state_dict().items():
        moved += int(not torch.equal(v, fresh.mono.state_dict()[k]))
    assert moved > 0
    rows = list(csv.DictReader(open(tmp_path / "train.csv")))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert all(float(r["depth"]) > 0 for r in rows)
    val = list(csv.DictReader(open(tmp_path / "val.csv")))
    assert [int(r["step"]) for r in val] == [2, 4]
    assert 0 <= float(val[-1]["depth_d125"]) <= 1 and float(val[-1]["depth_log_l1"]) > 0
    assert result.val["miou_2d"] >= 0
    png = cv2.imread(str(tmp_path / "curves.png"))
    assert png is not None and png.shape[2] == 3 and (png < 250).any()


def test_a_killed_run_resumes_to_the_same_weights(data, init, tmp_path):
    whole = train_mono(_cfg(data, tmp_path / "whole", init, checkpoint_every=1))

    def kill_at_step_3(msg: str) -> None:
        if msg.startswith("step 3/"):
            raise KeyboardInterrupt  # after step 3's log row, before its checkpoint

    with pytest.raises(KeyboardInterrupt):
        train_mono(_cfg(data, tmp_path / "split", init, checkpoint_every=1),
                   progress=kill_at_step_3)
    assert not (tmp_path / "split" / "final.safetensors").exists()
    second = train_mono(_cfg(data, tmp_path / "split", init, checkpoint_every=1))
    assert second.step == 4 and second.steps_run == 2
    a, _, _ = load_checkpoint(whole.final)
    b, _, _ = load_checkpoint(second.final)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    rows_a = list(csv.DictReader(open(tmp_path / "whole" / "train.csv")))
    rows_b = list(csv.DictReader(open(tmp_path / "split" / "train.csv")))
    drop = ("s_per_step",)
    assert ([{k: v for k, v in r.items() if k not in drop} for r in rows_a]
            == [{k: v for k, v in r.items() if k not in drop} for r in rows_b])


def test_metrics_known_answer_for_a_perfect_depth(data, init):
    net, _, _ = load_checkpoint(init)
    cfg = dataclasses.replace(net.config, mono=MONO)
    model = EPRecon(cfg)
    views = load_views(data, ["scene0000_00"], (48, 64), (6, 8))
    model.mono.depth.forward = lambda f: views.depth_m[: f.shape[0]].unsqueeze(1).clamp_min(0.05)
    m = mono_metrics(model, views, batch_size=len(views))
    assert m["depth_log_l1"] == pytest.approx(0.0, abs=1e-5) and m["depth_d125"] == 1.0


def test_bad_data_is_a_data_error(tmp_path, init):
    with pytest.raises(DataError, match="splits"):
        train_mono(_cfg(tmp_path, tmp_path / "out", init))
    with pytest.raises(ValueError):
        MonoTrainConfig(str(tmp_path), str(tmp_path), max_steps=0)


def test_stage_all_keeps_the_cue_network_as_trained(data, init, tmp_path, monkeypatch):
    from eprecon.model import presets
    from eprecon.train.loop import TrainConfig, train

    mono_run = train_mono(_cfg(data, tmp_path / "mono", init, max_steps=2, val_every=0))
    cfg = dataclasses.replace(get_preset("tiny"), mono=MONO,
                              panoptic=dataclasses.replace(get_preset("tiny").panoptic,
                                                           semantic_cue=True))
    monkeypatch.setitem(presets.PRESETS, "tiny_mono", cfg)
    result = train(TrainConfig(str(data), str(tmp_path / "all"), preset="tiny_mono",
                               stage="all", init=str(mono_run.final), max_steps=2,
                               warmup_steps=1, threads=1, progress=False))
    before, _, _ = load_checkpoint(mono_run.final)
    after, _, _ = load_checkpoint(result.final)
    sd_b, sd_a = before.state_dict(), after.state_dict()
    assert all(torch.equal(v, sd_b[k]) for k, v in sd_a.items() if k.startswith("mono."))
    assert any(not torch.equal(v, sd_b[k]) for k, v in sd_a.items()
               if k.startswith("recon."))
