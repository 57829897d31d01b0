"""Predictions in the ScanNet benchmark's submission format, for its official scripts.

For a scene named S (the ground-truth folder's name) under an output folder OUT:

    OUT/semantic/S.txt                      one NYU40 label id per line, one line per
                                            vertex of S's _vh_clean_2 mesh, in its order
    OUT/instance/S.txt                      one line per predicted instance:
                                            "predicted_masks/S_NNN.txt LABEL SCORE"
    OUT/instance/predicted_masks/S_NNN.txt  one 0/1 per line per mesh vertex

and, with `write_scannet_ground_truth`, the ground truth in the form the official
scripts read as `--gt_path`:

    OUT/gt_semantic/S.txt                   one NYU40 label id per vertex
    OUT/gt_instance/S.txt                   label * 1000 + instance id per vertex

Labels and masks are the prediction transferred to *every* ground-truth vertex (nearest
predicted vertex), seen or not, as the benchmark scores the whole mesh. Semantic ids are
written as predicted (ids outside the 20 classes, e.g. 0 for "none", are the
prediction's; the benchmark does not score them as right). Only instances whose class
is one of the 18 thing classes and whose mask is not empty are written; mask paths are
relative to the instance file, as the format asks. Writing a scene replaces its earlier
files, including masks left over from a run with more instances.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from eprecon.data.labels import THING_IDS


def write_scannet_submission(
    out_dir: str | Path,
    scene: str,
    semantic: np.ndarray,
    instances: np.ndarray,
    instance_info: Mapping[int, tuple[int, float]],
) -> list[Path]:
    """Write one scene's semantic and instance files (module docstring).

    Args:
        out_dir: the submission folder (created if missing).
        scene: the scene name, e.g. "scene0707_00".
        semantic: (V,) NYU40 id per ground-truth vertex.
        instances: (V,) predicted instance id per ground-truth vertex (0 = none).
        instance_info: {instance id: (NYU40 class, confidence)}.
    Returns:
        The files written.
    """
    out = Path(out_dir)
    sem = np.asarray(semantic, dtype=np.int64).reshape(-1)
    ins = np.asarray(instances, dtype=np.int64).reshape(-1)
    if sem.shape != ins.shape:
        raise ValueError(f"semantic and instances differ in length: {sem.shape} vs "
                         f"{ins.shape}")
    (out / "semantic").mkdir(parents=True, exist_ok=True)
    masks_dir = out / "instance" / "predicted_masks"
    masks_dir.mkdir(parents=True, exist_ok=True)
    for old in masks_dir.glob(f"{scene}_*.txt"):
        old.unlink()
    written = []
    sem_path = out / "semantic" / f"{scene}.txt"
    _write_ints(sem_path, sem)
    written.append(sem_path)
    lines = []
    ids = sorted(int(i) for i in np.unique(ins[ins > 0])
                 if int(instance_info[int(i)][0]) in THING_IDS)
    for k, iid in enumerate(ids):
        label, score = instance_info[iid]
        rel = f"predicted_masks/{scene}_{k:03d}.txt"
        _write_ints(out / "instance" / rel, (ins == iid).astype(np.int64))
        written.append(out / "instance" / rel)
        lines.append(f"{rel} {int(label)} {float(score):.6f}\n")
    inst_path = out / "instance" / f"{scene}.txt"
    inst_path.write_text("".join(lines))
    written.append(inst_path)
    return written


def write_scannet_ground_truth(out_dir: str | Path, scene: str, labels: np.ndarray,
                               instances: np.ndarray) -> list[Path]:
    """Write one scene's ground truth in the official scripts' form (module docstring).

    Args:
        out_dir: the submission folder (created if missing).
        scene: the scene name.
        labels: (V,) NYU40 id per ground-truth vertex.
        instances: (V,) instance id per ground-truth vertex (0 = none, < 1000).
    Returns:
        The two files written.
    """
    out = Path(out_dir)
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    ins = np.asarray(instances, dtype=np.int64).reshape(-1)
    if lab.shape != ins.shape:
        raise ValueError(f"labels and instances differ in length: {lab.shape} vs "
                         f"{ins.shape}")
    if ins.size and (ins.min() < 0 or ins.max() >= 1000):
        raise ValueError("instance ids must lie in 0..999 to be encoded as label * 1000 + "
                         "instance")
    paths = [out / "gt_semantic" / f"{scene}.txt", out / "gt_instance" / f"{scene}.txt"]
    for path, values in zip(paths, (lab, lab * 1000 + ins)):
        path.parent.mkdir(parents=True, exist_ok=True)
        _write_ints(path, values)
    return paths


def _write_ints(path: Path, values: np.ndarray) -> None:
    """One integer per line (much faster than np.savetxt for masks of 10^5 vertices)."""
    path.write_text("".join(f"{v}\n" for v in values.tolist()))
