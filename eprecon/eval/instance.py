"""3D instance segmentation: AP, AP50 and AP25 over the 18 ScanNet thing classes, by the
ScanNet benchmark's rules (written from their description, not from its scripts).

Masks are sets of ground-truth vertices: the caller transfers each prediction onto them.
On the benchmark protocol these are all vertices of the `_vh_clean_2` mesh; on the
`seen` protocol only the seen ones, for the ground truth and the predictions alike.

- Ground-truth instances: the vertices sharing one (label, instance id) pair, for labels
  of the 18 thing classes (`THING_IDS`); the benchmark's files encode the pair as
  label * 1000 + instance. An instance of fewer than `min_region_vertices` (100) vertices
  is too small: it is neither matched nor missed.
- Void: vertices whose ground-truth label is not a thing class (wall, floor, ceiling,
  unannotated, other NYU40 ids).
- Predictions: one mask, class (NYU40 id) and confidence each. A prediction whose class
  is not a thing class, or whose mask has fewer than `min_region_vertices` vertices, is
  dropped before anything else: it counts for nothing.
- IoU(p, g) = |p & g| / (|g| + |p| - |p & g|) with the whole predicted mask, void
  vertices included, for g of p's class.
- Matching, per IoU threshold t (a pair matches when IoU > t, strictly) and per class:
  the ground-truth instances are taken in id order, and each takes, among the
  predictions overlapping it in prediction order, the first that no instance has taken
  yet and whose IoU exceeds t. A later prediction that also exceeds t with an instance
  already taken is a false positive at the lower of the two confidences (the match
  keeps the higher). An instance left without a prediction is a false negative. A
  prediction whose IoU exceeds t with no instance of its class is a false positive,
  unless the share of its vertices that are void or lie on too-small instances of its
  class exceeds t: then it is left out.
- AP of a class at t: the precision-recall curve has one point per distinct confidence
  (every entry with at least that confidence kept; recall over all ground-truth
  instances), plus (recall 0, precision 1); the area under it by the trapezoid rule.
  A class with ground truth but no prediction has AP 0; a class without ground-truth
  instances has AP NaN and is left out of the means.
- AP averages the 9 thresholds `np.arange(0.5, 0.95, 0.05)` (0.50 ... 0.90); AP50 and
  AP25 use 0.5 and 0.25. The means are over the classes that are not NaN.

Scenes are pooled into one curve per class and threshold, as the benchmark does:
`instance_scene_stats` gives one scene's entries and `instance_metrics` pools them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from eprecon.data.labels import THING_IDS, nyu40_name

# Built as the benchmark builds them, so that an IoU equal to a threshold compares
# exactly as it does there (0.9 is not > 0.9).
AP_THRESHOLDS: tuple[float, ...] = tuple(float(t) for t in np.arange(0.5, 0.95, 0.05))
ALL_THRESHOLDS: tuple[float, ...] = (*AP_THRESHOLDS, 0.25)
DEFAULT_MIN_REGION_VERTICES = 100


@dataclass(frozen=True)
class InstanceSceneStats:
    """One scene's part of the precision-recall curves.

    Attributes:
        entries: {(threshold index into `ALL_THRESHOLDS`, NYU40 thing id): (scores (K,)
            float64, true_positive (K,) bool)}, the scene's curve entries of that class.
        false_negatives: {(threshold index, class): ground-truth instances left without
            a match}.
        num_gt: {class: ground-truth instances that are scored (not too small)}.
        num_pred: {class: predictions that are scored (a thing class, not too small)}.
    """

    entries: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]
    false_negatives: dict[tuple[int, int], int]
    num_gt: dict[int, int]
    num_pred: dict[int, int]


def ground_truth_instances(gt_labels: np.ndarray, gt_instances: np.ndarray
                           ) -> dict[int, tuple[int, int]]:
    """{instance id: (class, vertex count)} of the ground-truth thing instances, an
    instance being the thing-labelled vertices of one id > 0 (panoptic segments).

    The class is the most common thing label among the instance's vertices (ties: the
    smaller NYU40 id); the count is its number of thing-labelled vertices.
    """
    lab = np.asarray(gt_labels, dtype=np.int64)
    ins = np.asarray(gt_instances, dtype=np.int64)
    keep = np.isin(lab, THING_IDS) & (ins > 0)
    out: dict[int, tuple[int, int]] = {}
    if not keep.any():
        return out
    pairs, counts = np.unique(np.stack([ins[keep], lab[keep]], 1), axis=0,
                              return_counts=True)
    best: dict[int, tuple[int, int]] = {}
    total: dict[int, int] = {}
    for (i, c), n in zip(pairs.tolist(), counts.tolist()):
        total[i] = total.get(i, 0) + n
        # Pairs come sorted by (instance, class): ">" keeps the smaller id on ties.
        if i not in best or n > best[i][1]:
            best[i] = (c, n)
    for i, (c, _) in best.items():
        out[i] = (c, total[i])
    return out


def instance_scene_stats(
    gt_labels: np.ndarray,
    gt_instances: np.ndarray,
    pred_instances: np.ndarray,
    pred_info: Mapping[int, tuple[int, float]],
    min_region_vertices: int = DEFAULT_MIN_REGION_VERTICES,
) -> InstanceSceneStats:
    """Match one scene's predicted instances to its ground truth (module docstring).

    Args:
        gt_labels: (V,) NYU40 ids of the scored ground-truth vertices.
        gt_instances: (V,) their instance ids.
        pred_instances: (V,) predicted instance id per vertex (0 = none); predictions are
            taken in increasing id order, as a submission lists them.
        pred_info: {predicted instance id: (NYU40 class, confidence)}; ids found in
            `pred_instances` but missing here raise ValueError.
        min_region_vertices: smaller ground-truth instances and predicted masks are not
            scored.
    """
    lab = np.asarray(gt_labels, dtype=np.int64).reshape(-1)
    gins = np.asarray(gt_instances, dtype=np.int64).reshape(-1)
    pins = np.asarray(pred_instances, dtype=np.int64).reshape(-1)
    if not (lab.shape == gins.shape == pins.shape):
        raise ValueError("gt_labels, gt_instances and pred_instances must have one entry "
                         "per vertex")
    pred_ids, pred_size = np.unique(pins[pins > 0], return_counts=True)
    missing = [int(i) for i in pred_ids if int(i) not in pred_info]
    if missing:
        raise ValueError(f"predicted instance ids {missing[:5]} have no class and score")

    # Ground-truth instances: (label, instance) groups of thing-labelled vertices, in the
    # order of the benchmark's encoded ids (label, then instance).
    thing = np.isin(lab, THING_IDS)
    group = np.full(lab.shape, -1, dtype=np.int64)
    if thing.any():
        keys, inv, gt_size = np.unique(np.stack([lab[thing], gins[thing]], 1), axis=0,
                                       return_inverse=True, return_counts=True)
        group[thing] = inv.reshape(-1)
    else:
        keys, gt_size = np.zeros((0, 2), np.int64), np.zeros(0, np.int64)
    gt_class = keys[:, 0]
    big = gt_size >= min_region_vertices

    preds = [(int(i), int(n)) for i, n in zip(pred_ids, pred_size)
             if int(pred_info[int(i)][0]) in THING_IDS and n >= min_region_vertices]
    kept = {pid for pid, _ in preds}
    # Overlaps of each kept prediction with the ground-truth instances of its class, and
    # with the void vertices.
    overlap: dict[int, dict[int, int]] = {pid: {} for pid in kept}
    both = (pins > 0) & thing
    if both.any():
        pairs, counts = np.unique(np.stack([pins[both], group[both]], 1), axis=0,
                                  return_counts=True)
        for (p, g), n in zip(pairs.tolist(), counts.tolist()):
            if p in kept and gt_class[g] == pred_info[p][0]:
                overlap[p][g] = n
    void_ids, void_counts = np.unique(pins[(pins > 0) & ~thing], return_counts=True)
    void = dict(zip(void_ids.tolist(), void_counts.tolist()))

    num_gt = {c: int((big & (gt_class == c)).sum()) for c in THING_IDS}
    num_pred = dict.fromkeys(THING_IDS, 0)
    for pid, _ in preds:
        num_pred[int(pred_info[pid][0])] += 1
    entries: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    false_negatives: dict[tuple[int, int], int] = {}
    for ti, thr in enumerate(ALL_THRESHOLDS):
        taken: set[int] = set()
        for cls in THING_IDS:
            of_class = [(pid, size) for pid, size in preds if pred_info[pid][0] == cls]
            scores: list[float] = []
            hits: list[bool] = []
            missed = 0
            for g in np.nonzero(big & (gt_class == cls))[0].tolist():
                best: float | None = None
                for pid, size in of_class:
                    n = overlap[pid].get(g, 0)
                    if n == 0 or pid in taken:
                        continue
                    if n / (gt_size[g] + size - n) > thr:
                        conf = float(pred_info[pid][1])
                        if best is None:
                            best = conf
                            taken.add(pid)
                        else:  # a second match: the lower confidence is a false positive
                            scores.append(min(best, conf))
                            hits.append(False)
                            best = max(best, conf)
                if best is None:
                    missed += 1
                else:
                    scores.append(best)
                    hits.append(True)
            for pid, size in of_class:
                if any(n / (gt_size[g] + size - n) > thr for g, n in overlap[pid].items()):
                    continue
                ignored = void.get(pid, 0) + sum(n for g, n in overlap[pid].items()
                                                 if not big[g])
                if ignored / size <= thr:
                    scores.append(float(pred_info[pid][1]))
                    hits.append(False)
            entries[(ti, cls)] = (np.asarray(scores, np.float64), np.asarray(hits, bool))
            false_negatives[(ti, cls)] = missed
    return InstanceSceneStats(entries, false_negatives, num_gt, num_pred)


def average_precision(scores: np.ndarray, true_positive: np.ndarray,
                      false_negatives: int) -> float:
    """AP of one class at one threshold (module docstring): the trapezoid area under the
    precision-recall curve with one point per distinct score plus (recall 0,
    precision 1).

    Args:
        scores: (K,) confidences of the curve's entries.
        true_positive: (K,) bool, which entries are true positives.
        false_negatives: ground-truth instances without a match (recall's other part).
    Returns:
        AP in [0, 1]; 0 without entries; NaN when there is no ground truth at all.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    hit = np.asarray(true_positive, dtype=bool).reshape(-1)
    if scores.shape != hit.shape:
        raise ValueError(f"scores and true_positive differ in shape: {scores.shape} vs "
                         f"{hit.shape}")
    total = int(hit.sum()) + int(false_negatives)
    if total == 0:
        return float("nan") if scores.size == 0 else 0.0
    if scores.size == 0:
        return 0.0
    order = np.argsort(scores, kind="stable")
    s, h = scores[order], hit[order]
    below = np.concatenate([[0], np.cumsum(h)])  # true positives before each index
    levels = np.unique(s)
    first = np.searchsorted(s, levels, side="left")
    # The operating point of a level keeps every entry with at least that score.
    tp = int(h.sum()) - below[first]
    kept = len(s) - first
    precision = np.concatenate([tp / kept, [1.0]])
    recall = np.concatenate([tp / total, [0.0]])
    return float(np.sum((recall[:-1] - recall[1:]) * (precision[:-1] + precision[1:]) / 2))


@dataclass(frozen=True)
class InstanceResult:
    """ap / ap50 / ap25: means over classes with ground truth (NaN if none), in [0, 1];
    per_class: {class name: {"ap", "ap50", "ap25", "num_gt"}}."""

    ap: float
    ap50: float
    ap25: float
    per_class: dict[str, dict[str, float]]


def instance_metrics(stats: Sequence[InstanceSceneStats]) -> InstanceResult:
    """AP, AP50 and AP25 of one or more scenes, pooled (one curve per class and
    threshold)."""
    t_count = len(ALL_THRESHOLDS)
    n_ap = len(AP_THRESHOLDS)
    i50 = ALL_THRESHOLDS.index(0.5)
    i25 = ALL_THRESHOLDS.index(0.25)
    table = np.full((len(THING_IDS), t_count), np.nan)
    per_class: dict[str, dict[str, float]] = {}
    for ci, cls in enumerate(THING_IDS):
        n_gt = sum(s.num_gt.get(cls, 0) for s in stats)
        n_pred = sum(s.num_pred.get(cls, 0) for s in stats)
        for ti in range(t_count):
            if n_gt == 0:
                continue
            if n_pred == 0:
                table[ci, ti] = 0.0
                continue
            parts = [s.entries[(ti, cls)] for s in stats]
            scores = np.concatenate([p[0] for p in parts])
            hits = np.concatenate([p[1] for p in parts])
            missed = sum(s.false_negatives[(ti, cls)] for s in stats)
            table[ci, ti] = average_precision(scores, hits, missed)
        ap = float(np.mean(table[ci, :n_ap])) if n_gt else float("nan")
        per_class[nyu40_name(cls)] = {"ap": ap, "ap50": float(table[ci, i50]),
                                      "ap25": float(table[ci, i25]), "num_gt": n_gt}

    def mean(values: np.ndarray) -> float:
        values = values[~np.isnan(values)]
        return float(values.mean()) if values.size else float("nan")

    return InstanceResult(mean(table[:, :n_ap].reshape(-1)), mean(table[:, i50]),
                          mean(table[:, i25]), per_class)
