"""The scene's instances regrouped from the fused scene: connected components of its
thing voxels (beyond the paper; run whenever the scene is published,
`eprecon.fusion.online`).

The paper builds instances fragment by fragment: each fragment's mask queries give
fragment-local instances, merged into the scene's by same-class voxel IoU
(`eprecon.fusion.scene`). With the shipped network that yields no usable object (measured
on 6 validation rooms: AP50 0.00; the queries were trained on the early, poor geometry,
and a fragment sees only part of an object). The fused scene, though, holds every object
whole. So the published scene's thing voxels (a class that is
not wall or floor) are split into connected components (6-connected by default),
whatever their classes; each component of at least `min_voxels` voxels becomes one
instance and takes the most common class of its voxels. The voxels keep their own
classes (the benchmark scores an instance by its listed class; relabelling them lowered
mIoU 16.8 -> 13.1). Measured on those rooms: AP50 0.00 -> 0.114, PQ 3.1 -> 8.4 (min 80
voxels; with `floor_by_height` PQ 11.9). A mesh-level prototype that gave each
component its true majority class reached AP50 0.21 and mIoU 38: the per-voxel classes,
not the grouping, limit it now.

Before that, `floor_by_height` makes the floor labels agree with the floor's height;
before that the model's scene refiner (`refine_classes`, `eprecon.model.refiner`), when it
has one, predicts every voxel's class again from its context in the fused scene; and
first of all each voxel takes the class of the probabilities all fragments summed there
(`vote_classes`).

    scene = finished_scene(scene, net.refiner)   # all four, as the scene's config says
    scene = regroup_instances(scene, min_voxels=80)

The graph is built from key lookups of the 13 forward neighbours of every voxel (a
binary search each in the scene's sorted keys), so memory is linear in the voxels, never
a dense grid over the scene's box.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from torch import Tensor

from eprecon.data.labels import SCANNET20_IDS
from eprecon.fusion.scene import InstanceTable, SceneState
from eprecon.geometry.normals import tsdf_normals
from eprecon.geometry.sparse import KeyTable, encode_coords
from eprecon.model.refiner import SceneRefiner, refiner_features

# Half of the 26 neighbour offsets (the other half are their negatives): an undirected
# edge per neighbouring pair.
_FORWARD = [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
            if (dx, dy, dz) > (0, 0, 0)]
CONNECTIVITY = {6: [o for o in _FORWARD if sum(map(abs, o)) == 1],
                18: [o for o in _FORWARD if sum(map(abs, o)) <= 2], 26: _FORWARD}
# An instance's score: the fraction of its voxels of its class times
# 1 - exp(-voxels / SCORE_VOXELS). Components whose voxels agree on a class are more often
# one object of that class, and larger ones more often whole objects (noise is small). On
# 6 validation rooms AP50 0.043 with the size term alone, 0.112 with the agreement alone,
# 0.114 with both.
SCORE_VOXELS = 400.0
FLOOR_ID = 2  # NYU40 floor
# Fewer floor-labelled voxels than this: no floor height is estimated.
MIN_FLOOR_VOXELS = 100


def class_votes(comp: np.ndarray, cls: np.ndarray, k: int) -> np.ndarray:
    """(K, max class + 1) int64: how many voxels of each class each of K components holds
    (`comp` (N,) in 0..K-1, `cls` (N,) non-negative class ids)."""
    votes = np.zeros((k, int(cls.max(initial=0)) + 1), dtype=np.int64)
    np.add.at(votes, (comp, cls), 1)
    return votes


def neighbour_pairs(coords: Tensor, connectivity: int = 6) -> tuple[Tensor, Tensor]:
    """Every pair of neighbouring voxels once, as two (E,) int64 index tensors.

    Args:
        coords: (N, 3) int64 voxel indices, unique.
        connectivity: 6 (faces), 18 (and edges) or 26 (and corners) neighbours.
    """
    if connectivity not in CONNECTIVITY:
        raise ValueError(f"connectivity must be 6, 18 or 26, got {connectivity}")
    if coords.dim() != 2 or coords.shape[1] != 3:
        raise ValueError(f"coords must be (N, 3), got {tuple(coords.shape)}")
    if coords.shape[0] == 0:
        z = torch.zeros(0, dtype=torch.int64)
        return z, z
    keys = encode_coords(coords.long())
    sorted_keys, order = torch.sort(keys)
    # Every neighbour offset against the same voxels: one table, one gather per offset.
    pos = KeyTable(sorted_keys).find_shifted(
        coords.long(), torch.tensor(CONNECTIVITY[connectivity], dtype=torch.int64))
    which, rows = torch.nonzero(pos >= 0, as_tuple=True)  # offset by offset, as before
    return rows, order[pos[which, rows]]


def _components(n: int, src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, int]:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(src.size, dtype=np.int8), (src, dst)), shape=(n, n))
    k, labels = connected_components(graph, directed=False)
    return labels.astype(np.int64), int(k)


def voxel_components(coords: Tensor, connectivity: int = 26,
                     groups: Tensor | None = None) -> tuple[np.ndarray, int]:
    """Connected components of a set of voxels.

    Args:
        coords: (N, 3) int64 voxel indices, unique.
        connectivity: 6 (faces), 18 (and edges) or 26 (and corners) neighbours.
        groups: (N,) int64, or None: neighbours connect only within one group (e.g. a
            class), so that no component spans two.
    Returns:
        (N,) int64 component of each voxel in 0..K-1, and K.
    """
    if connectivity not in CONNECTIVITY:
        raise ValueError(f"connectivity must be 6, 18 or 26, got {connectivity}")
    n = int(coords.shape[0])
    if groups is not None and tuple(groups.shape) != (n,):
        raise ValueError(f"groups must be ({n},), got {tuple(groups.shape)}")
    if n == 0:
        return np.zeros(0, dtype=np.int64), 0
    src, dst = neighbour_pairs(coords, connectivity)
    if groups is not None:
        same = groups[src] == groups[dst]
        src, dst = src[same], dst[same]
    return _components(n, src.numpy(), dst.numpy())


def absorb_islands(state: SceneState, max_voxels: int, rounds: int = 2) -> SceneState:
    """The scene with its small class islands relabelled by their surroundings.

    An island is a 6-connected set of voxels of one class (not 0); one of fewer than
    `max_voxels` voxels takes the class most of the voxels bordering it (6-neighbours of
    another class, not 0) hold; one with no such border keeps its class. `rounds` passes,
    so that islands that merged in the first can still go. A voxel's class comes from
    the views that saw it, so a patch of a few dozen voxels of another class inside an
    object is far more often a mislabelled part of it than an object of its own.
    Measured on 18 unseen rooms (2026-12-18, the shipped network, instances as the defaults
    give them): islands under 100 voxels gave mIoU 40.6 -> 41.0 with refined classes and
    33.4 -> 36.0 without the refiner; under 50, 40.5; under 200, 40.9.

    Args:
        state: the fused scene (not changed). max_voxels: >= 1. rounds: >= 1.
    Returns:
        A new `SceneState` with changed `semantic` (voxels, TSDF, instances unchanged).
    """
    if max_voxels < 1 or rounds < 1:
        raise ValueError(f"max_voxels and rounds must be >= 1, got {max_voxels}, {rounds}")
    if state.num_voxels == 0:
        return state
    src, dst = (t.numpy() for t in neighbour_pairs(state.coords(), 6))
    # Both directions: an island's border is every neighbour of one of its voxels.
    src, dst = np.concatenate([src, dst]), np.concatenate([dst, src])
    sem = state.semantic.numpy().astype(np.int64)
    n = sem.shape[0]
    for _ in range(rounds):
        same = sem[src] == sem[dst]
        comp, k = _components(n, src[same], dst[same])
        small = (np.bincount(comp, minlength=k) < max_voxels)[comp] & (sem > 0)
        border = ~same & small[src] & (sem[dst] > 0)
        if not border.any():
            break
        votes = np.unique(np.stack([comp[src[border]], sem[dst[border]]], 1), axis=0,
                          return_counts=True)
        (isl, cls), count = votes[0].T, votes[1]
        # Per island the most common border class (ties: the smaller NYU40 id, as
        # np.lexsort keeps the sorted order of equal keys).
        order = np.lexsort((-count, isl))
        isl, cls = isl[order], cls[order]
        first = np.r_[True, isl[1:] != isl[:-1]]
        new = np.zeros(k, dtype=np.int64)
        new[isl[first]] = cls[first]
        change = small & (new[comp] > 0)
        sem = np.where(change, new[comp], sem)
    return dataclasses.replace(state, semantic=torch.from_numpy(sem).to(state.semantic.dtype))


def regroup_instances(state: SceneState, min_voxels: int, connectivity: int = 6,
                      relabel: bool = False, by_class: bool = False) -> SceneState:
    """The scene with its instances rebuilt from connected thing voxels (module doc).

    Args:
        state: the fused scene (not changed).
        min_voxels: smallest component that becomes an instance (>= 1); the voxels of
            smaller ones keep their class and get instance 0.
        by_class: components of voxels of one class (neighbours of two classes do not
            connect); False: of thing voxels whatever their classes.
    Returns:
        A new `SceneState`: same voxels and TSDF; thing voxels of kept components carry
        their component's class and instance ids 1..K in order of decreasing size; the
        instance table lists those (score: `SCORE_VOXELS`; fragments 0 .. the last the
        scene saw, as they are no longer known per instance).
    """
    if min_voxels < 1:
        raise ValueError(f"min_voxels must be >= 1, got {min_voxels}")
    sem = state.semantic
    stuff = torch.tensor(state.config.stuff_ids, dtype=sem.dtype)
    thing = (sem > 0) & ~torch.isin(sem, stuff)
    idx = torch.nonzero(thing).squeeze(1)
    comp, k = voxel_components(state.coords()[idx], connectivity,
                               sem[idx] if by_class else None)
    semantic = sem.clone()
    instance = torch.zeros_like(state.instance)
    last = int(state.instances.last_fragment.max()) if len(state.instances) else 0
    if k == 0:
        return dataclasses.replace(state, semantic=semantic, instance=instance,
                                   instances=InstanceTable.empty())
    sizes = np.bincount(comp, minlength=k)
    cls = sem[idx].numpy()
    # Each component's most common class (ties: the smaller NYU40 id).
    votes = class_votes(comp, cls, k)
    majority = votes.argmax(1)
    kept = np.nonzero(sizes >= min_voxels)[0]
    kept = kept[np.argsort(-sizes[kept], kind="stable")]
    new_id = np.zeros(k, dtype=np.int64)
    new_id[kept] = np.arange(1, kept.size + 1)
    ids = torch.from_numpy(new_id[comp])
    on = ids > 0
    instance[idx[on]] = ids[on]
    if relabel:
        semantic[idx[on]] = torch.from_numpy(majority[comp])[on].to(sem.dtype)
    n = kept.size
    vox = torch.from_numpy(sizes[kept].astype(np.int64))
    agree = votes[kept, majority[kept]] / sizes[kept]
    scores = torch.from_numpy(agree * -np.expm1(-sizes[kept] / SCORE_VOXELS)).float()
    f = state.config.iou_factor
    if f == 1:
        cells = vox.clone()
    else:
        cell = encode_coords(torch.div(state.coords()[idx[on]], f, rounding_mode="floor"))
        pairs = torch.unique(torch.stack([ids[on], cell], dim=1), dim=0)
        cells = torch.bincount(pairs[:, 0], minlength=n + 1)[1:]
    table = InstanceTable(torch.arange(1, n + 1, dtype=torch.int64),
                          torch.from_numpy(majority[kept].astype(np.int64)), scores,
                          vox, cells, torch.zeros(n, dtype=torch.int64),
                          torch.full((n,), last, dtype=torch.int64))
    return dataclasses.replace(state, semantic=semantic, instance=instance, instances=table,
                               next_instance_id=max(state.next_instance_id, n + 1))


def floor_height(state: SceneState, floor_id: int = FLOOR_ID) -> int | None:
    """The floor's z voxel index: the most common z among the voxels labelled floor
    (None with fewer than `MIN_FLOOR_VOXELS` of them). Needs +z up."""
    sem = state.semantic
    floor = sem == floor_id
    if int(floor.sum()) < MIN_FLOOR_VOXELS:
        return None
    z = state.coords()[floor, 2]
    lo = int(z.min())
    return int(torch.bincount(z - lo).argmax()) + lo


def floor_by_height(state: SceneState, band_voxels: int, above_voxels: int = 3,
                    min_normal_z: float = 0.7) -> SceneState:
    """Floor labels made consistent with the floor's height (+z up).

    The semantic cue labels a voxel from the pixels it projects to, so the floor next to
    furniture takes the furniture's class and low furniture tops are called floor
    (measured on held-out rooms: 15 % of the floor's vertices called cabinet). The scene
    knows where the floor is: `floor_height`. Voxels within `band_voxels` of it whose
    TSDF normal points up (n_z > `min_normal_z`) become floor; voxels labelled floor more
    than `above_voxels` above it take the most common thing class of their 6-connected
    component of thing voxels (0 where it has none). On 6 validation rooms: mIoU 16.8
    -> 18.1, PQ 8.4 -> 11.9 (stuff 27.9 -> 41.8).

    Args:
        state: the fused scene (not changed). band_voxels: >= 0.
    Returns:
        A new `SceneState` with changed `semantic` (instances untouched); the scene itself
        when it has too little floor to tell its height.
    """
    if band_voxels < 0 or above_voxels < 0:
        raise ValueError("band_voxels and above_voxels must be >= 0")
    fz = floor_height(state)
    if fz is None:
        return state
    coords = state.coords()
    z = coords[:, 2]
    sem = state.semantic.clone()
    up = tsdf_normals(coords, state.tsdf, coords)[:, 2] > min_normal_z
    sem[((z - fz).abs() <= band_voxels) & up] = FLOOR_ID
    wrong = (state.semantic == FLOOR_ID) & (z - fz > above_voxels)
    if bool(wrong.any()):
        stuff = torch.tensor(state.config.stuff_ids, dtype=sem.dtype)
        thing = (sem > 0) & ~torch.isin(sem, stuff) & ~wrong
        idx = torch.nonzero(thing | wrong).squeeze(1)
        comp, k = voxel_components(coords[idx], 6)
        cls = sem[idx].numpy()
        voter = ~wrong[idx].numpy()
        votes = class_votes(comp[voter], cls[voter], k)
        choice = np.where(votes.sum(1) > 0, votes.argmax(1), 0)[comp]
        cls = np.where(voter, cls, choice)
        sem[idx] = torch.from_numpy(cls).to(sem.dtype)
    return dataclasses.replace(state, semantic=sem)


def vote_classes(state: SceneState) -> SceneState:
    """Each voxel's class from the class probabilities the fragments summed there
    (`SceneState.class_votes`): the most likely one, as its NYU40 id. Voxels no fragment
    gave probabilities keep their class; voxels, TSDF and instances are unchanged. A scene
    without any votes is returned as it is.

    Each fragment's head sees a voxel from its own views; the newest fragment's class
    alone (what the scene holds until now) throws the others' evidence away.
    """
    votes = state.class_votes
    assert votes is not None
    voted = votes.sum(1) > 0
    if not bool(voted.any()):
        return state
    nyu = torch.tensor(SCANNET20_IDS, dtype=state.semantic.dtype)
    semantic = torch.where(voted, nyu[votes.argmax(1)], state.semantic)
    return dataclasses.replace(state, semantic=semantic)


def refine_classes(state: SceneState, refiner: SceneRefiner) -> SceneState:
    """The scene's voxel classes predicted again from their context by `refiner`
    (`eprecon.model.refiner`; +z up). Voxels, TSDF and instances unchanged; the voxels
    take the refiner's most likely class. An empty scene is returned as it is.

    Args:
        state: the fused scene (not changed).
        refiner: a trained `SceneRefiner` (put in eval mode here, and left so).
    """
    if state.num_voxels == 0:
        return state
    coords = state.coords()
    feats = refiner_features(coords, state.tsdf, state.semantic, state.config.voxel_size_m,
                             floor_height(state), refiner.config)
    refiner.eval()
    semantic = refiner.classes(feats).to(state.semantic.dtype)
    return dataclasses.replace(state, semantic=semantic)


def finished_scene(state: SceneState, refiner: SceneRefiner | None = None) -> SceneState:
    """The scene as a sequence's end gives it, each step as the scene's config says:
    classes from the fragments' summed class probabilities (`vote_classes`, when the
    config's `vote_classes` is set), then refined by `refiner` (`refine_classes`, when one
    is given and the config's `refine_classes` is set), floor labels fixed by height
    (`floor_by_height`, when its `floor_band_voxels` is set), small class islands
    relabelled (`absorb_islands`, when its `island_max_voxels` is) and instances regrouped
    (`regroup_instances`, unless its `regroup_min_voxels` is 0; by class as its
    `regroup_by_class` says; the `regroup_*` settings as `SceneConfig.resolved` spells
    them out for refined classes or not); else the scene itself."""
    cfg = state.config
    if cfg.vote_classes:
        state = vote_classes(state)
    refined = refiner is not None and cfg.refine_classes
    if refined:
        state = refine_classes(state, refiner)
    return classes_to_instances(state, refined)


def classes_to_instances(state: SceneState, refined: bool) -> SceneState:
    """The passes of `finished_scene` after the classes: the floor rule, islands and
    instances regrouped, each as the scene's config says (`refined`: whether the classes
    were refined, which picks the `regroup_*` settings)."""
    cfg = state.config
    if cfg.floor_band_voxels:
        state = floor_by_height(state, cfg.floor_band_voxels)
    if cfg.island_max_voxels:
        state = absorb_islands(state, cfg.island_max_voxels)
    regroup = cfg.resolved(refined)
    if regroup.regroup_min_voxels:
        state = regroup_instances(state, regroup.regroup_min_voxels,
                                  regroup.regroup_connectivity,
                                  by_class=regroup.regroup_by_class)
    return state
