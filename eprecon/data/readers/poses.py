"""Pose files: external camera-to-world poses for a sequence (`load_poses`).

    track = load_poses(path, frame_count)    # -> PoseTrack
    pose = track.pose_for(source_id, timestamp_s)

Formats:
- a text file with one camera-to-world 4x4 per line (16 numbers, row-major): line k
  (counting non-empty, non-comment lines) is the pose of source frame k;
- a folder of ScanNet-style pose files (`{k}.txt` or `frame-{k}.pose.txt`: frame k);
- a Redwood / Open3D `.log` (block k: frame k);
- a TUM trajectory (`timestamp tx ty tz qx qy qz qw`; interpolated at each frame's time);
- a COLMAP model folder (images in natural name order: frame k);
- a dataset folder in any supported layout (its reader's poses in order: frame k).
"Source frame k" is a video's frame number or a dataset's own frame number. Indexed
formats must hold exactly as many poses as the source lists frames; a non-rigid matrix
is a `DataError` naming file and line; a non-finite one (ScanNet's -inf) leaves its
frame without a pose.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprecon.data.frames import DataError
from eprecon.data.readers import detect_format, open_sequence
from eprecon.data.readers.colmap import find_colmap_model
from eprecon.data.readers.common import natural_key, numbered_files, read_numbers, validated_pose
from eprecon.data.readers.redwood import parse_log
from eprecon.data.readers.scannet import read_scannet_pose
from eprecon.data.readers.tum import interpolate_poses, parse_tum_trajectory
from eprecon.geometry.alignment import invert_pose, to_4x4

_POSE_FILE_NAME = r"^(?:frame-)?(?P<n>\d+)(?:\.pose)?\.txt$"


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
    # pycolmap is slow to import and only COLMAP pose files need it.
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
            poses[i] = invert_pose(to_4x4(np.asarray(im.cam_from_world().matrix())))
            ok[i] = True
    return poses, ok
