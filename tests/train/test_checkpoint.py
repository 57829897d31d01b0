"""Checkpoints: one safetensors file, round trips, atomic writes, one-line errors."""

from __future__ import annotations

import dataclasses
import json
import os
import struct

import pytest
import torch

from eprecon.model.checkpoint import (
    CONFIG_KEY,
    CheckpointError,
    load_checkpoint,
    load_optimizer_state,
    load_weights,
    read_checkpoint,
    save_checkpoint,
)
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset


def _trained_pair(steps: int = 2) -> tuple[EPRecon, torch.optim.Optimizer]:
    torch.manual_seed(0)
    net = EPRecon(get_preset("tiny"))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        for p in net.parameters():
            p.grad = torch.randn(p.shape, generator=g)
        opt.step()
    return net, opt


def test_round_trip_weights_config_extra_and_optimizer(tmp_path):
    net, opt = _trained_pair()
    extra = {"step": 7, "epoch": 1, "stage": "all", "rng": torch.get_rng_state().tolist(),
             "losses": {"total": 1.5}}
    state = {"recon.0.0.coords": torch.zeros((0, 3), dtype=torch.int64),
             "recon.0.0.feats": torch.arange(6.0).reshape(2, 3)}
    path = save_checkpoint(tmp_path / "c.safetensors", net, net.config, opt, extra, state)
    assert [p.name for p in tmp_path.iterdir()] == ["c.safetensors"]  # no temporary left

    model, config, got = load_checkpoint(path)
    assert config == net.config and got == extra and not model.training
    for (k, a), (_, b) in zip(net.state_dict().items(), model.state_dict().items()):
        assert torch.equal(a, b), k

    ckpt = read_checkpoint(path)
    assert torch.equal(ckpt.extra_tensors["recon.0.0.feats"], state["recon.0.0.feats"])
    assert ckpt.extra_tensors["recon.0.0.coords"].shape == (0, 3)
    fresh = EPRecon(get_preset("tiny"))
    assert load_weights(fresh, path) == net.config
    opt2 = torch.optim.AdamW(fresh.parameters(), lr=1e-3)
    load_optimizer_state(opt2, ckpt)
    a, b = opt.state_dict(), opt2.state_dict()
    assert a["param_groups"] == b["param_groups"]
    for pid, entries in a["state"].items():
        for name, value in entries.items():
            assert torch.equal(value, b["state"][pid][name]), (pid, name)


def test_file_is_plain_safetensors_with_json_metadata(tmp_path):
    net, opt = _trained_pair(1)
    path = save_checkpoint(tmp_path / "c.safetensors", net, net.config, opt, {"step": 1})
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])  # plain JSON: nothing pickled
    meta = header.pop("__metadata__")
    assert meta["format"] == "eprecon-checkpoint"
    assert json.loads(meta[CONFIG_KEY])["name"] == "tiny"
    assert json.loads(meta["eprecon_extra"]) == {"step": 1}
    names = set(header)
    assert set(net.state_dict()) <= names
    assert any(k.startswith("optim.") for k in names)
    assert all(k in net.state_dict() or k.startswith("optim.") for k in names)


def test_failed_write_keeps_the_previous_file(tmp_path, monkeypatch):
    net, _ = _trained_pair(0)
    path = save_checkpoint(tmp_path / "c.safetensors", net, net.config, None, {"step": 1})
    before = path.read_bytes()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        save_checkpoint(path, net, net.config, None, {"step": 2})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["c.safetensors"]


def test_extra_must_be_json(tmp_path):
    net, _ = _trained_pair(0)
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(tmp_path / "c.safetensors", net, net.config, None, {"x": object()})
    with pytest.raises(ValueError, match="JSON"):
        save_checkpoint(tmp_path / "c.safetensors", net, net.config, None,
                        {"x": float("nan")})


def test_files_that_are_not_ours_are_one_line_errors(tmp_path):
    from safetensors.torch import save_file

    net = EPRecon(get_preset("tiny"))
    cases = {}
    cases["missing"] = tmp_path / "nope.safetensors"
    text = tmp_path / "text.safetensors"
    text.write_text("hello, not a checkpoint\n")
    cases["text"] = text
    pickled = tmp_path / "pickled.pt"
    torch.save(net.state_dict(), pickled)  # a pickle: must be refused, never unpickled
    cases["pickle"] = pickled
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign), metadata={"who": "someone else"})
    cases["foreign"] = foreign
    for name, path in cases.items():
        with pytest.raises(CheckpointError) as err:
            load_weights(net, path)
        msg = str(err.value)
        assert str(path) in msg and "\n" not in msg, (name, msg)
    with pytest.raises(CheckpointError, match="not an eprecon checkpoint"):
        read_checkpoint(foreign)


