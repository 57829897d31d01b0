"""`benchmarks/quality.py --ablations`: the variants it builds from one network."""

from __future__ import annotations

import dataclasses

import torch

from eprecon.model.network import EPRecon
from eprecon.model.types import ReconState
from tests.benchmarks import load_benchmark
from tests.model.test_mono import _tiny
from tests.model.test_network import fragment


def _quality():
    return load_benchmark("quality")


def _net(**panoptic) -> EPRecon:
    torch.manual_seed(0)
    cfg = _tiny(semantic_cue=True, semantic_from="voxels", **panoptic)
    # Every voxel in view is kept, so that there are voxels to label.
    cfg = dataclasses.replace(cfg, use_depth_prior=False, recon=dataclasses.replace(
        cfg.recon, child_thresholds=(-1e4, -1e4), fine_occ_threshold=-1e4))
    net = EPRecon(cfg).eval()
    with torch.no_grad():
        # Random weights give a head whose logits are not already near zero.
        net.panoptic.semantic_head.weight.normal_(0.0, 1.0)
        net.panoptic.semantic_head.bias.normal_(0.0, 1.0)
    return net


def test_cue_classes_only_zeroes_the_voxel_head_and_nothing_else():
    net = _net()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    variants = _quality().ablation_variants(net)
    assert {"cue_classes_only", "no_semantic_cue", "classes_from_queries",
            "newest_classes"} <= set(variants)
    assert variants["newest_classes"] is net
    # The network it came from is untouched.
    for k, v in net.state_dict().items():
        assert torch.equal(v, before[k]), k
    cue_only = variants["cue_classes_only"]
    assert cue_only.config == net.config and cue_only is not net
    for k, v in cue_only.state_dict().items():
        if k.startswith("panoptic.semantic_head."):
            assert not bool(v.any()), k
        else:
            assert torch.equal(v, before[k]), k
    # What reaches the scene: the voxel head's logits are gone, the views' remain.
    inp = fragment()
    with torch.no_grad():
        full, _ = net(inp, ReconState())
        only, _ = cue_only(inp, ReconState())
        cue_only.panoptic.cue_gain.zero_()
        nothing, _ = cue_only(inp, ReconState())
    full_logits = full.panoptic.semantic_logits
    only_logits = only.panoptic.semantic_logits
    assert full_logits is not None and full_logits.shape[0] > 0
    assert only_logits is not None and only_logits.shape == full_logits.shape
    assert not torch.allclose(only_logits, full_logits)
    assert bool(only_logits.std(1).gt(1e-3).any())  # the views' classes
    # Without the cue's term nothing is left: the head adds nothing.
    assert not bool(nothing.panoptic.semantic_logits.any())
    # Without the semantic cue there is nothing to take the classes from.
    plain = _quality().ablation_variants(
        EPRecon(dataclasses.replace(net.config, panoptic=dataclasses.replace(
            net.config.panoptic, semantic_cue=False))).eval())
    assert "cue_classes_only" not in plain and "no_semantic_cue" not in plain


def test_the_query_instance_variants_change_only_the_component_setting():
    net = _net(component_min_voxels=0)
    variants = _quality().ablation_variants(net)
    q, both = variants["query_instances"], variants["query_and_fragment_components"]
    assert q.config.panoptic.component_min_voxels == 0
    assert both.config.panoptic.component_min_voxels == 1000
    for v in (q, both):
        assert dataclasses.replace(v.config.panoptic, component_min_voxels=0) == \
            net.config.panoptic
        sd = v.state_dict()
        assert all(torch.equal(sd[k], t) for k, t in net.state_dict().items())


def test_the_query_variants_of_a_network_that_skips_its_queries_run_them():
    net = _net(run_queries=False)
    variants = _quality().ablation_variants(net)
    for name in ("classes_from_queries", "query_instances", "query_and_fragment_components"):
        assert variants[name].config.panoptic.run_queries, name
    assert variants["newest_classes"] is net and not net.config.panoptic.run_queries


def test_two_scenes_of_one_folder_name_are_refused(tmp_path, capsys):
    # Their predictions would share one folder under --out and both be scored on the last.
    a, b = tmp_path / "a" / "scene0000_00", tmp_path / "b" / "scene0000_00"
    for d in (a, b):
        d.mkdir(parents=True)
    try:
        _quality().main(["--scenes", str(a), str(b), "--out", str(tmp_path / "out")])
    except SystemExit as err:
        assert err.code == 2
    else:
        raise AssertionError("two scenes of one name were accepted")
    err = capsys.readouterr().err
    assert "same folder name ['scene0000_00']" in err
    assert not (tmp_path / "out").exists()
