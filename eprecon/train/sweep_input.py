"""Measured depth for training fragments: each keyframe's plane-sweep depth over its
neighbouring frames, on poses with the errors real poses carry.

Why: at inference the reconstruction reads the keyframes' plane-sweep depth as measured
depth (`FragmentInput.depth_m`), but a network trained without it learns to ignore the
depth cue: its levels then follow the hand-set vote and blend of `ReconConfig`
(`sensor_cue_gain`, `sensor_tsdf_weight`) and drop surface the depth shows (the real
kitchen: recall 0.39 with depth as good as TSDF fusion of it alone turns into F 0.48).
Training with the same sweep the runtime runs, on poses disturbed per frame as much as
real ones disagree with their images (0.1 deg / 3 mm gives generated walks the real
kitchen's 1.5 px epipolar error), lets the network learn what that depth is worth. Not
yet enough on a CPU budget: 400-500 steps on 22 rooms left F within 0.01-0.05 below the
shipped file's (docs/findings.md, "Real imagery", 2026-12-24).

The poses the network is given are the disturbed ones, the targets stay where the room
is: as with real poses, the input's camera is a little off from the truth.

    sweeps = SceneSweeps(poses_by_id, load_image, intrinsics, SweepInput(), seed)
    depth_m, world_from_cam = sweeps.keyframes(frame_ids, (60, 80))  # (V, 60, 80), (V, 4, 4)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial.transform import Rotation
from torch import Tensor

from eprecon.data.frames import on_colour_grid
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.mvs import MvsConfig, grey, view_depth


@dataclass(frozen=True)
class SweepInput:
    """How training fragments get measured depth.

    Attributes:
        mvs: the plane sweep (the runtime's default, so training sees what inference
            does).
        pose_noise_deg: standard deviation of each frame's rotation error, degrees per
            axis (a rotation vector of that spread, applied in the camera's frame).
        pose_noise_m: standard deviation of each frame's position error, metres per axis.
    """

    mvs: MvsConfig = field(default_factory=MvsConfig)
    pose_noise_deg: float = 0.1
    pose_noise_m: float = 0.003

    def __post_init__(self) -> None:
        for name in ("pose_noise_deg", "pose_noise_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


def disturb_poses(world_from_cam: np.ndarray, rotation_deg: float, translation_m: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Poses with independent errors per frame.

    Args:
        world_from_cam: (N, 4, 4) float poses, metres.
        rotation_deg: per-axis standard deviation of the rotation error (camera frame).
        translation_m: per-axis standard deviation of the camera centre's error.
        rng: the draws' source.
    Returns:
        (N, 4, 4) float64; the input unchanged where both spreads are 0.
    """
    p = np.asarray(world_from_cam, np.float64)
    if p.ndim != 3 or p.shape[1:] != (4, 4):
        raise ValueError(f"world_from_cam must be (N, 4, 4), got {p.shape}")
    out = p.copy()
    rot = Rotation.from_rotvec(rng.standard_normal((len(p), 3)) * math.radians(rotation_deg))
    shift = rng.standard_normal((len(p), 3)) * translation_m
    out[:, :3, :3] = p[:, :3, :3] @ rot.as_matrix()
    out[:, :3, 3] = p[:, :3, 3] + shift
    return out


class _LazyGrey(Sequence):
    """A scene's frames as the sweep's grey images, read on first use and kept."""

    def __init__(self, ids: Sequence[int], load: Callable[[int], np.ndarray],
                 size: tuple[int, int]) -> None:
        self.ids, self.load, self.size = list(ids), load, size
        self.cache: dict[int, Tensor] = {}

    def __len__(self) -> int:
        return len(self.ids)

    # No slices: the sweep reads frames one at a time.
    def __getitem__(self, i: int) -> Tensor:  # type: ignore[override]
        if i not in self.cache:
            self.cache[i] = grey(self.load(self.ids[i]), self.size)
        return self.cache[i]


class SceneSweeps:
    """One scene's disturbed poses and its keyframes' plane-sweep depth (computed on first
    use and kept: a scene's fragments come one after the other).

    Args:
        poses: frame id -> (4, 4) world_from_cam of every frame with a valid pose (the
            sweep's sources are searched among them, in id order).
        load_image: frame id -> (H, W, 3) uint8 RGB.
        intrinsics: the frames' (one camera's) intrinsics.
        config: the sweep and the pose errors.
        seed: the pose errors' seed (the same scene and seed: the same errors).
    """

    def __init__(self, poses: Mapping[int, np.ndarray], load_image: Callable[[int], np.ndarray],
                 intrinsics: Intrinsics, config: SweepInput, seed: int) -> None:
        if not poses:
            raise ValueError("a scene needs at least one posed frame")
        self.ids = sorted(int(i) for i in poses)
        self.position = {fid: j for j, fid in enumerate(self.ids)}
        true = np.stack([np.asarray(poses[i], np.float64) for i in self.ids])
        self.world_from_cam = disturb_poses(true, config.pose_noise_deg, config.pose_noise_m,
                                            np.random.default_rng(seed))
        self.config = config
        self.intrinsics = intrinsics
        self.images = _LazyGrey(self.ids, load_image, config.mvs.size)
        self.depth: dict[int, tuple[np.ndarray, Intrinsics] | None] = {}

    def keyframes(self, frame_ids: Sequence[int], size: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray]:
        """The keyframes' sweep depth and disturbed poses.

        Args:
            frame_ids: the keyframes' ids (each must have a pose).
            size: (h, w) of the depth maps, on the colour camera's grid.
        Returns:
            ((V, h, w) float32 metres, 0 = unknown (the sweep's rejected pixels, and every
            pixel of a keyframe without a usable neighbour), (V, 4, 4) float64 poses).
        """
        maps, poses = [], []
        ks = [self.intrinsics] * len(self.ids)
        for fid in (int(i) for i in frame_ids):
            if fid not in self.position:
                raise KeyError(f"frame {fid} has no pose")
            j = self.position[fid]
            if fid not in self.depth:
                self.depth[fid] = view_depth(self.images, ks, self.world_from_cam, j,
                                             self.config.mvs)
            got = self.depth[fid]
            maps.append(np.zeros(size, np.float32) if got is None else
                        on_colour_grid(got[0], self.intrinsics, got[1], size).astype(np.float32))
            poses.append(self.world_from_cam[j])
        return np.stack(maps), np.stack(poses)


def as_input_depth(maps: np.ndarray) -> Tensor:
    """(V, h, w) float32 -> (V, 1, h, w) float32, `FragmentInput.depth_m`'s layout."""
    return torch.from_numpy(np.ascontiguousarray(maps, np.float32)).unsqueeze(1)
