"""The runtime's stages: capture (source), pose, keyframes (the model stages come next).

    CaptureStage(source, ...)                      -> FrameMsg
    make_pose_stage(capture, poses=..., ...)       FrameMsg -> FrameMsg (posed)
    KeyframeStage(...)                             FrameMsg -> KeyframeWindowMsg
"""

from __future__ import annotations

from pipeline.stages.capture import CaptureStage, CaptureSummary
from pipeline.stages.keyframes import KeyframeStage
from pipeline.stages.pose import (
    GivenPoseStage,
    IncrementalSfm,
    PoseSummary,
    PoseTrack,
    SfmConfig,
    SfmPoseStage,
    load_poses,
    make_pose_stage,
)

__all__ = [
    "CaptureStage",
    "CaptureSummary",
    "GivenPoseStage",
    "IncrementalSfm",
    "KeyframeStage",
    "PoseSummary",
    "PoseTrack",
    "SfmConfig",
    "SfmPoseStage",
    "load_poses",
    "make_pose_stage",
]
