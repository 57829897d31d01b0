"""2D depth metrics of a mesh rendered at the ground-truth cameras (Atlas / NeuralRecon).

Per frame, over the pixels where both the ground-truth (sensor) depth and the rendered
depth are positive: AbsRel = mean |d - d*| / d*, AbsDiff = mean |d - d*| (m),
SqRel = mean (d - d*)^2 / d* (m), RMSE = sqrt(mean (d - d*)^2) (m) and
delta < 1.25 = the fraction with max(d / d*, d* / d) < 1.25; plus `depth_complete`, the
fraction of ground-truth pixels the rendering covers. Each error metric is averaged over
the frames that have at least one such pixel, `depth_complete` over the frames with any
ground-truth depth (frames count equally, as in Atlas).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DEPTH_KEYS = ("abs_rel", "abs_diff", "sq_rel", "rmse", "delta_1_25", "depth_complete")


def frame_depth_metrics(pred_m: np.ndarray, gt_m: np.ndarray) -> dict[str, float] | None:
    """The metrics of one frame (module docstring); None without ground-truth depth, and
    only `depth_complete` (0) where the rendering covers none of it."""
    pred = np.asarray(pred_m, dtype=np.float64)
    gt = np.asarray(gt_m, dtype=np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"depth maps differ in shape: {pred.shape} vs {gt.shape}")
    has_gt = np.isfinite(gt) & (gt > 0)
    ok = has_gt & np.isfinite(pred) & (pred > 0)
    if not has_gt.any():
        return None
    if not ok.any():
        return {"depth_complete": 0.0}
    p, g = pred[ok], gt[ok]
    diff = p - g
    return {
        "abs_rel": float(np.mean(np.abs(diff) / g)),
        "abs_diff": float(np.mean(np.abs(diff))),
        "sq_rel": float(np.mean(diff**2 / g)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "delta_1_25": float(np.mean(np.maximum(p / g, g / p) < 1.25)),
        "depth_complete": float(ok.sum() / has_gt.sum()),
    }


@dataclass
class DepthAccumulator:
    """Running per-frame sums of the depth metrics."""

    sums: dict[str, float] = field(default_factory=lambda: dict.fromkeys(DEPTH_KEYS, 0.0))
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(DEPTH_KEYS, 0))

    def add(self, pred_m: np.ndarray, gt_m: np.ndarray) -> None:
        m = frame_depth_metrics(pred_m, gt_m)
        for k, v in (m or {}).items():
            self.sums[k] += v
            self.counts[k] += 1

    def result(self) -> dict[str, float]:
        """{key: mean over the frames it was measured on} (NaN where none)."""
        return {k: self.sums[k] / self.counts[k] if self.counts[k] else float("nan")
                for k in DEPTH_KEYS}
