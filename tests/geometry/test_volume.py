import pytest
import torch

from eprecon.geometry.camera import Intrinsics, frustum_corners, look_at
from eprecon.geometry.volume import (
    VoxelGrid,
    child_coords,
    child_offsets,
    fragment_volume,
    level_grids,
    parent_coords,
    parent_index_map,
    snap_origin,
)

K = Intrinsics(577.87, 577.87, 319.5, 239.5, 640, 480)


def window(n: int = 9, start=(1.0, 1.0, 1.5), step=(0.1, 0.05, 0.0), yaw_deg: float = 5.0):
    """Poses of a camera walking and turning, looking slightly down, +z up."""
    poses = []
    for i in range(n):
        eye = torch.tensor(start, dtype=torch.float64) + i * torch.tensor(step, dtype=torch.float64)
        yaw = torch.deg2rad(torch.tensor(i * yaw_deg, dtype=torch.float64))
        target = eye + torch.stack([torch.cos(yaw), torch.sin(yaw), torch.tensor(-0.3)])
        poses.append(look_at(eye, target))
    return torch.stack(poses)


def ks(n: int) -> torch.Tensor:
    return K.matrix(torch.float64).expand(n, 3, 3)


def test_grid_validation_and_serialisation():
    with pytest.raises(ValueError):
        VoxelGrid((0.0, 0.0), 0.04, (8, 8, 8))
    with pytest.raises(ValueError):
        VoxelGrid((0.0, 0.0, 0.0), 0.0, (8, 8, 8))
    with pytest.raises(ValueError):
        VoxelGrid((0.0, 0.0, 0.0), 0.04, (8, 0, 8))
    with pytest.raises(ValueError):
        VoxelGrid((float("inf"), 0.0, 0.0), 0.04, (8, 8, 8))
    g = VoxelGrid((0.32, -0.64, 0.0), 0.04, (16, 8, 24))
    assert VoxelGrid.from_dict(g.to_dict()) == g
    with pytest.raises(ValueError):
        VoxelGrid.from_dict({"origin_m": [0, 0, 0]})
    assert g.num_voxels == 16 * 8 * 24
    assert g.extent_m == pytest.approx((0.64, 0.32, 0.96))


def test_centres_and_index_round_trip():
    g = VoxelGrid((0.32, -0.64, 0.1), 0.04, (4, 5, 6))
    ijk = g.all_indices()
    assert ijk.shape == (120, 3)
    torch.testing.assert_close(g.linear_index(ijk), torch.arange(120))
    torch.testing.assert_close(g.unravel(torch.arange(120)), ijk)
    c = g.centers(ijk, torch.float64)
    # Voxel (0, 0, 0)'s centre is half a voxel inside the corner.
    torch.testing.assert_close(c[0], torch.tensor([0.34, -0.62, 0.12], dtype=torch.float64))
    torch.testing.assert_close(g.world_to_index(c), ijk.double())
    back, inside = g.index_of(c + 0.019)  # still inside the same voxel
    torch.testing.assert_close(back, ijk)
    assert inside.all()
    _, inside = g.index_of(torch.tensor([[0.0, 0.0, 0.0], [0.33, -0.63, 0.11]]))
    assert inside.tolist() == [False, True]
    hom = torch.cat([ijk.double(), torch.ones(120, 1, dtype=torch.float64)], 1)
    torch.testing.assert_close((hom @ g.world_from_voxel().T)[:, :3], c)
    torch.testing.assert_close(g.voxel_from_world() @ g.world_from_voxel(),
                               torch.eye(4, dtype=torch.float64))
    with pytest.raises(TypeError):
        g.world_to_index(torch.zeros(3, 3, dtype=torch.int64))


def test_coarser_finer_offset():
    g = VoxelGrid((0.0, 0.32, 0.0), 0.04, (96, 96, 96))
    c = g.coarser(4)
    assert c.dims == (24, 24, 24) and c.voxel_size_m == pytest.approx(0.16)
    assert c.finer(4) == g
    with pytest.raises(ValueError):
        VoxelGrid((0.0, 0.0, 0.0), 0.04, (10, 8, 8)).coarser(4)
    big = VoxelGrid((-3.2, -3.2, -0.32), 0.04, (400, 400, 100))
    assert g.offset_in(big) == (80, 88, 8)
    with pytest.raises(ValueError, match="not aligned"):
        VoxelGrid((0.01, 0.0, 0.0), 0.04, (8, 8, 8)).offset_in(big)
    with pytest.raises(ValueError, match="voxel sizes"):
        c.offset_in(big)


