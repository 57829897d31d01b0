"""Pose: every frame gets a metric, +z-up camera-to-world pose (or None when it has none).

    make_pose_stage(capture, poses=None, scale=None, camera_height_m=1.5, recorder=None)

Given poses (`GivenPoseStage`): the dataset's own, or a pose file (`load_poses`):
- a text file with one camera-to-world 4x4 per line (16 numbers, row-major): line k
  (counting non-empty, non-comment lines) is the pose of source frame k;
- a folder of ScanNet-style pose files (`{k}.txt` or `frame-{k}.pose.txt`: frame k);
- a Redwood / Open3D `.log` (block k: frame k);
- a TUM trajectory (`timestamp tx ty tz qx qy qz qw`; interpolated at each frame's time);
- a COLMAP model folder (images in natural name order: frame k);
- a dataset folder in any supported layout (its reader's poses in order: frame k).
"Source frame k" is a video's frame number or a dataset's own frame number
(`FrameMsg.source_id`). Indexed formats must hold exactly as many poses as the source
lists frames; a non-rigid matrix is a `DataError` naming file and line; a non-finite one
(ScanNet's -inf) leaves its frame without a pose. The world is turned so that the
source's known up axis is +z and scaled by `--scale` when given.

No poses (`SfmPoseStage`): pycolmap incremental structure from motion, streaming:
1. features (SIFT) of each frame, matched to a few earlier frames (mutual nearest
   neighbours + ratio test, then pycolmap's two-view verification) and stored in a
   COLMAP database in a work folder;
2. bootstrap: once `bootstrap_frames` (12) frames are in, pycolmap's incremental mapper
   builds a first map from them (retried as frames arrive);
3. register: each new frame's pose from 2D-3D matches against the map
   (`estimate_and_refine_absolute_pose`), then new points are triangulated against
   earlier frames, so the map grows with the camera;
4. settle: when `align_frames` (24) frames are registered, all of them are re-mapped
   with bundle adjustment (and the focal length, when the intrinsics were a guess), and
   the world is fixed (below); only then do the first frames go out;
5. refine: every `refine_every` registered frames, when registrations get thin, or
   after a run of failures, the mapper re-maps the last `refine_window` frames and the
   new map is aligned (Sim(3), on the most recent shared camera centres) onto the
   running one.
Monocular SfM has neither scale nor gravity. Gravity (`fit_floor`): the direction the
cameras' x axes are perpendicular to (little roll), walls are parallel to and floors
and tables are perpendicular to (planes found by sequential RANSAC). The floor is the
lowest horizontal plane with nothing under it, else the lowest map points. +z becomes
up, z = 0 the floor, and the scale puts the cameras' median height at
`camera_height_m` (1.5 m), unless `scale` (metres per SfM unit) is given. That
similarity is fixed for the rest of the run, so poses already sent downstream stay
consistent. `summary()` records which of these was used.

Poses are emitted once and never revised (later stages have already used them);
refinement only improves the poses of frames still to come. Cost on 2 CPU cores: about
0.2-0.4 s per 640x480 frame plus a few seconds per refinement; the work database grows
by ~0.3 MB per frame (features), in a temporary folder removed by `close()`.
"""

from __future__ import annotations

import contextlib
import logging
import re
import shutil
import tempfile
import weakref
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from eprecon.data.frames import DataError
from eprecon.data.readers import (
    camera_up_estimate,
    detect_format,
    interpolate_poses,
    open_sequence,
    parse_log,
    parse_tum_trajectory,
    z_up_from_axis,
    z_up_rotation,
)
from eprecon.data.readers.colmap import find_colmap_model
from eprecon.data.readers.common import (
    natural_key,
    numbered_files,
    read_numbers,
    validated_pose,
)
from eprecon.data.readers.scannet import read_scannet_pose
from eprecon.geometry.camera import Intrinsics
from pipeline.graph import Stage
from pipeline.messages import FrameMsg
from pipeline.record.tee import Recorder

log = logging.getLogger(__name__)

_POSE_FILE_NAME = r"^(?:frame-)?(?P<n>\d+)(?:\.pose)?\.txt$"


# --------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class PoseSummary:
    """How the run got its poses.

    Attributes:
        method: "dataset", "file" or "sfm".
        source: the pose file, the dataset, or "pycolmap".
        frames: frames seen; posed: frames emitted with a pose.
        unposed: reason -> frames emitted without one.
        scale: metres per unit of the poses' source (1 for metric data).
        scale_from: where `scale` came from ("metric source", "--scale",
            "camera height 1.5 m above the floor plane", ...).
        up_from: how +z was made up ("source up axis +y", "floor plane", "unknown", ...).
        notes: anything else worth knowing.
    """

    method: str
    source: str
    frames: int
    posed: int
    unposed: dict[str, int]
    scale: float
    scale_from: str
    up_from: str
    notes: tuple[str, ...] = ()

    def as_dict(self) -> dict[str, str]:
        return {"method": self.method, "source": self.source, "frames": str(self.frames),
                "posed": str(self.posed),
                "unposed": ", ".join(f"{n} {r}" for r, n in sorted(self.unposed.items()))
                or "0", "scale": f"{self.scale:.6g}", "scale_from": self.scale_from,
                "up_from": self.up_from, "notes": "; ".join(self.notes)}

    def __str__(self) -> str:
        return (f"poses from {self.method} ({self.source}): {self.posed}/{self.frames} "
                f"frames posed; scale {self.scale:.4g} ({self.scale_from}); up: "
                f"{self.up_from}" + "".join(f"; {n}" for n in self.notes))


# --------------------------------------------------------------------------- pose files


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """External camera-to-world poses, by source frame number or by time.

    Attributes:
        source: the file or folder.
        format: "matrix-lines", "scannet-folder", "redwood-log", "tum", "colmap" or
            "dataset:<format>".
        poses: (M, 4, 4) float64 by source frame number (None for "tum").
        ok: (M,) bool, frame k has a pose.
        stamps, positions, quats: the TUM trajectory (seconds, metres, xyzw), else None.
        up_axis: the poses' world up axis when the source says ("unknown" otherwise).
        metric: whether the poses are in metres.
    """

    source: str
    format: str
    poses: np.ndarray | None = None
    ok: np.ndarray | None = None
    stamps: np.ndarray | None = None
    positions: np.ndarray | None = None
    quats: np.ndarray | None = None
    up_axis: str = "unknown"
    metric: bool = True
    tolerance_s: float = 0.02

    def __len__(self) -> int:
        return 0 if self.poses is None else len(self.poses)

    def pose_for(self, source_id: int, timestamp_s: float) -> np.ndarray | None:
        """(4, 4) float64 pose of a frame, or None when the track has none for it."""
        if self.format == "tum":
            assert self.stamps is not None
            out, ok = interpolate_poses(self.stamps, self.positions, self.quats,
                                        np.array([float(timestamp_s)]), self.tolerance_s)
            return out[0] if bool(ok[0]) else None
        assert self.poses is not None and self.ok is not None
        if not 0 <= source_id < len(self.poses) or not self.ok[source_id]:
            return None
        return self.poses[source_id].copy()


