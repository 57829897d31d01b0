"""The streaming SfM's per-frame state, and its uses of pycolmap: the two-view check of
its links, the incremental mapper, and the logging switch."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.stages.sfm.config import SfmConfig


@dataclass
class FrameFeatures:
    """One frame's features and its state in the map (internal SfM world, COLMAP pixels).

    Attributes:
        keypoints: (N, 2) float64 pixel positions, COLMAP convention (image corner at 0).
        unit: (N, 128) float32 unit-length descriptors (dropped once out of match range).
        point_ids: (N,) int64 map point of each keypoint, -1 for none.
        cam_from_world: (4, 4) float64 in the SfM world, None until registered.
        track_ids: (N,) int64 corner track of each keypoint (tracked features), else None.
    """

    index: int
    image_id: int
    keypoints: np.ndarray
    unit: torch.Tensor | None
    point_ids: np.ndarray
    cam_from_world: np.ndarray | None = None
    matches: dict[int, np.ndarray] = field(default_factory=dict)  # j -> (M, 2) [kj, ki]
    track_ids: np.ndarray | None = None


@contextlib.contextmanager
def quiet_colmap(quiet: bool = True) -> Iterator[None]:
    """Silence pycolmap's INFO logging (hundreds of lines per mapping) for a while
    (`quiet`; else let it through)."""
    if not quiet:
        yield
        return
    # pycolmap is slow to import and only SfM needs it.
    import pycolmap

    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def two_view_inliers(camera, a: FrameFeatures, b: FrameFeatures, m: np.ndarray,
                     seed: int = 0):
    """pycolmap's two-view check of matches (M, 2) int64 [keypoint of a, of b]: the
    geometry (pycolmap.TwoViewGeometry, its `inlier_matches` rows of `m`), or None when
    fewer than 15 inliers. Touches no database, so checks may run on several threads
    (pycolmap releases the GIL; each call's RANSAC is seeded, so the answer does not
    depend on the thread)."""
    import pycolmap

    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = seed
    geom = pycolmap.estimate_calibrated_two_view_geometry(
        camera, a.keypoints[m[:, 0]], camera, b.keypoints[m[:, 1]],
        np.stack([np.arange(len(m)), np.arange(len(m))], 1).astype(np.uint32), opts)
    inl = np.asarray(geom.inlier_matches, dtype=np.int64).reshape(-1, 2)
    if len(inl) < 15:
        return None
    geom.inlier_matches = m[inl[:, 0]].astype(np.uint32)
    return geom


def check_links(db, camera, links: list[tuple[FrameFeatures, FrameFeatures, np.ndarray]],
                seed: int = 0, pool=None, workers: int = 1) -> list[np.ndarray | None]:
    """`two_view_inliers` of links (a, b, matches (M, 2) int64), the checked ones written
    to the database (pycolmap.Database) in order; each link's verified matches ((K, 2)
    int64) or None.

    With a `pool` (a ThreadPoolExecutor of `workers` - 1 threads) it takes the first
    links and this thread the rest, the last one last, so that this thread's random
    generator has last served a check, as when every check ran here (with the pool's
    checks elsewhere, its draws after them differed more: a generated walk's ATE moved
    from 6.75 to 16.3 cm, against 6.56-6.67 this way; docs/findings.md).
    """
    split = len(links) * (workers - 1) // workers if pool is not None and len(links) > 1 \
        else 0
    rest = [pool.submit(two_view_inliers, camera, *link, seed) for link in links[:split]]
    mine = [two_view_inliers(camera, *link, seed) for link in links[split:]]
    geoms = [f.result() for f in rest] + mine
    return [None if g is None else write_link(db, a, b, m, g)
            for (a, b, m), g in zip(links, geoms, strict=True)]


def write_link(db, a: FrameFeatures, b: FrameFeatures, m: np.ndarray, geom) -> np.ndarray:
    """Write a checked link (`two_view_inliers`' geometry) to the database
    (pycolmap.Database); the verified matches, (K, 2) int64."""
    db.write_matches(a.image_id, b.image_id, m.astype(np.uint32))
    db.write_two_view_geometry(a.image_id, b.image_id, geom)
    return np.asarray(geom.inlier_matches, dtype=np.int64).reshape(-1, 2)


def incremental_map(db_path: Path, work_dir: Path, indices: list[int], *, refine_focal: bool,
                    config: SfmConfig):
    """pycolmap's incremental mapper on the frames `indices` of the database (images
    named by their index); the largest model (pycolmap.Reconstruction), or None."""
    import pycolmap as pc

    opts = pc.IncrementalPipelineOptions(
        ba_refine_focal_length=refine_focal, ba_refine_principal_point=False,
        ba_refine_extra_params=False, num_threads=config.num_threads,
        extract_colors=False, random_seed=config.seed, multiple_models=True,
        min_model_size=3)
    # Registration inside the mapper refines the focal length unless told not to.
    opts.mapper.abs_pose_refine_focal_length = refine_focal
    opts.mapper.abs_pose_refine_extra_params = False
    opts.mapper.init_min_tri_angle = 4.0
    opts.mapper.init_min_num_inliers = 50
    if config.fast_mapping:
        # Fewer, shorter bundle adjustments: the window is small and re-mapped often.
        opts.ba_global_frames_ratio = 1.4
        opts.ba_global_points_ratio = 1.4
        opts.ba_global_max_num_iterations = 30
        opts.ba_global_max_refinements = 2
        opts.ba_local_max_num_iterations = 15
        opts.ba_local_max_refinements = 1
    opts.image_names = [f"{i:08d}" for i in indices]
    out = Path(work_dir) / "mapper"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    models = pc.incremental_mapping(db_path, work_dir, out, opts)
    if not models:
        return None
    return max(models.values(), key=lambda r: r.num_reg_images())


def load_model(rec, feats: dict[int, FrameFeatures], frames: list[int],
               drop_missing: bool = False) -> tuple[np.ndarray, dict[int, np.ndarray]]:
    """Make a model (pycolmap.Reconstruction, in the running SfM world) the map: the
    poses of its frames among `frames` and their keypoints' links to its points; every
    other frame of `feats` loses its links, and with `drop_missing` the frames of
    `frames` the model lacks lose their pose too (`feats` is changed in place).

    Returns:
        ((P, 3) float64 the model's points, indexed by the new point ids; frame ->
        (4, 4) cam_from_world of the model's frames).
    """
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    ids = {pid: k for k, pid in enumerate(rec.point3D_ids())}
    xyz = np.zeros((len(ids), 3))
    for pid, k in ids.items():
        xyz[k] = rec.point3D(pid).xyz
    for f in feats.values():
        f.point_ids[:] = -1
    poses = {}
    for i in frames:
        im = by_name.get(f"{i:08d}")
        if im is None:
            if drop_missing:
                feats[i].cam_from_world = None
            continue
        f = feats[i]
        cfw = np.eye(4)
        cfw[:3] = np.asarray(im.cam_from_world().matrix())
        f.cam_from_world = cfw
        poses[i] = cfw
        for k, p2 in enumerate(im.points2D):
            if p2.has_point3D():
                f.point_ids[k] = ids[p2.point3D_id]
    return xyz, poses
