"""Metrics: geometry (Acc, Comp, F-score), semantics, instances, panoptic quality."""
