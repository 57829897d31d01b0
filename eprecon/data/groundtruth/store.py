"""Ground truth on disk: one folder per scene, written atomically, read without recomputing.

    SCENE/gt/                      (or OUT/SCENE/ with an output root)
        volumes_16cm.npz  volumes_8cm.npz  volumes_4cm.npz      one per level, compressed:
            tsdf (X, Y, Z) float16|float32 in units of trunc_m, [-1, 1]
            observed (X, Y, Z) bool     semantic (X, Y, Z) uint16 NYU40
            instance (X, Y, Z) int32    origin_m (3,) float64 (grid corner, metres)
            voxel_size_m () float64     dims (3,) int64     trunc_m () float64
        fragments.json   {"version", "scene", "levels": [{"level", "factor",
                          "voxel_size_m", "trunc_m", "file", "grid"}], "keyframes": [...],
                          "fragments": [{"index", "frame_indices", "frame_ids",
                          "fbv": VoxelGrid.to_dict(), "offsets": [[i, j, k] per level]}]}
        gt.json          {"version", "scene", "complete": true, "config", "source",
                          "reader", "counts", "timings_s", "peak_rss_mb", "files"}

Every file goes to a temporary name first and is renamed into place; gt.json is written
last and removed first when a scene is redone, so a folder with gt.json is complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path

import numpy as np

from eprecon.data.frames import DataError
from eprecon.data.groundtruth.config import GroundTruthConfig, level_file_name
from eprecon.data.groundtruth.result import FragmentGT, LevelGT, SceneGT
from eprecon.geometry.volume import VoxelGrid

GT_JSON = "gt.json"
FRAGMENTS_JSON = "fragments.json"
_ARRAYS = {"tsdf": "f", "observed": "b", "semantic": "u", "instance": "i"}


def atomic_write_bytes(path: Path, write) -> None:
    """Call `write(file)` on a temporary file next to `path`, then rename it to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A unique name opened with "xb" (not mkstemp, whose files are private to the user:
    # these must get the umask's permissions like any other output).
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    try:
        with open(tmp, "xb") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_json(path: Path, data: dict) -> None:
    text = json.dumps(data, indent=1, allow_nan=False) + "\n"
    atomic_write_bytes(path, lambda f: f.write(text.encode("utf-8")))


def write_scene_gt(gt: SceneGT, gt_dir: str | Path) -> Path:
    """Write `gt` into `gt_dir` (created); returns the folder."""
    gt_dir = Path(gt_dir)
    gt_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.suppress(FileNotFoundError):
        (gt_dir / GT_JSON).unlink()
    for leftover in gt_dir.glob(".*.tmp"):  # from a run that was killed mid-write
        with contextlib.suppress(OSError):
            leftover.unlink()
    level_entries = []
    for i, (factor, level) in enumerate(zip(gt.config.levels, gt.levels)):
        name = level_file_name(level.grid.voxel_size_m)
        arrays = {k: getattr(level, k) for k in _ARRAYS}

        def write(f, arrays=arrays, level=level) -> None:
            np.savez_compressed(f, **arrays,
                                origin_m=np.asarray(level.grid.origin_m, np.float64),
                                voxel_size_m=np.float64(level.grid.voxel_size_m),
                                dims=np.asarray(level.grid.dims, np.int64),
                                trunc_m=np.float64(level.trunc_m))

        atomic_write_bytes(gt_dir / name, write)
        level_entries.append({"level": i, "factor": factor,
                              "voxel_size_m": level.grid.voxel_size_m,
                              "trunc_m": level.trunc_m, "file": name,
                              "grid": level.grid.to_dict()})
    atomic_write_json(gt_dir / FRAGMENTS_JSON, {
        "version": gt.info.get("version", 1), "scene": gt.name, "levels": level_entries,
        "keyframes": [int(k) for k in gt.keyframes],
        "fragments": [f.to_dict() for f in gt.fragments]})
    files = [e["file"] for e in level_entries] + [FRAGMENTS_JSON]
    # Volumes of another voxel size from an earlier run would look like part of this one.
    for stale in gt_dir.glob("volumes_*.npz"):
        if stale.name not in files:
            stale.unlink()
    atomic_write_json(gt_dir / GT_JSON, {**gt.info, "complete": True,
                                         "config": gt.config.to_dict(), "files": files})
    return gt_dir


def gt_is_complete(gt_dir: str | Path, config: GroundTruthConfig) -> bool:
    """Whether `gt_dir` holds finished ground truth made with exactly `config`."""
    gt_dir = Path(gt_dir)
    try:
        info = json.loads((gt_dir / GT_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    if not isinstance(info, dict) or not info.get("complete"):
        return False
    if info.get("config") != config.to_dict():
        return False
    files = info.get("files")
    if not isinstance(files, list) or not files:
        return False
    return all(isinstance(f, str) and (gt_dir / f).is_file() for f in files)


def resolve_gt_dir(path: str | Path) -> Path:
    """The ground-truth folder of a scene folder (`SCENE/gt`) or the folder itself."""
    path = Path(path)
    if (path / GT_JSON).is_file():
        return path
    return path / "gt"


def load_scene_gt(scene_dir: str | Path) -> SceneGT:
    """Read a scene's ground truth written by `write_scene_gt`.

    Args:
        scene_dir: a scene folder (reads SCENE/gt) or a ground-truth folder itself.
    Raises:
        DataError: missing, incomplete or malformed ground truth (naming the file).
    """
    gt_dir = resolve_gt_dir(scene_dir)
    info = _read_json(gt_dir / GT_JSON)
    if not info.get("complete"):
        raise DataError(gt_dir / GT_JSON, "ground truth is incomplete")
    try:
        config = GroundTruthConfig.from_dict(info["config"])
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(gt_dir / GT_JSON, f"bad config: {err}") from None
    frag = _read_json(gt_dir / FRAGMENTS_JSON)
    try:
        entries = frag["levels"]
        fragments = tuple(FragmentGT.from_dict(f) for f in frag["fragments"])
        keyframes = np.asarray(frag.get("keyframes", []), dtype=np.int64)
    except (KeyError, TypeError, ValueError) as err:
        raise DataError(gt_dir / FRAGMENTS_JSON, f"malformed: {err}") from None
    if len(entries) != len(config.levels):
        raise DataError(gt_dir / FRAGMENTS_JSON, f"{len(entries)} levels but the config "
                                                 f"has {len(config.levels)}")
    levels = tuple(_read_level(gt_dir / e["file"]) for e in entries)
    return SceneGT(str(info.get("scene", gt_dir.parent.name)), config, levels, fragments,
                   keyframes, info)


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DataError(path, "no ground truth (run `eprecon make-gt`)") from None
    except (OSError, ValueError) as err:
        raise DataError(path, f"unreadable: {err}") from None
    if not isinstance(data, dict):
        raise DataError(path, "expected a JSON object")
    return data


def _read_level(path: Path) -> LevelGT:
    try:
        with np.load(path, allow_pickle=False) as z:
            grid = VoxelGrid(tuple(z["origin_m"].tolist()), float(z["voxel_size_m"]),
                             tuple(int(d) for d in z["dims"]))
            arrays = {k: z[k] for k in _ARRAYS}
            trunc = float(z["trunc_m"])
        return LevelGT(grid, trunc, **arrays)
    except FileNotFoundError:
        raise DataError(path, "file is missing") from None
    except (OSError, KeyError, ValueError) as err:
        raise DataError(path, f"not a ground-truth volume: {err}") from None
