"""Typed messages between the stages of the streaming graph.

Every message carries the index it belongs to (a frame index or a fragment index) and a
timestamp (seconds of capture time, from the source: a video's frame k is k / fps), so
that a stage failure can name where it happened and every recording can be placed on
the `frame` / `fragment` timelines.

Each message can describe itself as exact tensors (`tensors() -> dict[str, np.ndarray]`)
for the MCAP recording, and the ones the runtime builds here (`FrameMsg`,
`KeyframeWindowMsg`) can be rebuilt from them (`from_tensors`), so a recorded stage
input can be replayed bit for bit.

Messages are frozen dataclasses with `eq=False`: they hold numpy arrays, whose `==` is
element-wise; compare their `tensors()` instead.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass, replace
from typing import Any

import numpy as np
import torch

from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.volume import VoxelGrid


def intrinsics_vector(k: Intrinsics) -> np.ndarray:
    """(6,) float64 [fx, fy, cx, cy, width, height] of `k` (eprecon's pixel convention)."""
    return np.array([k.fx, k.fy, k.cx, k.cy, k.width, k.height], dtype=np.float64)


def intrinsics_from_vector(v: np.ndarray) -> Intrinsics:
    """Inverse of `intrinsics_vector`."""
    v = np.asarray(v, dtype=np.float64).reshape(6)
    return Intrinsics(float(v[0]), float(v[1]), float(v[2]), float(v[3]), int(v[4]), int(v[5]))


@dataclass(frozen=True, eq=False)
class FrameMsg:
    """One captured image, with its pose once the pose stage has one.

    Attributes:
        index: position in the stream, 0-based, consecutive over the frames the capture
            stage emits (unreadable frames are skipped and not numbered).
        timestamp_s: capture time, seconds.
        image: (H, W, 3) uint8 RGB.
        intrinsics: of `image`.
        world_from_cam: (4, 4) float64 rigid pose, metres, OpenCV camera axes, world +z
            up where the pose stage could tell; None when unknown (not yet estimated, or
            the pose stage could not register the frame).
        source: where the frame came from (file and frame), for messages.
        source_id: the frame's number in its source (a video's frame number, a dataset's
            own frame id), which external pose files refer to; -1 when none.
        depth_m: (Hd, Wd) float32 metres of a depth sensor, 0 = no measurement, or None
            (monocular runs: the capture stage reads depth only for `--sensor-depth`);
            depth_intrinsics: its camera's (None: the image's).
    """

    index: int
    timestamp_s: float
    image: np.ndarray
    intrinsics: Intrinsics
    world_from_cam: np.ndarray | None = None
    source: str = ""
    source_id: int = -1
    depth_m: np.ndarray | None = None
    depth_intrinsics: Intrinsics | None = None

    def __post_init__(self) -> None:
        if self.depth_m is not None:
            d = np.asarray(self.depth_m, dtype=np.float32)
            if d.ndim != 2:
                raise ValueError(f"FrameMsg.depth_m must be (H, W), got {d.shape}")
            object.__setattr__(self, "depth_m", d)
        img = self.image
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise ValueError(f"FrameMsg.image must be (H, W, 3) uint8, got {img.shape} "
                             f"{img.dtype}")
        if (img.shape[1], img.shape[0]) != (self.intrinsics.width, self.intrinsics.height):
            raise ValueError(f"FrameMsg.image is {img.shape[1]}x{img.shape[0]} but its "
                             f"intrinsics are for {self.intrinsics.width}x"
                             f"{self.intrinsics.height}")
        if self.world_from_cam is not None:
            pose = np.asarray(self.world_from_cam, dtype=np.float64)
            if pose.shape != (4, 4):
                raise ValueError(f"FrameMsg.world_from_cam must be (4, 4), got {pose.shape}")
            object.__setattr__(self, "world_from_cam", pose)

    @property
    def has_pose(self) -> bool:
        return self.world_from_cam is not None

    def with_pose(self, world_from_cam: np.ndarray | None) -> FrameMsg:
        """A copy with `world_from_cam` replaced."""
        return replace(self, world_from_cam=world_from_cam)

    def tensors(self) -> dict[str, np.ndarray]:
        """image (H, W, 3) uint8; intrinsics (6,) float64 (see `intrinsics_vector`);
        source_id (1,) int64; world_from_cam (4, 4) float64 when known; with sensor depth
        depth_m (Hd, Wd) float32 metres and depth_intrinsics (6,) float64."""
        out = {"image": self.image, "intrinsics": intrinsics_vector(self.intrinsics),
               "source_id": np.array([self.source_id], dtype=np.int64)}
        if self.world_from_cam is not None:
            out["world_from_cam"] = self.world_from_cam
        if self.depth_m is not None:
            out["depth_m"] = self.depth_m
            out["depth_intrinsics"] = intrinsics_vector(self.depth_intrinsics
                                                        or self.intrinsics)
        return out

    @classmethod
    def from_tensors(cls, index: int, timestamp_s: float, tensors: dict[str, np.ndarray],
                     source: str = "") -> FrameMsg:
        """Rebuild a frame from `tensors()` output."""
        source_id = tensors.get("source_id")
        return cls(index=int(index), timestamp_s=float(timestamp_s),
                   image=np.ascontiguousarray(tensors["image"]),
                   intrinsics=intrinsics_from_vector(tensors["intrinsics"]),
                   world_from_cam=tensors.get("world_from_cam"), source=source,
                   source_id=-1 if source_id is None else int(np.asarray(source_id)[0]),
                   depth_m=tensors.get("depth_m"),
                   depth_intrinsics=intrinsics_from_vector(tensors["depth_intrinsics"])
                   if "depth_intrinsics" in tensors else None)


@dataclass(frozen=True, eq=False)
class KeyframeWindowMsg:
    """The keyframes of one fragment and its fragment bounding volume (FBV).

    Attributes:
        fragment: fragment index, 0-based, consecutive.
        frames: the fragment's keyframes in order (9, or 3..8 for the last one), each
            with a pose.
        grid: the FBV (`eprecon.geometry.volume.fragment_volume` of the keyframes).
        timestamp_s: capture time of the last keyframe, seconds.
    """

    fragment: int
    frames: tuple[FrameMsg, ...]
    grid: VoxelGrid
    timestamp_s: float

    def __post_init__(self) -> None:
        if not self.frames:
            raise ValueError("a keyframe window needs at least one frame")
        if any(f.world_from_cam is None for f in self.frames):
            raise ValueError("every keyframe of a window needs a pose")
        object.__setattr__(self, "frames", tuple(self.frames))

    @property
    def frame_indices(self) -> np.ndarray:
        """(V,) int64 stream indices of the keyframes."""
        return np.array([f.index for f in self.frames], dtype=np.int64)

    @property
    def timestamps(self) -> np.ndarray:
        """(V,) float64 capture times of the keyframes, seconds."""
        return np.array([f.timestamp_s for f in self.frames], dtype=np.float64)

    @property
    def world_from_cam(self) -> np.ndarray:
        """(V, 4, 4) float64 poses of the keyframes."""
        return np.stack([f.world_from_cam for f in self.frames])

    @property
    def images(self) -> np.ndarray:
        """(V, H, W, 3) uint8 RGB keyframes."""
        return np.stack([f.image for f in self.frames])

    def intrinsics_matrices(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(V, 3, 3) camera matrices of the keyframes."""
        return torch.stack([f.intrinsics.matrix(dtype) for f in self.frames])

    def tensors(self) -> dict[str, np.ndarray]:
        """images (V, H, W, 3) uint8; world_from_cam (V, 4, 4) float64; intrinsics (V, 6)
        float64; frame_indices (V,) int64; source_ids (V,) int64; timestamps (V,)
        float64 s; fbv_origin_m (3,) float64; fbv_voxel_size_m (1,) float64; fbv_dims (3,)
        int64; with sensor depth depth_m (V, Hd, Wd) float32 and depth_intrinsics (V, 6).
        The images are included so the window alone re-runs the model stages."""
        g = self.grid
        depth = {}
        present = [f.depth_m for f in self.frames if f.depth_m is not None]
        if present:
            # A frame without a measurement records zeros: what the model reads it as.
            depth = {"depth_m": np.stack([f.depth_m if f.depth_m is not None
                                          else np.zeros_like(present[0])
                                          for f in self.frames]),
                     "depth_intrinsics": np.stack([
                         intrinsics_vector(f.depth_intrinsics or f.intrinsics)
                         for f in self.frames])}
        return {
            **depth,
            "images": self.images,
            "world_from_cam": self.world_from_cam,
            "intrinsics": np.stack([intrinsics_vector(f.intrinsics) for f in self.frames]),
            "frame_indices": self.frame_indices,
            "source_ids": np.array([f.source_id for f in self.frames], dtype=np.int64),
            "timestamps": self.timestamps,
            "fbv_origin_m": np.array(g.origin_m, dtype=np.float64),
            "fbv_voxel_size_m": np.array([g.voxel_size_m], dtype=np.float64),
            "fbv_dims": np.array(g.dims, dtype=np.int64),
        }

    @classmethod
    def from_tensors(cls, fragment: int, timestamp_s: float, tensors: dict[str, np.ndarray]
                     ) -> KeyframeWindowMsg:
        """Rebuild a window from `tensors()` output."""
        n = len(tensors["frame_indices"])
        frames = tuple(
            FrameMsg(index=int(tensors["frame_indices"][i]),
                     timestamp_s=float(tensors["timestamps"][i]),
                     image=np.ascontiguousarray(tensors["images"][i]),
                     intrinsics=intrinsics_from_vector(tensors["intrinsics"][i]),
                     world_from_cam=np.array(tensors["world_from_cam"][i]),
                     source_id=int(tensors["source_ids"][i]) if "source_ids" in tensors
                     else -1,
                     depth_m=tensors["depth_m"][i] if "depth_m" in tensors else None,
                     depth_intrinsics=intrinsics_from_vector(tensors["depth_intrinsics"][i])
                     if "depth_intrinsics" in tensors else None)
            for i in range(n))
        grid = VoxelGrid(tuple(float(v) for v in tensors["fbv_origin_m"]),
                         float(tensors["fbv_voxel_size_m"][0]),
                         tuple(int(v) for v in tensors["fbv_dims"]))
        return cls(fragment=int(fragment), frames=frames, grid=grid,
                   timestamp_s=float(timestamp_s))


def payload_tensors(payload: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """Exact tensors of a model payload, for recording.

    Understood: None (nothing); an object with `tensors()`; numpy arrays and torch tensors
    (detached, moved to the CPU); numbers and bools (as 0-d arrays); dicts, lists and
    tuples of these, flattened with "/"-joined keys (list items by position); dataclasses
    through their fields. Anything else (strings, grids) is left out: record it through
    a `tensors()` method of its own.
    """
    out: dict[str, np.ndarray] = {}
    _flatten(payload, prefix, out)
    return out


def _flatten(value: Any, key: str, out: dict[str, np.ndarray]) -> None:
    def sub(name: object) -> str:
        return f"{key}/{name}" if key else str(name)

    if value is None:
        return
    if hasattr(value, "tensors") and callable(value.tensors):
        for k, v in value.tensors().items():
            out[sub(k)] = np.asarray(v)
    elif isinstance(value, torch.Tensor):
        out[key or "value"] = value.detach().cpu().numpy()
    elif isinstance(value, np.ndarray):
        out[key or "value"] = value
    elif isinstance(value, (bool, int, float, np.number, np.bool_)):
        out[key or "value"] = np.asarray(value)
    elif isinstance(value, dict):
        for k, v in value.items():
            _flatten(v, sub(k), out)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _flatten(v, sub(i), out)
    elif is_dataclass(value) and not isinstance(value, type):
        for f in fields(value):
            _flatten(getattr(value, f.name), sub(f.name), out)


@dataclass(frozen=True, eq=False)
class _FragmentPayloadMsg:
    """Base of the model and scene messages: a fragment, a time and what the model made.

    Attributes:
        fragment: fragment index.
        timestamp_s: capture time of the fragment's last keyframe, seconds.
        payload: the stage's result (typed by the model code).
        window: the keyframe window the result belongs to, carried along so that later
            stages see the images and poses; not part of `tensors()` (the keyframe
            stage's recording holds it).
    """

    fragment: int
    timestamp_s: float
    payload: Any = None
    window: KeyframeWindowMsg | None = field(default=None, repr=False)

    def tensors(self) -> dict[str, np.ndarray]:
        """The payload's exact tensors (see `payload_tensors`)."""
        return payload_tensors(self.payload)


@dataclass(frozen=True, eq=False)
class DepthPriorMsg(_FragmentPayloadMsg):
    """The depth prior's voxel occupancy of one fragment (payload from the model)."""


@dataclass(frozen=True, eq=False)
class VolumeMsg(_FragmentPayloadMsg):
    """The coarse-to-fine reconstruction (TSDF, occupancy, features) of one fragment."""


@dataclass(frozen=True, eq=False)
class PanopticMsg(_FragmentPayloadMsg):
    """The panoptic segmentation (semantic class and instance per voxel) of one fragment."""


@dataclass(frozen=True, eq=False)
class SceneUpdateMsg(_FragmentPayloadMsg):
    """What fusing one fragment changed in the global scene (mesh, instances)."""


@dataclass(frozen=True)
class EndOfStream:
    """Sentinel sent down the graph after a source's last message.

    Attributes:
        interrupted: True when the source stopped early (Ctrl-C drain), not at its end.
    """

    interrupted: bool = False


def message_index(msg: Any) -> tuple[str, int] | None:
    """("fragment", i) or ("frame", i) for a message, or None when it carries no index."""
    fragment = getattr(msg, "fragment", None)
    if isinstance(fragment, (int, np.integer)):
        return "fragment", int(fragment)
    index = getattr(msg, "index", None)
    if isinstance(index, (int, np.integer)):
        return "frame", int(index)
    return None


def message_timestamp(msg: Any) -> float:
    """The message's capture time, seconds (0 when it has none)."""
    t = getattr(msg, "timestamp_s", None)
    return float(t) if isinstance(t, (int, float, np.number)) else 0.0
