"""Box and circle IoU, NMS, matching, COCO AP (against pycocotools) and the patch metrics."""

from __future__ import annotations

import contextlib
import io
import math

import numpy as np
import pytest

from pipeline import metrics
from pipeline.metrics import (
    MAP_THRESHOLDS,
    average_precision,
    box_iou,
    circle_iou,
    classification_metrics,
    coco_ap,
    match_counts,
    match_detections,
    nms,
    paired_box_iou,
    paired_circle_iou,
    patch_ap,
    precision_recall_curve,
    summarize,
)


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


# ---- circle IoU ------------------------------------------------------------------------------

def _one(a, b):
    return float(circle_iou(np.array([a]), np.array([b]))[0, 0])


def test_circle_iou_disjoint_and_external_tangency_are_zero():
    assert _one((0, 0, 1), (3, 0, 1)) == 0.0
    assert _one((0, 0, 1), (2, 0, 1)) == 0.0          # touching from outside: d == r1 + r2
    assert _one((0, 0, 1), (0, 5, 3.5)) == 0.0        # d == r1 + r2 vertically


def test_circle_iou_nested_internal_tangency_and_identical():
    assert _one((0, 0, 2), (0, 0, 1)) == pytest.approx(0.25, abs=1e-15)       # concentric: (r/R)^2
    assert _one((0, 0, 2), (1, 0, 1)) == pytest.approx(0.25, abs=1e-15)       # internal tangency
    assert _one((0, 0, 2), (0.5, -0.25, 1)) == pytest.approx(0.25, abs=1e-15)  # nested off-centre
    assert _one((3, 4, 1.5), (3, 4, 1.5)) == 1.0
    assert _one((0.5, 0.5, 0.3), (0.5, 0.5, 0.3 * 0.9)) == pytest.approx(0.81, abs=1e-15)


def test_circle_iou_overlapping_unit_circles_lens_formula():
    lens = 2 * math.pi / 3 - math.sqrt(3) / 2        # two unit circles at distance 1
    assert _one((0, 0, 1), (1, 0, 1)) == pytest.approx(lens / (2 * math.pi - lens), abs=1e-14)
    # unit circle and radius-sqrt(2) circle at distance 1: the chord passes through the unit
    # circle's centre, so the lens is a half unit disc plus a quarter-disc segment of the big one.
    r = math.sqrt(2)
    lens2 = math.pi / 2 + (r * r * math.pi / 4 - 1)
    assert _one((0, 0, 1), (1, 0, r)) == pytest.approx(lens2 / (math.pi + 2 * math.pi - lens2), abs=1e-14)


def test_circle_iou_zero_radius_and_degenerate():
    assert _one((0, 0, 0), (0, 0, 1)) == 0.0
    assert _one((0, 0, 0), (0, 0, 0)) == 0.0
    assert _one((0, 0, 0), (5, 0, 0)) == 0.0
    assert _one((0, 0, -1), (0, 0, 1)) == 0.0         # a negative radius is an empty circle
    assert math.isnan(_one((np.nan, 0, 1), (0, 0, 1)))


def test_circle_iou_matches_a_raster_estimate_symmetric_and_vectorised():
    rng = np.random.default_rng(0)
    a = np.c_[rng.uniform(-1, 1, (20, 2)), rng.uniform(0.1, 1.5, 20)]
    b = np.c_[rng.uniform(-1, 1, (15, 2)), rng.uniform(0.1, 1.5, 15)]
    m = circle_iou(a, b)
    assert m.shape == (20, 15)
    np.testing.assert_array_equal(m, circle_iou(b, a).T)
    assert ((m >= 0) & (m <= 1)).all()
    np.testing.assert_array_equal(m[3], paired_circle_iou(a[3], b))
    xs = np.linspace(-3, 3, 1201)
    gx, gy = np.meshgrid(xs, xs)
    for i, j in [(0, 0), (1, 2), (4, 7), (9, 9), (12, 3)]:
        ina = (gx - a[i, 0]) ** 2 + (gy - a[i, 1]) ** 2 <= a[i, 2] ** 2
        inb = (gx - b[j, 0]) ** 2 + (gy - b[j, 1]) ** 2 <= b[j, 2] ** 2
        assert m[i, j] == pytest.approx((ina & inb).sum() / (ina | inb).sum(), abs=5e-3)
    assert circle_iou(np.zeros((0, 3)), b).shape == (0, 15)


