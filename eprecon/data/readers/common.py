"""What every sequence reader shares: the reader base class, image decoding, pose checks,
intrinsics parsing and gravity conventions.

Readers are thin classes over pure parsers: opening a reader validates the layout and
parses every pose (so bad input fails at once), iterating decodes the images one frame at
a time.
"""

from __future__ import annotations

import json
import logging
import math
import re
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from eprecon.data.frames import DataError, Frame
from eprecon.geometry.camera import RIGID_ATOL, Intrinsics, check_rigid

log = logging.getLogger(__name__)

# Skips of one kind are logged at WARNING this many times per iteration, then at DEBUG,
# so a sequence with thousands of bad frames does not bury the log.
_WARN_LIMIT = 5

UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z", "unknown")


# --------------------------------------------------------------------------- summary


@dataclass(frozen=True)
class ReadSummary:
    """What a reader found and did.

    Attributes:
        format: the reader's format name, e.g. "scannet".
        name: the sequence's name.
        frames_listed: frames the dataset lists, before `stride` and `max_frames`.
        frames_selected: frames `stride` chose, before any were skipped.
        frames_read: frames yielded by the latest iteration (0 before any).
        skipped: reason -> number of selected frames dropped for it, at open (bad or
            missing poses) and during the latest iteration (unreadable images).
        notes: facts worth knowing about the data (defaults used, ids mapped, ...).
    """

    format: str
    name: str
    frames_listed: int
    frames_selected: int
    frames_read: int
    skipped: dict[str, int]
    notes: tuple[str, ...] = ()

    @property
    def frames_skipped(self) -> int:
        return sum(self.skipped.values())

    def __str__(self) -> str:
        why = ", ".join(f"{n} {reason}" for reason, n in sorted(self.skipped.items()))
        text = (f"{self.format} '{self.name}': {self.frames_read} frames read of "
                f"{self.frames_selected} selected ({self.frames_listed} listed); "
                f"{self.frames_skipped} skipped" + (f" ({why})" if why else ""))
        return text + "".join(f"; {n}" for n in self.notes)


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class FrameRecord:
    """One frame as listed at open, before any image is read.

    Attributes:
        frame_id: the frame's number in the dataset's own naming (not the output index).
        timestamp_s: capture time, seconds.
        color: colour image file.
        world_from_cam: (4, 4) float64 rigid pose, metres (dataset units), or None.
        depth / semantic / instance: image files, or None when absent or not wanted.
        intrinsics: overrides the reader's colour intrinsics for this frame (multi-camera
            models), or None.
        camera_key: which of the reader's per-camera undistortion maps applies, if any.
    """

    frame_id: int
    timestamp_s: float
    color: Path
    world_from_cam: np.ndarray | None = None
    depth: Path | None = None
    semantic: Path | None = None
    instance: Path | None = None
    intrinsics: Intrinsics | None = None
    camera_key: int | None = None


@dataclass
class _SkipLog:
    """Per-reason skip counts with rate-limited warnings."""

    counts: Counter = field(default_factory=Counter)

    def add(self, reason: str, source: object, n: int = 1) -> None:
        self.counts[reason] += n
        level = logging.WARNING if self.counts[reason] <= _WARN_LIMIT else logging.DEBUG
        log.log(level, "skipping %s: %s", source, reason)
        if self.counts[reason] == _WARN_LIMIT:
            log.warning("further '%s' skips are logged at DEBUG level only", reason)


# --------------------------------------------------------------------------- base class


