"""TUM RGB-D sequences: `rgb.txt`, `depth.txt`, `groundtruth.txt` and the image folders.

`rgb.txt` / `depth.txt` list `timestamp filename` per line; `groundtruth.txt` lists
`timestamp tx ty tz qx qy qz qw`, the colour camera's pose in the motion-capture world
(camera-to-world, metres); `#` starts a comment. Each colour frame takes the nearest depth
image within `tolerance_s` and a pose interpolated (linear position, slerp rotation)
between the two ground-truth stamps around it (ground truth runs at 100 Hz, the camera at
30 Hz); frames without either are skipped and counted. Depth png / 5000 = metres; depth is
pre-registered to colour, so both use the colour intrinsics.

Intrinsics: TUM's published calibration of the freiburg1/2/3 Kinects, picked by the
folder's name, or `intrinsics=`. The images are not undistorted: freiburg1/2 have notable
radial distortion (the coefficients are in `tum_camera`), freiburg3 none.

Gravity: unknown. The world is the motion-capture system's frame, whose axes are not tied
to gravity in any documented way, so `up_axis` is "unknown" (z_up_from_world identity).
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
    parse_intrinsics,
    probe_size,
    read_numbers,
    validated_pose,
)
from eprecon.geometry.camera import Intrinsics

log = logging.getLogger(__name__)

# A quaternion this far from unit norm is a corrupt line rather than rounding in the file.
_QUAT_NORM_TOL = 1e-2


def tum_camera(name: str) -> tuple[Intrinsics, tuple[float, ...]] | None:
    """TUM's published colour calibration for a sequence name containing "freiburg1/2/3"
    (or "fr1/2/3").

    Returns:
        (640x480 intrinsics, OpenCV distortion (k1, k2, p1, p2, k3)), or None when the
        name names no freiburg camera.
    """
    published = {
        "freiburg1": ((517.306408, 516.469215, 318.643040, 255.313989),
                      (0.262383, -0.953104, -0.005358, 0.002628, 1.163314)),
        "freiburg2": ((520.908620, 521.007327, 325.141442, 249.701764),
                      (0.231222, -0.784899, -0.003257, -0.000105, 0.917205)),
        "freiburg3": ((535.4, 539.2, 320.1, 247.6), (0.0, 0.0, 0.0, 0.0, 0.0)),
    }
    m = re.search(r"(?<![a-z])(?:freiburg|fr)_?([123])(?![0-9])", name.lower())
    if m is None:
        return None
    k, dist = published[f"freiburg{m.group(1)}"]
    return Intrinsics(*k, 640, 480), dist


# --------------------------------------------------------------------------- parsers


def parse_tum_list(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """Parse `rgb.txt` / `depth.txt`.

    Returns:
        stamps: (N,) float64 seconds; names: N file names relative to the list's folder.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as err:
        raise DataError(path, "file is missing") from err
    stamps, names = [], []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 2:
            raise DataError(path, f"expected 'timestamp filename', got {line[:60]!r}", line=n)
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise DataError(path, f"bad timestamp {parts[0]!r}", line=n) from None
        names.append(parts[1])
    return np.array(stamps, dtype=np.float64), names