def test_paired_box_iou_is_box_iou():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 50, (30, 2))
    boxes = np.c_[xy, xy + rng.uniform(0, 20, (30, 2))]
    np.testing.assert_array_equal(paired_box_iou(boxes[:, None], boxes[None]), box_iou(boxes, boxes))


# ---- average precision -------------------------------------------------------------------------

def test_average_precision_hand_computed_101_points():
    # ranking TP FP TP FP TP with 4 truths: recall .25 .25 .5 .5 .75; precision made monotone from
    # the right 1, 2/3, 2/3, .6, .6. Recall points 0..0.25 (26) read 1, 0.26..0.5 (25) read 2/3,
    # 0.51..0.75 (25) read 0.6, 0.76..1 (25) read 0.
    expected = (26 * 1 + 25 * 2 / 3 + 25 * 0.6) / 101
    scores = np.array([0.6, 0.9, 0.5, 0.7, 0.8])      # shuffled: average_precision sorts
    flags = np.array([0, 1, 1, 1, 0])
    assert average_precision(scores, flags, 4) == pytest.approx(expected, abs=1e-12)
    # a second row (another threshold): FP TP TP TP TP -> monotone precision 0.8 at every point
    both = average_precision(scores, np.stack([flags, [1, 0, 1, 1, 1]]), 4)
    assert both.shape == (2,)
    np.testing.assert_allclose(both, [expected, 0.8], atol=1e-12)
    assert average_precision(scores, np.ones(5), 5) == pytest.approx(1.0, abs=1e-12)
    assert average_precision(scores, np.ones(5), 10) == pytest.approx(51 / 101, abs=1e-12)
    assert average_precision(scores, np.zeros(5), 4) == 0.0
    assert average_precision(np.zeros(0), np.zeros(0), 3) == 0.0
    assert math.isnan(average_precision(scores, flags, 0))


def test_average_precision_ties_keep_input_order():
    # equal scores: the earlier detection ranks first (pycocotools' mergesort)
    assert average_precision([0.5, 0.5], [1, 0], 1) == pytest.approx(1.0, abs=1e-12)
    assert average_precision([0.5, 0.5], [0, 1], 1) == pytest.approx(0.5, abs=1e-12)


def test_precision_recall_curve():
    p, r, t = precision_recall_curve([0.9, 0.2, 0.8, 0.8, 0.1], [1, 0, 0, 1, 1])
    np.testing.assert_allclose(t, [0.9, 0.8, 0.2, 0.1])
    np.testing.assert_allclose(p, [1, 2 / 3, 2 / 4, 3 / 5])
    np.testing.assert_allclose(r, [1 / 3, 2 / 3, 2 / 3, 1])


# ---- coco_ap: one code path for boxes and circles ----------------------------------------------

def test_coco_ap_greedy_matching_per_image_and_threshold():
    truths = [np.array([[0, 0, 10, 10], [20, 0, 30, 10]]), np.zeros((0, 4)), np.array([[0, 0, 10, 10]])]
    dets = [
        # two duplicates of the first truth: the better-scored one takes it, the other is an FP
        (np.array([[0, 0, 10, 10], [0, 0, 10, 9], [20, 0, 30, 8]]), np.array([0.8, 0.9, 0.7])),
        (np.array([[0, 0, 10, 10]]), np.array([0.95])),   # no truth here: FP
        (np.zeros((0, 4)), np.zeros(0)),                 # truth never found
    ]
    scores, tp, ignored, n_gt = match_detections(dets, truths, box_iou, [0.5, 0.85])
    assert n_gt == 3 and not ignored.any()
    np.testing.assert_array_equal(scores, [0.9, 0.8, 0.7, 0.95])   # image by image, by score
    np.testing.assert_array_equal(tp, [[1, 0, 1, 0], [1, 0, 0, 0]])
    ap = coco_ap(dets, truths, box_iou, [0.5, 0.85])
    # t=.5: ranking FP TP FP TP, 3 truths -> precision .5,.5,.5(.33 lifted),.5 at recall 1/3, 2/3
    np.testing.assert_allclose(ap, [(34 * 0.5 + 33 * 0.5) / 101, 34 * 0.5 / 101], atol=1e-12)
    # max_dets=1 keeps only the best detection per image
    s1, tp1, _, _ = match_detections(dets, truths, box_iou, [0.5], max_dets=1)
    np.testing.assert_array_equal(s1, [0.9, 0.95])
    np.testing.assert_array_equal(tp1, [[1, 0]])


