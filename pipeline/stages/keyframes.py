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

With `mvs` (monocular input), each keyframe gets its depth (`FrameMsg.depth_m`) from a
plane sweep over its neighbouring frames (`eprecon.geometry.mvs`), the frames before it
and after it: a keyframe waits for the later frames its sources may be among, a few
frames at most, and the stage keeps the last 2 * `max_frame_gap` + 1 posed frames as
small grey images. Its sweep takes each source as soon as that source is decided
(`decided_sources`: the earlier ones when the keyframe arrives, each later one as it
arrives), so that what is left when the keyframe's sources are all in, or when the
stream ends, is the last step of the sweep. Its sources are those `pick_sources` picks on
the whole stream, added in the same order, so the depth is bit for bit the one
`eprecon.inference.with_plane_sweep_depth` computes offline.
"""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np
import torch

from eprecon.data.keyframes import KEYFRAME_RULES, select_keyframes
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.mvs import MvsConfig, PlaneSweep, decided_sources, grey, pick_sources
from eprecon.geometry.volume import VoxelGrid, fragment_volume
from pipeline.graph import Stage
from pipeline.messages import FrameMsg, KeyframeWindowMsg
from pipeline.record.tee import Recorder


@dataclasses.dataclass
class _Waiting:
    """A keyframe waiting for its later sources: its stream position, its sweep so far
    (None before its first source) and how many of its sources that sweep has."""

    position: int
    msg: FrameMsg
    sweep: PlaneSweep | None = None
    added: int = 0
    k_ref: Intrinsics | None = None


class KeyframeStage(Stage):
    """FrameMsg -> KeyframeWindowMsg (see the module docstring).

    Args:
        fragment_size: keyframes per fragment (paper: 9).
        min_fragment_size: shortest last fragment emitted at end of stream.
        min_rotation_deg, min_translation_m, rule: the keyframe rule.
        max_depth_m, voxel_size_m, dims, snap_voxels: the FBV (see `fragment_volume`).
        fbv_z_min_m: world height of the FBV's floor, for worlds with +z up (the pose
            stage's output); None centres the FBV vertically (unknown gravity).
        mvs: keyframe depth by plane sweep (see the module docstring); None: none.
        recorder: logs each FBV.
    """

    name = "keyframes"

    def __init__(self, *, fragment_size: int = 9, min_fragment_size: int = 3,
                 min_rotation_deg: float = 15.0, min_translation_m: float = 0.1,
                 rule: str = "or", max_depth_m: float = 3.0, voxel_size_m: float = 0.04,
                 dims: tuple[int, int, int] | None = (96, 96, 96), snap_voxels: int = 8,
                 fbv_z_min_m: float | None = -0.2, mvs: MvsConfig | None = None,
                 recorder: Recorder | None = None) -> None:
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
        self.mvs = mvs
        # State of the stream: the last keyframe's pose, the window being filled, and for
        # the plane sweep the recent posed frames (stream position, grey image, intrinsics,
        # pose) and the keyframes waiting for later frames (`_Waiting`).
        self._last_pose: np.ndarray | None = None
        self._pending: list[FrameMsg] = []
        self._recent: deque = deque(maxlen=2 * mvs.max_frame_gap + 1 if mvs else 1)
        self._waiting: list[_Waiting] = []
        self._posed = 0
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

    def _sweep(self, wait: _Waiting, final: bool) -> bool:
        """Add the keyframe's newly decided sources to its sweep (at the end of the
        stream: all it has); whether more may come."""
        assert self.mvs is not None
        first = self._recent[0][0]
        poses = np.stack([r[3] for r in self._recent])
        if final:
            sources, pending = pick_sources(poses, wait.position - first, self.mvs), False
        else:
            sources, pending = decided_sources(poses, wait.position - first, self.mvs)
        new = sources[wait.added:]
        if new:
            h, w = self.mvs.size
            if wait.sweep is None:
                ref = self._recent[wait.position - first]
                wait.k_ref = ref[2].resized(w, h)
                wait.sweep = PlaneSweep(ref[1], wait.k_ref.matrix(torch.float32),
                                        torch.from_numpy(ref[3]), self.mvs)
            for j in new:
                src = self._recent[j]
                wait.sweep.add(src[1], src[2].resized(w, h).matrix(torch.float32),
                               torch.from_numpy(src[3]))
            wait.added = len(sources)
        return pending

    def _with_depth(self, wait: _Waiting) -> FrameMsg:
        """The keyframe with its plane-sweep depth (None without a source)."""
        if wait.sweep is None:
            return dataclasses.replace(wait.msg, depth_m=None, depth_intrinsics=None)
        depth, _ = wait.sweep.result()
        return dataclasses.replace(wait.msg, depth_m=depth.numpy(), depth_intrinsics=wait.k_ref)

    def _add(self, msg: FrameMsg) -> list[KeyframeWindowMsg]:
        self._pending.append(msg)
        if len(self._pending) == self.fragment_size:
            return [self._window()]
        return []

    def _release(self, final: bool) -> list[KeyframeWindowMsg]:
        """Sweep every waiting keyframe against its newly decided sources, and emit, in
        order, those whose sources are all in (all of them at the end)."""
        pending = [self._sweep(w, final) for w in self._waiting]
        out: list[KeyframeWindowMsg] = []
        while self._waiting and not pending[0]:
            pending.pop(0)
            out += self._add(self._with_depth(self._waiting.pop(0)))
        return out

    def process(self, msg: FrameMsg) -> list[KeyframeWindowMsg]:
        if not isinstance(msg, FrameMsg):
            raise TypeError(f"the keyframe stage takes FrameMsg, got {type(msg).__name__}")
        if msg.world_from_cam is None:
            self.frames_without_pose += 1
            return []
        key = self.is_keyframe(msg.world_from_cam)
        if key:
            self._last_pose = msg.world_from_cam
            self.keyframe_indices.append(msg.index)
        if self.mvs is None:
            return self._add(msg) if key else []
        size = self.mvs.size
        # The frame's own intrinsics (`view_depth` resizes them, as offline).
        self._recent.append((self._posed, grey(msg.image, size), msg.intrinsics,
                             np.asarray(msg.world_from_cam, np.float64)))
        if key:
            self._waiting.append(_Waiting(self._posed, msg))
        self._posed += 1
        return self._release(final=False)

    def finish(self) -> list[KeyframeWindowMsg]:
        out = self._release(final=True) if self.mvs is not None else []
        if len(self._pending) >= self.min_fragment_size:
            out.append(self._window())
        self._pending = []
        return out
