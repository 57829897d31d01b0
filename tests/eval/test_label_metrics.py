"""Known answers of the semantic, instance (AP) and panoptic (PQ) metrics on vertex arrays."""

import math

import numpy as np
import pytest

from eprecon.eval.instance import (
    AP_THRESHOLDS,
    average_precision,
    instance_metrics,
    instance_scene_stats,
)
from eprecon.eval.panoptic import panoptic_metrics, panoptic_scene_stats
from eprecon.eval.semantic import confusion_matrix, semantic_metrics

WALL, FLOOR, CHAIR, TABLE, CEILING = 1, 2, 5, 7, 22


# ----------------------------------------------------------------------------- semantics


def test_semantic_perfect_and_ignored_classes():
    gt = np.array([WALL] * 4 + [FLOOR] * 3 + [CHAIR] * 2 + [CEILING] * 5 + [0] * 2)
    pred = gt.copy()
    pred[-7:] = CHAIR  # predictions on ignored ground truth count for nothing
    res = semantic_metrics(confusion_matrix(gt, pred))
    assert res.miou == pytest.approx(1.0)
    per = res.per_class()
    assert per["wall"] == per["floor"] == per["chair"] == 100.0
    assert math.isnan(per["table"])  # absent from the ground truth: not in the mean


def test_semantic_swap_lowers_exactly_the_swapped_classes():
    gt = np.array([WALL] * 10 + [CHAIR] * 4 + [TABLE] * 6)
    pred = gt.copy()
    pred[gt == CHAIR] = TABLE
    pred[gt == TABLE] = CHAIR
    res = semantic_metrics(confusion_matrix(gt, pred))
    per = res.per_class()
    assert per["chair"] == 0.0 and per["table"] == 0.0 and per["wall"] == 100.0
    assert res.miou == pytest.approx(1 / 3)


def test_semantic_non_benchmark_prediction_is_wrong():
    gt = np.array([WALL] * 4)
    pred = np.array([WALL, WALL, CEILING, 0])
    res = semantic_metrics(confusion_matrix(gt, pred))
    assert res.iou[0] == pytest.approx(0.5)  # TP 2 / (TP 2 + FN 2)


def test_semantic_class_predicted_but_absent_scores_zero():
    # 10 wall and 10 chair vertices; 2 of the wall's predicted table (absent from the
    # ground truth), 3 ceiling vertices predicted table too (not scored).
    gt = np.array([WALL] * 10 + [CHAIR] * 10 + [CEILING] * 3)
    pred = gt.copy()
    pred[:2] = TABLE
    pred[-3:] = TABLE
    res = semantic_metrics(confusion_matrix(gt, pred))
    per = res.per_class()
    # wall 8 / (8 + 0 + 2); chair 1; table 0 / (0 + 2 + 0) = 0, and it counts in the mean.
    assert per["wall"] == pytest.approx(80.0) and per["chair"] == 100.0
    assert per["table"] == 0.0
    assert res.miou == pytest.approx((0.8 + 1.0 + 0.0) / 3)
    # A class predicted only on vertices no class claims (ceiling) is not scored.
    pred = gt.copy()
    pred[-3:] = TABLE
    assert math.isnan(semantic_metrics(confusion_matrix(gt, pred)).per_class()["table"])


def test_semantic_iou_counts_false_positives():
    gt = np.array([WALL] * 6 + [CHAIR] * 4)
    pred = np.array([WALL] * 4 + [CHAIR] * 6)
    res = semantic_metrics(confusion_matrix(gt, pred))
    per = res.per_class()
    assert per["wall"] == pytest.approx(100 * 4 / 6)
    assert per["chair"] == pytest.approx(100 * 4 / 6)


# ----------------------------------------------------------------------------- AP


def test_benchmark_thresholds():
    # np.arange(0.5, 0.95, 0.05): nine thresholds, 0.50 ... 0.90, no 0.95.
    assert len(AP_THRESHOLDS) == 9
    assert AP_THRESHOLDS[0] == 0.5 and AP_THRESHOLDS[-1] == pytest.approx(0.9)


