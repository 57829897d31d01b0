"""Ground truth of one scene: keyframes, fragments and their FBVs, full-scene volumes.

Two passes over the sequence, one frame in memory at a time:
1. poses, frame ids and the box of every depth point within `max_depth_m` (plus the
   camera centres): the scene grid covers that box plus a margin, with its corner on
   the world lattice of `snap_voxels` finest voxels, the lattice FBVs are snapped to,
   so every FBV is an integer-offset crop of the scene grid at every level;
2. depth fused into a TSDF at each level (truncation = `trunc_voxels` of that level).

Then, per level:
- generated scenes (scene.json): tsdf from the scene's exact signed distance at the voxel
  centres, `observed` from the fused weights (weight > 0), labels of the nearest surface
  (`scene_labels_at`) for voxels in the truncation band (|sdf| < trunc);
- other scenes: the fused tsdf and `observed`, labels voted from the labelled mesh when
  the scene has one (see `mesh_labels`), else 0.

Memory grows with the scene grid, not with the number of frames (one frame is in memory
at a time, voxels are processed in chunks of `chunk_voxels`): about 28 bytes per finest
voxel at the peak (fused volumes 8 B per voxel per level, the outputs 9 B, temporaries).
Measured for an 8 m x 8 m x 3 m room at 4 cm (a 208 x 248 x 112 grid with margins,
5.8 M voxels, 400 frames): ~160 MB above the ~275 MB of the loaded libraries.
"""

from __future__ import annotations

import math
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eprecon.data.frames import DataError
from eprecon.data.groundtruth.config import GroundTruthConfig
from eprecon.data.groundtruth.mesh_labels import (
    fill_band_labels,
    find_label_files,
    read_vertex_labels,
    vote_voxel_labels,
)
from eprecon.data.groundtruth.result import FragmentGT, LevelGT, SceneGT
from eprecon.data.keyframes import make_fragments, select_keyframes
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.tsdf import TSDFVolume, integrate
from eprecon.geometry.volume import VoxelGrid, fragment_volume

GT_VERSION = 1


@dataclass(frozen=True)
class SequenceScan:
    """What the first pass over a sequence learns.

    Attributes:
        poses: (N, 4, 4) float64 world_from_cam of the readable frames, metres.
        frame_ids: (N,) int64 the frames' numbers in the dataset's naming.
        intrinsics: per frame, of the colour image (what the network sees).
        lo_m, hi_m: (3,) float64 box of the depth points within max depth and the
            camera centres, metres.
        up_axis: the reader's world up axis ("+z" for ScanNet and generated scenes).
        format: the reader's format name.
    """

    poses: np.ndarray
    frame_ids: np.ndarray
    intrinsics: tuple[Intrinsics, ...]
    lo_m: np.ndarray
    hi_m: np.ndarray
    up_axis: str
    format: str


def _open(scene_dir: Path):
    from eprecon.data.readers import open_sequence

    reader = open_sequence(scene_dir, load_labels=False)
    if reader.depth_intrinsics is None:
        raise DataError(scene_dir, f"no depth maps ({reader.format_name} layout): ground "
                                   f"truth is fused from depth")
    return reader


def _checked_frame(frame, scene_dir: Path) -> None:
    if frame.world_from_cam is None:
        raise DataError(frame.source or scene_dir, "frame has no pose")
    if frame.depth_m is None:
        raise DataError(frame.source or scene_dir, "frame has no depth map")


def scan_sequence(scene_dir: Path, config: GroundTruthConfig) -> SequenceScan:
    """Pass 1: poses, frame ids, colour intrinsics and the observed box of a sequence.

    Raises:
        DataError: unreadable layout, frames without pose or depth, no depth at all.
    """
    reader = _open(scene_dir)
    poses, ids, ks = [], [], []
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    s = config.bounds_pixel_stride
    for frame in reader:
        _checked_frame(frame, scene_dir)
        pose = np.asarray(frame.world_from_cam, dtype=np.float64)
        poses.append(pose)
        ids.append(int(frame.extras.get("frame_id", frame.index)))
        ks.append(frame.intrinsics)
        pts = _depth_points(frame.depth_m[::s, ::s], frame.depth_intrinsics, s, pose,
                            config.max_depth_m)
        pts = np.concatenate([pts, pose[None, :3, 3]])
        lo = np.minimum(lo, pts.min(0))
        hi = np.maximum(hi, pts.max(0))
    if not poses:
        raise DataError(scene_dir, "no readable frames")
    return SequenceScan(np.stack(poses), np.asarray(ids, dtype=np.int64), tuple(ks), lo, hi,
                        reader.up_axis, reader.format_name)


