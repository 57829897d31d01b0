"""Surface metrics between two meshes: accuracy, completeness, precision, recall, F-score.

The protocol follows Atlas / NeuralRecon (which EPRecon reports): both surfaces are turned
into points 2 cm apart, accuracy is the mean distance from predicted points to the
ground truth, completeness the mean distance from ground-truth points to the prediction,
and precision / recall are the fractions of each within a threshold (5 cm). Atlas uses
mesh vertices; we sample the surfaces instead, because vertex density depends on how a
mesh was made (a generated scene's large flat faces have few vertices) and the metric
should not. Trimming both meshes to what the cameras saw belongs to the caller.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from eprecon.geometry.camera import project_points
from eprecon.geometry.mesh import Mesh


@dataclass(frozen=True)
class SurfaceMetrics:
    """Acc / Comp in centimetres; precision, recall and F-score as fractions in [0, 1]."""

    acc_cm: float
    comp_cm: float
    precision: float
    recall: float
    fscore: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def sample_surface(mesh: Mesh, spacing_m: float = 0.02, oversample: float = 4.0,
                   seed: int = 0) -> np.ndarray:
    """Points spread over a mesh's faces, then thinned to one per `spacing_m` voxel.

    Args:
        mesh: a triangle mesh in metres.
        spacing_m: the down-sampling voxel, metres.
        oversample: points drawn per spacing^2 of area before thinning.
        seed: for the sample positions (metrics are reproducible).
    Returns:
        (N, 3) float64 points, metres; empty for a mesh without faces.
    """
    if spacing_m <= 0:
        raise ValueError(f"spacing_m must be positive, got {spacing_m}")
    if mesh.num_faces == 0:
        return np.zeros((0, 3))
    tri = mesh.vertices.astype(np.float64)[mesh.faces]  # (F, 3, 3)
    area = mesh.face_areas().astype(np.float64)
    rng = np.random.default_rng(seed)
    # Each face gets its expected count, rounded stochastically, so that small faces are
    # represented in proportion and the total does not depend on face count.
    expected = area * oversample / spacing_m**2
    counts = np.floor(expected + rng.random(area.shape[0])).astype(np.int64)
    face = np.repeat(np.arange(area.shape[0]), counts)
    r1 = np.sqrt(rng.random(face.shape[0]))
    r2 = rng.random(face.shape[0])
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    pts = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
    # Vertices too, so that tiny or degenerate-area parts are never missed entirely.
    pts = np.concatenate([pts, mesh.vertices.astype(np.float64)[np.unique(mesh.faces)]])
    return voxel_downsample(pts, spacing_m)


def voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """One point per occupied voxel: the mean of the points in it.

    Args:
        points: (N, 3) float, metres.
        voxel_m: voxel edge, metres.
    Returns:
        (M, 3) float64, M <= N, ordered by voxel.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {points.shape}")
    if points.shape[0] == 0:
        return np.zeros((0, 3))
    keys = np.floor(points / voxel_m).astype(np.int64)
    # One int64 per voxel, mixed-radix over the keys' box: it sorts like the rows do
    # (lexicographically), so the output order is that of np.unique(keys, axis=0), which
    # is several times slower on the 10^6 points of a room sampled at 2 cm.
    rel = keys - keys.min(axis=0)
    ext = rel.max(axis=0) + 1
    if float(np.prod(ext.astype(np.float64))) < 2.0**62:
        linear = (rel[:, 0] * ext[1] + rel[:, 1]) * ext[2] + rel[:, 2]
        _, inverse, counts = np.unique(linear, return_inverse=True, return_counts=True)
    else:
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True,
                                       return_counts=True)
    inverse = inverse.reshape(-1)
    pts = points.astype(np.float64)
    sums = np.stack([np.bincount(inverse, weights=pts[:, a], minlength=counts.shape[0])
                     for a in range(3)], axis=1)
    return sums / counts[:, None]