def test_coco_ap_matches_the_best_iou_not_the_first():
    truths = [np.array([[0, 0, 10, 10], [1, 0, 11, 10]])]
    dets = [(np.array([[1, 0, 11, 10], [0, 0, 10, 10]]), np.array([0.9, 0.8]))]
    # the first detection takes its exact twin (IoU 1), leaving the other truth for the second
    np.testing.assert_array_equal(match_detections(dets, truths, box_iou, [0.9])[1], [[1, 1]])


def _random_frames(rng, n_images, dim):
    dets, truths = [], []
    for i in range(n_images):
        g = int(rng.integers(0, 6)) if i % 4 else 0             # every 4th image: no truth
        if dim == 4:
            xy = rng.uniform(0, 200, (g, 2))
            gt = np.c_[xy, xy + rng.uniform(5, 60, (g, 2))]
        else:
            gt = np.c_[rng.uniform(0, 200, (g, 2)), rng.uniform(3, 30, g)]
        n_near = int(rng.integers(0, g + 2)) if i % 5 != 1 else 0   # every 5th image: no detection
        n_far = int(rng.integers(0, 4)) if i % 5 != 1 else 0
        near = gt[rng.integers(0, g, n_near)] + rng.normal(0, 2.0, (n_near, dim)) if g else np.zeros((0, dim))
        if dim == 4:
            xy = rng.uniform(0, 200, (n_far, 2))
            far = np.c_[xy, xy + rng.uniform(5, 60, (n_far, 2))]
            d = np.r_[near, far]
            d[:, 2:] = np.maximum(d[:, 2:], d[:, :2] + 0.5)
        else:
            d = np.r_[near, np.c_[rng.uniform(0, 200, (n_far, 2)), rng.uniform(3, 30, n_far)]]
            d[:, 2] = np.abs(d[:, 2])
        s = rng.uniform(0, 1, len(d))
        if len(s) > 2:
            s[1] = s[0]                                          # a tie
        dets.append((d, s))
        truths.append(gt)
    return dets, truths


@pytest.mark.parametrize("dim,iou_fn", [(4, box_iou), (3, circle_iou)])
def test_coco_ap_vectorised_path_equals_per_image_fallback_and_small_chunks(dim, iou_fn, monkeypatch):
    rng = np.random.default_rng(7)
    dets, truths = _random_frames(rng, 40, dim)
    thr = np.linspace(0.5, 0.95, 10)
    fast = match_detections(dets, truths, iou_fn, thr)
    slow = match_detections(dets, truths, lambda a, b: iou_fn(a, b), thr)
    monkeypatch.setattr(metrics, "_CHUNK_ELEMENTS", 50)
    chunked = match_detections(dets, truths, iou_fn, thr)
    for other in (slow, chunked):
        np.testing.assert_array_equal(fast[0], other[0])
        np.testing.assert_array_equal(fast[1], other[1])
        assert fast[3] == other[3]
    assert 0 < fast[1].sum() < fast[1].size


