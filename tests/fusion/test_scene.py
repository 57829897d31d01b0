"""The global scene: voxel fusion across fragments, instance fusion by hashed keys, purity."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch.overrides import TorchFunctionMode

from eprecon.fusion import (
    FragmentResult,
    SceneConfig,
    SceneState,
    block_of_keys,
    empty_scene,
    fuse,
)
from eprecon.geometry.sparse import decode_keys, encode_coords
from eprecon.geometry.volume import VoxelGrid
from eprecon.model.types import LevelOutput, PanopticOutput
from tests.fusion import (
    CHAIR,
    FLOOR,
    TABLE,
    TRUNC_VOXELS,
    WALL,
    box_sdf,
    box_voxels,
    grid_at,
    plane_sdf,
    sdf_fragment,
    voxel_fragment,
)

FLOOR_Z = 0.305
# A chair box split across fragment A ([0, 0.96) m in x) and fragment B ([0.64, 1.60) m).
CHAIR_BOX = ([0.50, 0.30, FLOOR_Z], [1.10, 0.62, 0.70])


def floor_and(*boxes: tuple[tuple, int, int]) -> list:
    return [(plane_sdf(FLOOR_Z), FLOOR, 0)] + [(box_sdf(*b), lab, ins) for b, lab, ins in boxes]


def recount(state: SceneState) -> dict[int, tuple[int, int]]:
    """Brute force: id -> (voxels, IoU cells) from the scene's voxels."""
    f = state.config.iou_factor
    out = {}
    for i in torch.unique(state.instance).tolist():
        if i == 0:
            continue
        c = state.coords()[state.instance == i]
        cells = torch.unique(encode_coords(torch.div(c, f, rounding_mode="floor")))
        out[i] = (int(c.shape[0]), int(cells.numel()))
    return out


def table_counts(state: SceneState) -> dict[int, tuple[int, int]]:
    t = state.instances
    return {int(i): (int(v), int(c)) for i, v, c in zip(t.ids, t.voxels, t.cells)}


def check_invariants(state: SceneState) -> None:
    k = state.keys
    assert bool((k[1:] > k[:-1]).all())
    assert table_counts(state) == recount(state)
    assert state.tsdf.abs().max() <= 1.0 if state.num_voxels else True
    assert bool((state.instance[torch.isin(state.semantic, torch.tensor([1, 2]))] == 0).all())
    if len(state.instances):
        assert int(state.instances.ids.max()) < state.next_instance_id


def fuse_all(state: SceneState, fragments) -> tuple[SceneState, list]:
    deltas = []
    for fr in fragments:
        state, d = fuse(state, fr)
        check_invariants(state)
        deltas.append(d)
    return state, deltas


# -- config and bad input -------------------------------------------------------------------

@pytest.mark.parametrize("kwargs", [
    {"voxel_size_m": 0.0}, {"trunc_voxels": -1.0}, {"merge_iou": 1.0}, {"iou_factor": 0},
    {"iou_factor": 2.0}, {"combine": "max"}, {"max_weight": 0.5}, {"block_voxels": 3},
    {"occ_threshold": float("nan")},
])
def test_config_rejects_bad_settings(kwargs):
    with pytest.raises(ValueError):
        SceneConfig(**kwargs)


def test_config_defaults():
    cfg = SceneConfig()
    assert cfg.voxel_size_m == 0.04 and cfg.trunc_voxels == 3 and cfg.merge_iou == 0.05
    assert cfg.combine == "replace" and cfg.iou_factor == 1 and cfg.stuff_ids == (1, 2)
    assert cfg.trunc_m == pytest.approx(0.12)


