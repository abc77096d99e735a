"""Box IoU, NMS and matching against hand-computed values."""

from __future__ import annotations

import numpy as np

from pipeline.metrics import box_iou, match_counts, nms


def test_box_iou_hand_computed():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[5, 0, 15, 10], [0, 0, 10, 10], [20, 20, 30, 30], [2, 2, 4, 4]])
    np.testing.assert_allclose(box_iou(a, b), [[50 / 150, 1.0, 0.0, 4 / 100]])


def test_nms_keeps_the_best_of_overlapping_boxes():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [0, 0, 10, 10]])
    scores = np.array([0.5, 0.9, 0.3, 0.9])
    assert nms(boxes, scores, 0.5) == [1, 2]


def test_match_counts_greedy_by_score():
    truth = np.array([[0, 0, 10, 10], [50, 50, 60, 60]])
    pred = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [100, 100, 110, 110]])
    # the best-scored duplicate takes the truth box; the other duplicate and the stray are FPs.
    assert match_counts(pred, np.array([0.2, 0.9, 0.5]), truth, 0.5) == (1, 2, 1)
    assert match_counts(np.zeros((0, 4)), np.zeros(0), truth) == (0, 0, 2)
    assert match_counts(pred, np.ones(3), np.zeros((0, 4))) == (0, 3, 0)
