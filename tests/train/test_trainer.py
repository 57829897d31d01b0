"""The training loop every stage shares, on a toy stage (one weight matrix of the tiny
network, random batches): log windows, exact resume after a signal, the best weights,
refusals."""

from __future__ import annotations

import csv
import json
import os
import signal

import pytest
import torch

from eprecon.model.checkpoint import CheckpointError, load_weights, read_checkpoint
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.train import trainer
from eprecon.train.ddp import DistInfo
from eprecon.train.trainer import LrSchedule, RunSettings, Stage, run_training


class ToyStage(Stage):
    """Fits the semantic head's weights W so that x @ W.T is 1 for random x."""

    title = "toy"
    val_curves = (("err", "val err", 1.0),)

    def __init__(self, ctx, hook=None, steps=6):
        cfg = get_preset("tiny")
        torch.manual_seed(0)
        self.model, self.model_config = EPRecon(cfg), cfg
        if ctx.resume is not None:
            load_weights(self.model, ctx.resume.path)
        self.model.requires_grad_(False)
        self.w = self.model.panoptic.semantic_head.weight
        self.w.requires_grad_(True)
        self.gen = torch.Generator().manual_seed(0)
        self.hook, self.steps = hook, steps

    def total_steps(self):
        return self.steps

    def step(self, step):
        x = torch.randn(4, self.w.shape[1], generator=self.gen)
        loss = ((x @ self.w.T) - 1).pow(2).mean()
        loss.backward()
        return {"total": loss.detach(), "x": x.abs().mean()}, False

    def validate(self, step):
        row = {"err": float((self.w.detach().sum(1) - 1).abs().mean())}
        if self.hook is not None:
            row.update(self.hook(step))
        return row

    def best_score(self, row):
        return -row["err"]

    def state_tensors(self):
        return {"gen": self.gen.get_state()}

    def restore(self, meta, tensors):
        self.gen.set_state(tensors["gen"])


def _settings(out, **kw):
    base = dict(out_dir=str(out), stage="toy", schedule=LrSchedule(0.05, 1),
                checkpoint_every=1, val_every=2, log_every=1)
    base.update(kw)
    return RunSettings(**base)


def _rows(path, drop=("seconds",)):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


def test_rows_are_means_over_the_log_window(tmp_path):
    every = run_training(_settings(tmp_path / "a"), lambda ctx: ToyStage(ctx, steps=5))
    windowed = run_training(_settings(tmp_path / "b", log_every=2),
                            lambda ctx: ToyStage(ctx, steps=5))
    assert windowed.weights_sha256 == every.weights_sha256
    a, b = _rows(tmp_path / "a" / "train.csv"), _rows(tmp_path / "b" / "train.csv")
    assert list(a[0]) == ["step", "lr", "grad_norm", "total", "x"]
    assert [int(r["step"]) for r in a] == [1, 2, 3, 4, 5]
    assert [int(r["step"]) for r in b] == [2, 4, 5]  # and the last step
    for row, steps in zip(b, ((0, 1), (2, 3), (4,))):
        for key in ("total", "x", "grad_norm"):
            want = sum(float(a[i][key]) for i in steps) / len(steps)
            assert float(row[key]) == pytest.approx(want, rel=1e-5), (key, steps)
        assert row["lr"] == a[steps[-1]]["lr"]
    assert [int(r["step"]) for r in _rows(tmp_path / "a" / "val.csv")] == [2, 4, 5]
    for name in ("last.safetensors", "final.safetensors", "best.safetensors", "curves.png",
                 "config.json", "train_config.json"):
        assert (tmp_path / "a" / name).is_file(), name


def test_a_signal_stops_with_a_checkpoint_and_the_resume_is_exact(tmp_path):
    whole = run_training(_settings(tmp_path / "whole"), lambda ctx: ToyStage(ctx))

    def term_at_4(step):
        if step == 4:
            os.kill(os.getpid(), signal.SIGTERM)  # handled: stop at the next boundary
        return {}

    out = tmp_path / "split"
    first = run_training(_settings(out), lambda ctx: ToyStage(ctx, term_at_4))
    assert first.stopped == "signal" and first.step == 4 and first.final is None
    assert read_checkpoint(out / "last.safetensors").extra["train"]["step"] == 4
    second = run_training(_settings(out), lambda ctx: ToyStage(ctx))
    assert second.resumed_from == 4 and second.steps_run == 2 and second.stopped == "done"
    assert second.weights_sha256 == whole.weights_sha256
    assert _rows(out / "train.csv") == _rows(tmp_path / "whole" / "train.csv")
    assert _rows(out / "val.csv") == _rows(tmp_path / "whole" / "val.csv")


def test_the_stage_s_resolved_config_is_recorded(tmp_path):
    class Configured(ToyStage):
        def run_config(self):
            return {"steps": self.steps, "threads": torch.get_num_threads()}

    run_training(_settings(tmp_path), lambda ctx: Configured(ctx, steps=2))
    want = {"steps": 2, "threads": torch.get_num_threads()}
    assert json.loads((tmp_path / "train_config.json").read_text()) == want
    for name in ("last.safetensors", "final.safetensors"):
        assert read_checkpoint(tmp_path / name).extra["train_config"] == want, name


def test_the_best_validation_is_kept(tmp_path):
    errs = iter([0.5, 0.2, 0.4])

    class Scripted(ToyStage):
        def validate(self, step):
            return {"err": next(errs)}

    run_training(_settings(tmp_path), lambda ctx: Scripted(ctx))
    best = read_checkpoint(tmp_path / "best.safetensors")
    assert best.extra["train"]["step"] == 4 and best.extra["best_score"] == -0.2


def test_refusals(tmp_path, monkeypatch):
    run_training(_settings(tmp_path, stage="toy"), lambda ctx: ToyStage(ctx, steps=1))
    with pytest.raises(CheckpointError, match="stage 'toy' run, not 'other'"):
        run_training(_settings(tmp_path, stage="other"), lambda ctx: ToyStage(ctx))
    # A stage that is not data-parallel refuses a second process before it is built.
    monkeypatch.setattr(trainer, "init_distributed", lambda device: DistInfo(0, 2, 0, False))
    with pytest.raises(ValueError, match="one process"):
        run_training(_settings(tmp_path / "ddp"), lambda ctx: pytest.fail("built"))
    assert not (tmp_path / "ddp").exists()