def test_average_precision_curves():
    # One TP at the top: precision 1 up to recall 1.
    assert average_precision(np.array([0.9]), np.array([True]), 0) == pytest.approx(1.0)
    # An FP ranked first: (0, 1) -> (0, 0) -> (1, 0.5); trapezoid area 0.25.
    assert average_precision(np.array([0.9, 0.5]), np.array([False, True]), 0) == \
        pytest.approx(0.25)
    # An FP ranked after the TP costs nothing.
    assert average_precision(np.array([0.9, 0.5]), np.array([True, False]), 0) == 1.0
    # Half the ground truth found (one missed): (0, 1) -> (0.5, 1).
    assert average_precision(np.array([0.9]), np.array([True]), 1) == pytest.approx(0.5)
    # Equal scores form one operating point: (0, 1) -> (1, 0.5).
    assert average_precision(np.array([0.7, 0.7]), np.array([False, True]), 0) == \
        pytest.approx(0.75)
    assert average_precision(np.zeros(0), np.zeros(0, bool), 3) == 0.0
    assert math.isnan(average_precision(np.zeros(0), np.zeros(0, bool), 0))
    with pytest.raises(ValueError, match="differ in shape"):
        average_precision(np.zeros(2), np.zeros(3, bool), 0)


def _two_chairs():
    """20 vertices: chair 1 (0-7), chair 2 (8-13), floor (14-19)."""
    labels = np.array([CHAIR] * 14 + [FLOOR] * 6)
    inst = np.array([1] * 8 + [2] * 6 + [0] * 6)
    return labels, inst


def test_instance_perfect_prediction():
    labels, inst = _two_chairs()
    stats = instance_scene_stats(labels, inst, inst * 10, {10: (CHAIR, 0.9), 20: (CHAIR, 0.8)},
                                 min_region_vertices=1)
    res = instance_metrics([stats])
    assert (res.ap, res.ap50, res.ap25) == (1.0, 1.0, 1.0)
    assert res.per_class["chair"]["num_gt"] == 2
    assert math.isnan(res.per_class["table"]["ap"])


def test_instance_split_lowers_ap_at_high_thresholds():
    labels, inst = _two_chairs()
    pred = inst.copy()
    pred[:3] = 3  # chair 1 split 5 + 3: the larger part has IoU 5/8 = 0.625
    info = {1: (CHAIR, 0.9), 2: (CHAIR, 0.8), 3: (CHAIR, 0.7)}
    res = instance_metrics([instance_scene_stats(labels, inst, pred, info, 1)])
    # IoU 0.625 passes 0.5, 0.55, 0.6 (the small part, IoU 3/8, is an FP ranked last:
    # AP 1). Above, the large part is an FP ranked first: (0, 1) (0, 0) (1/2, 1/2)
    # (1/2, 1/3), area 1/8.
    expected = np.mean([1.0 if t < 0.625 else 0.125 for t in AP_THRESHOLDS])
    assert res.ap == pytest.approx(expected)
    assert res.ap50 == 1.0 and res.ap25 == 1.0


def test_instance_second_match_of_one_instance_is_false_positive():
    labels, inst = _two_chairs()
    pred = inst.copy()
    pred[:3] = 3  # parts of IoU 5/8 and 3/8: both above 0.25
    info = {1: (CHAIR, 0.9), 3: (CHAIR, 0.8), 2: (CHAIR, 0.7)}
    res = instance_metrics([instance_scene_stats(labels, inst, pred, info, 1)])
    # At 0.25: TP, FP (chair 1 already matched), TP: (0,1) (1/2,1) (1/2,1/2) (1,2/3).
    assert res.ap25 == pytest.approx(0.5 + 0.5 * (0.5 + 2 / 3) / 2)


def test_instance_ignore_region_and_wrong_class():
    labels, inst = _two_chairs()
    pred = np.zeros_like(inst)
    pred[:8] = 1
    pred[14:] = 1  # the same prediction also covers the whole floor (ignored region)
    pred[8:14] = 2
    info = {1: (CHAIR, 0.9), 2: (TABLE, 0.8)}
    res = instance_metrics([instance_scene_stats(labels, inst, pred, info, 1)])
    # Floor vertices do not enter the IoU: chair 1 is matched exactly. Chair 2 is
    # covered by a table: missed (recall 1/2), and the table has no ground truth.
    assert res.per_class["chair"]["ap50"] == pytest.approx(0.5)
    assert math.isnan(res.per_class["table"]["ap50"])
    # A prediction lying mostly on ignored vertices is not a false positive.
    pred2 = inst.copy() * 10
    pred2[14:] = 30
    info2 = {10: (CHAIR, 0.5), 20: (CHAIR, 0.5), 30: (CHAIR, 0.99)}
    res2 = instance_metrics([instance_scene_stats(labels, inst, pred2, info2, 1)])
    assert res2.ap == 1.0


