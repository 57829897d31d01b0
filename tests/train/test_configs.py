"""The training configs: their choices checked in one line naming the field, and every
None that depends on something else (the model, the data, torch) spelled out by
`resolved`, which changes nothing about the run and resolves to itself."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from eprecon.model.mono import MonoConfig
from eprecon.model.presets import get_preset
from eprecon.model.refiner import RefinerConfig
from eprecon.train.fragments import STAGES, TrainConfig
from eprecon.train.mono import MonoTrainConfig
from eprecon.train.refiner import RefinerTrainConfig
from eprecon.train.schedule import SCHEDULES, LrSchedule, learning_rate
from eprecon.train.trainer import RunSettings, Stage

TINY = get_preset("tiny")


def _epoch_steps(e: int) -> int:
    """Epochs of 3, 4, 3, 4, ... steps (as a shuffled, rank-cut order may give)."""
    return 3 + e % 2


@pytest.mark.parametrize("make, field, value", [
    (lambda v: TrainConfig("d", "o", max_steps=1, stage=v), "TrainConfig.stage", "recon"),
    (lambda v: TrainConfig("d", "o", max_steps=1, schedule=v), "TrainConfig.schedule",
     "linear"),
    (lambda v: TrainConfig("d", "o", max_steps=1, device=v), "TrainConfig.device", "gpu"),
    (lambda v: LrSchedule(1e-3, kind=v), "LrSchedule.kind", "Cosine"),
    (lambda v: RunSettings("o", "toy", LrSchedule(1e-3), device=v), "RunSettings.device",
     "cuda:0"),
])
def test_choices_are_one_line_errors_naming_the_field(make, field, value):
    with pytest.raises(ValueError) as err:
        make(value)
    msg = str(err.value)
    assert msg.startswith(f"{field} must be ") and repr(value) in msg and "\n" not in msg


def test_the_choices_constants_are_the_literals():
    assert STAGES == ("depth_prior", "all", "semantic_cue", "queries", "panoptic")
    assert SCHEDULES == ("cosine", "step", "constant")
    for stage in STAGES:
        TrainConfig("d", "o", max_steps=1, stage=stage)
    for kind in SCHEDULES:
        LrSchedule(1e-3, kind=kind)


def test_lr_schedule_resolves_the_step_period():
    step = LrSchedule(1e-3, 2, "step", step_gamma=0.5)
    r = step.resolved(10)
    assert r.step_every == 4 and r.resolved(10) == r  # ceil(10 / 3)
    assert step.resolved(2).step_every == 1
    assert [learning_rate(s, step, 10) for s in range(12)] == [
        learning_rate(s, r, 10) for s in range(12)]
    given = LrSchedule(1e-3, kind="step", step_every=7)
    assert given.resolved(10) == given
    # The other kinds do not use the period: nothing to spell out.
    cosine = LrSchedule(1e-3)
    assert cosine.resolved(10) == cosine and cosine.resolved(10).step_every is None
    with pytest.raises(ValueError, match="step_every"):
        LrSchedule(1e-3, kind="step", step_every=0)


def test_run_settings_resolve_threads_and_schedule():
    s = RunSettings("o", "toy", LrSchedule(1e-3, kind="step"))
    r = s.resolved(30)
    assert r.threads == torch.get_num_threads() and r.schedule.step_every == 10
    assert r.resolved(30) == r
    assert RunSettings("o", "toy", LrSchedule(1e-3), threads=3).resolved(30).threads == 3


@pytest.mark.parametrize("epochs, max_steps, want", [
    (None, 8, (3, 8)),     # 3 + 4 < 8 <= 3 + 4 + 3: the run reaches into a third epoch
    (None, 7, (2, 7)),
    (2, None, (2, 7)),
    (2, 100, (2, 7)),      # the epochs end first
    (5, 4, (5, 4)),        # the steps end first
])
def test_train_length_is_resolved_to_steps_and_epochs(epochs, max_steps, want):
    cfg = TrainConfig("d", "o", epochs=epochs, max_steps=max_steps)
    r = cfg.resolved(TINY, _epoch_steps, None)
    assert (r.epochs, r.max_steps) == want
    assert r.resolved(TINY, _epoch_steps, None) == r


def test_an_epoch_without_steps_is_refused():
    with pytest.raises(ValueError, match="no steps"):
        TrainConfig("d", "o", epochs=2).resolved(TINY, lambda e: 0, None)


def test_train_config_resolved_spells_out_every_dependent_none():
    cfg = TrainConfig("d", "o", preset="tiny", max_steps=9, schedule="step")
    r = cfg.resolved(cfg.model_config(), _epoch_steps, 12)
    assert r.image_size == TINY.image_size and r.use_depth_prior is TINY.use_depth_prior
    assert r.freeze_depth_prior is False  # stage all without init
    assert (r.epochs, r.max_steps, r.step_every) == (3, 9, 3)
    assert r.threads == torch.get_num_threads() and r.val_max_fragments == 12
    assert r.model_config() == cfg.model_config()
    assert r.lr_schedule() == cfg.lr_schedule().resolved(9)
    assert r.resolved(r.model_config(), _epoch_steps, 12) == r
    assert TrainConfig.from_dict(json.loads(json.dumps(r.to_dict()))) == r
    # Given values stay as given; a process that does not validate keeps the cap's None.
    given = dataclasses.replace(cfg, image_size=(24, 32), use_depth_prior=False,
                                step_every=5, threads=1, val_max_fragments=2)
    g = given.resolved(given.model_config(), _epoch_steps, 12)
    assert (g.image_size, g.use_depth_prior, g.step_every, g.threads,
            g.val_max_fragments) == ((24, 32), False, 5, 1, 2)
    assert g.model_config().image_size == (24, 32)
    assert cfg.resolved(TINY, _epoch_steps, None).val_max_fragments is None
    # The cosine schedule has no period to spell out.
    assert dataclasses.replace(cfg, schedule="cosine").resolved(
        TINY, _epoch_steps, 12).step_every is None


@pytest.mark.parametrize("stage, init, given, want", [
    ("all", None, None, False),
    ("all", "s1.safetensors", None, True),
    ("all", "s1.safetensors", False, False),
    ("depth_prior", None, None, False),
    ("depth_prior", "x.safetensors", None, False),
    ("semantic_cue", "s2.safetensors", None, True),
    ("queries", "s2.safetensors", None, True),
    ("panoptic", "s2.safetensors", None, True),
])
def test_freeze_depth_prior_is_resolved_per_stage(stage, init, given, want):
    cfg = TrainConfig("d", "o", max_steps=1, stage=stage, init=init,
                      freeze_depth_prior=given)
    assert cfg.resolved(TINY, _epoch_steps, None).freeze_depth_prior is want


def test_mono_config_resolves_the_cue_network_it_trains():
    mine = MonoConfig(image_size=(24, 32), width_mult=0.25, repeats=(1, 1, 1), hidden=8)
    theirs = dataclasses.replace(mine, hidden=16)
    cfg = MonoTrainConfig("d", "o", preset="tiny", mono=mine)
    # The network started from keeps its own cue network; else the one given.
    assert cfg.resolved(dataclasses.replace(TINY, mono=theirs)).mono == theirs
    r = cfg.resolved(TINY)
    assert r.mono == mine and r.threads == torch.get_num_threads()
    assert r.resolved(TINY) == r
    # Neither: the preset's (the cpu preset has one), else the default.
    cpu = get_preset("cpu")
    assert MonoTrainConfig("d", "o", preset="cpu").resolved(TINY).mono == cpu.mono
    assert MonoTrainConfig("d", "o", preset="tiny").resolved(TINY).mono == MonoConfig()
    assert r.to_dict()["mono"] == json.loads(json.dumps(dataclasses.asdict(mine)))


def test_refiner_config_resolves_the_refiner_it_trains():
    small = RefinerConfig(hidden=16)
    ensemble = dataclasses.replace(RefinerConfig(hidden=8), members=3)
    cfg = RefinerTrainConfig("d", "o", "init.safetensors")
    assert cfg.resolved(TINY, resumed=False).refiner == RefinerConfig()
    # An init with a refiner: its sizes, as a single one (an ensemble's member's).
    with_ensemble = dataclasses.replace(TINY, refiner=ensemble)
    assert cfg.resolved(with_ensemble, False).refiner == dataclasses.replace(ensemble,
                                                                             members=1)
    given = dataclasses.replace(cfg, refiner=small, threads=2)
    r = given.resolved(with_ensemble, False)
    assert (r.refiner, r.threads) == (small, 2) and r.resolved(with_ensemble, False) == r
    # Resuming: the run's own refiner, whatever the config says.
    own = dataclasses.replace(TINY, refiner=RefinerConfig(hidden=24))
    assert given.resolved(own, resumed=True).refiner == own.refiner
    assert cfg.resolved(TINY, False).threads == torch.get_num_threads()
    with pytest.raises(ValueError, match="no refiner"):
        cfg.resolved(TINY, resumed=True)


def test_stage_curve_losses():
    class Some(Stage):
        train_curves = ("total", "occ")

    losses = ["total", "depth", "occ", "tsdf"]
    assert Stage().curve_losses(losses) == losses
    assert Some().curve_losses(losses) == ["total", "occ"]
    assert Stage().run_config() == {}


def test_lengths_resolve_exactly_as_the_loop_counts():
    # Whatever the epoch sizes, the resolved length is the steps the epochs give, cut at
    # max_steps, and the resolved epochs are the fewest that reach it.
    sizes = [2, 5, 1, 3]
    for steps in range(1, sum(sizes) + 1):
        r = TrainConfig("d", "o", max_steps=steps).resolved(TINY, lambda e: sizes[e], None)
        reached = [sum(sizes[:k]) for k in range(len(sizes) + 1)]
        assert r.max_steps == steps
        assert r.epochs == next(k for k, n in enumerate(reached) if n >= steps)
    for epochs in range(1, len(sizes) + 1):
        r = TrainConfig("d", "o", epochs=epochs).resolved(TINY, lambda e: sizes[e], None)
        assert r.max_steps == sum(sizes[:epochs]) and r.epochs == epochs