def parse_matrix_lines(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """One camera-to-world 4x4 per line: 16 numbers, row-major.

    Returns:
        poses: (M, 4, 4) float64 (identity where not ok); ok: (M,) bool (False for a line
        with non-finite values, e.g. an untracked frame written as -inf).
    Raises:
        DataError: a line without 16 numbers, or a finite matrix that is not rigid,
            naming the line.
    """
    path = Path(path)
    rows = read_numbers(path)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    ok = np.zeros(len(rows), dtype=bool)
    for i, (line, values) in enumerate(rows):
        if len(values) != 16:
            raise DataError(path, f"expected 16 numbers (a row-major 4x4 camera-to-world "
                                  f"pose), got {len(values)}", line=line)
        m = np.array(values, dtype=np.float64).reshape(4, 4)
        if not np.isfinite(m).all():
            continue
        poses[i] = validated_pose(m, path, line)
        ok[i] = True
    return poses, ok


def _first_row_length(path: Path) -> int:
    rows = read_numbers(path)
    if not rows:
        raise DataError(path, "holds no poses")
    return len(rows[0][1])


def load_poses(path: str | Path, frame_count: int | None = None, *,
               tolerance_s: float = 0.02) -> PoseTrack:
    """Read a pose file or folder in any supported format (see the module docstring).

    Args:
        path: the file or folder.
        frame_count: frames the source lists (before stride and skips); indexed formats
            must hold exactly this many poses. None skips the check.
        tolerance_s: TUM: how far a trajectory stamp may be from a frame's time.
    Raises:
        DataError: a missing path, an unknown layout, bad lines, or a count mismatch.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(path, "pose file is missing")
    up_axis = "unknown"
    metric = True
    if path.is_dir():
        model = find_colmap_model(path)
        if model is not None:
            fmt, poses, ok = "colmap", *_colmap_poses(path)
            metric = False
        else:
            files = numbered_files(path, re.compile(_POSE_FILE_NAME))
            if files:
                fmt = "scannet-folder"
                n = max(files) + 1
                poses, ok = np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, dtype=bool)
                for k, p in files.items():
                    m = read_scannet_pose(p)
                    if m is not None:
                        poses[k], ok[k] = m, True
                if len(files) != n:
                    missing = sorted(set(range(n)) - set(files))[:3]
                    raise DataError(path, f"pose files are not numbered 0..{n - 1}: "
                                          f"missing {missing}")
            else:
                reader_fmt = detect_format(path)
                reader = open_sequence(path, format=reader_fmt, load_depth=False,
                                       load_labels=False)
                p = reader.poses
                if p is None:
                    raise DataError(path, f"this {reader_fmt} dataset has no poses")
                fmt, poses, ok = f"dataset:{reader_fmt}", p, np.ones(len(p), dtype=bool)
                up_axis, metric = reader.up_axis, reader.metric_scale
    elif path.suffix.lower() == ".log":
        fmt = "redwood-log"
        ids, matrices = parse_log(path)
        n = int(ids.max()) + 1 if len(ids) else 0
        poses, ok = np.tile(np.eye(4), (n, 1, 1)), np.zeros(n, dtype=bool)
        poses[ids], ok[ids] = matrices, True
        if len(set(ids.tolist())) != len(ids):
            raise DataError(path, "a frame id is used by two blocks")
    else:
        width = _first_row_length(path)
        if width == 8:
            stamps, positions, quats = parse_tum_trajectory(path)
            return PoseTrack(str(path), "tum", stamps=stamps, positions=positions,
                             quats=quats, tolerance_s=tolerance_s)
        if width != 16:
            raise DataError(path, f"cannot tell the pose format: the first line has {width} "
                                  f"numbers; expected 16 (one row-major 4x4 per line) or 8 "
                                  f"(TUM: timestamp tx ty tz qx qy qz qw)")
        fmt = "matrix-lines"
        poses, ok = parse_matrix_lines(path)
    if frame_count is not None and len(poses) != frame_count:
        raise DataError(path, f"{len(poses)} poses but the input has {frame_count} frames")
    return PoseTrack(str(path), fmt, poses=poses, ok=ok, up_axis=up_axis, metric=metric,
                     tolerance_s=tolerance_s)


def _colmap_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import pycolmap

    model = find_colmap_model(path)
    try:
        rec = pycolmap.Reconstruction(str(model))
    except Exception as err:  # pycolmap raises bare RuntimeErrors / ValueErrors
        raise DataError(model, f"pycolmap cannot read the model: {err}") from err
    images = sorted(rec.images.values(), key=lambda im: natural_key(im.name))
    poses = np.tile(np.eye(4), (len(images), 1, 1))
    ok = np.zeros(len(images), dtype=bool)
    for i, im in enumerate(images):
        if im.has_pose:
            poses[i] = _invert(_to4x4(np.asarray(im.cam_from_world().matrix())))
            ok[i] = True
    return poses, ok


# --------------------------------------------------------------------------- geometry


def _to4x4(m34: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3] = m34
    return out


def _invert(pose: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform."""
    out = np.eye(4)
    r = pose[:3, :3]
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ pose[:3, 3]
    return out


def align_sim3(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity dst ~ s R src + t (Umeyama).

    Args:
        src, dst: (N, 3) float corresponding points, N >= 3, not collinear.
    Returns:
        s (float), R (3, 3) float64 rotation, t (3,) float64.
    """
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    ma, mb = a.mean(0), b.mean(0)
    da, db = a - ma, b - mb
    cov = db.T @ da / len(a)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    r = u @ sign @ vt
    var = (da ** 2).sum() / len(a)
    s = float(np.trace(np.diag(d) @ sign) / var) if var > 0 else 1.0
    return s, r, mb - s * r @ ma


def trajectory_error(estimated: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Absolute trajectory error after Sim(3) alignment, and the scale and up errors.

    Args:
        estimated, truth: (N, 4, 4) camera-to-world poses of the same frames.
    Returns:
        ate_rmse_m: RMS camera-centre error after aligning `estimated` onto `truth` with
            the best similarity; scale_error: |s - 1| of that similarity (0 when the
            estimate is metric); up_error_deg: angle between the estimate's +z mapped by
            the rotation that best aligns the camera orientations and truth's +z;
            ate_se3_rmse_m: RMS error after the best rigid alignment (scale kept, so
            metric errors count).
    """
    e = np.asarray(estimated)[:, :3, 3]
    g = np.asarray(truth)[:, :3, 3]
    s, r, t = align_sim3(e, g)
    aligned = (s * (r @ e.T)).T + t
    ate = float(np.sqrt(((aligned - g) ** 2).sum(1).mean()))
    # Best rigid alignment: Umeyama without scale.
    ma, mb = e.mean(0), g.mean(0)
    u, _, vt = np.linalg.svd((g - mb).T @ (e - ma))
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    r2 = u @ sign @ vt
    rigid = (r2 @ (e - ma).T).T + mb
    # Gravity error from the orientations (the chordal mean rotation truth <- estimate):
    # camera centres alone leave the roll about a straight path undetermined.
    m = sum(gp[:3, :3] @ ep[:3, :3].T for ep, gp in zip(estimated, truth))
    u2, _, vt2 = np.linalg.svd(m)
    r_rot = u2 @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u2 @ vt2))]) @ vt2
    up = r_rot @ np.array([0.0, 0.0, 1.0])
    return {"ate_rmse_m": ate, "scale_error": abs(s - 1.0),
            "ate_se3_rmse_m": float(np.sqrt(((rigid - g) ** 2).sum(1).mean())),
            "up_error_deg": float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0))))}


