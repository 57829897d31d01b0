"""Redwood / Open3D sequences, e.g. Augmented ICL-NUIM: a `.log` trajectory with `color/`
and `depth/` image folders.

`.log` format: per frame a line of three integers (`id id id+1` for trajectories) and
then the 4 rows of the camera-to-world matrix, metres, OpenCV camera axes. Depth is uint16
millimetres. Intrinsics come from an Open3D camera json (`intrinsic_matrix` column-major)
in the folder, else `intrinsics=`, else PrimeSense defaults (fx = fy = 525,
cx = 319.5, cy = 239.5 at 640x480, what Open3D's `PrimeSenseDefault` uses).

Gravity: in ICL-NUIM's world +y is up (checked on livingroom1: the floor is the lowest
dense plane, its normal is +y, and the cameras' image-up points to +y), so the default
`up_axis` is "+y". Trajectories Open3D's reconstruction system writes start at the first
camera, which makes -y roughly up instead: pass `up_axis="-y"` for those. A warning is
logged when the cameras' mean up direction disagrees with `up_axis`.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from eprecon.data.frames import DataError
from eprecon.data.readers.common import (
    FrameRecord,
    SequenceReader,
    numbered_files,
    parse_intrinsics,
    probe_size,
    read_numbers,
    read_open3d_intrinsics,
    validated_pose,
)
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.floor import camera_up_estimate

log = logging.getLogger(__name__)

_COLOR_DIRS = ("color", "rgb", "image", "images")
_IMAGE = re.compile(r"^(?:[A-Za-z_-]*?)(?P<n>\d+)\.(?:jpg|jpeg|png)$", re.IGNORECASE)
_DEPTH = re.compile(r"^(?:[A-Za-z_-]*?)(?P<n>\d+)\.png$", re.IGNORECASE)


def parse_log(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Parse a Redwood/Open3D `.log` trajectory.

    Returns:
        ids: (N,) int64, the first integer of each block's header line.
        world_from_cam: (N, 4, 4) float64 rigid poses, metres.
    Raises:
        DataError: a malformed block or a non-rigid matrix, naming the line where the
            block's matrix starts.
    """
    path = Path(path)
    lines = read_numbers(path)
    if len(lines) % 5:
        raise DataError(path, f"{len(lines)} non-empty lines is not a whole number of "
                              f"5-line blocks (header + 4 matrix rows)")
    ids, poses = [], []
    for b in range(0, len(lines), 5):
        head_line, head = lines[b]
        if len(head) != 3 or any(v != int(v) for v in head):
            raise DataError(path, f"expected a header of 3 integers, got {head}",
                            line=head_line)
        rows = lines[b + 1: b + 5]
        bad = [ln for ln, v in rows if len(v) != 4]
        if bad:
            raise DataError(path, "expected 4 numbers per matrix row", line=bad[0])
        start = rows[0][0]
        ids.append(int(head[0]))
        poses.append(validated_pose(np.array([v for _, v in rows]), path, start))
    return np.array(ids, dtype=np.int64), np.array(poses, dtype=np.float64).reshape(-1, 4, 4)


def primesense_intrinsics() -> Intrinsics:
    """Open3D's PrimeSense default camera, 640x480."""
    return Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)


def _find_one(folder: Path, pattern: str, what: str, given: str | Path | None) -> Path | None:
    if given is not None:
        p = Path(given)
        p = p if p.is_absolute() or p.exists() else folder / p
        if not p.exists():
            raise DataError(p, f"{what} file is missing")
        return p
    found = sorted(folder.glob(pattern))
    if len(found) > 1:
        raise DataError(folder, f"several {what} files ({', '.join(f.name for f in found)}); "
                                f"name one")
    return found[0] if found else None


def looks_like_redwood(path: Path) -> bool:
    return (path.is_dir() and any(path.glob("*.log"))
            and any((path / d).is_dir() for d in _COLOR_DIRS))