def surface_metrics(pred_points: np.ndarray, gt_points: np.ndarray,
                    threshold_m: float = 0.05) -> SurfaceMetrics:
    """Acc, Comp, precision, recall and F-score between two point sets.

    Args:
        pred_points: (N, 3) float, metres, points of the predicted surface.
        gt_points: (M, 3) float, metres, points of the ground-truth surface.
        threshold_m: distance under which a point counts as matched.
    Returns:
        `SurfaceMetrics`. An empty prediction has precision 0, recall 0 and infinite Acc
        and Comp (nothing was reconstructed); an empty ground truth raises ValueError.
    """
    if gt_points.shape[0] == 0:
        raise ValueError("the ground-truth surface is empty")
    if pred_points.shape[0] == 0:
        return SurfaceMetrics(float("inf"), float("inf"), 0.0, 0.0, 0.0)
    d_pred, _ = cKDTree(gt_points).query(pred_points, workers=-1)
    d_gt, _ = cKDTree(pred_points).query(gt_points, workers=-1)
    precision = float((d_pred < threshold_m).mean())
    recall = float((d_gt < threshold_m).mean())
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return SurfaceMetrics(float(d_pred.mean() * 100), float(d_gt.mean() * 100), precision,
                          recall, float(f))


def mesh_metrics(pred: Mesh, gt: Mesh, threshold_m: float = 0.05, spacing_m: float = 0.02,
                 seed: int = 0) -> SurfaceMetrics:
    """`surface_metrics` of two meshes sampled by `sample_surface`."""
    return surface_metrics(sample_surface(pred, spacing_m, seed=seed),
                           sample_surface(gt, spacing_m, seed=seed), threshold_m)


def visible_points(
    points_world: np.ndarray,
    depths_m: np.ndarray,
    intrinsics: np.ndarray,
    world_from_cam: np.ndarray,
    max_depth_m: float = 3.0,
    tolerance_m: float = 0.05,
    chunk: int = 1 << 20,
) -> np.ndarray:
    """Which surface points some camera saw: the visibility test of the Atlas protocol.

    A point counts as seen when, in at least one view, it projects inside the image, lies
    within `max_depth_m`, and the view's depth at that pixel is within `tolerance_m` of the
    point's own depth (so points behind what the camera saw are not). With ground-truth
    depth this trims a mesh to what was scanned; with depth rendered from a predicted
    mesh it is the same test as re-fusing the rendered depth.

    Args:
        points_world: (N, 3) float, metres.
        depths_m: (V, H, W) float depth maps, metres, 0 = none.
        intrinsics: (V, 3, 3) or (3, 3) camera matrices of the depth maps.
        world_from_cam: (V, 4, 4) poses.
    Returns:
        (N,) bool.
    """


    pts = torch.as_tensor(np.asarray(points_world, dtype=np.float64))
    depth = torch.as_tensor(np.asarray(depths_m, dtype=np.float32))
    if depth.dim() != 3:
        raise ValueError(f"depths_m must be (V, H, W), got {tuple(depth.shape)}")
    v_count, height, width = depth.shape
    k = torch.as_tensor(np.asarray(intrinsics, dtype=np.float64))
    if k.dim() == 2:
        k = k.expand(v_count, 3, 3)
    poses = torch.as_tensor(np.asarray(world_from_cam, dtype=np.float64))
    seen = torch.zeros(pts.shape[0], dtype=torch.bool)
    for v in range(v_count):
        flat = depth[v].reshape(-1)
        for start in range(0, pts.shape[0], chunk):
            p = pts[start:start + chunk]
            proj = project_points(p, poses[v], k[v], (height, width))
            ok = proj.valid[0] & (proj.depth[0] <= max_depth_m)
            uv = torch.round(proj.uv[0]).long()
            u = uv[:, 0].clamp(0, width - 1)
            r = uv[:, 1].clamp(0, height - 1)
            d = flat[r * width + u].double()
            ok &= (d > 0) & ((d - proj.depth[0]).abs() <= tolerance_m)
            seen[start:start + chunk] |= ok
    return seen.numpy()
