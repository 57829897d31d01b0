"""The end-of-sequence scene passes: instances from connected thing voxels, and floor
labels made consistent with the floor's height."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from eprecon.fusion.regroup import (
    MIN_FLOOR_VOXELS,
    absorb_islands,
    finished_scene,
    floor_by_height,
    floor_height,
    neighbour_pairs,
    refine_classes,
    regroup_instances,
    voxel_components,
)
from eprecon.fusion.scene import InstanceTable, SceneConfig, SceneState
from eprecon.geometry.sparse import encode_coords
from eprecon.model.refiner import RefinerConfig, SceneRefiner

WALL, FLOOR, CHAIR, TABLE, SOFA = 1, 2, 5, 7, 6


def box(lo: tuple[int, int, int], hi: tuple[int, int, int]) -> torch.Tensor:
    """(N, 3) int64 voxels of the box [lo, hi)."""
    axes = [torch.arange(a, b) for a, b in zip(lo, hi)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)


def scene_of(parts: list[tuple[torch.Tensor, int, torch.Tensor | None]],
             config: SceneConfig | None = None) -> SceneState:
    """A scene from (voxels, NYU40 class, TSDF or None) parts; later parts win on shared
    voxels. TSDF defaults to 0."""
    coords = torch.cat([p[0] for p in parts])
    sem = torch.cat([torch.full((len(p[0]),), p[1]) for p in parts])
    tsdf = torch.cat([p[2] if p[2] is not None else torch.zeros(len(p[0])) for p in parts])
    keys = encode_coords(coords)
    # Keep the last occurrence of each key, in increasing key order.
    order = torch.argsort(keys, stable=True)
    keys, sem, tsdf = keys[order], sem[order], tsdf[order]
    last = torch.ones_like(keys, dtype=torch.bool)
    last[:-1] = keys[1:] != keys[:-1]
    keys, sem, tsdf = keys[last], sem[last], tsdf[last]
    n = keys.numel()
    return SceneState(config or SceneConfig(), keys, tsdf.float(), torch.ones(n), sem.long(),
                      torch.zeros(n, dtype=torch.int64), InstanceTable.empty(), 1)


def floor_slab(n: int = 20, labels: int = FLOOR) -> tuple[torch.Tensor, int, torch.Tensor]:
    """Floor voxels at z = 0 and 1 (surface between them, free space above)."""
    c = box((0, 0, 0), (n, n, 2))
    return c, labels, (c[:, 2].float() - 0.5) / 3.0


def test_components_known_answer_and_connectivity():
    coords = torch.tensor([[0, 0, 0], [1, 0, 0], [2, 1, 0], [5, 5, 5], [5, 5, 6]])
    comp, k = voxel_components(coords, 26)
    assert k == 2 and comp[0] == comp[1] == comp[2] and comp[3] == comp[4] != comp[0]
    comp6, k6 = voxel_components(coords, 6)
    assert k6 == 3 and comp6[0] == comp6[1] != comp6[2]
    assert voxel_components(torch.zeros(0, 3, dtype=torch.int64))[1] == 0
    with pytest.raises(ValueError, match="connectivity"):
        voxel_components(coords, 8)


def test_regroup_known_answer():
    chair = box((2, 2, 2), (5, 5, 6))              # 36 voxels
    table = box((10, 10, 2), (14, 14, 5))          # 48 voxels, 3 of them called sofa
    sofa_bits = torch.tensor([[10, 10, 2], [11, 10, 2], [12, 10, 2]])
    speck = torch.tensor([[18, 18, 8]])            # one lone chair voxel
    st = scene_of([floor_slab(), (chair, CHAIR, None), (table, TABLE, None),
                   (sofa_bits, SOFA, None), (speck, CHAIR, None)])
    out = regroup_instances(st, min_voxels=10)
    assert torch.equal(out.keys, st.keys) and torch.equal(out.tsdf, st.tsdf)
    # The voxels keep their classes; the instances take the majority class.
    assert torch.equal(out.semantic, st.semantic)
    assert out.instances.labels.tolist() == [TABLE, CHAIR]  # larger first
    assert out.instances.voxels.tolist() == [48, 36]
    s = out.instances.scores
    assert bool((s[0] > s[1]) & (s > 0).all() & (s < 1).all())
    keys = st.keys
    inst_of = dict(zip(keys.tolist(), out.instance.tolist()))
    assert {inst_of[int(k)] for k in encode_coords(table)} == {1}
    assert {inst_of[int(k)] for k in encode_coords(chair)} == {2}
    assert inst_of[int(encode_coords(speck)[0])] == 0
    assert set(out.instance[st.semantic == FLOOR].tolist()) == {0}
    # Relabelled on request: the sofa voxels become table.
    rel = regroup_instances(st, min_voxels=10, relabel=True)
    assert set(rel.semantic[out.instance == 1].tolist()) == {TABLE}
    # Nothing to group.
    empty = regroup_instances(scene_of([floor_slab()]), 10)
    assert len(empty.instances) == 0 and int(empty.instance.abs().sum()) == 0
    with pytest.raises(ValueError, match="min_voxels"):
        regroup_instances(st, 0)


def test_floor_by_height_known_answer():
    # A floor slab with a patch called "cabinet" (the cue's bleed), and a sofa seat at
    # z = 10 partly called floor.
    slab = floor_slab()
    patch = box((0, 0, 1), (4, 4, 2))
    seat = box((8, 8, 10), (12, 12, 11))
    seat_floor = box((8, 8, 10), (10, 12, 11))
    seat_tsdf = torch.zeros(len(seat))
    st = scene_of([slab, (patch, 3, (patch[:, 2].float() - 0.5) / 3.0),
                   (seat, SOFA, seat_tsdf), (seat_floor, FLOOR, torch.zeros(len(seat_floor)))])
    assert floor_height(st) in (0, 1)
    out = floor_by_height(st, band_voxels=2)
    sem = dict(zip(st.keys.tolist(), out.semantic.tolist()))
    assert {sem[int(k)] for k in encode_coords(patch)} == {FLOOR}
    assert {sem[int(k)] for k in encode_coords(seat)} == {SOFA}
    assert torch.equal(out.instance, st.instance)
    # Too little floor: unchanged.
    few = scene_of([(box((0, 0, 0), (2, 2, 1)), FLOOR, None)])
    assert few.num_voxels < MIN_FLOOR_VOXELS and floor_by_height(few, 2) is few
    with pytest.raises(ValueError, match="band_voxels"):
        floor_by_height(st, -1)


def test_finished_scene_follows_the_config():
    chair = box((2, 2, 2), (5, 5, 6))
    parts = [floor_slab(), (chair, CHAIR, None)]
    on = scene_of(parts)
    assert len(finished_scene(on).instances) == 0  # 36 voxels < the default 200
    small = scene_of(parts, SceneConfig(regroup_min_voxels=10, island_max_voxels=0))
    assert finished_scene(small).instances.labels.tolist() == [CHAIR]
    # With the default islands (100 voxels) the 36-voxel chair on the floor becomes floor.
    islands = scene_of(parts, SceneConfig(regroup_min_voxels=10))
    assert len(finished_scene(islands).instances) == 0
    assert (finished_scene(islands).semantic == CHAIR).sum() == 0
    # The defaults: of one class when the classes were refined, then 1000 voxels and 26
    # neighbours for components of one class, else 200 and 6; given values stay.
    def settings(cfg, refined):
        r = cfg.resolved(refined)
        assert r.resolved(not refined) == r  # nothing left to resolve
        return r.regroup_by_class, r.regroup_min_voxels, r.regroup_connectivity

    assert settings(SceneConfig(), True) == (True, 1000, 26)
    assert settings(SceneConfig(), False) == (False, 200, 6)
    assert settings(SceneConfig(regroup_by_class=True), False) == (True, 1000, 26)
    assert settings(SceneConfig(regroup_by_class=False), True) == (False, 200, 6)
    assert settings(SceneConfig(regroup_min_voxels=5, regroup_connectivity=18),
                    True) == (True, 5, 18)
    assert SceneConfig.for_poses(0.05, z_up=True).floor_band_voxels == 2
    unknown_up = SceneConfig.for_poses(0.05, z_up=False)
    assert unknown_up.floor_band_voxels == 0 and unknown_up.voxel_size_m == 0.05
    off = scene_of(parts, SceneConfig(regroup_min_voxels=0, floor_band_voxels=0,
                                      island_max_voxels=0))
    assert finished_scene(off) is off
    for bad in ({"regroup_min_voxels": -1}, {"regroup_connectivity": 4},
                {"regroup_connectivity": 6.0}, {"combine": "sum"},
                {"regroup_min_voxels": True}, {"island_max_voxels": 2.5},
                {"floor_band_voxels": -2}, {"floor_band_voxels": 1.5}):
        with pytest.raises(ValueError):
            dataclasses.replace(SceneConfig(), **bad)


def _chair_refiner():
    """A scene refiner that calls every voxel a chair (training id 4)."""
    net = SceneRefiner(RefinerConfig(hidden=8))
    with torch.no_grad():
        net.mlp[-1].weight.zero_()
        net.mlp[-1].bias.zero_()
        net.mlp[-1].bias[4] = 3.0
    return net


def test_refine_classes_relabels_every_voxel_and_keeps_the_rest():
    floor = floor_slab(8)
    scene = scene_of([floor, (box((2, 2, 2), (4, 4, 4)), TABLE, None)])
    out = refine_classes(scene, _chair_refiner())
    assert out.semantic.tolist() == [CHAIR] * scene.num_voxels
    assert torch.equal(out.keys, scene.keys) and torch.equal(out.tsdf, scene.tsdf)
    assert torch.equal(out.instance, scene.instance)
    assert scene.semantic.tolist() != out.semantic.tolist()  # the input is not changed
    empty = scene_of([floor])
    empty = dataclasses.replace(empty, keys=empty.keys[:0], tsdf=empty.tsdf[:0],
                                weight=empty.weight[:0], semantic=empty.semantic[:0],
                                instance=empty.instance[:0], class_votes=None)
    assert refine_classes(empty, _chair_refiner()) is empty


def test_finished_scene_runs_the_refiner_first_when_the_config_says():
    floor = floor_slab(12)
    scene = scene_of([floor], SceneConfig(regroup_min_voxels=10, floor_band_voxels=0))
    # Refined: the whole slab becomes one chair instance.
    done = finished_scene(scene, _chair_refiner())
    assert done.instances.labels.tolist() == [CHAIR] and set(done.semantic.tolist()) == {CHAIR}
    # Off in the config, or no refiner: the classes stay.
    off = dataclasses.replace(scene, config=dataclasses.replace(scene.config,
                                                                refine_classes=False))
    assert finished_scene(off, _chair_refiner()).semantic.tolist() == scene.semantic.tolist()
    assert finished_scene(scene, None).semantic.tolist() == scene.semantic.tolist()
    assert SceneConfig.for_poses(0.04, z_up=False).refine_classes is False
    assert SceneConfig.for_poses(0.04, z_up=True).refine_classes is True


def test_components_within_groups_and_regroup_by_class():
    coords = torch.tensor([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]])
    comp, k = voxel_components(coords, 6, torch.tensor([7, 7, 9, 9]))
    assert k == 2 and comp[0] == comp[1] != comp[2] == comp[3]
    assert voxel_components(coords, 6)[1] == 1
    with pytest.raises(ValueError, match="groups"):
        voxel_components(coords, 6, torch.tensor([1, 2]))
    # A chair touching a table: one instance across classes, two by class.
    chair, table = box((0, 0, 2), (4, 4, 6)), box((4, 0, 2), (8, 4, 6))
    scene = scene_of([floor_slab(), (chair, CHAIR, None), (table, TABLE, None)])
    assert len(regroup_instances(scene, 10).instances) == 1
    split = regroup_instances(scene, 10, by_class=True)
    assert sorted(split.instances.labels.tolist()) == [CHAIR, TABLE]
    assert split.instances.voxels.tolist() == [64, 64]
    # finished_scene: by class when the refiner ran (None), or as the config says.
    cfg = SceneConfig(regroup_min_voxels=10, floor_band_voxels=0, island_max_voxels=0)
    assert len(finished_scene(dataclasses.replace(scene, config=cfg)).instances) == 1
    forced = dataclasses.replace(cfg, regroup_by_class=True)
    assert len(finished_scene(dataclasses.replace(scene, config=forced)).instances) == 2
    with pytest.raises(ValueError, match="regroup_by_class"):
        SceneConfig(regroup_by_class=1)


def test_neighbour_pairs_list_each_pair_once():
    coords = torch.tensor([[0, 0, 0], [1, 0, 0], [1, 1, 0], [3, 3, 3]])
    a, b = neighbour_pairs(coords, 6)
    pairs = {tuple(sorted(p)) for p in zip(a.tolist(), b.tolist())}
    assert pairs == {(0, 1), (1, 2)} and len(a) == 2
    a26, _ = neighbour_pairs(coords, 26)
    assert len(a26) == 3  # and the diagonal (0, 2)
    z, _ = neighbour_pairs(torch.zeros(0, 3, dtype=torch.int64))
    assert z.numel() == 0
    with pytest.raises(ValueError, match="connectivity"):
        neighbour_pairs(coords, 4)
    with pytest.raises(ValueError, match="coords"):
        neighbour_pairs(coords[:, :2])


def test_absorb_islands_known_answer():
    table = box((0, 0, 0), (10, 10, 2))            # 200 voxels of table
    patch = box((4, 4, 0), (6, 6, 1))              # 4 of them called chair
    sofa = box((20, 0, 0), (25, 5, 2))             # 50 voxels, touching nothing
    wall = box((0, 10, 0), (10, 11, 4))            # 40 wall voxels along the table
    unlabelled = box((4, 4, 2), (5, 5, 3))         # one voxel without a class on top
    state = scene_of([(table, TABLE, None), (patch, CHAIR, None), (sofa, SOFA, None),
                      (wall, WALL, None), (unlabelled, 0, None)])
    out = absorb_islands(state, max_voxels=45)
    coords = state.coords()

    def cls_at(c):
        return out.semantic[(coords == torch.tensor(c)).all(1)].item()

    assert cls_at((4, 4, 0)) == TABLE and cls_at((5, 5, 0)) == TABLE  # the patch went
    assert cls_at((20, 0, 0)) == SOFA          # an island with no labelled border stays
    assert cls_at((0, 10, 3)) == TABLE         # 40 < 45 voxels, bordered by table only
    assert cls_at((4, 4, 2)) == 0               # class 0 is never an island nor a vote
    assert (out.semantic == WALL).sum() == 0
    # With a smaller limit the wall stays, and so does everything but the 4-voxel patch.
    kept = absorb_islands(state, max_voxels=10)
    changed = kept.semantic != state.semantic
    assert changed.sum() == len(patch) and (kept.semantic[changed] == TABLE).all()
    assert torch.equal(out.keys, state.keys) and torch.equal(out.tsdf, state.tsdf)
    assert torch.equal(state.semantic[(coords == torch.tensor((4, 4, 0))).all(1)],
                       torch.tensor([CHAIR]))  # the input is not changed
    empty = scene_of([(box((0, 0, 0), (0, 0, 0)), TABLE, None)])
    assert absorb_islands(empty, 10) is empty
    with pytest.raises(ValueError, match="max_voxels"):
        absorb_islands(state, 0)
    cfg = SceneConfig(regroup_min_voxels=0, floor_band_voxels=0, island_max_voxels=10)
    fin = finished_scene(dataclasses.replace(state, config=cfg))
    assert torch.equal(fin.semantic, kept.semantic)
    with pytest.raises(ValueError, match="island_max_voxels"):
        SceneConfig(island_max_voxels=-1)