def test_bad_fragments_raise():
    good = voxel_fragment(box_voxels((0, 0, 0), (2, 2, 2)), CHAIR, 1, [CHAIR])
    lv = good.level
    state = empty_scene()
    with pytest.raises(ValueError, match="voxels are"):
        grid = VoxelGrid((0.0, 0.0, 0.0), 0.08, (8, 8, 8))
        fuse(state, FragmentResult(grid, dataclasses.replace(lv, grid=grid)))
    with pytest.raises(ValueError, match="lattice"):
        grid = VoxelGrid((0.01, 0.0, 0.0), 0.04, (64, 64, 64))
        fuse(state, FragmentResult(grid, dataclasses.replace(lv, grid=grid)))
    with pytest.raises(ValueError, match="fine level"):
        fuse(state, FragmentResult(grid_at((8, 0, 0), (64, 64, 64)), lv))
    dup = torch.cat([lv.coords, lv.coords[:1]])
    n = dup.shape[0]
    with pytest.raises(ValueError, match="duplicate"):
        fuse(state, FragmentResult(lv.grid, LevelOutput(lv.grid, dup, torch.zeros(n, 0),
                                                        torch.ones(n), torch.zeros(n))))
    with pytest.raises(ValueError, match="outside"):
        out = lv.coords + torch.tensor([63, 0, 0])
        fuse(state, FragmentResult(lv.grid, dataclasses.replace(lv, coords=out)))
    with pytest.raises(ValueError, match="finite"):
        fuse(state, FragmentResult(lv.grid, dataclasses.replace(
            lv, tsdf=torch.full_like(lv.tsdf, float("nan")))))
    pan = dataclasses.replace(good.panoptic, instance=torch.full_like(good.panoptic.instance, 2))
    with pytest.raises(ValueError, match="instance ids"):
        fuse(state, dataclasses.replace(good, panoptic=pan))


# -- empty input, purity --------------------------------------------------------------------

def empty_fragment(grid: VoxelGrid) -> FragmentResult:
    z = torch.zeros(0, dtype=torch.int64)
    level = LevelOutput(grid, torch.zeros((0, 3), dtype=torch.int64), torch.zeros(0, 4),
                        torch.zeros(0), torch.zeros(0))
    pan = PanopticOutput(torch.zeros((0, 3), dtype=torch.int64), z, z, z, torch.zeros(0))
    return FragmentResult(grid, level, pan, 3)


def test_empty_fragment_leaves_the_state_equal():
    s0 = empty_scene()
    s1, d = fuse(s0, empty_fragment(grid_at((0, 0, 0))))
    assert s1 is s0 and d.is_empty and d.dirty_blocks.shape == (0, 3)
    s, _ = fuse(s0, sdf_fragment(grid_at((0, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 1))))
    before = dataclasses.replace(s)
    s2, d = fuse(s, empty_fragment(grid_at((8, 8, 0))))
    assert s2.equals(before) and d.is_empty and len(d.merges.local_ids) == 0
    # A fragment whose voxels are all free and new to the scene changes nothing either.
    free = voxel_fragment(box_voxels((40, 40, 40), (44, 44, 44)), 0, 0, [],
                          occupied=torch.zeros(64, dtype=torch.bool), tsdf=1.0)
    s3, d = fuse(s, free)
    assert s3.equals(before) and d.is_empty


def _snapshot(obj) -> list[torch.Tensor]:
    out = []
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if isinstance(v, torch.Tensor):
            out.append(v.clone())
        elif dataclasses.is_dataclass(v) and not isinstance(v, type):
            out.extend(_snapshot(v))
    return out


def test_fuse_does_not_modify_its_inputs():
    a = sdf_fragment(grid_at((0, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 1)), 0)
    b = sdf_fragment(grid_at((16, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 1)), 1)
    s1, _ = fuse(empty_scene(), a)
    snaps = [_snapshot(x) for x in (s1, b)]
    s1_copy = dataclasses.replace(s1)
    s2, _ = fuse(s1, b)
    for x, snap in zip((s1, b), snaps):
        for before, after in zip(snap, _snapshot(x)):
            assert torch.equal(before, after)
    assert s1.equals(s1_copy) and not s2.equals(s1)
    # Fusing the same inputs again gives the same result (no hidden state).
    s2b, _ = fuse(s1, b)
    assert s2b.equals(s2)


# -- geometry ---------------------------------------------------------------------------------

