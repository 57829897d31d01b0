"""The published scene: what a user sees after each fragment, with instance ids that last.

A fused scene (`eprecon.fusion.scene.fuse`) holds each voxel's newest fragment's class
and the fragments' query instances. `publish` runs the passes of `finished_scene` after
every fragment: classes voted over fragments, the scene refiner, the floor rule, class
islands and instances from connected components. The scene after the last fragment is
the output: the end of the input adds nothing to it.

The refiner predicts a voxel's class from its context (`refiner_features`: class counts
in boxes and columns around it, within `RefinerConfig.context_voxels`, its TSDF normal,
its height above the floor and its distance to the scene's x, y extent). A fragment
changes the voted classes of some of the voxels it saw and the TSDF of others, and adds
and removes voxels; so `publish` compares the scene with the one it refined last and
refines again exactly the voxels whose features can have changed: those whose cell lies
within the class counts' reach (`RefinerConfig.context_cells`) of a cell where a voxel
changed class, appeared or went; those whose TSDF or a face neighbour's changed (the
normal); every voxel when the floor's height moved; and those whose distance-to-edge
feature the scene's extent moved. Every other voxel keeps its class from the previous
scene, so each published scene has the classes one refinement of the whole of it gives
(measured on a test room's 11 fragments, 2026-12-23: the same classes, with about a
third of the voxels refined per fragment; a fragment changes the class of 0.1-1.2 k
voxels and the TSDF of 4-15 k).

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
import torch.nn.functional as F
from torch import Tensor

from eprecon.fusion.regroup import (
    classes_to_instances,
    finished_scene,
    floor_height,
    vote_classes,
)
from eprecon.fusion.scene import InstanceTable, SceneConfig, SceneState, empty_scene
from eprecon.geometry.sparse import decode_keys, encode_coords, find_keys
from eprecon.model.refiner import SceneRefiner, edge_features, refiner_features

__all__ = ["IdChanges", "PublishedScene", "empty_published", "publish", "relabelled_keys"]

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
        refined_keys: (R,) int64 keys of the voxels the refiner labelled, increasing (all of
            the scene's when it ran); refined: (R,) int64 their refined class (NYU40);
            voted_semantic: (R,) int64 and voted_tsdf: (R,) float the voted class and the
            TSDF the refiner read there.
        floor_base: the z voxel index the refined heights were measured from (the
            floor's, else the scene's lowest voxel); xy_bounds: (2, 2) int64 the scene's
            minimum and maximum x, y voxel index then.
        next_id: the next new instance id.
        changes: what the last `publish` did to the ids.
    """

    scene: SceneState
    refined_keys: Tensor
    refined: Tensor
    voted_semantic: Tensor
    voted_tsdf: Tensor
    floor_base: int | None
    xy_bounds: Tensor
    next_id: int
    changes: IdChanges


def empty_published(config: SceneConfig | None = None) -> PublishedScene:
    z = torch.zeros(0, dtype=torch.int64)
    return PublishedScene(empty_scene(config), z, z, z, torch.zeros(0), None,
                          torch.zeros(2, 2, dtype=torch.int64), 1, IdChanges.empty())


