import gc
import math

import pytest
import torch
from torch.nn import functional as F

from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.geometry.sparse import decode_keys, encode_coords
from eprecon.geometry.volume import VoxelGrid, child_coords, level_grids
from eprecon.model.projection import masked_mean_var, project_to_views, sample_features
from eprecon.model.recon import (
    CoarseToFineRecon,
    ReconConfig,
    backproject_features,
    cap_parents,
    gather_state,
    recon_losses,
    update_state,
)
from eprecon.model.types import (
    FragmentInput,
    LevelOutput,
    LevelTargets,
    ReconOutput,
    ReconState,
    SparseState,
    lattice_offset,
)

K = Intrinsics(80.0, 80.0, 47.5, 35.5, 96, 72)
FBV = VoxelGrid((0.0, 0.0, 0.0), 0.08, (16, 16, 16))  # levels 4^3 / 8^3 / 16^3
IN_CH = (8, 12, 16)
CFG = ReconConfig(channels=(8, 8, 8))


def fragment(fbv: VoxelGrid = FBV, n: int = 3) -> FragmentInput:
    cx = fbv.origin_m[0] + 0.64
    poses = torch.stack([look_at([cx - 0.2 + 0.2 * i, fbv.origin_m[1] - 1.0, 1.0],
                                 [cx, fbv.origin_m[1] + 0.64, 0.5]) for i in range(n)]).float()
    return FragmentInput(torch.rand(n, 3, 72, 96), K.matrix().expand(n, 3, 3), poses, fbv)


def features(n: int = 3, seed: int = 0, requires_grad: bool = False) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = ((18, 24), (9, 12), (5, 6))
    return [torch.rand(n, c, *hw, generator=g).requires_grad_(requires_grad)
            for c, hw in zip(IN_CH, shapes)]


def model(cfg: ReconConfig = CFG, seed: int = 0) -> CoarseToFineRecon:
    torch.manual_seed(seed)
    return CoarseToFineRecon(IN_CH, cfg)


INIT = torch.tensor([[x, y, z] for x in range(4) for y in range(4) for z in (1, 2)])


def targets(fbv: VoxelGrid = FBV) -> list[LevelTargets]:
    """A horizontal surface at z = 0.5 m, all observed."""
    out = []
    for grid in level_grids(fbv):
        z = grid.centers()[:, 2].view(grid.dims)
        trunc = 3 * grid.voxel_size_m
        tsdf = ((z - 0.5) / trunc).clamp(-1, 1)
        zeros = torch.zeros(grid.dims, dtype=torch.int64)
        out.append(LevelTargets(tsdf, torch.ones(grid.dims, dtype=torch.bool), zeros, zeros))
    return out


