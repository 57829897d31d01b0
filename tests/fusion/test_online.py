"""The published scene after each fragment: the end passes' instances with ids that last."""

from __future__ import annotations

import dataclasses

import torch

from eprecon.fusion.online import empty_published, publish, relabelled_keys
from eprecon.fusion.regroup import finished_scene
from eprecon.fusion.scene import SceneConfig
from tests.fusion.test_regroup import CHAIR, SOFA, TABLE, box, floor_slab, scene_of

# Components of 10 voxels or more become instances; no votes, refiner or floor rule, so
# that the scenes below are read as given.
CFG = SceneConfig(regroup_min_voxels=10, vote_classes=False, floor_band_voxels=0,
                  island_max_voxels=0)


def _ids_at(published, coords: torch.Tensor) -> set[int]:
    from eprecon.geometry.sparse import encode_coords

    inst = dict(zip(published.scene.keys.tolist(), published.scene.instance.tolist()))
    return {inst[int(k)] for k in encode_coords(coords)}


def test_an_object_keeps_its_id_as_it_grows_and_a_new_one_gets_a_new_id():
    chair = box((2, 2, 2), (5, 5, 4))              # 18 voxels
    p0 = publish(empty_published(CFG), scene_of([floor_slab(), (chair, CHAIR, None)], CFG), 0)
    assert _ids_at(p0, chair) == {1} and p0.changes.new_ids.tolist() == [1]
    # The chair grows and a larger table appears: without the persistence the table,
    # now the largest component, would take id 1.
    bigger = box((2, 2, 2), (5, 5, 7))
    table = box((10, 10, 2), (15, 15, 5))
    p1 = publish(p0, scene_of([floor_slab(), (bigger, CHAIR, None), (table, TABLE, None)],
                              CFG), 1)
    assert _ids_at(p1, bigger) == {1} and _ids_at(p1, table) == {2}
    assert p1.changes.new_ids.tolist() == [2] and p1.changes.merged_from.numel() == 0
    table_rows = p1.scene.instances
    assert table_rows.ids.tolist() == [1, 2]
    assert table_rows.labels.tolist() == [CHAIR, TABLE]
    # First seen in fragment 0 and 1, both in the last fragment.
    assert table_rows.first_fragment.tolist() == [0, 1]
    assert table_rows.last_fragment.tolist() == [1, 1]
    # Same classes and voxels as the end passes give; only the ids may differ.
    fin = finished_scene(scene_of([floor_slab(), (bigger, CHAIR, None),
                                   (table, TABLE, None)], CFG))
    assert torch.equal(fin.semantic, p1.scene.semantic)
    assert torch.equal(fin.instance > 0, p1.scene.instance > 0)


def test_merges_and_splits_are_reported():
    left, right = box((2, 2, 2), (5, 5, 5)), box((7, 2, 2), (10, 5, 5))
    bridge = box((5, 2, 2), (7, 5, 5))
    p0 = publish(empty_published(CFG), scene_of([floor_slab(), (left, CHAIR, None),
                                                (right, CHAIR, None)], CFG), 0)
    a, b = _ids_at(p0, left).pop(), _ids_at(p0, right).pop()
    assert a != b
    # A bridge joins them: one object, one of the two ids, the other merged into it.
    p1 = publish(p0, scene_of([floor_slab(), (left, CHAIR, None), (bridge, CHAIR, None),
                               (right, CHAIR, None)], CFG), 1)
    joined = _ids_at(p1, torch.cat([left, right]))
    assert len(joined) == 1 and joined <= {a, b}
    assert p1.changes.merged_from.tolist() == list({a, b} - joined)
    assert p1.changes.merged_into.tolist() == list(joined)
    # It breaks again: the id stays on one part, the other is a split with a new id.
    p2 = publish(p1, scene_of([floor_slab(), (left, CHAIR, None), (right, CHAIR, None)],
                              CFG), 2)
    kept = joined.pop()
    ids = [_ids_at(p2, left).pop(), _ids_at(p2, right).pop()]
    assert kept in ids
    new = [i for i in ids if i != kept]
    assert new[0] not in (a, b) and p2.changes.split_from.tolist() == [kept]
    assert p2.changes.split_into.tolist() == new