def _pycocotools_precision(dets, truths, max_dets, area_range=(0, 1e10)):
    """pycocotools' eval['precision'][T, R, 0, 0, M] for xyxy boxes, one category, one area range."""
    coco_mod = pytest.importorskip("pycocotools.coco")
    cocoeval_mod = pytest.importorskip("pycocotools.cocoeval")
    images, anns, results = [], [], []
    for i, ((d, s), g) in enumerate(zip(dets, truths)):
        images.append({"id": i + 1, "width": 300, "height": 300})
        for box in g:
            w, h = box[2] - box[0], box[3] - box[1]
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": 1, "iscrowd": 0,
                         "bbox": [float(box[0]), float(box[1]), float(w), float(h)], "area": float(w * h)})
        for box, score in zip(d, s):
            results.append({"image_id": i + 1, "category_id": 1, "score": float(score),
                            "bbox": [float(box[0]), float(box[1]), float(box[2] - box[0]), float(box[3] - box[1])]})
    with contextlib.redirect_stdout(io.StringIO()):
        gt = coco_mod.COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "ball"}]}
        gt.createIndex()
        dt = gt.loadRes(results)
        ev = cocoeval_mod.COCOeval(gt, dt, iouType="bbox")
        ev.params.maxDets = list(max_dets)
        ev.params.areaRng = [list(area_range)]
        ev.params.areaRngLbl = ["all"]  # summarize() reads the label "all"
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.eval["precision"][:, :, 0, 0, :], ev.params.iouThrs, ev.stats


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_box_coco_ap_agrees_with_pycocotools(seed):
    pytest.importorskip("pycocotools")
    rng = np.random.default_rng(seed)
    dets, truths = _random_frames(rng, 12 + 6 * seed, 4)
    assert any(len(d) for d, _ in dets) and any(len(g) for g in truths)
    # integer-valued boxes in some seeds, so equal IoUs and ties are exercised too
    if seed % 2:
        dets = [(np.round(d), s) for d, s in dets]
        truths = [np.round(g) for g in truths]
        dets = [(np.where(d[:, 2:3] > d[:, 0:1], d, d + [0, 0, 1, 0]), s) for d, s in dets]
        dets = [(np.where(d[:, 3:4] > d[:, 1:2], d, d + [0, 0, 0, 1]), s) for d, s in dets]
    # summarize()'s stats[0] reads maxDets == 100; no image here has more than 100 detections, so
    # 100 means "all" (max_dets=None below).
    max_dets = (1, 3, 100)
    assert max(len(s) for _, s in dets) < 100
    precision, iou_thrs, stats = _pycocotools_precision(dets, truths, max_dets)
    worst = 0.0
    for m, md in enumerate(max_dets):
        ours = coco_ap(dets, truths, box_iou, iou_thrs, max_dets=md)
        theirs = precision[:, :, m].mean(axis=1)
        worst = max(worst, np.abs(ours - theirs).max())
    ours_all = coco_ap(dets, truths, box_iou, iou_thrs)
    assert abs(ours_all.mean() - stats[0]) <= 1e-6          # AP@[.5:.95]
    assert abs(ours_all[0] - stats[1]) <= 1e-6              # AP@.5
    assert abs(ours_all[5] - stats[2]) <= 1e-6              # AP@.75
    # the paper's thresholds 0.70:0.05:0.95, as we define them, against COCO's rows 4..9
    ours_paper = coco_ap(dets, truths, box_iou, MAP_THRESHOLDS)
    theirs_paper = precision[4:, :, -1].mean(axis=1)
    worst = max(worst, np.abs(ours_paper - theirs_paper).max(), abs(ours_paper.mean() - theirs_paper.mean()))
    print(f"max |ours - pycocotools| = {worst:.3g}")
    assert worst <= 1e-6, worst
    assert 0 < stats[0] < 1


# ---- patch metrics (Tables 1 and 2) ------------------------------------------------------------

def _patches():
    nan3 = [np.nan] * 3
    prob = np.array([0.9, 0.8, 0.7, 0.4, 0.3, 0.1])
    label = np.array([1, 0, 1, 1, 1, 0])
    true = np.array([[0.5, 0.5, 0.2], nan3, [0.5, 0.5, 0.2], [0.4, 0.6, 0.3], [0.2, 0.2, 0.1], nan3])
    pred = np.array([[0.5, 0.5, 0.2],    # identical: IoU 1
                     [0.3, 0.3, 0.1],    # no ball here
                     [0.5, 0.5, 0.1],    # concentric half radius: IoU 0.25
                     [0.4, 0.6, 0.27],   # concentric 0.9 radius: IoU 0.81
                     [0.8, 0.8, 0.1],    # disjoint: IoU 0
                     [0.5, 0.5, 0.2]])
    return prob, pred, label, true


def test_summarize_patch_metrics_hand_computed():
    out = summarize(*_patches())
    # at 0.5: TP patches 0, 2; FP 1; FN 3, 4; TN 5
    assert out["accuracy"] == pytest.approx(3 / 6)
    assert out["precision"] == pytest.approx(2 / 3)
    assert out["recall"] == pytest.approx(2 / 4)
    assert out["f1"] == pytest.approx(4 / 7)
    assert out["iou"] == pytest.approx((1 + 0.25 + 0.81 + 0) / 4, abs=1e-12)
    # ranking by score: TP(IoU 1) FP(no ball) [IoU .25] [IoU .81] [IoU 0] FP, 4 truths.
    # t <= .80: TP FP FP TP FP FP -> monotone precision 1, .5, .5, .5, ...: 26 points at 1, 25 at .5
    # t >= .85: only the first is a TP -> 26 points at 1
    low, high = (26 + 25 * 0.5) / 101, 26 / 101
    assert out["ap50"] == pytest.approx(low, abs=1e-12)
    for key, value in zip(["ap70", "ap75", "ap80", "ap85", "ap90", "ap95"], [low] * 3 + [high] * 3):
        assert out[key] == pytest.approx(value, abs=1e-12), key
    assert out["map_70_95"] == pytest.approx((3 * low + 3 * high) / 6, abs=1e-12)
    assert out["n"] == 6 and out["n_ball"] == 4


