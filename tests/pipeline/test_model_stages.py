"""The model and fusion stages: the same result as offline inference, explicit GRU state,
exact recorded tensors that re-run a stage, voxels logged in world coordinates."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from eprecon.data.readers import open_sequence
from eprecon.fusion.scene import SceneConfig
from eprecon.geometry.mvs import MvsConfig
from eprecon.inference import (
    InferenceConfig,
    load_model,
    reconstruct_sequence,
    views_of_reader,
)
from eprecon.model.checkpoint import save_checkpoint
from eprecon.model.network import EPRecon
from eprecon.model.types import ReconState
from pipeline.graph import Graph
from pipeline.messages import KeyframeWindowMsg
from pipeline.record import Recorder, paths, read_tensors
from pipeline.stages import CaptureStage, KeyframeStage, make_pose_stage
from pipeline.stages.fusion import FusionStage, instance_boxes
from pipeline.stages.model import (
    DepthPriorPayload,
    DepthPriorStage,
    PanopticStage,
    ReconPayload,
    ReconStage,
    _get,
    _put,
    model_stages,
)

# 60 frames of the tiny walk give 15 keyframes: one fragment of 9 and a last one of 6.
SCENE_FRAMES = 60


def tiny_network() -> EPRecon:
    """The tiny preset, randomly initialised but pushed to produce output everywhere (the
    golden recording's network, `pipeline.replay.golden_network`). Seed 2 gives both TSDF
    signs on the test scene."""
    from pipeline.replay import golden_network

    return golden_network(2)


def make_scene(root: Path) -> Path:
    """A small generated room in ScanNet's layout (video, annotations, 160 x 120)."""
    from eprecon.data.synthetic import generate_scene, get_preset

    preset = dataclasses.replace(get_preset("tiny"), width=160, height=120)
    return generate_scene(root, 0, frames=SCENE_FRAMES, seed=0, preset=preset)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_scene(tmp_path_factory.mktemp("scene"))


@pytest.fixture(scope="module")
def net(tmp_path_factory) -> EPRecon:
    # Through a checkpoint, as the runtime loads it.
    path = tmp_path_factory.mktemp("ckpt") / "tiny.safetensors"
    model = tiny_network()
    save_checkpoint(path, model, model.config)
    return load_model(path)


def _front(scene: Path, net: EPRecon, recorder: Recorder | None = None) -> list:
    capture = CaptureStage(scene, recorder=recorder)
    pose = make_pose_stage(capture, recorder=recorder)
    mc = net.config
    # With the plane sweep, as a run builds it (and as InferenceConfig has by default).
    keyframes = KeyframeStage(max_depth_m=mc.max_depth_m, voxel_size_m=mc.voxel_size_m,
                              dims=mc.fbv_dims, fbv_z_min_m=-0.2, mvs=MvsConfig(),
                              recorder=recorder)
    return [capture, pose, keyframes]


def _windows(scene: Path, net: EPRecon) -> list[KeyframeWindowMsg]:
    return Graph(_front(scene, net)).run(sync=True).outputs


@pytest.fixture(scope="module")
def windows(scene, net) -> list[KeyframeWindowMsg]:
    return _windows(scene, net)


@pytest.fixture(scope="module")
def recorded(scene, net, tmp_path_factory):
    """One sync run of every stage with an MCAP recording: (stages, mcap path)."""
    out = tmp_path_factory.mktemp("rec")
    recorder = Recorder.open(out, rrd=False)
    fusion = FusionStage(SceneConfig(voxel_size_m=net.config.voxel_size_m), recorder=recorder)
    stages = [*_front(scene, net, recorder), *model_stages(net, recorder=recorder), fusion]
    Graph(stages, observer=recorder).run(sync=True)
    recorder.close()
    return stages, out / "recording.mcap"


def test_stages_compute_what_offline_inference_computes(scene, net, recorded):
    stages, _ = recorded
    fusion = stages[-1]
    got = fusion.result()
    reader = open_sequence(scene, load_depth=False, load_labels=False)
    config = InferenceConfig(scene=SceneConfig(voxel_size_m=net.config.voxel_size_m))
    want = reconstruct_sequence(net, views_of_reader(reader), config)
    assert got.fragments == want.fragments == 2
    assert stages[2].keyframe_indices == want.keyframes
    assert got.scene.equals(want.scene)
    assert got.mesh.num_faces > 0 and len(got.instances) > 0
    for name in ("vertices", "faces", "labels", "instances"):
        assert np.array_equal(getattr(got.mesh, name), getattr(want.mesh, name)), name
    assert got.instances == want.instances


def test_recon_state_is_explicit_carried_and_never_reset(net, windows):
    dp, recon, pan = model_stages(net)
    assert recon.state.levels == ()
    states = []
    for w in windows:
        (prior,) = dp.process(w)
        (volume,) = recon.process(prior)
        states.append(volume.payload.state_in)
        pan.process(volume)
    assert states[0].levels == ()  # the first fragment starts from an empty scene
    assert states[1] is not states[0] and len(states[1].levels) == 3
    assert all(s.coords.shape[0] > 0 for s in states[1].levels)
    # The state after the run holds what both fragments wrote: at least fragment 2's.
    assert all(a.coords.shape[0] >= b.coords.shape[0]
               for a, b in zip(recon.state.levels, states[1].levels))


def test_recorded_tensors_are_exact_and_rerun_the_stages(net, windows, recorded,
                                                         tmp_path):
    _, mcap = recorded
    topics = {s: {r.index: r.tensors for r in read_tensors(mcap, paths.tensor_topic(s))}
              for s in ("depth_prior", "recon", "panoptic", "fusion")}
    assert all(sorted(t) == [0, 1] for t in topics.values())
    prior_t = topics["depth_prior"][1]
    for name in ("input/intrinsics", "input/world_from_cam", "features/0", "features/1",
                 "features/2", "prior/coords", "prior/logits", "prior/coarse_coords"):
        assert name in prior_t, name
    assert prior_t["features/0"].dtype == np.float32
    assert prior_t["prior/coords"].dtype == np.int64
    fusion_t = topics["fusion"][1]
    assert fusion_t["delta/changed_keys"].size > 0 and fusion_t["mesh_faces"][0] > 0

    # The walk's two fragments do not overlap; seen twice, one window's second pass reads
    # the GRU state the first wrote, which the recording must then hold.
    recorder = Recorder.open(tmp_path, rrd=False)
    stages = model_stages(net)
    twice = [windows[0], dataclasses.replace(windows[0], fragment=1)]
    for w in twice:
        msgs = [w]
        for s in stages:
            msgs = [o for m in msgs for o in s.process(m)]
            for o in msgs:
                recorder.log_message(s.name, o)
    recorder.close()
    got = {s.name: {r.index: r.tensors for r in
                    read_tensors(tmp_path / "recording.mcap", paths.tensor_topic(s.name))}
           for s in stages}
    recon_t, pan_t = got["recon"][1], got["panoptic"][1]
    assert all(recon_t[f"state_in/{i}/coords"].shape[0] > 0 for i in range(3))
    # Re-run fragment 1's reconstruction and panoptic head from the recording alone.
    prior = DepthPriorPayload.from_tensors(got["depth_prior"][1])
    rebuilt = ReconPayload.from_tensors(recon_t, prior)
    with torch.no_grad():
        recon, _ = net.reconstruct(prior.input, list(prior.features), prior.prior,
                                   rebuilt.state_in)
        pan = net.segment(prior.input, list(prior.features), rebuilt.recon)
    for i, level in enumerate(recon.levels):
        for name in ("coords", "feats", "occ_logits", "tsdf"):
            assert np.array_equal(getattr(level, name).numpy(),
                                  recon_t[f"levels/{i}/{name}"]), (i, name)
    for name in ("coords", "semantic", "instance", "instance_labels", "instance_scores"):
        assert np.array_equal(getattr(pan, name).numpy(), pan_t[f"panoptic/{name}"]), name
    assert int(pan_t["panoptic/instance_labels"].size) > 0
    # Without the recorded state the second pass would come out differently.
    with torch.no_grad():
        fresh, _ = net.reconstruct(prior.input, list(prior.features), prior.prior,
                                   ReconState())
    assert not torch.equal(fresh.fine.tsdf, recon.fine.tsdf)


def test_bfloat16_tensors_are_recorded_bit_for_bit(net, windows):
    t = torch.randn(4, 5).to(torch.bfloat16)
    out: dict[str, np.ndarray] = {}
    _put(out, "x", t)
    assert list(out) == ["x.bf16"] and out["x.bf16"].dtype == np.int16
    assert torch.equal(_get(out, "x"), t) and _get(out, "x").dtype == torch.bfloat16
    # A payload with bfloat16 features (what autocast makes) survives the round trip.
    (msg,) = DepthPriorStage(net).process(windows[0])
    p = msg.payload
    half = DepthPriorPayload(p.input, tuple(f.to(torch.bfloat16) for f in p.features), p.prior)
    tensors = half.tensors()
    assert "features/0.bf16" in tensors and "features/0" not in tensors
    back = DepthPriorPayload.from_tensors(tensors)
    assert all(torch.equal(a, b) and b.dtype == torch.bfloat16
               for a, b in zip(half.features, back.features))
    assert torch.equal(back.prior.logits, p.prior.logits)


def test_bfloat16_autocast_runs_the_model_stages(net, windows):
    msgs = [windows[0]]
    for s in model_stages(net, bf16=True):
        msgs = [o for m in msgs for o in s.process(m)]
    assert msgs[0].payload.panoptic.coords.shape[0] > 0


class _Log:
    """A recorder stand-in that keeps what the stages log."""

    enabled = True

    def __init__(self) -> None:
        self.voxels: dict[str, list] = {}
        self.meshes: list = []
        self.boxes: list = []
        self.id_changes: list = []

    def log_voxels(self, fragment, name, coords_world, values=None, class_ids=None, **kw):
        self.voxels.setdefault(name, []).append((fragment, coords_world, values, class_ids))

    def log_mesh(self, mesh, fragment, **kw):
        self.meshes.append((fragment, mesh))

    def log_boxes(self, fragment, centers, half_sizes, class_ids=None, instance_ids=None,
                  **kw):
        self.boxes.append((fragment, centers, half_sizes, class_ids, instance_ids))

    def log_id_changes(self, fragment, merged, split, **kw):
        self.id_changes.append((fragment, merged, split))

    def flush(self) -> None:
        pass


def test_voxels_mesh_and_boxes_are_logged_in_world_coordinates(net, windows):
    log = _Log()
    stages = [*model_stages(net, recorder=log),
              FusionStage(SceneConfig(voxel_size_m=net.config.voxel_size_m), recorder=log)]
    for w in windows:
        msgs = [w]
        for s in stages:
            msgs = [o for m in msgs for o in s.process(m)]
    stages[-1].finish()
    # Every fragment's instance id changes go to the recorder (merged / split pairs).
    assert [e[0] for e in log.id_changes] == [0, 1]
    assert all(isinstance(e[1], list) and isinstance(e[2], list) for e in log.id_changes)
    assert set(log.voxels) == {"depth_prior", "tsdf_16cm", "tsdf_8cm", "tsdf_4cm", "panoptic",
                               "panoptic_instance", "depth_cue", "semantic_cue"}
    # The semantic cue's points: the depth cue's, with a benchmark class each.
    from eprecon.data.labels import SCANNET20_IDS

    sem = log.voxels.pop("semantic_cue")
    assert [e[0] for e in sem] == [0, 1]
    for (_, pts, _, classes), (_, cue_pts, _, _) in zip(sem, log.voxels["depth_cue"]):
        assert np.array_equal(pts, cue_pts)
        assert classes.shape == (len(pts),) and np.isin(classes, SCANNET20_IDS).all()
    # The depth cue's points: every second pixel of each view's stride-4 depth map whose
    # depth is known (the plane sweep's rejected pixels are not), each at the logged
    # depth along some view's axis.
    cue = log.voxels.pop("depth_cue")
    assert [e[0] for e in cue] == [0, 1]
    for fragment, pts, depth, _ in cue:
        frames = windows[fragment].frames
        h, w = net.config.image_size
        per_view = ((h // 4 + 1) // 2) * ((w // 4 + 1) // 2)
        assert 0 < pts.shape[0] <= len(frames) * per_view and pts.shape[1] == 3
        assert depth.shape == (pts.shape[0],) and (depth > 0).all()
        match = np.zeros(len(pts), bool)
        for f in frames:
            cam = np.linalg.inv(np.asarray(f.world_from_cam, dtype=np.float64))
            z = (pts.astype(np.float64) @ cam[:3, :3].T + cam[:3, 3])[:, 2]
            match |= np.isclose(z, depth, rtol=1e-4, atol=1e-4)
        assert match.all()
    for name, entries in log.voxels.items():
        assert [e[0] for e in entries] == [0, 1], name
        for fragment, coords, _, _ in entries:
            g = windows[fragment].grid
            lo = np.array(g.origin_m)
            assert coords.shape[1] == 3 and coords.shape[0] > 0
            assert (coords > lo).all() and (coords < lo + np.array(g.extent_m)).all(), name
    # Voxel centres: on the fine lattice's half-voxel offsets.
    fine = log.voxels["tsdf_4cm"][0][1].astype(np.float64) / 0.04 - 0.5
    assert np.allclose(fine, np.round(fine), atol=1e-3)
    assert set(np.unique(log.voxels["panoptic"][0][3])) <= {0, 5}
    assert log.voxels["panoptic"][0][2] is None
    # Mesh and boxes after every fragment, and the final mesh at the end.
    assert [f for f, _ in log.meshes] == [0, 1, 1] and log.meshes[-1][1].num_faces > 0
    assert len(log.boxes) == 3 and len(log.boxes[-1][4]) > 0


def test_instance_boxes_hold_their_voxels(recorded):
    scene = recorded[0][-1].result().scene
    boxes = instance_boxes(scene)
    assert len(boxes.ids) == len(torch.unique(scene.instance[scene.instance > 0]))
    centres = (scene.coords().double() + 0.5) * scene.config.voxel_size_m
    for i, c, h, label in zip(boxes.ids, boxes.centers_m, boxes.half_sizes_m, boxes.labels):
        pts = centres[scene.instance == int(i)].numpy()
        assert (np.abs(pts - c) <= h + 1e-9).all()
        assert label == scene.instances.get(int(i)).label


def test_stages_check_their_input(net, windows):
    with pytest.raises(ValueError, match="eval mode"):
        DepthPriorStage(tiny_network().train())
    with pytest.raises(TypeError, match="KeyframeWindowMsg"):
        DepthPriorStage(net).process("not a window")
    with pytest.raises(TypeError, match="DepthPriorMsg"):
        ReconStage(net).process(windows[0])
    with pytest.raises(TypeError, match="VolumeMsg"):
        PanopticStage(net).process(windows[0])
    wrong = dataclasses.replace(windows[0], grid=dataclasses.replace(windows[0].grid,
                                                                     dims=(32, 32, 32)))
    with pytest.raises(ValueError, match="the model takes"):
        DepthPriorStage(net).process(wrong)


def test_model_stages_share_one_gate_by_default(net):
    stages = model_stages(net)
    assert stages[0].gate is not None
    assert all(s.gate is stages[0].gate for s in stages)
    assert all(s.gate is None for s in model_stages(net, serialize=False))
    # Two calls (two runs) never share a gate.
    assert model_stages(net)[0].gate is not stages[0].gate


def test_a_cue_network_runs_in_the_depth_prior_stage_and_replays_without_images(windows):
    from eprecon.model.mono import MonoConfig

    torch.manual_seed(0)
    base = tiny_network().config
    cfg = dataclasses.replace(
        base, mono=MonoConfig(image_size=(24, 32), width_mult=0.25, repeats=(1, 1, 1),
                              hidden=8),
        panoptic=dataclasses.replace(base.panoptic, semantic_cue=True))
    net = EPRecon(cfg).eval()
    prior_s, recon_s, pan_s = model_stages(net)
    (pm,) = prior_s.process(windows[0])
    assert pm.payload.cue_depth is not None and pm.payload.cue_logits is not None
    (vm,) = recon_s.process(pm)
    (om,) = pan_s.process(vm)
    with torch.no_grad():
        direct, _ = net(pm.payload.input, ReconState())
    for a, b in zip(vm.payload.recon.levels, direct.recon.levels):
        assert torch.equal(a.coords, b.coords) and torch.equal(a.occ_logits, b.occ_logits)
    assert torch.equal(om.payload.panoptic.semantic, direct.panoptic.semantic)
    # From the records alone (no images: a zero placeholder), the same outputs.
    prior = DepthPriorPayload.from_tensors(pm.payload.tensors())
    assert bool((prior.input.images == 0).all())
    assert torch.equal(prior.cue_logits, pm.payload.cue_logits)
    rebuilt = ReconPayload.from_tensors(vm.payload.tensors(), prior)
    assert torch.equal(rebuilt.recon.view_logits, vm.payload.recon.view_logits)
    (vm2,) = ReconStage(net).process(dataclasses.replace(pm, payload=prior))
    (om2,) = PanopticStage(net).process(dataclasses.replace(vm, payload=rebuilt))
    assert torch.equal(vm2.payload.recon.fine.tsdf, vm.payload.recon.fine.tsdf)
    assert torch.equal(om2.payload.panoptic.semantic, om.payload.panoptic.semantic)