def test_shape_or_key_mismatch_names_the_file(tmp_path):
    tiny_cfg = get_preset("tiny")
    wider = dataclasses.replace(tiny_cfg, recon=dataclasses.replace(tiny_cfg.recon,
                                                                    channels=(16, 8, 4)))
    other = EPRecon(wider)
    path = save_checkpoint(tmp_path / "wider.safetensors", other, other.config)
    tiny = EPRecon(tiny_cfg)
    with pytest.raises(CheckpointError) as err:
        load_weights(tiny, path)
    msg = str(err.value)
    assert str(path) in msg and "shape mismatch" in msg and "\n" not in msg
    cpu = EPRecon(get_preset("cpu"))
    path = save_checkpoint(tmp_path / "cpu.safetensors", cpu, cpu.config)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_weights(tiny, path)
    opt = torch.optim.AdamW(tiny.parameters())
    with pytest.raises(CheckpointError, match="no optimizer state"):
        load_optimizer_state(opt, read_checkpoint(path))


def test_init_from_a_file_without_a_new_head(tmp_path):
    # A checkpoint saved before the semantic heads existed (the voxel one and the semantic
    # cue's image head): strict loading refuses it, allow_missing keeps the heads'
    # initial values and loads everything else.
    tiny_cfg = get_preset("tiny")
    assert tiny_cfg.panoptic.semantic_cue
    old_cfg = dataclasses.replace(tiny_cfg, panoptic=dataclasses.replace(
        tiny_cfg.panoptic, semantic_weight=0.0, semantic_cue=False))
    old = EPRecon(old_cfg)
    path = save_checkpoint(tmp_path / "old.safetensors", old, old.config)
    new = EPRecon(tiny_cfg)
    head = new.panoptic.semantic_head.weight.detach().clone()
    view_head = new.panoptic.view_head.net[0].weight.detach().clone()
    with pytest.raises(CheckpointError, match="missing"):
        load_weights(new, path)
    load_weights(new, path, allow_missing=True)
    assert torch.equal(new.panoptic.semantic_head.weight, head)
    assert torch.equal(new.panoptic.view_head.net[0].weight, view_head)
    for k, v in old.state_dict().items():
        assert torch.equal(new.state_dict()[k], v), k
    # Extra keys in the file are still an error.
    with pytest.raises(CheckpointError, match="unexpected"):
        load_weights(old, save_checkpoint(tmp_path / "new.safetensors", new, new.config),
                     allow_missing=True)


def test_init_from_a_file_without_the_depth_cue_computes_what_it_did(tmp_path):
    # Weights trained without the depth cue start a cue model: the input layers get zero
    # columns for the cue, so the reconstruction is the stored model's, whatever the
    # (untrained) depth head says.
    from eprecon.model.types import ReconState
    from tests.model.test_network import fragment

    tiny_cfg = get_preset("tiny")
    plain_cfg = dataclasses.replace(tiny_cfg, recon=dataclasses.replace(
        tiny_cfg.recon, depth_cue=False))
    torch.manual_seed(0)
    old = EPRecon(plain_cfg).eval()
    path = save_checkpoint(tmp_path / "plain.safetensors", old, plain_cfg)
    new = EPRecon(tiny_cfg)
    with pytest.raises(CheckpointError, match=r"shape mismatch|missing"):
        load_weights(new, path)
    load_weights(new, path, allow_missing=True)
    new.eval()
    inp = fragment()
    with torch.no_grad():
        a, _ = old(inp, ReconState())
        b, _ = new(inp, ReconState())
    assert b.depth_m is not None and a.depth_m is None
    assert a.recon.levels[0].coords.shape[0] > 0  # a comparison of something
    for la, lb in zip(a.recon.levels, b.recon.levels):
        assert torch.equal(la.coords, lb.coords)
        torch.testing.assert_close(la.occ_logits, lb.occ_logits, rtol=1e-4, atol=1e-5)
