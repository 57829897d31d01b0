"""The runtime's stages, in dataflow order.

    CaptureStage(source, ...)                      -> FrameMsg
    make_pose_stage(capture, poses=..., ...)       FrameMsg -> FrameMsg (posed)
    KeyframeStage(...)                             FrameMsg -> KeyframeWindowMsg
    DepthPriorStage(net, ...)                      KeyframeWindowMsg -> DepthPriorMsg
    ReconStage(net, ...)                           DepthPriorMsg -> VolumeMsg
    PanopticStage(net, ...)                        VolumeMsg -> PanopticMsg
    FusionStage(scene_config, ...)                 PanopticMsg -> SceneUpdateMsg
"""

from __future__ import annotations

from eprecon.data.readers.poses import PoseTrack, load_poses
from pipeline.stages.capture import CaptureStage, CaptureSummary
from pipeline.stages.fusion import FusionStage
from pipeline.stages.keyframes import KeyframeStage
from pipeline.stages.model import DepthPriorStage, PanopticStage, ReconStage
from pipeline.stages.pose import GivenPoseStage, PoseSummary, SfmPoseStage, make_pose_stage
from pipeline.stages.sfm import IncrementalSfm, SfmConfig

__all__ = [
    "CaptureStage",
    "CaptureSummary",
    "DepthPriorStage",
    "FusionStage",
    "GivenPoseStage",
    "IncrementalSfm",
    "KeyframeStage",
    "PanopticStage",
    "PoseSummary",
    "PoseTrack",
    "ReconStage",
    "SfmConfig",
    "SfmPoseStage",
    "load_poses",
    "make_pose_stage",
]
