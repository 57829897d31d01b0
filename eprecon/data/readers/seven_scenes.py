"""Microsoft 7-Scenes sequences: `seq-XX/frame-XXXXXX.{color.png, depth.png, pose.txt}`.

Poses are camera-to-world 4x4, metres (KinectFusion's). Depth is uint16 millimetres with
65535 meaning no measurement. The dataset publishes one calibration, the depth camera's:
fx = fy = 585, principal point (320, 240), 640x480; it is used for colour too, as is
usual. Known defect: colour and depth are NOT registered (the RGB and depth cameras of
the Kinect sit apart and the dataset does not correct for it), so colour pixels and depth
pixels are misaligned by a few pixels, more at depth edges; treat depth as approximate
ground truth for colour-based methods.

Gravity: unknown. The world frame is KinectFusion's, defined by the first camera of the
reconstruction, so `up_axis` is "unknown" (z_up_from_world identity).
"""

from __future__ import annotations

import re
from pathlib import Path

from eprecon.data.frames import DataError
from eprecon.data.readers.common import (
    FrameRecord,
    SequenceReader,
    numbered_files,
    parse_intrinsics,
    probe_size,
    read_matrix,
    validated_pose,
)
from eprecon.geometry.camera import Intrinsics

_COLOR = re.compile(r"^frame-(?P<n>\d+)\.color\.png$")
_DEPTH = re.compile(r"^frame-(?P<n>\d+)\.depth\.png$")
_POSE = re.compile(r"^frame-(?P<n>\d+)\.pose\.txt$")
_SEQ = re.compile(r"^seq-\d+$")


def seven_scenes_intrinsics() -> Intrinsics:
    """The published 7-Scenes (depth) camera, 640x480."""
    return Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)


def looks_like_seven_scenes(path: Path) -> bool:
    # ScanNet's flat export uses the same frame-XXXXXX names but ships its intrinsics.
    if not path.is_dir() or any((path / n).exists() for n in
                                ("intrinsic", "intrinsic_color.txt", "_info.txt")):
        return False
    folders = [path, *sorted(p for p in path.iterdir() if p.is_dir() and _SEQ.match(p.name))]
    return any(next((f for f in d.glob("frame-*.color.png")), None) is not None
               and next((f for f in d.glob("frame-*.pose.txt")), None) is not None
               for d in folders[:2])


class SevenScenesReader(SequenceReader):
    """One 7-Scenes sequence (see the module docstring).

    Args:
        path: a `seq-XX` folder, or a scene folder together with `sequence`.
        sequence: e.g. "seq-01" when `path` is a scene folder (optional if it has one).
        intrinsics: overrides the published calibration.
        fps: nominal frame rate (30 Hz Kinect); timestamps = frame number / fps.
    """

    format_name = "7scenes"

    def __init__(self, path: str | Path, *, sequence: str | None = None,
                 intrinsics: object = None, stride: int = 1, max_frames: int | None = None,
                 load_depth: bool = True, load_labels: bool = True, fps: float = 30.0,
                 up_axis: str | None = None) -> None:
        super().__init__(path, stride=stride, max_frames=max_frames, load_depth=load_depth,
                         load_labels=load_labels, up_axis=up_axis)
        folder = self.path
        if not folder.is_dir():
            raise DataError(folder, "a 7-Scenes sequence must be a folder")
        seqs = sorted(p.name for p in folder.iterdir() if p.is_dir() and _SEQ.match(p.name))
        if sequence is not None:
            folder = folder / sequence
            if not folder.is_dir():
                raise DataError(folder, "sequence folder is missing")
        elif seqs and not any(folder.glob("frame-*.color.png")):
            if len(seqs) > 1:
                raise DataError(folder, f"scene with several sequences ({', '.join(seqs)}); "
                                        f"pass sequence=")
            folder = folder / seqs[0]
        self.sequence_path = folder
        resolved = folder.resolve()
        self.name = (f"{resolved.parent.name}/{resolved.name}" if _SEQ.match(resolved.name)
                     else resolved.name)
        self.fps = float(fps)
        self._set_up_axis("unknown")
        self.depth_units_per_m = 1000.0
        self.depth_invalid_value = 65535

        color = numbered_files(folder, _COLOR)
        if not color:
            raise DataError(folder, "no frame-XXXXXX.color.png images")
        poses_files = numbered_files(folder, _POSE)
        if len(poses_files) != len(color):
            raise DataError(folder, f"{len(color)} colour images but {len(poses_files)} "
                                    f"frame-*.pose.txt files")
        lacking = sorted(set(color) - set(poses_files))
        if lacking:
            raise DataError(folder, f"no pose file for frame {lacking[0]}")
        depth = {}
        if load_depth:
            depth = numbered_files(folder, _DEPTH)
            if len(depth) != len(color) or set(depth) != set(color):
                raise DataError(folder, f"{len(color)} colour images but {len(depth)} "
                                        f"matching frame-*.depth.png images; pass "
                                        f"load_depth=False to read colour only")

        size = probe_size(list(color.values()))
        if size is None:
            raise DataError(folder, "none of the first colour images can be decoded")
        self.intrinsics = parse_intrinsics(intrinsics if intrinsics is not None
                                           else seven_scenes_intrinsics(), *size)
        if depth:
            dsize = probe_size(list(depth.values()))
            if dsize is None:
                raise DataError(folder, "none of the first depth images can be decoded")
            self.depth_intrinsics = parse_intrinsics(seven_scenes_intrinsics(), *dsize)

        poses = {}
        for n, p in poses_files.items():
            m, line = read_matrix(p, 4, 4)
            poses[n] = validated_pose(m, p, line)
        self._set_records([
            FrameRecord(frame_id=n, timestamp_s=n / self.fps, color=color[n],
                        world_from_cam=poses[n], depth=depth.get(n))
            for n in self._select(list(color))
        ])