def _depth_points(depth: np.ndarray, k: Intrinsics, stride: int, pose: np.ndarray,
                  max_depth_m: float) -> np.ndarray:
    """(M, 3) float64 world points of the valid pixels of a strided (h, w) depth map."""
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0) & (depth <= max_depth_m))
    z = depth[v, u].astype(np.float64)
    x = (u * stride - k.cx) / k.fx * z
    y = (v * stride - k.cy) / k.fy * z
    return np.stack([x, y, z], 1) @ pose[:3, :3].T + pose[:3, 3]


def scene_grid(lo_m: np.ndarray, hi_m: np.ndarray, config: GroundTruthConfig) -> VoxelGrid:
    """The finest scene grid: the box plus the margin, corner and size on the lattice.

    Args:
        lo_m, hi_m: (3,) float64 box, metres.
    Returns:
        A `VoxelGrid` at `voxel_size_m` whose origin is an integer multiple of the lattice
        pitch (`snap_voxels * voxel_size_m`) and whose dims are multiples of `snap_voxels`.
    """
    pitch = config.snap_voxels * config.voxel_size_m
    lo = np.asarray(lo_m, dtype=np.float64) - config.scene_margin_m
    hi = np.asarray(hi_m, dtype=np.float64) + config.scene_margin_m
    # The tolerances keep a box edge that lies on the lattice from gaining a whole step
    # through rounding.
    k_lo = np.floor(lo / pitch + 1e-9).astype(np.int64)
    steps = np.maximum(np.ceil((hi - k_lo * pitch) / pitch - 1e-9).astype(np.int64), 1)
    return VoxelGrid(tuple(float(k * pitch) for k in k_lo), config.voxel_size_m,
                     tuple(int(n * config.snap_voxels) for n in steps))


def level_grids_of(fine: VoxelGrid, config: GroundTruthConfig) -> tuple[VoxelGrid, ...]:
    """The scene grid of every level, coarse first (same corner)."""
    return tuple(fine.coarser(f) for f in config.levels)


def make_fragment_gts(scan: SequenceScan, keyframes: np.ndarray, scene_levels:
                      tuple[VoxelGrid, ...], config: GroundTruthConfig) -> list[FragmentGT]:
    """The fragments of a scan and their FBVs, located in the scene grids."""
    out = []
    z_min = config.fbv_z_min_m if scan.up_axis == "+z" else None
    for index, ids in enumerate(make_fragments(keyframes, config.fragment_size,
                                               config.min_fragment_size)):
        k0 = scan.intrinsics[ids[0]]
        # Frusta only depend on the field of view: intrinsics of other image sizes are
        # rescaled to the first view's.
        ks = [scan.intrinsics[i] if (scan.intrinsics[i].width, scan.intrinsics[i].height)
              == (k0.width, k0.height) else scan.intrinsics[i].resized(k0.width, k0.height)
              for i in ids]
        fbv = fragment_volume(torch.from_numpy(scan.poses[ids]),
                              torch.stack([k.matrix(torch.float64) for k in ks]),
                              (k0.height, k0.width), config.max_depth_m, config.voxel_size_m,
                              config.fbv_dims, config.snap_voxels, z_min)
        offsets = tuple(fbv.coarser(f).offset_in(g) for f, g in zip(config.levels,
                                                                      scene_levels))
        out.append(FragmentGT(index, ids.astype(np.int64), scan.frame_ids[ids], fbv, offsets))
    return out


