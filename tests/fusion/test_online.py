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


class _Counting:
    """A scene refiner that records how many voxels it was asked to classify."""

    def __init__(self, refiner) -> None:
        self.inner, self.config, self.calls = refiner, refiner.config, []

    def eval(self):
        self.inner.eval()
        return self

    def classes(self, features):
        self.calls.append(len(features))
        return self.inner.classes(features)


def _random_refiner():
    # Random weights: its classes depend on every feature, so that a voxel refined from
    # stale features would show.
    from eprecon.model.refiner import RefinerConfig, SceneRefiner

    torch.manual_seed(0)
    net = SceneRefiner(RefinerConfig(hidden=16)).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(4.0)
    return net


def test_each_published_scene_has_the_classes_one_refinement_of_the_whole_scene_gives():
    from eprecon.geometry.sparse import encode_coords

    cfg = dataclasses.replace(CFG, refine_classes=True)
    near, far = box((0, 0, 4), (6, 6, 10)), box((60, 60, 4), (66, 66, 10))
    floor = floor_slab(70)
    refiner = _Counting(_random_refiner())
    scene0 = scene_of([floor, (near, TABLE, None), (far, TABLE, None)], cfg)
    p0 = publish(empty_published(cfg), scene0, 0, refiner)
    assert torch.equal(p0.scene.semantic, finished_scene(scene0, refiner.inner).semantic)
    assert len(set(p0.scene.semantic.tolist())) > 2  # the refiner's classes do vary
    assert refiner.calls == [scene0.num_voxels]
    # A fragment relabels the near box: the voxels whose cell lies within the class
    # counts' reach of its cells are refined again, the far box keeps its classes, and
    # the scene is what one refinement of the whole of it gives.
    scene1 = scene_of([floor, (near, SOFA, None), (far, TABLE, None)], cfg)
    p1 = publish(p0, scene1, 1, refiner)
    assert torch.equal(p1.scene.semantic, finished_scene(scene1, refiner.inner).semantic)
    rxy, rz = refiner.config.context_cells
    reach = torch.tensor([rxy, rxy, rz])
    cv = refiner.config.cell_voxels
    cells, near_cells = scene1.coords() // cv, near // cv
    within = ((cells >= near_cells.min(0).values - reach) &
              (cells <= near_cells.max(0).values + reach)).all(1)
    assert refiner.calls[1] == int(within.sum()) < scene1.num_voxels
    # A TSDF change refines the voxel and its six neighbours (the normal) only.
    tsdf = scene1.tsdf.clone()
    k = int(torch.nonzero(torch.isin(scene1.keys, encode_coords(far))).squeeze(1)[13])
    tsdf[k] += 0.25
    moved = dataclasses.replace(scene1, tsdf=tsdf)
    pm = publish(p1, moved, 2, refiner)
    assert torch.equal(pm.scene.semantic, finished_scene(moved, refiner.inner).semantic)
    assert 1 < refiner.calls[2] <= 7
    refiner.calls.pop()
    # Published again unchanged: nothing to refine.
    p2 = publish(p1, scene1, 2, refiner)
    assert len(refiner.calls) == 2 and torch.equal(p2.scene.semantic, p1.scene.semantic)
    # The scene grows along x: the distance-to-edge feature moves for the voxels near the
    # old and new edges, which are refined again; still equal to one whole refinement.
    wall = box((90, 0, 0), (91, 10, 20))
    scene3 = scene_of([floor, (near, SOFA, None), (far, TABLE, None), (wall, TABLE, None)],
                      cfg)
    p3 = publish(p2, scene3, 3, refiner)
    assert torch.equal(p3.scene.semantic, finished_scene(scene3, refiner.inner).semantic)
    assert int(p3.xy_bounds[1, 0]) == 90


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
