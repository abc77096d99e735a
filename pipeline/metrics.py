"""Geometry and detection metrics shared by every stage that compares boxes or circles, and the
seed interval (mean and 95% t-interval) every table of results reports."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd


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


def match_counts(pred: np.ndarray, scores: np.ndarray, truth: np.ndarray, iou: float = 0.5,
                 iou_fn=None) -> tuple[int, int, int]:
    """Greedy matching by score (as COCO does): true positives, false positives, false negatives.
    Boxes (x1, y1, x2, y2) by default; ``iou_fn=circle_iou`` for circles (cx, cy, r)."""
    iou_fn = iou_fn or box_iou
    width = 3 if iou_fn is circle_iou else 4
    pred = np.asarray(pred, np.float64).reshape(-1, width)
    truth = np.asarray(truth, np.float64).reshape(-1, width)
    if len(truth) == 0:
        return 0, len(pred), 0
    ious = iou_fn(pred, truth)
    taken = np.zeros(len(truth), bool)
    tp = 0
    for i in sorted(range(len(pred)), key=lambda k: (-float(scores[k]), k)):
        candidates = np.where(~taken & (ious[i] >= iou))[0]
        if len(candidates):
            taken[candidates[np.argmax(ious[i, candidates])]] = True
            tp += 1
    return tp, len(pred) - tp, int((~taken).sum())


# --------------------------------------------------------------------------------------------
# Circles, COCO-style average precision and the patch metrics of the paper's Tables 1 and 2.
#
# Everything below is pure numpy. ``coco_ap`` is one code path for boxes and circles: only the
# IoU function differs. It reproduces pycocotools' ``COCOeval`` (evaluateImg + accumulate) for a
# single category, any area range and no crowd; tests check boxes against pycocotools to 1e-6.
# --------------------------------------------------------------------------------------------

#: COCO's 101 recall points, exactly as ``pycocotools.cocoeval.Params.recThrs``.
RECALL_POINTS = np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1, endpoint=True)
#: The paper's "mAP@0.70:0.05:0.95" IoU thresholds.
MAP_THRESHOLDS = np.round(np.linspace(0.70, 0.95, 6), 2)
#: Bound on the elements of one padded (images, thresholds, detections, truths) batch in ``coco_ap``.
_CHUNK_ELEMENTS = 1 << 22


def paired_box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise (broadcasting) IoU of boxes ``a[..., 4]`` and ``b[..., 4]`` (x1, y1, x2, y2).

    The same arithmetic as :func:`box_iou`: ``box_iou(a, b) == paired_box_iou(a[:, None], b[None])``.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0, None)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    union = area_a + area_b - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def paired_circle_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Element-wise (broadcasting) IoU of circles ``a[..., 3]`` and ``b[..., 3]`` as (cx, cy, r).

    Intersection from the lens formula: ``d >= r1 + r2`` -> 0; ``d <= |r1 - r2|`` -> pi * min(r)^2
    (so nested circles give (r_small / r_big)^2 and identical ones 1); otherwise the two circular
    segments ``r1^2 acos(c1) + r2^2 acos(c2) - sqrt(K) / 2``. ``acos`` arguments are clamped and
    ``d = 0`` / ``r = 0`` guarded; a negative radius counts as 0; two empty circles give 0 (as
    :func:`box_iou` does for empty boxes). NaN in an input gives NaN.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    r1 = np.maximum(a[..., 2], 0.0)
    r2 = np.maximum(b[..., 2], 0.0)
    d = np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1])
    r1, r2, d = np.broadcast_arrays(r1, r2, d)
    area1 = np.pi * r1 * r1
    area2 = np.pi * r2 * r2
    small = np.minimum(r1, r2)
    with np.errstate(invalid="ignore", divide="ignore"):
        disjoint = d >= r1 + r2
        nested = d <= np.abs(r1 - r2)
        lens_case = ~(disjoint | nested)
        # Denominators are only used where lens_case holds (then d > 0 and both r > 0); the
        # smaller circle goes first so that the result is exactly symmetric in a and b.
        dd = np.where(lens_case, d, 1.0)
        s1 = np.where(lens_case, small, 1.0)
        s2 = np.where(lens_case, np.maximum(r1, r2), 1.0)
        c1 = np.clip((dd * dd + s1 * s1 - s2 * s2) / (2.0 * dd * s1), -1.0, 1.0)
        c2 = np.clip((dd * dd + s2 * s2 - s1 * s1) / (2.0 * dd * s2), -1.0, 1.0)
        k = np.clip((-dd + s1 + s2) * (dd + s1 - s2) * (dd - s1 + s2) * (dd + s1 + s2), 0.0, None)
        lens = s1 * s1 * np.arccos(c1) + s2 * s2 * np.arccos(c2) - 0.5 * np.sqrt(k)
        inter = np.where(disjoint, 0.0, np.where(nested, np.pi * small * small, lens))
        inter = np.clip(inter, 0.0, np.minimum(area1, area2))
        union = area1 + area2 - inter
        iou = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.where(np.isnan(inter) | np.isnan(union), np.nan, iou)


def circle_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU of circles ``a`` (N, 3) and ``b`` (M, 3) as cx, cy, r -> (N, M).

    See :func:`paired_circle_iou` for the formula and the degenerate cases.
    """
    a = np.asarray(a, np.float64).reshape(-1, 3)
    b = np.asarray(b, np.float64).reshape(-1, 3)
    return paired_circle_iou(a[:, None, :], b[None, :, :])


