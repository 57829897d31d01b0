"""Ground truth for a whole dataset folder, resumable, and its train / val / test split."""

from __future__ import annotations

import hashlib
import logging
import multiprocessing as mp
import re
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from eprecon.data.frames import DataError
from eprecon.data.groundtruth.build import build_scene_gt
from eprecon.data.groundtruth.config import GroundTruthConfig
from eprecon.data.groundtruth.store import atomic_write_json, gt_is_complete, write_scene_gt
from eprecon.data.readers import detect_format

log = logging.getLogger(__name__)

SPLITS_JSON = "splits.json"
SPLIT_NAMES = ("train", "val", "test")
SPLIT_FRACTIONS = (0.8, 0.1, 0.1)
# ScanNet names rescans of one room sceneNNNN_00, _01, ...: they share a split, or the
# same room would be trained on and tested on.
_RESCAN = re.compile(r"^(scene\d+)_\d+$")


def find_scenes(data_dir: str | Path, exclude: Path | None = None) -> list[Path]:
    """Scene folders directly inside `data_dir`, sorted by name.

    A scene is a folder in one of the readers' layouts (`detect_format`); hidden folders,
    half-written generator output (`*.tmp`), `gt` folders and `exclude` (an output root
    inside the data folder) are not.
    """

    data_dir = Path(data_dir)
    out = []
    excluded = exclude.resolve() if exclude is not None else None
    for p in sorted(data_dir.iterdir(), key=lambda q: q.name):
        if (not p.is_dir() or p.name.startswith(".") or p.name.endswith(".tmp")
                or p.name == "gt" or (excluded is not None and p.resolve() == excluded)):
            continue
        try:
            detect_format(p)
        except DataError:
            log.info("%s: not a scene folder, skipped", p)
            continue
        out.append(p)
    return out


def gt_dir_for(scene_dir: Path, out: Path | None) -> Path:
    """SCENE/gt, or OUT/SCENE with an output root."""
    return scene_dir / "gt" if out is None else Path(out) / scene_dir.name


def make_scene_gt(scene_dir: str | Path, gt_dir: str | Path | None = None,
                  config: GroundTruthConfig | None = None, skip_complete: bool = True
                  ) -> tuple[Path, bool]:
    """Build and write one scene's ground truth unless it is already complete.

    Returns:
        (the ground-truth folder, whether it was (re)made).
    Raises:
        DataError: a bad scene.
    """
    cfg = config or GroundTruthConfig()
    scene_dir = Path(scene_dir)
    gt_dir = Path(gt_dir) if gt_dir is not None else scene_dir / "gt"
    if skip_complete and gt_is_complete(gt_dir, cfg):
        return gt_dir, False
    write_scene_gt(build_scene_gt(scene_dir, cfg), gt_dir)
    return gt_dir, True


def _hash_unit(text: str) -> float:
    """A number in [0, 1) fixed by `text` (first 8 bytes of its SHA-256)."""
    return int.from_bytes(hashlib.sha256(text.encode("utf-8")).digest()[:8], "big") / 2**64


def scene_group(name: str) -> str:
    """The room a scene name belongs to: "scene0000" for ScanNet's "scene0000_01"."""
    m = _RESCAN.match(name)
    return m.group(1) if m else name


