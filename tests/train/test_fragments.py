"""The fragment stages in the shared training loop: two stages, logs and curves, the best
weights, exact resume after a stop, a kill or a time budget."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import torch

from eprecon.model.checkpoint import CheckpointError, load_checkpoint, read_checkpoint
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.presets import get_preset
from eprecon.train.fragments import TrainConfig, train
from eprecon.train.trainer import learning_rate, weights_sha256
from tests.train import tiny_dataset

# Five train fragments (3 + 2) per epoch, two per step: steps 1-3 are epoch 0 (the third
# takes the last fragment alone), steps 4-5 epoch 1. Validation at steps 2, 3 (epoch end)
# 4 and 5 (the end). Checkpoints every step.
RUN = dict(preset="tiny", stage="all", max_steps=5, accumulation_steps=2, warmup_steps=1,
           checkpoint_every_steps=1, val_every_steps=2, threads=1, progress=False, seed=0)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def baseline(data, tmp_path_factory):
    """The uninterrupted run every resumed run must reproduce bit for bit."""
    out = tmp_path_factory.mktemp("baseline")
    result = train(TrainConfig(str(data), str(out), **RUN))
    assert result.stopped == "done" and result.step == 5
    assert result.order == {"epoch": 1, "position": 4}
    return result


def _rows(path, drop=("seconds",)):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def _recorded(out_dir):
    """train_config.json without its out_dir (the one field two run folders differ in)."""
    cfg = json.loads((out_dir / "train_config.json").read_text())
    return {k: v for k, v in cfg.items() if k != "out_dir"}


def _same_run(a, b) -> None:
    assert b.weights_sha256 == a.weights_sha256
    assert _recorded(b.out_dir) == _recorded(a.out_dir)
    assert _rows(b.out_dir / "train.csv") == _rows(a.out_dir / "train.csv")
    assert _rows(b.out_dir / "val.csv") == _rows(a.out_dir / "val.csv")
    ca, cb = read_checkpoint(a.out_dir / "last.safetensors"), read_checkpoint(
        b.out_dir / "last.safetensors")
    assert ca.optim_tensors.keys() == cb.optim_tensors.keys()
    assert all(torch.equal(ca.optim_tensors[k], cb.optim_tensors[k]) for k in ca.optim_tensors)


def test_the_run_records_its_resolved_config(data, baseline):
    from eprecon.train.dataset import FragmentDataset

    out = baseline.out_dir
    recorded = json.loads((out / "train_config.json").read_text())
    tiny = get_preset("tiny")
    val = len(FragmentDataset(data, "val", tiny.image_size))
    assert val > 0
    # Five fragments an epoch, two a step: 3 steps an epoch, so 5 steps reach into 2.
    want = dict(TrainConfig(str(data), str(out), **RUN).to_dict(),
                image_size=list(tiny.image_size), use_depth_prior=tiny.use_depth_prior,
                freeze_depth_prior=False, epochs=2, max_steps=5, threads=1,
                val_max_fragments=val)
    assert recorded == want
    cfg = TrainConfig.from_dict(recorded)
    assert cfg.resolved(cfg.model_config(), lambda e: 3, val) == cfg
    # The checkpoints keep the same.
    for name in ("last.safetensors", "final.safetensors"):
        assert read_checkpoint(out / name).extra["train_config"] == recorded, name


def test_learning_rate_schedules():
    cfg = TrainConfig("d", "o", max_steps=100, warmup_steps=10, lr=1e-3,
                      min_lr_ratio=0.0).lr_schedule()
    assert learning_rate(0, cfg, 100) == pytest.approx(1e-4)
    assert learning_rate(9, cfg, 100) == pytest.approx(1e-3)
    assert learning_rate(10, cfg, 100) == pytest.approx(1e-3)
    assert learning_rate(55, cfg, 100) == pytest.approx(0.5e-3)
    assert learning_rate(100, cfg, 100) == pytest.approx(0.0, abs=1e-12)
    step = TrainConfig("d", "o", max_steps=90, warmup_steps=0, schedule="step",
                       step_gamma=0.5).lr_schedule()
    assert [learning_rate(s, step, 90) for s in (0, 29, 30, 60)] == pytest.approx(
        [1e-3, 1e-3, 5e-4, 2.5e-4])
    const = TrainConfig("d", "o", epochs=1, warmup_steps=0, schedule="constant")
    assert learning_rate(1000, const.lr_schedule(), 5) == 1e-3


def test_config_validation_and_json_round_trip():
    cfg = TrainConfig("d", "o", epochs=2, image_size=[60, 80])
    assert cfg.image_size == (60, 80)
    assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    for bad in ({}, {"max_steps": 0}, {"max_steps": 1, "stage": "recon"},
                {"max_steps": 1, "lr": -1.0}, {"max_steps": 1, "accumulation_steps": 0},
                {"max_steps": 1, "time_budget_s": 0.0}):
        with pytest.raises(ValueError):
            TrainConfig("d", "o", **bad)
    with pytest.raises(ValueError, match="unknown"):
        TrainConfig.from_dict({"data_dir": "d", "out_dir": "o", "max_steps": 1, "x": 1})


def test_two_stages_freeze_the_depth_prior(data, tmp_path):
    s1 = train(TrainConfig(str(data), str(tmp_path / "s1"), preset="tiny",
                           stage="depth_prior", max_steps=3, warmup_steps=1, threads=1,
                           progress=False))
    assert s1.stopped == "done" and s1.final is not None
    # The depth prior's loss and the two cues' (the tiny preset has both; the tiny
    # dataset has depth and label images).
    assert set(s1.last_losses) == {"depth", "depth_cue", "semantic_cue", "total"}
    for name in ("train.csv", "val.csv", "curves.png", "config.json", "train_config.json",
                 "last.safetensors", "final.safetensors"):
        assert (tmp_path / "s1" / name).is_file(), name
    assert ModelConfig.from_dict(json.loads((tmp_path / "s1" / "config.json").read_text())
                                 ) == get_preset("tiny")
    assert cv2.imread(str(tmp_path / "s1" / "curves.png")) is not None
    stage1, _, _ = load_checkpoint(s1.final)
    torch.manual_seed(0)
    untrained = EPRecon(get_preset("tiny"))
    # Stage 1 trains the backbone, the depth prior and the cues' image heads only.
    sd1, sd0 = stage1.state_dict(), untrained.state_dict()
    view_head = "panoptic.view_head."
    assert all(torch.equal(sd1[k], sd0[k]) for k in sd0 if k.startswith(("recon.",
                                                                          "panoptic."))
               and not k.startswith(view_head))
    assert not all(torch.equal(sd1[k], sd0[k]) for k in sd0 if k.startswith(view_head))
    assert not all(torch.equal(sd1[k], sd0[k]) for k in sd0 if k.startswith("depth_prior."))
    assert not all(torch.equal(sd1[k], sd0[k]) for k in sd0 if k.startswith("depth_head."))

    s2 = train(TrainConfig(str(data), str(tmp_path / "s2"), preset="tiny", stage="all",
                           init=str(s1.final), max_steps=2, warmup_steps=1, threads=1,
                           progress=False))
    assert "occ" in s2.last_losses and "pan_mask" in s2.last_losses
    assert "depth_cue" in s2.last_losses and "semantic_cue" in s2.last_losses
    stage2, _, _ = load_checkpoint(s2.final)
    sd2 = stage2.state_dict()
    prior = [k for k in sd1 if k.startswith("depth_prior.")]
    # Frozen: weights and BatchNorm statistics (eval mode) are stage 1's, bit for bit.
    assert any("running_mean" in k for k in prior)
    assert all(torch.equal(sd2[k], sd1[k]) for k in prior)
    assert not all(torch.equal(sd2[k], sd1[k]) for k in sd1 if k.startswith("backbone."))

    # The semantic cue's head alone, from stage 2's file: nothing else moves.
    s3 = train(TrainConfig(str(data), str(tmp_path / "s3"), preset="tiny",
                           stage="semantic_cue", init=str(s2.final), max_steps=2,
                           warmup_steps=1, threads=1, progress=False))
    assert set(s3.last_losses) == {"semantic_cue", "total"}
    sd3 = load_checkpoint(s3.final)[0].state_dict()
    assert all(torch.equal(sd3[k], sd2[k]) for k in sd2 if not k.startswith(view_head))
    assert not all(torch.equal(sd3[k], sd2[k]) for k in sd2 if k.startswith(view_head))
    assert not all(torch.equal(sd2[k], sd1[k]) for k in sd1 if k.startswith("recon."))
    # The panoptic head's queries alone: nothing else moves, the semantic head included.
    s4 = train(TrainConfig(str(data), str(tmp_path / "s4"), preset="tiny", stage="queries",
                           init=str(s2.final), max_steps=2, warmup_steps=1, threads=1,
                           progress=False))
    assert "pan_mask" in s4.last_losses and "pan_cls" in s4.last_losses
    net4 = load_checkpoint(s4.final)[0]
    sd4 = net4.state_dict()
    names = {id(p): n for n, p in net4.named_parameters()}
    query = {names[id(p)] for p in net4.panoptic.query_parameters()}
    assert query and all(k.startswith("panoptic.") for k in query)
    assert not any(k.startswith(("panoptic.semantic_head", view_head)) for k in query)
    assert all(torch.equal(sd4[k], sd2[k]) for k in sd2 if k not in query)
    assert not all(torch.equal(sd4[k], sd2[k]) for k in query)
    # Table V's "panoptic from voxels": the whole panoptic head retrained without the
    # image features, from stage 2's file; nothing outside the head moves.
    s5 = train(TrainConfig(str(data), str(tmp_path / "s5"), preset="tiny", stage="panoptic",
                           features_from="voxels", init=str(s2.final), max_steps=2,
                           warmup_steps=1, threads=1, progress=False))
    assert "pan_sem" in s5.last_losses and "semantic_cue" not in s5.last_losses
    net5, cfg5, _ = load_checkpoint(s5.final)
    assert cfg5.panoptic.features_from == "voxels" and net5.panoptic.view_head is None
    sd5 = net5.state_dict()
    assert not any(k.startswith(("panoptic.image_attn.", view_head)) for k in sd5)
    assert all(torch.equal(sd5[k], sd2[k]) for k in sd5 if not k.startswith("panoptic."))
    assert not all(torch.equal(sd5[k], sd2[k]) for k in sd5
                   if k.startswith("panoptic.semantic_head."))
    # A stage-1 run folder cannot be resumed as stage 2.
    with pytest.raises(CheckpointError, match="stage"):
        train(TrainConfig(str(data), str(tmp_path / "s1"), preset="tiny", stage="all",
                          max_steps=4, threads=1, progress=False))


def test_resume_after_a_signal_is_bit_identical(data, tmp_path, baseline):
    def stop_at_step_2(model, dataset, step):
        if step == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # handled: stop at the next step boundary
        return {}

    out = tmp_path / "b"
    first = train(TrainConfig(str(data), str(out), **RUN), stop_at_step_2)
    assert first.stopped == "signal" and first.step == 2 and first.final is None
    # Stopped inside a scene: its carried state is in the checkpoint.
    meta = read_checkpoint(out / "last.safetensors").extra["train"]
    assert (meta["epoch"], meta["position"], meta["recon_levels"]) == (0, 4, [3])
    second = train(TrainConfig(str(data), str(out), **RUN))
    assert second.resumed_from == 2 and second.stopped == "done" and second.steps_run == 3
    _same_run(baseline, second)


_KILL_SCRIPT = """
import json, os, signal, sys
import torch
torch.set_num_threads(1)
from eprecon.train.fragments import TrainConfig, train