# --------------------------------------------------------------------------- given poses


class GivenPoseStage(Stage):
    """Poses from the frames themselves (the dataset's) or from a `PoseTrack`.

    Args:
        track: external poses; None uses each frame's own `world_from_cam`.
        up_from_world: (4, 4) rotation applied to every pose (the source's up -> +z).
        scale: metres per pose unit (applied to translations); None: 1.
        z_up: whether the output world has +z up (the source's up axis is known).
        method, source, up_from, scale_from: what the summary says.
        recorder: logs every frame (image, camera, pose), and the summary ("pose") at
            end of stream.
    """

    name = "pose"

    def __init__(self, track: PoseTrack | None = None, *, up_from_world: np.ndarray | None = None,
                 scale: float | None = None, z_up: bool = False, method: str = "dataset",
                 source: str = "",
                 up_from: str = "unknown", scale_from: str = "metric source",
                 recorder: Recorder | None = None) -> None:
        if scale is not None and not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be positive, got {scale}")
        self.track = track
        self.up_from_world = np.eye(4) if up_from_world is None else np.asarray(up_from_world)
        self.scale = 1.0 if scale is None else float(scale)
        self.recorder = recorder
        self.z_up = z_up
        self._meta = (method, source, up_from, scale_from)
        self._frames = 0
        self._posed = 0
        self._unposed: Counter = Counter()

    def process(self, msg: FrameMsg) -> list[FrameMsg]:
        self._frames += 1
        if self.track is not None:
            pose = self.track.pose_for(msg.source_id, msg.timestamp_s)
            reason = "no pose in the pose file"
        else:
            pose = msg.world_from_cam
            reason = "no pose in the dataset"
        if pose is not None:
            pose = np.array(pose, dtype=np.float64)
            pose[:3, 3] *= self.scale
            pose = self.up_from_world @ pose
            self._posed += 1
        else:
            self._unposed[reason] += 1
        out = msg.with_pose(pose)
        if self.recorder is not None:
            self.recorder.log_frame(out)
        return [out]

    def finish(self) -> list[FrameMsg]:
        if self.recorder is not None:
            self.recorder.log_summary("pose", self.summary().as_dict())
        return []

    def summary(self) -> PoseSummary:
        method, source, up_from, scale_from = self._meta
        return PoseSummary(method, source, self._frames, self._posed, dict(self._unposed),
                           self.scale, scale_from, up_from)


# --------------------------------------------------------------------------- SfM


@dataclass(frozen=True)
class SfmConfig:
    """Incremental structure from motion.

    Attributes:
        bootstrap_frames: frames gathered before the first map is tried.
        bootstrap_retry_every: frames between further tries while there is no map.
        max_bootstrap_frames: frames held while there is no map; beyond, the oldest go
            out without a pose (the map then starts later in the video).
        min_bootstrap_registered: frames a first map must hold.
        align_frames: registered frames the map holds before gravity, floor and scale
            are fixed (frames are held until then: a bigger map, a better floor).
        refine_every: registered frames between refinements.
        refine_window: frames re-mapped by a refinement (the most recent).
        relocalize_after: failed registrations in a row that trigger a refinement.
        match_offsets: earlier frames (by distance) each frame is matched against.
        max_features: SIFT features per frame; peak_threshold: SIFT's (lower finds more
            on weak texture); max_image_size: longer side features are computed at;
            upsample: detect on a 2x upsampled first octave too (finer, 4x slower);
            upsample_bootstrap: do so for the frames of the first map only.
        fast_mapping: fewer and shorter bundle adjustments in the mapper.
        min_inliers: 2D-3D inliers for a registration.
        max_error_px: RANSAC threshold of registration, pixels.
        max_reproj_px: triangulated points must reproject this well in both views.
        min_tri_angle_deg: triangulation angle of a new point.
        thin_inliers: a registration with fewer inliers means the map is thinning out
            ahead of the camera: refine early (at least 5 frames after the last).
        floor_inlier_frac: plane distance threshold, as a fraction of the median
            camera-to-point distance.
        num_threads: pycolmap threads; seed: its random seed.
    """

    bootstrap_frames: int = 12
    bootstrap_retry_every: int = 4
    max_bootstrap_frames: int = 48
    min_bootstrap_registered: int = 5
    align_frames: int = 24
    refine_every: int = 30
    refine_window: int = 60
    relocalize_after: int = 8
    match_offsets: tuple[int, ...] = (1, 2, 3, 4, 6, 9)
    max_features: int = 2048
    peak_threshold: float = 0.002
    max_image_size: int = 1024
    upsample: bool = False
    upsample_bootstrap: bool = False
    fast_mapping: bool = True
    min_inliers: int = 25
    max_error_px: float = 4.0
    max_reproj_px: float = 3.0
    min_tri_angle_deg: float = 1.5
    thin_inliers: int = 120
    floor_inlier_frac: float = 0.015
    num_threads: int = 2
    seed: int = 0


@dataclass
class _Features:
    """One frame's features and its state in the map (internal SfM world, COLMAP pixels).

    Attributes:
        keypoints: (N, 2) float64 pixel positions, COLMAP convention (image corner at 0).
        unit: (N, 128) float32 unit-length descriptors (dropped once out of match range).
        point_ids: (N,) int64 map point of each keypoint, -1 for none.
        cam_from_world: (4, 4) float64 in the SfM world, None until registered.
    """

    index: int
    image_id: int
    keypoints: np.ndarray
    unit: torch.Tensor | None
    point_ids: np.ndarray
    cam_from_world: np.ndarray | None = None
    matches: dict[int, np.ndarray] = field(default_factory=dict)  # j -> (M, 2) [kj, ki]


@contextlib.contextmanager
def _quiet_colmap() -> Iterator[None]:
    """Silence pycolmap's INFO logging (hundreds of lines per mapping) for a while."""
    import pycolmap

    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before


