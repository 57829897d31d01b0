"""ScanNet scenes as exported from .sens files.

Layouts accepted (frame numbers are sorted numerically, "2" before "10"):
- folders: `color/{i}.jpg`, `depth/{i}.png`, `pose/{i}.txt`, `intrinsic/intrinsic_color.txt`,
  `intrinsic/intrinsic_depth.txt` (the SensReader export; also `intrinsics_color.txt`
  next to the folders, as in scannet_frames_25k);
- one folder of `frame-XXXXXX.color.jpg`, `frame-XXXXXX.depth.png`, `frame-XXXXXX.pose.txt`;
- one folder of `color_{i}.jpg`, `depth_{i}.png`, `pose_{i}.txt` (or `-` separators).

Depth is uint16 millimetres; poses are camera-to-world 4x4 in metres with OpenCV camera
axes; the world is z-up (ScanNet aligns scans to gravity). Colour (1296x968) and depth
(640x480) have their own intrinsics; both use the same pose (ScanNet's exports register
depth to colour, extrinsics identity). Frames whose pose is -inf/nan (tracking lost) are
skipped with a warning.

Optional labels: `label/` or `label-filt/` (semantic) and `instance/` or `instance-filt/`
(per-frame instance ids). ScanNet writes semantic images in ScanNet label ids; when a
`scannetv2-labels.combined.tsv` is in the scene folder or its parent they are mapped to
NYU40 ids (see `semantic_ids`).
"""

from __future__ import annotations

import csv
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eprecon.data.frames import DataError
from eprecon.data.readers.common import (
    FrameRecord,
    SequenceReader,
    first_existing,
    numbered_files,
    probe_size,
    read_matrix,
    validated_pose,
)
from eprecon.geometry.camera import Intrinsics

log = logging.getLogger(__name__)

LABEL_TSV = "scannetv2-labels.combined.tsv"

_IMG = r"(?:jpg|jpeg|png)"
# (folder name or None for the scene folder itself, file name pattern) per role, tried in
# order; the first that matches any file wins.
_LAYOUTS: dict[str, list[tuple[str | None, str]]] = {
    "color": [("color", rf"(?P<n>\d+)\.{_IMG}"), (None, rf"frame-(?P<n>\d+)\.color\.{_IMG}"),
              (None, rf"colou?r[_-](?P<n>\d+)\.{_IMG}")],
    "depth": [("depth", r"(?P<n>\d+)\.png"), (None, r"frame-(?P<n>\d+)\.depth\.png"),
              (None, r"depth[_-](?P<n>\d+)\.png")],
    "pose": [("pose", r"(?P<n>\d+)\.txt"), (None, r"frame-(?P<n>\d+)\.pose\.txt"),
             (None, r"pose[_-](?P<n>\d+)\.txt")],
    "semantic": [("label-filt", r"(?P<n>\d+)\.png"), ("label", r"(?P<n>\d+)\.png"),
                 (None, r"frame-(?P<n>\d+)\.label\.png"), (None, r"label[_-](?P<n>\d+)\.png")],
    "instance": [("instance-filt", r"(?P<n>\d+)\.png"), ("instance", r"(?P<n>\d+)\.png"),
                 (None, r"frame-(?P<n>\d+)\.instance\.png"),
                 (None, r"instance[_-](?P<n>\d+)\.png")],
}
_INTRINSIC_NAMES = {
    "color": ["intrinsic/intrinsic_color.txt", "intrinsic_color.txt", "intrinsics_color.txt"],
    "depth": ["intrinsic/intrinsic_depth.txt", "intrinsic_depth.txt", "intrinsics_depth.txt"],
}


# --------------------------------------------------------------------------- label map


@dataclass(frozen=True)
class ScanNetLabelMap:
    """ScanNet's category table (`scannetv2-labels.combined.tsv`).

    Attributes:
        raw_to_nyu40: raw category name (as in the scans' aggregation files) -> NYU40 id.
        id_to_nyu40: ScanNet label id (the values of its label images) -> NYU40 id.
        nyu40_names: NYU40 id -> class name, where the table gives it.
        source: the file parsed.
    """

    raw_to_nyu40: dict[str, int]
    id_to_nyu40: dict[int, int]
    nyu40_names: dict[int, str]
    source: str

    def nyu40_of(self, raw_category: str) -> int:
        """NYU40 id of a raw category name; 0 (unlabelled) when the table lacks it."""
        return self.raw_to_nyu40.get(raw_category, 0)

    def id_lut(self) -> np.ndarray:
        """(65536,) uint16 lookup table from ScanNet label id to NYU40 id (0 elsewhere)."""
        lut = np.zeros(65536, dtype=np.uint16)
        for k, v in self.id_to_nyu40.items():
            if 0 <= k < 65536:
                lut[k] = v
        return lut