def test_two_overlapping_fragments_meet_on_the_global_lattice():
    ga, gb = grid_at((0, 0, 0)), grid_at((16, 0, 0))  # 0.64 m apart on the 32 cm lattice
    a = sdf_fragment(ga, floor_and((CHAIR_BOX, CHAIR, 1)), 0)
    b = sdf_fragment(gb, floor_and((CHAIR_BOX, CHAIR, 7)), 1)
    s, (_, db) = fuse_all(empty_scene(), [a, b])
    # The scene holds exactly the occupied voxels of both, in global coordinates.
    glob = []
    for fr, off in ((a, 0), (b, 16)):
        c = fr.level.coords[fr.level.occ_logits > 0] + torch.tensor([off, 0, 0])
        glob.append(encode_coords(c))
    want = torch.unique(torch.cat(glob))
    assert torch.equal(s.keys, want)
    # Every voxel's TSDF is the analytic one (both fragments predict it exactly).
    centres = (s.coords().double() + 0.5) * 0.04
    sdf = torch.minimum(plane_sdf(FLOOR_Z)(centres), box_sdf(*CHAIR_BOX)(centres))
    assert torch.allclose(s.tsdf.double(), (sdf / (0.04 * TRUNC_VOXELS)).clamp(-1, 1), atol=1e-6)
    # Overlap voxels were predicted twice.
    overlap = torch.isin(s.keys, glob[0]) & torch.isin(s.keys, glob[1])
    assert bool(overlap.any())
    assert bool((s.weight[overlap] == 2).all()) and bool((s.weight[~overlap] == 1).all())
    assert torch.equal(db.changed_keys, glob[1].sort().values)


def test_replace_takes_the_newest_values_and_removes_free_voxels():
    vox = box_voxels((10, 10, 10), (14, 14, 14))  # 64 voxels
    s, _ = fuse(empty_scene(), voxel_fragment(vox, CHAIR, 1, [CHAIR], tsdf=0.25))
    occ = torch.ones(64, dtype=torch.bool)
    occ[:16] = False  # the newest fragment says these are free now
    s2, d = fuse(s, voxel_fragment(vox, TABLE, 1, [TABLE], tsdf=-0.5, occupied=occ, index=1))
    assert s2.num_voxels == 48 and torch.equal(d.removed_keys, encode_coords(vox[:16]))
    assert bool((s2.tsdf == -0.5).all()) and bool((s2.semantic == TABLE).all())
    assert bool((s2.weight == 2).all())
    # The chair lost all its voxels to the table: it leaves the table of instances.
    assert d.removed_instances.tolist() == [1]
    assert s2.instances.ids.tolist() == [2] and s2.instances.get(2).label == TABLE
    check_invariants(s2)


def test_average_mode_averages_and_keeps_free_voxels():
    cfg = SceneConfig(combine="average", max_weight=2.0)
    vox = box_voxels((10, 10, 10), (12, 12, 12))
    s, _ = fuse(empty_scene(cfg), voxel_fragment(vox, CHAIR, 1, [CHAIR], tsdf=0.2))
    occ = torch.tensor([True] * 4 + [False] * 4)
    s, d = fuse(s, voxel_fragment(vox, CHAIR, 1, [CHAIR], tsdf=-0.4, occupied=occ))
    assert s.num_voxels == 8 and d.removed_keys.numel() == 0
    assert torch.allclose(s.tsdf, torch.tensor([-0.1] * 4 + [0.2] * 4))
    assert s.weight.tolist() == [2.0] * 4 + [1.0] * 4
    s, _ = fuse(s, voxel_fragment(vox, CHAIR, 1, [CHAIR], tsdf=0.5))
    # Weight capped at 2: (2 * -0.1 + 0.5) / 3 for the first four, (0.2 + 0.5) / 2 for others.
    assert torch.allclose(s.tsdf, torch.tensor([0.1] * 4 + [0.35] * 4))
    assert s.weight.tolist() == [2.0] * 8
    check_invariants(s)


def test_fragment_truncation_is_rescaled_to_the_scene():
    vox = box_voxels((0, 0, 0), (2, 1, 1))
    fr = voxel_fragment(vox, 0, 0, [], tsdf=torch.tensor([0.3, -0.9]))
    s, _ = fuse(empty_scene(), dataclasses.replace(fr, trunc_voxels=6.0))  # 6 / 3 = 2x
    assert s.tsdf.tolist() == pytest.approx([0.6, -1.0])


