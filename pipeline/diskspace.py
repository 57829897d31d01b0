"""Will the recording fit? An estimate of a run's recording size from its frame count,
checked against the free space of the output folder's disk before anything is written.

The recording grows with the walk: every frame's image and pose, and each keyframe's
depth, voxels and mesh go to the MCAP. Measured 2026-12-23 on 640 x 480 input (a real
kitchen, 100 frames, 48 keyframes: 218 MB of MCAP; a generated walk, 150 frames, 75
keyframes: 315 MB of MCAP, 22 MB of .rrd): about 2.2 MB of MCAP and 0.15 MB of .rrd a
frame. A review recording (`--record review`, 2026-12-24, the same kitchen: 8.2 MB of
MCAP, 13.3 MB of .rrd) takes about 0.1 MB of MCAP a frame. The mesh, summary and other
outputs are small beside it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

MCAP_BYTES_PER_FRAME = 2.2e6
MCAP_REVIEW_BYTES_PER_FRAME = 0.1e6
RRD_BYTES_PER_FRAME = 0.15e6
# Room left beside the estimate: outputs, the partial-recording copy, other writers.
MARGIN = 1.25


class DiskSpaceError(RuntimeError):
    """The output folder's disk cannot hold what the run would write."""


def recording_limits(max_bytes: float | None, rrd: bool, mcap: bool,
                     level: str = "full") -> tuple[int | None, int | None]:
    """`--max-recording-gb` shared between the two files in the ratio they grow by:
    (MCAP bytes, .rrd bytes), None for a file without a limit or not written."""
    if max_bytes is None:
        return None, None
    if max_bytes <= 0:
        raise ValueError(f"max_bytes must be positive, got {max_bytes}")
    per_frame = MCAP_BYTES_PER_FRAME if level == "full" else MCAP_REVIEW_BYTES_PER_FRAME
    rrd_share = RRD_BYTES_PER_FRAME / (RRD_BYTES_PER_FRAME + per_frame) if mcap else 1.0
    rrd_bytes = int(max_bytes * rrd_share) if rrd else None
    mcap_bytes = int(max_bytes) - (rrd_bytes or 0) if mcap else None
    return mcap_bytes, rrd_bytes


def recording_estimate_bytes(frames: int, rrd: bool, mcap: bool,
                             max_bytes: float | None = None, level: str = "full") -> float:
    """The recording's expected size for `frames` input frames (see the module
    docstring) at `level` (`--record`), at most `max_bytes` (`--max-recording-gb`)."""
    per_frame = MCAP_BYTES_PER_FRAME if level == "full" else MCAP_REVIEW_BYTES_PER_FRAME
    need = (frames * per_frame if mcap else 0.0) + \
        (frames * RRD_BYTES_PER_FRAME if rrd else 0.0)
    return need if max_bytes is None else min(need, float(max_bytes))


def _existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_free_space(out: str | Path, frames: int | None, rrd: bool, mcap: bool,
                     max_bytes: float | None = None, level: str = "full") -> float:
    """Raise unless the disk of `out` has room for the recording of `frames` frames.

    Args:
        out: the output folder (it need not exist yet: its nearest existing parent's disk).
        frames: frames the input lists; None (a source that does not say) checks nothing.
    Returns:
        The estimate, bytes (0 when nothing is checked).
    Raises:
        DiskSpaceError: one line with the estimate, the free space and what writes less.
    """
    if not frames or not (rrd or mcap):
        return 0.0
    need = recording_estimate_bytes(frames, rrd, mcap, max_bytes, level)
    free = shutil.disk_usage(_existing(Path(out))).free
    if need * MARGIN > free:
        less = " or ".join(flag for flag, on in (("--max-recording-gb G", True),
                                                 ("--record review", mcap and level == "full"),
                                                 ("--no-mcap", mcap), ("--no-rrd", rrd)) if on)
        raise DiskSpaceError(f"{out}: the recording of {frames} frames needs about "
                             f"{need / 1e9:.1f} GB and the disk has {free / 1e9:.1f} GB free "
                             f"(free some space, or run with {less})")
    return need