def test_an_empty_scene_and_a_scene_without_things():
    p = publish(empty_published(CFG), scene_of([floor_slab()], CFG), 0)
    assert len(p.scene.instances) == 0 and int(p.scene.instance.abs().sum()) == 0
    assert p.next_id == 1
    # The published scene is a new state: the fused one is not changed.
    st = scene_of([floor_slab(), (box((2, 2, 2), (5, 5, 5)), CHAIR, None)], CFG)
    before = st.instance.clone()
    publish(p, st, 1)
    assert torch.equal(st.instance, before)
    z = dataclasses.replace(st, keys=st.keys[:0], tsdf=st.tsdf[:0], weight=st.weight[:0],
                            semantic=st.semantic[:0], instance=st.instance[:0],
                            class_votes=None)
    assert publish(p, z, 2).scene.num_voxels == 0


def test_the_refiner_runs_where_the_camera_has_left_and_at_the_end_on_the_rest():
    from eprecon.geometry.sparse import encode_coords
    from tests.fusion.test_regroup import _chair_refiner

    cfg = dataclasses.replace(CFG, refine_classes=True)
    near, far = box((0, 0, 0), (4, 4, 4)), box((60, 60, 0), (64, 64, 4))
    scene = scene_of([(near, TABLE, None), (far, TABLE, None)], cfg)
    refiner = _chair_refiner()
    reach_xy, reach_z = refiner.config.context_voxels
    assert (reach_xy, reach_z) == (8, 18)
    # The fragment touched the near box: the far one has settled and is refined.
    p0 = publish(empty_published(cfg), scene, 0, encode_coords(near), refiner)
    cls = dict(zip(p0.scene.keys.tolist(), p0.scene.semantic.tolist()))
    assert {cls[int(k)] for k in encode_coords(far)} == {CHAIR}
    assert {cls[int(k)] for k in encode_coords(near)} == {TABLE}
    assert p0.refined_keys.tolist() == sorted(encode_coords(far).tolist())
    assert set(p0.refined_from.tolist()) == {TABLE}
    # The end: every voxel is refined, as one pass over the finished scene does.
    p1 = publish(p0, scene, 1, None, refiner, finish=True)
    assert set(p1.scene.semantic.tolist()) == {CHAIR}
    assert torch.equal(p1.scene.semantic, finished_scene(scene, refiner).semantic)
    # A voxel whose voted class changed since it was refined is refined again once it
    # has settled (the far box), and shows its voted class until then (the near one).
    moved = dataclasses.replace(scene, semantic=torch.full_like(scene.semantic, SOFA))
    p2 = publish(p0, moved, 1, encode_coords(near), refiner)
    far_rows = torch.isin(p2.refined_keys, encode_coords(far))
    assert int(far_rows.sum()) == len(far) and set(p2.refined_from[far_rows].tolist()) == {SOFA}
    assert not bool(torch.isin(p2.refined_keys, encode_coords(near)).any())
    cls = dict(zip(p2.scene.keys.tolist(), p2.scene.semantic.tolist()))
    assert {cls[int(k)] for k in encode_coords(near)} == {SOFA}
    assert {cls[int(k)] for k in encode_coords(far)} == {CHAIR}


def test_relabelled_keys_are_the_new_voxels_and_those_whose_labels_changed():
    chair, table = box((2, 2, 2), (5, 5, 4)), box((10, 10, 2), (15, 15, 5))
    before = scene_of([floor_slab(), (chair, CHAIR, None)], CFG)
    after = scene_of([floor_slab(), (chair, TABLE, None), (table, TABLE, None)], CFG)
    from eprecon.geometry.sparse import encode_coords

    want = torch.sort(encode_coords(torch.cat([chair, table]))).values
    assert torch.equal(relabelled_keys(before, after), want)
    assert relabelled_keys(before, before).numel() == 0
    empty = dataclasses.replace(before, keys=before.keys[:0], tsdf=before.tsdf[:0],
                                weight=before.weight[:0], semantic=before.semantic[:0],
                                instance=before.instance[:0], class_votes=None)
    assert torch.equal(relabelled_keys(empty, after), after.keys)
