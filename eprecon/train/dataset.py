"""Training fragments: keyframe images, poses, the FBV and dense targets per level.

    ds = FragmentDataset("data/train", "train", image_size=(240, 320),
                         augment=AugmentConfig(), seed=0)
    for sample in ds.iterate(epoch=3):          # scenes shuffled, fragments in order
        out, state = net(sample.input, state, sample.targets)

Order. The GRU fusion carries a scene state from fragment to fragment, so a scene's
fragments are always yielded in order and one scene at a time; only the order of the
scenes changes, per epoch, from a generator seeded by (seed, epoch). Under data
parallelism rank r takes every world_size-th scene of that order, and every rank's
sequence is cut to the shortest one so that all ranks take the same number of steps.

Augmentation (training only, all draws from explicit generators seeded by (seed, epoch,
scene), never from global RNG, never inside the model):
- geometry, ONE rigid transform per scene and epoch (every fragment of a scene gets the
  same one, so the scene state carried between fragments stays in one world frame): a
  rotation by a multiple of 90 degrees about the gravity axis (+z) through a pivot on the
  coarsest level's lattice, then a translation by whole coarsest voxels. Why so
  restricted: the targets are dense grids on the world lattice, and exactly these
  transforms map the lattice onto itself, voxel centre onto voxel centre, so the
  transformed targets are an exact permutation of the stored ones (`np.rot90`) on an FBV
  whose origin is again on every level's lattice; any other angle or shift would need
  resampling the TSDF and labels (blurring the band and inventing labels at edges).
  Poses are mapped by the same transform, so targets and cameras stay consistent.
- photometric, one draw per fragment (its views are matched against each other by the
  depth prior, so they keep one look): brightness, contrast, saturation and hue jitter.
"""

from __future__ import annotations

import json
import logging
import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from eprecon.data.frames import DataError, on_colour_grid
from eprecon.data.groundtruth import FragmentGT, SceneGT, fragment_targets, load_scene_gt
from eprecon.data.labels import SCANNET20_IDS
from eprecon.data.readers import open_sequence
from eprecon.data.readers.common import decode_image, read_depth, read_rgb
from eprecon.data.readers.scannet import find_role_files, read_scannet_pose
from eprecon.geometry.camera import Intrinsics
from eprecon.geometry.volume import VoxelGrid
from eprecon.inference import resize_view
from eprecon.model.types import FragmentInput, LevelTargets
from eprecon.train.sweep_input import SceneSweeps, SweepInput, as_input_depth

log = logging.getLogger(__name__)

SPLITS_JSON = "splits.json"
# Purposes mixed into the seed sequences; never renumber (it changes the data order).
_SEED_ORDER, _SEED_GEOMETRY, _SEED_COLOR = range(3)


# --------------------------------------------------------------------------- augmentation


@dataclass(frozen=True)
class AugmentConfig:
    """What training augmentation may do (see the module docstring).

    Attributes:
        rotate: rotate each scene by a uniformly drawn multiple of 90 degrees about +z.
        max_shift_m: translate each scene by up to this much along x and y, metres,
            rounded to whole coarsest voxels (uniform over the whole-voxel shifts).
        max_shift_z_m: the same along z (0: keep heights, as the FBV's floor convention
            `fbv_z_min_m` is a height).
        brightness, contrast, saturation: factors drawn uniformly from [1 - x, 1 + x].
        hue: hue rotation drawn uniformly from [-x, x], in turns (1 = 360 degrees).
    """

    rotate: bool = True
    max_shift_m: float = 1.0
    max_shift_z_m: float = 0.0
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.02

    def __post_init__(self) -> None:
        for name in ("max_shift_m", "max_shift_z_m", "brightness", "contrast", "saturation",
                     "hue"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"AugmentConfig.{name} must be finite and >= 0, got {v}")
        for name in ("brightness", "contrast", "saturation"):
            if getattr(self, name) >= 1:
                raise ValueError(f"AugmentConfig.{name} must be < 1")
        if self.hue > 0.5:
            raise ValueError("AugmentConfig.hue must be <= 0.5 turns")