def force_occupancy(m: CoarseToFineRecon, logit: float) -> None:
    for level in m.levels:
        last = level.occ_head[-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.constant_(last.bias, logit)


def keys(coords: torch.Tensor) -> set[int]:
    return set(encode_coords(coords).tolist())


def test_shapes_per_level_and_state():
    m = model().eval()
    out, state = m(fragment(), features(), INIT, ReconState())
    assert len(out.levels) == 3 and len(state.levels) == 3
    for lvl, grid, c in zip(out.levels, level_grids(FBV), CFG.channels):
        n = lvl.coords.shape[0]
        assert lvl.grid == grid
        assert lvl.coords.dtype == torch.int64 and lvl.feats.shape == (n, c)
        assert lvl.occ_logits.shape == (n,) and lvl.tsdf.shape == (n,)
        assert bool(grid.contains(lvl.coords).all())
        assert lvl.tsdf.abs().max() <= 1.0 if n else True
    assert out.levels[0].coords.shape[0] == INIT.shape[0]
    assert out.fine is out.levels[-1]


def test_children_of_occupied_voxels_only():
    m = model().eval()
    force_occupancy(m, 10.0)  # everything occupied: all children
    out, _ = m(fragment(), features(), INIT, ReconState())
    assert [lvl.coords.shape[0] for lvl in out.levels] == [32, 256, 2048]
    children, _ = child_coords(out.levels[0].coords, 2)
    assert keys(out.levels[1].coords) == keys(children)

    force_occupancy(m, -10.0)  # nothing occupied: the finer levels are empty
    out, state = m(fragment(), features(), INIT, ReconState())
    assert [lvl.coords.shape[0] for lvl in out.levels] == [32, 0, 0]
    assert state.levels[1].coords.shape == (0, 3) and state.levels[2].feats.shape == (0, 8)


def test_teacher_forcing_adds_children_of_gt_occupied():
    m = model().train()
    force_occupancy(m, -10.0)
    tg = targets()
    out, _ = m(fragment(), features(), INIT, ReconState(), tg)
    for i in (1, 2):
        prev = out.levels[i - 1]
        occ = tg[i - 1].occupied[prev.coords[:, 0], prev.coords[:, 1], prev.coords[:, 2]]
        assert bool(occ.any())
        expect, _ = child_coords(prev.coords[occ], 2)
        assert keys(out.levels[i].coords) == keys(expect)
    # Not in eval mode, and not without the flag.
    out, _ = m.eval()(fragment(), features(), INIT, ReconState(), tg)
    assert out.levels[1].coords.shape[0] == 0
    m2 = model(ReconConfig(channels=(8, 8, 8), train_with_gt_occupancy=False)).train()
    force_occupancy(m2, -10.0)
    out, _ = m2(fragment(), features(), INIT, ReconState(), tg)
    assert out.levels[1].coords.shape[0] == 0


def test_a_fragment_leaves_no_reference_cycles():
    # Cyclic garbage waits for Python's cycle collector, which runs rarely in a process
    # holding many objects: a fragment's kernel maps would pile up by hundreds of MB.
    m = model().eval()
    inp, feats = fragment(), features()
    gc.collect()
    gc.disable()
    gc.set_debug(gc.DEBUG_SAVEALL)
    try:
        with torch.no_grad():
            for _ in range(2):
                out, state = m(inp, feats, INIT, ReconState())
                del out, state
        gc.collect()
        left = [type(o).__name__ for o in gc.garbage]
    finally:
        gc.set_debug(0)
        gc.garbage.clear()
        gc.enable()
    assert left == []


def test_state_threading():
    m = model().eval()
    inp, feats = fragment(), features()
    out1, state1 = m(inp, feats, INIT, ReconState())
    before = [(s.coords.clone(), s.feats.clone()) for s in state1.levels]
    out2, state2 = m(inp, feats, INIT, state1)
    out1b, _ = m(inp, feats, INIT, ReconState())
    # Same input: identical without state, different with fragment 1's hidden state.
    torch.testing.assert_close(out1.levels[0].feats, out1b.levels[0].feats, rtol=0, atol=0)
    assert not torch.allclose(out1.levels[0].feats, out2.levels[0].feats)
    # state1 was not changed in place; the states are global and unique.
    for (c, f), s1 in zip(before, state1.levels):
        assert torch.equal(c, s1.coords) and torch.equal(f, s1.feats)
    for lvl, s1, s2 in zip(out1.levels, state1.levels, state2.levels):
        g = lvl.coords + lattice_offset(lvl.grid)
        for s in (s1, s2):
            k = encode_coords(s.coords)
            assert k.unique().numel() == k.numel()
            assert keys(s.coords) == keys(g)  # same voxels twice: replaced, not added
        h, found = gather_state(s1, g)
        assert bool(found.all()) and torch.equal(h, lvl.feats)


def test_state_keeps_voxels_outside_the_fbv():
    m = model().eval()
    force_occupancy(m, 10.0)
    _, state1 = m(fragment(), features(), INIT, ReconState())
    fbv2 = VoxelGrid((0.64, 0.0, 0.0), 0.08, (16, 16, 16))  # 2 coarse voxels along +x
    out2, state2 = m(fragment(fbv2), features(seed=1), INIT, state1)
    for lvl, s1, s2 in zip(out2.levels, state1.levels, state2.levels):
        cur = keys(lvl.coords + lattice_offset(lvl.grid))
        old = keys(s1.coords)
        assert keys(s2.coords) == old | cur
        assert old - cur and cur - old  # overlapping, neither contains the other
        k = encode_coords(s2.coords)
        assert bool((k[1:] > k[:-1]).all())
        # Voxels outside the current set keep their old features.
        outside = decode_keys(torch.tensor(sorted(old - cur)))
        a, found = gather_state(s1, outside)
        b, _ = gather_state(s2, outside)
        assert bool(found.all()) and torch.equal(a, b)


def test_offset_math_same_world_voxels_same_global_state():
    m = model().eval()
    force_occupancy(m, 10.0)
    fbv_b = VoxelGrid((-0.32, -0.64, 0.0), 0.08, (24, 24, 16))  # coarse offset (-1, -2, 0)
    init_b = INIT + torch.tensor([1, 2, 0])
    inp = fragment()
    inp_b = FragmentInput(inp.images, inp.intrinsics, inp.world_from_cam, fbv_b)
    _, sa = m(inp, features(), INIT, ReconState())
    _, sb = m(inp_b, features(), init_b, ReconState())
    for a, b, grid in zip(sa.levels, sb.levels, level_grids(FBV)):
        assert a.coords.shape[0] > 0
        assert torch.equal(a.coords, b.coords)
        torch.testing.assert_close(a.feats, b.feats, rtol=1e-5, atol=1e-5)
        # Global index = floor(world centre / voxel size).
        centres = grid.centers(a.coords - lattice_offset(grid), dtype=torch.float64)
        expect = torch.floor(centres / grid.voxel_size_m).long()
        assert torch.equal(a.coords, expect)


def test_empty_init():
    m = model().train()
    feats = features(requires_grad=True)
    prior = ReconState((SparseState(torch.tensor([[1, 2, 3]]), torch.ones(1, 8)),) * 3)
    out, state = m(fragment(), feats, torch.zeros((0, 3), dtype=torch.int64), prior,
                   targets())
    assert [lvl.coords.shape for lvl in out.levels] == [(0, 3)] * 3
    assert all(lvl.feats.shape == (0, 8) for lvl in out.levels)
    assert all(s is p for s, p in zip(state.levels, prior.levels))
    losses = recon_losses(out, targets())
    assert losses["occ"].item() == 0.0 and losses["tsdf"].item() == 0.0
    (losses["occ"] + losses["tsdf"]).backward()  # still backprops
    # Init voxels outside the grid are dropped too.
    out, _ = m(fragment(), features(), torch.tensor([[-1, 0, 0], [4, 0, 0]]), ReconState())
    assert out.levels[0].coords.shape == (0, 3)


def test_single_voxel_in_training_mode():
    m = model().train()
    force_occupancy(m, -10.0)
    out, _ = m(fragment(), features(), INIT[:1], ReconState())
    assert out.levels[0].coords.shape == (1, 3) and torch.isfinite(out.levels[0].feats).all()
    assert all(torch.isfinite(b).all() for b in m.buffers() if b.is_floating_point())


def test_gradients_reach_all_parameters():
    m = model().train()
    force_occupancy(m, 0.0)
    for level in m.levels:  # zeroed occ heads would block their own inputs' gradient
        torch.nn.init.normal_(level.occ_head[-1].weight, std=0.1)
    tg = targets()
    feats = features(requires_grad=True)
    _, state = m(fragment(), features(seed=3), INIT, ReconState(), tg)
    out, _ = m(fragment(), feats, INIT, state.detached(), tg)  # non-zero hidden: r gate
    losses = recon_losses(out, tg)
    assert set(losses) == {"occ_l0", "occ_l1", "occ_l2", "tsdf_l0", "tsdf_l1", "tsdf_l2",
                           "occ", "tsdf"}
    (losses["occ"] + losses["tsdf"]).backward()
    missing = [n for n, p in m.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []
    assert all(f.grad is not None and f.grad.abs().sum() > 0 for f in feats)


def test_deterministic():
    m = model().eval()
    a, sa = m(fragment(), features(), INIT, ReconState())
    b, sb = m(fragment(), features(), INIT, ReconState())
    for x, y in zip(a.levels, b.levels):
        assert torch.equal(x.coords, y.coords) and torch.equal(x.feats, y.feats)
        assert torch.equal(x.occ_logits, y.occ_logits) and torch.equal(x.tsdf, y.tsdf)
    assert all(torch.equal(x.feats, y.feats) for x, y in zip(sa.levels, sb.levels))


def test_update_state_merge():
    old = SparseState(torch.tensor([[5, 0, 0], [0, 0, 0], [2, -3, 1]]),
                      torch.tensor([[5.0], [0.0], [2.0]]))  # unsorted on purpose
    new = update_state(old, torch.tensor([[2, -3, 1], [1, 0, 0], [9, 9, 9]]),
                       torch.tensor([[20.0], [10.0], [90.0]]))
    assert new.coords.tolist() == [[0, 0, 0], [1, 0, 0], [2, -3, 1], [5, 0, 0], [9, 9, 9]]
    assert new.feats.squeeze(1).tolist() == [0.0, 10.0, 20.0, 5.0, 90.0]
    h, found = gather_state(new, torch.tensor([[1, 0, 0], [3, 3, 3]]))
    assert h.squeeze(1).tolist() == [10.0, 0.0] and found.tolist() == [True, False]
    assert update_state(old, torch.zeros((0, 3), dtype=torch.int64), torch.zeros(0, 1)) is old
    # Gradients: to the kept old rows and all new rows, not to replaced old rows.
    f_old = torch.ones(3, 1, requires_grad=True)
    f_new = torch.ones(3, 1, requires_grad=True)
    merged = update_state(SparseState(old.coords, f_old), torch.tensor(
        [[2, -3, 1], [1, 0, 0], [9, 9, 9]]), f_new)
    (merged.feats.squeeze(1) * torch.arange(1.0, 6.0)).sum().backward()
    assert f_old.grad.squeeze(1).tolist() == [4.0, 1.0, 0.0]
    assert f_new.grad.squeeze(1).tolist() == [3.0, 2.0, 5.0]


def one_level(logits, tsdf, gt_tsdf, observed):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.16, (len(logits), 1, 1))
    coords = torch.stack([torch.arange(len(logits)), torch.zeros(len(logits), dtype=torch.long),
                          torch.zeros(len(logits), dtype=torch.long)], 1)
    n = len(logits)
    out = ReconOutput([LevelOutput(grid, coords, torch.zeros(n, 2), torch.tensor(logits),
                                   torch.tensor(tsdf))])
    zeros = torch.zeros(grid.dims, dtype=torch.int64)
    tg = LevelTargets(torch.tensor(gt_tsdf).view(grid.dims),
                      torch.tensor(observed).view(grid.dims), zeros, zeros)
    return out, [tg]


def test_losses_known_answers():
    # Perfect TSDF -> 0; BCE by hand with pos_weight 2: voxel 0 occupied (|tsdf| < 1),
    # voxel 1 free, voxel 2 unobserved (ignored).
    out, tg = one_level([0.0, 2.0, 5.0], [0.3, -1.0, 0.0], [0.3, -1.0, 0.9],
                        [True, True, False])
    losses = recon_losses(out, tg, pos_weight=2.0)
    assert losses["tsdf_l0"].item() == pytest.approx(0.0, abs=1e-7)
    expect = (2.0 * math.log(2.0) + math.log1p(math.exp(2.0))) / 2
    assert losses["occ_l0"].item() == pytest.approx(expect, rel=1e-6)
    assert losses["occ"].item() == pytest.approx(expect, rel=1e-6)
    # Default pos_weight: 1.5 * neg / pos = 1.5 * 3 / 1 = 4.5.
    out, tg = one_level([0.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.0], [0.0, 1.0, 1.0, -1.0],
                        [True] * 4)
    losses = recon_losses(out, tg)
    assert losses["occ_l0"].item() == pytest.approx((4.5 + 3) * math.log(2.0) / 4, rel=1e-6)
    err = math.log1p(0.5) - math.log1p(1.0)
    assert losses["tsdf_l0"].item() == pytest.approx((abs(err) + 2 * math.log(2.0)) / 4,
                                                    rel=1e-6)
    # Matches torch's BCE.
    ref = F.binary_cross_entropy_with_logits(torch.zeros(4), torch.tensor([1.0, 0, 0, 0]),
                                             pos_weight=torch.tensor([4.5]))
    assert losses["occ_l0"].item() == pytest.approx(ref.item(), rel=1e-6)
    with pytest.raises(ValueError):
        recon_losses(out, tg * 2)


def test_backprojected_mean_matches_masked_mean_var():
    grid = level_grids(FBV)[1]
    coords = grid.all_indices()
    inp, fmap = fragment(), features()[1]
    got = backproject_features(grid, coords, fmap, inp.world_from_cam, inp.intrinsics, 8, 3.0)
    views = project_to_views(grid.centers(coords), inp.world_from_cam, inp.intrinsics,
                             tuple(fmap.shape[-2:]), 8, 3.0)
    mean, _, count = masked_mean_var(sample_features(fmap, views.grid), views.valid)
    assert 0 < int((count > 0).sum()) < coords.shape[0]  # some voxels seen, some not
    torch.testing.assert_close(got[:, :-1], mean)
    torch.testing.assert_close(got[:, -1], torch.log1p(count))


def test_cap_parents_prefers_gt_then_hardest_false_positives():
    n = 40
    keep = torch.ones(n, dtype=torch.bool)
    keep[:4] = False
    gt = torch.zeros(n, dtype=torch.bool)
    gt[:24] = True  # 20 kept gt (4..23), 16 false positives (24..39)
    logits = torch.arange(n, dtype=torch.float32)
    coords = torch.stack([torch.arange(n), torch.zeros(n, dtype=torch.long),
                          torch.zeros(n, dtype=torch.long)], 1)
    # Under the cap: unchanged.
    assert torch.equal(cap_parents(keep, gt, logits, coords, 36), keep)
    out = cap_parents(keep, gt, logits, coords, 12)
    assert int(out.sum()) == 12 and not bool((out & ~keep).any())
    # A quarter (3) of the budget: the false positives with the highest logits.
    assert torch.nonzero(out & ~gt).squeeze(1).tolist() == [37, 38, 39]
    assert int((out & gt).sum()) == 9
    # Deterministic, and the gt choice follows the coordinates (augmentation moves them).
    assert torch.equal(cap_parents(keep, gt, logits, coords, 12), out)
    moved = cap_parents(keep, gt, logits, coords + torch.tensor([5, 3, 1]), 12)
    assert not torch.equal(moved & gt, out & gt)
    # Too few gt voxels: the budget goes to false positives.
    few = torch.zeros(n, dtype=torch.bool)
    few[4:6] = True
    out = cap_parents(keep, few, logits, coords, 12)
    assert int(out.sum()) == 12 and int((out & few).sum()) == 2


def test_training_cap_and_band_limit_voxels_in_training_only():
    tg = targets()
    full = model(CFG).train()
    force_occupancy(full, 10.0)
    out, _ = full(fragment(), features(), INIT, ReconState(), tg)
    assert [lvl.coords.shape[0] for lvl in out.levels] == [32, 256, 2048]
    cfg = ReconConfig(channels=(8, 8, 8), train_max_voxels=(None, 80, 400))
    m = model(cfg).train()
    force_occupancy(m, 10.0)
    out, _ = m(fragment(), features(), INIT, ReconState(), tg)
    n = [lvl.coords.shape[0] for lvl in out.levels]
    assert n[0] == 32 and 0 < n[1] <= 80 and 0 < n[2] <= 400
    # Eval mode: never capped.
    out, _ = m.eval()(fragment(), features(), INIT, ReconState(), tg)
    assert [lvl.coords.shape[0] for lvl in out.levels] == [32, 256, 2048]
    # A narrower band gives fewer teacher-forced children.
    wide = model(CFG).train()
    force_occupancy(wide, -10.0)
    narrow = model(ReconConfig(channels=(8, 8, 8), occupancy_band=(0.3, 0.3, 1.0))).train()
    force_occupancy(narrow, -10.0)
    a, _ = wide(fragment(), features(), INIT, ReconState(), tg)
    b, _ = narrow(fragment(), features(), INIT, ReconState(), tg)
    assert 0 < b.levels[1].coords.shape[0] < a.levels[1].coords.shape[0]
    with pytest.raises(ValueError):
        ReconConfig(occupancy_band=(0.5, 0.5))
    with pytest.raises(ValueError):
        ReconConfig(train_max_voxels=(None, 0, 10))


def test_losses_with_bands():
    # Voxel tsdf 0.5: occupied with band 1.0, free with band 0.4.
    out, tg = one_level([3.0, 3.0], [0.5, 0.1], [0.5, 0.1], [True, True])
    wide = recon_losses(out, tg, pos_weight=1.0)
    narrow = recon_losses(out, tg, pos_weight=1.0, bands=(0.4,))
    assert wide["occ_l0"].item() == pytest.approx(math.log1p(math.exp(-3.0)), rel=1e-6)
    assert narrow["occ_l0"].item() == pytest.approx(
        (math.log1p(math.exp(3.0)) + math.log1p(math.exp(-3.0))) / 2, rel=1e-6)
    with pytest.raises(ValueError):
        recon_losses(out, tg, bands=(1.0, 1.0))


def test_losses_with_unobserved_as_empty():
    # Voxel 2 unobserved: ignored by default, an empty target (BCE at logit 5) when asked;
    # the TSDF loss stays on the observed voxels.
    out, tg = one_level([0.0, 2.0, 5.0], [0.3, -1.0, 0.0], [0.3, -1.0, 0.9],
                        [True, True, False])
    plain = recon_losses(out, tg, pos_weight=2.0)
    full = recon_losses(out, tg, pos_weight=2.0, unobserved_as_empty=True)
    expect = (2.0 * math.log(2.0) + math.log1p(math.exp(2.0)) + math.log1p(math.exp(5.0))) / 3
    assert full["occ_l0"].item() == pytest.approx(expect, rel=1e-6)
    assert full["occ_l0"].item() > plain["occ_l0"].item()
    assert full["tsdf_l0"].item() == plain["tsdf_l0"].item()



def test_automatic_positive_weight_counts_the_negatives_the_loss_sees():
    # One occupied voxel, one observed free voxel, two unobserved: the automatic weight is
    # 1.5 * negatives / positives, the unobserved voxels negatives only when the BCE
    # covers them (1.5 * 3 = 4.5, against 1.5 * 1 = 1.5 over the observed ones).
    out, tg = one_level([0.0, 0.0, 0.0, 0.0], [0.3, -1.0, 0.0, 0.0], [0.3, -1.0, 0.9, 0.9],
                        [True, True, False, False])
    ln2 = math.log(2.0)
    plain = recon_losses(out, tg)
    assert plain["occ_l0"].item() == pytest.approx((1.5 * ln2 + ln2) / 2, rel=1e-6)
    full = recon_losses(out, tg, unobserved_as_empty=True)
    assert full["occ_l0"].item() == pytest.approx((4.5 * ln2 + 3 * ln2) / 4, rel=1e-6)