def die(model, dataset, step):
    if step == 3:
        os.kill(os.getpid(), signal.SIGKILL)  # no clean-up at all
    return {}

train(TrainConfig.from_dict(json.loads(sys.argv[1])), die)
"""


def test_resume_after_a_kill_is_bit_identical(data, tmp_path, baseline):
    out = tmp_path / "k"
    cfg = TrainConfig(str(data), str(out), **RUN)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", _KILL_SCRIPT, json.dumps(cfg.to_dict())],
                          env=env, capture_output=True, text=True, timeout=120,
                          cwd=os.path.dirname(os.path.dirname(os.path.dirname(__file__))))
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    # Killed at step 3 after its log row, before its checkpoint: the resume drops that row.
    assert read_checkpoint(out / "last.safetensors").extra["train"]["step"] == 2
    assert len(_rows(out / "train.csv")) == 3
    resumed = train(cfg)
    assert resumed.resumed_from == 2 and resumed.stopped == "done"
    _same_run(baseline, resumed)
    assert not list(out.glob(".*.tmp"))


def test_time_budget_stops_with_a_checkpoint_and_resumes(data, tmp_path, baseline):
    budget = 3.0
    t0 = time.monotonic()

    def slow_validation(model, dataset, step):
        if step == 2:  # make the run overrun its budget here, whatever the machine
            time.sleep(max(0.0, budget - (time.monotonic() - t0)) + 0.05)
        return {}

    out = tmp_path / "t"
    first = train(TrainConfig(str(data), str(out), **RUN, time_budget_s=budget),
                  slow_validation)
    assert first.stopped == "time_budget" and 0 <= first.step <= 2
    assert first.seconds < budget + 2.0
    assert (out / "last.safetensors").is_file()
    second = train(TrainConfig(str(data), str(out), **RUN))
    assert second.resumed_from == first.step and second.stopped == "done"
    _same_run(baseline, second)
    # A finished run started again does nothing and keeps its weights.
    again = train(TrainConfig(str(data), str(out), **RUN))
    assert again.steps_run == 0 and again.weights_sha256 == baseline.weights_sha256


def test_weights_hash_tracks_every_tensor():
    net = EPRecon(get_preset("tiny"))
    h = weights_sha256(net)
    assert h == weights_sha256(net)
    with torch.no_grad():
        next(net.parameters()).view(-1)[0] += 1e-7
    assert weights_sha256(net) != h


def test_cli_train(data, tmp_path, capsys):
    from pipeline.cli import main

    out = tmp_path / "cli"
    code = main(["train", "--data", str(data), "--out", str(out), "--preset", "tiny",
                 "--stage", "depth_prior", "--steps", "2", "--threads", "1", "--seed", "1"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "stage depth_prior: step 2 of 2 (done" in printed
    assert (out / "final.safetensors").is_file()
    # The logs as a Rerun recording too.
    assert (out / "train.rrd").is_file() and f"{out / 'train.rrd'}" in printed
    for argv in (["--out", str(out), "--steps", "1"],
                 ["--data", str(data), "--out", str(out)],
                 ["--data", str(data), "--out", str(out), "--steps", "0"],
                 ["--data", str(data), "--out", str(out), "--steps", "1", "--stage", "x"],
                 ["--data", str(data), "--out", str(out), "--steps", "1", "--preset", "x"],
                 ["--data", str(data), "--out", str(out), "--steps", "1", "--lr", "-1"],
                 ["--data", str(data), "--out", str(out), "--steps", "1", "--init", "nope"],
                 ["--data", str(data), "--out", str(out), "--steps", "1",
                  "--val-fine-thresholds", "0,x"],
                 ["--data", str(data), "--out", str(out), "--steps", "1",
                  "--val-fine-thresholds", ","],
                 ["--data", str(tmp_path / "none"), "--out", str(out), "--steps", "1"],
                 # the folder holds a stage 1 run:
                 ["--data", str(data), "--out", str(out), "--steps", "3", "--threads", "1",
                  "--preset", "tiny"]):
        assert main(["train", *argv]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("eprecon train: error: ") and "\n" not in err, err


def test_validation_scene_metrics_logged(data, tmp_path):
    from eprecon.train.validate import METRICS, scene_metrics

    out = tmp_path / "valmetrics"
    cfg = dict(RUN, max_steps=1, val_every_steps=1, accumulation_steps=1)
    result = train(TrainConfig(str(data), str(out), **cfg), scene_metrics(1))
    assert result.stopped == "done"
    rows = _rows(out / "val.csv")
    assert rows, "no validation row"
    for key in METRICS:
        value = float(rows[-1][f"metric_{key}"])
        assert np.isfinite(value) and value >= 0.0, (key, value)
    assert 0.0 <= float(rows[-1]["metric_fscore"]) <= 1.0


def test_validation_over_fine_thresholds_reports_the_best(data, tmp_path):
    from eprecon.train.dataset import FragmentDataset
    from eprecon.train.validate import scene_metrics, with_fine_threshold

    for bad in ((), (float("nan"),)):
        with pytest.raises(ValueError, match="fine_thresholds"):
            scene_metrics(1, bad)
    net = EPRecon(get_preset("tiny")).eval()
    copy = with_fine_threshold(net, -3.0)
    assert copy is not net and copy.config.recon.fine_occ_threshold == -3.0
    assert not copy.training
    assert all(torch.equal(copy.state_dict()[k], v) for k, v in net.state_dict().items())
    assert with_fine_threshold(net, 0.0) is net
    ds = FragmentDataset(data, split="val", image_size=get_preset("tiny").image_size)
    # A real sweep: the figures are one threshold's, exactly as a single-threshold run.
    per = {t: scene_metrics(1, (t,))(net, ds, 0) for t in (1e4, -1e4)}
    swept = scene_metrics(1, (1e4, -1e4))(net, ds, 0)
    assert all(per[t]["fine_threshold"] == t for t in per)
    assert swept["fine_threshold"] in per and swept == per[swept["fine_threshold"]]


def test_validation_sweep_picks_the_threshold_with_the_best_fscore(data, monkeypatch):
    import eprecon.train.validate as validate
    from eprecon.train.dataset import FragmentDataset

    # Scripted scoring: the F-score is a function of the threshold the model ran at.
    fscore = {0.0: 0.1, -2.0: 0.4, -4.0: 0.3}
    monkeypatch.setattr(validate, "predict_scene_dir",
                        lambda model, scene_dir, out: model.config.recon.fine_occ_threshold)
    monkeypatch.setattr(validate, "load_ground_truth", lambda scene_dir, config: None)
    monkeypatch.setattr(validate, "load_prediction", lambda t: t)
    monkeypatch.setattr(validate, "evaluate_prediction", lambda t, gt, config: t)
    monkeypatch.setattr(validate, "summarize",
                        lambda evals: {"fscore": fscore[evals[0]], "miou": -evals[0]})
    net = EPRecon(get_preset("tiny")).eval()
    ds = FragmentDataset(data, split="val", image_size=get_preset("tiny").image_size)
    out = validate.scene_metrics(1, (0.0, -2.0, -4.0))(net, ds, 0)
    assert out == {"fscore": 0.4, "miou": 2.0, "fine_threshold": -2.0}
    # One threshold, the model's own: no copy, no `fine_threshold` key.
    assert validate.scene_metrics(1)(net, ds, 0) == {"fscore": 0.1, "miou": 0.0}


def test_best_checkpoint_keeps_the_validation_threshold(data, tmp_path):
    scores = {1: (0.2, -1.0), 2: (0.5, -2.5)}

    def metrics(model, dataset, step):
        f, t = scores[step]
        return {"fscore": f, "fine_threshold": t}

    out = tmp_path / "thr"
    train(TrainConfig(str(data), str(out), **dict(RUN, max_steps=2, val_every_steps=1)),
          metrics)
    best = read_checkpoint(out / "best.safetensors")
    assert best.extra["train"]["step"] == 2
    assert best.config.recon.fine_occ_threshold == -2.5
    # The run's own config (and its last checkpoint) are unchanged: training shifts nothing.
    assert read_checkpoint(out / "last.safetensors").config.recon.fine_occ_threshold == 0.0
    assert float(_rows(out / "val.csv")[-1]["metric_fine_threshold"]) == -2.5


def test_best_validation_weights_are_kept_across_a_resume(data, tmp_path):
    # Validation at steps 2, 3, 4, 5 with scripted F-scores: the best is step 3's, and a
    # resumed run (stopped after step 3) keeps it against the later, worse ones.
    scores = {2: 0.2, 3: 0.5, 4: 0.3, 5: 0.4}

    def metrics(model, dataset, step):
        return {"fscore": scores[step]}

    def stop_after_3(model, dataset, step):
        if step == 3:
            os.kill(os.getpid(), signal.SIGTERM)
        return metrics(model, dataset, step)

    out = tmp_path / "run"
    first = train(TrainConfig(str(data), str(out), **RUN), stop_after_3)
    assert first.stopped != "done"
    best = read_checkpoint(out / "best.safetensors")
    assert best.extra["train"]["step"] == 3 and best.extra["best_score"] == 0.5
    step3 = load_checkpoint(out / "best.safetensors")[0].state_dict()
    result = train(TrainConfig(str(data), str(out), **RUN), metrics)
    assert result.stopped == "done" and result.step == 5
    best = read_checkpoint(out / "best.safetensors")
    assert best.extra["train"]["step"] == 3
    kept = load_checkpoint(out / "best.safetensors")[0].state_dict()
    assert all(torch.equal(kept[k], v) for k, v in step3.items())
    # Without scored scenes the lowest validation loss wins.
    plain = train(TrainConfig(str(data), str(tmp_path / "plain"), **dict(RUN, max_steps=2,
                                                                           val_every_steps=1)))
    rows = _rows(plain.out_dir / "val.csv")
    lowest = min(rows, key=lambda r: float(r["total"]))
    best = read_checkpoint(plain.out_dir / "best.safetensors")
    assert best.extra["train"]["step"] == int(lowest["step"])