def _mutual_matches(a: torch.Tensor, b: torch.Tensor, ratio: float = 0.8) -> np.ndarray:
    """(M, 2) int64 [i in a, j in b] of mutual nearest neighbours passing the ratio test.

    a, b: (Na, 128), (Nb, 128) float32 unit descriptors."""
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    sim = a @ b.T
    top, idx = sim.topk(2, dim=1)
    # Unit vectors: |x - y|^2 = 2 - 2 x.y.
    d1 = (2 - 2 * top[:, 0]).clamp_min(0).sqrt()
    d2 = (2 - 2 * top[:, 1]).clamp_min(0).sqrt()
    best = idx[:, 0]
    back = sim.T.contiguous().argmax(dim=1)
    ok = (d1 < ratio * d2) & (back[best] == torch.arange(len(a)))
    i = torch.nonzero(ok).squeeze(1)
    return torch.stack([i, best[i]], dim=1).numpy().astype(np.int64)


def _triangulate(p1: np.ndarray, p2: np.ndarray, x1: np.ndarray, x2: np.ndarray
                 ) -> np.ndarray:
    """Linear (DLT) triangulation of normalised image points.

    Args:
        p1, p2: (3, 4) cam_from_world of the two views; x1, x2: (M, 2) normalised
            coordinates (K^-1 applied).
    Returns:
        (M, 3) float64 world points.
    """
    rows = np.stack([x1[:, 0:1] * p1[2] - p1[0], x1[:, 1:2] * p1[2] - p1[1],
                     x2[:, 0:1] * p2[2] - p2[0], x2[:, 1:2] * p2[2] - p2[1]], axis=1)
    _, _, vt = np.linalg.svd(rows)
    h = vt[:, -1]
    return h[:, :3] / h[:, 3:4]


@dataclass(frozen=True)
class FloorFit:
    """Gravity and the floor in SfM units.

    Attributes:
        normal: (3,) unit up direction (toward the cameras).
        offset: the floor is the plane normal . x = offset.
        floor_inliers: map points on the floor plane (0 when no floor plane was found
            and `offset` is a low percentile of the points' heights instead).
        walls: vertical planes that constrained `normal`.
        up_from: how `normal` was found, in words.
    """

    normal: np.ndarray
    offset: float
    floor_inliers: int
    walls: int
    up_from: str

    @property
    def found(self) -> bool:
        return self.floor_inliers > 0


def detect_planes(points: np.ndarray, threshold: float, *, max_planes: int = 8,
                  min_inliers: int = 20, iterations: int = 300, seed: int = 0
                  ) -> list[tuple[np.ndarray, float, int]]:
    """Dominant planes of a point cloud by sequential RANSAC.

    Args:
        points: (M, 3); threshold: inlier distance.
    Returns:
        (unit normal (3,), offset d with normal . x = d, inlier count) per plane, largest
        first; each plane's inliers are removed before the next is searched.
    """
    rng = np.random.default_rng(seed)
    left = np.asarray(points, dtype=np.float64)
    out = []
    while len(out) < max_planes and len(left) >= max(3, min_inliers):
        best_n, best_d, best_count = None, 0.0, 0
        samples = rng.integers(0, len(left), size=(iterations, 3))
        a, b, c = left[samples[:, 0]], left[samples[:, 1]], left[samples[:, 2]]
        normals = np.cross(b - a, c - a)
        norms = np.linalg.norm(normals, axis=1)
        good = norms > 1e-12
        normals = normals[good] / norms[good, None]
        offsets = (normals * a[good]).sum(1)
        for start in range(0, len(normals), 64):
            n = normals[start:start + 64]
            d = offsets[start:start + 64]
            counts = (np.abs(left @ n.T - d) < threshold).sum(0)
            k = int(np.argmax(counts)) if len(counts) else 0
            if len(counts) and counts[k] > best_count:
                best_n, best_d, best_count = n[k], float(d[k]), int(counts[k])
        if best_n is None or best_count < min_inliers:
            break
        mask = np.abs(left @ best_n - best_d) < threshold
        sel = left[mask]
        centroid = sel.mean(0)
        _, _, vt = np.linalg.svd(sel - centroid)
        n = vt[-1]
        out.append((n, float(n @ centroid), int(mask.sum())))
        left = left[~mask]
    return out


def fit_floor(points: np.ndarray, world_from_cam: np.ndarray, *, inlier_frac: float = 0.015,
              seed: int = 0) -> FloorFit:
    """Gravity and the floor of a map, assuming an indoor, roughly Manhattan scene.

    Up is the direction that (a) the cameras' x axes are perpendicular to (people hold
    cameras with little roll), (b) vertical planes (walls) are parallel to, and (c)
    horizontal planes (floor, tables) are perpendicular to: the smallest eigenvector of
    sum_x x x^T + sum_walls w n n^T - sum_horizontal w n n^T, re-classifying the
    planes around the estimate twice. The floor is the lowest horizontal plane under
    (almost) every camera, with less than 2% of the points below it and at least a third
    of the best such plane's support; without one, the 0.5th percentile of the points'
    heights (the lowest points, e.g. where walls meet the floor, minus a few outliers).

    Args:
        points: (M, 3) map points; world_from_cam: (C, 4, 4) the registered cameras.
        inlier_frac: plane distance threshold over the median camera-to-point distance.
    """
    pts = np.asarray(points, dtype=np.float64)
    poses = np.asarray(world_from_cam, dtype=np.float64)
    centers = poses[:, :3, 3]
    cam_up = camera_up_estimate(poses)
    xs = poses[:, :3, 0]
    cams = xs.T @ xs / len(xs)
    if len(pts) < 30:
        return FloorFit(cam_up, float(np.percentile(pts @ cam_up, 2)) if len(pts) else 0.0,
                        0, 0, "cameras' mean up direction (too few map points)")
    scale = float(np.median(np.linalg.norm(pts - centers.mean(0), axis=1)))
    thresh = inlier_frac * scale
    planes = detect_planes(pts, thresh, min_inliers=max(20, int(0.02 * len(pts))), seed=seed)
    up = _smallest_eigvec(cams, cam_up)
    walls: list[tuple[np.ndarray, float, int]] = []
    horizontal: list[tuple[np.ndarray, float, int]] = []
    for _ in range(3):
        walls = [p for p in planes if abs(p[0] @ up) < np.sin(np.radians(25.0))]
        horizontal = [p for p in planes if abs(p[0] @ up) > np.cos(np.radians(25.0))]
        total = sum(p[2] for p in walls + horizontal) or 1
        m = cams.copy()
        for n, _, count in walls:
            m += (count / total) * np.outer(n, n)
        for n, _, count in horizontal:
            m -= (count / total) * np.outer(n, n)
        up = _smallest_eigvec(m, cam_up)
    what = []
    if walls:
        what.append(f"{len(walls)} wall plane(s)")
    if horizontal:
        what.append(f"{len(horizontal)} horizontal plane(s)")
    up_from = "camera roll" + (", " + ", ".join(what) if what else "")
    heights = centers @ up
    floors = []
    for n, d, count in horizontal:
        n2, d2 = (n, d) if n @ up > 0 else (-n, -d)
        # Under (almost) every camera, and with (almost) nothing below it: a table top
        # has the floor's points under it.
        below = np.mean(pts @ n2 < d2 - 2 * thresh)
        if np.mean(heights - d2 > thresh) >= 0.8 and below < 0.02:
            floors.append((n2, d2, count))
    if floors:
        best = max(c for _, _, c in floors)
        n, d, count = min((f for f in floors if f[2] >= best / 3), key=lambda f: f[1])
        # The plane's height along `up` below the cameras' centroid (n and up differ a
        # little).
        c = centers.mean(0)
        height = float(up @ c + (d - n @ c) / (n @ up))
        return FloorFit(up, height, count, len(walls), up_from)
    return FloorFit(up, float(np.percentile(pts @ up, 0.5)), 0, len(walls), up_from)


