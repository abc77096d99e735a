"""The simulated SPL renderer: interface, determinism, environments, truth and video coherence.

One long sequence is rendered once per module (``long_run``) and checked from several angles,
so the whole file stays fast.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.simulate.render import ENVIRONMENTS, SimFrame, SimObject, simulate_sequence

LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def frames(seed: int, environment: str, n: int, **kw) -> list[tuple[SimFrame, SimFrame]]:
    return list(simulate_sequence(seed, environment, n, **kw))


def luma(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) @ LUMA


class LongRun:
    """What the checks need from one 240-step indoor sequence (frames are not all kept); the
    seed is one whose game has far and close, cut and occluded balls and empty views."""

    def __init__(self, seed: int = 39, n: int = 240):
        self.sizes = {"upper": (640, 480), "lower": (320, 240)}
        self.objects: list[tuple[str, SimObject]] = []
        self.upper_radii: list[float] = []
        self.ball_looks: list[tuple[float, float, float, float]] = []  # r, sat in, sat ring, luma spread in
        self.thumbs: list[np.ndarray] = []
        self.frames_without_ball = 0
        for upper, lower in simulate_sequence(seed, "indoor", n):
            for frame in (upper, lower):
                self.objects += [(frame.camera, o) for o in frame.objects]
            balls = [o for o in upper.objects if o.cls == "ball"]
            self.frames_without_ball += not balls
            self.upper_radii += [b.r for b in balls]
            for b in balls:
                if not b.cut_by_border and not b.occluded and b.r >= 10:  # pattern resolved
                    self.ball_looks.append(self._look(upper.rgb, b))
            # Content change, not sensor noise: compare 8x8-averaged grey images.
            self.thumbs.append(cv2.resize(luma(upper.rgb), (80, 60), interpolation=cv2.INTER_AREA))

    @staticmethod
    def _look(rgb: np.ndarray, ball: SimObject) -> tuple[float, float, float, float]:
        h, w = rgb.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w]
        d = np.hypot(xx + 0.5 - ball.cx, yy + 0.5 - ball.cy)
        inside, ring = d < 0.75 * ball.r, (d > 1.3 * ball.r) & (d < 2.0 * ball.r)
        sat = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)[..., 1].astype(np.float32)
        y = luma(rgb)[inside]
        spread = float(np.percentile(y, 95) - np.percentile(y, 5))
        return ball.r, float(np.median(sat[inside])), float(np.median(sat[ring])), spread


@pytest.fixture(scope="module")
def long_run() -> LongRun:
    return LongRun()


# ---------------------------------------------------------------------------- interface


def test_environments_are_the_documented_four():
    assert ENVIRONMENTS == ("indoor", "outdoor_sun", "dusk", "white_balance")


def test_unknown_environment_raises_value_error():
    with pytest.raises(ValueError, match="unknown environment 'moon'"):
        list(simulate_sequence(0, "moon", 1))


def test_shapes_dtypes_cameras_and_timestamps():
    seq = frames(3, "indoor", 4)
    assert len(seq) == 4
    stamps = []
    for index, (upper, lower) in enumerate(seq):
        assert (upper.camera, lower.camera) == ("upper", "lower")
        assert upper.index == lower.index == index
        assert upper.rgb.shape == (480, 640, 3) and lower.rgb.shape == (240, 320, 3)
        assert upper.rgb.dtype == lower.rgb.dtype == np.uint8
        assert upper.timestamp_ms == lower.timestamp_ms
        stamps.append(upper.timestamp_ms)
    assert stamps[0] >= 10_000
    assert set(np.diff(stamps)) <= {33, 34}  # 30 Hz, rounded to whole milliseconds
    small = frames(3, "indoor", 1, upper_size=(320, 240), lower_size=(160, 120), fps=15.0)
    assert small[0][0].rgb.shape == (240, 320, 3) and small[0][1].rgb.shape == (120, 160, 3)


def test_same_arguments_give_identical_frames_and_truth():
    a, b = frames(7, "outdoor_sun", 4), frames(7, "outdoor_sun", 4)
    for (ua, la), (ub, lb) in zip(a, b):
        assert ua.rgb.tobytes() == ub.rgb.tobytes() and la.rgb.tobytes() == lb.rgb.tobytes()
        assert ua.objects == ub.objects and la.objects == lb.objects
        assert ua.timestamp_ms == ub.timestamp_ms


def test_different_seed_or_environment_differs():
    base = frames(7, "indoor", 1)[0][0]
    other_seed = frames(8, "indoor", 1)[0][0]
    other_env = frames(7, "white_balance", 1)[0][0]
    assert np.abs(base.rgb.astype(int) - other_seed.rgb).mean() > 5
    assert np.abs(base.rgb.astype(int) - other_env.rgb).mean() > 5


# ---------------------------------------------------------------------------- environments


def test_environments_differ_as_intended():
    """Dusk is noisy (dim light under high gain) and flat, outdoor sun is contrasty, white
    balance casts its brightest (mostly neutral: lines, robots, ball) pixels in a colour;
    every environment renders."""
    stats = {}
    for env in ENVIRONMENTS:
        lum, spread, cast, noise = [], [], [], []
        for seed in (0, 1):
            for upper, _ in frames(seed, env, 12, upper_size=(320, 240), lower_size=(160, 120))[5::6]:
                px = upper.rgb.reshape(-1, 3).astype(np.float32)
                y = px @ LUMA
                lum.append(y.mean())
                spread.append(np.percentile(y, 95) - np.percentile(y, 5))
                top = px[y >= np.percentile(y, 98)].mean(0)
                cast.append((top.max() - top.min()) / top.mean())
                luma = y.reshape(upper.rgb.shape[:2])
                noise.append(np.median(np.abs(luma - cv2.GaussianBlur(luma, (0, 0), 1.0))))
        stats[env] = {"lum": np.mean(lum), "spread": np.mean(spread), "cast": np.mean(cast), "noise": np.mean(noise)}
    assert stats["dusk"]["noise"] > 1.6 * stats["indoor"]["noise"], stats
    assert stats["dusk"]["spread"] < 0.85 * stats["indoor"]["spread"], stats
    assert stats["outdoor_sun"]["spread"] > 1.3 * stats["indoor"]["spread"], stats
    assert stats["white_balance"]["cast"] > 2.0 * stats["indoor"]["cast"], stats


# ---------------------------------------------------------------------------- truth


def test_ball_radius_covers_far_and_close_balls(long_run):
    radii = np.array(long_run.upper_radii)
    assert radii.min() < 8.0 and radii.max() > 40.0, (radii.min(), radii.max())
    assert long_run.frames_without_ball > 0  # sometimes the ball is not in view at all


def test_boxes_lie_inside_the_image_and_inside_the_ball_circle(long_run):
    for camera, o in long_run.objects:
        w, h = long_run.sizes[camera]
        assert 0 <= o.x1 < o.x2 <= w and 0 <= o.y1 < o.y2 <= h, (camera, o)
        assert 0.0 < o.visible_fraction <= 1.0
        if o.cls == "ball":
            assert o.x1 >= math.floor(o.cx - o.r) and o.x2 <= math.ceil(o.cx + o.r), o
            assert o.y1 >= math.floor(o.cy - o.r) and o.y2 <= math.ceil(o.cy + o.r), o
        else:
            assert math.isnan(o.cx) and math.isnan(o.r)
    assert {o.cls for _, o in long_run.objects} == {"ball", "robot", "goalpost"}


def test_cut_by_border_flags_balls_whose_circle_crosses_the_border(long_run):
    balls = [(camera, o) for camera, o in long_run.objects if o.cls == "ball"]
    for camera, b in balls:
        w, h = long_run.sizes[camera]
        crosses = b.cx - b.r < 0 or b.cy - b.r < 0 or b.cx + b.r > w or b.cy + b.r > h
        assert b.cut_by_border == crosses, b
        if crosses:  # the part outside the image is not visible
            assert b.visible_fraction < 1.0
    assert any(b.cut_by_border for _, b in balls)


def test_visible_fraction_accounts_for_occlusion(long_run):
    balls = [o for _, o in long_run.objects if o.cls == "ball"]
    free = [b for b in balls if not b.cut_by_border and not b.occluded]
    assert free and all(b.visible_fraction > 0.98 for b in free)
    hidden = [o for _, o in long_run.objects if o.occluded]
    assert hidden and all(o.visible_fraction < 1.0 for o in hidden)
    assert any(o.cls == "ball" for o in hidden)  # robots do get in front of the ball


def test_pixels_inside_a_visible_ball_are_black_and_white(long_run):
    """Inside the truth circle: much less saturated than the carpet around it and spanning
    black patches to white panels."""
    looks = np.array(long_run.ball_looks)
    assert len(looks) >= 20
    _, sat_in, sat_ring, spread = looks.T
    assert np.mean(sat_in < 0.6 * sat_ring) > 0.85
    assert np.mean(spread > 60) > 0.85


# ---------------------------------------------------------------------------- video


def test_consecutive_frames_look_like_a_video(long_run):
    thumbs = long_run.thumbs
    near = np.mean([np.abs(a - b).mean() for a, b in zip(thumbs, thumbs[1:])])
    far = np.mean([np.abs(a - b).mean() for a, b in zip(thumbs, thumbs[100:])])
    assert near < 0.5 * far, (near, far)
