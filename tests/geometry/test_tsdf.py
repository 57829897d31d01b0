"""TSDF fusion: state, bad input, known answers on rendered planes and spheres."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from eprecon.geometry.camera import (
    Intrinsics,
    look_at,
    pixel_grid,
    project_points,
    unproject_pixels,
)
from eprecon.geometry.mesh import extract_mesh
from eprecon.geometry.tsdf import TSDFVolume, _sample_bilinear, integrate
from eprecon.geometry.volume import VoxelGrid

# ScanNet's colour camera at a quarter of the resolution, to keep the tests fast.
SCANNET = Intrinsics(577.87, 577.87, 319.5, 239.5, 640, 480)
K = SCANNET.resized(160, 120)
VOXEL = 0.04
TRUNC = 0.12


def _rays_world(pose: torch.Tensor, k: Intrinsics) -> torch.Tensor:
    """(H*W, 3) float64 world directions with unit z in the camera frame."""
    uv = pixel_grid(k.height, k.width, torch.float64).reshape(-1, 2)
    dirs = unproject_pixels(uv, torch.ones(uv.shape[0], dtype=torch.float64),
                            k.matrix(torch.float64))
    return dirs @ pose[:3, :3].T


def render_plane(pose: torch.Tensor, normal, offset: float, k: Intrinsics = K) -> torch.Tensor:
    """(H, W) float32 depth of the plane n . x = offset (0 where not hit in front)."""
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    dirs = _rays_world(pose, k)
    denom = dirs @ n
    t = (offset - pose[:3, 3] @ n) / torch.where(denom.abs() > 1e-12, denom,
                                                  torch.full_like(denom, 1e-12))
    return torch.where(t > 0, t, torch.zeros_like(t)).reshape(k.height, k.width).float()


def render_sphere(pose: torch.Tensor, centre, radius: float, k: Intrinsics = K) -> torch.Tensor:
    """(H, W) float32 depth of a sphere (0 where the ray misses it)."""
    c = torch.tensor(centre, dtype=torch.float64)
    dirs = _rays_world(pose, k)
    o = pose[:3, 3] - c
    a = (dirs * dirs).sum(-1)
    b = 2.0 * (dirs @ o)
    cc = o @ o - radius ** 2
    disc = b * b - 4 * a * cc
    t = (-b - torch.sqrt(disc.clamp(min=0))) / (2 * a)
    hit = (disc > 0) & (t > 0)
    return torch.where(hit, t, torch.zeros_like(t)).reshape(k.height, k.width).float()


def _room_grid() -> VoxelGrid:
    # x from -0.32 to 2.88 m: the wall at 2.013 m and the space in front of it.
    return VoxelGrid((-0.32, -1.6, -1.28), VOXEL, (80, 80, 64))


def _wall_poses() -> torch.Tensor:
    eyes_targets = [([0.0, 0.0, 0.0], [2.0, 0.0, 0.1]), ([0.1, 0.3, 0.2], [2.0, 0.1, 0.1]),
                    ([-0.1, -0.3, -0.1], [2.0, -0.2, 0.0]), ([0.2, 0.1, -0.3], [2.0, 0.0, -0.1])]
    return torch.stack([look_at(e, t) for e, t in eyes_targets])


def _reference_integrate(vol: TSDFVolume, depth: torch.Tensor, k: Intrinsics,
                         pose: torch.Tensor, max_depth_m: float = 3.0,
                         bilinear: bool = False) -> TSDFVolume:
    """Every voxel of the grid, no frustum box, no chunks: the plain definition."""
    pts = vol.grid.centers(dtype=torch.float64)
    proj = project_points(pts, pose, k.matrix(torch.float64), (k.height, k.width))
    uv, z, inside = proj.uv[0], proj.depth[0], proj.in_image[0]
    clean = torch.where(torch.isfinite(depth) & (depth > 0) & (depth <= max_depth_m), depth,
                        torch.zeros_like(depth)).double()
    if bilinear:
        d = _sample_bilinear(clean, uv, inside, 0.5 * vol.trunc_m)
    else:
        u = torch.floor(uv[:, 0] + 0.5).clamp(0, k.width - 1).long()
        v = torch.floor(uv[:, 1] + 0.5).clamp(0, k.height - 1).long()
        d = clean[v, u]
    ok = inside & (d > 0)
    sdf = d - z
    ok &= sdf >= -vol.trunc_m
    t = vol.tsdf.reshape(-1).double().clone()
    w = vol.weight.reshape(-1).double().clone()
    obs = (sdf / vol.trunc_m).clamp(-1, 1)
    t[ok] = (t[ok] * w[ok] + obs[ok]) / (w[ok] + 1)
    w[ok] += 1
    return TSDFVolume(vol.grid, t.reshape(vol.grid.dims).float(), w.reshape(vol.grid.dims).float(),
                      vol.trunc_m)


# -- smoke, state -------------------------------------------------------------------------

def test_empty_volume():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (4, 5, 6))
    vol = TSDFVolume.empty(grid, 0.12)
    assert vol.tsdf.shape == (4, 5, 6) and vol.weight.shape == (4, 5, 6)
    assert vol.tsdf.dtype == torch.float32 and vol.weight.dtype == torch.float32
    assert not vol.observed.any()
    assert torch.all(vol.tsdf == 1) and torch.all(vol.weight == 0)
    assert torch.allclose(vol.sdf_m, torch.full((4, 5, 6), 0.12))


def test_integrate_smoke_shapes_and_no_mutation():
    grid = _room_grid()
    vol = TSDFVolume.empty(grid, TRUNC)
    pose = _wall_poses()[0]
    depth = render_plane(pose, [1, 0, 0], 2.013)
    out = integrate(vol, depth, K, pose)
    assert out is not vol
    assert out.grid == grid and out.trunc_m == TRUNC
    assert out.tsdf.shape == grid.dims and out.tsdf.dtype == torch.float32
    assert out.observed.any()
    assert not vol.observed.any(), "the input volume must not change"
    assert torch.all(out.tsdf.abs() <= 1)
    same = integrate(vol, depth, K, pose, inplace=True)
    assert same is vol
    assert torch.equal(vol.tsdf, out.tsdf) and torch.equal(vol.weight, out.weight)


def test_integrate_accepts_matrices_and_intrinsics_lists():
    grid = _room_grid()
    poses = _wall_poses()[:2]
    depth = torch.stack([render_plane(p, [1, 0, 0], 2.013) for p in poses])
    vol = TSDFVolume.empty(grid, TRUNC)
    a = integrate(vol, depth, K, poses)
    b = integrate(vol, depth, torch.stack([K.matrix()] * 2), poses.float())
    c = integrate(vol, depth.numpy(), [K, K], poses)
    assert torch.equal(a.tsdf, b.tsdf) and torch.equal(a.weight, b.weight)
    assert torch.equal(a.tsdf, c.tsdf)


# -- bad input ----------------------------------------------------------------------------

@pytest.mark.parametrize("trunc", [-0.1, 0.0, math.nan, math.inf])
def test_bad_trunc(trunc):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (4, 4, 4))
    with pytest.raises(ValueError, match="trunc_m"):
        TSDFVolume.empty(grid, trunc)
    with pytest.raises(ValueError, match="trunc_m"):
        TSDFVolume(grid, torch.ones(4, 4, 4), torch.zeros(4, 4, 4), trunc)


def test_bad_volume_tensors():
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (4, 4, 4))
    with pytest.raises(ValueError, match="shape"):
        TSDFVolume(grid, torch.ones(4, 4, 3), torch.zeros(4, 4, 4), 0.1)
    with pytest.raises(ValueError, match="floating"):
        TSDFVolume(grid, torch.ones(4, 4, 4), torch.zeros(4, 4, 4, dtype=torch.int32), 0.1)
    with pytest.raises(ValueError, match="disagree"):
        TSDFVolume(grid, torch.ones(4, 4, 4), torch.zeros(4, 4, 4, dtype=torch.float64), 0.1)


def _bad_call(**override):
    grid = VoxelGrid((0.0, 0.0, 0.0), 0.04, (8, 8, 8))
    args = {"volume": TSDFVolume.empty(grid, 0.12), "depth": torch.ones(120, 160),
            "intrinsics": K, "world_from_cam": torch.eye(4)}
    args.update(override)
    return integrate(**args)


@pytest.mark.parametrize("override, match", [
    ({"depth": torch.ones(160)}, "depth must be"),
    ({"depth": torch.ones(1, 1, 120, 160)}, "depth must be"),
    ({"depth": torch.ones(120, 160, dtype=torch.int32)}, "floating point"),
    ({"depth": torch.ones(0, 160)}, "non-empty"),
    ({"depth": torch.ones(2, 120, 160), "world_from_cam": torch.eye(4)[None]}, "world_from_cam"),
    ({"world_from_cam": torch.eye(3)}, "world_from_cam"),
    ({"world_from_cam": torch.full((4, 4), math.nan)}, "rigid"),
    ({"world_from_cam": torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0]))}, "rigid"),
    ({"intrinsics": torch.eye(4)}, "intrinsics"),
    ({"intrinsics": torch.stack([K.matrix()] * 3)}, "intrinsics"),
    ({"intrinsics": SCANNET}, "640x480"),
    ({"intrinsics": K.matrix() * math.inf}, "finite"),
    ({"intrinsics": -K.matrix()}, "positive"),
    ({"max_depth_m": 0.0}, "max_depth_m"),
    ({"max_depth_m": math.nan}, "max_depth_m"),
    ({"obs_weight": 0.0}, "obs_weight"),
    ({"max_weight": 0.5}, "max_weight"),
    ({"sampling": "cubic"}, "sampling"),
    ({"chunk_voxels": 0}, "chunk_voxels"),
    ({"volume": "not a volume"}, "TSDFVolume"),
])
def test_bad_input(override, match):
    with pytest.raises(ValueError, match=match):
        _bad_call(**override)


# -- known answers ------------------------------------------------------------------------

def _seen_area(poses: torch.Tensor, normal, offset: float, grid: VoxelGrid,
               step: float = 0.01) -> float:
    """Area of the plane inside the grid's centre box seen by at least one view."""
    n = torch.tensor(normal, dtype=torch.float64)
    n = n / n.norm()
    # A lattice on the plane, parametrised over the two axes it is most oblique to.
    axis = int(torch.argmax(n.abs()))
    others = [a for a in range(3) if a != axis]
    lo = torch.tensor(grid.origin_m, dtype=torch.float64) + 0.5 * grid.voxel_size_m
    hi = lo + (torch.tensor(grid.dims, dtype=torch.float64) - 1) * grid.voxel_size_m
    a = torch.arange(float(lo[others[0]]), float(hi[others[0]]), step, dtype=torch.float64)
    b = torch.arange(float(lo[others[1]]), float(hi[others[1]]), step, dtype=torch.float64)
    aa, bb = torch.meshgrid(a, b, indexing="ij")
    pts = torch.zeros(aa.numel(), 3, dtype=torch.float64)
    pts[:, others[0]], pts[:, others[1]] = aa.reshape(-1), bb.reshape(-1)
    pts[:, axis] = (offset - pts[:, others[0]] * n[others[0]] - pts[:, others[1]] * n[others[1]]
                    ) / n[axis]
    inside = ((pts >= lo) & (pts <= hi)).all(-1)
    proj = project_points(pts, poses, K.matrix(torch.float64)[None].expand(len(poses), 3, 3),
                          (K.height, K.width))
    seen = (proj.valid & (proj.depth <= 3.0)).any(0) & inside
    # Each lattice cell covers step^2 of the (a, b) plane, 1/|n_axis| times that on the plane.
    return float(seen.sum()) * step * step / float(n[axis].abs())