class SequenceReader:
    """Base of all readers: options, planning, iteration and the summary.

    Subclasses parse their layout in `__init__` and call `_set_records`; the base then
    iterates the records, decoding images lazily. Subclasses that are not file based
    (video) override `__iter__`.

    Public attributes:
        path: what was opened.
        name: the sequence's name.
        fps: frames per second (nominal where the data has no timestamps).
        up_axis: the world axis pointing up, one of `UP_AXES` ("unknown" where gravity
            is not known: the world frame is camera- or tracker-defined).
        z_up_from_world: (4, 4) float64 rotation taking world coordinates to a frame
            whose +z is up (identity where the up axis is +z or unknown).
        intrinsics: of the colour images (of the first frame for multi-camera data).
        depth_intrinsics: of the depth maps, or None without depth.
        has_poses: whether frames carry `world_from_cam`.
        metric_scale: whether poses (and depth) are in metres.
    """

    format_name = "sequence"

    def __init__(self, path: str | Path, *, stride: int = 1, max_frames: int | None = None,
                 load_depth: bool = True, load_labels: bool = True,
                 up_axis: str | None = None) -> None:
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        if max_frames is not None and (not isinstance(max_frames, int) or max_frames < 0):
            raise ValueError(f"max_frames must be None or an integer >= 0, got {max_frames!r}")
        if up_axis is not None and up_axis not in UP_AXES:
            raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}")
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(self.path, "does not exist")
        self.name = self.path.stem if self.path.is_file() else self.path.resolve().name
        self.stride = stride
        self.max_frames = max_frames
        self.load_depth = load_depth
        self.load_labels = load_labels
        self.fps = 30.0
        self.up_axis = "unknown"
        self._up_axis_override = up_axis
        self.intrinsics: Intrinsics | None = None
        self.depth_intrinsics: Intrinsics | None = None
        self.has_poses = True
        self.metric_scale = True
        self.depth_units_per_m = 1000.0
        self.depth_invalid_value: int | None = None
        self._records: list[FrameRecord] = []
        self._frames_listed = 0
        self._open_skips = _SkipLog()
        self._iter_skips = _SkipLog()
        self._frames_read = 0
        self._notes: list[str] = []

    # -- set-up helpers for subclasses

    def _set_up_axis(self, default: str) -> None:
        self.up_axis = self._up_axis_override or default

    def _select(self, items: Sequence) -> list:
        """Every `stride`-th item of the dataset's listing."""
        self._frames_listed = len(items)
        return list(items[:: self.stride])

    def _set_records(self, records: list[FrameRecord]) -> None:
        self._records = records

    # -- public API

    @property
    def z_up_from_world(self) -> np.ndarray:
        return z_up_from_axis(self.up_axis)

    @property
    def timestamps(self) -> np.ndarray:
        """(len(self),) float64 seconds of the frames iteration will try, in order."""
        return np.array([r.timestamp_s for r in self._records[: len(self)]], dtype=np.float64)

    @property
    def poses(self) -> np.ndarray | None:
        """(len(self), 4, 4) float64 world_from_cam of the frames iteration will try, parsed
        at open (no image is read); None when the sequence has no poses."""
        records = self._records[: len(self)]
        if not self.has_poses or any(r.world_from_cam is None for r in records):
            return None
        return np.stack([r.world_from_cam for r in records]) if records else np.zeros(
            (0, 4, 4))

    def __len__(self) -> int:
        """Frames iteration will yield unless images turn out unreadable."""
        n = len(self._records)
        return n if self.max_frames is None else min(n, self.max_frames)

    def summary(self) -> ReadSummary:
        skipped = Counter(self._open_skips.counts)
        skipped.update(self._iter_skips.counts)
        return ReadSummary(
            format=self.format_name, name=self.name, frames_listed=self._frames_listed,
            frames_selected=len(self._records) + sum(self._open_skips.counts.values()),
            frames_read=self._frames_read, skipped=dict(skipped), notes=tuple(self._notes),
        )

    def _reset_iteration(self) -> None:
        self._iter_skips = _SkipLog()
        self._frames_read = 0

    def __iter__(self) -> Iterator[Frame]:
        self._reset_iteration()
        for record in self._records:
            # max_frames counts yielded frames, so unreadable ones are replaced by later ones.
            if self.max_frames is not None and self._frames_read >= self.max_frames:
                return
            frame = self._load(record, self._frames_read)
            if frame is not None:
                self._frames_read += 1
                yield frame

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({str(self.path)!r}, frames={len(self)}, "
                f"up_axis={self.up_axis!r})")

    # -- per-frame loading (file-based readers)

    def _color(self, record: FrameRecord) -> np.ndarray | None:
        """(H, W, 3) uint8 RGB of a record, or None when unreadable."""
        return read_rgb(record.color)

    def _load(self, record: FrameRecord, index: int) -> Frame | None:
        image = self._color(record)
        if image is None:
            self._iter_skips.add("unreadable colour image", record.color)
            return None
        k = record.intrinsics or self.intrinsics
        assert k is not None
        if (image.shape[1], image.shape[0]) != (k.width, k.height):
            self._iter_skips.add("colour image size differs from the sequence's",
                                 f"{record.color} ({image.shape[1]}x{image.shape[0]}, "
                                 f"expected {k.width}x{k.height})")
            return None
        depth = None
        dk = self.depth_intrinsics
        if record.depth is not None:
            depth = read_depth(record.depth, self.depth_units_per_m, self.depth_invalid_value)
            if depth is None:
                self._iter_skips.add("unreadable depth image", record.depth)
                return None
            dk = dk or k
            if depth.shape != (dk.height, dk.width):
                self._iter_skips.add("depth image size differs from the sequence's",
                                     record.depth)
                return None
        semantic = instance = None
        label_size = (dk.width, dk.height) if dk is not None else (k.width, k.height)
        if record.semantic is not None:
            semantic = read_label(record.semantic, label_size)
            if semantic is None:
                self._iter_skips.add("unreadable label image", record.semantic)
                return None
            semantic = self._map_semantic(semantic)
        if record.instance is not None:
            instance = read_label(record.instance, label_size)
            if instance is None:
                self._iter_skips.add("unreadable instance image", record.instance)
                return None
            instance = instance.astype(np.int32)
        return Frame(
            index=index, timestamp_s=record.timestamp_s, image=image, intrinsics=k,
            world_from_cam=None if record.world_from_cam is None
            else record.world_from_cam.copy(),
            depth_m=depth, depth_intrinsics=dk if (depth is not None or semantic is not None
                                                   or instance is not None) else None,
            semantic=semantic, instance=instance, source=str(record.color),
            extras={"frame_id": record.frame_id},
        )

    def _map_semantic(self, raw: np.ndarray) -> np.ndarray:
        """(H, W) uint16 semantic ids of a label image; identity unless overridden."""
        return raw.astype(np.uint16)

    def nyu40_ids(self, raw: np.ndarray) -> np.ndarray:
        """(H, W) uint16 NYU40 ids of a raw label image of this sequence (the layout's
        own ids mapped, e.g. through ScanNet's label table)."""
        return self._map_semantic(raw)


