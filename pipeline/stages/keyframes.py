"""Keyframes and fragments, incrementally: posed frames in, keyframe windows out.

A frame is a keyframe when, against the last keyframe, the camera turned >= 15 deg or
moved >= 0.1 m (`eprecon.data.keyframes.select_keyframes`'s rule and tolerance, "or" by
default; the first posed frame is one). Each decision is made by `select_keyframes` on
the pair (last keyframe, frame), so this stage picks exactly the keyframes that
`select_keyframes` picks on the poses of the posed frames of the whole stream. Frames
without a pose are skipped (counted).

Every `fragment_size` (9) keyframes form one `KeyframeWindowMsg`, non-overlapping, with
its fragment bounding volume (`eprecon.geometry.volume.fragment_volume`: 96^3 at 4 cm,
floor at `fbv_z_min_m` when +z is up). At end of stream the last partial window is
emitted when it has at least `min_fragment_size` (3) keyframes, as `make_fragments`
keeps it.
"""

from __future__ import annotations

import numpy as np
import torch

from eprecon.data.keyframes import KEYFRAME_RULES, select_keyframes
from eprecon.geometry.volume import VoxelGrid, fragment_volume
from pipeline.graph import Stage
from pipeline.messages import FrameMsg, KeyframeWindowMsg
from pipeline.record.tee import Recorder


class KeyframeStage(Stage):
    """FrameMsg -> KeyframeWindowMsg (see the module docstring).

    Args:
        fragment_size: keyframes per fragment (paper: 9).
        min_fragment_size: shortest last fragment emitted at end of stream.
        min_rotation_deg, min_translation_m, rule: the keyframe rule.
        max_depth_m, voxel_size_m, dims, snap_voxels: the FBV (see `fragment_volume`).
        fbv_z_min_m: world height of the FBV's floor, for worlds with +z up (the pose
            stage's output); None centres the FBV vertically (unknown gravity).
        recorder: logs each FBV.
    """

    name = "keyframes"

    def __init__(self, *, fragment_size: int = 9, min_fragment_size: int = 3,
                 min_rotation_deg: float = 15.0, min_translation_m: float = 0.1,
                 rule: str = "or", max_depth_m: float = 3.0, voxel_size_m: float = 0.04,
                 dims: tuple[int, int, int] | None = (96, 96, 96), snap_voxels: int = 8,
                 fbv_z_min_m: float | None = -0.2, recorder: Recorder | None = None) -> None:
        if int(fragment_size) < 1:
            raise ValueError(f"fragment_size must be >= 1, got {fragment_size}")
        if not 1 <= int(min_fragment_size) <= int(fragment_size):
            raise ValueError(f"min_fragment_size must be in [1, {fragment_size}], "
                             f"got {min_fragment_size}")
        if rule not in KEYFRAME_RULES:
            raise ValueError(f"rule must be one of {KEYFRAME_RULES}, got {rule!r}")
        self.fragment_size = int(fragment_size)
        self.min_fragment_size = int(min_fragment_size)
        self.min_rotation_deg = float(min_rotation_deg)
        self.min_translation_m = float(min_translation_m)
        self.rule = rule
        self.max_depth_m = float(max_depth_m)
        self.voxel_size_m = float(voxel_size_m)
        self.dims = dims
        self.snap_voxels = int(snap_voxels)
        self.fbv_z_min_m = fbv_z_min_m
        self.recorder = recorder
        # State of the stream: the last keyframe's pose, the window being filled.
        self._last_pose: np.ndarray | None = None
        self._pending: list[FrameMsg] = []
        self._fragment = 0
        self.keyframe_indices: list[int] = []
        self.frames_without_pose = 0

    def is_keyframe(self, world_from_cam: np.ndarray) -> bool:
        """Whether a frame with this pose is a keyframe (updates nothing)."""
        if self._last_pose is None:
            return True
        pair = np.stack([self._last_pose, np.asarray(world_from_cam, dtype=np.float64)])
        return len(select_keyframes(pair, self.min_rotation_deg, self.min_translation_m,
                                    self.rule)) == 2

    def fbv(self, frames: list[FrameMsg] | tuple[FrameMsg, ...]) -> VoxelGrid:
        """The fragment bounding volume of a window of posed frames."""
        k0 = frames[0].intrinsics
        # Frusta depend on the field of view only: rescale other sizes to the first view's.
        ks = [f.intrinsics if (f.intrinsics.width, f.intrinsics.height) == (k0.width, k0.height)
              else f.intrinsics.resized(k0.width, k0.height) for f in frames]
        poses = torch.from_numpy(np.stack([f.world_from_cam for f in frames]))
        return fragment_volume(poses, torch.stack([k.matrix(torch.float64) for k in ks]),
                               (k0.height, k0.width), self.max_depth_m, self.voxel_size_m,
                               self.dims, self.snap_voxels, self.fbv_z_min_m)

    def _window(self) -> KeyframeWindowMsg:
        frames = tuple(self._pending)
        msg = KeyframeWindowMsg(fragment=self._fragment, frames=frames, grid=self.fbv(frames),
                                timestamp_s=frames[-1].timestamp_s)
        self._pending = []
        self._fragment += 1
        if self.recorder is not None:
            self.recorder.log_fbv(msg.fragment, msg.grid, frame=frames[-1].index,
                                  timestamp_s=msg.timestamp_s)
        return msg

    def process(self, msg: FrameMsg) -> list[KeyframeWindowMsg]:
        if not isinstance(msg, FrameMsg):
            raise TypeError(f"the keyframe stage takes FrameMsg, got {type(msg).__name__}")
        if msg.world_from_cam is None:
            self.frames_without_pose += 1
            return []
        if not self.is_keyframe(msg.world_from_cam):
            return []
        self._last_pose = msg.world_from_cam
        self.keyframe_indices.append(msg.index)
        self._pending.append(msg)
        if len(self._pending) == self.fragment_size:
            return [self._window()]
        return []

    def finish(self) -> list[KeyframeWindowMsg]:
        if len(self._pending) >= self.min_fragment_size:
            return [self._window()]
        self._pending = []
        return []
