"""The focal length and the poses checked against the video before a run: the first
frames through the capture and pose stages, then `eprecon.geometry.selfcal.
estimate_focal_scale` on their keyframes, and at that focal length how far the given
poses leave corners off where they are found in the keyframes' sweep sources
(`eprecon.geometry.source_poses.pose_error_px`). Where that is more than
`POSE_ERROR_FIT_PX`, the run fits the sources' poses to the images before each keyframe's
sweep (`MvsConfig.fit_sources`).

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
import torch

from eprecon.data.keyframes import select_keyframes
from eprecon.geometry.mvs import MvsConfig
from eprecon.geometry.selfcal import FocalEstimate, FocalSearch, estimate_focal_scale, scaled_focal
from pipeline.graph import Graph

# Frames read for the estimate: at 30 fps three seconds of video, enough for its first
# keyframes and their sources.
CALIBRATION_FRAMES = 90
# Above this median reprojection error (pixels) of the given poses, the sweep's sources
# are fitted to the images. Measured 2026-12-24: true poses of generated rooms and
# ICL-NUIM 0.19-0.41 px (90th percentile of keyframes 0.61), the same with 0.1 deg /
# 3 mm of noise per frame 2.0-2.2 px (10th percentile 1.3).
POSE_ERROR_FIT_PX = 1.0
# Keyframes whose corners measure the poses' error (each with up to four sources).
POSE_CHECK_KEYFRAMES = 6


@dataclass(frozen=True)
class FocalCheck:
    """What the check found: the focal estimate, the frames and keyframes it used, the
    focal length before (pixels, the first frame's fx), and the given poses' median
    reprojection error at the focal length used (pixels; nan where not measured) and
    whether the sweep's sources are fitted for it."""

    estimate: FocalEstimate
    frames: int
    keyframes: int
    fx_given: float
    pose_error_px: float = float("nan")
    fit_sources: bool = False

    def as_dict(self) -> dict:
        e = self.estimate
        return {"focal_scale": round(e.scale, 4), "changed": e.used,
                "fx_given": round(self.fx_given, 2),
                "fx_used": round(self.fx_given * e.scale, 2),
                "cost_given": round(e.cost_given, 4), "cost_best": round(e.cost_best, 4),
                "frames": self.frames, "keyframes": self.keyframes,
                "reference_keyframes": len(e.refs),
                "pose_error_px": (round(self.pose_error_px, 3)
                                  if np.isfinite(self.pose_error_px) else None),
                "fit_sources": self.fit_sources}

    def notes(self) -> list[str]:
        """What the check changed, one line each (for the terminal)."""
        return ([self.describe()] if self.estimate.used else []) \
            + ([self.describe_poses()] if self.fit_sources else [])

    def describe_poses(self) -> str:
        """One line on the poses' check (for the terminal when it changes the run)."""
        if not np.isfinite(self.pose_error_px):
            return "the given poses' agreement with the images not measured"
        what = ("the plane sweep's sources fitted to the images" if self.fit_sources
                else "used as given")
        return (f"the given poses leave corners {self.pose_error_px:.2f} px (median) off "
                f"in neighbouring frames: {what}")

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
                search: FocalSearch | None = None) -> FocalCheck | None:
    """The focal check of an input (module docstring), or None where it does not apply:
    poses from structure from motion (their scale is not metric), an MCAP recording (its
    frames carry the intrinsics they were run with), too few posed frames, or images
    smaller than the sweep's grid (`mvs.size`: upsampled, they hold too little detail to
    tell focal lengths a few per cent apart).

    Args:
        source, intrinsics, poses, scale: as `RunConfig` gives them.
        mvs: the run's plane-sweep settings.
        frames: the first frames read.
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
                                    world_from_cam, keys, mvs, search)
    error = _pose_error(msgs, world_from_cam, keys, estimate.scale, mvs)
    return FocalCheck(estimate, len(msgs), len(keys), float(msgs[0].intrinsics.fx), error,
                      bool(np.isfinite(error) and error > POSE_ERROR_FIT_PX))


def _pose_error(msgs: list, world_from_cam: np.ndarray, keys: list[int], focal_scale: float,
                mvs: MvsConfig) -> float:
    """`pose_error_px` of up to `POSE_CHECK_KEYFRAMES` keyframes spread over `keys`, at the
    focal length the run will use; nan where the frames differ in size."""
    import cv2  # as the stages: where a calibration runs

    from eprecon.geometry.mvs import pick_sources
    from eprecon.geometry.source_poses import pose_error_px

    k = scaled_focal(msgs[0].intrinsics, focal_scale)
    if any((m.intrinsics.width, m.intrinsics.height) != (k.width, k.height) for m in msgs):
        return float("nan")
    pairs = [(r, pick_sources(world_from_cam, r, mvs)) for r in keys]
    pairs = [(r, s) for r, s in pairs if s]
    if len(pairs) > POSE_CHECK_KEYFRAMES:
        pick = np.linspace(0, len(pairs) - 1, POSE_CHECK_KEYFRAMES).round().astype(int)
        pairs = [pairs[i] for i in pick]
    need = sorted({r for r, _ in pairs} | {j for _, s in pairs for j in s})
    greys = {i: cv2.cvtColor(np.ascontiguousarray(msgs[i].image), cv2.COLOR_RGB2GRAY)
             for i in need}
    return pose_error_px(greys, k.matrix(torch.float64).numpy(), world_from_cam, pairs)
