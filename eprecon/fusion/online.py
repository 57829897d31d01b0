"""The published scene: what a user sees after each fragment, with instance ids that last.

A fused scene (`eprecon.fusion.scene.fuse`) holds each voxel's newest fragment's class
and the fragments' query instances. The output adds the end passes of `finished_scene`:
classes voted over fragments, the scene refiner, the floor rule, class islands and
instances from connected components. `publish` runs the passes after every fragment
but the refiner, whose cost grows with what it re-reads (on 2 threads, 2026-12-23: 3.1 s
once for a room of 136k voxels; after every fragment 15 s, and still 5x with only the
voxels near a class change re-refined, because each fragment's votes change classes
across its whole volume), so it runs once, when the input ends (`publish(...,
refiner=...)`).

Instance ids persist: each component takes the id of the previously published instance
it overlaps most (by voxels, largest overlaps first, one id per component); a component
that finds none gets a new id. A previous instance whose voxels now lie only in
components that kept other ids was merged; one whose voxels now form several components
keeps its id on the best-overlapping one, and the others are its splits (`IdChanges`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from eprecon.fusion.regroup import finished_scene
from eprecon.fusion.scene import InstanceTable, SceneConfig, SceneState, empty_scene
from eprecon.geometry.sparse import find_keys
from eprecon.model.refiner import SceneRefiner

__all__ = ["IdChanges", "PublishedScene", "empty_published", "publish"]

@dataclass(frozen=True, eq=False)
class IdChanges:
    """How one `publish` changed the instance ids.

    Attributes:
        merged_from, merged_into: (M,) int64: instance `merged_from[i]` of the previous
            published scene now lies in instance `merged_into[i]` (it no longer exists).
        split_from, split_into: (S,) int64: part of instance `split_from[i]` is now the
            new instance `split_into[i]` (the old id stays on its largest part).
        new_ids: (N,) int64 ids that appeared (splits included).
    """

    merged_from: Tensor
    merged_into: Tensor
    split_from: Tensor
    split_into: Tensor
    new_ids: Tensor

    @classmethod
    def empty(cls) -> IdChanges:
        z = torch.zeros(0, dtype=torch.int64)
        return cls(z, z, z, z, z)


@dataclass(frozen=True, eq=False)
class PublishedScene:
    """The scene as a user sees it after a fragment. Never changed in place.

    Attributes:
        scene: the fused scene's voxels and TSDF with the published classes, instances
            and instance table.
        next_id: the next new instance id.
        changes: what the last `publish` did to the ids.
    """

    scene: SceneState
    next_id: int
    changes: IdChanges


def empty_published(config: SceneConfig | None = None) -> PublishedScene:
    return PublishedScene(empty_scene(config), 1, IdChanges.empty())


def _stable_ids(prev: SceneState, new: SceneState, next_id: int
                ) -> tuple[SceneState, int, IdChanges]:
    """`new`'s instances renumbered to persist `prev`'s ids (module doc)."""
    inst = new.instance
    rows = find_keys(prev.keys, new.keys)
    old = torch.where(rows >= 0, prev.instance[rows.clamp(min=0)], torch.zeros_like(inst)) \
        if prev.keys.numel() else torch.zeros_like(inst)
    comp_ids = new.instances.ids.numpy()
    both = (inst > 0) & (old > 0)
    pairs = np.stack([inst[both].numpy(), old[both].numpy()], 1)
    mapping: dict[int, int] = {}
    taken: set[int] = set()
    if len(pairs):
        uniq, counts = np.unique(pairs, axis=0, return_counts=True)
        for (c, o), _ in sorted(zip(uniq.tolist(), counts.tolist()), key=lambda t: -t[1]):
            if c not in mapping and o not in taken:
                mapping[c], taken = o, taken | {o}
        overlap_new = {int(o): set(uniq[uniq[:, 1] == o, 0].tolist())
                       for o in np.unique(uniq[:, 1])}
    else:
        overlap_new = {}
    new_ids: list[int] = []
    for c in comp_ids.tolist():
        if c not in mapping:
            mapping[c] = next_id
            new_ids.append(next_id)
            next_id += 1
    merged_from, merged_into, split_from, split_into = [], [], [], []
    for o, comps in overlap_new.items():
        if o not in taken:  # every component it overlaps kept another id: merged
            best = max(comps, key=lambda c: int(((inst == c) & (old == o)).sum()))
            merged_from.append(o)
            merged_into.append(mapping[int(best)])
        for c in sorted(comps):
            if mapping[int(c)] != o and mapping[int(c)] in new_ids:
                split_from.append(o)
                split_into.append(mapping[int(c)])
    lut = torch.zeros(int(comp_ids.max()) + 1 if comp_ids.size else 1, dtype=torch.int64)
    for c, g in mapping.items():
        lut[c] = g
    instance = torch.where(inst > 0, lut[inst.clamp(min=0)], inst)
    t = new.instances
    gid = lut[t.ids] if len(t) else t.ids
    order = torch.argsort(gid)
    first = t.first_fragment.clone()
    prow = prev.instances.rows(gid) if len(t) else gid
    kept_first = prow >= 0
    first[kept_first] = prev.instances.first_fragment[prow[kept_first]]
    table = InstanceTable(gid[order], t.labels[order], t.scores[order], t.voxels[order],
                          t.cells[order], first[order], t.last_fragment[order])
    as_t = lambda v: torch.tensor(v, dtype=torch.int64)  # noqa: E731
    changes = IdChanges(as_t(merged_from), as_t(merged_into), as_t(split_from),
                        as_t(split_into), as_t(new_ids))
    scene = dataclasses.replace(new, instance=instance, instances=table,
                                next_instance_id=next_id)
    return scene, next_id, changes


def publish(prev: PublishedScene, scene: SceneState, fragment: int,
            refiner: SceneRefiner | None = None) -> PublishedScene:
    """The published scene after a fragment (module doc): `finished_scene(scene,
    refiner)` with `prev`'s instance ids kept.

    Args:
        prev: the published scene before it (`empty_published` at the start).
        scene: the fused scene after it (not changed).
        fragment: the fragment's index (the instances' `first_fragment` /
            `last_fragment`).
        refiner: the scene refiner, at the end of the input; None after a fragment.
    """
    state = finished_scene(scene, refiner)
    t = state.instances
    if len(t):
        state = dataclasses.replace(state, instances=dataclasses.replace(
            t, last_fragment=torch.full_like(t.last_fragment, int(fragment)),
            first_fragment=torch.full_like(t.first_fragment, int(fragment))))
    state, next_id, changes = _stable_ids(prev.scene, state, prev.next_id)
    return PublishedScene(state, next_id, changes)