def _rot_z(quarter_turns: int) -> np.ndarray:
    """(3, 3) int64 rotation by `quarter_turns` * 90 degrees about +z (x towards y)."""
    c, s = ((1, 0), (0, 1), (-1, 0), (0, -1))[quarter_turns % 4]
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.int64)


@dataclass(frozen=True)
class SceneTransform:
    """A rigid map of the world onto itself that keeps the voxel lattice:
    p -> R (p - q) + q + t, R a quarter-turn rotation about +z, q and t whole voxels of
    the coarsest level (`lattice_m`).

    Attributes:
        quarter_turns: R's angle in quarter turns (0..3), counter-clockwise seen from +z.
        pivot: (3,) q in lattice units. shift: (3,) t in lattice units.
        lattice_m: edge of the lattice unit (the coarsest voxel), metres.
    """

    quarter_turns: int = 0
    pivot: tuple[int, int, int] = (0, 0, 0)
    shift: tuple[int, int, int] = (0, 0, 0)
    lattice_m: float = 0.16

    @property
    def is_identity(self) -> bool:
        return self.quarter_turns % 4 == 0 and not any(self.shift)

    def matrix(self) -> np.ndarray:
        """(4, 4) float64 new_world_from_world."""
        r = _rot_z(self.quarter_turns).astype(np.float64)
        q = np.asarray(self.pivot, dtype=np.float64) * self.lattice_m
        t = np.asarray(self.shift, dtype=np.float64) * self.lattice_m
        out = np.eye(4)
        out[:3, :3] = r
        out[:3, 3] = q + t - r @ q
        return out

    def apply_poses(self, world_from_cam: np.ndarray) -> np.ndarray:
        """(V, 4, 4) float64 poses in the new world."""
        return self.matrix()[None] @ np.asarray(world_from_cam, dtype=np.float64)

    def apply_grid(self, grid: VoxelGrid) -> VoxelGrid:
        """The image of `grid`'s box: a grid on the same lattice (x / y dims swap for odd
        turns). Raises ValueError when the grid is not on the lattice."""
        cell = round(self.lattice_m / grid.voxel_size_m)
        if cell < 1 or abs(cell * grid.voxel_size_m - self.lattice_m) > 1e-9 * self.lattice_m:
            raise ValueError(f"voxel size {grid.voxel_size_m} m does not divide the "
                             f"{self.lattice_m} m lattice")
        lo = np.asarray(grid.origin_m, dtype=np.float64) / self.lattice_m
        lo_i = np.round(lo).astype(np.int64)
        if np.abs(lo - lo_i).max() > 1e-6 or any(d % cell for d in grid.dims):
            raise ValueError(f"grid {grid} is not on the {self.lattice_m} m lattice")
        hi_i = lo_i + np.asarray(grid.dims, dtype=np.int64) // cell
        r = _rot_z(self.quarter_turns)
        q = np.asarray(self.pivot, dtype=np.int64)
        t = np.asarray(self.shift, dtype=np.int64)
        a, b = r @ (lo_i - q) + q + t, r @ (hi_i - q) + q + t
        new_lo = np.minimum(a, b)
        dims = grid.dims
        if self.quarter_turns % 2:
            dims = (dims[1], dims[0], dims[2])
        return VoxelGrid(tuple(float(v * self.lattice_m) for v in new_lo), grid.voxel_size_m,
                         dims)

    def apply_volume(self, volume: np.ndarray) -> np.ndarray:
        """A (X, Y, Z) volume of a grid, as a volume of `apply_grid(grid)`: new voxel v
        holds the value of the old voxel whose centre maps to v's centre.

        np.rot90(m, k, axes=(0, 1))[i, j] = m[j, Y - 1 - i] for k = 1, which is exactly
        the counter-clockwise turn's pull-back (the box rotates about its own centre, and
        the translation part only moves the origin)."""
        k = self.quarter_turns % 4
        return np.ascontiguousarray(np.rot90(volume, k, axes=(0, 1))) if k else volume