def quat_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 3, 3) float64 rotation matrices of (..., 4) unit quaternions (x, y, z, w)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty((*q.shape[:-1], 3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def slerp(q0: np.ndarray, q1: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions on the short arc from q0 (N, 4) to q1 (N, 4) at alpha (N,)."""
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.array(q1, dtype=np.float64)
    a = np.asarray(alpha, dtype=np.float64)[:, None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    # q and -q are the same rotation; flipping takes the short way round.
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-6
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(near, a, np.sin(a * theta) / safe)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def parse_tum_trajectory(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Parse a TUM trajectory (`timestamp tx ty tz qx qy qz qw` per line).

    Returns:
        stamps: (M,) float64 seconds, increasing (lines are sorted by time).
        positions: (M, 3) float64 metres; quats: (M, 4) float64 unit (x, y, z, w).
    Raises:
        DataError: a line without 8 numbers, non-finite values or a quaternion far from
            unit norm ("pose is not a rigid transform"), naming the line.
    """
    path = Path(path)
    rows = read_numbers(path)
    data = []
    for line, values in rows:
        if len(values) != 8:
            raise DataError(path, f"expected 8 numbers (timestamp tx ty tz qx qy qz qw), "
                                  f"got {len(values)}", line=line)
        v = np.array(values)
        if not np.isfinite(v).all():
            raise DataError(path, "pose is not a rigid transform: it holds non-finite values "
                                  "(nan/inf)", line=line)
        norm = float(np.linalg.norm(v[4:]))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise DataError(path, f"pose is not a rigid transform: its quaternion has norm "
                                  f"{norm:.4f} (expected 1)", line=line)
        data.append(v)
    if not data:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4))
    arr = np.array(data)
    arr = arr[np.argsort(arr[:, 0], kind="stable")]
    quats = arr[:, 4:] / np.linalg.norm(arr[:, 4:], axis=1, keepdims=True)
    return arr[:, 0], arr[:, 1:4], quats


def _neighbours(query: np.ndarray, stamps: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Indices of the stamps just before (< t) and at-or-after (>= t) each query time and
    the distances to them (inf where there is no such stamp)."""
    m = len(stamps)
    right = np.searchsorted(stamps, query)
    left = right - 1
    rc = np.clip(right, 0, m - 1)
    lc = np.clip(left, 0, m - 1)
    dr = np.where(right < m, stamps[rc] - query, np.inf)
    dl = np.where(left >= 0, query - stamps[lc], np.inf)
    return lc, rc, dl, dr


def nearest_within(query: np.ndarray, stamps: np.ndarray, tolerance_s: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest stamp to each query time.

    Args:
        query: (N,) float64 seconds; stamps: (M,) float64 seconds, increasing.
    Returns:
        index: (N,) int64 into `stamps` (0 where none); ok: (N,) bool, within tolerance.
    """
    query = np.asarray(query, dtype=np.float64)
    if len(stamps) == 0:
        return np.zeros(len(query), dtype=np.int64), np.zeros(len(query), dtype=bool)
    lc, rc, dl, dr = _neighbours(query, stamps)
    index = np.where(dl < dr, lc, rc).astype(np.int64)
    return index, np.minimum(dl, dr) <= tolerance_s


def interpolate_poses(stamps: np.ndarray, positions: np.ndarray, quats: np.ndarray,
                      query: np.ndarray, tolerance_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses at query times from a time-stamped trajectory.

    A query takes the pose interpolated between the stamps on either side of it when both
    are within `tolerance_s` (linear in position, slerp in rotation), the nearest stamp's
    pose when only that one is (at the ends, or beside a gap in the trajectory), and no
    pose otherwise. Nothing is extrapolated.

    Args:
        stamps: (M,) float64 seconds, increasing; positions: (M, 3); quats: (M, 4) x, y, z, w.
        query: (N,) float64 seconds.
    Returns:
        world_from_cam: (N, 4, 4) float64 (identity where not ok); ok: (N,) bool.
    """
    query = np.asarray(query, dtype=np.float64)
    out = np.tile(np.eye(4), (len(query), 1, 1))
    if len(stamps) == 0 or len(query) == 0:
        return out, np.zeros(len(query), dtype=bool)
    lc, rc, dl, dr = _neighbours(query, stamps)
    ok = np.minimum(dl, dr) <= tolerance_s
    # dr == 0 is an exact hit: nothing to interpolate.
    both = (dl <= tolerance_s) & (dr <= tolerance_s) & (dr > 0)
    nearest = np.where(dl < dr, lc, rc)
    alpha = np.where(both, dl / np.where(both, dl + dr, 1.0), 0.0)
    i0 = np.where(both, lc, nearest)
    i1 = np.where(both, rc, nearest)
    out[:, :3, :3] = quat_to_matrix(slerp(quats[i0], quats[i1], alpha))
    out[:, :3, 3] = (1.0 - alpha)[:, None] * positions[i0] + alpha[:, None] * positions[i1]
    out[~ok] = np.eye(4)
    return out, ok


def looks_like_tum(path: Path) -> bool:
    return path.is_dir() and (path / "rgb.txt").is_file() and (
        (path / "depth.txt").is_file() or (path / "groundtruth.txt").is_file())


# --------------------------------------------------------------------------- reader


class TumReader(SequenceReader):
    """A TUM RGB-D sequence folder (see the module docstring).

    Args:
        path: the folder holding rgb.txt.
        intrinsics: overrides the freiburg calibration (anything `parse_intrinsics` takes);
            needed when the folder's name names no freiburg camera.
        tolerance_s: how far a depth image or ground-truth stamp may be from a colour
            frame's stamp (TUM's associate.py uses 0.02 s).
        depth_units_per_m: depth value of one metre (5000 for TUM).

    Frame timestamps are TUM's (seconds since the Unix epoch). Without groundtruth.txt
    (TUM's validation sequences) frames carry no pose.
    """

    format_name = "tum"

    def __init__(self, path: str | Path, *, intrinsics: object = None,
                 tolerance_s: float = 0.02, stride: int = 1, max_frames: int | None = None,
                 load_depth: bool = True, load_labels: bool = True,
                 depth_units_per_m: float = 5000.0, up_axis: str | None = None) -> None:
        super().__init__(path, stride=stride, max_frames=max_frames, load_depth=load_depth,
                         load_labels=load_labels, up_axis=up_axis)
        folder = self.path
        if not folder.is_dir():
            raise DataError(folder, "a TUM sequence must be a folder")
        self._set_up_axis("unknown")
        self.depth_units_per_m = float(depth_units_per_m)
        self.tolerance_s = float(tolerance_s)

        rgb_stamps, rgb_names = parse_tum_list(folder / "rgb.txt")
        if len(rgb_names) == 0:
            raise DataError(folder / "rgb.txt", "lists no images")
        order = np.argsort(rgb_stamps, kind="stable")
        rgb_stamps = rgb_stamps[order]
        rgb_paths = [folder / rgb_names[i] for i in order]
        if len(rgb_stamps) > 1:
            dt = float(np.median(np.diff(rgb_stamps)))
            self.fps = 1.0 / dt if dt > 0 else 30.0

        depth_paths: list[Path] | None = None
        depth_ok = np.ones(len(rgb_stamps), dtype=bool)
        if load_depth:
            d_stamps, d_names = parse_tum_list(folder / "depth.txt")
            d_order = np.argsort(d_stamps, kind="stable")
            d_stamps = d_stamps[d_order]
            idx, depth_ok = nearest_within(rgb_stamps, d_stamps, self.tolerance_s)
            depth_paths = [folder / d_names[d_order[i]] for i in idx] if len(d_stamps) else []

        gt = folder / "groundtruth.txt"
        if gt.is_file():
            stamps, positions, quats = parse_tum_trajectory(gt)
            poses, pose_ok = interpolate_poses(stamps, positions, quats, rgb_stamps,
                                               self.tolerance_s)
        else:
            log.warning("%s: no groundtruth.txt; frames carry no pose", folder)
            self._notes.append("no groundtruth.txt: no poses")
            self.has_poses = False
            poses, pose_ok = None, np.ones(len(rgb_stamps), dtype=bool)

        missing = next((p for p in rgb_paths if not p.is_file()), None)
        if missing is not None:
            raise DataError(missing, "listed in rgb.txt but missing")
        if depth_paths:
            missing = next((p for p in set(depth_paths) if not p.is_file()), None)
            if missing is not None:
                raise DataError(missing, "listed in depth.txt but missing")
        size = probe_size(rgb_paths)
        if size is None:
            raise DataError(folder, "none of the first colour images can be decoded")
        if intrinsics is not None:
            self.intrinsics = parse_intrinsics(intrinsics, *size)
        else:
            camera = tum_camera(folder.resolve().name)
            if camera is None:
                raise DataError(folder, "cannot tell the camera: the folder's name has no "
                                        "freiburg1/2/3; pass intrinsics=")
            self.intrinsics = parse_intrinsics(camera[0], *size)
        if load_depth:
            self.depth_intrinsics = self.intrinsics

        tol_ms = f"{self.tolerance_s * 1000:g} ms"
        records = []
        for i in self._select(range(len(rgb_stamps))):
            if not depth_ok[i]:
                self._open_skips.add(f"no depth image within {tol_ms}", rgb_paths[i])
                continue
            if not pose_ok[i]:
                self._open_skips.add(f"no ground-truth pose within {tol_ms}", rgb_paths[i])
                continue
            records.append(FrameRecord(
                frame_id=i, timestamp_s=float(rgb_stamps[i]), color=rgb_paths[i],
                world_from_cam=None if poses is None else validated_pose(
                    poses[i], gt, None),
                depth=None if depth_paths is None else depth_paths[i],
            ))
        self._set_records(records)
