import dataclasses
import math

import pytest
import torch

from eprecon.geometry.camera import Intrinsics, look_at
from eprecon.geometry.volume import VoxelGrid, level_grids, parent_coords
from eprecon.model.matcher import hungarian_match, match_cost, pairwise_bce, pairwise_dice
from eprecon.model.panoptic import (
    DecoderBlock,
    PanopticConfig,
    PanopticHead,
    VoxelImageAttention,
    bce_loss,
    dice_loss,
    fourier_encode,
    gather_level_features,
    gaussian_fourier_matrix,
    masked_attention,
    panoptic_inference,
    panoptic_loss,
    pooled_attention_mask,
    target_segments,
    unique_coords,
)
from eprecon.model.types import FragmentInput, LevelOutput, PanopticOutput, ReconOutput

FBV = VoxelGrid((0.0, 0.0, 0.0), 0.08, (16, 16, 16))  # levels 32 / 16 / 8 cm
CAM = Intrinsics(50.0, 50.0, 31.5, 23.5, 64, 48)
VOXEL_CH = (12, 10, 8)
IMAGE_CH = (8, 12, 16)
SMALL = PanopticConfig(num_queries=8, num_blocks=3, hidden=16, heads=4, ffn=32,
                       num_points=2, pe_dims=8)
FLOOR, CHAIR = 2, 5  # NYU40 ids: stuff, thing


def fragment_input() -> FragmentInput:
    target = [0.64, 0.64, 0.2]
    poses = torch.stack([look_at([0.2, -0.9, 1.2], target), look_at([1.1, -0.8, 1.1], target)])
    return FragmentInput(torch.rand(2, 3, 48, 64), CAM.matrix().expand(2, 3, 3).clone(),
                         poses.float(), FBV)