@pytest.mark.parametrize("normal, offset", [([1.0, 0.0, 0.0], 2.013),
                                            ([1.0, 0.35, -0.25], 1.9)])
def test_plane_is_recovered(normal, offset):
    grid = _room_grid()
    poses = _wall_poses()
    depth = torch.stack([render_plane(p, normal, offset) for p in poses])
    vol = integrate(TSDFVolume.empty(grid, TRUNC), depth, K, poses)
    mesh = extract_mesh(vol.tsdf, vol.observed, grid)
    assert mesh.num_faces > 1000
    n = np.asarray(normal) / np.linalg.norm(normal)
    dist = mesh.vertices.astype(np.float64) @ n - offset
    assert np.abs(dist).max() < VOXEL / 2
    assert np.abs(dist).max() < 0.01, "should be far better than half a voxel"
    expected = _seen_area(poses, normal, offset, grid)
    # Cubes on the rim of the observed patch are dropped: about one voxel all round.
    assert 0.85 * expected < mesh.area() < 1.01 * expected
    # Normals face the cameras, which all lie on the negative side of n . x = offset.
    assert (mesh.face_normals() @ n < 0).all()
    # Sign: free space in front of the plane, surface behind, nothing far behind.
    centres = grid.centers().double().reshape(*grid.dims, 3)
    signed = (centres @ torch.tensor(n) - offset)
    obs = vol.observed
    front = obs & (signed < -TRUNC - VOXEL)
    assert front.sum() > 1000 and torch.all(vol.tsdf[front] == 1)
    near_front = obs & (signed < -VOXEL / 2) & (signed > -TRUNC)
    assert torch.all(vol.tsdf[near_front] > 0)
    near_back = obs & (signed > VOXEL / 2)
    assert near_back.any() and torch.all(vol.tsdf[near_back] < 0)
    # The projective distance along a ray is at least the distance to the plane, so only
    # voxels within trunc behind it are observed, up to the error of sampling the depth
    # at the nearest pixel (up to ~2 cm on the oblique plane at this resolution).
    assert not (obs & (signed > TRUNC + VOXEL)).any()