def draw_scene_transform(config: AugmentConfig, pivot_m: np.ndarray, lattice_m: float,
                         generator: torch.Generator) -> SceneTransform:
    """One scene's geometric augmentation.

    Args:
        pivot_m: (3,) the point to rotate about, metres (rounded to the lattice), e.g. the
            centre of the scene's first FBV.
        lattice_m: the coarsest voxel edge, metres.
        generator: the only source of randomness.
    """
    turns = int(torch.randint(0, 4, (1,), generator=generator)) if config.rotate else 0
    shift = []
    for limit in (config.max_shift_m, config.max_shift_m, config.max_shift_z_m):
        n = math.floor(limit / lattice_m + 1e-9)
        shift.append(int(torch.randint(-n, n + 1, (1,), generator=generator)) if n else 0)
    pivot = tuple(int(v) for v in np.round(np.asarray(pivot_m, dtype=np.float64) / lattice_m))
    return SceneTransform(turns, pivot, tuple(shift), float(lattice_m))


@dataclass(frozen=True)
class ColorJitter:
    """One photometric draw: factors for brightness, contrast, saturation; hue in turns."""

    brightness: float = 1.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue: float = 0.0

    def apply(self, images: Tensor) -> Tensor:
        """(V, 3, H, W) float RGB in [0, 1] -> jittered, clamped to [0, 1], in this order:
        brightness (scale), contrast (about each image's mean grey), saturation (about each
        pixel's grey), hue (rotation of the chroma plane of YIQ, which keeps luma)."""
        x = images * self.brightness
        w = torch.tensor([0.299, 0.587, 0.114], dtype=x.dtype, device=x.device)
        grey = (x * w[:, None, None]).sum(1, keepdim=True)
        x = (x - grey.mean((2, 3), keepdim=True)) * self.contrast + grey.mean((2, 3), keepdim=True)
        grey = (x * w[:, None, None]).sum(1, keepdim=True)
        x = grey + (x - grey) * self.saturation
        if self.hue:
            to_yiq = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322],
                                   [0.211, -0.523, 0.312]], dtype=torch.float64)
            a = 2.0 * math.pi * self.hue
            rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)],
                                [0.0, math.sin(a), math.cos(a)]], dtype=torch.float64)
            m = (torch.linalg.inv(to_yiq) @ rot @ to_yiq).to(x.dtype)
            x = torch.einsum("ij,vjhw->vihw", m, x)
        return x.clamp(0.0, 1.0)


def draw_color_jitter(config: AugmentConfig, generator: torch.Generator) -> ColorJitter:
    """One fragment's photometric augmentation; `generator` is the only randomness."""
    u = torch.rand(4, generator=generator, dtype=torch.float64).tolist()
    return ColorJitter(1.0 + config.brightness * (2 * u[0] - 1),
                       1.0 + config.contrast * (2 * u[1] - 1),
                       1.0 + config.saturation * (2 * u[2] - 1),
                       config.hue * (2 * u[3] - 1))