def read_label_map(path: str | Path) -> ScanNetLabelMap:
    """Parse `scannetv2-labels.combined.tsv` (tab separated, with a header row).

    Needs the columns `raw_category` and `nyu40id`; uses `id` and `nyu40class` when present.

    Raises:
        DataError: missing file or columns, or a non-integer id (naming the line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise DataError(path, "file is missing") from err
    rows = list(csv.reader(text.splitlines(), delimiter="\t"))
    if not rows:
        raise DataError(path, "empty label table")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in ("raw_category", "nyu40id") if c not in header]
    if missing:
        raise DataError(path, f"label table lacks column(s) {missing}", line=1)
    col = {name: i for i, name in enumerate(header)}
    raw_to, id_to, names = {}, {}, {}
    for line, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) < len(header):
            row = row + [""] * (len(header) - len(row))
        try:
            nyu = int(row[col["nyu40id"]].strip() or 0)
            sid = int(row[col["id"]]) if "id" in col and row[col["id"]].strip() else None
        except ValueError:
            raise DataError(path, "id columns must be integers", line=line) from None
        raw_to[row[col["raw_category"]].strip()] = nyu
        if sid is not None:
            id_to[sid] = nyu
        if "nyu40class" in col and nyu and row[col["nyu40class"]].strip():
            names[nyu] = row[col["nyu40class"]].strip()
    return ScanNetLabelMap(raw_to, id_to, names, str(path))


def find_label_map(scene: Path) -> Path | None:
    """`scannetv2-labels.combined.tsv` in the scene folder or its parent, if any."""
    for folder in (scene, scene.resolve().parent):
        if (folder / LABEL_TSV).is_file():
            return folder / LABEL_TSV
    return None


# --------------------------------------------------------------------------- parsing


def find_role_files(scene: Path, role: str) -> tuple[dict[int, Path], str]:
    """Files of one role ("color", "depth", "pose", "semantic", "instance") by frame number.

    Returns:
        ({frame number: path}, a description of where they were looked for / found).
    """
    tried = []
    for folder, pattern in _LAYOUTS[role]:
        base = scene / folder if folder else scene
        files = numbered_files(base, re.compile(pattern + r"$"))
        where = f"{folder}/" if folder else _readable(pattern)
        if files:
            return files, where
        tried.append(where)
    return {}, " or ".join(tried)


def _readable(pattern: str) -> str:
    """A file pattern as a person writes it: "frame-N.color.jpg" for the regex."""
    text = pattern.replace("(?P<n>\\d+)", "N").replace(_IMG, "jpg").replace("\\.", ".")
    return text.replace("colou?r", "color").replace("[_-]", "_")


def read_scannet_pose(path: Path) -> np.ndarray | None:
    """(4, 4) float64 camera-to-world pose of a ScanNet pose file; None where ScanNet marks
    the frame untracked (any -inf / nan).

    Raises:
        DataError: a malformed file, or a finite matrix that is not rigid (naming the line).
    """
    m, line = read_matrix(path, 4, 4)
    if not np.isfinite(m).all():
        return None
    return validated_pose(m, path, line)


def _read_intrinsic_matrix(path: Path, size: tuple[int, int]) -> Intrinsics:
    """Intrinsics from a ScanNet 4x4 text file for images of `size` (width, height).

    ScanNet's files carry no image size. Exports that resized the images (e.g. colour to
    640x480) often keep the full-resolution matrix; a principal point far from the image
    centre (real cameras keep it within ~10% of it) gives that away, and the matrix is then
    rescaled from the larger size it implies (2 * (c + 0.5) per axis), with a warning.
    """
    m, line = read_matrix(path, 4, 4)
    try:
        width, height = size
        cx, cy = float(m[0, 2]), float(m[1, 2])
        src_w, src_h = round(2 * (cx + 0.5)), round(2 * (cy + 0.5))
        off_centre = (abs(cx + 0.5 - width / 2) > 0.3 * width
                      or abs(cy + 0.5 - height / 2) > 0.3 * height)
        if off_centre and src_w > width and src_h > height:
            log.warning("%s: principal point (%.1f, %.1f) lies outside the %dx%d images; "
                        "taking the matrix as made for %dx%d and rescaling it", path, cx, cy,
                        width, height, src_w, src_h)
            return Intrinsics.from_matrix(torch.from_numpy(m), src_w, src_h).resized(
                width, height)
        return Intrinsics.from_matrix(torch.from_numpy(m), width, height)
    except ValueError as err:
        raise DataError(path, f"bad intrinsics: {err}", line=line) from err


def looks_like_scannet(path: Path) -> bool:
    """Whether `path` is a folder in one of the ScanNet layouts (colour + poses)."""
    if not path.is_dir():
        return False
    color, _ = find_role_files(path, "color")
    pose, _ = find_role_files(path, "pose")
    return bool(color) and bool(pose)


# --------------------------------------------------------------------------- reader


class ScanNetReader(SequenceReader):
    """A ScanNet scene (see the module docstring for layouts).

    Args:
        path: the scene folder.
        stride: read every `stride`-th frame of the scene's numbering.
        max_frames: stop after this many frames.
        load_depth: read depth (needs the depth images and intrinsics).
        load_labels: read label images where the scene has them.
        semantic_ids: "auto" maps label images through the label table when one is found
            (ScanNet's exports hold ScanNet ids) and passes them through otherwise;
            "scannet" requires the table; "nyu40" passes them through (already NYU40).
        fps: nominal frame rate; ScanNet records at 30 Hz (timestamps = frame number / fps).
    """

    format_name = "scannet"

    def __init__(self, path: str | Path, *, stride: int = 1, max_frames: int | None = None,
                 load_depth: bool = True, load_labels: bool = True,
                 semantic_ids: str = "auto", fps: float = 30.0,
                 up_axis: str | None = None) -> None:
        super().__init__(path, stride=stride, max_frames=max_frames, load_depth=load_depth,
                         load_labels=load_labels, up_axis=up_axis)
        if semantic_ids not in ("auto", "scannet", "nyu40"):
            raise ValueError(f"semantic_ids must be auto, scannet or nyu40, got "
                             f"{semantic_ids!r}")
        scene = self.path
        if not scene.is_dir():
            raise DataError(scene, "a ScanNet scene must be a folder")
        self.fps = float(fps)
        self._set_up_axis("+z")
        self.depth_units_per_m = 1000.0

        color, color_where = find_role_files(scene, "color")
        if not color:
            raise DataError(scene, f"no colour images (looked for {color_where})")
        poses_files, pose_where = find_role_files(scene, "pose")
        if not poses_files:
            raise DataError(scene, f"no pose files (looked for {pose_where})")
        if len(poses_files) != len(color):
            raise DataError(scene, f"{len(color)} colour images but {len(poses_files)} pose "
                                   f"files ({pose_where})")
        missing = sorted(set(color) - set(poses_files))
        if missing:
            raise DataError(scene, f"no pose file for frame {missing[0]} "
                                   f"({len(missing)} frames lack one)")
        depth: dict[int, Path] = {}
        if load_depth:
            depth, depth_where = find_role_files(scene, "depth")
            if not depth:
                raise DataError(scene, f"no depth images (looked for {depth_where}); pass "
                                       f"load_depth=False to read colour only")
            if len(depth) != len(color):
                raise DataError(scene, f"{len(color)} colour images but {len(depth)} depth "
                                       f"images ({depth_where})")

        k_path = first_existing(scene, _INTRINSIC_NAMES["color"])
        if k_path is None:
            raise DataError(scene, "missing colour intrinsics "
                                   f"({' or '.join(_INTRINSIC_NAMES['color'])})")
        size = probe_size(list(color.values()))
        if size is None:
            raise DataError(scene, "none of the first colour images can be decoded")
        self.intrinsics = _read_intrinsic_matrix(k_path, size)
        dk_path = first_existing(scene, _INTRINSIC_NAMES["depth"])
        if depth:
            if dk_path is None:
                raise DataError(scene, "missing depth intrinsics "
                                       f"({' or '.join(_INTRINSIC_NAMES['depth'])})")
            dsize = probe_size(list(depth.values()))
            if dsize is None:
                raise DataError(scene, "none of the first depth images can be decoded")
            self.depth_intrinsics = _read_intrinsic_matrix(dk_path, dsize)

        tsv = find_label_map(scene)
        self.label_map: ScanNetLabelMap | None = read_label_map(tsv) if tsv else None
        semantic: dict[int, Path] = {}
        instance: dict[int, Path] = {}
        self._lut: np.ndarray | None = None
        if load_labels:
            semantic, _ = find_role_files(scene, "semantic")
            instance, _ = find_role_files(scene, "instance")
            if (semantic or instance) and self.depth_intrinsics is None and dk_path is not None:
                # Labels come out at depth resolution, which needs the depth camera's size.
                dsize = probe_size(list(find_role_files(scene, "depth")[0].values()))
                if dsize is not None:
                    self.depth_intrinsics = _read_intrinsic_matrix(dk_path, dsize)
            if semantic_ids == "scannet" and self.label_map is None:
                raise DataError(scene, f"semantic_ids='scannet' needs {LABEL_TSV} in the scene "
                                       f"folder or its parent")
            if semantic and self.label_map is not None and semantic_ids != "nyu40":
                self._lut = self.label_map.id_lut()
                self._notes.append(f"semantic ids mapped ScanNet -> NYU40 through {tsv}")
            elif semantic:
                self._notes.append("semantic ids taken as NYU40 ids")

        # Every pose is parsed (and checked) up front, also those `stride` leaves out.
        poses = {n: read_scannet_pose(p) for n, p in poses_files.items()}
        records = []
        for n in self._select(list(color)):
            pose = poses[n]
            if pose is None:
                self._open_skips.add("pose is -inf/nan (ScanNet: tracking lost)",
                                     poses_files[n])
                continue
            records.append(FrameRecord(
                frame_id=n, timestamp_s=n / self.fps, color=color[n], world_from_cam=pose,
                depth=depth.get(n), semantic=semantic.get(n), instance=instance.get(n),
            ))
        self._set_records(records)

    def _map_semantic(self, raw: np.ndarray) -> np.ndarray:
        if self._lut is None:
            return raw.astype(np.uint16)
        return self._lut[raw]
