"""Classical pseudo-labeller: field-colour segmentation plus ball / robot blob search.

Needs no weights, so the demo pipeline runs anywhere. The algorithm, per frame:

1. Downscale to about 160 px wide; per pixel compute brightness ``I = R + G + B`` and the
   brightness-free chromaticity ``(r, g) = (R, G) / I``.
2. Field colour: the mode of a 2-D chromaticity histogram over greenish, not-too-dark pixels
   (so a colour cast or a dark scene moves the cluster, not fixed thresholds), with a tolerance
   from the cluster's own spread. Field mask = near that chroma, not much darker than the
   field's median brightness (black ball patches fall out, hard green shadows stay in) and not
   much brighter (under a camera's green cast white lines and balls share the grass's chroma,
   never its brightness).
3. Field region: filled convex hull of the large field components, reaching
   ``region_margin`` work pixels past it (a ball at the field's edge occludes the boundary the
   hull is built from); everything non-field inside it is an object candidate.
4. Balls: distance transform of the non-field mask; its local maxima next to dark pixels are
   circle candidates (a ball sitting on a thinner line still peaks at its centre). Each one is
   refined at full resolution in a ROI of ``refine_reach`` candidate radii (inscribed circle
   of the non-field blob; the refined circle may outgrow the candidate, found at a quarter of
   the resolution, and the ring that scores its isolation must lie inside the ROI) and
   scored by black-and-white contrast, dark-patch share, low chroma, fill of the circle and
   how little of the surrounding ring is non-field (roundness / isolation). Version 2 drops
   circles under ``min_scored_radius``, discs not clearly brighter than the field, and discs
   whose dark patches touch only the rim (robot joints, shadows) rather than lying inside.
5. Robots: large connected components of low-chroma non-field pixels (lines opened away) whose
   foot lies in the field region, scored by size and aspect ratio.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.labelers.base import Detection


@dataclass
class ClassicalConfig:
    min_ball_radius: float = 3.0
    max_ball_radius: float = 100.0  # a ball at a NAO's feet in the lower camera: r up to ~90 px at 640x480
    score_threshold: float = 0.65  # from a sweep on real and demo frames (docs/experiments.md)
    min_scored_radius: float = 6.0  # refined circles smaller than this (px) are too ambiguous to score
    min_ball_brightness: float = 1.6  # the ball's white (p92 of the disc) relative to the field median
    min_inner_dark: float = 0.05  # dark-patch share of the inner 0.6 r disc (patches enclosed, not on the rim)
    max_balls: int = 3  # per frame
    work_width: int = 160  # width of the downscaled segmentation image
    field_dark_ratio: float = 0.55  # field pixels are at least this bright relative to the field median
    field_bright_ratio: float = 1.4  # ... and at most this bright
    ball_dark_ratio: float = 1.0  # non-field pixels darker than this (x field median) are ball-patch evidence
    chroma_tol_min: float = 0.025  # bounds of the chroma tolerance around the field cluster
    chroma_tol_max: float = 0.07
    max_candidates: int = 25  # ball candidates refined at full resolution per frame
    refine_reach: float = 3.0  # half-side of the region a candidate is refined in, in candidate radii
    region_margin: int = 2  # work pixels the field region reaches past the hull of the field
    robot_min_height: float = 0.12  # of the image height
    robot_score_threshold: float = 0.35
    max_robots: int = 6
    nms_iou: float = 0.3


def _chroma(img: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    f = img.astype(np.float32)
    s = f.sum(axis=2) + 1.0
    return s, f[..., 0] / s, f[..., 1] / s


class _Field:
    """The frame's field-colour model (chroma centre, tolerance, brightness)."""

    def __init__(self, r0: float, g0: float, tol: float, bright: float, ok: bool):
        self.r0, self.g0, self.tol, self.bright, self.ok = r0, g0, tol, bright, ok

    def mask(self, s: np.ndarray, r: np.ndarray, g: np.ndarray, cfg: ClassicalConfig) -> np.ndarray:
        d2 = (r - self.r0) ** 2 + (g - self.g0) ** 2
        return ((d2 < self.tol**2) & (s > cfg.field_dark_ratio * self.bright)
                & (s < cfg.field_bright_ratio * self.bright))


