"""The focal length checked against the video before a run: the first frames through the
capture and pose stages, then `eprecon.geometry.selfcal.estimate_focal_scale` on their
keyframes.

Given intrinsics can be wrong (a dataset that lists its depth camera's focal length for
the colour camera, a phone's nominal value), and a wrong focal length biases every
plane-sweep depth and with it the geometry. A run with metric poses (a pose file or the
dataset's own) and monocular depth therefore sweeps its first keyframes at focal
lengths 0.8-1.2x the given one and keeps the most photo-consistent, when it beats the
given one clearly (`FocalSearch.min_gain`); the capture stage then scales every frame's
fx, fy. The estimate costs a few seconds once, before the stream starts.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eprecon.data.keyframes import select_keyframes
from eprecon.geometry.mvs import MvsConfig
from eprecon.geometry.selfcal import FocalEstimate, FocalSearch, estimate_focal_scale
from pipeline.graph import Graph

# Frames read for the estimate: at 30 fps three seconds of video, enough for its first
# keyframes and their sources.
CALIBRATION_FRAMES = 90


@dataclass(frozen=True)
class FocalCheck:
    """What the check found: the estimate, the frames and keyframes it used, and the
    focal length before (pixels, the first frame's fx)."""

    estimate: FocalEstimate
    frames: int
    keyframes: int
    fx_given: float

    def as_dict(self) -> dict:
        e = self.estimate
        return {"focal_scale": round(e.scale, 4), "changed": e.used,
                "fx_given": round(self.fx_given, 2),
                "fx_used": round(self.fx_given * e.scale, 2),
                "cost_given": round(e.cost_given, 4), "cost_best": round(e.cost_best, 4),
                "frames": self.frames, "keyframes": self.keyframes,
                "reference_keyframes": len(e.refs)}

    def describe(self) -> str:
        e = self.estimate
        if not e.used:
            return (f"focal length {self.fx_given:.1f} px kept (photo-consistency of "
                    f"{len(e.refs)} keyframes)")
        return (f"focal length {self.fx_given:.1f} -> {self.fx_given * e.scale:.1f} px "
                f"(x{e.scale:.3f}: the plane sweep's cost {e.cost_given:.3f} -> "
                f"{e.cost_best:.3f} on {len(e.refs)} keyframes)")


def check_focal(source: str | Path, *, intrinsics: object = None, poses: str | Path | None,
                scale: float | None, mvs: MvsConfig, frames: int = CALIBRATION_FRAMES,
                search: FocalSearch | None = None, workers: int = 1) -> FocalCheck | None:
    """The focal check of an input (module docstring), or None where it does not apply:
    poses from structure from motion (their scale is not metric), an MCAP recording (its
    frames carry the intrinsics they were run with), too few posed frames, or images
    smaller than the sweep's grid (`mvs.size`: upsampled, they hold too little detail to
    tell focal lengths a few per cent apart).

    Args:
        source, intrinsics, poses, scale: as `RunConfig` gives them.
        mvs: the run's plane-sweep settings.
        frames: the first frames read.
        workers: keyframes swept at once (`estimate_focal_scale`); the run's threads.
    """
    # The stages (mcap, rerun, cv2, scipy) are imported where a calibration runs:
    # `pipeline.run` imports this module at its top.
    from pipeline.stages.capture import CaptureStage
    from pipeline.stages.pose import GivenPoseStage, make_pose_stage

    if str(source).endswith(".mcap"):
        return None
    capture = CaptureStage(source, intrinsics=intrinsics, max_frames=frames)
    pose = make_pose_stage(capture, poses=poses, scale=scale)
    if not isinstance(pose, GivenPoseStage):
        pose.close()
        return None
    msgs = [m for m in Graph([capture, pose]).run(sync=True).outputs
            if m.world_from_cam is not None]
    if len(msgs) < 3:
        return None
    k = msgs[0].intrinsics
    if k.width < mvs.size[1] or k.height < mvs.size[0]:
        return None
    world_from_cam = np.stack([np.asarray(m.world_from_cam, np.float64) for m in msgs])
    keys = [int(i) for i in select_keyframes(world_from_cam)]
    estimate = estimate_focal_scale([m.image for m in msgs], [m.intrinsics for m in msgs],
                                    world_from_cam, keys, mvs, search, workers)
    return FocalCheck(estimate, len(msgs), len(keys), float(msgs[0].intrinsics.fx))
