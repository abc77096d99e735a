"""Geometry and detection metrics shared by every stage that compares boxes or circles."""

from __future__ import annotations

import numpy as np


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of boxes ``a`` (N, 4) and ``b`` (M, 4) as x1, y1, x2, y2 -> (N, M)."""
    a = np.asarray(a, np.float64).reshape(-1, 4)
    b = np.asarray(b, np.float64).reshape(-1, 4)
    ix1 = np.maximum(a[:, None, 0], b[None, :, 0])
    iy1 = np.maximum(a[:, None, 1], b[None, :, 1])
    ix2 = np.minimum(a[:, None, 2], b[None, :, 2])
    iy2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(ix2 - ix1, 0, None) * np.clip(iy2 - iy1, 0, None)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> list[int]:
    """Greedy non-maximum suppression: indices kept, highest score first (ties by index)."""
    order = sorted(range(len(scores)), key=lambda i: (-float(scores[i]), i))
    keep: list[int] = []
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    for i in order:
        if not keep or box_iou(boxes[i], boxes[keep]).max() <= iou:
            keep.append(i)
    return keep


def match_counts(pred: np.ndarray, scores: np.ndarray, truth: np.ndarray, iou: float = 0.5) -> tuple[int, int, int]:
    """Greedy matching by score (as COCO does): true positives, false positives, false negatives."""
    pred = np.asarray(pred, np.float64).reshape(-1, 4)
    truth = np.asarray(truth, np.float64).reshape(-1, 4)
    if len(truth) == 0:
        return 0, len(pred), 0
    ious = box_iou(pred, truth)
    taken = np.zeros(len(truth), bool)
    tp = 0
    for i in sorted(range(len(pred)), key=lambda k: (-float(scores[k]), k)):
        candidates = np.where(~taken & (ious[i] >= iou))[0]
        if len(candidates):
            taken[candidates[np.argmax(ious[i, candidates])]] = True
            tp += 1
    return tp, len(pred) - tp, int((~taken).sum())