class RedwoodReader(SequenceReader):
    """A Redwood / ICL-NUIM folder (see the module docstring).

    Args:
        path: the sequence folder.
        trajectory: the `.log` file (default: the one `.log` in the folder).
        intrinsics: overrides the camera json (anything `parse_intrinsics` takes).
        depth_units_per_m: depth value of one metre (1000: millimetres).
        fps: nominal frame rate (ICL-NUIM renders at 30 Hz); timestamps = id / fps.
        up_axis: the world's up axis, "+y" by default (ICL-NUIM).
    """

    format_name = "redwood"

    def __init__(self, path: str | Path, *, trajectory: str | Path | None = None,
                 intrinsics: object = None, stride: int = 1, max_frames: int | None = None,
                 load_depth: bool = True, load_labels: bool = True,
                 depth_units_per_m: float = 1000.0, fps: float = 30.0,
                 up_axis: str | None = None) -> None:
        super().__init__(path, stride=stride, max_frames=max_frames, load_depth=load_depth,
                         load_labels=load_labels, up_axis=up_axis)
        folder = self.path
        if not folder.is_dir():
            raise DataError(folder, "a Redwood sequence must be a folder")
        self.fps = float(fps)
        self.depth_units_per_m = float(depth_units_per_m)
        self._set_up_axis("+y")

        log_path = _find_one(folder, "*.log", "trajectory (.log)", trajectory)
        if log_path is None:
            raise DataError(folder, "missing trajectory: no .log file")
        color_dir = next((folder / d for d in _COLOR_DIRS if (folder / d).is_dir()), None)
        if color_dir is None:
            raise DataError(folder, f"missing colour folder ({'/, '.join(_COLOR_DIRS)}/)")
        color = numbered_files(color_dir, _IMAGE)
        if not color:
            raise DataError(color_dir, "no numbered colour images")
        depth: dict[int, Path] = {}
        if load_depth:
            depth = numbered_files(folder / "depth", _DEPTH)
            if not depth:
                raise DataError(folder / "depth", "missing depth images; pass "
                                                  "load_depth=False to read colour only")
            if len(depth) != len(color):
                raise DataError(folder, f"{len(color)} colour images but {len(depth)} depth "
                                        f"images")
            lacking = sorted(set(color) - set(depth))
            if lacking:
                raise DataError(folder / "depth", f"no depth image for frame {lacking[0]}")

        ids, poses = parse_log(log_path)
        if len(poses) != len(color):
            raise DataError(log_path, f"{len(poses)} poses but {len(color)} colour images in "
                                      f"{color_dir}")
        self.trajectory_path = log_path

        size = probe_size(list(color.values()))
        if size is None:
            raise DataError(color_dir, "none of the first colour images can be decoded")
        json_path = None if intrinsics is not None else _find_one(
            folder, "*.json", "camera json", None)
        if intrinsics is not None:
            self.intrinsics = parse_intrinsics(intrinsics, *size)
        elif json_path is not None:
            self.intrinsics = parse_intrinsics(read_open3d_intrinsics(json_path), *size)
        else:
            log.warning("%s: no camera json; using PrimeSense default intrinsics", folder)
            self._notes.append("PrimeSense default intrinsics (no camera json)")
            self.intrinsics = parse_intrinsics(primesense_intrinsics(), *size)
        if depth:
            dsize = probe_size(list(depth.values()))
            if dsize is None:
                raise DataError(folder / "depth", "none of the first depth images decode")
            self.depth_intrinsics = parse_intrinsics(self.intrinsics, *dsize)

        self._check_up_axis(poses)
        # Poses pair with images in sorted order; the .log's ids are kept as frame ids.
        numbers = list(color)
        records = [
            FrameRecord(frame_id=int(ids[i]), timestamp_s=float(ids[i]) / self.fps,
                        color=color[numbers[i]], world_from_cam=poses[i],
                        depth=depth.get(numbers[i]))
            for i in self._select(range(len(color)))
        ]
        self._set_records(records)

    def _check_up_axis(self, poses: np.ndarray) -> None:
        if self.up_axis == "unknown" or len(poses) == 0:
            return
        up = camera_up_estimate(poses)
        declared = np.zeros(3)
        declared["xyz".index(self.up_axis[1])] = 1.0 if self.up_axis[0] == "+" else -1.0
        if float(up @ declared) < 0.5:
            log.warning("%s: cameras' mean up direction %s disagrees with up_axis=%r "
                        "(pass up_axis= to correct)", self.path, np.round(up, 2).tolist(),
                        self.up_axis)
