"""TSDF normals from finite differences between neighbouring sparse voxels."""

import pytest
import torch

from eprecon.geometry.normals import tsdf_normals


def block(n: int = 8) -> torch.Tensor:
    return torch.stack(torch.meshgrid(torch.arange(n), torch.arange(n), torch.arange(6),
                                      indexing="ij"), dim=-1).reshape(-1, 3)


def test_known_answers_floor_and_tilted_plane():
    coords = block()
    # A floor at z = 3 with free space above: normal +z everywhere (one-sided at faces).
    n = tsdf_normals(coords, (coords[:, 2] - 3).float() * 0.25, coords)
    assert n.shape == coords.shape
    assert torch.allclose(n, torch.tensor([0.0, 0.0, 1.0]).expand_as(n))
    n2 = tsdf_normals(coords, (coords[:, 0] + coords[:, 1]).float(), coords)
    assert torch.allclose(n2, torch.tensor([1.0, 1.0, 0.0]).expand_as(n2) / 2 ** 0.5,
                          atol=1e-6)
    # Sign: a TSDF falling with x has its normal towards -x.
    n3 = tsdf_normals(coords, -coords[:, 0].float(), coords)
    assert torch.allclose(n3, torch.tensor([-1.0, 0.0, 0.0]).expand_as(n3))


def test_lone_voxels_missing_queries_and_bad_input():
    c = torch.tensor([[5, 5, 5]])
    assert torch.equal(tsdf_normals(c, torch.tensor([0.3]), c), torch.zeros(1, 3))
    # A query voxel the TSDF lacks still gets a central difference from its neighbours.
    coords = torch.tensor([[0, 0, 0], [2, 0, 0]])
    n = tsdf_normals(coords, torch.tensor([0.0, 1.0]), torch.tensor([[1, 0, 0]]))
    assert torch.allclose(n, torch.tensor([[1.0, 0.0, 0.0]]))
    assert tsdf_normals(coords, torch.tensor([0.0, 1.0]),
                        torch.zeros(0, 3, dtype=torch.long)).shape == (0, 3)
    empty = torch.zeros(0, 3, dtype=torch.long)
    assert torch.equal(tsdf_normals(empty, torch.zeros(0), c), torch.zeros(1, 3))
    with pytest.raises(ValueError, match="tsdf"):
        tsdf_normals(coords, torch.zeros(3), coords)
    with pytest.raises(ValueError, match="query"):
        tsdf_normals(coords, torch.zeros(2), torch.zeros(4, 2, dtype=torch.long))


def test_gradients_flow_to_the_tsdf():
    coords = block(4)
    tsdf = (coords[:, 2].float() + 0.1 * coords[:, 0].float()).requires_grad_()
    n = tsdf_normals(coords, tsdf, coords)
    n[:, 0].sum().backward()
    assert tsdf.grad is not None and tsdf.grad.abs().sum() > 0