def _fit_field(s: np.ndarray, r: np.ndarray, g: np.ndarray, cfg: ClassicalConfig) -> _Field:
    med = float(np.median(s))
    sel = (s > 0.3 * med) & (g > r) & (g > 1.0 - r - g)  # greenish and not dark
    if sel.sum() < 0.05 * s.size:
        return _Field(0.0, 0.0, 0.0, med, False)
    rs, gs = r[sel], g[sel]
    bins = 50
    hist, re, ge = np.histogram2d(rs, gs, bins=bins, range=[[0.0, 0.6], [0.25, 1.0]])
    hist = cv2.GaussianBlur(hist.astype(np.float32), (5, 5), 1.0)
    i, j = np.unravel_index(int(np.argmax(hist)), hist.shape)
    r0, g0 = (re[i] + re[i + 1]) / 2, (ge[j] + ge[j + 1]) / 2
    d = np.sqrt((rs - r0) ** 2 + (gs - g0) ** 2)
    near = d < cfg.chroma_tol_max
    if near.sum() < 10:
        return _Field(r0, g0, 0.0, med, False)
    r0, g0 = float(np.median(rs[near])), float(np.median(gs[near]))
    d = np.sqrt((rs[near] - r0) ** 2 + (gs[near] - g0) ** 2)
    tol = float(np.clip(3.0 * np.percentile(d, 75), cfg.chroma_tol_min, cfg.chroma_tol_max))
    bright = float(np.median(s[sel][near]))
    return _Field(r0, g0, tol, bright, True)


@dataclass
class Segmentation:
    """A frame's field segmentation at the work resolution (about ``work_width`` px wide):
    brightness ``s`` and chroma ``r``, ``g``, the field model, the field region (hull of the
    large field components), the non-field pixels inside it and the dark ones among them;
    ``sx``, ``sy`` map work pixels to frame pixels."""

    s: np.ndarray
    r: np.ndarray
    g: np.ndarray
    field: _Field
    region: np.ndarray
    nonfield: np.ndarray
    dark: np.ndarray
    sx: float
    sy: float


