"""Checkpoints' configs across schema versions: the files written before the version was
recorded (version 1, among them the shipped weights and the golden's network) load as
they did; new files record the version and name every field."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from eprecon.model import migrate as migrate_module
from eprecon.model.checkpoint import (
    CONFIG_KEY,
    CONFIG_VERSION_KEY,
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from eprecon.model.migrate import CONFIG_VERSION, migrate
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.presets import get_preset

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "weights" / "eprecon_cpu.safetensors"
GOLDEN = ROOT / "recordings" / "golden" / "tiny.safetensors"


def _metadata(path: Path) -> dict[str, str]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata())


def _rewrite(src: Path, dst: Path, metadata: dict[str, str]) -> Path:
    """`src`'s tensors with other metadata."""
    from safetensors.torch import load_file, save_file

    save_file(load_file(str(src)), str(dst), metadata=metadata)
    return dst


def test_the_shipped_file_is_of_the_current_version_and_skips_the_queries():
    meta = _metadata(SHIPPED)
    assert meta[CONFIG_VERSION_KEY] == str(CONFIG_VERSION)
    config = read_checkpoint(SHIPPED).config
    assert config.panoptic.run_queries is False and config.panoptic.semantic_from == "voxels"


@pytest.mark.parametrize("path", [GOLDEN], ids=["golden"])
def test_files_of_version_1_load_as_they_did(path):
    meta = _metadata(path)
    assert CONFIG_VERSION_KEY not in meta  # version 1
    # What loading gave before versions: missing fields took the defaults.
    before = ModelConfig.from_dict(json.loads(meta[CONFIG_KEY]))
    ckpt = read_checkpoint(path)
    assert ckpt.config == before
    net, config, _ = load_checkpoint(path)
    assert config == before and isinstance(net, EPRecon)


def test_new_files_record_the_version_and_every_field(tmp_path):
    cfg = get_preset("tiny")
    path = save_checkpoint(tmp_path / "a.safetensors", EPRecon(cfg), cfg)
    meta = _metadata(path)
    assert meta[CONFIG_VERSION_KEY] == str(CONFIG_VERSION) and meta["format_version"] == "1"
    assert read_checkpoint(path).config == cfg
    # A file of the current version must name every field: a missing one is not
    # guessed from today's defaults.
    data = json.loads(meta[CONFIG_KEY])
    del data["recon"]["depth_cue"]
    bad = _rewrite(path, tmp_path / "b.safetensors", {**meta, CONFIG_KEY: json.dumps(data)})
    with pytest.raises(CheckpointError, match=r"ReconConfig: missing keys \['depth_cue'\]"):
        read_checkpoint(bad)
    # The same config without the key is version 1, whose files lacked fields added
    # while it was current: the field's value then is the one its absence meant.
    v1 = {k: v for k, v in meta.items() if k != CONFIG_VERSION_KEY}
    old = _rewrite(path, tmp_path / "c.safetensors", {**v1, CONFIG_KEY: json.dumps(data)})
    assert read_checkpoint(old).config.recon.depth_cue is False


def test_a_version_this_code_does_not_read_is_a_one_line_error(tmp_path):
    meta = _metadata(GOLDEN)
    for version, match in ((str(CONFIG_VERSION + 1), "newer than this eprecon reads"),
                           ("two", "not an integer"), ("0", "not an integer")):
        path = _rewrite(GOLDEN, tmp_path / f"v{version}.safetensors",
                        {**meta, CONFIG_VERSION_KEY: version})
        with pytest.raises(CheckpointError, match=match) as err:
            read_checkpoint(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_a_bad_choice_in_a_files_config_is_a_one_line_error(tmp_path):
    meta = _metadata(GOLDEN)
    data = json.loads(meta[CONFIG_KEY])
    data["backbone"]["norm"] = "layer"
    path = _rewrite(GOLDEN, tmp_path / "bad.safetensors", {**meta, CONFIG_KEY: json.dumps(data)})
    with pytest.raises(CheckpointError, match=r"BackboneConfig\.norm must be 'batch' or "
                                              r"'group', got 'layer'") as err:
        read_checkpoint(path)
    assert "\n" not in str(err.value)


def test_version_1_fields_added_later_mean_their_defaults():
    # The oldest files hold none of the added fields: each is filled with the value its
    # absence meant, which is the field's default (every one was added switched off).
    data = json.loads(get_preset("cpu").to_json())
    for path in migrate_module._V1_ADDED:
        section = data
        for key in path[:-1]:
            section = section.get(key) or {}
        section.pop(path[-1], None)
    assert "encoder" not in data["backbone"] and "mono" not in data
    frozen = json.dumps(data)
    got = migrate(data, 1)
    assert json.dumps(data) == frozen  # the input is not changed
    assert ModelConfig.from_dict(got, complete=True) == ModelConfig.from_dict(data)
    # Within a part that is present, its added fields are filled too.
    data["mono"] = {k: v for k, v in dataclasses.asdict(get_preset("cpu").mono).items()
                    if k not in ("depth", "test_scales", "test_flip")}
    mono = ModelConfig.from_dict(migrate(data, 1), complete=True).mono
    assert (mono.depth, mono.test_scales, mono.test_flip) == (True, (1.0,), False)
    # A current config passes through unchanged.
    now = json.loads(get_preset("cpu").to_json())
    assert migrate(now, CONFIG_VERSION) == now
    # Version 3 heads ran their queries.
    v3 = json.loads(json.dumps(now))
    del v3["panoptic"]["run_queries"]
    assert ModelConfig.from_dict(migrate(v3, 3), complete=True).panoptic.run_queries is True


def test_version_1_fields_removed_later_load_only_with_what_the_code_computes():
    base = json.loads(get_preset("tiny").to_json())
    for part, name, loads, refuses in (("recon", "cue_prior_gain", [None, [0, 0, 0]],
                                        [[1.0, 0.0, 0.0]]),
                                       ("panoptic", "query_instances", [True], [False]),
                                       ("panoptic", "refine_hidden", [0], [16])):
        for value in loads:
            data = json.loads(json.dumps(base))
            data[part][name] = value
            assert ModelConfig.from_dict(migrate(data, 1), complete=True) == get_preset("tiny")
        for value in refuses:
            data = json.loads(json.dumps(base))
            data[part][name] = value
            with pytest.raises(ValueError, match=rf"{part}\.{name} = ") as err:
                migrate(data, 1)
            assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match="version"):
        migrate(base, 0)
    with pytest.raises(ValueError, match="object"):
        migrate([], 1)


def test_weights_of_a_version_1_file_load_strictly():
    # No step changes the weights: a file whose config is of version 1 loads its
    # tensors into the model its migrated config builds, every key and shape matching.
    net, _, _ = load_checkpoint(GOLDEN)
    from safetensors.torch import load_file

    stored = load_file(str(GOLDEN))
    own = net.state_dict()
    assert set(own) == set(stored)
    assert all(torch.equal(own[k], stored[k]) for k in own)