def test_fbv_covers_all_frusta_when_sized_to_cover():
    poses = window()
    g = fragment_volume(poses, ks(9), (480, 640), max_depth_m=3.0, dims=None)
    corners = frustum_corners(poses, ks(9), (480, 640), 3.0).reshape(-1, 3)
    lo, hi = g.bounds_m()
    assert (corners >= lo - 1e-9).all() and (corners <= hi + 1e-9).all()
    assert all(d % 8 == 0 for d in g.dims)


def test_fbv_fixed_size_is_centred_and_snapped():
    poses = window()
    g = fragment_volume(poses, ks(9), (480, 640))
    assert g.dims == (96, 96, 96) and g.voxel_size_m == pytest.approx(0.04)
    corners = frustum_corners(poses, ks(9), (480, 640), 3.0).reshape(-1, 3)
    box_centre = (corners.amin(0) + corners.amax(0)) / 2
    lo, hi = g.bounds_m()
    # Snapping moves the centre by at most half a lattice step (8 voxels = 0.32 m).
    assert ((lo + hi) / 2 - box_centre).abs().max() <= 0.16 + 1e-9
    origin = torch.tensor(g.origin_m, dtype=torch.float64)
    torch.testing.assert_close(snap_origin(origin, 0.32), origin)
    # A later fragment lands on the same global lattice: integer voxel offsets.
    g2 = fragment_volume(window(start=(2.3, 0.7, 1.4)), ks(9), (480, 640))
    off = g2.offset_in(g)
    assert all(o % 8 == 0 for o in off) and any(o != 0 for o in off)


def test_fbv_floor_and_bad_input():
    g = fragment_volume(window(), ks(9), (480, 640), z_min_m=-0.2)
    assert g.origin_m[2] == pytest.approx(-0.32)  # -0.2 snapped to the 0.32 m lattice
    with pytest.raises(ValueError):
        fragment_volume(torch.zeros(0, 4, 4), ks(0), (480, 640))
    with pytest.raises(ValueError):
        fragment_volume(window(), ks(9), (480, 640), dims=(90, 96, 96))
    bad = window()
    bad[0, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        fragment_volume(bad, ks(9), (480, 640))


def test_levels_share_corner():
    fine = fragment_volume(window(), ks(9), (480, 640))
    coarse, medium, fine2 = level_grids(fine)
    assert (coarse.dims, medium.dims, fine2.dims) == ((24,) * 3, (48,) * 3, (96,) * 3)
    assert coarse.voxel_size_m == pytest.approx(0.16)
    assert medium.voxel_size_m == pytest.approx(0.08)
    assert coarse.origin_m == medium.origin_m == fine.origin_m


def test_parent_child_maps():
    coords = torch.tensor([[0, 0, 0], [3, -1, 2], [-2, -3, -5]])
    children, parent = child_coords(coords, 2)
    assert children.shape == (24, 3)
    torch.testing.assert_close(parent, torch.arange(3).repeat_interleave(8))
    torch.testing.assert_close(parent_coords(children, 2), coords[parent])
    assert len({tuple(c) for c in children.tolist()}) == 24
    assert child_offsets(2).shape == (8, 3) and child_offsets(4).shape == (64, 3)
    # Floor, not truncation, for negative indices.
    assert parent_coords(torch.tensor([[-1, -2, -3]]), 2).tolist() == [[-1, -1, -2]]
    with pytest.raises(TypeError):
        parent_coords(torch.zeros(2, 3), 2)
    with pytest.raises(ValueError):
        child_coords(torch.zeros(2, 2, dtype=torch.int64))


def test_parent_index_map_matches_geometry():
    fine = VoxelGrid((0.32, 0.0, -0.32), 0.04, (16, 8, 8))
    coarse = fine.coarser(4)
    pmap = parent_index_map(fine, coarse)
    assert pmap.shape == (fine.num_voxels,)
    # Each fine voxel centre lies inside its parent coarse voxel.
    centres = fine.centers(dtype=torch.float64)
    ijk, inside = coarse.index_of(centres)
    assert inside.all()
    torch.testing.assert_close(coarse.linear_index(ijk), pmap)
    with pytest.raises(ValueError):
        parent_index_map(fine, VoxelGrid((0.0, 0.0, 0.0), 0.16, (4, 2, 2)))
    with pytest.raises(ValueError):
        parent_index_map(fine, VoxelGrid(fine.origin_m, 0.1, (4, 2, 2)))