def segment(rgb: np.ndarray, cfg: ClassicalConfig) -> Segmentation | None:
    """Steps 1-3 of the module docstring; None when the frame shows no field."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 8 or rgb.shape[1] < 8:
        return None
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    H, W = rgb.shape[:2]
    scale = max(1.0, W / cfg.work_width)
    w, h = max(8, int(round(W / scale))), max(8, int(round(H / scale)))
    small = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    s, r, g = _chroma(small)
    field = _fit_field(s, r, g, cfg)
    if not field.ok:
        return None
    fmask = field.mask(s, r, g, cfg).astype(np.uint8)
    fclean = cv2.morphologyEx(fmask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(fclean, connectivity=4)
    big = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= 0.02 * w * h]
    if not big:
        return None
    pts = np.column_stack(np.nonzero(np.isin(lab, big)))[:, ::-1].astype(np.int32)
    region = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(region, cv2.convexHull(pts), 1)
    region = cv2.dilate(region, np.ones((2 * cfg.region_margin + 1,) * 2, np.uint8))
    nonfield = ((1 - fmask) & region).astype(np.uint8)
    dark = ((s < cfg.ball_dark_ratio * field.bright) & (nonfield > 0)).astype(np.uint8)
    return Segmentation(s, r, g, field, region, nonfield, dark, W / w, H / h)


def ball_candidates(seg: Segmentation, cfg: ClassicalConfig, limit: int) -> list[tuple[float, float, float]]:
    """Circle candidates (cx, cy, r in frame pixels), largest first: local maxima of the
    non-field distance transform (inscribed circles, so a ball on a thinner line still peaks at
    its centre) with dark pixels within their radius (the ball's patches); a candidate whose
    centre lies inside a larger one's 0.7 r is dropped."""
    sx, sy = seg.sx, seg.sy
    sc = (sx + sy) / 2
    dt = cv2.distanceTransform(seg.nonfield, cv2.DIST_L2, 3)
    peak = (dt >= cv2.dilate(dt, np.ones((3, 3), np.uint8))) & (dt >= max(0.8, 0.6 * cfg.min_ball_radius / sc))
    ys, xs = np.nonzero(peak)
    vals = dt[ys, xs]
    cands: list[tuple[float, float, float]] = []
    for k in np.argsort(-vals, kind="stable"):
        cx, cy, rr = (xs[k] + 0.5) * sx, (ys[k] + 0.5) * sy, float(vals[k]) * sc
        if rr > cfg.max_ball_radius * 1.3:
            continue
        rs = int(math.ceil(vals[k])) + 1
        if not seg.dark[max(0, ys[k] - rs) : ys[k] + rs + 1, max(0, xs[k] - rs) : xs[k] + rs + 1].any():
            continue
        if any((cx - a) ** 2 + (cy - b) ** 2 < (0.7 * max(rr, c)) ** 2 for a, b, c in cands):
            continue
        cands.append((cx, cy, rr))
        if len(cands) >= limit:
            break
    return cands


def _iou(a: Detection, b: Detection) -> float:
    ix = max(0.0, min(a.x2, b.x2) - max(a.x1, b.x1))
    iy = max(0.0, min(a.y2, b.y2) - max(a.y1, b.y1))
    inter = ix * iy
    union = (a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - inter
    return inter / union if union > 0 else 0.0


def _nms(dets: list[Detection], thr: float, keep: int) -> list[Detection]:
    out: list[Detection] = []
    for d in sorted(dets, key=lambda d: -d.score):
        if all(_iou(d, o) < thr for o in out):
            out.append(d)
            if len(out) >= keep:
                break
    return out


def _ramp(x: float, lo: float, hi: float) -> float:
    return float(np.clip((x - lo) / (hi - lo), 0.0, 1.0))


class ClassicalLabeller:
    name = "classical"
    version = "4"

    def __init__(self, config: ClassicalConfig | None = None):
        self.config = config or ClassicalConfig()

    def label(self, frames: Sequence[tuple[dict, np.ndarray]]) -> list[list[Detection]]:
        return [self.detect(rgb) for _, rgb in frames]

    # ------------------------------------------------------------------ per frame
    def detect(self, rgb: np.ndarray) -> list[Detection]:
        seg = segment(rgb, self.config)
        if seg is None:
            return []
        dets = self._balls(np.ascontiguousarray(rgb, dtype=np.uint8), seg)
        dets += self._robots(seg.s, seg.r, seg.g, seg.nonfield, seg.field, seg.region, (seg.sx, seg.sy),
                             (rgb.shape[1], rgb.shape[0]))
        return dets

    # ------------------------------------------------------------------ balls
    def _balls(self, rgb, seg: Segmentation) -> list[Detection]:
        cfg = self.config
        out = []
        for cx, cy, rr in ball_candidates(seg, cfg, cfg.max_candidates):
            d = self.ball_evidence(rgb, cx, cy, max(rr, cfg.min_ball_radius), seg.field)
            if d is not None and d.score > 0 and d.score >= cfg.score_threshold:
                out.append(d)
        kept: list[Detection] = []
        for d in _nms(out, cfg.nms_iou, len(out)):
            if all((d.cx - o.cx) ** 2 + (d.cy - o.cy) ** 2 > o.r**2 for o in kept):
                kept.append(d)
        return kept[: cfg.max_balls]

    def ball_evidence(self, rgb, cx, cy, rr, field: _Field) -> Detection | None:
        """The candidate's circle refined at full resolution and scored (0..1); score 0 when a
        hard rule rejects it (too small, not bright, dark patches only on the rim). None when
        there is nothing to refine (no object pixels near the centre, radius out of range)."""
        cfg = self.config
        H, W = rgb.shape[:2]
        pad = cfg.refine_reach * rr + 3
        x0, y0 = max(0, int(cx - pad)), max(0, int(cy - pad))
        x1, y1 = min(W, int(math.ceil(cx + pad))), min(H, int(math.ceil(cy + pad)))
        roi = rgb[y0:y1, x0:x1]
        if roi.shape[0] < 3 or roi.shape[1] < 3:
            return None
        s, r, g = _chroma(roi)
        fm = field.mask(s, r, g, cfg).astype(np.uint8)
        fm = cv2.medianBlur(fm * 255, 3) // 255
        nf = (1 - fm).astype(np.uint8)
        nf[0, :] = nf[-1, :] = 0
        nf[:, 0] = nf[:, -1] = 0
        # keep image-border rows as object when the ROI is cut by the image border
        if y0 == 0:
            nf[0, :] = 1 - fm[0, :]
        if x0 == 0:
            nf[:, 0] = 1 - fm[:, 0]
        dt = cv2.distanceTransform(nf, cv2.DIST_L2, 3)
        # refine: the strongest inscribed circle near the initial centre
        yy, xx = np.mgrid[0 : roi.shape[0], 0 : roi.shape[1]].astype(np.float32)
        lx, ly = cx - x0 - 0.5, cy - y0 - 0.5
        near = ((xx - lx) ** 2 + (yy - ly) ** 2) <= (0.6 * rr + 1.5) ** 2
        if not near.any():
            return None
        masked = np.where(near, dt, 0)
        k = int(np.argmax(masked))
        py, px = divmod(k, roi.shape[1])
        r_ref = float(masked[py, px]) + 0.5
        if r_ref < cfg.min_ball_radius or r_ref > cfg.max_ball_radius:
            return None
        ccx, ccy = px + 0.5, py + 0.5
        d2 = (xx + 0.5 - ccx) ** 2 + (yy + 0.5 - ccy) ** 2
        inside = d2 <= (0.85 * r_ref) ** 2
        ring = (d2 >= (1.2 * r_ref) ** 2) & (d2 <= (1.6 * r_ref) ** 2)
        ni = int(inside.sum())
        if ni < 5:
            return None
        si = s[inside]
        p10, p90 = np.percentile(si, [8, 92])
        contrast = (p90 - p10) / (p90 + 1.0)
        dark_frac = float((si < 0.5 * p90).mean())
        bright = p90 / max(field.bright, 1.0)
        # low chroma: spread of inside chroma around the inside mean, and distance from field
        ri, gi = r[inside], g[inside]
        bright_px = si > 0.7 * p90
        if bright_px.sum() >= 2:
            wr, wg = float(ri[bright_px].mean()), float(gi[bright_px].mean())
        else:
            wr, wg = float(ri.mean()), float(gi.mean())
        white_dist = math.hypot(wr - field.r0, wg - field.g0)
        fill = float(nf[inside].mean())
        ring_nf = float(nf[ring].mean()) if ring.any() else 0.0
        score = (
            _ramp(contrast, 0.25, 0.6)
            * (0.3 + 0.7 * (1.0 - abs(dark_frac - 0.3) / 0.3 if 0.0 < dark_frac < 0.6 else 0.0))
            * _ramp(fill, 0.6, 0.95)
            * (1.0 - 0.7 * _ramp(ring_nf, 0.25, 0.7))
            * _ramp(bright, 0.9, 1.5)
            * _ramp(white_dist, 0.5 * field.tol, 1.5 * field.tol)
        )
        # monotone remap (sqrt, then ^0.737) so the best operating point sits at the 0.6 threshold
        score = float(np.clip(score, 0.0, 1.0)) ** 0.3685
        # pentagon pattern: dark patches must also lie inside the disc, not only on its rim
        # (robot joints, shadows and line crossings are dark at one side of a white blob)
        inner = d2 <= (0.6 * r_ref) ** 2
        if (r_ref < cfg.min_scored_radius or bright < cfg.min_ball_brightness
                or float((s[inner] < 0.5 * p90).mean()) < cfg.min_inner_dark):
            score = 0.0
        gcx, gcy = x0 + ccx, y0 + ccy
        bx1, by1 = max(0.0, gcx - r_ref), max(0.0, gcy - r_ref)
        bx2, by2 = min(float(W), gcx + r_ref), min(float(H), gcy + r_ref)
        if bx2 - bx1 < 1 or by2 - by1 < 1:
            return None
        return Detection("ball", bx1, by1, bx2, by2, score, gcx, gcy, r_ref)

    # ------------------------------------------------------------------ robots
    def _robots(self, s, r, g, nonfield, field: _Field, region, sxy, size) -> list[Detection]:
        cfg = self.config
        sx, sy = sxy
        W, H = size
        h, w = s.shape
        # white / grey: brighter than the field, chroma far from the field cluster
        whiteish = (s > 1.1 * field.bright) & (((r - field.r0) ** 2 + (g - field.g0) ** 2) > field.tol**2)
        obj = (whiteish | (nonfield > 0)).astype(np.uint8)
        obj &= (1 - (field.mask(s, r, g, cfg))).astype(np.uint8)
        obj = cv2.morphologyEx(obj, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))  # drop thin lines
        obj = cv2.morphologyEx(obj, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
        n, lab, stats, _ = cv2.connectedComponentsWithStats(obj, connectivity=8)
        out = []
        for k in range(1, n):
            x, y, bw, bh, area = stats[k]
            if bh < cfg.robot_min_height * h or bw < 3:
                continue
            foot_y = min(h - 1, y + bh - 1)
            foot = region[foot_y, x : x + bw]
            if foot.mean() < 0.5:
                continue
            if y <= 0 and bw > 0.6 * w:
                continue  # wall / background band
            aspect = bh / max(bw, 1)
            fill = area / float(bw * bh)
            score = (
                _ramp(aspect, 0.6, 1.3)
                * (1.0 - _ramp(aspect, 4.0, 6.0))
                * _ramp(fill, 0.25, 0.5)
                * _ramp(bh / h, cfg.robot_min_height, 0.3)
            )
            score = float(np.clip(score, 0.0, 1.0)) ** 0.5
            if score < cfg.robot_score_threshold:
                continue
            out.append(Detection("robot", x * sx, y * sy, min(W, (x + bw) * sx), min(H, (y + bh) * sy), score))
        return _nms(out, 0.5, cfg.max_robots)
