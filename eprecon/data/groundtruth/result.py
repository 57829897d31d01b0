"""Ground truth of one scene in memory, and the per-fragment crops training reads."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from eprecon.data.groundtruth.config import GroundTruthConfig
from eprecon.geometry.volume import VoxelGrid


@dataclass(frozen=True, eq=False)
class LevelGT:
    """Full-scene volumes of one level.

    Attributes:
        grid: the scene grid of this level (corner origin on the world lattice).
        trunc_m: this level's truncation distance, metres.
        tsdf: (X, Y, Z) float16 or float32, signed distance in units of `trunc_m`,
            clamped to [-1, 1], positive in free space. Generated scenes: exact
            everywhere; fused scenes: +1 where unobserved.
        observed: (X, Y, Z) bool, some depth map observed the voxel (fused weight > 0).
        semantic: (X, Y, Z) uint16 NYU40 id, 0 outside the truncation band (|tsdf| < 1)
            and where unlabelled.
        instance: (X, Y, Z) int32 instance id (>= 1 for things), 0 for stuff and
            outside the band.
    """

    grid: VoxelGrid
    trunc_m: float
    tsdf: np.ndarray
    observed: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray

    def __post_init__(self) -> None:
        for name, kinds in (("tsdf", "f"), ("observed", "b"), ("semantic", "u"),
                            ("instance", "i")):
            value = getattr(self, name)
            if not isinstance(value, np.ndarray) or value.shape != self.grid.dims:
                raise ValueError(f"LevelGT.{name} must be a {self.grid.dims} array, got "
                                 f"{getattr(value, 'shape', type(value))}")
            if value.dtype.kind != kinds:
                raise ValueError(f"LevelGT.{name} has dtype {value.dtype}")


@dataclass(frozen=True)
class FragmentGT:
    """One fragment: its keyframes and its FBV.

    Attributes:
        index: position among the scene's fragments.
        frame_indices: (n,) int64 positions of the keyframes in the sequence as the
            reader yields it (readable frames only).
        frame_ids: (n,) int64 the keyframes' numbers in the dataset's own naming (ScanNet:
            the file number of color/N.jpg).
        fbv: the fragment bounding volume at the finest level.
        offsets: per level (coarse first), the integer index of the FBV's voxel 0 in
            that level's scene grid (may be negative: the FBV can reach past the scene).
    """

    index: int
    frame_indices: np.ndarray
    frame_ids: np.ndarray
    fbv: VoxelGrid
    offsets: tuple[tuple[int, int, int], ...]

    def to_dict(self) -> dict:
        return {"index": self.index, "frame_indices": [int(i) for i in self.frame_indices],
                "frame_ids": [int(i) for i in self.frame_ids], "fbv": self.fbv.to_dict(),
                "offsets": [list(o) for o in self.offsets]}

    @classmethod
    def from_dict(cls, data: dict) -> FragmentGT:
        return cls(int(data["index"]), np.asarray(data["frame_indices"], dtype=np.int64),
                   np.asarray(data["frame_ids"], dtype=np.int64),
                   VoxelGrid.from_dict(data["fbv"]),
                   tuple(tuple(int(v) for v in o) for o in data["offsets"]))


@dataclass(frozen=True, eq=False)
class SceneGT:
    """Ground truth of one scene.

    Attributes:
        name: the scene's folder name.
        config: the settings it was made with.
        levels: one `LevelGT` per `config.levels`, coarse first (16 / 8 / 4 cm).
        fragments: in order.
        keyframes: (K,) int64 keyframe positions in the sequence.
        info: what gt.json records (source, counts, timings).
    """

    name: str
    config: GroundTruthConfig
    levels: tuple[LevelGT, ...]
    fragments: tuple[FragmentGT, ...]
    keyframes: np.ndarray
    info: dict = field(default_factory=dict)


def fragment_targets(scene_gt: SceneGT, fragment_index: int, level: int) -> dict:
    """The training targets of one fragment at one level: an integer crop, no resampling.

    Args:
        scene_gt: from `load_scene_gt` (or `build_scene_gt`).
        fragment_index: which fragment.
        level: 0 = coarsest (16 cm), len(levels) - 1 = finest (4 cm).
    Returns:
        {"grid": the FBV's `VoxelGrid` at this level,
         "tsdf": (X, Y, Z) float32 in units of "trunc_m", in [-1, 1], +1 outside the scene,
         "observed": (X, Y, Z) bool, False outside the scene grid,
         "semantic": (X, Y, Z) uint16, "instance": (X, Y, Z) int32 (0 outside),
         "trunc_m": float, "frame_ids", "frame_indices": (n,) int64}.
    """
    if not 0 <= fragment_index < len(scene_gt.fragments):
        raise IndexError(f"fragment {fragment_index} out of range "
                         f"(scene {scene_gt.name} has {len(scene_gt.fragments)})")
    if not 0 <= level < len(scene_gt.levels):
        raise IndexError(f"level {level} out of range ({len(scene_gt.levels)} levels)")
    frag = scene_gt.fragments[fragment_index]
    vol = scene_gt.levels[level]
    grid = frag.fbv.coarser(scene_gt.config.levels[level])
    out = {"grid": grid, "trunc_m": vol.trunc_m, "frame_ids": frag.frame_ids.copy(),
           "frame_indices": frag.frame_indices.copy()}
    for name, fill, dtype in (("tsdf", 1.0, np.float32), ("observed", False, np.bool_),
                              ("semantic", 0, np.uint16), ("instance", 0, np.int32)):
        out[name] = crop(getattr(vol, name), frag.offsets[level], grid.dims, fill, dtype)
    return out


def crop(volume: np.ndarray, offset: tuple[int, int, int], dims: tuple[int, int, int],
         fill: float | bool | int, dtype: type) -> np.ndarray:
    """`volume[offset : offset + dims]` with `fill` where the box leaves the volume.

    Args:
        volume: (X, Y, Z) array. offset: (3,) integer start, may be negative.
        dims: (3,) size of the box. fill: value outside. dtype: of the result.
    Returns:
        (dims) array of `dtype`.
    """
    out = np.full(dims, fill, dtype=dtype)
    src, dst = [], []
    for o, d, n in zip(offset, dims, volume.shape):
        lo, hi = max(o, 0), min(o + d, n)
        if hi <= lo:
            return out
        src.append(slice(lo, hi))
        dst.append(slice(lo - o, hi - o))
    out[tuple(dst)] = volume[tuple(src)]
    return out