def test_plane_bilinear_is_as_good():
    grid = _room_grid()
    poses = _wall_poses()
    normal, offset = [1.0, 0.35, -0.25], 1.9
    depth = torch.stack([render_plane(p, normal, offset) for p in poses])
    vol = integrate(TSDFVolume.empty(grid, TRUNC), depth, K, poses, sampling="bilinear")
    mesh = extract_mesh(vol.tsdf, vol.observed, grid)
    n = np.asarray(normal) / np.linalg.norm(normal)
    assert mesh.num_faces > 1000
    assert np.abs(mesh.vertices @ n - offset).max() < 0.005


def test_sphere_seen_from_one_side():
    centre, radius = np.array([1.8, 0.05, -0.02]), 0.5
    grid = VoxelGrid((0.4, -0.8, -0.8), VOXEL, (64, 40, 40))
    poses = torch.stack([look_at(e, centre) for e in
                         ([0.0, 0.0, 0.0], [0.1, 0.4, 0.2], [0.1, -0.3, -0.3])])
    depth = torch.stack([render_sphere(p, centre, radius) for p in poses])
    vol = integrate(TSDFVolume.empty(grid, TRUNC), depth, K, poses)
    mesh = extract_mesh(vol.tsdf, vol.observed, grid)
    assert mesh.num_faces > 500
    r = np.linalg.norm(mesh.vertices - centre, axis=1)
    # Curved surfaces and grazing rays at the silhouette cost some accuracy.
    assert np.abs(r - radius).max() < VOXEL
    assert np.median(np.abs(r - radius)) < 0.005
    # The cameras see x < centre (a little less than a hemisphere): nothing behind it.
    assert mesh.vertices[:, 0].max() < centre[0] + VOXEL
    # The front cap is there: the point nearest the first camera.
    assert np.abs(mesh.vertices[:, 0] - (centre[0] - radius)).min() < 0.01
    # Normals point out of the sphere, toward the cameras.
    face_c = mesh.vertices[mesh.faces].mean(1)
    assert (np.einsum("ij,ij->i", mesh.face_normals(), face_c - centre) > 0).mean() > 0.99