def _in_box(coords: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    return ((coords >= lo) & (coords <= hi)).all(1)


def _dilated_cells(cells: Tensor, dirty: Tensor, reach: tuple[int, int]) -> Tensor:
    """(V,) bool: whether each of the (V, 3) int64 `cells` lies within `reach` (cells
    along x, y / along z) of one of the (D, 3) int64 `dirty` cells (D >= 1)."""
    rxy, rz = reach
    pad = torch.tensor([rxy, rxy, rz])
    lo = dirty.min(0).values - pad
    dims = (dirty.max(0).values + pad - lo + 1).tolist()
    grid = torch.zeros(1, 1, *dims)
    d = dirty - lo
    grid[0, 0, d[:, 0], d[:, 1], d[:, 2]] = 1.0
    # Separable: a box max is the max along each axis in turn.
    for k in ((2 * rxy + 1, 1, 1), (1, 2 * rxy + 1, 1), (1, 1, 2 * rz + 1)):
        grid = F.max_pool3d(grid, k, stride=1, padding=tuple(x // 2 for x in k))
    c = cells - lo
    inside = ((c >= 0) & (c < torch.tensor(dims))).all(1)
    c = c.clamp(min=0)
    c = torch.minimum(c, torch.tensor(dims) - 1)
    return inside & (grid[0, 0, c[:, 0], c[:, 1], c[:, 2]] > 0)


def _refine_changed(prev: PublishedScene, voted: SceneState, refiner: SceneRefiner
                    ) -> tuple[Tensor, int, Tensor]:
    """The refined class of every voxel of `voted`, (V,) int64: `prev`'s where the
    voxel's features cannot have changed since (module doc), the refiner's elsewhere;
    with the floor base and the (2, 2) x, y bounds they were computed with."""
    sem, tsdf = voted.semantic, voted.tsdf
    coords = voted.coords()
    size = voted.config.voxel_size_m
    rc = refiner.config
    fz = floor_height(voted)
    base = fz if fz is not None else int(coords[:, 2].min())
    xy = coords[:, :2]
    bounds = torch.stack([xy.min(0).values, xy.max(0).values])
    if not prev.refined_keys.numel() or prev.floor_base != base:
        todo = torch.ones_like(sem, dtype=torch.bool)
        out = sem.clone()
    else:
        rows = find_keys(prev.refined_keys, voted.keys)
        r = rows.clamp(min=0)
        new = rows < 0
        out = torch.where(new, sem, prev.refined[r])
        gone = find_keys(voted.keys, prev.refined_keys) < 0
        gone_coords = decode_keys(prev.refined_keys[gone])
        # Class counts: a voxel reads the cells around its own.
        counts_moved = new | (prev.voted_semantic[r] != sem)
        dirty = torch.cat([coords[counts_moved], gone_coords])
        todo = counts_moved.clone()
        if dirty.numel():
            cells = torch.div(coords, rc.cell_voxels, rounding_mode="floor")
            dirty_cells = torch.unique(torch.div(dirty, rc.cell_voxels, rounding_mode="floor"),
                                       dim=0)
            todo |= _dilated_cells(cells, dirty_cells, rc.context_cells)
        # The TSDF and its normal: a voxel and its six neighbours.
        tsdf_moved = new | (prev.voted_tsdf[r] != tsdf)
        moved = torch.cat([coords[tsdf_moved], gone_coords])
        if moved.numel():
            steps = torch.cat([torch.zeros(1, 3, dtype=torch.int64),
                               torch.eye(3, dtype=torch.int64),
                               -torch.eye(3, dtype=torch.int64)])
            near = encode_coords((moved[:, None, :] + steps[None]).reshape(-1, 3))
            todo |= find_keys(torch.unique(near), voted.keys) >= 0
        if not torch.equal(prev.xy_bounds, bounds):
            old = edge_features(coords, (prev.xy_bounds[0], prev.xy_bounds[1]), size, rc)
            now = edge_features(coords, (bounds[0], bounds[1]), size, rc)
            todo |= (old != now).any(1)
    if bool(todo.any()):
        reach_xy, reach_z = rc.context_voxels
        reach = torch.tensor([reach_xy, reach_xy, reach_z], dtype=torch.int64)
        c = coords[todo]
        ctx = torch.nonzero(_in_box(coords, c.min(0).values - reach,
                                    c.max(0).values + reach)).squeeze(1)
        feats = refiner_features(coords[ctx], tsdf[ctx], sem[ctx], size, base, rc,
                                 xy_bounds=(bounds[0], bounds[1]))
        keep = todo[ctx]
        refiner.eval()
        out[ctx[keep]] = refiner.classes(feats[keep]).to(out.dtype)
    return out, base, bounds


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
    overlap: dict[tuple[int, int], int] = {}  # (component, previous id) -> shared voxels
    if len(pairs):
        uniq, counts = np.unique(pairs, axis=0, return_counts=True)
        overlap = {(c, o): n for (c, o), n in zip(uniq.tolist(), counts.tolist())}
    for (c, o), _ in sorted(overlap.items(), key=lambda t: -t[1]):
        if c not in mapping and o not in taken:
            mapping[c] = o
            taken.add(o)
    new_ids: list[int] = []
    for c in comp_ids.tolist():
        if c not in mapping:
            mapping[c] = next_id
            new_ids.append(next_id)
            next_id += 1
    by_old: dict[int, list[int]] = {}
    for c, o in sorted(overlap):
        by_old.setdefault(o, []).append(c)
    merged_from, merged_into, split_from, split_into = [], [], [], []
    for o, comps in by_old.items():
        if o not in taken:  # every component it overlaps kept another id: merged
            merged_from.append(o)
            merged_into.append(mapping[max(comps, key=lambda c: overlap[(c, o)])])
        for c in comps:
            if mapping[c] != o and mapping[c] in new_ids:
                split_from.append(o)
                split_into.append(mapping[c])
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
    """The published scene after a fragment (module doc): the passes of `finished_scene`,
    the refiner on the voxels whose features the fragment changed, `prev`'s instance ids
    kept.

    Args:
        prev: the published scene before it (`empty_published` at the start).
        scene: the fused scene after it (not changed).
        fragment: the fragment's index (the instances' `first_fragment` /
            `last_fragment`).
        refiner: the model's scene refiner, or None.
    """
    cfg = scene.config
    if scene.num_voxels == 0:
        return dataclasses.replace(prev, scene=scene, changes=IdChanges.empty())
    refining = refiner is not None and cfg.refine_classes
    refined_keys = refined = voted_sem = torch.zeros(0, dtype=torch.int64)
    voted_tsdf = torch.zeros(0)
    base, bounds = None, torch.zeros(2, 2, dtype=torch.int64)
    if refining:
        assert refiner is not None
        voted = vote_classes(scene) if cfg.vote_classes else scene
        sem, base, bounds = _refine_changed(prev, voted, refiner)
        refined_keys, refined = voted.keys, sem
        voted_sem, voted_tsdf = voted.semantic, voted.tsdf
        state = classes_to_instances(dataclasses.replace(voted, semantic=sem), True)
    else:
        state = finished_scene(scene, None)
    if cfg.resolved(refining).regroup_min_voxels:
        t = state.instances
        if len(t):
            state = dataclasses.replace(state, instances=dataclasses.replace(
                t, last_fragment=torch.full_like(t.last_fragment, int(fragment)),
                first_fragment=torch.full_like(t.first_fragment, int(fragment))))
        state, next_id, changes = _stable_ids(prev.scene, state, prev.next_id)
    else:
        next_id, changes = prev.next_id, IdChanges.empty()
    return PublishedScene(state, refined_keys, refined, voted_sem, voted_tsdf, base, bounds,
                          next_id, changes)


def relabelled_keys(before: SceneState, after: SceneState) -> Tensor:
    """(C,) int64 keys of the voxels of `after` that are new or whose published class or
    instance differs from `before`'s (a mesh's vertex labels come from them)."""
    if before.keys.numel() == 0:
        return after.keys
    rows = find_keys(before.keys, after.keys)
    r = rows.clamp(min=0)
    changed = (rows < 0) | (before.semantic[r] != after.semantic) | \
        (before.instance[r] != after.instance)
    return after.keys[changed]
