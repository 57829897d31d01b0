"""The scene-context refiner of the per-voxel classes: its features (TSDF normals, cell
means, heights) and the residual MLP, alone and inside the panoptic head."""

import dataclasses

import pytest
import torch

from eprecon.geometry.volume import VoxelGrid
from eprecon.model.network import EPRecon
from eprecon.model.presets import get_preset
from eprecon.model.refine import (
    SemanticRefiner,
    cell_mean,
    column_low,
    num_refine_features,
    refine_features,
    tsdf_normals,
)
from eprecon.model.types import LevelOutput, ReconState


def floor_level(n: int = 8, height: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """A dense n x n x 6 block whose TSDF is z - height (a floor at z = height, free
    space above): coords (M, 3), tsdf (M,)."""
    g = torch.stack(torch.meshgrid(torch.arange(n), torch.arange(n), torch.arange(6),
                                   indexing="ij"), dim=-1).reshape(-1, 3)
    return g, (g[:, 2] - height).float() * 0.25


def test_normals_known_answer_floor_and_tilted_plane():
    coords, tsdf = floor_level()
    n = tsdf_normals(coords, tsdf, coords)
    assert n.shape == coords.shape
    assert torch.allclose(n, torch.tensor([0.0, 0.0, 1.0]).expand_as(n))
    # A plane x + y: normal (1, 1, 0) / sqrt 2, one-sided at the block's faces.
    n2 = tsdf_normals(coords, (coords[:, 0] + coords[:, 1]).float(), coords)
    assert torch.allclose(n2, torch.tensor([1.0, 1.0, 0.0]).expand_as(n2) / 2 ** 0.5,
                          atol=1e-6)


def test_normals_lone_voxel_and_bad_input():
    c = torch.tensor([[5, 5, 5]])
    assert torch.equal(tsdf_normals(c, torch.tensor([0.3]), c), torch.zeros(1, 3))
    # A query voxel the level lacks still gets a central difference.
    coords = torch.tensor([[0, 0, 0], [2, 0, 0]])
    n = tsdf_normals(coords, torch.tensor([0.0, 1.0]), torch.tensor([[1, 0, 0]]))
    assert torch.allclose(n, torch.tensor([[1.0, 0.0, 0.0]]))
    assert tsdf_normals(coords, torch.tensor([0.0, 1.0]), torch.zeros(0, 3, dtype=torch.long)
                        ).shape == (0, 3)
    with pytest.raises(ValueError, match="tsdf"):
        tsdf_normals(coords, torch.zeros(3), coords)
    with pytest.raises(ValueError, match="query"):
        tsdf_normals(coords, torch.zeros(2), torch.zeros(4, 2, dtype=torch.long))


def test_cell_mean_and_column_low_known_answers():
    coords = torch.tensor([[0, 0, 0], [1, 1, 1], [4, 0, 0], [-1, 0, 0]])
    values = torch.tensor([[1.0], [3.0], [5.0], [7.0]])
    # Cells of 4: {0, 1} share cell (0, 0, 0); (4, 0, 0) and (-1, 0, 0) are alone.
    assert torch.equal(cell_mean(coords, values, 4), torch.tensor([[2.0], [2.0], [5.0], [7.0]]))
    assert torch.equal(cell_mean(coords, values, 1), values)
    z = torch.tensor([0.5, 0.1, 0.9, 0.3])
    assert torch.equal(column_low(coords, z, 4), torch.tensor([0.1, 0.1, 0.9, 0.3]))
    with pytest.raises(ValueError, match="factor"):
        cell_mean(coords, values, 0)
    with pytest.raises(ValueError, match="values"):
        cell_mean(coords, values[:2], 2)


def test_features_shapes_and_heights():
    coords, tsdf = floor_level()
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.5, (8, 8, 6))
    level = LevelOutput(grid, coords, torch.zeros(len(coords), 4), torch.zeros(len(coords)),
                        tsdf)
    occ = coords[coords[:, 2] == 3]
    c = 5
    probs = torch.softmax(torch.randn(len(occ), c), -1)
    f = refine_features(occ, probs, level, torch.tensor([1.25, 2.25]))
    assert f.shape == (len(occ), num_refine_features(c))
    assert torch.equal(f[:, :c], probs)
    assert torch.allclose(f[:, 3 * c:3 * c + 3], torch.tensor([0.0, 0.0, 1.0]).expand(len(occ), 3))
    # Voxel centres at z = 3.5 * 0.5 = 1.75 m: 0.0 above the mean camera, and the lowest
    # voxel of the fragment and of every column.
    assert torch.allclose(f[:, -3:], torch.zeros(len(occ), 3))
    assert refine_features(occ[:0], probs[:0], level, torch.tensor([1.0])).shape == (
        0, num_refine_features(c))
    with pytest.raises(ValueError, match="cam_z_m"):
        refine_features(occ, probs, level, torch.zeros(0))
    with pytest.raises(ValueError, match="coords"):
        refine_features(occ[:3], probs, level, torch.tensor([1.0]))


