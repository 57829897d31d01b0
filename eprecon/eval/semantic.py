"""Semantic segmentation on ground-truth vertices: per-class IoU and mIoU (ScanNet-20).

Definitions (the ScanNet benchmark's, on the vertices the caller passes in: every vertex
of the `_vh_clean_2` mesh on the benchmark protocol, the seen ones on `seen`):
- Only the 20 benchmark classes (NYU40 ids in `SCANNET20_IDS`) are scored. A vertex
  whose ground-truth id is anything else (0 = unannotated, ceiling 22, other NYU40 ids)
  is ignored: it counts for no class, whatever was predicted there.
- A predicted id outside the 20 (0, 22, ...) is never right: on a scored vertex of class
  c it is a false negative of c and a false positive of no class.
- IoU_c = TP_c / (TP_c + FP_c + FN_c) over the scored vertices, a false positive of c
  being a vertex of another of the 20 classes predicted c. A class predicted on such
  vertices but absent from the ground truth scores 0; a class with neither ground truth
  nor such a prediction is NaN.
- mIoU = the mean of the 20 IoUs that are not NaN.

Scenes are pooled by summing confusion matrices (as the benchmark does), not by
averaging per-scene IoUs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eprecon.data.labels import SCANNET20_IDS, SCANNET20_NAMES

NUM = len(SCANNET20_IDS)
# Column NUM of the confusion matrix collects predictions outside the 20 classes.
OTHER = NUM


def class_index(nyu40: np.ndarray) -> np.ndarray:
    """NYU40 ids -> benchmark index 0..19, or OTHER (20) for every other id."""
    lut = np.full(65536, OTHER, dtype=np.int64)
    lut[list(SCANNET20_IDS)] = np.arange(NUM)
    ids = np.asarray(nyu40, dtype=np.int64)
    out = np.full(ids.shape, OTHER, dtype=np.int64)
    ok = (ids >= 0) & (ids < 65536)
    out[ok] = lut[ids[ok]]
    return out


def confusion_matrix(gt_nyu40: np.ndarray, pred_nyu40: np.ndarray) -> np.ndarray:
    """(20, 21) int64 counts: row = ground-truth class, column = predicted class
    (column 20: a prediction outside the 20). Ground-truth ids outside the 20 are left out.
    """
    gt = class_index(np.asarray(gt_nyu40).reshape(-1))
    pred = class_index(np.asarray(pred_nyu40).reshape(-1))
    if gt.shape != pred.shape:
        raise ValueError(f"gt and pred must have one label per vertex, got {gt.shape} and "
                         f"{pred.shape}")
    keep = gt < NUM
    flat = np.bincount(gt[keep] * (NUM + 1) + pred[keep], minlength=NUM * (NUM + 1))
    return flat.reshape(NUM, NUM + 1).astype(np.int64)


@dataclass(frozen=True)
class SemanticResult:
    """iou: (20,) float in [0, 1], NaN for classes with neither ground truth nor a false
    positive; miou in [0, 1] (NaN when every class is); confusion: the (20, 21) counts
    it came from."""

    iou: np.ndarray
    miou: float
    confusion: np.ndarray

    def per_class(self) -> dict[str, float]:
        """{class name: IoU in percent} (NaN for classes not scored)."""
        return {n: float(v) * 100 for n, v in zip(SCANNET20_NAMES, self.iou)}


def semantic_metrics(confusion: np.ndarray) -> SemanticResult:
    """IoU per class and mIoU of a (20, 21) confusion matrix (see the module docstring)."""
    conf = np.asarray(confusion, dtype=np.int64)
    if conf.shape != (NUM, NUM + 1):
        raise ValueError(f"confusion must be ({NUM}, {NUM + 1}), got {conf.shape}")
    tp = np.diag(conf[:, :NUM]).astype(np.float64)
    gt_count = conf.sum(1).astype(np.float64)
    pred_count = conf[:, :NUM].sum(0).astype(np.float64)
    union = gt_count + pred_count - tp
    iou = np.full(NUM, np.nan)
    present = union > 0
    iou[present] = tp[present] / union[present]
    miou = float(np.mean(iou[present])) if present.any() else float("nan")
    return SemanticResult(iou, miou, conf)
