"""Panoptic quality (Kirillov et al., "Panoptic Segmentation", CVPR 2019) on mesh vertices.

Segments are sets of ground-truth vertices: the caller transfers predictions onto them
and passes the protocol's vertices (every vertex on the benchmark protocol, the seen ones
on `seen`; `eprecon.eval.evaluate`):

- Ground truth: each thing instance (thing label, instance id > 0) is one segment of the
  instance's class (its most common label); the vertices labelled wall form one segment,
  those labelled floor another (stuff: one segment per class and scene). Everything
  else (non-benchmark labels such as ceiling, unannotated vertices, thing vertices without
  an instance) is void.
- Prediction: a vertex whose predicted instance is a thing-class instance belongs to that
  instance's segment (class from `instances.json`); otherwise, a vertex predicted wall or
  floor belongs to that stuff segment; otherwise it is unassigned. Segments therefore
  never overlap.
- Per class, a predicted and a ground-truth segment of that class match when
  IoU > 0.5, which makes matches unique. Void vertices are removed from the predicted
  segment before the IoU: IoU = |p & g| / (|p - void| + |g| - |p & g|). A predicted
  segment left unmatched is a false positive unless more than half of it is void;
  an unmatched ground-truth segment is a false negative.
- PQ_c = sum of matched IoUs / (TP + FP/2 + FN/2), SQ_c = sum of IoUs / TP (0 without
  TP), RQ_c = TP / (TP + FP/2 + FN/2); PQ, SQ, RQ average the classes with any TP, FP or
  FN (a class only predicted scores 0), and likewise over things (18) and stuff (wall,
  floor) alone. Scenes are pooled by summing TP, FP, FN and IoU sums per class, as
  COCO's panoptic evaluation pools images.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from eprecon.data.labels import SCANNET20_IDS, STUFF_IDS, THING_IDS, nyu40_name
from eprecon.eval.instance import ground_truth_instances

MATCH_IOU = 0.5


@dataclass
class PanopticStats:
    """Per-class sums (NYU40 id -> value), added over scenes with `+`."""

    tp: dict[int, int] = field(default_factory=lambda: dict.fromkeys(SCANNET20_IDS, 0))
    fp: dict[int, int] = field(default_factory=lambda: dict.fromkeys(SCANNET20_IDS, 0))
    fn: dict[int, int] = field(default_factory=lambda: dict.fromkeys(SCANNET20_IDS, 0))
    iou: dict[int, float] = field(default_factory=lambda: dict.fromkeys(SCANNET20_IDS, 0.0))

    def __add__(self, other: PanopticStats) -> PanopticStats:
        out = PanopticStats()
        for c in SCANNET20_IDS:
            out.tp[c] = self.tp[c] + other.tp[c]
            out.fp[c] = self.fp[c] + other.fp[c]
            out.fn[c] = self.fn[c] + other.fn[c]
            out.iou[c] = self.iou[c] + other.iou[c]
        return out


def _segments(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Segment index per vertex (-1 = none) and the (S, 2) (class, id) key of each."""
    valid = keys[:, 0] > 0
    seg = np.full(len(keys), -1, dtype=np.int64)
    if not valid.any():
        return seg, np.zeros((0, 2), np.int64)
    uniq, inv = np.unique(keys[valid], axis=0, return_inverse=True)
    seg[valid] = inv.reshape(-1)
    return seg, uniq