def test_splice_matches_a_dictionary_model():
    gen = torch.Generator().manual_seed(0)
    for combine in ("replace", "average"):
        cfg = SceneConfig(combine=combine)
        s = empty_scene(cfg)
        ref: dict[int, tuple[float, float]] = {}
        for step in range(12):
            n = int(torch.randint(0, 300, (1,), generator=gen))
            c = torch.unique(torch.randint(0, 12, (n, 3), generator=gen), dim=0)
            t = torch.rand(c.shape[0], generator=gen) * 2 - 1
            occ = torch.rand(c.shape[0], generator=gen) < 0.6
            s, _ = fuse(s, voxel_fragment(c, 0, 0, [], tsdf=t, occupied=occ, index=step))
            for k, tv, o in zip(encode_coords(c).tolist(), t.tolist(), occ.tolist()):
                if o:
                    w, old = ref.get(k, (0.0, 0.0))
                    new = tv if combine == "replace" else (w * old + tv) / (w + 1)
                    ref[k] = (min(w + 1, cfg.max_weight), new)
                elif combine == "replace":
                    ref.pop(k, None)
            assert s.keys.tolist() == sorted(ref)
            assert s.tsdf.tolist() == pytest.approx([ref[k][1] for k in sorted(ref)], abs=1e-6)
            assert s.weight.tolist() == [ref[k][0] for k in sorted(ref)]


# -- instances --------------------------------------------------------------------------------

def test_a_chair_split_across_two_fragments_gets_one_global_id():
    a = sdf_fragment(grid_at((0, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 1)), 0, scores=[0.8])
    b = sdf_fragment(grid_at((16, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 3)), 1,
                     scores=[0.0, 0.0, 0.5])
    s, (da, db) = fuse_all(empty_scene(), [a, b])
    assert da.merges.as_dict() == {1: (1, False, 0.0)}
    g, merged, iou = db.merges.as_dict()[3]
    assert g == 1 and merged and iou > 0.05
    assert s.instances.ids.tolist() == [1] and s.next_instance_id == 2
    info = s.instances.get(1)
    assert info.label == CHAIR and (info.first_fragment, info.last_fragment) == (0, 1)
    # Voxel-weighted mean score: A's voxels at 0.8, B's at 0.5.
    na = int((a.panoptic.instance == 1).sum())
    nb = int((b.panoptic.instance == 3).sum())
    assert info.score == pytest.approx((0.8 * na + 0.5 * nb) / (na + nb), rel=1e-5)
    chair = s.semantic == CHAIR
    assert bool((s.instance[chair] == 1).all()) and bool((s.instance[~chair] == 0).all())


def test_two_chairs_far_apart_get_two_ids():
    other = ([1.25, 0.30, FLOOR_Z], [1.45, 0.50, 0.60])  # only in fragment B
    a = sdf_fragment(grid_at((0, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 1)), 0)
    b = sdf_fragment(grid_at((16, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 1), (other, CHAIR, 2)),
                     1)
    s, (_, db) = fuse_all(empty_scene(), [a, b])
    m = db.merges.as_dict()
    assert m[1][:2] == (1, True) and m[2] == (2, False, 0.0)
    assert s.instances.ids.tolist() == [1, 2]
    assert s.instances.labels.tolist() == [CHAIR, CHAIR]


def test_a_chair_and_a_table_overlapping_do_not_merge():
    table = ([0.55, 0.28, FLOOR_Z], [1.05, 0.64, 0.72])  # nearly the chair's box
    a = sdf_fragment(grid_at((0, 0, 0)), floor_and((CHAIR_BOX, CHAIR, 1)), 0)
    b = sdf_fragment(grid_at((16, 0, 0)), floor_and((table, TABLE, 1)), 1)
    s, (_, db) = fuse_all(empty_scene(), [a, b])
    g, merged, iou = db.merges.as_dict()[1]
    assert not merged and g == 2 and iou == 0.0  # no same-class candidate at all
    assert db.candidate_pairs >= 1  # the chair was looked at, and refused on class
    assert s.instances.labels.tolist() == [CHAIR, TABLE]