def test_refiner_starts_as_identity_and_learns():
    torch.manual_seed(0)
    r = SemanticRefiner(num_classes=4, hidden=16)
    feats = torch.randn(32, num_refine_features(4))
    logits = torch.randn(32, 4)
    assert torch.equal(r(feats, logits), logits)
    # One class from the sign of the first feature: a few Adam steps fit it.
    target = (feats[:, 0] > 0).long()
    opt = torch.optim.Adam(r.parameters(), lr=0.05)
    for _ in range(60):
        loss = torch.nn.functional.cross_entropy(r(feats, torch.zeros(32, 4)), target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert (r(feats, torch.zeros(32, 4)).argmax(1) == target).float().mean() > 0.9
    with pytest.raises(ValueError, match="feats"):
        r(feats[:, :3], logits)
    with pytest.raises(ValueError, match="logits"):
        r(feats, logits[:, :3])
    with pytest.raises(ValueError, match="hidden"):
        SemanticRefiner(4, hidden=0)


def test_panoptic_head_with_refiner_loads_weights_without_one():
    from eprecon.model.panoptic import PanopticConfig
    from tests.model.test_network import fragment

    with pytest.raises(ValueError, match="refine_hidden"):
        PanopticConfig(refine_hidden=8)
    base = get_preset("tiny")
    assert base.panoptic.semantic_weight > 0
    cfg = dataclasses.replace(base, use_depth_prior=False, recon=dataclasses.replace(
        base.recon, child_thresholds=(-1e4, -1e4), fine_occ_threshold=-1e4))
    torch.manual_seed(0)
    plain = EPRecon(cfg).eval()
    refined = EPRecon(dataclasses.replace(cfg, panoptic=dataclasses.replace(
        cfg.panoptic, refine_hidden=8))).eval()
    missing = refined.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("panoptic.refiner.") for k in missing)
    inp = fragment()
    with torch.no_grad():
        a, _ = plain(inp, ReconState())
        b, _ = refined(inp, ReconState())
    assert a.panoptic.coords.shape[0] > 0
    assert torch.allclose(a.panoptic.semantic_logits, b.panoptic.semantic_logits)
    # Its output bias decides the classes once it is set.
    with torch.no_grad():
        refined.panoptic.refiner.net[-1].bias[7] = 1e3
        c, _ = refined(inp, ReconState())
    assert (c.panoptic.semantic_logits.argmax(1) == 7).all()
    # Trained with the rest: the semantic loss reaches it.
    refined.train()
    from tests.model.test_network import FBV, plane_targets

    out, _ = refined(inp, ReconState(), plane_targets(FBV))
    refined.losses(out, plane_targets(FBV))["total"].backward()
    assert refined.panoptic.refiner.net[-1].weight.grad.abs().sum() > 0
