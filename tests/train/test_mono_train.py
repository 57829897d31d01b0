"""Stage mono: the cue network trains on single views; everything else stays as it was;
a stopped run resumes to the same weights."""

from __future__ import annotations

import csv
import dataclasses
import json

import cv2
import pytest
import torch

from eprecon.data.frames import DataError
from eprecon.model.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from eprecon.model.mono import MonoConfig
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.train.mono import (
    MonoTrainConfig,
    load_views,
    mono_metrics,
    segment_colours,
    train_mono,
)
from tests.train import tiny_checkpoint, tiny_dataset

MONO = MonoConfig(image_size=(24, 32), width_mult=0.25, repeats=(1, 1, 1), hidden=8)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def init(tmp_path_factory):
    return tiny_checkpoint(tmp_path_factory)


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
    assert result.last_val["miou_2d"] >= 0 and result.last_val["step"] == 4
    # The best weights: the lowest validation loss, weighted as in training.
    losses = {int(r["step"]): float(r["depth"]) + 0.5 * float(r["semantic"]) for r in val}
    best = read_checkpoint(tmp_path / "best.safetensors").extra
    assert best["train"]["step"] == min(losses, key=losses.get)
    assert best["best_score"] == pytest.approx(-min(losses.values()), rel=1e-5)
    png = cv2.imread(str(tmp_path / "curves.png"))
    assert png is not None and png.shape[2] == 3 and (png < 250).any()
    # The run records its config resolved: the cue network it trained (given here),
    # torch's threads (given here).
    recorded = json.loads((tmp_path / "train_config.json").read_text())
    assert recorded == _cfg(data, tmp_path, init).to_dict()
    assert read_checkpoint(result.final).extra["train_config"] == recorded


def test_a_killed_run_resumes_to_the_same_weights(data, init, tmp_path):
    whole = train_mono(_cfg(data, tmp_path / "whole", init, checkpoint_every=1))

    def kill_at_step_3(msg: str) -> None:
        if msg.startswith("step 3/"):
            raise KeyboardInterrupt  # after step 3's log row, before its checkpoint

    with pytest.raises(KeyboardInterrupt):
        train_mono(_cfg(data, tmp_path / "split", init, checkpoint_every=1),
                   say=kill_at_step_3)
    assert not (tmp_path / "split" / "final.safetensors").exists()
    # Resumed with the cue network left to the run: its own, and so recorded.
    second = train_mono(_cfg(data, tmp_path / "split", init, checkpoint_every=1, mono=None))
    assert second.step == 4 and second.steps_run == 2
    recorded = json.loads((tmp_path / "split" / "train_config.json").read_text())
    assert recorded["mono"] == json.loads(json.dumps(dataclasses.asdict(MONO)))
    a, _, _ = load_checkpoint(whole.final)
    b, _, _ = load_checkpoint(second.final)
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    rows_a = list(csv.DictReader(open(tmp_path / "whole" / "train.csv")))
    rows_b = list(csv.DictReader(open(tmp_path / "split" / "train.csv")))
    drop = ("seconds",)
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
    from eprecon.train.fragments import TrainConfig, train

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


def test_segments_load_at_the_image_size_and_match_the_labels(data):
    views = load_views(data, ["scene0000_00"], (48, 64), (6, 8), segments=True)
    assert views.segments is not None and views.segments.dtype == torch.uint8
    assert views.segments.shape == (len(views), 48, 64)
    known = views.segments[views.segments != 255].long()
    assert known.numel() > 0 and int(known.max()) < 20
    # The same classes as the low-resolution targets, where those are known.
    assert set(views.labels[views.labels >= 0].unique().tolist()) <= set(known.unique().tolist())
    assert load_views(data, ["scene0000_00"], (48, 64), (6, 8)).segments is None