def _generator(seed: int, *keys: int) -> torch.Generator:
    """A torch generator seeded from a seed sequence of (seed, *keys): independent
    streams per purpose, epoch and scene, reproducible on any machine."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *[int(k) & 0xFFFFFFFF
                                                              for k in keys]])
    return torch.Generator().manual_seed(int(state.generate_state(1, np.uint64)[0] >> 1))


def _scene_key(name: str) -> int:
    """A stable number per scene name (independent of which other scenes are present)."""
    return zlib.crc32(name.encode("utf-8"))


# --------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class FragmentSample:
    """One training fragment.

    Attributes:
        input: the network's input (images resized to the dataset's image size, their
            intrinsics, augmented poses, the augmented FBV).
        targets: coarse, medium, fine `LevelTargets` over `input.fbv` (augmented alike).
        scene: the scene's folder name. fragment_index: its fragment number.
        frame_ids: (V,) int64 the keyframes' numbers (color/{id}.jpg).
        transform: (4, 4) float64 new_world_from_world of the augmentation (identity
            without one): the stored scene is `transform^-1` of what the sample shows.
        view_depth_m: (V, 1, H / 4, W / 4) float32 depth of the views, metres, 0 where
            unknown (the depth cue's target; per-camera depth is unchanged by the
            augmentation); None unless the dataset loads depth and the scene has it.
        view_semantic: (V, H / 4, W / 4) int64 ScanNet-20 training ids of the views'
            pixels, -1 where no benchmark class (the semantic cue's target); None unless
            the dataset loads labels and the scene has label images.
    """

    input: FragmentInput
    targets: list[LevelTargets]
    scene: str
    fragment_index: int
    frame_ids: np.ndarray
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    view_depth_m: Tensor | None = None
    view_semantic: Tensor | None = None


class _SceneFrames:
    """Keyframe images and poses of one scene by frame id.

    ScanNet layouts (what `make-data` writes and ScanNet exports) are read file by file;
    other layouts go through their reader, which decodes frames in order until the
    wanted ids are found (slower, but any layout the ground truth accepts works)."""

    def __init__(self, scene_dir: Path, load_depth: bool = False,
                 load_labels: bool = False) -> None:
        self.scene_dir = scene_dir
        # The reader with labels on maps label images to NYU40 ids (ScanNet's table).
        self.reader = open_sequence(scene_dir, load_depth=load_depth or load_labels,
                                    load_labels=load_labels)
        self.color: dict[int, Path] | None = None
        self.pose: dict[int, Path] | None = None
        self.depth: dict[int, Path] | None = None
        self.semantic: dict[int, Path] | None = None
        if self.reader.format_name == "scannet":
            self.color, _ = find_role_files(scene_dir, "color")
            self.pose, _ = find_role_files(scene_dir, "pose")
            self.depth, _ = find_role_files(scene_dir, "depth")
            if load_labels:
                self.semantic, _ = find_role_files(scene_dir, "semantic")

    def _on_colour_grid(self, image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """A depth-camera image on the colour camera's grid (`on_colour_grid`)."""

        return on_colour_grid(image, self.reader.intrinsics, self.reader.depth_intrinsics,
                              size)

    def depths(self, frame_ids: np.ndarray, size: tuple[int, int]) -> np.ndarray | None:
        """(V, h, w) float32 metres of the keyframes' depth images on the colour camera's
        pixel grid resized to `size` = (h, w) (`_on_colour_grid`; 0 = unknown), or None
        when the scene has no depth (only ScanNet layouts are read here).

        Raises:
            DataError: a depth image that is listed but unreadable.
        """

        files = self.depth  # set for ScanNet layouts only
        if not files or any(int(i) not in files for i in frame_ids):
            return None
        units = float(getattr(self.reader, "depth_units_per_m", 1000.0))
        out = []
        for i in frame_ids:
            d = read_depth(files[int(i)], units)
            if d is None:
                raise DataError(files[int(i)], "unreadable depth image (expected uint16)")
            out.append(self._on_colour_grid(d, size).astype(np.float32))
        return np.stack(out)

    def semantics(self, frame_ids: np.ndarray, size: tuple[int, int]) -> np.ndarray | None:
        """(V, h, w) int64 ScanNet-20 training ids (0..19; -1 for unlabelled pixels and
        classes outside the benchmark) of the keyframes' label images on the colour
        camera's grid resized to `size` (`_on_colour_grid`), or None when the scene has
        no label images (only ScanNet layouts are read here).

        Raises:
            DataError: a label image that is listed but unreadable.
        """


        files = self.semantic
        if not files or any(int(i) not in files for i in frame_ids):
            return None
        lut = np.full(65536, -1, dtype=np.int64)
        lut[list(SCANNET20_IDS)] = np.arange(len(SCANNET20_IDS))
        out = []
        for i in frame_ids:
            raw = decode_image(files[int(i)], cv2.IMREAD_UNCHANGED)
            if raw is None or raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
                raise DataError(files[int(i)], "unreadable label image (expected 8 or 16 bit "
                                               "single channel)")
            nyu = self.reader.nyu40_ids(raw)
            out.append(lut[self._on_colour_grid(nyu, size).astype(np.int64)])
        return np.stack(out)

    def sweeps(self, config: SweepInput, seed: int) -> SceneSweeps:
        """The scene's `SceneSweeps` over every frame with a valid pose (ScanNet layouts).

        Raises:
            DataError: not a ScanNet layout, or no valid pose.
        """
        if self.color is None or self.pose is None or self.reader.intrinsics is None:
            raise DataError(self.scene_dir, "plane-sweep input needs a ScanNet layout")
        poses = {i: p for i in sorted(set(self.color) & set(self.pose))
                 if (p := read_scannet_pose(self.pose[i])) is not None}
        if not poses:
            raise DataError(self.scene_dir, "no frame with a valid pose")
        color = self.color

        def load(i: int) -> np.ndarray:
            rgb = read_rgb(color[i])
            if rgb is None:
                raise DataError(color[i], "unreadable colour image")
            return rgb

        return SceneSweeps(poses, load, self.reader.intrinsics, config, seed)

    def frames(self, frame_ids: np.ndarray) -> list[tuple[np.ndarray, Intrinsics, np.ndarray]]:
        """Per id: ((H, W, 3) uint8 RGB, its intrinsics, (4, 4) float64 world_from_cam).

        Raises:
            DataError: a missing or unreadable image or pose.
        """
        ids = [int(i) for i in frame_ids]
        if self.color is not None and self.pose is not None:
            out = []
            k = self.reader.intrinsics
            assert k is not None
            for i in ids:
                if i not in self.color or i not in self.pose:
                    raise DataError(self.scene_dir, f"keyframe {i} has no colour image or pose")
                rgb = read_rgb(self.color[i])
                if rgb is None:
                    raise DataError(self.color[i], "unreadable colour image")
                if (rgb.shape[1], rgb.shape[0]) != (k.width, k.height):
                    raise DataError(self.color[i], f"image is {rgb.shape[1]}x{rgb.shape[0]}, "
                                                   f"the intrinsics {k.width}x{k.height}")
                pose = read_scannet_pose(self.pose[i])
                if pose is None:
                    raise DataError(self.pose[i], "keyframe pose is invalid (-inf / nan)")
                out.append((rgb, k, pose))
            return out
        wanted = set(ids)
        found: dict[int, tuple[np.ndarray, Intrinsics, np.ndarray]] = {}
        for frame in self.reader:
            fid = int(frame.extras.get("frame_id", frame.index))
            if fid in wanted and frame.world_from_cam is not None:
                found[fid] = (frame.image, frame.intrinsics, frame.world_from_cam)
                if len(found) == len(wanted):
                    break
        missing = [i for i in ids if i not in found]
        if missing:
            raise DataError(self.scene_dir, f"keyframes {missing[:5]} not found by the reader")
        return [found[i] for i in ids]


def _resize(rgb: np.ndarray, k: Intrinsics, size: tuple[int, int]
            ) -> tuple[np.ndarray, Intrinsics]:
    # The same resize as inference, so the network sees training and test images alike.
    return resize_view(rgb, k, size)


# --------------------------------------------------------------------------- dataset


@dataclass(frozen=True)
class _SceneEntry:
    name: str
    scene_dir: Path
    gt_dir: Path
    fragments: tuple[FragmentGT, ...]
    levels: tuple[int, ...]


def read_splits(path: Path) -> dict[str, list[str]]:
    """`splits.json` as {"train": [...], "val": [...], "test": [...]}.

    Raises:
        DataError: missing or malformed.
    """
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(path, "no splits file (run `eprecon make-gt`)") from None
    except (OSError, ValueError) as err:
        raise DataError(path, f"unreadable: {err}") from None
    out = {}
    for name in ("train", "val", "test"):
        value = data.get(name, []) if isinstance(data, dict) else None
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise DataError(path, f"{name!r} must be a list of scene names")
        out[name] = value
    return out


class FragmentDataset:
    """The fragments of one split of a dataset folder, with their targets.

    Args:
        data_dir: folder of scene folders with ground truth (`eprecon make-gt`).
        split: "train", "val" or "test" (from splits.json), or None for every scene
            with ground truth.
        image_size: (H, W) the images are resized to (intrinsics scaled alike).
        augment: training augmentation, or None.
        seed: seeds the scene order and the augmentation (with the epoch).
        gt_root: where ground truth lives when it was made with `make-gt --out`
            (GT_ROOT/SCENE/ and GT_ROOT/splits.json); default SCENE/gt and
            DATA/splits.json.
        shuffle: shuffle the scene order per epoch (default: when augmenting).
        scenes: use exactly these scene names instead of a split.
        load_depth: also read each keyframe's depth image (`FragmentSample.view_depth_m`,
            the depth cue's target; ScanNet layouts).
        load_labels: also read each keyframe's label image (`FragmentSample.view_semantic`,
            the semantic cue's target; ScanNet layouts).
        sweep_input: give each fragment measured depth (`FragmentInput.depth_m`): its
            keyframes' plane-sweep depth on poses disturbed per frame, and those poses as
            the input's (`eprecon.train.sweep_input`; ScanNet layouts). None: none.

    Raises:
        DataError: missing folders, splits or ground truth, or ground truth whose levels
            disagree between scenes.
    """

    def __init__(self, data_dir: str | Path, split: str | None = "train",
                 image_size: tuple[int, int] = (240, 320), augment: AugmentConfig | None = None,
                 seed: int = 0, gt_root: str | Path | None = None, shuffle: bool | None = None,
                 scenes: list[str] | None = None, load_depth: bool = False,
                 load_labels: bool = False, sweep_input: SweepInput | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.sweep_input = sweep_input
        self.load_depth = bool(load_depth)
        self.load_labels = bool(load_labels)
        self.gt_root = Path(gt_root) if gt_root is not None else None
        if not self.data_dir.is_dir():
            raise DataError(self.data_dir, "not a folder")
        h, w = (int(v) for v in image_size)
        if h < 1 or w < 1:
            raise ValueError(f"image_size must be positive, got {image_size}")
        self.image_size = (h, w)
        self.augment = augment
        self.seed = int(seed)
        self.shuffle = augment is not None if shuffle is None else bool(shuffle)
        self.split = split
        if scenes is None:
            scenes = self._split_scenes(split)
        self._entries = [self._entry(name) for name in scenes]
        levels = {e.levels for e in self._entries}
        if len(levels) > 1:
            raise DataError(self.data_dir, f"scenes have ground truth with different levels "
                                           f"{sorted(levels)}")
        self.levels: tuple[int, ...] = next(iter(levels)) if levels else ()
        empty = [e.name for e in self._entries if not e.fragments]
        if empty:
            log.info("%d scene(s) without fragments skipped: %s", len(empty), ", ".join(empty))
        self._entries = [e for e in self._entries if e.fragments]
        self._by_name = {e.name: e for e in self._entries}
        self._cache: tuple[str, SceneGT, _SceneFrames] | None = None
        self._sweeps: SceneSweeps | None = None

    # -- what is in it
    def _split_scenes(self, split: str | None) -> list[str]:
        if split is None:
            root = self.gt_root or self.data_dir
            names = sorted(p.name for p in self.data_dir.iterdir() if p.is_dir()
                           and ((root / p.name / "gt.json").is_file() if self.gt_root
                                else (p / "gt" / "gt.json").is_file()))
            return names
        if split not in ("train", "val", "test"):
            raise ValueError(f"split must be train, val, test or None, got {split!r}")
        return read_splits((self.gt_root or self.data_dir) / SPLITS_JSON)[split]

    def _entry(self, name: str) -> _SceneEntry:
        scene_dir = self.data_dir / name
        if not scene_dir.is_dir():
            raise DataError(scene_dir, "scene folder listed in the splits is missing")
        gt_dir = self.gt_root / name if self.gt_root is not None else scene_dir / "gt"
        try:
            info = json.loads((gt_dir / "gt.json").read_text(encoding="utf-8"))
            frag = json.loads((gt_dir / "fragments.json").read_text(encoding="utf-8"))
            fragments = tuple(FragmentGT.from_dict(f) for f in frag["fragments"])
            levels = tuple(int(v) for v in info["config"]["levels"])
        except FileNotFoundError as err:
            raise DataError(err.filename or gt_dir, "no ground truth (run `eprecon make-gt`)"
                            ) from None
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise DataError(gt_dir, f"malformed ground truth: {err}") from None
        if not info.get("complete"):
            raise DataError(gt_dir / "gt.json", "ground truth is incomplete")
        return _SceneEntry(name, scene_dir, gt_dir, fragments, levels)

    @property
    def scenes(self) -> list[str]:
        """Scene names with at least one fragment, sorted as listed."""
        return [e.name for e in self._entries]

    def scene_dir(self, name: str) -> Path:
        """The folder of scene `name` (KeyError for a scene not in this dataset)."""
        return self._by_name[name].scene_dir

    def scene_sequences(self) -> list[tuple[str, list[int]]]:
        """(scene, [fragment indices in order]) per scene, in listing order."""
        return [(e.name, [f.index for f in e.fragments]) for e in self._entries]

    def __len__(self) -> int:
        return sum(len(e.fragments) for e in self._entries)

    def __getitem__(self, i: int) -> FragmentSample:
        """Fragment `i` in listing order (scenes in order, fragments in order), epoch 0."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"fragment {i} out of range ({len(self)})")
        i %= len(self)
        for e in self._entries:
            if i < len(e.fragments):
                return self.load(e.name, e.fragments[i].index)
            i -= len(e.fragments)
        raise AssertionError("unreachable")

    # -- order
    def scene_order(self, epoch: int) -> list[str]:
        """The scenes of an epoch: shuffled by a generator seeded with (seed, epoch) when
        shuffling, else in listing order."""
        names = self.scenes
        if not self.shuffle or len(names) < 2:
            return names
        g = _generator(self.seed, _SEED_ORDER, epoch)
        return [names[int(j)] for j in torch.randperm(len(names), generator=g)]

    def epoch_sequence(self, epoch: int, rank: int = 0, world_size: int = 1
                       ) -> list[tuple[str, int]]:
        """(scene, fragment index) pairs of one rank in an epoch, in the order to train.

        Rank r takes scenes r, r + world_size, ... of `scene_order(epoch)`, each with all
        its fragments in order; every rank's list is cut to the shortest rank's length
        (ranks must take equal numbers of steps), dropping the end of its last scene(s).
        """
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} out of range for world size {world_size}")
        order = self.scene_order(epoch)
        per_rank = [[(s, f.index) for s in order[r::world_size]
                     for f in self._by_name[s].fragments] for r in range(world_size)]
        n = min(len(p) for p in per_rank)
        return per_rank[rank][:n]

    def iterate(self, epoch: int = 0, rank: int = 0, world_size: int = 1, start: int = 0
                ) -> Iterator[FragmentSample]:
        """The samples of `epoch_sequence(epoch, rank, world_size)[start:]`."""
        for scene, index in self.epoch_sequence(epoch, rank, world_size)[start:]:
            yield self.load(scene, index, epoch)

    # -- loading
    def _scene(self, name: str) -> tuple[SceneGT, _SceneFrames]:
        # One scene's volumes in memory at a time: fragments come scene by scene.
        if self._cache is None or self._cache[0] != name:
            self._cache = None
            e = self._by_name[name]
            self._cache = (name, load_scene_gt(e.gt_dir),
                           _SceneFrames(e.scene_dir, self.load_depth, self.load_labels))
            self._sweeps = None if self.sweep_input is None else \
                self._cache[2].sweeps(self.sweep_input, self.seed ^ _scene_key(name))
        return self._cache[1], self._cache[2]

    def scene_transform(self, scene: str, epoch: int) -> SceneTransform:
        """The geometric augmentation of `scene` in `epoch` (identity without augment)."""
        e = self._by_name[scene]
        fbv = e.fragments[0].fbv
        lattice = fbv.voxel_size_m * e.levels[0]
        if self.augment is None:
            return SceneTransform(lattice_m=lattice)
        centre = np.asarray(fbv.origin_m) + 0.5 * np.asarray(fbv.extent_m)
        g = _generator(self.seed, _SEED_GEOMETRY, epoch, _scene_key(scene))
        return draw_scene_transform(self.augment, centre, lattice, g)

    def load(self, scene: str, fragment_index: int, epoch: int = 0) -> FragmentSample:
        """One fragment of one scene, augmented as in `epoch`.

        Raises:
            KeyError: an unknown scene. IndexError: an unknown fragment.
            DataError: unreadable images, poses or ground truth.
        """
        if scene not in self._by_name:
            raise KeyError(f"scene {scene!r} is not in this dataset")
        gt, frames = self._scene(scene)
        pos = next((j for j, f in enumerate(gt.fragments) if f.index == fragment_index), None)
        if pos is None:
            raise IndexError(f"scene {scene} has no fragment {fragment_index}")
        frag = gt.fragments[pos]
        views = frames.frames(frag.frame_ids)
        images, ks, poses = [], [], []
        for rgb, k, pose in views:
            rgb, k = _resize(rgb, k, self.image_size)
            images.append(torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1))
            ks.append(k.matrix(torch.float32))
            poses.append(pose)
        imgs = torch.stack(images).float() / 255.0
        h, w = self.image_size
        quarter = (max(1, h // 4), max(1, w // 4))
        measured = None
        if self._sweeps is not None:
            maps, disturbed = self._sweeps.keyframes(frag.frame_ids, quarter)
            measured, poses = as_input_depth(maps), list(disturbed)
        transform = self.scene_transform(scene, epoch)
        world_from_cam = transform.apply_poses(np.stack(poses))
        if self.augment is not None:
            g = _generator(self.seed, _SEED_COLOR, epoch, _scene_key(scene), fragment_index)
            imgs = draw_color_jitter(self.augment, g).apply(imgs)
        fbv = transform.apply_grid(frag.fbv)
        targets = []
        for level, factor in enumerate(gt.config.levels):
            t = fragment_targets(gt, pos, level)
            if t["grid"] != frag.fbv.coarser(factor):
                raise DataError(self._by_name[scene].gt_dir, f"fragment {fragment_index}: "
                                f"level {level} grid disagrees with the FBV")
            targets.append(LevelTargets(
                torch.from_numpy(transform.apply_volume(t["tsdf"])),
                torch.from_numpy(transform.apply_volume(t["observed"])),
                torch.from_numpy(transform.apply_volume(t["semantic"]).astype(np.int64)),
                torch.from_numpy(transform.apply_volume(t["instance"]).astype(np.int64))))
        inp = FragmentInput(imgs.contiguous(), torch.stack(ks),
                            torch.from_numpy(world_from_cam).float(), fbv, fragment_index,
                            measured)
        depth = labels = None
        if self.load_depth:
            d = frames.depths(frag.frame_ids, quarter)
            depth = None if d is None else torch.from_numpy(d).unsqueeze(1)
        if self.load_labels:
            sem = frames.semantics(frag.frame_ids, quarter)
            labels = None if sem is None else torch.from_numpy(sem)
        return FragmentSample(inp, targets, scene, int(fragment_index),
                              frag.frame_ids.copy(), transform.matrix(), depth, labels)