# Vectorised element-wise versions of the pairwise IoU functions: coco_ap uses them to compute
# the IoUs of many images in one padded batch; any other iou_fn is called once per image.
_PAIRED = {box_iou: paired_box_iou, circle_iou: paired_circle_iou}


def average_precision(scores: np.ndarray, matched_tp_flags: np.ndarray, n_gt: int,
                      ignored: np.ndarray | None = None) -> float | np.ndarray:
    """COCO 101-point interpolated average precision, exactly as pycocotools ``accumulate``.

    ``scores`` (N,) are the detections' confidences, ``matched_tp_flags`` (N,) or (T, N) says
    whether each detection matched a ground truth (one row per IoU threshold), ``n_gt`` is the
    number of ground truths; ``ignored`` (same shape as the flags) detections count neither as
    true nor as false positives (COCO's ``dtIg``). Detections are sorted by score, highest first (stable: ties keep
    their input order); precision ``tp / (tp + fp)`` is made monotone from the right and read at
    the first rank whose recall reaches each of the 101 recall points (``searchsorted`` left),
    0 beyond the highest recall reached; the AP is the mean of those 101 values.

    Returns a float for 1-D flags, a (T,) array for 2-D flags; NaN when ``n_gt == 0`` (COCO's
    "absent", -1).
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    flags = np.asarray(matched_tp_flags).astype(bool)
    one = flags.ndim == 1
    flags = flags.reshape(1, -1) if one else flags
    if flags.shape[1] != len(scores):
        raise ValueError(f"{flags.shape[1]} flags for {len(scores)} scores")
    if n_gt <= 0:
        out = np.full(len(flags), np.nan)
        return float(out[0]) if one else out
    skip = np.zeros_like(flags) if ignored is None else np.asarray(ignored, bool).reshape(flags.shape)
    order = np.argsort(-scores, kind="mergesort")
    tps, skip = flags[:, order] & ~skip[:, order], skip[:, order]
    tp = np.cumsum(tps, axis=1).astype(float)
    fp = np.cumsum(~tps & ~skip, axis=1).astype(float)
    n = tps.shape[1]
    out = np.zeros(len(flags))
    if n:
        rc = tp / n_gt
        pr = tp / (fp + tp + np.spacing(1))
        pr = np.maximum.accumulate(pr[:, ::-1], axis=1)[:, ::-1]
        for t in range(len(flags)):
            idx = np.searchsorted(rc[t], RECALL_POINTS, side="left")
            q = np.where(idx < n, pr[t, np.minimum(idx, n - 1)], 0.0)
            out[t] = q.mean()
    return float(out[0]) if one else out


def match_detections(per_image_detections, per_image_truths, iou_fn, thresholds,
                     max_dets: int | None = None, truths_ignored=None,
                     detections_outside=None) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """COCO's greedy per-image matching, vectorised over images, thresholds and ground truths.

    ``per_image_detections``: one ``(geometries (D, k), scores (D,))`` pair per image;
    ``per_image_truths``: one ``(G, k)`` array per image (same geometry as the detections);
    ``iou_fn(dets, truths) -> (D, G)``, e.g. :func:`box_iou` or :func:`circle_iou`.

    In each image the detections are sorted by score (stable) and cut to ``max_dets``; at each
    threshold separately, each detection in turn takes the unmatched ground truth of highest
    IoU with IoU >= min(t, 1 - 1e-10) (ties: the later ground truth, as pycocotools does).

    COCO's area ranges: ``truths_ignored`` (one (G,) bool array per image) marks ground truths
    outside the range, ``detections_outside`` (one (D,) per image) detections outside it. A
    detection takes an ignored ground truth only when no other one is left at the threshold, and
    is then ignored itself, as is an unmatched detection outside the range.

    Returns ``(scores (N,), tp (T, N) bool, ignored (T, N) bool, n_gt)``: the kept detections in
    COCO's accumulation order (image by image, sorted by score within each), whether each is a
    true positive and whether it is ignored at each threshold, and the number of ground truths
    not ignored. Feed them to :func:`average_precision`.
    """
    if len(per_image_detections) != len(per_image_truths):
        raise ValueError(f"{len(per_image_detections)} detection lists for {len(per_image_truths)} truth lists")
    thr = np.minimum(np.asarray(thresholds, np.float64).reshape(-1), 1 - 1e-10)
    n_thr = len(thr)
    n_img = len(per_image_truths)
    geoms = [np.asarray(g, np.float64) for g, _ in per_image_detections]
    scs = [np.asarray(s, np.float64).reshape(-1) for _, s in per_image_detections]
    truths = [np.asarray(t, np.float64) for t in per_image_truths]
    n_det = np.array([len(s) for s in scs], np.int64)
    n_tru = np.array([len(t) for t in truths], np.int64)
    for i in range(n_img):
        if len(geoms[i]) != n_det[i]:
            raise ValueError(f"image {i}: {len(geoms[i])} detections but {n_det[i]} scores")
    gt_ignored = _flags(truths_ignored, n_tru, "truths_ignored")
    det_outside = _flags(detections_outside, n_det, "detections_outside")
    n_gt = int((~gt_ignored).sum())
    if n_det.sum() == 0:
        return np.zeros(0), np.zeros((n_thr, 0), bool), np.zeros((n_thr, 0), bool), n_gt
    dim = next(g.shape[-1] for g in geoms + truths if g.size)
    det_geom = np.concatenate([g.reshape(-1, dim) for g in geoms])
    det_score = np.concatenate(scs)
    det_img = np.repeat(np.arange(n_img), n_det)
    # Sort within each image by score (stable), keep max_dets per image: COCO's evaluateImg order.
    order = np.lexsort((-det_score, det_img))
    det_start = np.concatenate([[0], np.cumsum(n_det)[:-1]])
    rank = np.arange(len(order)) - det_start[det_img[order]]
    if max_dets is not None:
        order, rank = order[rank < max_dets], rank[rank < max_dets]
    kept = np.minimum(n_det, max_dets) if max_dets is not None else n_det
    tp = np.zeros((n_thr, len(order)), bool)
    took_ignored = np.zeros((n_thr, len(order)), bool)
    gt_geom = np.concatenate([t.reshape(-1, dim) for t in truths]) if n_tru.sum() else np.zeros((0, dim))
    gt_start = np.concatenate([[0], np.cumsum(n_tru)[:-1]])
    out_start = np.concatenate([[0], np.cumsum(kept)[:-1]])  # where each image begins in `order`

    active = np.where((kept > 0) & (n_tru > 0))[0]
    # Largest images first, so that images of similar size share a padded batch.
    active = active[np.lexsort((-n_tru[active], -kept[active]))]
    paired = _PAIRED.get(iou_fn)
    pos = 0
    while pos < len(active):
        d_max = int(kept[active[pos]])
        g_max = int(n_tru[active[pos]])
        end = pos + 1
        while end < len(active):
            g_next = max(g_max, int(n_tru[active[end]]))
            if (end + 1 - pos) * d_max * g_next * max(n_thr, 1) > _CHUNK_ELEMENTS:
                break
            g_max, end = g_next, end + 1
        imgs = active[pos:end]
        pos = end
        b = len(imgs)
        d_valid = np.arange(d_max)[None, :] < kept[imgs][:, None]            # (B, D)
        g_valid = np.arange(g_max)[None, :] < n_tru[imgs][:, None]           # (B, G)
        d_flat = out_start[imgs][:, None] + np.minimum(np.arange(d_max)[None, :], kept[imgs][:, None] - 1)
        g_flat = gt_start[imgs][:, None] + np.minimum(np.arange(g_max)[None, :], n_tru[imgs][:, None] - 1)
        if paired is not None:
            ious = paired(det_geom[order[d_flat]][:, :, None, :], gt_geom[g_flat][:, None, :, :])
        else:
            ious = np.full((b, d_max, g_max), -1.0)
            for j, i in enumerate(imgs):
                di = det_geom[order[out_start[i]:out_start[i] + kept[i]]]
                gi = gt_geom[gt_start[i]:gt_start[i] + n_tru[i]]
                ious[j, :kept[i], :n_tru[i]] = np.asarray(iou_fn(di, gi), np.float64).reshape(len(di), len(gi))
        ious = np.where(d_valid[:, :, None] & g_valid[:, None, :], ious, -1.0)
        ious = np.where(np.isnan(ious), -1.0, ious)
        ignored_g = gt_ignored[g_flat] & g_valid                             # (B, G)
        preference = 2.0 * ~ignored_g[:, None, :]                            # ground truths not ignored first
        taken = np.zeros((b, n_thr, g_max), bool)
        hit = np.zeros((b, n_thr, d_max), bool)
        hit_ignored = np.zeros((b, n_thr, d_max), bool)
        rows = np.arange(b)[:, None]
        cols = np.arange(n_thr)[None, :]
        for k in range(d_max):
            iou_k = ious[:, None, k, :]                                      # (B, 1, G)
            cand = ~taken & (iou_k >= thr[None, :, None])                    # (B, T, G)
            value = np.where(cand, iou_k + preference, -np.inf)[:, :, ::-1]
            best = g_max - 1 - np.argmax(value, axis=2)                      # last of equal maxima
            ok = cand.any(axis=2)
            taken[rows, cols, best] |= ok
            hit[:, :, k] = ok
            hit_ignored[:, :, k] = ok & ignored_g[rows, best]
        flat = d_flat[d_valid]                                               # positions in `order`
        tp[:, flat] = hit.transpose(1, 0, 2)[:, d_valid]
        took_ignored[:, flat] = hit_ignored.transpose(1, 0, 2)[:, d_valid]
    ignored = took_ignored | (~tp & det_outside[order][None, :])
    return det_score[order], tp & ~ignored, ignored, n_gt


def _flags(per_image, counts: np.ndarray, name: str) -> np.ndarray:
    """Per-image bool arrays concatenated (all False when ``per_image`` is None)."""
    if per_image is None:
        return np.zeros(int(counts.sum()), bool)
    if len(per_image) != len(counts):
        raise ValueError(f"{name}: {len(per_image)} arrays for {len(counts)} images")
    flags = [np.asarray(f, bool).reshape(-1) for f in per_image]
    for i, (f, n) in enumerate(zip(flags, counts)):
        if len(f) != n:
            raise ValueError(f"{name}: image {i} has {len(f)} flags for {n} entries")
    return np.concatenate(flags) if flags else np.zeros(0, bool)


def coco_ap(per_image_detections, per_image_truths, iou_fn=box_iou, thresholds=MAP_THRESHOLDS,
            max_dets: int | None = None, truths_ignored=None, detections_outside=None) -> np.ndarray:
    """COCO average precision per IoU threshold, for boxes or circles through the same code path.

    ``per_image_detections``: one ``(geometries (D, k), scores (D,))`` pair per image;
    ``per_image_truths``: one ``(G, k)`` array per image; ``iou_fn``: :func:`box_iou` (x1, y1,
    x2, y2) or :func:`circle_iou` (cx, cy, r), or any pairwise IoU function. A detection can only
    match a ground truth of its own image. ``max_dets`` per image (None: all), as COCO's maxDets;
    ``truths_ignored`` / ``detections_outside``: an area range (see :func:`match_detections`).

    Returns a (T,) array, AP at each threshold (pycocotools ``eval['precision'][t, :, k, a, m]
    .mean()``); its mean is COCO's AP over those thresholds. NaN when there is no ground truth.
    """
    scores, tp, ignored, n_gt = match_detections(per_image_detections, per_image_truths, iou_fn, thresholds,
                                                 max_dets, truths_ignored, detections_outside)
    return np.asarray(average_precision(scores, tp, n_gt, ignored), np.float64).reshape(-1)


def precision_recall_curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision and recall of "positive when score >= threshold", for plotting.

    Returns ``(precision, recall, thresholds)``, one entry per distinct score, thresholds from
    highest to lowest (so recall rises). Recall is NaN when there is no positive label.
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    labels = np.asarray(labels).reshape(-1).astype(bool)
    if len(scores) != len(labels):
        raise ValueError(f"{len(scores)} scores for {len(labels)} labels")
    order = np.argsort(-scores, kind="mergesort")
    s = scores[order]
    tp = np.cumsum(labels[order]).astype(float)
    n = np.arange(1, len(s) + 1, dtype=float)
    last = np.r_[s[1:] != s[:-1], True] if len(s) else np.zeros(0, bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = tp[last] / labels.sum() if labels.any() else np.full(int(last.sum()), np.nan)
    return tp[last] / n[last], recall, s[last]


def classification_metrics(prob: np.ndarray, label: np.ndarray, threshold: float = 0.5) -> dict[str, float]:
    """Accuracy and the ball class's precision, recall and F1 of ``prob >= threshold``.

    Precision (recall) is 0 when nothing is predicted (labelled) positive, F1 0 when both are 0.
    """
    prob = np.asarray(prob, np.float64).reshape(-1)
    truth = np.asarray(label).reshape(-1).astype(bool)
    pred = prob >= threshold
    tp = int((pred & truth).sum())
    fp = int((pred & ~truth).sum())
    fn = int((~pred & truth).sum())
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    accuracy = float((pred == truth).mean()) if len(truth) else float("nan")
    return {"accuracy": accuracy, "precision": precision, "recall": recall, "f1": f1,
            "tp": tp, "fp": fp, "fn": fn, "tn": int((~pred & ~truth).sum())}


def _check_patches(prob, pred_xyr, label, true_xyr):
    prob = np.asarray(prob, np.float64).reshape(-1)
    pred_xyr = np.asarray(pred_xyr, np.float64).reshape(-1, 3)
    ball = np.asarray(label).reshape(-1).astype(bool)
    true_xyr = np.asarray(true_xyr, np.float64).reshape(-1, 3)
    if not len(prob) == len(pred_xyr) == len(ball) == len(true_xyr):
        raise ValueError(f"lengths differ: {len(prob)} probabilities, {len(pred_xyr)} predicted circles, "
                         f"{len(ball)} labels, {len(true_xyr)} true circles")
    if not np.isfinite(true_xyr[ball]).all():
        raise ValueError("a ball patch has no finite true circle")
    return prob, pred_xyr, ball, true_xyr


def patch_ap(prob: np.ndarray, pred_xyr: np.ndarray, label: np.ndarray, true_xyr: np.ndarray,
             thresholds=MAP_THRESHOLDS) -> np.ndarray:
    """Circle AP per IoU threshold over patches, each patch its own image (COCO per image).

    Every patch is one detection (score ``prob``, circle ``pred_xyr``); every ball patch holds
    one ground truth (``true_xyr``), which only that patch's detection can match. -> (T,) array.
    """
    prob, pred_xyr, ball, true_xyr = _check_patches(prob, pred_xyr, label, true_xyr)
    dets = [(pred_xyr[i:i + 1], prob[i:i + 1]) for i in range(len(prob))]
    truths = [true_xyr[i:i + 1] if ball[i] else np.zeros((0, 3)) for i in range(len(prob))]
    return coco_ap(dets, truths, circle_iou, thresholds)


def summarize(prob: np.ndarray, pred_xyr: np.ndarray, label: np.ndarray, true_xyr: np.ndarray,
              threshold: float = 0.5, thresholds=MAP_THRESHOLDS) -> dict[str, float]:
    """The loss-free patch metrics of the paper's Tables 1 and 2, plus precision, recall, AP@0.5.

    ``prob`` (N,): predicted ball probability; ``pred_xyr`` (N, 3): predicted circle, normalised
    to the patch; ``label`` (N,): 1 for a ball patch; ``true_xyr`` (N, 3): true circle, NaN for
    no-ball patches. Returns accuracy, precision, recall, f1 (ball class at ``threshold``), iou
    (mean circle IoU of predicted vs true circle over ball patches; NaN without any), ap50,
    map_70_95 (mean AP over ``thresholds``), ``ap70`` ... ``ap95`` (one per threshold) and n,
    n_ball. APs are NaN without ball patches.
    """
    prob, pred_xyr, ball, true_xyr = _check_patches(prob, pred_xyr, label, true_xyr)
    thresholds = np.asarray(thresholds, np.float64).reshape(-1)
    cls = classification_metrics(prob, ball, threshold)
    ious = paired_circle_iou(pred_xyr[ball], true_xyr[ball])
    aps = patch_ap(prob, pred_xyr, ball, true_xyr, np.r_[0.5, thresholds])
    out = {k: cls[k] for k in ("accuracy", "precision", "recall", "f1")}
    out["iou"] = float(ious.mean()) if len(ious) else float("nan")
    out["ap50"] = float(aps[0])
    out["map_70_95"] = float(aps[1:].mean()) if len(thresholds) else float("nan")
    for t, ap in zip(thresholds, aps[1:]):
        out[f"ap{int(round(t * 100)):02d}"] = float(ap)
    out["n"] = len(prob)
    out["n_ball"] = int(ball.sum())
    return out


# ------------------------------------------------------------------------------ candidates
RADIUS_BINS = (0.0, 8.0, 16.0, 32.0, math.inf)  # px: far (radius up to 8), mid, near, very near
MISS_CAUSES = ("covered", "wrong_scale", "no_window")


def window_coverage(windows: np.ndarray, balls: np.ndarray, shares: tuple[float, float]) -> list[str]:
    """Per ball (N, 3: cx, cy, r) whether a window (K, 3: x0, y0, side) could present it to the
    model: ``covered`` (a window holds its centre at a ball diameter / side within ``shares``, the
    trained range), ``wrong_scale`` (windows hold the centre, none at a trained scale) or
    ``no_window`` (no window holds the centre)."""
    windows = np.asarray(windows, np.float64).reshape(-1, 3)
    out = []
    for cx, cy, r in np.asarray(balls, np.float64).reshape(-1, 3):
        x0, y0, side = windows[:, 0], windows[:, 1], windows[:, 2]
        holds = (x0 <= cx) & (cx <= x0 + side) & (y0 <= cy) & (cy <= y0 + side)
        share = 2 * r / side
        trained = holds & (share >= shares[0]) & (share <= shares[1])
        out.append(MISS_CAUSES[0] if trained.any() else MISS_CAUSES[1] if holds.any() else MISS_CAUSES[2])
    return out


def coverage_summary(radii: np.ndarray, outcomes: list[str]) -> dict:
    """Coverage overall and per radius bin (``RADIUS_BINS``), with the count of each cause."""
    radii = np.asarray(radii, np.float64)
    outcomes = np.asarray(outcomes, dtype=object)

    def part(mask):
        n = int(mask.sum())
        counts = {c: int((outcomes[mask] == c).sum()) for c in MISS_CAUSES}
        return {"balls": n, "coverage": counts["covered"] / n if n else math.nan, **counts}

    bins = {radius_bin_name(lo, hi): part((radii > lo) & (radii <= hi))
            for lo, hi in zip(RADIUS_BINS[:-1], RADIUS_BINS[1:])}
    return {**part(np.ones(len(radii), bool)), "by_radius": bins}


def radius_bin_name(lo: float, hi: float) -> str:
    """``"8-16"`` for the bin (8, 16] of ``RADIUS_BINS``, ``">32"`` for the last."""
    return f"{lo:g}-{hi:g}" if math.isfinite(hi) else f">{lo:g}"


def label_circles(labels: pd.DataFrame) -> pd.DataFrame:
    """Ball rows of a LABELS table as frame_id, cx, cy, r (the box's inscribed circle where the
    labels have no circle, as the patches stage does)."""
    balls = labels.loc[labels["cls"] == "ball", ["frame_id", "x1", "y1", "x2", "y2", "cx", "cy", "r"]]
    b = balls[["x1", "y1", "x2", "y2", "cx", "cy", "r"]].to_numpy(np.float64).reshape(-1, 7).copy()
    no_circle = ~np.isfinite(b[:, 6])
    b[no_circle, 4] = (b[no_circle, 0] + b[no_circle, 2]) / 2
    b[no_circle, 5] = (b[no_circle, 1] + b[no_circle, 3]) / 2
    b[no_circle, 6] = ((b[no_circle, 2] - b[no_circle, 0]) + (b[no_circle, 3] - b[no_circle, 1])) / 4
    return pd.DataFrame({"frame_id": balls["frame_id"].astype(str).to_numpy(), "cx": b[:, 4], "cy": b[:, 5],
                         "r": b[:, 6]})


# Two-sided 97.5% quantiles of Student's t for 1..30 degrees of freedom (95% intervals over seeds).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def interval(values: list[float]) -> dict:
    """Mean and 95% t-interval of ``values`` (NaN interval for a single value)."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if len(v) == 0:
        return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "sd": math.nan, "n": 0}
    mean = float(v.mean())
    if len(v) < 2:
        return {"mean": mean, "lo": math.nan, "hi": math.nan, "sd": math.nan, "n": 1}
    sd = float(v.std(ddof=1))
    half = (_T975[len(v) - 2] if len(v) - 1 <= len(_T975) else 1.96) * sd / math.sqrt(len(v))
    return {"mean": mean, "lo": mean - half, "hi": mean + half, "sd": sd, "n": int(len(v))}