# --------------------------------------------------------------------------- images


def _bytes_complete(data: bytes) -> bool:
    """False for JPEG/PNG files cut short (older OpenCV decodes those partially, silently)."""
    if data[:2] == b"\xff\xd8":
        return data.rfind(b"\xff\xd9", max(0, len(data) - 4096)) >= 0
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return data.rfind(b"IEND", max(0, len(data) - 64)) >= 0
    return True


def decode_image(path: Path, flags: int) -> np.ndarray | None:
    """The decoded image at `path` (OpenCV layout), or None when missing or corrupt."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    if not data or not _bytes_complete(data):
        return None
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    return image


def read_rgb(path: Path) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB, or None when unreadable."""
    image = decode_image(path, cv2.IMREAD_COLOR)
    if image is None or image.ndim != 3 or image.dtype != np.uint8:
        return None
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def read_depth(path: Path, units_per_m: float, invalid_value: int | None = None
               ) -> np.ndarray | None:
    """(H, W) float32 metres of a uint16 depth image, 0 = no measurement; None if unreadable.

    Args:
        units_per_m: stored value of one metre (1000 for millimetres, 5000 for TUM).
        invalid_value: a stored value meaning "no measurement" besides 0 (7-Scenes: 65535).
    """
    raw = decode_image(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
        return None
    depth = raw.astype(np.float32) / np.float32(units_per_m)
    if invalid_value is not None:
        depth[raw == invalid_value] = 0.0
    return depth


def read_label(path: Path, size: tuple[int, int]) -> np.ndarray | None:
    """(H, W) integer label image resized to `size` = (width, height) by nearest neighbour
    (labels are ids: interpolating them would invent classes); None when unreadable."""
    raw = decode_image(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
        return None
    if (raw.shape[1], raw.shape[0]) != size:
        raw = cv2.resize(raw, size, interpolation=cv2.INTER_NEAREST)
    return raw


def probe_size(paths: Sequence[Path], flags: int = cv2.IMREAD_UNCHANGED
               ) -> tuple[int, int] | None:
    """(width, height) of the first decodable image among `paths[:8]`, or None."""
    for path in paths[:8]:
        image = decode_image(path, flags)
        if image is not None:
            return image.shape[1], image.shape[0]
    return None


# --------------------------------------------------------------------------- file listing


_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that orders embedded numbers numerically ("2" before "10")."""
    return tuple(int(p) if p.isdigit() else p for p in _DIGITS.split(name))


def numbered_files(folder: Path, pattern: re.Pattern) -> dict[int, Path]:
    """Files in `folder` whose name matches `pattern`, keyed by its group "n" as an int.

    Raises:
        DataError: when two files carry the same number (e.g. "1.jpg" and "001.jpg").
    """
    out: dict[int, Path] = {}
    if not folder.is_dir():
        return out
    for path in folder.iterdir():
        m = pattern.match(path.name)
        if m is None:
            continue
        n = int(m.group("n"))
        if n in out:
            raise DataError(path, f"frame number {n} is used twice (also {out[n].name})")
        out[n] = path
    return dict(sorted(out.items()))


def first_existing(base: Path, names: Sequence[str]) -> Path | None:
    for name in names:
        p = base / name
        if p.exists():
            return p
    return None


# --------------------------------------------------------------------------- poses


def _clearly_rigid(m: np.ndarray) -> bool:
    """`check_rigid`'s test in numpy, a little stricter (so that it never passes what
    that rejects): a sequence's every pose is checked as it is opened, and torch's
    overhead on one 4 x 4 matrix was 0.13 ms of a pose file's 0.29 (measured 2026-12-25,
    36 k pose files)."""
    if not np.isfinite(m).all():
        return False
    tol = 0.999 * RIGID_ATOL
    r = m[:3, :3]
    (a, b, c), (d, e, f), (g, h, i) = r.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return bool(abs(det - 1.0) <= tol and np.abs(r @ r.T - np.eye(3)).max() <= tol
                and np.abs(m[3] - (0.0, 0.0, 0.0, 1.0)).max() <= tol)


def non_rigid_reason(matrix: np.ndarray) -> str | None:
    """Why a (4, 4) matrix is not a rigid transform, or None when it is one.

    The verdict is `eprecon.geometry.camera.check_rigid`'s; this adds the detail.
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        return f"expected a 4x4 matrix, got shape {m.shape}"
    if _clearly_rigid(m) or bool(check_rigid(torch.from_numpy(m.copy()))):
        return None
    if not np.isfinite(m).all():
        return "it holds non-finite values (nan/inf)"
    r = m[:3, :3]
    det = float(np.linalg.det(r))
    if det < 0:
        return f"its rotation has determinant {det:.4f} (a reflection)"
    ortho = float(np.abs(r @ r.T - np.eye(3)).max())
    if ortho > 1e-3:
        return f"its rotation is not orthonormal (max |R R^T - I| = {ortho:.3g})"
    if abs(det - 1.0) > 1e-3:
        return f"its rotation has determinant {det:.4f}"
    return f"its last row is {m[3].tolist()}, expected [0, 0, 0, 1]"