def panoptic_scene_stats(
    gt_labels: np.ndarray,
    gt_instances: np.ndarray,
    pred_labels: np.ndarray,
    pred_instances: np.ndarray,
    pred_instance_labels: Mapping[int, int],
) -> PanopticStats:
    """TP / FP / FN and matched-IoU sums per class of one scene (module docstring).

    Args:
        gt_labels, gt_instances: (V,) NYU40 ids and instance ids of the scored
            ground-truth vertices.
        pred_labels, pred_instances: (V,) the prediction transferred onto those vertices.
        pred_instance_labels: {predicted instance id: NYU40 class}.
    """
    gl = np.asarray(gt_labels, dtype=np.int64).reshape(-1)
    gi = np.asarray(gt_instances, dtype=np.int64).reshape(-1)
    pl = np.asarray(pred_labels, dtype=np.int64).reshape(-1)
    pi = np.asarray(pred_instances, dtype=np.int64).reshape(-1)
    if not (gl.shape == gi.shape == pl.shape == pi.shape):
        raise ValueError("all inputs must have one entry per vertex")
    n = gl.shape[0]
    things = np.asarray(THING_IDS, dtype=np.int64)
    stuff = np.asarray(STUFF_IDS, dtype=np.int64)

    # Ground-truth segment keys (class, instance); class 0 = void.
    gt_key = np.zeros((n, 2), dtype=np.int64)
    inst_class = ground_truth_instances(gl, gi)
    is_thing = np.isin(gl, things) & (gi > 0)
    if is_thing.any():
        ids = np.fromiter(inst_class, dtype=np.int64)
        cls = np.array([inst_class[int(i)][0] for i in ids], dtype=np.int64)
        order = np.argsort(ids)
        pos = np.searchsorted(ids[order], gi[is_thing])
        gt_key[is_thing, 0] = cls[order][pos]
        gt_key[is_thing, 1] = gi[is_thing]
    is_stuff = np.isin(gl, stuff)
    gt_key[is_stuff, 0] = gl[is_stuff]
    void = gt_key[:, 0] == 0

    # Predicted segment keys.
    pred_key = np.zeros((n, 2), dtype=np.int64)
    thing_ids = {int(i) for i, c in pred_instance_labels.items() if int(c) in THING_IDS}
    p_thing = (pi > 0) & np.isin(pi, np.fromiter(thing_ids, dtype=np.int64,
                                                   count=len(thing_ids)))
    if p_thing.any():
        lut = {int(i): int(pred_instance_labels[i]) for i in thing_ids}
        pred_key[p_thing, 0] = np.array([lut[int(i)] for i in pi[p_thing]], dtype=np.int64)
        pred_key[p_thing, 1] = pi[p_thing]
    p_stuff = ~p_thing & np.isin(pl, stuff)
    pred_key[p_stuff, 0] = pl[p_stuff]

    g_seg, g_keys = _segments(gt_key)
    p_seg, p_keys = _segments(pred_key)
    g_size = np.bincount(g_seg[g_seg >= 0], minlength=len(g_keys))
    p_size = np.bincount(p_seg[p_seg >= 0], minlength=len(p_keys))
    p_void = np.bincount(p_seg[(p_seg >= 0) & void], minlength=len(p_keys))
    both = (g_seg >= 0) & (p_seg >= 0)
    inter: dict[tuple[int, int], int] = {}
    if both.any():
        pairs, counts = np.unique(np.stack([p_seg[both], g_seg[both]], 1), axis=0,
                                  return_counts=True)
        inter = {(int(p), int(g)): int(c) for (p, g), c in zip(pairs, counts)}

    stats = PanopticStats()
    g_matched = np.zeros(len(g_keys), dtype=bool)
    p_matched = np.zeros(len(p_keys), dtype=bool)
    for (p, g), k in inter.items():
        if p_keys[p, 0] != g_keys[g, 0]:
            continue
        iou = k / (p_size[p] - p_void[p] + g_size[g] - k)
        if iou > MATCH_IOU:
            c = int(g_keys[g, 0])
            stats.tp[c] += 1
            stats.iou[c] += float(iou)
            g_matched[g] = True
            p_matched[p] = True
    for g in np.nonzero(~g_matched)[0]:
        stats.fn[int(g_keys[g, 0])] += 1
    for p in np.nonzero(~p_matched)[0]:
        if p_void[p] / p_size[p] > MATCH_IOU:
            continue
        stats.fp[int(p_keys[p, 0])] += 1
    return stats


@dataclass(frozen=True)
class PanopticResult:
    """pq, sq, rq and their thing / stuff means, percent (NaN where no class counts);
    per_class: {class name: {"pq", "sq", "rq" (percent), "tp", "fp", "fn"}}."""

    pq: float
    sq: float
    rq: float
    pq_things: float
    sq_things: float
    rq_things: float
    pq_stuff: float
    sq_stuff: float
    rq_stuff: float
    per_class: dict[str, dict[str, float]]


def panoptic_metrics(stats: PanopticStats | Sequence[PanopticStats]) -> PanopticResult:
    """PQ, SQ, RQ (percent) overall, over things and over stuff, of pooled scenes."""
    if not isinstance(stats, PanopticStats):
        total = PanopticStats()
        for s in stats:
            total = total + s
        stats = total
    rows: dict[int, tuple[float, float, float]] = {}
    per_class: dict[str, dict[str, float]] = {}
    for c in SCANNET20_IDS:
        tp, fp, fn = stats.tp[c], stats.fp[c], stats.fn[c]
        if tp + fp + fn == 0:
            pq = sq = rq = float("nan")
        else:
            denom = tp + 0.5 * fp + 0.5 * fn
            pq = stats.iou[c] / denom * 100
            sq = stats.iou[c] / tp * 100 if tp else 0.0
            rq = tp / denom * 100
            rows[c] = (pq, sq, rq)
        per_class[nyu40_name(c)] = {"pq": pq, "sq": sq, "rq": rq, "tp": tp, "fp": fp,
                                    "fn": fn}

    def mean(ids: Sequence[int], k: int) -> float:
        vals = [rows[c][k] for c in ids if c in rows]
        return float(np.mean(vals)) if vals else float("nan")

    return PanopticResult(
        mean(SCANNET20_IDS, 0), mean(SCANNET20_IDS, 1), mean(SCANNET20_IDS, 2),
        mean(THING_IDS, 0), mean(THING_IDS, 1), mean(THING_IDS, 2),
        mean(STUFF_IDS, 0), mean(STUFF_IDS, 1), mean(STUFF_IDS, 2), per_class)