def test_matches_reference_definition():
    grid = VoxelGrid((0.4, -0.8, -0.8), VOXEL, (40, 40, 40))
    pose = look_at([0.0, 0.1, 0.0], [1.8, 0.0, 0.0])
    depth = render_sphere(pose, [1.8, 0.0, 0.0], 0.5)
    depth[:, :40] = render_plane(pose, [1, 0, 0], 2.3)[:, :40]
    vol = TSDFVolume.empty(grid, TRUNC)
    got = integrate(vol, depth, K, pose)
    want = _reference_integrate(vol, depth, K, pose)
    assert torch.equal(got.observed, want.observed)
    assert torch.allclose(got.tsdf, want.tsdf, atol=1e-5)
    # Chunking does not change anything.
    small = integrate(vol, depth, K, pose, chunk_voxels=777)
    assert torch.equal(small.tsdf, got.tsdf) and torch.equal(small.weight, got.weight)
    tiny = integrate(vol, depth, K, pose, chunk_voxels=7)
    assert torch.equal(tiny.tsdf, got.tsdf)


@pytest.mark.parametrize("sampling", ["nearest", "bilinear"])
def test_view_box_misses_nothing(sampling):
    # Oblique views, holes, depth beyond max_depth and near the image borders: restricting
    # work to the view's box must give exactly what visiting every voxel gives.
    gen = torch.Generator().manual_seed(3)
    grid = VoxelGrid((-0.5, -1.2, -1.0), VOXEL, (60, 60, 50))
    vol = TSDFVolume.empty(grid, TRUNC)
    # Eyes off the lattice: a voxel centre projecting exactly onto a pixel edge would round
    # differently in float32 (fusion) and float64 (reference).
    for eye, target in (([0.013, 0.007, 0.011], [2.0, 1.0, -0.6]),
                        ([1.503, -1.011, 0.507], [0.5, 1.0, -1.0])):
        pose = look_at(eye, target)
        depth = render_plane(pose, [1.0, 0.4, 0.3], 1.4)
        depth[torch.rand(depth.shape, generator=gen) < 0.3] = 0.0
        depth[depth > 2.5] = 0.0
        got = integrate(vol, depth, K, pose, sampling=sampling, max_depth_m=2.4)
        want = _reference_integrate(vol, depth, K, pose, max_depth_m=2.4,
                                    bilinear=sampling == "bilinear")
        assert got.observed.sum() > 1000
        assert torch.equal(got.observed, want.observed)
        assert torch.allclose(got.tsdf, want.tsdf, atol=1e-4)


