"""The settings of ground-truth generation (paper values by default)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields

from eprecon.data.keyframes import KEYFRAME_RULES
from eprecon.data.labels import THING_IDS


@dataclass(frozen=True)
class GroundTruthConfig:
    """How ground truth is made from a scene.

    Attributes:
        voxel_size_m: edge of the finest voxels, metres (paper: 4 cm).
        levels: voxel size of each level relative to `voxel_size_m`, coarse first
            (paper: 16 / 8 / 4 cm = (4, 2, 1)); each must divide the one before and
            `snap_voxels`, so that all levels and all fragments share one lattice.
        trunc_voxels: TSDF truncation of each level in that level's voxels (paper: 3,
            i.e. 12 cm at 4 cm).
        max_depth_m: depth beyond this is not fused, and ends each view's frustum for
            the FBV (paper: 3 m).
        fbv_dims: voxels of the fragment bounding volume at the finest level (96^3 =
            3.84 m at 4 cm).
        snap_voxels: FBV and scene-grid origins lie on the world lattice of this many
            finest voxels (8 = 32 cm at 4 cm).
        fbv_z_min_m: height of the FBV's floor in z-up worlds (ScanNet, the generator):
            the reference starts the volume a little below the floor rather than
            centring it on tall frusta; None centres it. Ignored when the reader does
            not know that +z is up.
        fragment_size: keyframes per fragment (paper: 9).
        min_fragment_size: shortest last fragment kept (see `make_fragments`).
        min_rotation_deg, min_translation_m, keyframe_rule: the keyframe rule (see
            `select_keyframes`).
        margin_m: extra border of the scene grid around what the cameras observed;
            None = the coarsest level's truncation plus one coarse voxel, which keeps
            the whole truncation band behind every observed surface inside.
        bounds_pixel_stride: every n-th depth pixel (per axis) bounds the scene grid.
        thing_ids: NYU40 ids that carry instances; all other voxels (wall, floor,
            ceiling, classes outside the benchmark, unlabelled) get instance 0, as the
            generator does for stuff and ceiling and as the panoptic head predicts.
        tsdf_dtype: "float16" (default; 5e-4 of the truncation, 0.06 mm at 4 cm) or
            "float32", on disk.
        chunk_voxels: voxels per vectorised step (memory ~ 100-200 bytes each).
    """

    voxel_size_m: float = 0.04
    levels: tuple[int, ...] = (4, 2, 1)
    trunc_voxels: float = 3.0
    max_depth_m: float = 3.0
    fbv_dims: tuple[int, int, int] = (96, 96, 96)
    snap_voxels: int = 8
    fbv_z_min_m: float | None = -0.2
    fragment_size: int = 9
    min_fragment_size: int = 3
    min_rotation_deg: float = 15.0
    min_translation_m: float = 0.1
    keyframe_rule: str = "or"
    margin_m: float | None = None
    bounds_pixel_stride: int = 4
    thing_ids: tuple[int, ...] = THING_IDS
    tsdf_dtype: str = "float16"
    chunk_voxels: int = 1 << 18

    def __post_init__(self) -> None:
        for name in ("levels", "fbv_dims", "thing_ids"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if not (math.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise ValueError(f"voxel_size_m must be positive, got {self.voxel_size_m}")
        if not self.levels or any(f < 1 for f in self.levels):
            raise ValueError(f"levels must be positive factors, got {self.levels}")
        for a, b in zip(self.levels, self.levels[1:]):
            if a <= b or a % b:
                raise ValueError(f"levels must decrease, each dividing the one before, got "
                                 f"{self.levels}")
        if self.snap_voxels < 1 or self.snap_voxels % self.levels[0]:
            raise ValueError(f"snap_voxels ({self.snap_voxels}) must be a multiple of the "
                             f"coarsest level factor ({self.levels[0]})")
        if len(self.fbv_dims) != 3 or any(d < 1 or d % self.snap_voxels for d in self.fbv_dims):
            raise ValueError(f"fbv_dims {self.fbv_dims} must be 3 multiples of snap_voxels "
                             f"({self.snap_voxels})")
        if not (math.isfinite(self.trunc_voxels) and self.trunc_voxels > 0):
            raise ValueError(f"trunc_voxels must be positive, got {self.trunc_voxels}")
        if not (math.isfinite(self.max_depth_m) and self.max_depth_m > 0):
            raise ValueError(f"max_depth_m must be positive, got {self.max_depth_m}")
        if self.fragment_size < 1 or not 1 <= self.min_fragment_size <= self.fragment_size:
            raise ValueError(f"need fragment_size >= 1 and 1 <= min_fragment_size <= "
                             f"fragment_size, got {self.fragment_size}, "
                             f"{self.min_fragment_size}")
        if self.keyframe_rule not in KEYFRAME_RULES:
            raise ValueError(f"keyframe_rule must be one of {KEYFRAME_RULES}, got "
                             f"{self.keyframe_rule!r}")
        if self.margin_m is not None and not (math.isfinite(self.margin_m)
                                              and self.margin_m >= 0):
            raise ValueError(f"margin_m must be None or >= 0, got {self.margin_m}")
        if self.bounds_pixel_stride < 1 or self.chunk_voxels < 1:
            raise ValueError("bounds_pixel_stride and chunk_voxels must be >= 1")
        if self.tsdf_dtype not in ("float16", "float32"):
            raise ValueError(f"tsdf_dtype must be float16 or float32, got {self.tsdf_dtype!r}")

    # -- derived ----------------------------------------------------------------------
    def level_voxel_size_m(self, level: int) -> float:
        """Voxel edge of level `level` (0 = coarsest), metres."""
        return self.voxel_size_m * self.levels[level]

    def level_trunc_m(self, level: int) -> float:
        """Truncation distance of level `level`, metres."""
        return self.trunc_voxels * self.level_voxel_size_m(level)

    @property
    def scene_margin_m(self) -> float:
        if self.margin_m is not None:
            return self.margin_m
        return self.level_trunc_m(0) + self.level_voxel_size_m(0)

    # -- serialisation ----------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready dict (tuples as lists)."""
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, data: dict) -> GroundTruthConfig:
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown ground-truth settings {sorted(unknown)}")
        return cls(**data)


def level_file_name(voxel_size_m: float) -> str:
    """`volumes_4cm.npz` for 0.04 m (`volumes_2.5cm.npz` for 0.025 m)."""
    return f"volumes_{round(voxel_size_m * 100, 6):g}cm.npz"