def _smallest_eigvec(m: np.ndarray, toward: np.ndarray) -> np.ndarray:
    _, v = np.linalg.eigh((m + m.T) / 2)
    u = v[:, 0]
    return u if u @ toward >= 0 else -u


class IncrementalSfm:
    """Streaming pycolmap SfM (see the module docstring). Not thread-safe: one stage.

    Args:
        config: the options.
        camera_height_m: the cameras' median height above the floor, for the scale.
        scale: metres per SfM unit instead (the floor still gives gravity).
        refine_focal: let the bootstrap and the settle step refine the focal length
            (for guessed intrinsics); it is fixed afterwards and emitted frames carry it.
        work_dir: folder for the COLMAP database (default: a temporary one, removed by
            `close()`).
    """

    def __init__(self, config: SfmConfig | None = None, *, camera_height_m: float = 1.5,
                 scale: float | None = None, refine_focal: bool = False,
                 work_dir: str | Path | None = None) -> None:
        import pycolmap

        self._pc = pycolmap
        self.config = config or SfmConfig()
        if not (np.isfinite(camera_height_m) and camera_height_m > 0):
            raise ValueError(f"camera_height_m must be positive, got {camera_height_m}")
        if scale is not None and not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be positive, got {scale}")
        self.camera_height_m = float(camera_height_m)
        self.user_scale = scale
        self.refine_focal = refine_focal
        self._own_dir = work_dir is None
        self.work_dir = Path(tempfile.mkdtemp(prefix="eprecon-sfm-")) if work_dir is None \
            else Path(work_dir)
        self.work_dir.mkdir(parents=True, exist_ok=True)
        # A temporary folder goes away with the object even if close() is never called.
        self._cleanup = weakref.finalize(self, shutil.rmtree, str(self.work_dir), True) \
            if self._own_dir else None
        self.db_path = self.work_dir / "database.db"
        if self.db_path.exists():
            self.db_path.unlink()
        pycolmap.set_random_seed(self.config.seed)
        self._extractor = self._make_extractor(self.config.upsample)
        # The first map decides the accuracy of everything after it: its frames may get
        # finer (2x upsampled, 4x dearer) features than later frames; descriptors of both
        # kinds match each other.
        self._bootstrap_extractor = self._make_extractor(
            self.config.upsample or self.config.upsample_bootstrap)
        self._db = pycolmap.Database.open(self.db_path)
        self._camera = None  # pycolmap.Camera, set by the first frame
        self._intrinsics: Intrinsics | None = None
        self._feats: dict[int, _Features] = {}
        self._order: list[int] = []
        self._xyz = np.zeros((0, 3))
        self._buffer: list[FrameMsg] = []  # frames before the first map
        self._held: list[FrameMsg] = []  # frames after it, until the world is fixed
        self.bootstrapped = False
        self.aligned = False
        self._since_refine = 0
        self._fail_streak = 0
        self._last_inliers = 0
        # world_from_sfm similarity, fixed by the settle step (`_release`).
        self._sim_s = 1.0
        self._sim_r = np.eye(3)
        self._sim_t = np.zeros(3)
        self.scale_from = ""
        self.up_from = ""
        self.notes: list[str] = []
        self.refinements = 0
        self.rejected_refinements = 0
        self.focal_px: float | None = None  # the refined focal length, when refined
        self.unposed: Counter = Counter()
        self.posed = 0

    # -- camera and features

    def _make_extractor(self, upsample: bool):
        pc = self._pc
        opts = pc.FeatureExtractionOptions(num_threads=self.config.num_threads,
                                           max_image_size=self.config.max_image_size)
        opts.sift.max_num_features = self.config.max_features
        opts.sift.peak_threshold = self.config.peak_threshold
        # No upsampled first octave unless asked (4x the work); one orientation per
        # keypoint.
        opts.sift.first_octave = -1 if upsample else 0
        opts.sift.max_num_orientations = 1
        return pc.FeatureExtractor.create(opts, device=pc.Device.cpu)

    def _set_camera(self, k: Intrinsics) -> None:
        # COLMAP's pixel origin is the image corner, eprecon's the first pixel's centre.
        cam = self._pc.Camera(model="PINHOLE", width=k.width, height=k.height,
                              params=[k.fx, k.fy, k.cx + 0.5, k.cy + 0.5])
        # Without a prior the mapper treats the focal length as a guess and changes it.
        cam.has_prior_focal_length = True
        cam.camera_id = self._db.write_camera(cam)
        self._camera = cam
        self._intrinsics = k

    def _output_intrinsics(self) -> Intrinsics:
        assert self._camera is not None and self._intrinsics is not None
        p = np.asarray(self._camera.params, dtype=np.float64)
        k = self._intrinsics
        return Intrinsics(float(p[0]), float(p[1]), float(p[2]) - 0.5, float(p[3]) - 0.5,
                          k.width, k.height)

    def _add_features(self, frame: FrameMsg) -> _Features:
        gray = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
        extractor = self._extractor if self.bootstrapped else self._bootstrap_extractor
        kp, desc = extractor.extract_from_uint8_array(gray)
        kpm = self._pc.keypoints_to_matrix(kp)
        image = self._pc.Image(name=f"{frame.index:08d}", camera_id=self._camera.camera_id)
        image_id = self._db.write_image(image)
        self._db.write_keypoints(image_id, kpm)
        self._db.write_descriptors(image_id, desc)
        d = torch.from_numpy(np.asarray(desc.data).astype(np.float32))
        d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
        feats = _Features(frame.index, image_id, kpm[:, :2].astype(np.float64), d,
                          np.full(len(kpm), -1, dtype=np.int64))
        self._feats[frame.index] = feats
        self._order.append(frame.index)
        self._match_previous(feats)
        # Frames further back than every match offset are never matched again, and
        # frames before the refinement window are never used again once the world is
        # fixed (until then every frame may still be emitted): memory stays bounded.
        far = len(self._order) - 1 - max(self.config.match_offsets)
        if far >= 0:
            self._feats[self._order[far]].unit = None
        if self.aligned:
            keep = max(self.config.refine_window, max(self.config.match_offsets)) + 1
            while len(self._order) > keep:
                del self._feats[self._order.pop(0)]
        return feats

    def _match_previous(self, feats: _Features) -> None:
        opts = self._pc.TwoViewGeometryOptions()
        opts.ransac.random_seed = self.config.seed
        n = len(self._order) - 1
        for off in self.config.match_offsets:
            if off > n:
                break
            other = self._feats[self._order[n - off]]
            if other.unit is None:
                continue
            m = _mutual_matches(other.unit, feats.unit)
            if len(m) < 15:
                continue
            geom = self._pc.estimate_calibrated_two_view_geometry(
                self._camera, other.keypoints[m[:, 0]], self._camera, feats.keypoints[m[:, 1]],
                np.stack([np.arange(len(m)), np.arange(len(m))], 1).astype(np.uint32), opts)
            inl = np.asarray(geom.inlier_matches, dtype=np.int64).reshape(-1, 2)
            if len(inl) < 15:
                continue
            verified = m[inl[:, 0]]
            geom.inlier_matches = verified.astype(np.uint32)
            self._db.write_matches(other.image_id, feats.image_id, m.astype(np.uint32))
            self._db.write_two_view_geometry(other.image_id, feats.image_id, geom)
            feats.matches[other.index] = verified

    # -- map building with pycolmap's mapper

    def _map(self, indices: list[int], refine_focal: bool):
        """Run the incremental mapper on some frames; the largest model, or None."""
        pc = self._pc
        opts = pc.IncrementalPipelineOptions(
            ba_refine_focal_length=refine_focal, ba_refine_principal_point=False,
            ba_refine_extra_params=False, num_threads=self.config.num_threads,
            extract_colors=False, random_seed=self.config.seed, multiple_models=True,
            min_model_size=3)
        # Registration inside the mapper refines the focal length unless told not to.
        opts.mapper.abs_pose_refine_focal_length = refine_focal
        opts.mapper.abs_pose_refine_extra_params = False
        opts.mapper.init_min_tri_angle = 4.0
        opts.mapper.init_min_num_inliers = 50
        if self.config.fast_mapping:
            # Fewer, shorter bundle adjustments: the window is small and re-mapped often.
            opts.ba_global_frames_ratio = 1.4
            opts.ba_global_points_ratio = 1.4
            opts.ba_global_max_num_iterations = 30
            opts.ba_global_max_refinements = 2
            opts.ba_local_max_num_iterations = 15
            opts.ba_local_max_refinements = 1
        opts.image_names = [f"{i:08d}" for i in indices]
        out = self.work_dir / "mapper"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir()
        # The mapper reads the database itself: make this connection's writes visible.
        self._db.close()
        try:
            with _quiet_colmap():
                models = pc.incremental_mapping(self.db_path, self.work_dir, out, opts)
        finally:
            self._db = pc.Database.open(self.db_path)
        if not models:
            return None
        return max(models.values(), key=lambda r: r.num_reg_images())

    def _load_model(self, rec, frames: list[int], drop_missing: bool = False
                    ) -> dict[int, np.ndarray]:
        """Replace the map by a model (in the running SfM world): poses of its frames,
        its points, and keypoint links; every other frame loses its links, and with
        `drop_missing` the frames of `frames` that the model lacks lose their pose too.
        Returns frame index -> cam_from_world of the model's frames."""
        by_name = {im.name: im for im in rec.images.values() if im.has_pose}
        ids = {pid: k for k, pid in enumerate(rec.point3D_ids())}
        xyz = np.zeros((len(ids), 3))
        for pid, k in ids.items():
            xyz[k] = rec.point3D(pid).xyz
        self._xyz = xyz
        for f in self._feats.values():
            f.point_ids[:] = -1
        poses = {}
        for i in frames:
            im = by_name.get(f"{i:08d}")
            if im is None:
                if drop_missing:
                    self._feats[i].cam_from_world = None
                continue
            f = self._feats[i]
            cfw = _to4x4(np.asarray(im.cam_from_world().matrix()))
            f.cam_from_world = cfw
            poses[i] = cfw
            for k, p2 in enumerate(im.points2D):
                if p2.has_point3D():
                    f.point_ids[k] = ids[p2.point3D_id]
        return poses

    def _bootstrap(self) -> bool:
        """Try to build the first map from the buffered frames; they move to `_held`."""
        indices = [f.index for f in self._buffer]
        rec = self._map(indices, self.refine_focal)
        if rec is None or rec.num_reg_images() < min(self.config.min_bootstrap_registered,
                                                     len(indices)):
            return False
        if self.refine_focal:
            self._adopt_camera(rec)
        self._load_model(rec, indices)
        self.bootstrapped = True
        for frame in self._buffer:
            f = self._feats[frame.index]
            if f.cam_from_world is None and self._register(f):
                self._grow(f)
        self._held = self._buffer
        self._buffer = []
        self._since_refine = 0
        return True

    def _release(self, force: bool = False) -> list[FrameMsg]:
        """The held frames, once the world is fixed: that waits for `align_frames`
        registered frames (a bigger map gives a better floor), or for `force`."""
        if not self.bootstrapped:
            return []
        if not self.aligned:
            registered = [i for i in self._order if self._feats[i].cam_from_world is not None]
            # Also when registration keeps failing: frames are not held without bound.
            waiting = len(self._held) >= 2 * self.config.align_frames
            if len(registered) < self.config.align_frames and not (force or waiting):
                return []
            self._settle()
            registered = [i for i in self._order if self._feats[i].cam_from_world is not None]
            self._set_world(registered)
            self.aligned = True
        out = [self._emit(f) for f in self._held]
        self._held = []
        return out

    def _settle(self) -> None:
        """Before anything is emitted: re-map every frame so far (at most
        `max_bootstrap_frames` + `align_frames` or so) with bundle adjustment, and the
        focal length when it is a guess; the model replaces the running map outright
        (its gauge does not matter yet). Kept only if it registers most of the frames
        the running map has."""
        indices = list(self._order)
        before = sum(self._feats[i].cam_from_world is not None for i in indices)
        rec = self._map(indices, self.refine_focal)
        if rec is None or rec.num_reg_images() < 0.8 * before:
            return
        if self.refine_focal:
            self._adopt_camera(rec)
        self._load_model(rec, indices, drop_missing=True)

    def _adopt_camera(self, rec) -> None:
        """Take the model's (refined) camera as the running one."""
        cam = rec.cameras[self._camera.camera_id]
        self._camera.params = np.asarray(cam.params)
        self._db.update_camera(self._camera)
        self.focal_px = float(self._output_intrinsics().fx)

    def _set_world(self, registered: list[int]) -> None:
        """Fix world_from_sfm from gravity and the floor of the map (`fit_floor`)."""
        world_from_cam = np.stack([_invert(self._feats[i].cam_from_world) for i in registered])
        centers = world_from_cam[:, :3, 3]
        floor = fit_floor(self._xyz, world_from_cam, inlier_frac=self.config.floor_inlier_frac,
                          seed=self.config.seed)
        h = float(np.median(centers @ floor.normal - floor.offset))
        self.up_from = floor.up_from
        where = "the floor plane" if floor.found else "the lowest map points"
        if not floor.found:
            self.notes.append("no floor plane in the map: floor height from the lowest map "
                              "points")
        if self.user_scale is not None:
            s = self.user_scale
            self.scale_from = "--scale"
        elif h > 0:
            s = self.camera_height_m / h
            self.scale_from = f"camera height {self.camera_height_m:g} m above {where}"
        else:
            s = 1.0
            self.scale_from = "unknown (cameras not above the floor): SfM units"
            self.notes.append("scale unknown")
        r = z_up_rotation(floor.normal)[:3, :3]
        c0 = s * (r @ centers[0])
        t = np.array([-c0[0], -c0[1], -s * floor.offset])
        self._sim_s, self._sim_r, self._sim_t = float(s), r, t

    def _metric_pose(self, cam_from_world: np.ndarray) -> np.ndarray:
        wfc = _invert(cam_from_world)
        out = np.eye(4)
        out[:3, :3] = self._sim_r @ wfc[:3, :3]
        out[:3, 3] = self._sim_s * (self._sim_r @ wfc[:3, 3]) + self._sim_t
        return out

    def _emit(self, frame: FrameMsg) -> FrameMsg:
        f = self._feats.get(frame.index)
        k = self._output_intrinsics()
        if f is None or f.cam_from_world is None:
            reason = "not registered" if self.bootstrapped else "before the map was built"
            self.unposed[reason] += 1
            return FrameMsg(frame.index, frame.timestamp_s, frame.image, k, None,
                            frame.source, frame.source_id)
        self.posed += 1
        return FrameMsg(frame.index, frame.timestamp_s, frame.image, k,
                        self._metric_pose(f.cam_from_world), frame.source, frame.source_id)

    # -- registration and triangulation

    def _register(self, f: _Features) -> bool:
        kis, pids = [], []
        for j, m in f.matches.items():
            other = self._feats.get(j)
            if other is None or other.cam_from_world is None:
                continue
            p = other.point_ids[m[:, 0]]
            keep = p >= 0
            kis.append(m[keep, 1])
            pids.append(p[keep])
        if not kis:
            return False
        ki = np.concatenate(kis)
        pid = np.concatenate(pids)
        # One 3D point per keypoint and one keypoint per 3D point.
        _, first = np.unique(ki, return_index=True)
        ki, pid = ki[first], pid[first]
        _, first = np.unique(pid, return_index=True)
        ki, pid = ki[first], pid[first]
        if len(ki) < self.config.min_inliers:
            return False
        est = self._pc.AbsolutePoseEstimationOptions()
        est.ransac.max_error = self.config.max_error_px
        est.ransac.random_seed = self.config.seed
        result = self._pc.estimate_and_refine_absolute_pose(
            f.keypoints[ki], self._xyz[pid], self._camera, est)
        if result is None:
            return False
        mask = np.asarray(result["inlier_mask"], dtype=bool)
        n = int(result["num_inliers"])
        if n < self.config.min_inliers or n < 0.25 * len(ki):
            return False
        f.cam_from_world = _to4x4(np.asarray(result["cam_from_world"].matrix()))
        f.point_ids[ki[mask]] = pid[mask]
        self._last_inliers = n
        return True

    def _grow(self, f: _Features) -> None:
        """Triangulate new points between a registered frame and its registered matches,
        widest baseline first."""
        assert f.cam_from_world is not None
        kinv = np.linalg.inv(np.asarray(self._camera.calibration_matrix()))
        center = _invert(f.cam_from_world)[:3, 3]
        partners = [j for j in f.matches
                    if j in self._feats and self._feats[j].cam_from_world is not None]
        partners.sort(key=lambda j: -np.linalg.norm(
            _invert(self._feats[j].cam_from_world)[:3, 3] - center))
        new_points = []
        for j in partners:
            other = self._feats[j]
            m = f.matches[j]
            free = (other.point_ids[m[:, 0]] < 0) & (f.point_ids[m[:, 1]] < 0)
            m = m[free]
            if len(m) == 0:
                continue
            xj = _normalise(other.keypoints[m[:, 0]], kinv)
            xi = _normalise(f.keypoints[m[:, 1]], kinv)
            pj, pi = other.cam_from_world[:3], f.cam_from_world[:3]
            x = _triangulate(pj, pi, xj, xi)
            ok = self._good_points(x, (pj, xj, other.keypoints[m[:, 0]]),
                                   (pi, xi, f.keypoints[m[:, 1]]))
            if not ok.any():
                continue
            start = len(self._xyz) + sum(len(p) for p in new_points)
            new_points.append(x[ok])
            ids = np.arange(start, start + int(ok.sum()))
            other.point_ids[m[ok, 0]] = ids
            f.point_ids[m[ok, 1]] = ids
        if new_points:
            self._xyz = np.concatenate([self._xyz, *new_points])

    def _good_points(self, x: np.ndarray, *views: tuple) -> np.ndarray:
        k = np.asarray(self._camera.calibration_matrix())
        ok = np.isfinite(x).all(1)
        rays = []
        for p, _, pix in views:
            cam = x @ p[:, :3].T + p[:, 3]
            ok &= cam[:, 2] > 1e-6
            proj = cam @ k.T
            uv = proj[:, :2] / np.where(np.abs(proj[:, 2:3]) > 1e-12, proj[:, 2:3], 1e-12)
            ok &= np.linalg.norm(uv - pix, axis=1) < self.config.max_reproj_px
            c = -p[:, :3].T @ p[:, 3]
            rays.append(x - c)
        a, b = rays
        cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1),
                                          1e-12)
        ok &= np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) >= self.config.min_tri_angle_deg
        return ok

    # -- refinement

    def _refine(self) -> None:
        window = self._order[-self.config.refine_window:]
        rec = self._map(window, False)
        self._since_refine = 0
        self._fail_streak = 0
        if rec is None:
            if "a refinement found no model" not in self.notes:
                self.notes.append("a refinement found no model")
            return
        by_name = {im.name: im for im in rec.images.values() if im.has_pose}
        src, dst = [], []
        for i in window:
            im = by_name.get(f"{i:08d}")
            f = self._feats[i]
            if im is None or f.cam_from_world is None:
                continue
            src.append(np.asarray(im.projection_center()))
            dst.append(_invert(f.cam_from_world)[:3, 3])
        if len(src) < 4:
            return
        src_all, dst_all = np.array(src), np.array(dst)
        spread = float(np.linalg.norm(dst_all - dst_all.mean(0), axis=1).mean())
        # Align on the most recent shared frames (continuity where the next frame joins),
        # unless they barely moved (a pause): then on all of them.
        src, dst = src_all[-20:], dst_all[-20:]
        if float(np.linalg.norm(dst - dst.mean(0), axis=1).mean()) < 0.25 * spread:
            src, dst = src_all, dst_all
        if spread < 1e-9:
            return
        s, r, t = align_sim3(src, dst)
        resid = np.linalg.norm((s * (r @ src.T)).T + t - dst, axis=1)
        if not np.isfinite(s) or s <= 0 or float(np.median(resid)) > 0.1 * spread:
            self.rejected_refinements += 1
            return  # the new model disagrees with the running one: keep the running one
        m = np.eye(4)
        m[:3, :3] = s * r
        m[:3, 3] = t
        rec.transform(self._pc.Sim3d(m[:3]))
        self._load_model(rec, window)
        self.refinements += 1

    # -- the stream

    def add(self, frame: FrameMsg) -> list[FrameMsg]:
        """Feed one frame; returns the frames whose pose is now decided (in order)."""
        if self._camera is None:
            self._set_camera(frame.intrinsics)
        elif frame.intrinsics != self._intrinsics:
            raise DataError(frame.source or f"frame {frame.index}",
                            "structure from motion needs one camera, but the intrinsics "
                            "changed")
        with _quiet_colmap():
            f = self._add_features(frame)
        if not self.bootstrapped:
            self._buffer.append(frame)
            n = len(self._buffer)
            out: list[FrameMsg] = []
            if n >= self.config.bootstrap_frames and \
                    (n - self.config.bootstrap_frames) % self.config.bootstrap_retry_every == 0:
                self._bootstrap()
            if not self.bootstrapped and len(self._buffer) > self.config.max_bootstrap_frames:
                out.append(self._emit(self._buffer.pop(0)))
            return out + self._release()
        with _quiet_colmap():
            if self._register(f):
                self._grow(f)
                self._fail_streak = 0
                self._since_refine += 1
            else:
                self._fail_streak += 1
            self._held.append(frame)
            thin = self._last_inliers < self.config.thin_inliers and self._since_refine >= 5
            # Before the world is fixed the settle step re-maps everything anyway.
            if self.aligned and (self._since_refine >= self.config.refine_every or thin
                                 or self._fail_streak >= self.config.relocalize_after):
                self._refine()
        return self._release()

    def finish(self) -> list[FrameMsg]:
        """End of stream: a last bootstrap try on what is buffered; everything goes out."""
        if not self.bootstrapped and len(self._buffer) >= 3:
            self._bootstrap()
        if not self.bootstrapped:
            out = [self._emit(f) for f in self._buffer]
            self._buffer = []
            self.notes.append("structure from motion never built a map")
            return out
        return self._release(force=True)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._db.close()
        if self._cleanup is not None:
            self._cleanup()