def test_stuff_never_becomes_an_instance():
    # The panoptic output (wrongly) gives the floor instance 2 and a wall voxel set a thing
    # instance: neither may reach the scene's instances.
    parts = [(plane_sdf(FLOOR_Z), FLOOR, 2), (box_sdf(*CHAIR_BOX), CHAIR, 1)]
    a = sdf_fragment(grid_at((0, 0, 0)), parts, 0)
    s, (da,) = fuse_all(empty_scene(), [a])
    assert da.merges.as_dict() == {1: (1, False, 0.0)}
    assert s.instances.labels.tolist() == [CHAIR]
    assert bool((s.instance[s.semantic == FLOOR] == 0).all())
    wall = voxel_fragment(box_voxels((40, 0, 0), (41, 8, 8)), WALL, 1, [CHAIR])
    s, (dw,) = fuse_all(s, [wall])
    assert len(dw.merges.local_ids) == 0 and s.instances.ids.tolist() == [1]


B_CUBE = box_voxels((20, 20, 20), (30, 30, 30))  # 1000 voxels


@pytest.mark.parametrize("shift, drop, iou, merged", [
    (5, 0, 500 / 1500, True),
    (9, 0, 100 / 1900, True),   # 0.0526 > 0.05
    (9, 6, 94 / 1900, False),   # A has 994 voxels, 94 shared: 94 / (994 + 1000 - 94)
    (10, 0, 0.0, False),
])
def test_known_iou_values(shift, drop, iou, merged):
    s, _ = fuse(empty_scene(), voxel_fragment(B_CUBE, CHAIR, 1, [CHAIR]))
    a = B_CUBE + torch.tensor([shift, 0, 0])
    if drop:  # remove `drop` voxels of A's overlap slab (x = 29)
        in_slab = torch.nonzero(a[:, 0] == 29).squeeze(1)[:drop]
        a = a[~torch.isin(torch.arange(a.shape[0]), in_slab)]
    s2, d = fuse(s, voxel_fragment(a, CHAIR, 4, [TABLE, TABLE, TABLE, CHAIR], index=1))
    g, m, got = d.merges.as_dict()[4]
    assert got == pytest.approx(iou, abs=1e-12) and m == merged
    assert g == (1 if merged else 2)
    check_invariants(s2)