def test_patch_ap_each_patch_is_its_own_image():
    prob, pred, label, true = _patches()
    # patch 1's circle is perfect for patch 0's ball, but patch 1 may not match it
    pred2 = pred.copy()
    pred2[0] = [0.9, 0.9, 0.05]
    pred2[1] = true[0]
    ap = patch_ap(prob, pred2, label, true, [0.5])
    # ranking FP FP FP TP(IoU .81) FP FP with 4 truths: precision 1/4 at recall 1/4 -> 26 points
    assert ap[0] == pytest.approx(26 * 0.25 / 101, abs=1e-12)


def test_patch_metrics_edge_cases():
    prob, pred, label, true = _patches()
    none = summarize(prob, pred, np.zeros(6), np.full((6, 3), np.nan))
    assert none["precision"] == 0.0 and none["recall"] == 0.0 and none["f1"] == 0.0
    assert math.isnan(none["iou"]) and math.isnan(none["ap50"]) and math.isnan(none["map_70_95"])
    with pytest.raises(ValueError, match="true circle"):
        summarize(prob, pred, np.ones(6), true)
    with pytest.raises(ValueError, match="lengths"):
        summarize(prob[:5], pred, label, true)
    c = classification_metrics([0.5, 0.49], [1, 1])   # the threshold itself counts as positive
    assert (c["tp"], c["fn"]) == (1, 1)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("area_range", [(0, 32 ** 2), (32 ** 2, 48 ** 2), (48 ** 2, 1e10)])
def test_box_coco_ap_in_an_area_range_agrees_with_pycocotools(seed, area_range):
    """Ground truths outside the range are ignored, detections that take them too, and unmatched
    detections outside the range: COCO's small / medium / large."""
    pytest.importorskip("pycocotools")
    rng = np.random.default_rng(100 + seed)
    dets, truths = _random_frames(rng, 30, 4)
    area = lambda b: (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])  # noqa: E731
    outside = lambda b: (area(b) < area_range[0]) | (area(b) > area_range[1])  # noqa: E731
    truths_ignored = [outside(g) for g in truths]
    detections_outside = [outside(d) for d, _ in dets]
    assert sum(f.sum() for f in truths_ignored) and sum((~f).sum() for f in truths_ignored)
    precision, iou_thrs, _ = _pycocotools_precision(dets, truths, (1, 10, 100), area_range)
    ours = coco_ap(dets, truths, box_iou, iou_thrs, truths_ignored=truths_ignored,
                   detections_outside=detections_outside)
    np.testing.assert_allclose(ours, precision[:, :, -1].mean(axis=1), atol=1e-6)
    assert np.abs(ours - coco_ap(dets, truths, box_iou, iou_thrs)).max() > 0.01  # the range matters


def test_a_detection_takes_an_ignored_truth_only_when_nothing_else_is_left():
    truths = [np.array([[0, 0, 10, 10], [0, 0, 10, 9]])]            # the second is outside the range
    dets = [(np.array([[0, 0, 10, 9], [0, 0, 10, 9.5], [50, 50, 60, 60]]), np.array([0.9, 0.8, 0.7]))]
    _, tp, ignored, n_gt = match_detections(dets, truths, box_iou, [0.5], truths_ignored=[[False, True]],
                                            detections_outside=[[False, False, True]])
    assert n_gt == 1
    # the first prefers the kept truth despite its exact twin; the second then takes the ignored
    # one and is ignored; the third matches nothing and lies outside the range: ignored too
    np.testing.assert_array_equal(tp, [[1, 0, 0]])
    np.testing.assert_array_equal(ignored, [[0, 1, 1]])
    assert coco_ap(dets, truths, box_iou, [0.5], truths_ignored=[[False, True]],
                   detections_outside=[[False, False, True]])[0] == pytest.approx(1.0)
    # every truth outside the range: nothing to find, AP undefined, the detections that took them ignored
    _, tp, ignored, n_gt = match_detections(dets, truths, box_iou, [0.5], truths_ignored=[[True, True]])
    assert n_gt == 0 and not tp.any() and ignored.sum() == 2
    assert np.isnan(coco_ap(dets, truths, box_iou, [0.5], truths_ignored=[[True, True]])[0])
    with pytest.raises(ValueError, match="truths_ignored: image 0 has 1 flags for 2 entries"):
        match_detections(dets, truths, box_iou, [0.5], truths_ignored=[[False]])