def make_splits(scene_names: list[str], fractions: tuple[float, float, float] =
                SPLIT_FRACTIONS) -> dict[str, list[str]]:
    """Deterministic train / val / test split by scene.

    Each room (`scene_group`: rescans stay together) draws u in [0, 1) from the SHA-256
    of its name and goes to train for u < 0.8, val for u < 0.9, else test; a scene's
    split depends only on its own name, so adding scenes never moves others. With 3 or
    more rooms, an empty val (then test) takes the room whose u is nearest to its range
    from the largest other split (ties: smaller u) — only small datasets (where 80/10/10
    leaves a split empty) are affected.

    Returns:
        {"train": [...], "val": [...], "test": [...]}, names sorted.
    """
    if len(fractions) != 3 or any(f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-9:
        raise ValueError(f"fractions must be 3 non-negative numbers summing to 1, got "
                         f"{fractions}")
    edges = (0.0, fractions[0], fractions[0] + fractions[1], 1.0)
    groups: dict[str, list[str]] = {}
    for name in scene_names:
        groups.setdefault(scene_group(name), []).append(name)
    u = {g: _hash_unit(g) for g in groups}
    split_of = {g: next(i for i in range(3) if u[g] < edges[i + 1] or i == 2) for g in groups}
    if len(groups) >= 3:
        for missing in (1, 2):
            members = [g for g in groups if split_of[g] == missing]
            if members:
                continue
            sizes = {i: sum(1 for g in groups if split_of[g] == i) for i in range(3)
                     if i != missing}
            donor = max(sizes, key=lambda i: (sizes[i], -i))
            lo, hi = edges[missing], edges[missing + 1]
            candidates = [g for g in groups if split_of[g] == donor]
            chosen = min(candidates, key=lambda g: (max(lo - u[g], u[g] - hi, 0.0), u[g]))
            split_of[chosen] = missing
    out: dict[str, list[str]] = {s: [] for s in SPLIT_NAMES}
    for g, names in groups.items():
        out[SPLIT_NAMES[split_of[g]]].extend(names)
    return {s: sorted(v) for s, v in out.items()}


@dataclass(frozen=True)
class GroundTruthRun:
    """What `make_ground_truth` did.

    Attributes:
        made: ground-truth folders written by this run.
        skipped: folders already complete with the same config (resume).
        splits_path: the splits.json written.
        splits: its content.
    """

    made: list[Path] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    splits_path: Path | None = None
    splits: dict = field(default_factory=dict)


def _one(job: tuple) -> tuple:
    """Worker: (scene, gt_dir, config, threads) -> ("ok", gt_dir, made) or a DataError's
    fields (DataError cannot cross a process boundary: its __init__ takes 3 arguments)."""
    scene, gt_dir, cfg, threads = job
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        path, made = make_scene_gt(scene, gt_dir, cfg)
        return ("ok", str(path), made)
    except DataError as err:
        return ("error", err.path, err.problem, err.line)


def make_ground_truth(data_dir: str | Path, out: str | Path | None = None, workers: int = 1,
                      progress: bool = True, config: GroundTruthConfig | None = None
                      ) -> GroundTruthRun:
    """Ground truth for every scene folder in `data_dir`, then `splits.json`.

    Scenes whose ground truth is complete with the same config are skipped, so a killed
    run resumes. `workers` > 1 runs scenes in processes (one torch thread each).
    splits.json goes to `out` when given (it mirrors the data folder), else `data_dir`.

    Raises:
        DataError: `data_dir` is not a folder or holds no scene folder; or a bad scene
            (the first one met; scenes finished before are kept).
    """

    cfg = config or GroundTruthConfig()
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DataError(data_dir, "not a folder")
    out_root = Path(out) if out is not None else None
    scenes = find_scenes(data_dir, exclude=out_root)
    if not scenes:
        raise DataError(data_dir, "no scene folders in it (expected sub-folders in a "
                                  "ScanNet-like layout, e.g. from `eprecon make-data`)")
    made: list[Path] = []
    # Complete scenes are told apart here, not in a worker: a resumed run starts no process
    # for them.
    skipped = [gt_dir_for(s, out_root) for s in scenes]
    skipped = [d for d in skipped if gt_is_complete(d, cfg)]
    todo = [s for s in scenes if gt_dir_for(s, out_root) not in skipped]
    threads = 1 if workers > 1 and len(todo) > 1 else None
    jobs = [(str(s), str(gt_dir_for(s, out_root)), cfg, threads) for s in todo]

    def record(result: tuple) -> None:
        if result[0] == "error":
            raise DataError(result[1], result[2], result[3])
        (made if result[2] else skipped).append(Path(result[1]))

    bar = tqdm(total=len(jobs), desc="ground truth", unit="scene", disable=not progress)
    try:
        if threads is None:
            for job in jobs:
                record(_one(job))
                bar.update(1)
        else:
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = [pool.submit(_one, job) for job in jobs]
                try:
                    for fut in as_completed(futures):
                        record(fut.result())
                        bar.update(1)
                except BaseException:
                    for f in futures:
                        f.cancel()
                    raise
    finally:
        bar.close()
    splits = make_splits([s.name for s in scenes])
    splits_path = (out_root or data_dir) / SPLITS_JSON
    atomic_write_json(splits_path, {
        "version": 1,
        "rule": "sha256(room name) -> u in [0, 1): train < 0.8 <= val < 0.9 <= test; "
                "rescans sceneNNNN_XX of one room together; with >= 3 rooms val and test "
                "are never empty",
        **splits})
    made.sort()
    skipped.sort()
    return GroundTruthRun(made, skipped, splits_path, splits)
