"""Greedy NMS with exact IoU: what is suppressed, what survives, and in which order."""

from __future__ import annotations

import numpy as np

from seetree_appliance.perception.nms import batched_nms, iou_one_to_many, nms

# IoU of the first two is exactly 1/3 (overlap 1, union 3); the third touches nothing
BOXES = np.array([[0.0, 0.0, 2.0, 1.0], [1.0, 0.0, 3.0, 1.0], [10.0, 10.0, 11.0, 11.0]])
SCORES = np.array([0.5, 0.9, 0.7])


def test_iou_is_exact():
    assert iou_one_to_many(BOXES[0], BOXES).tolist() == [1.0, 1 / 3, 0.0]


def test_a_box_is_suppressed_only_above_the_threshold():
    assert nms(BOXES, SCORES, 1 / 3).tolist() == [1, 2, 0]
    assert nms(BOXES, SCORES, 0.3).tolist() == [1, 2]


def test_max_keep_stops_early_with_the_best():
    assert nms(BOXES, SCORES, 1 / 3, max_keep=2).tolist() == [1, 2]


def test_per_class_nms_never_suppresses_across_classes():
    classes = np.array([0, 1, 0])
    assert batched_nms(BOXES, SCORES, classes, 0.1, class_agnostic=False).tolist() == [1, 2, 0]
    assert batched_nms(BOXES, SCORES, classes, 0.1, class_agnostic=True).tolist() == [1, 2]
    assert batched_nms(BOXES, SCORES, classes, 0.1, class_agnostic=False, max_keep=1).tolist() == [1]


def test_degenerate_boxes_do_not_divide_by_zero():
    flat = np.array([[1.0, 1.0, 1.0, 1.0], [1.0, 1.0, 1.0, 1.0]])
    assert nms(flat, np.array([0.4, 0.6]), 0.5).tolist() == [1, 0]