def test_instance_min_region_size():
    labels, inst = _two_chairs()
    # Chair 2 (6 vertices) is too small at 7: neither missed nor matched; a prediction
    # on it is not a false positive either.
    stats = instance_scene_stats(labels, inst, inst, {1: (CHAIR, 0.5), 2: (CHAIR, 0.9)}, 7)
    assert stats.num_gt[CHAIR] == 1
    res = instance_metrics([stats])
    assert res.ap == 1.0
    # Nothing predicted at all: AP 0 where ground truth exists.
    none = instance_scene_stats(labels, inst, np.zeros_like(inst), {}, 1)
    assert instance_metrics([none]).ap == 0.0


def test_instance_scenes_pool_into_one_curve():
    labels, inst = _two_chairs()
    pred = inst.copy()
    info = {1: (CHAIR, 0.5), 2: (CHAIR, 0.4)}
    a = instance_scene_stats(labels, inst, pred, info, 1)
    # Scene b: chair 1 split in halves (IoU 0.5 each, not > 0.5: two FPs that score
    # high), chair 2 found.
    pred_b = inst.copy()
    pred_b[:4] = 5
    pred_b[4:8] = 6
    b = instance_scene_stats(labels, inst, pred_b, {5: (CHAIR, 0.9), 6: (CHAIR, 0.8),
                                                    2: (CHAIR, 0.45)}, 1)
    pooled = instance_metrics([a, b])
    # At IoU 0.5: scores 0.9 FP, 0.8 FP, 0.5 TP, 0.45 TP, 0.4 TP over 4 GT:
    # (0,1) (0,0) (0,0) (1/4,1/3) (2/4,2/4) (3/4,3/5).
    r = [0, 0, 0, 0.25, 0.5, 0.75]
    p = [1, 0, 0, 1 / 3, 0.5, 0.6]
    expected = sum((r[i] - r[i - 1]) * (p[i] + p[i - 1]) / 2 for i in range(1, 6))
    assert pooled.ap50 == pytest.approx(expected)


def _chair_and_wall(chair: int = 200, wall: int = 300):
    """A chair of `chair` vertices (instance 1) then a wall of `wall` vertices."""
    labels = np.array([CHAIR] * chair + [WALL] * wall)
    inst = np.array([1] * chair + [0] * wall)
    return labels, inst


def test_instance_mask_under_100_vertices_is_dropped():
    labels, inst = _chair_and_wall()
    info = {1: (CHAIR, 0.5), 2: (CHAIR, 0.9)}
    # Prediction 2, the most confident: 50 chair vertices and 50 wall vertices, 100 in
    # all. Its IoU with the chair is 50 / 250 and its void share 0.5 is not above 0.5:
    # an FP ranked first. Prediction 1, the other 150 chair vertices, matches (IoU
    # 0.75): (0, 1) (0, 0) (1, 1/2) at 0.5, area 1/4.
    pred = inst.copy()
    pred[:50] = 2
    pred[200:250] = 2
    res = instance_metrics([instance_scene_stats(labels, inst, pred, info)])
    assert res.ap50 == pytest.approx(0.25)
    # One wall vertex fewer: 99 vertices, dropped before anything else; AP50 1.
    pred[249] = 0
    res = instance_metrics([instance_scene_stats(labels, inst, pred, info)])
    assert res.ap50 == 1.0
    # A mask of 100 vertices wholly on the wall: kept, but with a void share of 1 it is
    # left out of the curve, not an FP.
    pred = inst.copy()
    pred[200:300] = 2
    assert instance_metrics([instance_scene_stats(labels, inst, pred, info)]).ap50 == 1.0
    # The class's only prediction under 100 vertices: ground truth and no prediction,
    # AP 0.
    pred = np.zeros_like(inst)
    pred[:99] = 1
    res = instance_metrics([instance_scene_stats(labels, inst, pred, {1: (CHAIR, 0.9)})])
    assert (res.ap, res.ap50, res.ap25) == (0.0, 0.0, 0.0)


def test_instance_prediction_spilling_onto_the_wall():
    labels, inst = _chair_and_wall()
    # The whole chair (200) plus 100 wall vertices: IoU 200 / (200 + 300 - 200) = 2/3
    # with the whole predicted mask, so it matches at 0.5, 0.55, 0.6, 0.65 and misses
    # at 0.7 ... 0.9 (where it is an FP: its wall share 1/3 is not above t).
    pred = inst.copy()
    pred[200:300] = 1
    res = instance_metrics([instance_scene_stats(labels, inst, pred, {1: (CHAIR, 0.8)})])
    assert res.ap == pytest.approx(4 / 9)
    assert res.ap50 == 1.0 and res.ap25 == 1.0