def test_segment_colours_known_answer():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 3, 4, 6) * 0.5
    seg = torch.zeros(3, 4, 6, dtype=torch.uint8)
    seg[:, :, 3:] = 7
    apply = torch.tensor([True, False, True])
    y = segment_colours(x, seg, apply, g, gain=0.5)
    assert y.shape == x.shape and torch.equal(y[1], x[1])
    for b in (0, 2):
        for cols in (slice(0, 3), slice(3, 6)):
            a, o = x[b, :, :, cols].reshape(3, -1), y[b, :, :, cols].reshape(3, -1)
            # One region: one permutation and one gain per channel, for all its pixels.
            ratios = []
            for c in range(3):
                src = [s for s in range(3) if torch.allclose(o[c] / a[s], (o[c] / a[s])[:1]
                                                             .expand_as(o[c]), rtol=1e-4)]
                assert src, "each output channel is one input channel, scaled"
                ratios.append(float(o[c, 0] / a[src[0], 0]))
            assert all(0.5 - 1e-5 <= r <= 1.5 + 1e-5 for r in ratios)
    # The two regions of a view are drawn independently.
    assert not torch.allclose(y[0, :, :, :3] / x[0, :, :, :3], y[0, :, :, 3:] / x[0, :, :, 3:])
    # Gain 0 with the identity's draws changes nothing but the order of the channels.
    z = segment_colours(x, seg, apply, torch.Generator().manual_seed(1), gain=0.0)
    assert torch.allclose(z.sum(1), x.sum(1), atol=1e-6)


def test_segment_colours_bad_input():
    g = torch.Generator()
    x = torch.rand(2, 3, 4, 4)
    seg = torch.zeros(2, 4, 4, dtype=torch.uint8)
    ok = torch.tensor([True, True])
    with pytest.raises(ValueError, match="images"):
        segment_colours(x[:, :2], seg, ok, g)
    with pytest.raises(ValueError, match="segments"):
        segment_colours(x, seg[:, :3], ok, g)
    with pytest.raises(ValueError, match="gain"):
        segment_colours(x, seg, ok, g, gain=1.0)
    with pytest.raises(ValueError, match=r"0\.\.255"):
        segment_colours(x, seg.long() - 1, ok, g)
    with pytest.raises(ValueError, match="segment_colour"):
        MonoTrainConfig("d", "o", segment_colour=1.5)


def test_recoloured_training_runs_and_resumes_the_same(data, init, tmp_path):
    whole = train_mono(_cfg(data, tmp_path / "a", init, segment_colour=1.0))
    first = train_mono(_cfg(data, tmp_path / "b", init, segment_colour=1.0, max_steps=2))
    assert first.step == 2
    resumed = train_mono(_cfg(data, tmp_path / "b", init, segment_colour=1.0))
    assert resumed.step == 4
    a = load_checkpoint(whole.final)[0].state_dict()
    b = load_checkpoint(resumed.final)[0].state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    plain = load_checkpoint(train_mono(_cfg(data, tmp_path / "c", init)).final)[0].state_dict()
    assert any(not torch.equal(a[k], plain[k]) for k in a if k.startswith("mono."))