def fuse_levels(scene_dir: Path, scan: SequenceScan, grids: tuple[VoxelGrid, ...],
                config: GroundTruthConfig) -> list[TSDFVolume]:
    """Pass 2: every frame's depth fused at every level (in place, one frame at a time)."""
    vols = [TSDFVolume.empty(g, config.level_trunc_m(i)) for i, g in enumerate(grids)]
    reader = _open(scene_dir)
    n = 0
    for frame in reader:
        _checked_frame(frame, scene_dir)
        fid = int(frame.extras.get("frame_id", frame.index))
        if n >= len(scan.frame_ids) or fid != scan.frame_ids[n]:
            raise DataError(frame.source or scene_dir, "frames changed between the two "
                                                       "passes over the sequence")
        depth = torch.from_numpy(np.ascontiguousarray(frame.depth_m, dtype=np.float32))
        pose = torch.from_numpy(np.asarray(frame.world_from_cam, dtype=np.float64))
        for vol in vols:
            integrate(vol, depth, frame.depth_intrinsics, pose, config.max_depth_m,
                      chunk_voxels=config.chunk_voxels, inplace=True)
        n += 1
    if n != len(scan.frame_ids):
        raise DataError(scene_dir, "frames changed between the two passes over the sequence")
    return vols


# --------------------------------------------------------------------------- exact SDF


def _centres(grid: VoxelGrid, ijk: tuple[np.ndarray, np.ndarray, np.ndarray],
             x0: int = 0) -> np.ndarray:
    """(N, 3) float64 world centres of voxels (i + x0, j, k)."""
    idx = np.stack([ijk[0] + x0, ijk[1], ijk[2]], axis=1).astype(np.float64)
    return np.asarray(grid.origin_m) + (idx + 0.5) * grid.voxel_size_m


