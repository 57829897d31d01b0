"""The configs' choices (`Literal` fields, checked at construction) and their resolved
forms (every "depends on other fields" None spelled out)."""

import dataclasses
import json

import pytest
import torch

from eprecon.config import check_choices, choices_of
from eprecon.fusion.scene import SceneConfig
from eprecon.inference import InferenceConfig
from eprecon.model.backbone import BackboneConfig
from eprecon.model.depth_prior import DepthPriorConfig
from eprecon.model.network import EPRecon, ModelConfig
from eprecon.model.panoptic import PanopticConfig
from eprecon.model.presets import PRESETS, get_preset
from eprecon.model.recon import ReconConfig
from eprecon.model.types import ReconState
from tests.model.test_network import fragment

# Every config with choices, and the fields that are `Literal`.
CHOICES = {
    BackboneConfig: {"norm", "encoder"},
    DepthPriorConfig: {"inputs", "loss"},
    PanopticConfig: {"features_from", "semantic_from"},
    SceneConfig: {"combine", "regroup_connectivity"},
    InferenceConfig: {"keyframe_rule"},
}
# A config of each class that every allowed value fits (semantic_from "voxels" needs a
# semantic head).
BASES = {PanopticConfig: PanopticConfig(semantic_weight=0.5)}


def test_every_choice_field_is_read_from_its_annotation():
    for cls, names in CHOICES.items():
        assert {c.name for c in choices_of(cls)} == names, cls.__name__
    norm = next(c for c in choices_of(BackboneConfig) if c.name == "norm")
    assert norm.allowed == ("batch", "group") and not norm.optional
    conn = next(c for c in choices_of(SceneConfig) if c.name == "regroup_connectivity")
    assert conn.allowed == (6, 18, 26) and conn.optional


@pytest.mark.parametrize("cls", list(CHOICES), ids=lambda c: c.__name__)
def test_a_value_outside_the_choices_is_a_one_line_error_naming_the_field(cls):
    base = BASES.get(cls) or cls()
    for c in choices_of(cls):
        for bad in ("bogus", 3.5, True):
            with pytest.raises(ValueError) as err:
                dataclasses.replace(base, **{c.name: bad})
            msg = str(err.value)
            assert f"{cls.__name__}.{c.name}" in msg and "\n" not in msg, msg
            assert repr(bad) in msg
        for good in c.allowed:
            check_choices(dataclasses.replace(base, **{c.name: good}))


def test_choices_match_in_type_too():
    # JSON gives 6 for 6; 6.0 or True would be another value that compares equal.
    SceneConfig(regroup_connectivity=6)
    SceneConfig(regroup_connectivity=None)
    for bad in (6.0, "6"):
        with pytest.raises(ValueError, match="regroup_connectivity"):
            SceneConfig(regroup_connectivity=bad)


def test_a_bad_choice_in_a_config_dict_names_the_field():
    data = json.loads(get_preset("tiny").to_json())
    data["panoptic"]["features_from"] = "pixels"
    with pytest.raises(ValueError, match=r"PanopticConfig\.features_from must be 'both', "
                                         r"'voxels' or 'images', got 'pixels'"):
        ModelConfig.from_dict(data)


def test_complete_from_dict_needs_every_field():
    data = json.loads(get_preset("cpu").to_json())
    assert ModelConfig.from_dict(data, complete=True) == get_preset("cpu")
    del data["mono"]["test_flip"]
    assert ModelConfig.from_dict(data).mono.test_flip is False
    with pytest.raises(ValueError, match=r"MonoConfig: missing keys \['test_flip'\]"):
        ModelConfig.from_dict(data, complete=True)


def test_recon_resolved_spells_out_every_level():
    r = ReconConfig(occ_threshold=0.7).resolved()
    assert r.child_thresholds == (0.7, 0.7)
    assert r.child_max_abs_tsdf == (None, None)
    assert r.occupancy_band == (1.0, 1.0, 1.0)
    assert r.train_max_voxels == (None, None, None)
    assert r.sensor_cue_gain == (0.0, 0.0, 0.0) and r.sensor_tsdf_weight == (0.0, 0.0, 0.0)
    assert r.resolved() == r
    # Given values stay as given.
    given = get_preset("cpu").recon
    g = given.resolved()
    for name in ("child_max_abs_tsdf", "occupancy_band", "train_max_voxels",
                 "sensor_cue_gain", "sensor_tsdf_weight"):
        assert getattr(g, name) == getattr(given, name), name
    assert g.child_thresholds == (0.0, 0.0) and given.child_thresholds is None
    assert ReconConfig(occupancy_band=(0.5, 0.5, 1.0)).bands == (0.5, 0.5, 1.0)
    assert ReconConfig().bands == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="occ_threshold"):
        ReconConfig(occ_threshold=float("nan"))


def test_model_resolved_leaves_no_dependent_none():
    for cfg in PRESETS.values():
        r = cfg.resolved()
        assert r.resolved() == r
        assert r.mono == cfg.mono and r.refiner == cfg.refiner  # None: no such part
        recon = dataclasses.asdict(r.recon)
        assert all(v is not None for v in recon.values()), cfg.name
        assert ModelConfig.from_dict(json.loads(r.to_json()), complete=True) == r


def test_a_resolved_config_computes_what_the_given_one_does():
    base = get_preset("tiny")
    # Thresholds low enough that every level has voxels.
    given = dataclasses.replace(base, recon=dataclasses.replace(
        base.recon, occ_threshold=-1e4, fine_occ_threshold=-1e4))
    torch.manual_seed(0)
    a = EPRecon(given).eval()
    b = EPRecon(given.resolved()).eval()
    b.load_state_dict(a.state_dict())
    inp = fragment()
    with torch.no_grad():
        out_a, state_a = a(inp, ReconState())
        out_b, state_b = b(inp, ReconState())
    for la, lb in zip(out_a.recon.levels, out_b.recon.levels):
        assert la.coords.shape[0] > 0
        assert torch.equal(la.coords, lb.coords) and torch.equal(la.occ_logits, lb.occ_logits)
        assert torch.equal(la.tsdf, lb.tsdf)
    for sa, sb in zip(state_a.levels, state_b.levels):
        assert torch.equal(sa.feats, sb.feats)
    assert torch.equal(out_a.panoptic.semantic, out_b.panoptic.semantic)
