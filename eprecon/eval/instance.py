"""3D instance segmentation: AP, AP50, AP25 over the 18 ScanNet thing classes.

The ScanNet benchmark's definitions, written from their description (not from its
scripts); masks are sets of ground-truth vertices (the caller transfers predictions onto
them):

- Ground-truth instances: vertices with a thing label (`THING_IDS`) and an instance id
  > 0; an instance's class is the most common label among its vertices. Instances with
  fewer than `min_region_vertices` of the scored vertices (`evaluate` passes the seen
  ones) are too small to be scored: they are neither matched nor missed. The benchmark
  uses 100 vertices of ScanNet's meshes (~2 cm apart); the generated meshes place
  vertices along every face at most 10 cm apart and duplicate them at creases, so their
  objects have as many or more (a wall picture: ~190 in the scenes checked); 100 is
  the default for both.
- The ignore region I: vertices whose ground-truth label is not a thing class (wall,
  floor, ceiling, unannotated, other NYU40 ids) or that belong to no instance. Predicted
  vertices in I do not count against a prediction: IoU(p, g) = |p & g| /
  (|g| + |p - I| - |p & g|). (Should the official scripts count the whole predicted
  mask in the union, their IoUs are lower for masks that spill onto walls and floors.)
- Predictions: one mask, class (NYU40 id) and confidence each; those whose class is not a
  thing class are not scored. Per class and IoU threshold t, predictions are taken by
  decreasing confidence; each matches the not-yet-matched ground-truth instance of its
  class with the largest IoU > t (a true positive). An unmatched prediction is a false
  positive unless more than a fraction t of its vertices lie in I or on too-small
  ground-truth instances of its class; those are left out of the curve. A second
  prediction of an already matched instance is a false positive.
  (With t >= 0.5 and disjoint masks, as after a per-vertex transfer, at most one pair
  can exceed t, so any matching order gives the same pairs; below 0.5 this greedy
  matching can differ from the benchmark's in rare many-to-many overlaps.)
- AP per class: the area under the precision-recall curve, by the trapezoid rule over
  one operating point per distinct confidence (all predictions with at least that
  confidence kept) plus the point (recall 0, precision 1). A class with ground truth but
  no prediction has AP 0; a class without ground-truth instances has AP NaN and is left
  out of the mean.
- AP averages the IoU thresholds 0.5, 0.55, ..., 0.95; AP50 and AP25 use 0.5 and 0.25.

Scenes are pooled (one curve per class over all scenes' predictions), as the benchmark
does; `instance_scene_stats` gives one scene's part and `instance_metrics` pools them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from eprecon.data.labels import THING_IDS, nyu40_name

AP_THRESHOLDS: tuple[float, ...] = tuple(round(0.5 + 0.05 * i, 2) for i in range(10))
ALL_THRESHOLDS: tuple[float, ...] = (*AP_THRESHOLDS, 0.25)
# The benchmark's size rule; meshes whose vertices are denser or sparser than ScanNet's
# (~2 cm apart) may want another value.
DEFAULT_MIN_REGION_VERTICES = 100


@dataclass(frozen=True)
class InstanceSceneStats:
    """One scene's scored predictions.

    Attributes:
        classes: (P,) int64 NYU40 thing id of each prediction.
        scores: (P,) float64 confidences.
        tp: (T, P) bool, true positive at `ALL_THRESHOLDS[t]`.
        ignored: (T, P) bool, left out of the curve at that threshold.
        num_gt: {NYU40 thing id: number of scorable ground-truth instances}.
    """

    classes: np.ndarray
    scores: np.ndarray
    tp: np.ndarray
    ignored: np.ndarray
    num_gt: dict[int, int]


def ground_truth_instances(gt_labels: np.ndarray, gt_instances: np.ndarray
                           ) -> dict[int, tuple[int, int]]:
    """{instance id: (class, vertex count)} of the ground-truth thing instances.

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
        gt_instances: (V,) their instance ids (0 = none).
        pred_instances: (V,) predicted instance id per vertex (0 = none).
        pred_info: {predicted instance id: (NYU40 class, confidence)}; ids found in
            `pred_instances` but missing here raise ValueError.
        min_region_vertices: smaller ground-truth instances are not scored.
    """
    lab = np.asarray(gt_labels, dtype=np.int64).reshape(-1)
    gins = np.asarray(gt_instances, dtype=np.int64).reshape(-1)
    pins = np.asarray(pred_instances, dtype=np.int64).reshape(-1)
    if not (lab.shape == gins.shape == pins.shape):
        raise ValueError("gt_labels, gt_instances and pred_instances must have one entry "
                         "per vertex")
    gt = ground_truth_instances(lab, gins)
    ignore = ~(np.isin(lab, THING_IDS) & (gins > 0))
    num_gt = {c: 0 for c in THING_IDS}
    for cls, size in gt.values():
        if size >= min_region_vertices:
            num_gt[cls] += 1

    pred_ids, pred_size = np.unique(pins[pins > 0], return_counts=True)
    missing = [int(i) for i in pred_ids if int(i) not in pred_info]
    if missing:
        raise ValueError(f"predicted instance ids {missing[:5]} have no class and score")
    scored = [(int(i), int(n)) for i, n in zip(pred_ids, pred_size)
              if int(pred_info[int(i)][0]) in THING_IDS]
    t_count = len(ALL_THRESHOLDS)
    if not scored:
        return InstanceSceneStats(np.zeros(0, np.int64), np.zeros(0), np.zeros((t_count, 0),
                                  bool), np.zeros((t_count, 0), bool), num_gt)
    # Overlaps: vertex counts of every (prediction, gt instance) pair and of each
    # prediction with the ignore region.
    inter: dict[int, dict[int, int]] = {i: {} for i, _ in scored}
    on_pred = pins > 0
    both = on_pred & ~ignore
    if both.any():
        pairs, counts = np.unique(np.stack([pins[both], gins[both]], 1), axis=0,
                                  return_counts=True)
        for (p, g), n in zip(pairs, counts):
            if int(p) in inter:
                inter[int(p)][int(g)] = int(n)
    void = dict(zip(*np.unique(pins[on_pred & ignore], return_counts=True)))

    # Highest confidence first; equal confidences in id order, for determinism.
    order = sorted(scored, key=lambda item: (-float(pred_info[item[0]][1]), item[0]))
    classes = np.array([int(pred_info[i][0]) for i, _ in order], dtype=np.int64)
    scores = np.array([float(pred_info[i][1]) for i, _ in order], dtype=np.float64)
    tp = np.zeros((t_count, len(order)), dtype=bool)
    ignored = np.zeros((t_count, len(order)), dtype=bool)
    for ti, thr in enumerate(ALL_THRESHOLDS):
        matched: set[int] = set()
        for k, (pid, size) in enumerate(order):
            cls = classes[k]
            n_void = int(void.get(pid, 0))
            best, best_iou = None, thr
            small_overlap = 0
            for gid, n in inter[pid].items():
                g_cls, g_size = gt[gid]
                if g_cls != cls:
                    continue
                if g_size < min_region_vertices:
                    small_overlap += n
                    continue
                if gid in matched:
                    continue
                iou = n / (g_size + (size - n_void) - n)
                if iou > best_iou:
                    best, best_iou = gid, iou
            if best is not None:
                matched.add(best)
                tp[ti, k] = True
            elif (n_void + small_overlap) / size > thr:
                ignored[ti, k] = True
    return InstanceSceneStats(classes, scores, tp, ignored, num_gt)


def average_precision(scores: np.ndarray, tp: np.ndarray, num_gt: int) -> float:
    """AP of one class at one threshold: trapezoid area under the precision-recall curve
    (one point per distinct score, plus (recall 0, precision 1)); NaN without ground
    truth, 0 without predictions."""
    if num_gt == 0:
        return float("nan")
    scores = np.asarray(scores, dtype=np.float64)
    tp = np.asarray(tp, dtype=bool)
    if scores.size == 0:
        return 0.0
    order = np.argsort(-scores, kind="stable")
    s, hit = scores[order], tp[order]
    ctp = np.cumsum(hit)
    cfp = np.cumsum(~hit)
    # The operating point of a score keeps every prediction with at least that score.
    last = np.ones(len(s), dtype=bool)
    last[:-1] = s[1:] != s[:-1]
    recall = np.concatenate([[0.0], ctp[last] / num_gt])
    precision = np.concatenate([[1.0], ctp[last] / (ctp[last] + cfp[last])])
    return float(np.sum(np.diff(recall) * (precision[1:] + precision[:-1]) / 2))


@dataclass(frozen=True)
class InstanceResult:
    """ap / ap50 / ap25: means over classes with ground truth (NaN if none), in [0, 1];
    per_class: {class name: {"ap", "ap50", "ap25", "num_gt"}}."""

    ap: float
    ap50: float
    ap25: float
    per_class: dict[str, dict[str, float]]


def instance_metrics(stats: Sequence[InstanceSceneStats]) -> InstanceResult:
    """AP, AP50 and AP25 of one or more scenes, pooled (one curve per class)."""
    t_count = len(ALL_THRESHOLDS)
    classes = np.concatenate([s.classes for s in stats]) if stats else np.zeros(0, np.int64)
    scores = np.concatenate([s.scores for s in stats]) if stats else np.zeros(0)
    tp = np.concatenate([s.tp for s in stats], 1) if stats else np.zeros((t_count, 0), bool)
    ign = (np.concatenate([s.ignored for s in stats], 1) if stats
           else np.zeros((t_count, 0), bool))
    i50 = ALL_THRESHOLDS.index(0.5)
    i25 = ALL_THRESHOLDS.index(0.25)
    per_class: dict[str, dict[str, float]] = {}
    table = np.full((len(THING_IDS), t_count), np.nan)
    for ci, cls in enumerate(THING_IDS):
        n_gt = sum(s.num_gt.get(cls, 0) for s in stats)
        of_class = classes == cls
        for ti in range(t_count):
            keep = of_class & ~ign[ti]
            table[ci, ti] = average_precision(scores[keep], tp[ti, keep], n_gt)
        ap = float(np.mean(table[ci, :len(AP_THRESHOLDS)])) if n_gt else float("nan")
        per_class[nyu40_name(cls)] = {"ap": ap, "ap50": float(table[ci, i50]),
                                      "ap25": float(table[ci, i25]), "num_gt": n_gt}

    def mean(values: np.ndarray) -> float:
        values = values[~np.isnan(values)]
        return float(values.mean()) if values.size else float("nan")

    return InstanceResult(mean(np.mean(table[:, :len(AP_THRESHOLDS)], axis=1)),
                          mean(table[:, i50]), mean(table[:, i25]), per_class)