def _slab_rows(grid: VoxelGrid, chunk: int, multiple: int = 1) -> int:
    """x rows per slab: about `chunk` voxels, a multiple of `multiple`, at least one."""
    per_row = grid.dims[1] * grid.dims[2]
    return max(multiple, (chunk // per_row) // multiple * multiple)


def exact_sdf_levels(sdf_fn, grids: tuple[VoxelGrid, ...], truncs: tuple[float, ...],
                     chunk: int) -> list[np.ndarray]:
    """Signed distances at the voxel centres of nested grids, coarse first.

    The coarsest level is evaluated everywhere; a finer voxel only where its parent's
    distance could put it within the truncation band. Elsewhere it holds the bound
    sign(parent) * (|parent| - d), d the largest child-to-parent centre distance: the SDF
    is 1-Lipschitz, so the true value is at least that far from 0, beyond the truncation,
    and the clamped tsdf is exactly +-1 either way (the bound also prunes the next level).

    Args:
        sdf_fn: (N, 3) float64 points -> (N,) float64 signed distance, metres, 1-Lipschitz.
        grids: scene grids, coarse first, each voxel size an integer multiple of the next.
        truncs: truncation of each level, metres.
        chunk: points per `sdf_fn` call.
    Returns:
        One (X, Y, Z) float32 array per level, metres: exact where |value| < trunc.
    """
    out: list[np.ndarray] = []
    for li, grid in enumerate(grids):
        sdf = np.empty(grid.dims, dtype=np.float32)
        if li == 0:
            rows = _slab_rows(grid, chunk)
            for xa in range(0, grid.dims[0], rows):
                xb = min(grid.dims[0], xa + rows)
                ijk = np.nonzero(np.ones((xb - xa, *grid.dims[1:]), dtype=bool))
                sdf[xa:xb][ijk] = _evaluate(sdf_fn, _centres(grid, ijk, xa), chunk)
            out.append(sdf)
            continue
        parent = out[-1]
        r = round(grids[li - 1].voxel_size_m / grid.voxel_size_m)
        reach = math.sqrt(3.0) / 2.0 * (grids[li - 1].voxel_size_m - grid.voxel_size_m)
        reach += 1e-6  # float32 storage of the parent
        rows = _slab_rows(grid, chunk, r)
        for xa in range(0, grid.dims[0], rows):
            xb = min(grid.dims[0], xa + rows)
            p = parent[xa // r: xb // r]
            mag = np.abs(p) - reach
            bound = np.where(p >= 0, 1.0, -1.0).astype(np.float32) * np.maximum(mag, 0)
            need = mag <= truncs[li]
            up = bound.repeat(r, 0).repeat(r, 1).repeat(r, 2)
            ijk = np.nonzero(need.repeat(r, 0).repeat(r, 1).repeat(r, 2))
            if len(ijk[0]):
                up[ijk] = _evaluate(sdf_fn, _centres(grid, ijk, xa), chunk)
            sdf[xa:xb] = up
        out.append(sdf)
    return out


def _evaluate(fn, points: np.ndarray, chunk: int) -> np.ndarray:
    vals = np.empty(len(points), dtype=np.float64)
    for a in range(0, len(points), chunk):
        vals[a:a + chunk] = fn(points[a:a + chunk])
    return vals


def band_labels(labels_fn, grid: VoxelGrid, band: np.ndarray, thing_ids: tuple[int, ...],
                chunk: int) -> tuple[np.ndarray, np.ndarray]:
    """Labels at the centres of band voxels.

    Args:
        labels_fn: (N, 3) float64 points -> (semantic (N,) uint16, instance (N,) int32).
        band: (X, Y, Z) bool voxels to label.
    Returns:
        semantic (X, Y, Z) uint16, instance (X, Y, Z) int32 (0 off the band and for
        classes outside `thing_ids`).
    """
    semantic = np.zeros(grid.dims, dtype=np.uint16)
    instance = np.zeros(grid.dims, dtype=np.int32)
    rows = _slab_rows(grid, chunk)
    things = np.asarray(thing_ids, dtype=np.int64)
    for xa in range(0, grid.dims[0], rows):
        xb = min(grid.dims[0], xa + rows)
        ijk = np.nonzero(band[xa:xb])
        if not len(ijk[0]):
            continue
        pts = _centres(grid, ijk, xa)
        for a in range(0, len(pts), chunk):
            sem, ins = labels_fn(pts[a:a + chunk])
            sel = tuple(c[a:a + chunk] for c in ijk)
            semantic[xa:xb][sel] = sem
            instance[xa:xb][sel] = np.where(np.isin(sem, things), ins, 0)
    return semantic, instance


# --------------------------------------------------------------------------- per scene


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, MiB."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports KiB, macOS bytes.
    return peak / (1 << 20) if sys.platform == "darwin" else peak / 1024.0


def build_scene_gt(scene_dir: str | Path, config: GroundTruthConfig | None = None) -> SceneGT:
    """All ground truth of one scene folder, in memory (see the module docstring).

    Raises:
        DataError: the scene cannot be read (layout, poses, depth, annotation files).
    """
    cfg = config or GroundTruthConfig()
    scene_dir = Path(scene_dir)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    scan = scan_sequence(scene_dir, cfg)
    keyframes = select_keyframes(scan.poses, cfg.min_rotation_deg, cfg.min_translation_m,
                                 cfg.keyframe_rule)
    fine = scene_grid(scan.lo_m, scan.hi_m, cfg)
    grids = level_grids_of(fine, cfg)
    fragments = make_fragment_gts(scan, keyframes, grids, cfg)
    timings["scan"] = time.perf_counter() - t0

    t = time.perf_counter()
    vols = fuse_levels(scene_dir, scan, grids, cfg)
    timings["fuse"] = time.perf_counter() - t
    truncs = tuple(cfg.level_trunc_m(i) for i in range(len(grids)))
    dtype = np.dtype(cfg.tsdf_dtype)
    levels: list[LevelGT] = []
    level_info: list[dict] = []
    t = time.perf_counter()
    if (scene_dir / "scene.json").is_file():
        source = _synthetic_levels(scene_dir, grids, truncs, vols, cfg, dtype, levels,
                                   level_info, timings)
    else:
        source = _fused_levels(scene_dir, grids, vols, cfg, dtype, levels, level_info,
                               timings)
    timings["labels_and_tsdf"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    info = {
        "version": GT_VERSION,
        "scene": scene_dir.name,
        "source": source,
        "reader": {"format": scan.format, "frames": len(scan.poses), "up_axis": scan.up_axis},
        "counts": {"frames": len(scan.poses), "keyframes": len(keyframes),
                   "fragments": len(fragments), "levels": level_info},
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    return SceneGT(scene_dir.name, cfg, tuple(levels), tuple(fragments), keyframes, info)


def _level_info(grid: VoxelGrid, trunc: float, tsdf: np.ndarray, observed: np.ndarray,
                semantic: np.ndarray, instance: np.ndarray) -> dict:
    return {"voxel_size_m": grid.voxel_size_m, "trunc_m": trunc, "dims": list(grid.dims),
            "observed": int(observed.sum()), "band": int((np.abs(tsdf) < 1).sum()),
            "labelled": int((semantic > 0).sum()),
            "instances": len(np.unique(instance[instance > 0]))}


def _synthetic_levels(scene_dir: Path, grids, truncs, vols: list[TSDFVolume],
                      cfg: GroundTruthConfig, dtype, levels: list, level_info: list,
                      timings: dict) -> dict:
    """Exact tsdf and labels per level. Consumes `vols` (freed level by level)."""
    from eprecon.data.synthetic import load_scene, scene_labels_at, scene_sdf

    try:
        scene = load_scene(scene_dir)
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(scene_dir / "scene.json", f"not a generator scene: {err}") from None
    t = time.perf_counter()
    sdfs = exact_sdf_levels(lambda p: scene_sdf(scene, p), grids, truncs, cfg.chunk_voxels)
    timings["exact_sdf"] = time.perf_counter() - t
    for grid, trunc in zip(grids, truncs):
        vol, sdf = vols.pop(0), sdfs.pop(0)
        observed = vol.observed.numpy()
        # How well the fused depth agrees with the exact surface (a check on poses, depth
        # and conventions): sign agreement over observed voxels of the band.
        both = observed & (np.abs(sdf) < trunc)
        agreement = (float(((vol.tsdf.numpy()[both] >= 0) == (sdf[both] >= 0)).mean())
                     if both.any() else None)
        del vol, both
        np.divide(sdf, trunc, out=sdf)
        tsdf = np.clip(sdf, -1.0, 1.0, out=sdf).astype(dtype)
        del sdf
        # The band is taken from the stored values: float16 rounds 0.9999 to 1.
        band = np.abs(tsdf) < 1
        semantic, instance = band_labels(lambda p: scene_labels_at(scene, p), grid, band,
                                         cfg.thing_ids, cfg.chunk_voxels)
        info = _level_info(grid, trunc, tsdf, observed, semantic, instance)
        info["fused_sign_agreement"] = agreement
        levels.append(LevelGT(grid, trunc, tsdf, observed, semantic, instance))
        level_info.append(info)
    return {"kind": "synthetic", "files": ["scene.json"]}


def _fused_levels(scene_dir: Path, grids, vols: list[TSDFVolume], cfg: GroundTruthConfig,
                  dtype, levels: list, level_info: list, timings: dict) -> dict:
    """Fused tsdf and mesh labels per level. Consumes `vols`."""
    files = find_label_files(scene_dir)
    vertex_labels = None
    if files.labels_ply is not None:
        t = time.perf_counter()
        vertex_labels = read_vertex_labels(files, cfg.thing_ids)
        timings["read_mesh_labels"] = time.perf_counter() - t
    for grid in grids:
        vol = vols.pop(0)  # freed level by level
        observed = vol.observed.numpy()
        out_tsdf = vol.tsdf.numpy().astype(dtype)
        # From the stored values (float16 rounds 0.9999 to 1); unobserved voxels hold +1.
        band = observed & (np.abs(out_tsdf) < 1)
        if vertex_labels is None:
            semantic = np.zeros(grid.dims, np.uint16)
            instance = np.zeros(grid.dims, np.int32)
        else:
            lin, sem, ins = vote_voxel_labels(*vertex_labels, grid)
            semantic, instance = fill_band_labels(band, lin, sem, ins, cfg.chunk_voxels)
        levels.append(LevelGT(grid, vol.trunc_m, out_tsdf, observed, semantic, instance))
        level_info.append(_level_info(grid, vol.trunc_m, out_tsdf, observed, semantic,
                                      instance))
    if vertex_labels is None:
        return {"kind": "fused", "labels": None}
    return {"kind": "fused", "labels": files.to_dict()}