def _normalise(pixels: np.ndarray, kinv: np.ndarray) -> np.ndarray:
    h = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1) @ kinv.T
    return h[:, :2] / h[:, 2:3]


class SfmPoseStage(Stage):
    """Poses by incremental structure from motion (`IncrementalSfm`).

    At end of stream the summary goes to the recorder ("pose"); raises `DataError` when
    no map could be built at all.
    """

    name = "pose"

    def __init__(self, sfm: IncrementalSfm | None = None, *, recorder: Recorder | None = None,
                 source: str = "") -> None:
        self.sfm = sfm or IncrementalSfm()
        self.recorder = recorder
        self.source = source
        self.z_up = True
        self._frames = 0

    def _out(self, frames: list[FrameMsg]) -> list[FrameMsg]:
        if self.recorder is not None:
            for f in frames:
                self.recorder.log_frame(f)
        return frames

    def process(self, msg: FrameMsg) -> list[FrameMsg]:
        self._frames += 1
        return self._out(self.sfm.add(msg))

    def finish(self) -> list[FrameMsg]:
        out = self._out(self.sfm.finish())
        if self.recorder is not None:
            self.recorder.log_summary("pose", self.summary().as_dict())
        if not self.sfm.bootstrapped:
            raise DataError(self.source or "input",
                            f"structure from motion could not build a map from "
                            f"{self._frames} frames (too little texture or camera motion); "
                            f"pass --poses")
        return out

    def summary(self) -> PoseSummary:
        s = self.sfm
        notes = [*s.notes, f"{s.refinements} refinements"
                 + (f" ({s.rejected_refinements} rejected)" if s.rejected_refinements else "")]
        if s.focal_px is not None:
            notes.append(f"focal length refined to {s.focal_px:.1f} px")
        return PoseSummary("sfm", "pycolmap", self._frames, s.posed, dict(s.unposed),
                           s._sim_s, s.scale_from or "none yet", s.up_from or "none yet",
                           tuple(notes))

    def close(self) -> None:
        self.sfm.close()