def validated_pose(matrix: np.ndarray, path: object, line: int | None) -> np.ndarray:
    """A copy of a (4, 4) pose with its rotation snapped to the nearest rotation matrix.

    Poses pass within `check_rigid`'s tolerance; snapping removes that residue (printed
    files keep ~7 digits) because downstream code inverts poses as R^T.

    Raises:
        DataError: "path:line: pose is not a rigid transform: ..." when it is not one.
    """
    reason = non_rigid_reason(matrix)
    if reason is not None:
        raise DataError(path, f"pose is not a rigid transform: {reason}", line=line)
    out = np.array(matrix, dtype=np.float64)
    u, _, vt = np.linalg.svd(out[:3, :3])
    out[:3, :3] = u @ vt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def read_numbers(path: Path, comment: str = "#") -> list[tuple[int, list[float]]]:
    """Non-empty, non-comment lines of a whitespace/comma separated text file of numbers.

    Text after `comment` on a line is a comment too, and a first line of names alone
    (a header such as `timestamp,tx,ty,tz,qx,qy,qz,qw`: no field a number) is skipped,
    as spreadsheets and other tools write them.

    Returns:
        (line number (1-based), values) per line.
    Raises:
        DataError: when the file is missing or a field is not a number.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as err:
        raise DataError(path, "file is missing") from err
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(path, f"cannot read: {err}") from err
    rows: list[tuple[int, list[float]]] = []
    header_seen = False
    for n, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.split(comment, 1)[0].strip()
        if not stripped:
            continue
        fields = stripped.replace(",", " ").split()
        try:
            rows.append((n, [float(v) for v in fields]))
        except ValueError:
            if not rows and not header_seen and not any(_is_number(v) for v in fields):
                header_seen = True
                continue
            raise DataError(path, f"expected numbers, got {stripped[:60]!r}", line=n) from None
    return rows


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_matrix(path: Path, rows: int = 4, cols: int = 4) -> tuple[np.ndarray, int]:
    """A `rows` x `cols` matrix stored one row per line.

    Returns:
        (rows, cols) float64 matrix, and the line number where it starts.
    """
    lines = read_numbers(path)
    if len(lines) != rows or any(len(v) != cols for _, v in lines):
        shape = [len(v) for _, v in lines]
        raise DataError(path, f"expected {rows} lines of {cols} numbers, got line lengths "
                              f"{shape}", line=lines[0][0] if lines else None)
    return np.array([v for _, v in lines], dtype=np.float64), lines[0][0]


# --------------------------------------------------------------------------- intrinsics


def default_intrinsics(width: int, height: int, hfov_deg: float = 60.0) -> Intrinsics:
    """A guess for an unknown camera: square pixels, centred principal point, `hfov_deg`
    horizontal field of view (60 deg is typical of phone and webcam main cameras)."""
    fx = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return Intrinsics(fx, fx, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


def read_open3d_intrinsics(path: Path) -> Intrinsics:
    """Intrinsics from an Open3D PinholeCameraIntrinsic json.

    Its `intrinsic_matrix` is the 3x3 matrix flattened column-major (Eigen's order), so
    fx, fy, cx, cy sit at positions 0, 4, 6, 7. Open3D's pixel convention is OpenCV's.
    """
    try:
        data = json.loads(Path(path).read_text())
        m = np.array(data["intrinsic_matrix"], dtype=np.float64)
        width, height = int(data["width"]), int(data["height"])
    except FileNotFoundError as err:
        raise DataError(path, "file is missing") from err
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(path, f"not an Open3D camera json "
                              f"(width, height, intrinsic_matrix): {err}") from err
    if m.shape != (9,):
        raise DataError(path, f"intrinsic_matrix must hold 9 numbers, got {m.size}")
    k = m.reshape(3, 3).T
    try:
        return Intrinsics.from_matrix(torch.from_numpy(k), width, height)
    except ValueError as err:
        raise DataError(path, f"bad intrinsics: {err}") from err


def parse_intrinsics(spec: Intrinsics | str | Path | Sequence[float], width: int, height: int
                     ) -> Intrinsics:
    """User-given intrinsics for images of `width` x `height`.

    Args:
        spec: an `Intrinsics` (resized if made for another size); a string
            "fx,fy,cx,cy"; four numbers; or a file: an Open3D camera json (resized to the
            images if its size differs), or a text file holding a 3x3 or 4x4 matrix or
            the four numbers fx fy cx cy (taken as made for these images).
    """
    if isinstance(spec, Intrinsics):
        return spec if (spec.width, spec.height) == (width, height) else spec.resized(
            width, height)
    values: list[float] | None = None
    source: object = "intrinsics"
    if isinstance(spec, str) and not Path(spec).exists():
        try:
            values = [float(v) for v in spec.replace(",", " ").split()]
        except ValueError:
            raise DataError(spec, "intrinsics must be 'fx,fy,cx,cy' or a file") from None
    elif isinstance(spec, (str, Path)):
        source = Path(spec)
        if source.suffix.lower() == ".json":
            k = read_open3d_intrinsics(source)
            if (k.width, k.height) != (width, height):
                log.warning("%s is for %dx%d images; scaling it to %dx%d", source, k.width,
                            k.height, width, height)
                k = k.resized(width, height)
            return k
        values = [v for _, row in read_numbers(source) for v in row]
    else:
        values = [float(v) for v in spec]
    if len(values) not in (4, 9, 16):
        raise DataError(source, f"intrinsics need 4 numbers (fx fy cx cy) or a 3x3/4x4 "
                                f"matrix, got {len(values)} numbers")
    try:
        if len(values) == 4:
            k = Intrinsics(values[0], values[1], values[2], values[3], width, height)
        else:
            n = 3 if len(values) == 9 else 4
            k = Intrinsics.from_matrix(torch.tensor(values, dtype=torch.float64).reshape(n, n),
                                       width, height)
    except ValueError as err:
        raise DataError(source, f"bad intrinsics: {err}") from err
    return _fitted_to_size(k, source)


def intrinsics_for_turned_images(spec: Intrinsics | str | Path | Sequence[float], width: int,
                                 height: int, cw_deg: int) -> tuple[Intrinsics, bool]:
    """User-given intrinsics for `width` x `height` images that are a camera's turned
    `cw_deg` degrees clockwise (a video's rotation flag), and whether they were made for
    the unturned image and turned here (`Intrinsics.rotated`).

    Made for the unturned image: an `Intrinsics` or Open3D json of the unturned size (at
    90 / 270 degrees), or numbers whose principal point is nearer the unturned image's
    centre than the turned one's (at 180 degrees nothing tells them apart: taken as
    given for the turned images).
    """
    if cw_deg % 360 not in (90, 270):
        return parse_intrinsics(spec, width, height), False
    sized = spec if isinstance(spec, Intrinsics) else (
        read_open3d_intrinsics(Path(spec)) if isinstance(spec, (str, Path))
        and Path(spec).suffix.lower() == ".json" and Path(spec).is_file() else None)
    if sized is not None:
        if (sized.width, sized.height) == (height, width) != (width, height):
            return sized.rotated(cw_deg), True
        return parse_intrinsics(sized, width, height), False
    k = parse_intrinsics(spec, width, height)

    def off_centre(w: int, h: int) -> float:
        return abs(k.cx + 0.5 - w / 2) / w + abs(k.cy + 0.5 - h / 2) / h

    if off_centre(height, width) < off_centre(width, height):
        raw = Intrinsics(k.fx, k.fy, k.cx, k.cy, height, width)
        return raw.rotated(cw_deg), True
    return k, False


def _fitted_to_size(k: Intrinsics, source: object) -> Intrinsics:
    """Intrinsics given as numbers, checked against the images they are for.

    A principal point is within a few percent of the image centre on real cameras. One
    that sits at the centre of an image s times as large in both axes (s outside 0.85-1.18)
    says the numbers were made for that size (a 1920 x 1080 calibration for a 1280 x 720
    video): they are scaled to the images, with a warning. A principal point outside the
    image that no such scale explains is an error."""
    w, h = k.width, k.height
    sx, sy = (k.cx + 0.5) / (w / 2), (k.cy + 0.5) / (h / 2)
    scale = (sx + sy) / 2
    if abs(sx - sy) <= 0.05 * max(sx, sy) and not 0.85 <= scale <= 1.18 and scale > 0:
        size = (round(w * scale), round(h * scale))
        log.warning("%s: the principal point (%.1f, %.1f) is the centre of a %dx%d image; "
                    "scaling the intrinsics to the %dx%d images", source, k.cx, k.cy,
                    size[0], size[1], w, h)
        made = Intrinsics(k.fx, k.fy, k.cx, k.cy, *size)
        return made.resized(w, h)
    if not (0 <= k.cx <= w and 0 <= k.cy <= h):
        raise DataError(source, f"the principal point ({k.cx:g}, {k.cy:g}) is outside the "
                                f"{w}x{h} images: intrinsics of another image size?")
    return k


# --------------------------------------------------------------------------- gravity


def z_up_rotation(up: Sequence[float] | np.ndarray) -> np.ndarray:
    """(4, 4) float64 rotation taking the direction `up` (3,) to +z, the smallest one."""
    a = np.asarray(up, dtype=np.float64)
    a = a / np.linalg.norm(a)
    b = np.array([0.0, 0.0, 1.0])
    v = np.cross(a, b)
    c = float(a @ b)
    out = np.eye(4)
    if c < -1.0 + 1e-12:
        # Antiparallel: any half-turn about a horizontal axis works; x keeps it exact.
        out[:3, :3] = np.diag([1.0, -1.0, -1.0])
        return out
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    out[:3, :3] = np.eye(3) + vx + vx @ vx / (1.0 + c)
    return out


def z_up_from_axis(up_axis: str) -> np.ndarray:
    """(4, 4) float64 rotation making `up_axis` ("+y", "-z", ...) +z; identity for
    "unknown"."""
    if up_axis == "unknown":
        return np.eye(4)
    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis must be one of {UP_AXES}, got {up_axis!r}")
    up = np.zeros(3)
    up["xyz".index(up_axis[1])] = 1.0 if up_axis[0] == "+" else -1.0
    return z_up_rotation(up)
