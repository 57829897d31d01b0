"""Readers of posed RGB(-D) sequences; each yields `eprecon.data.frames.Frame`s.

`open_sequence(path)` tells the format from the layout and returns the matching reader:

| format    | reader              | world up  | metric | depth      |
|-----------|---------------------|-----------|--------|------------|
| scannet   | `ScanNetReader`     | +z        | yes    | mm png     |
| redwood   | `RedwoodReader`     | +y (ICL)  | yes    | mm png     |
| tum       | `TumReader`         | unknown   | yes    | png / 5000 |
| 7scenes   | `SevenScenesReader` | unknown   | yes    | mm png     |
| colmap    | `ColmapReader`      | unknown   | no     | none       |
| video     | `VideoReader`       | unknown   | poses' | none       |

Every reader is lazy (images are decoded while iterating), validates the layout and all
poses when opened (`DataError` naming file and line), takes `stride`, `max_frames`,
`load_depth`, `load_labels` and `up_axis`, and reports what it skipped in `summary()`.
"""

from __future__ import annotations

from pathlib import Path

from eprecon.data.frames import DataError
from eprecon.data.readers.colmap import ColmapReader, looks_like_colmap
from eprecon.data.readers.common import (
    UP_AXES,
    ReadSummary,
    SequenceReader,
    parse_intrinsics,
    z_up_from_axis,
    z_up_rotation,
)
from eprecon.data.readers.redwood import RedwoodReader, looks_like_redwood, parse_log
from eprecon.data.readers.scannet import (
    ScanNetLabelMap,
    ScanNetReader,
    looks_like_scannet,
    read_label_map,
)
from eprecon.data.readers.seven_scenes import SevenScenesReader, looks_like_seven_scenes
from eprecon.data.readers.tum import (
    TumReader,
    interpolate_poses,
    looks_like_tum,
    parse_tum_trajectory,
    tum_camera,
)
from eprecon.data.readers.video import VideoReader, looks_like_video
from eprecon.geometry.floor import camera_up_estimate

__all__ = [
    "FORMATS",
    "UP_AXES",
    "ColmapReader",
    "ReadSummary",
    "RedwoodReader",
    "ScanNetLabelMap",
    "ScanNetReader",
    "SequenceReader",
    "SevenScenesReader",
    "TumReader",
    "VideoReader",
    "camera_up_estimate",
    "detect_format",
    "interpolate_poses",
    "looks_like_video",
    "open_sequence",
    "parse_intrinsics",
    "parse_log",
    "parse_tum_trajectory",
    "read_label_map",
    "tum_camera",
    "z_up_from_axis",
    "z_up_rotation",
]

FORMATS = ("scannet", "redwood", "tum", "7scenes", "colmap", "video")


def _reader_class(fmt: str) -> type[SequenceReader]:
    return {"scannet": ScanNetReader, "redwood": RedwoodReader, "tum": TumReader,
            "7scenes": SevenScenesReader, "colmap": ColmapReader, "video": VideoReader}[fmt]


def detect_format(path: str | Path) -> str:
    """The format of a sequence path, one of `FORMATS`.

    Checked in this order, first match wins: a file -> "video"; a folder with rgb.txt ->
    "tum"; cameras.bin/txt (itself or in sparse/0, sparse) -> "colmap"; a .log with a
    colour folder -> "redwood"; frame-*.color.png with poses (or seq-XX folders of them)
    -> "7scenes"; colour images with poses in a ScanNet layout -> "scannet".

    Raises:
        DataError: a missing path, or a folder in none of these layouts.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(path, "does not exist")
    if path.is_file():
        return "video"
    checks = (("tum", looks_like_tum), ("colmap", looks_like_colmap),
              ("redwood", looks_like_redwood), ("7scenes", looks_like_seven_scenes),
              ("scannet", looks_like_scannet))
    for fmt, looks_like in checks:
        if looks_like(path):
            return fmt
    raise DataError(path, "cannot tell the sequence format: expected rgb.txt (TUM), "
                          "sparse/0/cameras.bin|txt (COLMAP), a .log with color/ (Redwood), "
                          "frame-*.color.png + .pose.txt (7-Scenes) or color/ + pose/ "
                          "(ScanNet), or a video file")


def open_sequence(path: str | Path, format: str | None = None, **options: object
                  ) -> SequenceReader:
    """Open a sequence, telling its format from the layout unless `format` is given.

    Args:
        path: a dataset folder or a video file.
        format: one of `FORMATS` to skip detection.
        **options: passed to the reader: `stride`, `max_frames`, `load_depth`,
            `load_labels`, `up_axis` for all, plus the reader's own (e.g. `intrinsics`,
            `poses` for video, `sequence` for 7-Scenes).
    """
    fmt = format or detect_format(path)
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    return _reader_class(fmt)(path, **options)