def test_instance_iou_exactly_090_and_095():
    labels, inst = _chair_and_wall()
    # 180 of the chair's 200 vertices: IoU 0.9 exactly, not above the 0.90 threshold.
    pred = np.zeros_like(inst)
    pred[:180] = 1
    res = instance_metrics([instance_scene_stats(labels, inst, pred, {1: (CHAIR, 0.8)})])
    assert res.ap == pytest.approx(8 / 9)
    # 190 of 200: IoU 0.95 passes every one of the nine thresholds.
    pred[:190] = 1
    res = instance_metrics([instance_scene_stats(labels, inst, pred, {1: (CHAIR, 0.8)})])
    assert res.ap == 1.0


def test_instance_rejects_unknown_ids():
    labels, inst = _two_chairs()
    with pytest.raises(ValueError, match="no class and score"):
        instance_scene_stats(labels, inst, inst, {1: (CHAIR, 0.5)}, 1)


# ----------------------------------------------------------------------------- PQ


def test_panoptic_perfect():
    labels, inst = _two_chairs()
    stats = panoptic_scene_stats(labels, inst, labels, inst, {1: CHAIR, 2: CHAIR})
    res = panoptic_metrics(stats)
    assert (res.pq, res.sq, res.rq, res.pq_things, res.pq_stuff) == (100.0,) * 5


def test_panoptic_split_instance():
    labels, inst = _two_chairs()
    pred = inst.copy()
    pred[:3] = 3  # chair 1 -> parts of 5 and 3 vertices: IoU 5/8 matches, 3/8 is an FP
    res = panoptic_metrics(panoptic_scene_stats(labels, inst, labels, pred,
                                                {1: CHAIR, 2: CHAIR, 3: CHAIR}))
    chair_pq = (1.0 + 5 / 8) / (2 + 0.5 * 1) * 100
    assert res.per_class["chair"]["pq"] == pytest.approx(chair_pq)
    assert res.per_class["chair"]["sq"] == pytest.approx((1 + 5 / 8) / 2 * 100)
    assert res.per_class["chair"]["rq"] == pytest.approx(2 / 2.5 * 100)
    assert res.pq == pytest.approx((chair_pq + 100) / 2)  # with floor at 100
    assert res.pq_things == pytest.approx(chair_pq) and res.pq_stuff == 100.0

    # A half/half split matches nothing: FN 1, FP 2 for that instance.
    pred[:4] = 3
    res = panoptic_metrics(panoptic_scene_stats(labels, inst, labels, pred,
                                                {1: CHAIR, 2: CHAIR, 3: CHAIR}))
    assert res.per_class["chair"]["tp"] == 1 and res.per_class["chair"]["fp"] == 2
    assert res.per_class["chair"]["fn"] == 1
    assert res.per_class["chair"]["pq"] == pytest.approx(1 / (1 + 1.5) * 100)


def test_panoptic_void_and_stuff():
    labels = np.array([WALL] * 6 + [FLOOR] * 4 + [CEILING] * 6)
    inst = np.zeros(16, dtype=np.int64)
    pred_labels = labels.copy()
    pred_labels[10:] = WALL  # wall predicted over the (void) ceiling: does not hurt
    res = panoptic_metrics(panoptic_scene_stats(labels, inst, pred_labels, inst, {}))
    assert res.pq == 100.0 and math.isnan(res.pq_things)
    # A thing predicted entirely on void is not a false positive.
    pred_inst = inst.copy()
    pred_inst[10:] = 7
    res = panoptic_metrics(panoptic_scene_stats(labels, inst, labels, pred_inst, {7: TABLE}))
    assert res.per_class["table"]["fp"] == 0 and res.pq == 100.0
    # Wall predicted as floor: the predicted floor (10 vertices) has IoU 4/10 with the
    # floor, so nothing matches: wall FN; floor FN and FP.
    pred_labels = labels.copy()
    pred_labels[:6] = FLOOR
    res = panoptic_metrics(panoptic_scene_stats(labels, inst, pred_labels, inst, {}))
    assert (res.per_class["wall"]["tp"], res.per_class["wall"]["fn"]) == (0, 1)
    floor = res.per_class["floor"]
    assert (floor["tp"], floor["fp"], floor["fn"]) == (0, 1, 1)
    assert res.pq == 0.0