def test_coarse_iou_cells_merge_surfaces_a_voxel_apart():
    slab_b = box_voxels((0, 0, 0), (1, 8, 8))  # x = 0
    slab_a = box_voxels((1, 0, 0), (2, 8, 8))  # x = 1: the same surface one voxel off
    for factor, merged, iou in ((1, False, 0.0), (2, True, 1.0)):
        s, _ = fuse(empty_scene(SceneConfig(iou_factor=factor)),
                    voxel_fragment(slab_b, CHAIR, 1, [CHAIR]))
        assert s.instances.cells.tolist() == [64 // factor ** 2]
        s, d = fuse(s, voxel_fragment(slab_a, CHAIR, 1, [CHAIR], index=1))
        assert d.merges.as_dict()[1] == (1 if merged else 2, merged, iou)
        check_invariants(s)


def test_coarse_iou_value():
    # B: fine [0, 8)^3 = 4^3 cells; A: fine [1, 9) x [0, 8)^2 = 5 x 4 x 4 cells, 64 shared.
    s, _ = fuse(empty_scene(SceneConfig(iou_factor=2)),
                voxel_fragment(box_voxels((0, 0, 0), (8, 8, 8)), CHAIR, 1, [CHAIR]))
    s, d = fuse(s, voxel_fragment(box_voxels((1, 0, 0), (9, 8, 8)), CHAIR, 1, [CHAIR]))
    assert d.merges.as_dict()[1] == (1, True, pytest.approx(64 / 80))
    check_invariants(s)


@pytest.mark.parametrize("factor", [1, 2])
def test_instance_table_stays_consistent_over_many_fragments(factor):
    gen = torch.Generator().manual_seed(1)
    s = empty_scene(SceneConfig(iou_factor=factor))
    for step in range(15):
        # A few random boxes of random classes, some overlapping earlier ones.
        parts, labels = [], []
        for _ in range(3):
            lo = torch.randint(0, 20, (3,), generator=gen)
            size = torch.randint(2, 7, (3,), generator=gen)
            parts.append(box_voxels(lo.tolist(), (lo + size).tolist()))
            labels.append([CHAIR, TABLE, FLOOR][int(torch.randint(0, 3, (1,), generator=gen))])
        coords = torch.cat(parts)
        inst = torch.cat([torch.full((p.shape[0],), i + 1) for i, p in enumerate(parts)])
        key = encode_coords(coords)
        uniq, first = torch.unique(key, return_inverse=True)
        # Keep one row per voxel (the last box wins).
        rows = torch.full((uniq.numel(),), -1).scatter_reduce(
            0, first, torch.arange(key.numel()), reduce="amax")
        coords, inst = coords[rows], inst[rows]
        sem = torch.tensor(labels)[inst - 1]
        occ = torch.rand(coords.shape[0], generator=gen) < 0.85
        s, _ = fuse(s, voxel_fragment(coords, sem, inst, labels, index=step, occupied=occ))
        check_invariants(s)
    assert len(s.instances) > 0


# -- work is linear in the fragment -----------------------------------------------------------

def _scene_with_clutter(n_far_instances: int, far_voxels_each: int,
                        config: SceneConfig | None = None) -> SceneState:
    """A chair at [20, 30)^3 plus far-away instances that no fragment below touches."""
    s, _ = fuse(empty_scene(config), voxel_fragment(B_CUBE, CHAIR, 1, [CHAIR]))
    if n_far_instances:
        side = round(far_voxels_each ** (1 / 3))
        parts = [box_voxels((100 + 10 * (i % 20), 100 + 10 * (i // 20), 100),
                            (100 + 10 * (i % 20) + side, 100 + 10 * (i // 20) + side,
                             100 + side)) for i in range(n_far_instances)]
        coords = torch.cat(parts)
        inst = torch.cat([torch.full((p.shape[0],), i + 1) for i, p in enumerate(parts)])
        fr = voxel_fragment(coords, CHAIR, inst, [CHAIR] * n_far_instances,
                            dims=(320, 320, 128))
        s, _ = fuse(s, fr)
    return s


def test_candidate_search_does_not_depend_on_the_scene():
    frag = voxel_fragment(B_CUBE + torch.tensor([5, 0, 0]), CHAIR, 1, [CHAIR], index=5)
    small = _scene_with_clutter(0, 0)
    big = _scene_with_clutter(300, 125)
    assert len(big.instances) == 301 and big.num_voxels > 30 * small.num_voxels
    _, d_small = fuse(small, frag)
    _, d_big = fuse(big, frag)
    assert d_small.lookups == d_big.lookups  # keys looked up: the fragment's, nothing else
    assert d_small.candidate_pairs == d_big.candidate_pairs == 1
    assert d_small.merges.as_dict() == d_big.merges.as_dict()
    # Work grows with the fragment: 8x the voxels (of one instance) -> 8x the lookups.
    frag8 = voxel_fragment(box_voxels((25, 20, 20), (45, 40, 40)), CHAIR, 1, [CHAIR])
    _, d8 = fuse(big, frag8)
    assert d8.lookups == 8 * d_big.lookups


class _LargestTensor(TorchFunctionMode):
    """Records the largest tensor any torch call returns."""

    def __init__(self) -> None:
        super().__init__()
        self.largest = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor):
                self.largest = max(self.largest, t.numel())
        return out


@pytest.mark.parametrize("factor", [1, 2])
def test_no_pairwise_structure_is_built(factor):
    # Scene S ~ 30k voxels in 121 instances, fragment N ~ 1.7k voxels: any M x N or
    # N x (instances) structure would exceed the bound by far.
    s = _scene_with_clutter(120, 216, SceneConfig(iou_factor=factor))
    check_invariants(s)
    frag = voxel_fragment(box_voxels((24, 20, 20), (36, 32, 32)), CHAIR, 1, [CHAIR], index=2)
    n = frag.level.coords.shape[0]
    mode = _LargestTensor()
    with mode:
        fuse(s, frag)
    # Linear columns only: the widest is the (S + N, NUM_CLASSES) class votes.
    from eprecon.data.labels import NUM_CLASSES
    assert mode.largest <= NUM_CLASSES * (s.num_voxels + n) + 2 * n * factor ** 3 + 1000
    assert s.num_voxels * n > 50 * mode.largest


# -- dirty blocks ---------------------------------------------------------------------------

def test_dirty_blocks_cover_every_cube_a_voxel_touches():
    b = 16
    for v in ([0, 0, 0], [15, 16, 17], [-1, 31, 33], [2, 14, 8]):
        blocks = block_of_keys(encode_coords(torch.tensor([v])), b)
        got = {tuple(x) for x in blocks.tolist()}
        want = set()
        for d in box_voxels((-2, -2, -2), (2, 2, 2)).tolist():
            cube = [vi + di for vi, di in zip(v, d)]
            want.add(tuple(ci // b for ci in cube))
        assert got == want
    keys = encode_coords(box_voxels((0, 0, 0), (3, 3, 3)))
    assert torch.equal(encode_coords(block_of_keys(keys, b)).sort().values,
                       encode_coords(block_of_keys(keys, b)))
    assert block_of_keys(keys[:0], b).shape == (0, 3)
    assert decode_keys(keys).shape == (27, 3)


def test_the_largest_tensor_probe_sees_a_pairwise_matrix():
    # The probe above would catch an M x N distance matrix.
    mode = _LargestTensor()
    with mode:
        torch.cdist(torch.zeros(300, 3), torch.zeros(200, 3))
    assert mode.largest == 60000


def test_a_sliver_on_a_large_instance_merges_by_containment():
    s, _ = fuse(empty_scene(), voxel_fragment(B_CUBE, CHAIR, 1, [CHAIR]))
    sliver = box_voxels((20, 20, 20), (22, 25, 25))  # 50 voxels, all on B: IoU 0.05
    _, d = fuse(s, voxel_fragment(sliver, CHAIR, 1, [CHAIR], index=1))
    g, merged, iou = d.merges.as_dict()[1]
    assert merged and g == 1 and iou == pytest.approx(50 / 1000)
    # The paper's rule alone (IoU > 0.05) makes it a new instance.
    paper = empty_scene(SceneConfig(merge_containment=None))
    s, _ = fuse(paper, voxel_fragment(B_CUBE, CHAIR, 1, [CHAIR]))
    _, d = fuse(s, voxel_fragment(sliver, CHAIR, 1, [CHAIR], index=1))
    assert d.merges.as_dict()[1][:2] == (2, False)
    # Another class never merges, however contained.
    s, _ = fuse(empty_scene(), voxel_fragment(B_CUBE, CHAIR, 1, [CHAIR]))
    _, d = fuse(s, voxel_fragment(sliver, TABLE, 1, [TABLE], index=1))
    assert d.merges.as_dict()[1][1] is False
    # Half of A on B: exactly the containment threshold (IoU 50 / 1050 < 0.05) merges.
    half = box_voxels((28, 20, 20), (32, 25, 25))  # 100 voxels, 50 on B
    _, d = fuse(fuse(empty_scene(), voxel_fragment(B_CUBE, CHAIR, 1, [CHAIR]))[0],
                voxel_fragment(half, CHAIR, 1, [CHAIR], index=1))
    assert d.merges.as_dict()[1][1] is True  # 50 / 100 = 0.5 >= 0.5
    with pytest.raises(ValueError):
        SceneConfig(merge_containment=0.0)


def _with_logits(fr: FragmentResult, logits: torch.Tensor | None) -> FragmentResult:
    assert fr.panoptic is not None
    return dataclasses.replace(fr, panoptic=dataclasses.replace(fr.panoptic,
                                                                semantic_logits=logits))


def test_class_votes_sum_the_fragments_probabilities():
    from eprecon.data.labels import NUM_CLASSES, SCANNET20_IDS
    from eprecon.fusion.regroup import vote_classes

    chair, table = SCANNET20_IDS.index(CHAIR), SCANNET20_IDS.index(TABLE)
    vox = box_voxels((10, 10, 10), (14, 14, 14))  # 64 voxels
    strong = torch.zeros(64, NUM_CLASSES)
    strong[:, chair] = 5.0
    weak = torch.zeros(64, NUM_CLASSES)
    weak[:, table] = 1.0
    occ = torch.ones(64, dtype=torch.bool)
    occ[:8] = False  # the second fragment frees these: they leave the scene, votes too
    a = _with_logits(voxel_fragment(vox, CHAIR, 1, [CHAIR]), strong)
    b = _with_logits(voxel_fragment(vox, TABLE, 1, [TABLE], occupied=occ, index=1),
                     weak[occ])
    s, _ = fuse_all(empty_scene(), [a, b])
    assert s.num_voxels == 56 and s.class_votes.shape == (56, NUM_CLASSES)
    want = torch.softmax(strong[0], 0) + torch.softmax(weak[0], 0)
    assert torch.allclose(s.class_votes, want.expand(56, -1), atol=1e-6)
    assert torch.allclose(s.class_votes.sum(1), torch.full((56,), 2.0), atol=1e-5)
    # The scene shows the newest fragment's class; the summed evidence says chair.
    assert bool((s.semantic == TABLE).all())
    voted = vote_classes(s)
    assert bool((voted.semantic == CHAIR).all())
    assert torch.equal(voted.instance, s.instance) and torch.equal(voted.keys, s.keys)
    # A fragment without class probabilities adds nothing; new voxels start at zero votes.
    more = box_voxels((14, 10, 10), (15, 14, 14))
    s2, _ = fuse(s, voxel_fragment(torch.cat([vox[8:], more]), TABLE, 1, [TABLE], index=2))
    old = torch.isin(s2.keys, s.keys)
    assert torch.allclose(s2.class_votes[old], s.class_votes)
    assert bool((s2.class_votes[~old] == 0).all())
    # Voxels without votes keep their class.
    v2 = vote_classes(s2)
    assert bool((v2.semantic[old] == CHAIR).all()) and bool((v2.semantic[~old] == TABLE).all())
    # No votes at all: the scene itself.
    s3, _ = fuse(empty_scene(), voxel_fragment(vox, TABLE, 1, [TABLE]))
    assert vote_classes(s3) is s3
    # The finished scene votes first, unless the config says not to.
    from eprecon.fusion.regroup import finished_scene
    off = SceneConfig(regroup_min_voxels=0, floor_band_voxels=0, vote_classes=False)
    assert finished_scene(dataclasses.replace(s, config=off)).semantic.unique().tolist() == [
        TABLE]
    on = dataclasses.replace(off, vote_classes=True)
    assert finished_scene(dataclasses.replace(s, config=on)).semantic.unique().tolist() == [
        CHAIR]


def test_class_votes_reject_bad_input():
    from eprecon.data.labels import NUM_CLASSES

    vox = box_voxels((0, 0, 0), (2, 2, 2))
    with pytest.raises(ValueError, match="semantic_logits"):
        fuse(empty_scene(), _with_logits(voxel_fragment(vox, CHAIR, 1, [CHAIR]),
                                         torch.zeros(8, 3)))
    bad = torch.zeros(8, NUM_CLASSES)
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        fuse(empty_scene(), _with_logits(voxel_fragment(vox, CHAIR, 1, [CHAIR]), bad))
    s, _ = fuse(empty_scene(), voxel_fragment(vox, CHAIR, 1, [CHAIR]))
    with pytest.raises(ValueError, match="class_votes"):
        dataclasses.replace(s, class_votes=torch.zeros(8, 3))
    with pytest.raises(ValueError, match="vote_classes"):
        SceneConfig(vote_classes=1)