# --------------------------------------------------------------------------- factory


def make_pose_stage(capture: object, *, poses: str | Path | None = None,
                    scale: float | None = None, camera_height_m: float = 1.5,
                    sfm_config: SfmConfig | None = None, recorder: Recorder | None = None,
                    work_dir: str | Path | None = None) -> GivenPoseStage | SfmPoseStage:
    """The pose stage for a capture stage: a pose file, else the source's poses, else SfM.

    Args:
        capture: the `CaptureStage` (its `has_poses`, `up_axis`, `z_up_from_world`,
            `metric_scale`, `frames_listed`, `intrinsics_guessed`, `source` are used).
        poses: a pose file or folder (`load_poses`), or None.
        scale: metres per pose unit (`--scale`); for SfM it replaces the camera height.
        camera_height_m: SfM: the cameras' median height above the floor.
    """
    source = str(getattr(capture, "source", ""))
    if poses is not None:
        track = load_poses(poses, getattr(capture, "frames_listed", None))
        up_axis = track.up_axis
        return GivenPoseStage(
            track, up_from_world=_up_matrix(up_axis), scale=scale,
            z_up=up_axis != "unknown", method="file",
            source=f"{track.source} ({track.format})", up_from=_up_text(up_axis),
            scale_from="--scale" if scale is not None
            else ("metric source" if track.metric else "none (units of the pose file)"),
            recorder=recorder)
    if getattr(capture, "has_poses", False):
        up_axis = str(getattr(capture, "up_axis", "unknown"))
        metric = bool(getattr(capture, "metric_scale", True))
        return GivenPoseStage(
            None, up_from_world=_up_matrix(up_axis), scale=scale,
            z_up=up_axis != "unknown", method="dataset",
            source=source, up_from=_up_text(up_axis),
            scale_from="--scale" if scale is not None
            else ("metric source" if metric else "none (units of the source)"),
            recorder=recorder)
    sfm = IncrementalSfm(sfm_config, camera_height_m=camera_height_m, scale=scale,
                         refine_focal=bool(getattr(capture, "intrinsics_guessed", False)),
                         work_dir=work_dir)
    return SfmPoseStage(sfm, recorder=recorder, source=source)


def _up_matrix(up_axis: str) -> np.ndarray:
    return z_up_from_axis(up_axis)


def _up_text(up_axis: str) -> str:
    return "unknown (poses used as given)" if up_axis == "unknown" else \
        f"source up axis {up_axis}"


__all__ = [
    "FloorFit",
    "GivenPoseStage",
    "IncrementalSfm",
    "PoseSummary",
    "PoseTrack",
    "SfmConfig",
    "SfmPoseStage",
    "align_sim3",
    "fit_floor",
    "load_poses",
    "make_pose_stage",
    "parse_matrix_lines",
    "trajectory_error",
]
