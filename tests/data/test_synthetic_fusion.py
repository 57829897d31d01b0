"""A generated scene, read back as ScanNet data and fused, reproduces its own mesh."""

import numpy as np
import pytest
import torch

from eprecon.data.readers import open_sequence
from eprecon.data.synthetic import generate_scene
from eprecon.eval.geometry import sample_surface, surface_metrics, visible_points
from eprecon.geometry.mesh import extract_mesh
from eprecon.geometry.ply import read_ply
from eprecon.geometry.tsdf import TSDFVolume, integrate
from eprecon.geometry.volume import VoxelGrid


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return generate_scene(tmp_path_factory.mktemp("syn"), 3, frames=12, seed=7, preset="tiny")


def test_fused_depth_matches_scene_mesh(scene_dir):
    reader = open_sequence(scene_dir)  # auto-detected as ScanNet
    frames = list(reader)
    assert len(frames) == 12
    depth = np.stack([f.depth_m for f in frames])
    poses = np.stack([f.world_from_cam for f in frames])
    k = (frames[0].depth_intrinsics or frames[0].intrinsics).matrix(torch.float64).numpy()
    gt = read_ply(scene_dir / f"{scene_dir.name}_vh_clean_2.ply")

    lo = gt.vertices.min(0) - 0.2
    grid = VoxelGrid(tuple(lo.tolist()), 0.04,
                     tuple(int(n) for n in np.ceil((gt.vertices.max(0) + 0.2 - lo) / 0.04)))
    vol = integrate(TSDFVolume.empty(grid, 0.12), torch.from_numpy(depth),
                    torch.from_numpy(k).expand(len(frames), 3, 3), torch.from_numpy(poses),
                    max_depth_m=3.0, inplace=True)
    mesh = extract_mesh(vol.tsdf, vol.observed, grid)
    assert mesh.num_faces > 1000

    gt_pts = sample_surface(gt, seed=1)
    seen = visible_points(gt_pts, depth, k, poses, max_depth_m=3.0)
    assert 0.02 < seen.mean() < 1.0
    m = surface_metrics(sample_surface(mesh), gt_pts[seen])
    assert m.fscore >= 0.95, m