def test_observed_mask_and_far_behind_unobserved():
    grid = _room_grid()
    pose = _wall_poses()[0]
    vol = integrate(TSDFVolume.empty(grid, TRUNC), render_plane(pose, [1, 0, 0], 2.013), K, pose)
    assert torch.equal(vol.observed, vol.weight > 0)
    x = grid.centers()[:, 0].reshape(grid.dims)
    assert not vol.observed[x > 2.013 + TRUNC].any()
    assert vol.observed[(x > 2.013) & (x < 2.013 + TRUNC - 0.01)].any()
    assert torch.all(vol.tsdf[~vol.observed] == 1)


def test_missing_depth_contributes_nothing():
    grid = _room_grid()
    pose = _wall_poses()[0]
    vol0 = TSDFVolume.empty(grid, TRUNC)
    for bad in (0.0, math.nan, math.inf, -1.0, 5.0):
        out = integrate(vol0, torch.full((K.height, K.width), bad), K, pose)
        assert not out.observed.any()
    depth = render_plane(pose, [1, 0, 0], 2.013)
    holes = depth.clone()
    holes[:, : K.width // 2] = 0.0
    holes[:10] = math.nan
    out = integrate(vol0, holes, K, pose)
    # Voxels whose nearest pixel is a hole are untouched.
    proj = project_points(grid.centers(), pose.float(), K.matrix(), (K.height, K.width))
    u = torch.floor(proj.uv[0, :, 0] + 0.5)
    v = torch.floor(proj.uv[0, :, 1] + 0.5)
    in_hole = proj.in_image[0] & ((u < K.width // 2) | (v < 10))
    assert not out.observed.reshape(-1)[in_hole].any()
    assert out.observed.any()
    # Elsewhere, identical to fusing the full map.
    full = integrate(vol0, depth, K, pose)
    keep = (~in_hole).reshape(grid.dims)
    assert torch.equal(out.tsdf[keep], full.tsdf[keep])


def test_same_view_twice_and_batch_order():
    grid = _room_grid()
    poses = _wall_poses()[:2]
    depth = torch.stack([render_plane(p, [1, 0.2, 0], 2.0) for p in poses])
    vol0 = TSDFVolume.empty(grid, TRUNC)
    once = integrate(vol0, depth[0], K, poses[0])
    twice = integrate(once, depth[0], K, poses[0])
    assert torch.equal(twice.tsdf, once.tsdf)
    assert torch.equal(twice.weight, 2 * once.weight)
    batch = integrate(vol0, depth, K, poses)
    seq = integrate(integrate(vol0, depth[0], K, poses[0]), depth[1], K, poses[1])
    assert torch.equal(batch.tsdf, seq.tsdf) and torch.equal(batch.weight, seq.weight)


def test_weights_and_cap():
    grid = _room_grid()
    pose = _wall_poses()[0]
    near = render_plane(pose, [1, 0, 0], 2.0)
    far = render_plane(pose, [1, 0, 0], 2.06)
    vol0 = TSDFVolume.empty(grid, TRUNC)
    a = integrate(vol0, near, K, pose, obs_weight=3.0)
    assert set(a.weight.unique().tolist()) == {0.0, 3.0}
    b = integrate(a, far, K, pose, obs_weight=1.0)
    only_far = integrate(vol0, far, K, pose)
    both = a.observed & only_far.observed
    assert both.sum() > 1000
    want = (3 * a.tsdf[both] + only_far.tsdf[both]) / 4
    assert torch.allclose(b.tsdf[both], want, atol=1e-6)
    assert torch.all(b.weight[both] == 4)
    assert (a.tsdf[both] != only_far.tsdf[both]).any()
    capped = vol0
    for _ in range(5):
        capped = integrate(capped, near, K, pose, max_weight=2.5)
    assert capped.weight.max() == 2.5


def test_max_depth_is_respected():
    grid = _room_grid()
    pose = _wall_poses()[0]
    depth = render_plane(pose, [1, 0, 0], 2.013)
    out = integrate(TSDFVolume.empty(grid, TRUNC), depth, K, pose, max_depth_m=1.5)
    assert not out.observed.any()


def test_view_outside_grid_is_a_no_op():
    grid = _room_grid()
    pose = look_at([0.0, 0.0, 0.0], [-2.0, 0.0, 0.0])  # looking away from the grid's bulk
    pose[:3, 3] = torch.tensor([-5.0, 0.0, 0.0])
    depth = render_plane(pose, [1, 0, 0], -7.0)
    out = integrate(TSDFVolume.empty(grid, TRUNC), depth, K, pose)
    assert not out.observed.any()


def test_bilinear_sampling_known_answers():
    # A ramp: bilinear interpolation is exact.
    v, u = torch.meshgrid(torch.arange(6.0), torch.arange(8.0), indexing="ij")
    ramp = 1.0 + 0.01 * u + 0.02 * v
    uv = torch.tensor([[2.25, 3.5], [0.0, 0.0], [6.9, 4.2]])
    inside = torch.ones(3, dtype=torch.bool)
    got = _sample_bilinear(ramp, uv, inside, max_span_m=0.5)
    want = 1.0 + 0.01 * uv[:, 0] + 0.02 * uv[:, 1]
    assert torch.allclose(got, want, atol=1e-6)
    # A step: never a depth in between, the nearest pixel's instead.
    step = torch.where(u < 4, torch.full_like(u, 1.0), torch.full_like(u, 2.0))
    uv = torch.tensor([[3.4, 2.0], [3.6, 2.0]])
    got = _sample_bilinear(step, uv, torch.ones(2, dtype=torch.bool), max_span_m=0.5)
    assert got.tolist() == [1.0, 2.0]
    # A hole among the neighbours: nearest.
    holed = ramp.clone()
    holed[2, 3] = 0.0
    got = _sample_bilinear(holed, torch.tensor([[2.2, 2.1], [2.8, 2.1]]),
                           torch.ones(2, dtype=torch.bool), max_span_m=0.5)
    assert got[0] == holed[2, 2] and got[1] == 0.0
    # Outside the image: 0.
    got = _sample_bilinear(ramp, torch.tensor([[1.0, 1.0]]), torch.zeros(1, dtype=torch.bool),
                           max_span_m=0.5)
    assert got.item() == 0.0


def test_float64_volume():
    grid = _room_grid()
    pose = _wall_poses()[0]
    depth = render_plane(pose, [1, 0, 0], 2.013)
    vol = integrate(TSDFVolume.empty(grid, TRUNC, dtype=torch.float64), depth, K, pose)
    ref = integrate(TSDFVolume.empty(grid, TRUNC), depth, K, pose)
    assert vol.tsdf.dtype == torch.float64
    assert torch.allclose(vol.tsdf.float(), ref.tsdf, atol=1e-4)