def test_cli_segment_colour_bad_values_are_one_line_errors(data, init, tmp_path, capsys):
    from pipeline.cli import main

    for value in ("1.5", "-0.1", "often"):
        code = main(["train", "--data", str(data), "--out", str(tmp_path / "x"), "--stage",
                     "mono", "--init", str(init), "--steps", "2", "--segment-colour", value])
        assert code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("eprecon train: error: ") and "--segment-colour" in err
        assert "\n" not in err
    assert not (tmp_path / "x" / "last.safetensors").exists()
    for argv in (["--stage", "all", "--segment-colour", "0.5"],
                 ["--stage", "mono", "--fresh-refiner"],
                 ["--stage", "mono", "--scenes-by", f"x={init}"]):
        code = main(["train", "--data", str(data), "--out", str(tmp_path / "y"), "--init",
                     str(init), "--steps", "2", *argv])
        err = capsys.readouterr().err.strip()
        assert code == 2 and "is an option of --stage" in err and "\n" not in err, err
    for argv, said in ((["--stage", "panoptic", "--features-from", "pixels"],
                        "--features-from must be both, voxels or images, got 'pixels'"),
                       (["--stage", "mono", "--features-from", "voxels"],
                        "--features-from is an option of the fragment stages, not mono"),
                       (["--stage", "all", "--depth-prior", "--no-depth-prior"],
                        "give --depth-prior or --no-depth-prior, not both"),
                       (["--stage", "panoptic", "--depth-prior"],
                        "--depth-prior is an option of --stage all, not panoptic")):
        code = main(["train", "--data", str(data), "--out", str(tmp_path / "y"), "--init",
                     str(init), "--steps", "2", *argv])
        err = capsys.readouterr().err.strip()
        assert code == 2 and said in err and "\n" not in err, err
    assert not (tmp_path / "y").exists()


def test_a_fresh_lite0_cue_network_starts_from_imagenet(data, init, tmp_path, capsys):
    from eprecon.model.efficientnet import imagenet_name, imagenet_state_dict
    from pipeline.cli import main

    # Classes only, as the shipped file's cue network (the depth cue stays the main
    # network's, whose weights init has).
    lite = dataclasses.replace(MONO, encoder="efficientnet_lite0", depth=False)
    result = train_mono(_cfg(data, tmp_path, init, mono=lite, fresh_mono=True, max_steps=2,
                             val_every=0))
    start, _, _ = load_checkpoint(init)
    trained, cfg, _ = load_checkpoint(result.final)
    assert cfg.mono.encoder == "efficientnet_lite0"
    # Everything but the cue network is init's, bit for bit.
    for k, v in trained.state_dict().items():
        if not k.startswith("mono."):
            assert torch.equal(v, start.state_dict()[k]), k
    # The encoder started from ImageNet: its frozen batch-norm statistics (buffers,
    # never trained) are ImageNet's.
    ref = imagenet_state_dict()
    enc = trained.mono.backbone.encoder.state_dict()
    stats = [k for k in enc if k.endswith("running_var")]
    assert len(stats) == 24 and all(torch.equal(enc[k], ref[imagenet_name(k)]) for k in stats)
    with pytest.raises(ValueError, match="fresh_mono"):
        MonoTrainConfig("d", "o", fresh_mono=True)
    # The CLI: only stage mono takes --mono-encoder; a bad encoder is one line.
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "x"), "--stage", "all",
                 "--mono-encoder", "efficientnet_lite0"]) == 2
    assert "--mono-encoder is an option of --stage mono" in capsys.readouterr().err
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "y"), "--stage", "mono",
                 "--init", str(init), "--steps", "1", "--mono-encoder", "resnet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--mono-encoder" in err and "resnet" in err


def test_mono_encoder_keeps_the_cue_network_the_init_expects(data, tmp_path, capsys):
    from pipeline.cli import main

    # A network whose cue network gives classes only (the depth cue is the main
    # network's), as the shipped file's: a new encoder must not add a depth head.
    classes_only = dataclasses.replace(MONO, depth=False)
    cfg = dataclasses.replace(get_preset("tiny"), mono=classes_only)
    torch.manual_seed(0)
    init = save_checkpoint(tmp_path / "init.safetensors", EPRecon(cfg).eval(), cfg)
    out = tmp_path / "run"
    assert main(["train", "--data", str(data), "--out", str(out), "--stage", "mono",
                 "--init", str(init), "--steps", "1", "--batch-size", "2",
                 "--mono-encoder", "efficientnet_lite0"]) == 0, capsys.readouterr().err
    _, trained, _ = load_checkpoint(out / "final.safetensors")
    assert trained.mono == dataclasses.replace(classes_only, encoder="efficientnet_lite0")