def scene() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Fine voxels of a floor (10 x 10) and a box (3 x 3 x 4); their NYU40 / instance."""
    xs, ys = torch.meshgrid(torch.arange(3, 13), torch.arange(3, 13), indexing="ij")
    floor = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.zeros(100, dtype=torch.long)], 1)
    bx, by, bz = torch.meshgrid(torch.arange(6, 9), torch.arange(6, 9), torch.arange(1, 5),
                                indexing="ij")
    box = torch.stack([bx.reshape(-1), by.reshape(-1), bz.reshape(-1)], 1)
    coords = torch.cat([floor, box])
    semantic = torch.cat([torch.full((100,), FLOOR), torch.full((36,), CHAIR)])
    instance = torch.cat([torch.zeros(100, dtype=torch.long), torch.full((36,), 7)])
    return coords, semantic, instance


def recon_output(coords: torch.Tensor, extra_empty: int = 5, feats_grad: bool = False,
                 seed: int = 0) -> ReconOutput:
    """Levels by hand: the fine level holds `coords` (occupied) and a few unoccupied
    voxels; coarser levels hold the parents except one (absent -> zeros)."""
    g = torch.Generator().manual_seed(seed)
    grids = level_grids(FBV, (4, 2, 1))
    levels = []
    for i, (grid, factor) in enumerate(zip(grids, (4, 2, 1))):
        if factor == 1:
            extra = torch.tensor([[0, 0, 15 - k] for k in range(extra_empty)], dtype=torch.long)
            c = torch.cat([coords, extra.reshape(-1, 3)])
            occ = torch.cat([torch.full((coords.shape[0],), 2.0), torch.full((extra_empty,), -1.0)])
        else:
            c = torch.unique(parent_coords(coords, factor), dim=0)[1:]
            occ = torch.ones(c.shape[0])
        feats = torch.randn(c.shape[0], VOXEL_CH[i], generator=g)
        feats.requires_grad_(feats_grad)
        levels.append(LevelOutput(grid, c, feats, occ, torch.zeros(c.shape[0])))
    return ReconOutput(levels)


def image_features(grad: bool = False) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return [torch.randn(2, c, 48 // s, 64 // s, generator=g).requires_grad_(grad)
            for c, s in zip(IMAGE_CH, (4, 8, 16))]


def head(config: PanopticConfig = SMALL, seed: int = 0) -> PanopticHead:
    torch.manual_seed(seed)
    return PanopticHead(VOXEL_CH, IMAGE_CH, config)


# -- pure functions --------------------------------------------------------------------


def test_fourier_encode_known_answer():
    b = torch.tensor([[1.0, 0.0], [0.0, 0.5], [0.0, 0.0]])
    pe = fourier_encode(torch.tensor([[0.25, 0.5, 0.9]]), b)
    expected = torch.tensor([[1.0, math.sin(math.pi / 2), 0.0, math.cos(math.pi / 2)]])
    torch.testing.assert_close(pe, expected, atol=1e-6, rtol=0)


def test_fourier_matrix_is_a_saved_buffer_independent_of_global_rng():
    torch.manual_seed(1)
    a = head(seed=1)
    torch.manual_seed(2)
    b = head(seed=2)
    assert "pe_matrix" in a.state_dict()
    assert a.pe_matrix.shape == (3, SMALL.pe_dims // 2)
    assert torch.equal(a.state_dict()["pe_matrix"], b.state_dict()["pe_matrix"])
    other = gaussian_fourier_matrix(SMALL.pe_dims, SMALL.pe_scale, SMALL.pe_seed + 1)
    assert not torch.equal(a.pe_matrix, other)
    # A loaded checkpoint brings its own matrix.
    b.pe_matrix.add_(1.0)
    a.load_state_dict(b.state_dict())
    assert torch.equal(a.pe_matrix, b.pe_matrix)


def test_masked_attention_gives_no_weight_to_masked_keys():
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, 4, generator=g), torch.randn(2, 5, 4, generator=g),
               torch.randn(2, 5, 6, generator=g))
    allowed = torch.tensor([[True, False, True, False, False],
                            [False, False, False, False, True],
                            [True, True, True, True, True]])
    out, w = masked_attention(q, k, v, allowed)
    assert (w[:, ~allowed] == 0).all()
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 3))
    # Row 0 equals attention over its allowed keys alone.
    sub, _ = masked_attention(q[:, :1], k[:, [0, 2]], v[:, [0, 2]], None)
    torch.testing.assert_close(out[:, :1], sub)
    with pytest.raises(ValueError):
        masked_attention(q, k, v, torch.zeros(3, 5, dtype=torch.bool))


def test_decoder_block_ignores_masked_memory():
    torch.manual_seed(0)
    block = DecoderBlock(8, 2, 16)
    x, qpos = torch.randn(3, 8), torch.randn(3, 8)
    mem, mpos = torch.randn(6, 8), torch.randn(6, 8)
    allowed = torch.ones(3, 6, dtype=torch.bool)
    allowed[:, 4] = False  # no query may see voxel 4
    before = block(x, qpos, mem, mpos, allowed)
    mem2, mpos2 = mem.clone(), mpos.clone()
    mem2[4] += 10.0
    mpos2[4] -= 5.0
    torch.testing.assert_close(block(x, qpos, mem2, mpos2, allowed), before)
    allowed[:, 4] = True
    assert not torch.allclose(block(x, qpos, mem2, mpos2, allowed), before)


def test_pooled_attention_mask_max_pools_and_unmasks_empty_queries():
    logits = torch.tensor([[5.0, -5.0, -5.0, -5.0],   # fine voxel 0 only
                           [-5.0, -5.0, -5.0, -5.0],  # empty mask
                           [-5.0, -5.0, 0.0, -5.0]])  # sigmoid(0) = 0.5 counts
    parent = torch.tensor([0, 0, 1, 2])
    pooled = pooled_attention_mask(logits, parent, 3, 0.5)
    assert pooled.tolist() == [[True, False, False], [True, True, True],
                               [False, True, False]]
    fine = pooled_attention_mask(logits, None, 4, 0.5)
    assert fine.tolist()[0] == [True, False, False, False]
    assert fine[1].all()


def test_gather_level_features_lookup_and_absent_voxels():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.16, (4, 4, 4))
    coords = torch.tensor([[3, 0, 1], [0, 0, 0], [1, 2, 3]])
    feats = torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]])
    level = LevelOutput(grid, coords, feats, torch.zeros(3), torch.zeros(3))
    query = torch.tensor([[1, 2, 3], [2, 2, 2], [3, 0, 1], [0, 0, 0], [9, 0, 0]])
    out = gather_level_features(level, query)
    torch.testing.assert_close(out[:, 0], torch.tensor([3.0, 0.0, 1.0, 2.0, 0.0]))


def test_unique_coords_matches_torch_unique():
    g = torch.Generator().manual_seed(0)
    c = torch.randint(-3, 4, (200, 3), generator=g)
    u, inv = unique_coords(c)
    ref_u, ref_inv = torch.unique(c, dim=0, return_inverse=True)
    assert torch.equal(u, ref_u) and torch.equal(inv, ref_inv)
    u, inv = unique_coords(torch.zeros(0, 3, dtype=torch.long))
    assert u.shape == (0, 3) and inv.shape == (0,)


def test_hungarian_match_known_answer():
    cost = torch.tensor([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]])
    rows, cols = hungarian_match(cost)
    assert rows.tolist() == [0, 1, 2] and cols.tolist() == [1, 0, 2]  # total 5
    # More queries than targets: the two cheapest distinct queries are used.
    rows, cols = hungarian_match(torch.tensor([[9.0, 9.0], [1.0, 5.0], [9.0, 9.0],
                                               [4.0, 1.0]]))
    assert rows.tolist() == [1, 3] and cols.tolist() == [0, 1]
    with pytest.raises(ValueError):
        hungarian_match(torch.tensor([[float("nan")]]))


def test_pairwise_costs_match_per_pair_losses():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(3, 7, generator=g)
    targets = (torch.rand(2, 7, generator=g) > 0.5).float()
    pb, pd = pairwise_bce(logits, targets), pairwise_dice(logits, targets)
    for i in range(3):
        for j in range(2):
            torch.testing.assert_close(pb[i, j], bce_loss(logits[i:i + 1], targets[j:j + 1])[0])
            torch.testing.assert_close(pd[i, j], dice_loss(logits[i:i + 1], targets[j:j + 1])[0])
    cls = torch.zeros(3, 21)
    cls[1, 4] = 10.0  # query 1 is sure of class 4
    cost = match_cost(cls, logits, torch.tensor([4, 0]), targets, 0.0, 1.0, 0.0)
    assert cost[1, 0] < -0.99 and cost.argmin(0)[0] == 1


def test_dice_and_bce_of_a_perfect_mask_are_zero():
    t = torch.tensor([[1.0, 1.0, 0.0, 0.0, 1.0]])
    logits = (t * 2 - 1) * 30.0
    assert dice_loss(logits, t).abs().item() < 1e-6
    assert bce_loss(logits, t).item() < 1e-6
    assert dice_loss(-logits, t).item() > 0.7


def test_target_segments():
    semantic = torch.tensor([1, 1, 5, 5, 5, 0, 22, 2, 7])
    instance = torch.tensor([0, 4, 3, 3, 4, 0, 0, 9, 0])
    masks, classes, valid = target_segments(semantic, instance)
    # wall (train 0), floor (train 1), chair instance 3, chair instance 4; the table
    # voxel without an instance id and the ids 0 / 22 are ignored.
    assert classes.tolist() == [0, 1, 4, 4]
    assert masks.int().tolist() == [[1, 1, 0, 0, 0, 0, 0, 0, 0],
                                    [0, 0, 0, 0, 0, 0, 0, 1, 0],
                                    [0, 0, 1, 1, 0, 0, 0, 0, 0],
                                    [0, 0, 0, 0, 1, 0, 0, 0, 0]]
    assert valid.tolist() == [True] * 5 + [False, False, True, False]


def _output(cls: torch.Tensor, masks: torch.Tensor) -> PanopticOutput:
    n = masks.shape[1]
    z = torch.zeros(n, dtype=torch.long)
    return PanopticOutput(torch.zeros(n, 3, dtype=torch.long), z, z, z[:0],
                          torch.zeros(0), [cls], [masks])


def test_loss_known_answers():
    cfg = SMALL
    # No targets: only the no-object CE; equal logits give log(21) whatever the weights.
    out = _output(torch.zeros(4, 21, requires_grad=True), torch.zeros(4, 6, requires_grad=True))
    loss = panoptic_loss(out, torch.zeros(6, dtype=torch.long), torch.zeros(6, dtype=torch.long),
                         cfg)
    torch.testing.assert_close(loss["cls"], torch.tensor(math.log(21.0)))
    assert loss["mask"].item() == 0.0
    torch.testing.assert_close(loss["panoptic"], torch.tensor(0.24 * math.log(21.0)))
    loss["panoptic"].backward()
    # A perfect prediction: query 2 = floor (train 1) on voxels 0-2, others no object.
    sem = torch.tensor([2, 2, 2, 0, 0, 0])
    masks = torch.full((4, 6), -30.0)
    masks[2, :3] = 30.0
    cls = torch.full((4, 21), -30.0)
    cls[:, 20] = 30.0
    cls[2, 20], cls[2, 1] = -30.0, 30.0
    loss = panoptic_loss(_output(cls, masks), sem, torch.zeros(6, dtype=torch.long), cfg)
    assert loss["dice"].item() < 1e-6 and loss["bce"].item() < 1e-6
    assert loss["cls"].item() < 1e-6


def test_loss_of_a_head_run_without_queries_is_its_semantic_term():
    sem = torch.tensor([2, 2, 2, 0, 0, 0])  # floor, then voxels without a class
    logits = torch.zeros(6, 20, requires_grad=True)
    z = torch.zeros(6, dtype=torch.long)
    out = PanopticOutput(torch.zeros(6, 3, dtype=torch.long), z, z, z[:0], torch.zeros(0),
                         [], [], logits)
    loss = panoptic_loss(out, sem, z, SMALL)
    # Equal logits over 20 classes: log(20) on the 3 floor voxels; no mask or class term.
    torch.testing.assert_close(loss["sem"], torch.tensor(math.log(20.0)))
    assert loss["mask"].item() == 0.0 and loss["cls"].item() == 0.0
    torch.testing.assert_close(loss["panoptic"], SMALL.semantic_weight * loss["sem"])
    loss["sem"].backward()
    assert logits.grad is not None and logits.grad[:3].abs().sum() > 0
    assert logits.grad[3:].abs().sum() == 0  # voxels without a class say nothing
    with pytest.raises(ValueError, match="no decoder predictions"):
        panoptic_loss(dataclasses.replace(out, semantic_logits=None), sem, z, SMALL)


def test_inference_semantics():
    cfg = SMALL
    big = 8.0
    # 12 voxels. q0: wall on 0-3. q1: chair on 4-6. q2: table on 7-11 but q3 (a chair
    # with a higher score) takes 8-11 from it, so q2 keeps 1 / 5 < 50% and is dropped.
    # q4: floor on 0-1 with a low class prob -> below the score threshold. q5: no object.
    masks = torch.full((6, 12), -big)
    masks[0, 0:4] = big
    masks[1, 4:7] = big
    masks[2, 7:12] = 1.0
    masks[3, 8:12] = big
    masks[4, 0:2] = big
    masks[5, :] = big
    cls = torch.full((6, 21), -big)
    cls[0, 0] = big  # wall
    cls[1, 4] = big  # chair
    cls[2, 6] = big  # table
    cls[3, 4] = big  # chair
    # q4: floor is its argmax but p(floor) = e^0.1 / (e^0.1 + 3) ~ 0.27 < 0.3.
    cls[4, 1], cls[4, 3], cls[4, 7], cls[4, 20] = 0.1, 0.0, 0.0, 0.0
    cls[5, 20] = big
    semantic, instance, labels, scores = panoptic_inference(cls, masks, cfg)
    assert semantic.tolist() == [1] * 4 + [5] * 3 + [0] + [5] * 4
    assert instance[:4].tolist() == [0] * 4 and instance[7] == 0
    # Two chair instances numbered by decreasing score, with their labels and scores.
    assert sorted(set(instance[4:].tolist()) - {0}) == [1, 2]
    assert labels.tolist() == [5, 5]
    assert scores.shape == (2,) and (scores[:-1] >= scores[1:]).all() and (scores > 0.3).all()
    assert len(set(instance[4:7].tolist())) == 1 and len(set(instance[8:].tolist())) == 1
    # With no drop rule the table keeps voxel 7.
    loose = dataclasses.replace(SMALL, min_kept_fraction=0.0)
    semantic, _, _, _ = panoptic_inference(cls, masks, loose)
    assert semantic[7] == 7


# -- the head ----------------------------------------------------------------------------


def test_forward_shapes():
    coords, _, _ = scene()
    h = head()
    out = h(fragment_input(), image_features(), recon_output(coords))
    n = coords.shape[0]
    assert torch.equal(out.coords, coords)  # occupied voxels only, in the fine level's order
    assert out.semantic.shape == (n,) and out.instance.shape == (n,)
    assert out.semantic.dtype == torch.int64 and out.instance.dtype == torch.int64
    assert out.instance_labels.shape == out.instance_scores.shape
    assert len(out.class_logits) == len(out.mask_logits) == SMALL.num_blocks + 1
    for c, m in zip(out.class_logits, out.mask_logits):
        assert c.shape == (8, 21) and m.shape == (8, n)


def test_gradients_reach_all_parameters_and_inputs():
    coords, sem, inst = scene()
    h = head()
    feats = image_features(grad=True)
    recon = recon_output(coords, feats_grad=True)
    out = h(fragment_input(), feats, recon)
    panoptic_loss(out, sem, inst, SMALL)["panoptic"].backward()
    missing = [k for k, p in h.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []
    assert all(f.grad is not None and f.grad.abs().sum() > 0 for f in feats)
    assert all(lv.feats.grad is not None for lv in recon.levels)


@pytest.mark.parametrize("mode", ["both", "voxels", "images"])
def test_features_from_modes(mode):
    coords, sem, inst = scene()
    cfg = dataclasses.replace(SMALL, features_from=mode)
    h = head(cfg)
    feats = image_features(grad=True)
    recon = recon_output(coords, feats_grad=True)
    out = h(fragment_input(), feats, recon)
    panoptic_loss(out, sem, inst, cfg)["panoptic"].backward()
    image_used = [f.grad is not None and f.grad.abs().sum() > 0 for f in feats]
    voxel_used = [lv.feats.grad is not None and lv.feats.grad.abs().sum() > 0
                  for lv in recon.levels]
    assert all(image_used) == (mode != "voxels") and any(image_used) == (mode != "voxels")
    assert all(voxel_used) == (mode != "images") and any(voxel_used) == (mode != "images")
    if mode == "voxels":  # the image features are not even needed
        assert len(h.image_attn) == 0
        h(fragment_input(), [], recon)


def test_empty_input():
    coords, _, _ = scene()
    recon = recon_output(coords)
    recon.levels[-1].occ_logits = torch.full_like(recon.levels[-1].occ_logits, -1.0)
    h = head().eval()
    out = h(fragment_input(), image_features(), recon)
    assert out.coords.shape == (0, 3) and out.semantic.shape == (0,)
    assert out.instance.shape == (0,) and out.instance_labels.shape == (0,)
    assert out.instance_scores.shape == (0,)
    assert out.mask_logits[-1].shape == (8, 0)
    h.train()
    out = h(fragment_input(), image_features(), recon)
    empty = torch.zeros(0, dtype=torch.long)
    loss = panoptic_loss(out, empty, empty, SMALL)
    assert loss["mask"].item() == 0.0 and loss["cls"].item() > 0
    loss["panoptic"].backward()


def test_eval_is_deterministic():
    coords, _, _ = scene()
    h = head().eval()
    inp, feats, recon = fragment_input(), image_features(), recon_output(coords)
    with torch.no_grad():
        a = h(inp, feats, recon)
        b = h(inp, feats, recon)
    for x, y in zip(a.class_logits + a.mask_logits, b.class_logits + b.mask_logits):
        assert torch.equal(x, y)
    assert torch.equal(a.semantic, b.semantic) and torch.equal(a.instance, b.instance)


def test_deformable_attention_ignores_views_that_do_not_see_a_voxel():
    torch.manual_seed(0)
    attn = VoxelImageAttention(4, 8, 2, 3, 2.0, stride=8, max_depth_m=3.0)
    inp = fragment_input()
    maps = torch.randn(2, 4, 6, 8)
    pts = torch.tensor([[0.64, 0.64, 0.2], [0.64, -5.0, 0.2]])  # seen / behind cameras
    out = attn(torch.randn(2, 8), pts, maps, inp)
    assert out[0].abs().sum() > 0 and (out[1] == 0).all()


def test_overfit_one_instance_and_one_stuff_segment():
    # A few Adam steps on one toy fragment must learn both segments (checked over init
    # seeds 0-5 when written; the test runs seed 0).
    coords, sem, inst = scene()
    h = head(seed=0)
    inp, feats, recon = fragment_input(), image_features(), recon_output(coords)
    opt = torch.optim.Adam(h.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        loss = panoptic_loss(h(inp, feats, recon), sem, inst, SMALL)["panoptic"]
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first
    h.eval()
    with torch.no_grad():
        out = h(inp, feats, recon)
    assert torch.equal(out.semantic, sem)
    assert (out.instance[:100] == 0).all() and (out.instance[100:] == 1).all()
    assert out.instance_labels.tolist() == [CHAIR]


def test_semantic_loss_known_answer_and_gradient():
    # Equal logits over 20 classes: CE = log(20) over the voxels with a benchmark class.
    cfg = dataclasses.replace(SMALL, semantic_weight=0.5)
    n = 6
    sem_logits = torch.zeros(n, 20, requires_grad=True)
    out = dataclasses.replace(_output(torch.zeros(4, 21), torch.zeros(4, n)),
                              semantic_logits=sem_logits)
    sem = torch.tensor([FLOOR, FLOOR, 0, 0, CHAIR, 1])  # 0: no benchmark class
    loss = panoptic_loss(out, sem, torch.tensor([0, 0, 0, 0, 3, 0]), cfg)
    torch.testing.assert_close(loss["sem"], torch.tensor(math.log(20.0)))
    torch.testing.assert_close(loss["panoptic"] - 0.5 * loss["sem"],
                               0.6 * loss["mask"] + 0.24 * loss["cls"])
    loss["sem"].backward()
    assert sem_logits.grad[2:4].abs().sum() == 0      # ignored voxels get no gradient
    assert sem_logits.grad[0].abs().sum() > 0
    # Without a head the term is 0.
    plain = panoptic_loss(_output(torch.zeros(4, 21), torch.zeros(4, n)), sem,
                          torch.zeros(n, dtype=torch.long), SMALL)
    assert plain["sem"].item() == 0.0


def test_voxel_semantic_panoptic_known_answer():
    from eprecon.model.panoptic import voxel_semantic_panoptic

    # Train ids: 0 wall (stuff), 1 floor (stuff), 4 chair (NYU 5), 6 table (NYU 7).
    train = torch.tensor([0, 1, 4, 4, 6, 4, 0, 6])
    logits = torch.nn.functional.one_hot(train, 20).float()
    # Query instances: 1 over voxels 2-4 (chair, chair, table), 2 over voxels 0 and 6
    # (only walls: dropped), 3 over voxel 7 (table).
    instance = torch.tensor([2, 0, 1, 1, 1, 0, 2, 3])
    scores = torch.tensor([0.9, 0.8, 0.7])
    semantic, inst, labels, kept = voxel_semantic_panoptic(logits, instance, scores)
    assert semantic.tolist() == [1, 2, 5, 5, 5, 5, 1, 7]   # voxel 4 takes its instance's class
    assert inst.tolist() == [0, 0, 1, 1, 1, 0, 0, 2]
    assert labels.tolist() == [5, 7]
    torch.testing.assert_close(kept, torch.tensor([0.9, 0.7]))
    # No instances: classes only.
    semantic, inst, labels, kept = voxel_semantic_panoptic(logits, torch.zeros(8, dtype=torch.long),
                                                           torch.zeros(0))
    assert semantic.tolist() == [1, 2, 5, 5, 7, 5, 1, 7] and inst.sum() == 0
    assert labels.numel() == 0 and kept.numel() == 0
    # Queries only over stuff voxels: every instance dropped, no error (an unseen room
    # once crashed here).
    semantic, inst, labels, kept = voxel_semantic_panoptic(
        logits, torch.tensor([1, 1, 0, 0, 0, 0, 2, 0]), torch.tensor([0.9, 0.8]))
    assert semantic.tolist() == [1, 2, 5, 5, 7, 5, 1, 7] and inst.sum() == 0
    assert labels.numel() == 0 and kept.numel() == 0
    with pytest.raises(ValueError):
        voxel_semantic_panoptic(logits, torch.zeros(3, dtype=torch.long), scores)


def test_semantic_head_config_checks_and_forward():
    with pytest.raises(ValueError, match="semantic_weight"):
        PanopticConfig(semantic_from="voxels")
    with pytest.raises(ValueError, match="semantic_from"):
        PanopticConfig(semantic_from="both")
    cfg = dataclasses.replace(SMALL, semantic_weight=1.0, semantic_from="voxels")
    head = PanopticHead(VOXEL_CH, IMAGE_CH, cfg)
    assert PanopticHead(VOXEL_CH, IMAGE_CH, SMALL).semantic_head is None
    coords, _, _ = scene()
    out = head(fragment_input(), image_features(), recon_output(coords))
    n = out.coords.shape[0]
    assert out.semantic_logits.shape == (n, 20)
    # Labels are the head's classes (wall / floor stuff voxels keep instance 0).
    from eprecon.model.panoptic import _nyu_lut

    _, train_to_nyu = _nyu_lut(torch.device("cpu"))
    head_nyu = train_to_nyu[out.semantic_logits.argmax(-1)]
    thing_free = out.instance == 0
    assert torch.equal(out.semantic[thing_free], head_nyu[thing_free])


def test_component_instances_known_answer():
    from eprecon.model.panoptic import component_instances

    # Two chairs (NYU 5) apart, one touching a table (NYU 7) diagonally, a wall (stuff),
    # and a chair voxel a query already claims.
    coords = torch.tensor([[0, 0, 0], [0, 0, 1], [0, 1, 1],        # chair A, 3 voxels
                           [5, 5, 5], [5, 5, 6],                   # chair B, 2 voxels
                           [1, 2, 2], [1, 2, 3], [1, 2, 4],        # table, touches A
                           [9, 9, 9], [9, 9, 8],                   # wall
                           [0, 0, 2]])                              # claimed by query 1
    semantic = torch.tensor([5, 5, 5, 5, 5, 7, 7, 7, 1, 1, 5])
    instance = torch.tensor([0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1])
    conf = torch.tensor([0.9, 0.9, 0.9, 0.5, 0.5, 0.7, 0.7, 0.7, 1.0, 1.0, 1.0])
    sem, inst, labels, scores = component_instances(coords, semantic, instance,
                                                    torch.tensor([5]), torch.tensor([0.8]),
                                                    conf, min_voxels=2)
    assert torch.equal(sem, semantic)
    # Query instance 1 first, then by decreasing mean confidence: chair A, table, chair B.
    assert inst.tolist() == [2, 2, 2, 4, 4, 3, 3, 3, 0, 0, 1]
    assert labels.tolist() == [5, 5, 7, 5]
    torch.testing.assert_close(scores, torch.tensor([0.8, 0.9, 0.7, 0.5]))
    # Components below the size stay without an instance.
    _, inst, labels, scores = component_instances(coords, semantic, instance,
                                                  torch.tensor([5]), torch.tensor([0.8]),
                                                  conf, min_voxels=3)
    assert inst.tolist() == [2, 2, 2, 0, 0, 3, 3, 3, 0, 0, 1]
    assert labels.tolist() == [5, 5, 7]
    # Across classes: chair A and the table join (6 voxels, 3 chair and 3 table: the
    # tie goes to the smaller id, chair), and their voxels become chairs; chair B alone.
    sem, inst, labels, scores = component_instances(coords, semantic, instance,
                                                    torch.tensor([5]), torch.tensor([0.8]),
                                                    conf, min_voxels=2, by_class=False)
    assert inst.tolist() == [2, 2, 2, 3, 3, 2, 2, 2, 0, 0, 1]
    assert labels.tolist() == [5, 5, 5]
    assert sem.tolist() == [5, 5, 5, 5, 5, 5, 5, 5, 1, 1, 5]
    torch.testing.assert_close(scores, torch.tensor([0.8, 0.8, 0.5]))
    # Nothing to group: unchanged.
    empty = torch.zeros((0, 3), dtype=torch.int64)
    e = torch.zeros(0, dtype=torch.int64)
    _, inst, labels, scores = component_instances(empty, e, e, e, torch.zeros(0),
                                                  torch.zeros(0), 2)
    assert inst.numel() == 0 and labels.numel() == 0
    with pytest.raises(ValueError, match="component_min_voxels"):
        PanopticConfig(component_min_voxels=-1)


def test_a_head_without_its_queries_gives_the_semantic_heads_classes_and_no_instances():
    coords, _, _ = scene()
    cfg = dataclasses.replace(SMALL, semantic_weight=1.0, semantic_from="voxels")
    with_q = head(cfg).eval()
    without = head(dataclasses.replace(cfg, run_queries=False)).eval()
    assert with_q.state_dict().keys() == without.state_dict().keys()
    without.load_state_dict(with_q.state_dict())
    with torch.no_grad():
        a = with_q(fragment_input(), image_features(), recon_output(coords))
        b = without(fragment_input(), image_features(), recon_output(coords))
    assert torch.equal(a.semantic_logits, b.semantic_logits)
    assert torch.equal(b.semantic, _nyu(b.semantic_logits.argmax(1)))
    assert int(b.instance.abs().sum()) == 0 and b.instance_labels.numel() == 0
    assert b.class_logits == [] and b.mask_logits == []
    # Training runs the queries whatever the setting (their loss needs them).
    out = without.train()(fragment_input(), image_features(), recon_output(coords))
    assert len(out.class_logits) == cfg.num_blocks + 1
    with pytest.raises(ValueError, match="run_queries=False needs semantic_from"):
        dataclasses.replace(SMALL, run_queries=False)


def _nyu(train_ids: torch.Tensor) -> torch.Tensor:
    from eprecon.data.labels import SCANNET20_IDS

    return torch.tensor(SCANNET20_IDS)[train_ids]
