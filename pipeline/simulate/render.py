"""Synthetic NAO head-camera video of an SPL game: the training data of a fresh clone.

A pinhole camera on the walking, head-turning observer robot sees a textured field (a
homography warp of a pre-rendered top-down texture, mip level chosen per band of image rows),
walls with clutter, goals, NAO-like robots and the black-and-white ball, under one of four
deployment conditions. The truth (ball circle, boxes, visibility) comes from the same geometry
the pixels are drawn from. JPEG and YUYV artefacts are left to the log writers.

Speed matters (the demo renders ~10k time steps on one core): textures are built once per
sequence, objects outside the view are culled by bounding spheres, everything else is drawn
with OpenCV primitives on small regions, and the sensor model is four passes of 8-bit ops.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.simulate.world import (
    BALL_RADIUS,
    CARPET_HALF,
    CENTER_CIRCLE_RADIUS,
    FIELD_LENGTH,
    FIELD_WIDTH,
    GOAL_AREA,
    GOAL_DEPTH,
    GOAL_HEIGHT,
    GOAL_INNER_WIDTH,
    GOAL_POST_RADIUS,
    LINE_WIDTH,
    MARK_SIZE,
    NECK_HEIGHT,
    PENALTY_AREA,
    PENALTY_MARK_DISTANCE,
    ROBOT_HEIGHT,
    Camera,
    Sphere,
    World,
    body_end,
    clip_near,
    goal_posts,
)

ENVIRONMENTS: tuple[str, ...] = ("indoor", "outdoor_sun", "dusk", "white_balance")

_NEAR = 0.02  # near clipping plane (m)
_TEXEL = 0.006  # field texture resolution (m) at mip level 0
_MIP_LEVELS = 6
_WALL_TEXEL = 0.015
_NOISE_ROWS = 64  # noise pools are this many rows taller than the image (random row offset)
_NOISE_OFFSET = 16  # additive noise is stored as offset + noise in uint8; the tone LUT undoes it
_GAIN_VARIANTS = 4  # multiplicative noise patterns per white-balance update (the additive one moves every frame)
_OCCLUDER = 255  # label of unlabelled occluders (the observer's own legs)
_SUB = 16  # OpenCV drawing with 4 fractional bits
_MAX_BLUR = 14.0  # px of camera motion blur at most (a fast head turn in a long dusk exposure)


@dataclass
class SimObject:
    """One labelled object. Pixel coordinates are continuous: the image spans [0, W] x [0, H]
    and the centre of pixel column j lies at x = j + 0.5. The box bounds the visible pixels."""

    cls: str  # "ball", "robot" or "goalpost"
    x1: float
    y1: float
    x2: float
    y2: float
    cx: float = math.nan  # ball only: full (unclipped) projected circle
    cy: float = math.nan
    r: float = math.nan
    visible_fraction: float = 1.0  # visible share of the projected area (occlusion and image border)
    cut_by_border: bool = False
    occluded: bool = False  # partly hidden behind another object


@dataclass
class SimFrame:
    camera: str  # "upper" or "lower"
    index: int  # time step, 0-based
    timestamp_ms: int
    rgb: np.ndarray  # (H, W, 3) uint8
    objects: list[SimObject]  # only objects at least partly visible in this image


# ---------------------------------------------------------------------------- appearance

_LUMA = np.array([0.299, 0.587, 0.114])


@dataclass(frozen=True)
class _Look:
    """Per-sequence deployment condition: light, camera response, noise, scenery."""

    scenery: str  # "hall" or "outdoor"
    saturation: float
    carpet: np.ndarray  # carpet albedo (RGB, already saturated)
    sky_amb: np.ndarray  # irradiance from the upper hemisphere (RGB; 1 is the indoor level)
    key: np.ndarray  # directional light irradiance (RGB)
    light_dir: np.ndarray  # unit vector towards the key light
    cast_shadows: bool  # the key light (sun) casts hard shadows
    contact: float  # darkening of the contact shadows under feet and ball
    gain: float
    wb: np.ndarray  # white-balance gains of the camera
    wb_drift: float  # slow auto-white-balance wander (relative amplitude)
    contrast: float
    pivot: float  # level (0..1) the contrast curve turns about
    black: float  # black level lift (0..1)
    read_noise: float  # additive noise sigma before the gain (8-bit units)
    shot_noise: float  # relative multiplicative noise sigma
    exposure_s: float
    vignetting: float

    def albedo(self, rgb) -> np.ndarray:
        """Scene colours as this condition saturates them."""
        c = np.asarray(rgb, np.float64)
        lum = c @ _LUMA
        return np.clip(lum[..., None] + self.saturation * (c - lum[..., None]), 0.0, 1.0)

    @property
    def ground_irradiance(self) -> np.ndarray:
        return self.sky_amb + self.key * max(0.0, float(self.light_dir[2]))

    def irradiance(self, normals: np.ndarray) -> np.ndarray:
        """Sky hemisphere, green bounce light from the carpet and the key light for unit
        normals (..., 3) -> RGB (..., 3)."""
        nz = normals[..., 2:3]
        bounce = 0.5 * self.carpet * self.ground_irradiance  # the carpet reflects a part of its light
        amb = self.sky_amb * (0.5 + 0.5 * nz) + bounce * (0.5 - 0.5 * nz)
        return amb + self.key * np.maximum(0.0, normals @ self.light_dir)[..., None]

    @property
    def shadow_transmission(self) -> np.ndarray:
        """Ground brightness in a cast shadow relative to the lit ground, per channel."""
        return self.sky_amb / self.ground_irradiance


def _direction(elevation: float, azimuth: float) -> np.ndarray:
    ce = math.cos(elevation)
    return np.array([ce * math.cos(azimuth), ce * math.sin(azimuth), math.sin(elevation)])


def _sample_look(environment: str, rng: np.random.Generator) -> _Look:
    """Draw one sequence's condition; each environment spans its own range of conditions."""
    u = rng.uniform
    az = u(-math.pi, math.pi)
    wb = 1.0 + rng.normal(0.0, 0.03, 3)
    hue = u(0.0, 1.0)
    green = np.array([0.12 + 0.1 * hue, u(0.36, 0.5), 0.1 + 0.1 * (1 - hue)]) * u(0.8, 1.1)
    common = dict(wb_drift=u(0.0, 0.015), black=u(0.0, 0.02), pivot=0.45)
    if environment in ("indoor", "white_balance"):
        look = dict(
            scenery="hall",
            saturation=u(0.9, 1.1),
            sky_amb=u(0.6, 0.72) * (1 + rng.normal(0, 0.03, 3)),
            key=u(0.3, 0.42) * np.ones(3),
            light_dir=_direction(math.radians(u(55, 85)), az),
            cast_shadows=False,
            contact=u(0.3, 0.45),
            gain=u(0.92, 1.08),
            contrast=u(0.95, 1.1),
            read_noise=u(1.2, 2.5),
            shot_noise=u(0.01, 0.025),
            exposure_s=u(0.006, 0.016),
            vignetting=u(0.15, 0.3),
        )
        if environment == "white_balance":
            wb = [
                np.array([u(0.58, 0.75), u(0.9, 1.0), u(1.3, 1.55)]),  # bluish
                np.array([u(1.15, 1.3), u(1.02, 1.1), u(0.5, 0.68)]),  # yellowish
                np.array([u(0.75, 0.88), u(1.12, 1.25), u(0.75, 0.9)]),  # greenish
                np.array([u(1.15, 1.28), u(0.78, 0.88), u(1.08, 1.25)]),  # magenta
            ][int(rng.integers(0, 4))]
            wb = wb / (wb @ _LUMA)
            common["wb_drift"] = u(0.03, 0.07)
    elif environment == "outdoor_sun":
        look = dict(
            scenery="outdoor",
            saturation=u(1.2, 1.45),
            sky_amb=u(0.38, 0.48) * np.array([0.85, 0.95, 1.2]),
            key=u(1.0, 1.2) * np.array([1.06, 1.0, 0.88]),
            light_dir=_direction(math.radians(u(15, 38)), az),
            cast_shadows=True,
            contact=u(0.2, 0.3),
            gain=u(1.1, 1.3),
            contrast=u(1.25, 1.45),
            read_noise=u(0.8, 1.6),
            shot_noise=u(0.006, 0.015),
            exposure_s=u(0.001, 0.004),
            vignetting=u(0.1, 0.22),
        )
    elif environment == "dusk":
        look = dict(
            scenery="outdoor" if rng.random() < 0.6 else "hall",
            saturation=u(0.6, 0.85),
            sky_amb=u(0.17, 0.25) * np.array([1.08, 0.92, 0.9]),
            key=u(0.05, 0.12) * np.array([1.4, 0.8, 0.45]),
            light_dir=_direction(math.radians(u(4, 14)), az),
            cast_shadows=False,  # after sunset the light is diffuse: contact shadows only
            contact=u(0.2, 0.3),
            gain=u(2.2, 3.0),  # auto exposure lifts the dark scene (and its read noise)
            contrast=u(0.7, 0.85),
            read_noise=u(3.0, 5.0),
            shot_noise=u(0.05, 0.09),
            exposure_s=u(0.02, 0.033),
            vignetting=u(0.3, 0.5),
        )
        wb = np.array([u(1.08, 1.2), 1.0, u(0.7, 0.85)])
        common["black"] = u(0.02, 0.05)
        common["pivot"] = 0.2  # flat but dark, not lifted to mid-grey
    else:
        raise ValueError(f"unknown environment {environment!r}; expected one of {ENVIRONMENTS}")
    sat = look["saturation"]
    carpet = np.clip(green @ _LUMA + sat * (green - green @ _LUMA), 0.0, 1.0)
    return _Look(wb=wb, carpet=carpet, **common, **look)


# ---------------------------------------------------------------------------- textures


@dataclass(frozen=True)
class _PlaneTexture:
    """A textured rectangle: texel (c, r) of level 0 covers origin + (c + .5) du + (r + .5) dv."""

    levels: list[np.ndarray]  # RGBA uint8, each half the size of the previous
    origin: np.ndarray
    du: np.ndarray
    dv: np.ndarray

    def corners(self) -> np.ndarray:
        h, w = self.levels[0].shape[:2]
        o, a, b = self.origin, self.du * w, self.dv * h
        return np.array([o, o + a, o + a + b, o + b])


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]) -> np.ndarray:
    """Blotchy low-frequency noise, roughly in [-1, 1] (bicubic upsampling of a coarse grid)."""
    coarse = rng.standard_normal((max(2, cells[0]), max(2, cells[1]))).astype(np.float32)
    return np.clip(cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC) / 2.0, -1.0, 1.0)


def _fibre_tile(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Carpet fibres: fine noise smeared along the pile direction plus tufts, unit variance,
    seamless so that it can be tiled."""

    def wrapped_blur(sx: float, sy: float) -> np.ndarray:
        p = 12
        n = np.pad(rng.standard_normal((size, size)).astype(np.float32), p, mode="wrap")
        b = cv2.GaussianBlur(n, (0, 0), sigmaX=sx, sigmaY=sy)[p:-p, p:-p]
        return b / b.std()

    tile = wrapped_blur(0.6, 1.6) + 0.5 * wrapped_blur(2.5, 2.5)
    return tile / tile.std()


def _field_texture(rng: np.random.Generator, look: _Look, room_half: tuple[float, float]) -> _PlaneTexture:
    """Top-down carpet with lines and the floor around it, lit, as an RGBA mip pyramid."""
    step = 1 << (_MIP_LEVELS - 1)
    w = int(math.ceil(2 * room_half[0] / _TEXEL / step)) * step
    h = int(math.ceil(2 * room_half[1] / _TEXEL / step)) * step
    x0, y0 = -w * _TEXEL / 2, h * _TEXEL / 2  # world position of the top-left texture corner
    xs = x0 + (np.arange(w, dtype=np.float32) + 0.5) * _TEXEL
    ys = y0 - (np.arange(h, dtype=np.float32) + 0.5) * _TEXEL

    tile = _fibre_tile(rng)
    if rng.random() < 0.5:  # pile direction along y instead of x
        tile = np.ascontiguousarray(tile.T)
    fibre = np.tile(tile, (h // tile.shape[0] + 1, w // tile.shape[1] + 1))[:h, :w]
    low = _smooth_noise(rng, (h, w), (int(h * _TEXEL / 0.5), int(w * _TEXEL / 0.5)))
    stripe_w = rng.uniform(0.45, 1.0)
    coord = xs[None, :] if rng.random() < 0.7 else ys[:, None]
    stripes = np.tanh(4.0 * np.sin(np.pi * coord / stripe_w)).astype(np.float32)
    mod = 1.0 + rng.uniform(0.07, 0.13) * fibre + rng.uniform(0.02, 0.06) * low + rng.uniform(0.02, 0.06) * stripes

    floors = [[0.42, 0.42, 0.44], [0.5, 0.42, 0.33], [0.3, 0.32, 0.36], [0.55, 0.55, 0.5]]  # concrete, wood, ...
    floor = look.albedo(floors[int(rng.integers(0, len(floors)))])
    inside = (np.abs(xs)[None, :] <= CARPET_HALF[0]) & (np.abs(ys)[:, None] <= CARPET_HALF[1])
    lines = np.zeros((h, w), np.uint8)
    _draw_field_lines(lines, x0, y0)
    paint = (lines.astype(np.float32) / 255.0) * inside
    white = look.albedo(np.full(3, rng.uniform(0.8, 0.92)))
    floor_mod = 1.0 + 0.05 * low + 0.03 * fibre
    paint_mod = 1.0 + 0.4 * (mod - 1.0)  # the carpet's texture shows through the paint
    light = look.ground_irradiance * 255.0
    rgba = np.empty((h, w, 4), np.uint8)
    for c in range(3):
        base = np.where(inside, float(look.carpet[c]) * mod, float(floor[c]) * floor_mod)
        lit = (base + paint * (float(white[c]) * paint_mod - base)) * float(light[c])
        rgba[..., c] = np.clip(lit, 0, 255)
    rgba[..., 3] = 255
    levels = [rgba]
    for _ in range(1, _MIP_LEVELS):
        prev = levels[-1]
        levels.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return _PlaneTexture(levels, np.array([x0, y0, 0.0]), np.array([_TEXEL, 0.0, 0.0]), np.array([0.0, -_TEXEL, 0.0]))


def _draw_field_lines(mask: np.ndarray, x0: float, y0: float) -> None:
    """SPL markings into a top-down mask, 5 cm wide, anti-aliased with sub-texel precision."""

    def px(x: float, y: float) -> tuple[int, int]:
        return int(round(((x - x0) / _TEXEL - 0.5) * _SUB)), int(round(((y0 - y) / _TEXEL - 0.5) * _SUB))

    def bar(xa: float, ya: float, xb: float, yb: float) -> None:
        """A straight line between two centre points, ends extended by half a width so that
        corners and T junctions close."""
        d = np.array([xb - xa, yb - ya])
        d = d / np.linalg.norm(d) * LINE_WIDTH / 2
        n = np.array([-d[1], d[0]])
        a, b = np.array([xa, ya]) - d, np.array([xb, yb]) + d
        quad = [px(*(a + n)), px(*(b + n)), px(*(b - n)), px(*(a - n))]
        cv2.fillConvexPoly(mask, np.array(quad, np.int32), 255, cv2.LINE_AA, 4)

    lx, ly = FIELD_LENGTH / 2, FIELD_WIDTH / 2
    bar(-lx, -ly, lx, -ly)  # touch lines
    bar(-lx, ly, lx, ly)
    bar(-lx, -ly, -lx, ly)  # goal lines
    bar(lx, -ly, lx, ly)
    bar(0, -ly, 0, ly)  # halfway line
    for s in (-1.0, 1.0):
        for depth, width in (PENALTY_AREA, GOAL_AREA):
            xi = s * (lx - depth)
            bar(s * lx, width / 2, xi, width / 2)
            bar(s * lx, -width / 2, xi, -width / 2)
            bar(xi, -width / 2, xi, width / 2)
        xm = s * (lx - PENALTY_MARK_DISTANCE)
        half = MARK_SIZE / 2 - LINE_WIDTH / 2
        bar(xm - half, 0, xm + half, 0)
        bar(xm, -half, xm, half)
    half = MARK_SIZE / 2 - LINE_WIDTH / 2
    bar(-half, 0, half, 0)
    radius = int(round(CENTER_CIRCLE_RADIUS / _TEXEL * _SUB))
    cv2.circle(mask, px(0.0, 0.0), radius, 255, max(1, int(round(LINE_WIDTH / _TEXEL))), cv2.LINE_AA, 4)


class _WallPainter:
    """Draws clutter into a wall texture in metres (x along the wall, z up)."""

    def __init__(self, rng: np.random.Generator, look: _Look, length: float, height: float):
        self.rng, self.look = rng, look
        self.w, self.h = int(round(length / _WALL_TEXEL)), int(round(height / _WALL_TEXEL))
        self.img = np.zeros((self.h, self.w, 3), np.float32)
        self.alpha = np.zeros((self.h, self.w), np.uint8)

    def pt(self, x: float, z: float) -> tuple[int, int]:
        return int(round(x / _WALL_TEXEL)), int(round(self.h - z / _WALL_TEXEL))

    def colour(self, rgb) -> tuple[float, float, float]:
        return tuple(float(c) for c in self.look.albedo(rgb))

    def rect(self, x0: float, z0: float, x1: float, z1: float, rgb, solid: bool = True) -> None:
        cv2.rectangle(self.img, self.pt(x0, z1), self.pt(x1, z0), self.colour(rgb), -1)
        if solid:
            cv2.rectangle(self.alpha, self.pt(x0, z1), self.pt(x1, z0), 255, -1)

    def disc(self, x: float, z: float, r: float, rgb) -> None:
        cv2.circle(self.img, self.pt(x, z), max(1, int(round(r / _WALL_TEXEL))), self.colour(rgb), -1, cv2.LINE_AA)
        cv2.circle(self.alpha, self.pt(x, z), max(1, int(round(r / _WALL_TEXEL))), 255, -1)

    def random_colour(self) -> np.ndarray:
        return self.rng.uniform(0.05, 0.95, 3)

    def person(self, x: float) -> None:
        """A standing spectator: white shirts and round heads are what a detector must reject."""
        rng = self.rng
        tall = rng.uniform(1.55, 1.9)
        shirt = [[0.95, 0.95, 0.95], self.random_colour(), [0.1, 0.1, 0.12]][int(rng.integers(0, 3))]
        pants = [[0.15, 0.18, 0.3], [0.1, 0.1, 0.1], rng.uniform(0.1, 0.6, 3)][int(rng.integers(0, 3))]
        skin = np.array([0.85, 0.62, 0.48]) * rng.uniform(0.45, 1.1)
        legs = 0.47 * tall
        self.rect(x - 0.16, 0.0, x - 0.02, legs, pants)
        self.rect(x + 0.02, 0.0, x + 0.16, legs, pants)
        self.rect(x - 0.2, legs, x + 0.2, 0.83 * tall, shirt)
        self.rect(x - 0.27, 0.5 * tall, x - 0.2, 0.82 * tall, shirt)
        self.rect(x + 0.2, 0.5 * tall, x + 0.27, 0.82 * tall, shirt)
        self.disc(x, 0.92 * tall, 0.1, skin)

    def roundel(self, x: float, z: float, r: float) -> None:
        """A ball-like print (white disc with black spots): a hard negative."""
        self.disc(x, z, r, [0.92, 0.92, 0.92])
        for _ in range(int(self.rng.integers(3, 7))):
            a, rr = self.rng.uniform(0, 2 * np.pi), self.rng.uniform(0, 0.65) * r
            self.disc(x + rr * np.cos(a), z + rr * np.sin(a), r / 4, [0.05, 0.05, 0.05])

    def finish(self, irradiance: np.ndarray) -> np.ndarray:
        self.img *= 1.0 + 0.05 * self.rng.standard_normal((self.h, self.w, 1)).astype(np.float32)
        lit = self.img * irradiance.astype(np.float32)[None, None, :] * 255.0
        return np.dstack([np.clip(lit, 0, 255).astype(np.uint8), self.alpha])


def _hall_wall(p: _WallPainter, length: float, height: float) -> None:
    rng = p.rng
    bases = [[0.8, 0.77, 0.7], [0.7, 0.72, 0.75], [0.9, 0.9, 0.88], [0.55, 0.62, 0.72], [0.12, 0.12, 0.16],
             [0.45, 0.32, 0.22]]
    base = bases[int(rng.integers(0, len(bases)))]
    p.img[:] = p.colour(base)
    p.alpha[:] = 255
    p.img *= (0.75 + 0.25 * np.linspace(0.0, 1.0, p.h, dtype=np.float32) ** 0.5)[:, None, None]
    if rng.random() < 0.35:  # curtains
        folds = 0.75 + 0.25 * np.sin(np.arange(p.w, dtype=np.float32) * _WALL_TEXEL * rng.uniform(12, 25))
        p.img *= folds[None, :, None]
    else:  # wall panels and a coloured band
        for x in np.arange(rng.uniform(0, 2), length, rng.uniform(1.2, 3.0)):
            p.rect(x, 0.0, x + 0.02, height, np.array(base) * 0.7)
        if rng.random() < 0.6:
            z = rng.uniform(1.0, 2.2)
            p.rect(0.0, z, length, z + rng.uniform(0.1, 0.4), p.random_colour())
    for x in np.arange(rng.uniform(0, 3), length, rng.uniform(2.0, 4.0)):  # lamps high up
        z = height - rng.uniform(0.2, 0.5)
        p.rect(x, z, x + rng.uniform(0.4, 1.2), z + 0.12, [1.0, 1.0, 1.0])
    p.rect(0.0, 0.0, length, 0.12, np.array(base) * 0.4)
    x = rng.uniform(0.0, 1.0)
    while x < length:
        kinds = ["poster", "door", "window", "table", "person", "person", "person", "banner", "box", "roundel"]
        kind = kinds[int(rng.integers(0, len(kinds)))]
        width = 0.55
        if kind == "poster":
            width, z0 = rng.uniform(0.5, 1.5), rng.uniform(1.0, 1.6)
            zt = z0 + rng.uniform(0.5, 1.0)
            p.rect(x, z0, x + width, zt, p.random_colour())
            for _ in range(int(rng.integers(1, 5))):
                a, b = sorted(rng.uniform(z0, zt, 2))
                p.rect(x + 0.05, a, x + width - 0.05, b, p.random_colour())
        elif kind == "door":
            width = rng.uniform(0.9, 1.8)
            p.rect(x - 0.03, 0.0, x + width + 0.03, 2.13, [0.2, 0.2, 0.2])
            p.rect(x, 0.0, x + width, 2.1, p.random_colour() * 0.7)
        elif kind == "window" and height > 2.6:
            width = rng.uniform(1.0, 2.5)
            p.rect(x, 1.2, x + width, height - 0.3, [1.0, 1.0, 1.0])
            for k in range(1, 4):
                p.rect(x + k * width / 4, 1.2, x + k * width / 4 + 0.05, height - 0.3, [0.3, 0.3, 0.3])
        elif kind == "table":
            width = rng.uniform(1.2, 2.4)
            for lx in (x + 0.05, x + width - 0.08):
                p.rect(lx, 0.0, lx + 0.04, 0.7, [0.3, 0.3, 0.3])
            if rng.random() < 0.6:
                p.person(x + width / 2)
            p.rect(x, 0.7, x + width, 0.76, p.random_colour() * 0.6 + 0.2)
            for _ in range(int(rng.integers(0, 4))):  # laptops and bags
                lx = x + rng.uniform(0.0, width - 0.35)
                p.rect(lx, 0.76, lx + 0.33, 0.76 + rng.uniform(0.15, 0.3), p.random_colour() * 0.4)
        elif kind == "person":
            p.person(x + 0.25)
        elif kind == "banner":
            width = rng.uniform(0.7, 1.0)
            p.rect(x, 0.0, x + width, 2.0, p.random_colour())
            p.disc(x + width / 2, 1.4, width * 0.3, [0.95, 0.95, 0.95])
        elif kind == "box":
            width = rng.uniform(0.3, 0.8)
            p.rect(x, 0.0, x + width, rng.uniform(0.3, 0.7), [0.55, 0.42, 0.28])
        elif kind == "roundel":
            width = rng.uniform(0.2, 0.5)
            p.roundel(x + width / 2, rng.uniform(0.2, 1.6), width / 2)
        x += width + rng.uniform(0.1, 1.5)


def _outdoor_wall(p: _WallPainter, length: float, height: float) -> None:
    """Trees and buildings with an irregular top (the sky shows above), spectators and
    advertising boards in front."""
    rng = p.rng
    skyline = 1.0 + 2.0 * (0.5 + 0.5 * _smooth_noise(rng, (1, p.w), (1, max(2, int(length / 1.2))))[0])
    tree = np.array([rng.uniform(0.12, 0.25), rng.uniform(0.28, 0.42), rng.uniform(0.08, 0.18)])
    leaves = 0.65 + 0.35 * _smooth_noise(rng, (p.h, p.w), (p.h // 5, p.w // 5))[..., None]
    p.img[:] = p.look.albedo(tree).astype(np.float32) * leaves
    top = np.clip(p.h - skyline / _WALL_TEXEL + 4 * rng.standard_normal(p.w), 0, p.h).astype(int)
    p.alpha[:] = (np.arange(p.h)[:, None] >= top[None, :]) * 255
    x = rng.uniform(0.0, 3.0)
    while x < length:
        width = rng.uniform(2.0, 6.0)
        if rng.random() < 0.4:
            zt = rng.uniform(2.0, height - 0.5)
            facade = rng.uniform(0.5, 0.85) * (1 + rng.normal(0, 0.08, 3))
            p.rect(x, 0.0, x + width, zt, facade)
            for wz in np.arange(0.9, zt - 0.6, 0.9):
                for wx in np.arange(x + 0.3, x + width - 0.5, 0.9):
                    p.rect(wx, wz, wx + 0.5, wz + 0.5, [0.25, 0.3, 0.38])
        elif rng.random() < 0.3:  # tent
            p.rect(x, 0.0, x + width * 0.6, 2.2, [[0.9, 0.9, 0.9], [0.2, 0.35, 0.7]][int(rng.integers(0, 2))])
        x += width + rng.uniform(0.5, 4.0)
    x = rng.uniform(0.0, 1.0)
    while x < length:
        if rng.random() < 0.6:
            p.person(x)
        x += rng.uniform(0.4, 2.5)
    board = rng.uniform(0.5, 0.9)
    x = 0.0
    while x < length:
        width = rng.uniform(1.5, 4.0)
        p.rect(x, 0.0, x + width, board, p.random_colour())
        for _ in range(int(rng.integers(0, 3))):
            tx = x + rng.uniform(0.1, max(0.2, width - 1.0))
            p.rect(tx, board * 0.3, tx + rng.uniform(0.3, 0.9), board * 0.75, [0.95, 0.95, 0.95])
        if rng.random() < 0.15:
            p.roundel(x + width / 2, board / 2, board * 0.3)
        x += width


def _sky_table(rng: np.random.Generator, look: _Look) -> np.ndarray:
    """Colour of the ceiling or sky by elevation: 256 RGBA entries from -0.3 to 1.5 rad."""
    t = np.clip(np.linspace(-0.3, 1.5, 256) / 0.8, 0.0, 1.0)[:, None]
    if look.scenery == "hall":
        ceil = rng.uniform(0.25, 0.55) * (1 + rng.normal(0, 0.05, 3))
        low, high = ceil * 1.1, ceil * 0.6
    elif look.cast_shadows:  # daylight
        low, high = np.array([0.85, 0.9, 0.98]) * 1.15, np.array([0.35, 0.55, 0.95])
    else:  # dusk
        low, high = np.array([0.75, 0.42, 0.3]) * rng.uniform(0.5, 0.8), np.array([0.1, 0.12, 0.25])
    rgb = np.clip(((1 - t) * low + t * high) * 255.0, 0, 255)
    return np.hstack([rgb, np.full((256, 1), 255.0)]).astype(np.uint8)


# ---------------------------------------------------------------------------- geometry helpers


def _ball_pattern() -> np.ndarray:
    """(3, 32) matrix: a body-frame direction p is on a black pentagon when the largest entry of
    p @ M is among the first 12 (a ray from the centre leaves a truncated icosahedron through
    one of its 12 pentagons rather than one of its 20 hexagons)."""
    phi = (1 + 5**0.5) / 2
    verts = []
    for a in (-1.0, 1.0):
        for b in (-phi, phi):
            verts += [(0.0, a, b), (a, b, 0.0), (b, 0.0, a)]
    v = np.array(verts) / np.linalg.norm(verts[0])
    edge = np.max(v[1:] @ v[0])  # cosine between neighbouring vertices
    triples = [(i, j, k) for i in range(12) for j in range(i + 1, 12) for k in range(j + 1, 12)]
    faces = np.array([v[i] + v[j] + v[k] for i, j, k in triples  # the 20 triangles of mutual neighbours
                      if min(v[i] @ v[j], v[j] @ v[k], v[i] @ v[k]) > edge - 1e-6])
    hex_dist = np.linalg.norm(faces[0]) / 3
    faces /= np.linalg.norm(faces, axis=1, keepdims=True)
    pent_dist = 1.0 - (1.0 - edge) / 3  # truncated at a third of each edge
    return np.hstack([v.T / pent_dist, faces.T / hex_dist]).astype(np.float32)


_PATTERN = _ball_pattern()

# Box faces as corner indices (see world.RobotMesh), in the order +x, -x, +y, -y, +z, -z.
_FACES = np.array([[4, 5, 7, 6], [0, 1, 3, 2], [2, 3, 7, 6], [0, 1, 5, 4], [1, 3, 7, 5], [0, 2, 6, 4]])
_RING = np.stack([np.cos(np.arange(12) * np.pi / 6), np.sin(np.arange(12) * np.pi / 6)], 1)  # unit circle, 12 points


def _line_kernel(dx: float, dy: float) -> np.ndarray:
    """Normalised linear motion-blur kernel for a displacement of (dx, dy) pixels."""
    length = math.hypot(dx, dy)
    half_x, half_y = int(math.ceil(abs(dx) / 2)), int(math.ceil(abs(dy) / 2))
    k = np.zeros((2 * half_y + 1, 2 * half_x + 1), np.float32)
    t = np.linspace(-0.5, 0.5, int(math.ceil(2 * length)) + 1)
    x, y = half_x + t * dx, half_y + t * dy
    xi, yi = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - xi, y - yi
    for ox, oy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (np.clip(yi + oy, 0, k.shape[0] - 1), np.clip(xi + ox, 0, k.shape[1] - 1)), wgt)
    return k / k.sum()


def _motion_blur(img: np.ndarray, dx: float, dy: float, border: int = cv2.BORDER_REFLECT) -> np.ndarray:
    """Linear motion blur of (dx, dy) pixels; pans and tilts (nearly axis-aligned motion, the
    common case) use a box filter, whose cost does not grow with the blur length."""
    ax, ay = abs(dx), abs(dy)
    if max(ax, ay) < 0.75:
        return img
    if min(ax, ay) < 0.2 * max(ax, ay):
        n = max(1, int(round(math.hypot(dx, dy))))
        return cv2.blur(img, (n, 1) if ax > ay else (1, n), borderType=border)
    shrink = min(1.0, 5.0 / max(ax / 2, ay / 2))  # kernels above 11x11 make OpenCV switch to a 10x slower DFT
    return cv2.filter2D(img, -1, _line_kernel(dx * shrink, dy * shrink), borderType=border)


def _fixed(uv: np.ndarray, w: int) -> np.ndarray:
    """Continuous pixel coordinates to OpenCV's 4-bit fixed point (pixel centres at integers);
    far-off points are clamped so that the fixed-point values cannot overflow."""
    a = uv * _SUB - _SUB / 2
    lim = 5.0 * w * _SUB
    np.minimum(np.maximum(a, -lim, out=a), lim, out=a)
    return np.rint(a).astype(np.int32)


def _detail(cam: Camera, distance: float) -> int:
    """Level of detail of a robot model from its height in the image."""
    height = cam.f * ROBOT_HEIGHT / max(distance, 0.05)
    return 0 if height > 220 else 1 if height > 45 else 2


def _length(v: np.ndarray) -> float:
    return math.sqrt(float(v @ v))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross is slow for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _in_view(cam: Camera, centre: np.ndarray, radius: float) -> bool:
    """Whether a bounding sphere touches the camera's view frustum (scalar fast path of
    _in_view_many, called for every object)."""
    x, y, z = cam.rot @ (centre - cam.pos)
    if z < -radius:
        return False
    f, cx, cy, w, h = cam.f, cam.cx, cam.cy, cam.width, cam.height
    return (
        f * x + cx * z >= -radius * math.hypot(f, cx)
        and (w - cx) * z - f * x >= -radius * math.hypot(f, w - cx)
        and f * y + cy * z >= -radius * math.hypot(f, cy)
        and (h - cy) * z - f * y >= -radius * math.hypot(f, h - cy)
    )


def _in_view_many(cam: Camera, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """_in_view for many spheres at once."""
    x, y, z = ((centres - cam.pos) @ cam.rot.T).T
    f, cx, cy, w, h = cam.f, cam.cx, cam.cy, cam.width, cam.height
    return (
        (z >= -radii)
        & (f * x + cx * z >= -radii * math.hypot(f, cx))
        & ((w - cx) * z - f * x >= -radii * math.hypot(f, w - cx))
        & (f * y + cy * z >= -radii * math.hypot(f, cy))
        & ((h - cy) * z - f * y >= -radii * math.hypot(f, h - cy))
    )


def _ground_hull(pts: np.ndarray) -> np.ndarray:
    """Convex hull of points on the ground plane (keeps their 3D coordinates)."""
    return pts[cv2.convexHull(pts[:, :2].astype(np.float32), returnPoints=False)[:, 0]]


def _project_poly(cam: Camera, pc: np.ndarray) -> np.ndarray:
    """Camera-frame polygon -> image polygon of its part in front of the near plane."""
    c = clip_near(pc, _NEAR)
    return cam.project(c) if len(c) else np.zeros((0, 2))


# ---------------------------------------------------------------------------- renderer


@dataclass
class _Mark:
    """Truth bookkeeping of one labelled object while the frame is drawn."""

    cls: str
    label: int
    full: int  # pixels of the whole projected silhouette
    inside: int  # of those, inside the image
    region: tuple[int, int, int, int]  # y0, y1, x0, x1 of the in-image part
    cut: bool
    circle: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class _RobotParts:
    corners: np.ndarray  # (N, 8, 3) box corners
    face_points: np.ndarray  # (N, 6, 3) one vertex of every face
    centres: np.ndarray  # (N, 3) box centres, for the drawing order
    normals: np.ndarray  # (6, 3) face normals
    colours: list[tuple]  # shaded RGBA of face f of box b at index 6 b + f
    head: Sphere | None
    head_colours: tuple  # RGBA of the head, its lit cap and the face plate


@dataclass
class _CameraBuffers:
    canvas: np.ndarray  # RGBA working image (4 channels keep OpenCV's warps on fast paths)
    label: np.ndarray  # object id per pixel, painter's order, for visibility
    shadow: np.ndarray  # shadow darkness mask
    vignette: np.ndarray  # (H, W, 3) relative gain in [0, 1]
    shot: np.ndarray  # (H + _NOISE_ROWS, W, 3) uint8 multiplicative noise, 128 = 1.0
    read: np.ndarray  # (H + _NOISE_ROWS, W, 3) uint8 additive noise around _NOISE_OFFSET
    gains: list[np.ndarray] | None = None  # vignette * white balance * shot noise * 128, a few variants
    gain_time: float = -1e9


class _Renderer:
    """The sequence's textures, materials and per-camera buffers; draws one camera image."""

    def __init__(
        self,
        rng: np.random.Generator,
        frame_rng: np.random.Generator,
        look: _Look,
        world: World,
        sizes: dict[str, tuple[int, int]],
    ):
        self.look = look
        self.rng = frame_rng  # per-frame draws only, so textures never shift the noise stream
        hx, hy = world.room_half
        self.ground = _field_texture(rng, look, (hx, hy))
        wall_h = rng.uniform(2.6, 4.5) if look.scenery == "hall" else 4.0
        s = _WALL_TEXEL
        specs = [  # top-left corner seen from inside, along-wall step, inward normal, length
            (np.array([hx, hy, wall_h]), np.array([0.0, -s, 0.0]), np.array([-1.0, 0.0, 0.0]), 2 * hy),
            (np.array([-hx, -hy, wall_h]), np.array([0.0, s, 0.0]), np.array([1.0, 0.0, 0.0]), 2 * hy),
            (np.array([-hx, hy, wall_h]), np.array([s, 0.0, 0.0]), np.array([0.0, -1.0, 0.0]), 2 * hx),
            (np.array([hx, -hy, wall_h]), np.array([-s, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), 2 * hx),
        ]
        self.walls = []
        for origin, du, normal, length in specs:
            painter = _WallPainter(rng, look, length, wall_h)
            (_hall_wall if look.scenery == "hall" else _outdoor_wall)(painter, length, wall_h)
            texture = painter.finish(look.irradiance(normal))
            self.walls.append(_PlaneTexture([texture], origin, du, np.array([0.0, 0.0, -s])))
        self.sky = _sky_table(rng, look)
        self.far_floor = tuple(int(c) for c in self.ground.levels[-1][0, 0])
        shell = rng.uniform(0.78, 0.9)
        jerseys = np.array([  # SPL team colours: blue, red, yellow, black, green, orange, purple, grey, white
            [0.1, 0.25, 0.75], [0.8, 0.1, 0.1], [0.95, 0.8, 0.1], [0.08, 0.08, 0.08], [0.1, 0.6, 0.2],
            [0.95, 0.45, 0.05], [0.5, 0.15, 0.6], [0.5, 0.5, 0.5], [0.9, 0.9, 0.9],
        ])
        teams = rng.choice(len(jerseys), 2, replace=False)
        self.albedo = {
            "shell": look.albedo(np.array([shell, shell, shell + 0.02])),
            "joint": look.albedo([0.22, 0.22, 0.25]),
            "sole": look.albedo([0.5, 0.5, 0.53]),
            "face": look.albedo([0.18, 0.18, 0.2]),
            "post": look.albedo([0.92, 0.92, 0.92]),
            "net": look.albedo([0.7, 0.7, 0.7]),
            "jersey0": look.albedo(jerseys[teams[0]]),
            "jersey1": look.albedo(jerseys[teams[1]]),
        }
        self.nets = {sx: self._net_segments(sx) for sx in (-1.0, 1.0)}
        # Shadows: darkness v -> multiplier 1 - v/255 * (1 - transmission), per channel.
        self.shadow_transmission = look.shadow_transmission if look.cast_shadows else np.zeros(3)
        v = np.arange(256, dtype=np.float64)[:, None] / 255.0
        table = np.hstack([1.0 - v * (1.0 - self.shadow_transmission[None, :]), np.ones((256, 1))])
        self.shadow_lut = np.clip(table * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(256, 1, 4)
        self._shadow_cache: tuple[float, dict[int, list[np.ndarray]]] = (math.nan, {})
        self._robot_cache: tuple[float, dict[tuple[int, int], _RobotParts]] = (math.nan, {})
        if look.cast_shadows:
            sun = look.light_dir
            e1 = _cross(sun, np.array([0.0, 0.0, 1.0]))
            e1 /= _length(e1)
            self.sun_rim = _RING[:, :1] * e1 + _RING[:, 1:] * _cross(sun, e1)  # a sphere's outline seen from the sun
            self.goal_shadows = self._goal_shadows()
            self.goal_shadow_spheres = [
                (p.mean(0), float(np.linalg.norm(p - p.mean(0), axis=1).max())) for p in self.goal_shadows
            ]
        self.wb_phase = rng.uniform(0, 2 * np.pi, 3)
        # Camera gain, contrast curve and black level; also removes the additive noise offset.
        y = (np.arange(256, dtype=np.float64) - _NOISE_OFFSET) / 255.0 * look.gain
        y = np.clip(look.pivot + (y - look.pivot) * look.contrast, 0.0, 1.0)
        self.tone_lut = np.clip((look.black + (1.0 - look.black) * y) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        self.buffers = {name: self._buffers(rng, w, h) for name, (w, h) in sizes.items()}

    def _buffers(self, rng: np.random.Generator, w: int, h: int) -> _CameraBuffers:
        """Vignetting and noise pools (spatially correlated like demosaiced sensor noise,
        with a shared luma part); a random row offset per frame makes the noise change."""
        look = self.look
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx + 0.5 - w / 2) ** 2 + (yy + 0.5 - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        vig = np.clip(1.0 - look.vignetting * r2, 0.0, 1.0)

        def pool(sigma: float, centre: float) -> np.ndarray:
            n = rng.standard_normal((h + _NOISE_ROWS, w, 3), dtype=np.float32)
            n += 0.8 * rng.standard_normal((h + _NOISE_ROWS, w, 1), dtype=np.float32)
            n = cv2.GaussianBlur(n, (0, 0), 0.55)
            return np.clip(centre + n * (sigma / n.std()), 0, 255).round().astype(np.uint8)

        return _CameraBuffers(
            canvas=np.zeros((h, w, 4), np.uint8),
            label=np.zeros((h, w), np.uint8),
            shadow=np.zeros((h, w), np.uint8),
            vignette=np.dstack([vig, vig, vig]),
            shot=pool(128.0 * look.shot_noise, 128.0),
            read=pool(look.read_noise, _NOISE_OFFSET),
        )

    # ------------------------------------------------------------------ frame
    def render(
        self, cam: Camera, prev_cam: Camera, world: World, prev_ball: np.ndarray, dt: float
    ) -> tuple[np.ndarray, list[SimObject]]:
        """One camera image of the current step and its truth; the previous step's camera and
        ball give the motion blur."""
        buf = self.buffers[cam.name]
        canvas = buf.canvas
        buf.label.fill(0)
        first_ground_row = self._ground(canvas, cam, self._wall_base_row(cam))
        self._sky(canvas, cam, first_ground_row)
        self._shadows(canvas, buf.shadow, cam, world)
        self._walls(canvas, cam)
        marks = self._objects(canvas, buf.label, cam, prev_cam, world, prev_ball, dt)
        objects = self._truth(buf.label, marks)
        rgb = cv2.cvtColor(canvas, cv2.COLOR_RGBA2RGB)
        # Camera motion blur: image motion of the optical axis during the exposure.
        axis_point = cam.pos + 3.0 * cam.rot[2]
        motion = cam.project(cam.to_cam(axis_point)) - prev_cam.project(prev_cam.to_cam(axis_point))
        blur = motion * (self.look.exposure_s / dt)
        blur *= min(1.0, _MAX_BLUR / max(1e-9, _length(blur)))
        return self._sensor(_motion_blur(rgb, float(blur[0]), float(blur[1])), buf, world.time), objects

    def _sensor(self, rgb: np.ndarray, buf: _CameraBuffers, t: float) -> np.ndarray:
        """Vignetting and white balance with shot-like multiplicative noise, additive read
        noise, then gain and tone curve. The noise sits before the gain, so dark scenes
        (high gain) come out noisy."""
        look = self.look
        h = rgb.shape[0]
        if t - buf.gain_time > 0.5:  # the auto white balance wanders slowly
            wb = look.wb * (1.0 + look.wb_drift * np.sin(2 * np.pi * t / 23.0 + self.wb_phase))
            gain = np.clip(buf.vignette * (wb * 128.0)[None, None, :], 0, 255).astype(np.uint8)
            rows = self.rng.integers(0, _NOISE_ROWS, _GAIN_VARIANTS).tolist()
            buf.gains = [cv2.multiply(gain, buf.shot[o : o + h], scale=1.0 / 128.0) for o in rows]
            buf.gain_time = t
        pick, row = (int(x) for x in self.rng.integers(0, (_GAIN_VARIANTS, _NOISE_ROWS)))
        rgb = cv2.multiply(rgb, buf.gains[pick], scale=1.0 / 128.0)
        rgb = cv2.add(rgb, buf.read[row : row + h])
        return cv2.LUT(rgb, self.tone_lut)

    def _wall_base_row(self, cam: Camera) -> float:
        """Highest image row of the wall-floor edges in view: the ground above it is hidden
        behind the walls in every column, so it need not be drawn."""
        top = math.inf
        for wall in self.walls:
            corners = wall.corners()
            a, b = cam.to_cam(corners[3]), cam.to_cam(corners[2])  # the bottom edge
            if a[2] < _NEAR and b[2] < _NEAR:
                continue
            if a[2] < _NEAR or b[2] < _NEAR:
                cut = a + (_NEAR - a[2]) / (b[2] - a[2]) * (b - a)
                a, b = (cut, b) if a[2] < _NEAR else (a, cut)
            (ua, va), (ub, vb) = cam.project(np.array([a, b]))
            if ua > ub:
                ua, va, ub, vb = ub, vb, ua, va
            if ub < 0 or ua > cam.width:
                continue
            for u in (max(ua, 0.0), min(ub, float(cam.width))):  # the edge is straight: its ends bound it
                top = min(top, va + (vb - va) * ((u - ua) / (ub - ua) if ub > ua else 0.0))
        return top

    def _ground(self, canvas: np.ndarray, cam: Camera, wall_base: float) -> int:
        """Warp the field texture into the rows below the horizon and the walls, one mip
        level per band of rows chosen from a pixel's ground footprint; returns the first row
        drawn."""
        h, w = canvas.shape[:2]
        v = np.arange(h, dtype=np.float64) + 0.5
        left, right = cam.rays(np.zeros(h), v), cam.rays(np.full(h, float(w)), v)
        ok = (left[:, 2] < -1e-3) & (right[:, 2] < -1e-3)
        if not ok[-1]:
            return h
        r0 = 0 if ok.all() else int(h - np.argmin(ok[::-1]))
        if wall_base < h:
            r0 = max(r0, int(math.floor(wall_base)) - 1)
        if r0 >= h:
            return h
        mid = cam.rays(np.full(h - r0, w / 2), v[r0:])
        side = cam.rays(np.full(h - r0, w / 2 + 1), v[r0:])
        g = cam.pos + (-cam.pos[2] / mid[:, 2])[:, None] * mid
        g_side = cam.pos + (-cam.pos[2] / side[:, 2])[:, None] * side
        fp_u = np.linalg.norm(g_side - g, axis=1)
        fp_v = np.abs(np.gradient(g[:, :2], axis=0)).max(axis=1) if len(g) > 1 else fp_u
        footprint = np.sqrt(fp_u * np.maximum(fp_v, fp_u))
        levels = np.clip(np.floor(np.log2(np.maximum(footprint, 1e-9) / _TEXEL) + 0.3), 0, _MIP_LEVELS - 1).astype(int)
        levels = np.maximum.accumulate(levels[::-1])[::-1]  # never finer further up the image
        tex = self.ground
        bounds = np.flatnonzero(np.diff(levels)) + 1
        for a, b in zip(np.r_[0, bounds], np.r_[bounds, len(levels)]):
            lvl = int(levels[a])
            scale = float(1 << lvl)
            shift = np.array([[1.0, 0, 0], [0, 1.0, -(r0 + a)], [0, 0, 1.0]])  # into the band's rows
            hom = shift @ cam.plane_homography(tex.origin, tex.du * scale, tex.dv * scale)
            cv2.warpPerspective(tex.levels[lvl], hom, (w, int(b - a)), dst=canvas[r0 + a : r0 + b],
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=self.far_floor)
        return r0

    def _sky(self, canvas: np.ndarray, cam: Camera, r0: int) -> None:
        """Ceiling or sky above the ground rows (walls cover most of it afterwards)."""
        if r0 <= 0:
            return
        d = cam.rays(np.full(r0, canvas.shape[1] / 2), np.arange(r0) + 0.5)
        elev = np.arcsin(np.clip(d[:, 2] / np.linalg.norm(d, axis=1), -1, 1))
        column = self.sky[np.clip(((elev + 0.3) / 1.8 * 255).astype(int), 0, 255)][:, None, :]
        cv2.resize(column, (canvas.shape[1], r0), dst=canvas[:r0], interpolation=cv2.INTER_NEAREST)

    def _walls(self, canvas: np.ndarray, cam: Camera) -> None:
        h, w = canvas.shape[:2]
        for wall in self.walls:
            pc = cam.to_cam(wall.corners())
            clipped = clip_near(pc, _NEAR)
            if not len(clipped):
                continue
            uv = cam.project(clipped)
            x0, y0 = max(0, int(np.floor(uv[:, 0].min()))), max(0, int(np.floor(uv[:, 1].min())))
            x1, y1 = min(w, int(np.ceil(uv[:, 0].max()))), min(h, int(np.ceil(uv[:, 1].max())))
            if x1 <= x0 or y1 <= y0:
                continue
            shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
            hom = shift @ cam.plane_homography(wall.origin, wall.du, wall.dv)
            tmp = cv2.warpPerspective(wall.levels[0], hom, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            mask = cv2.compare(tmp[..., 3], 127, cv2.CMP_GT)
            if (pc[:, 2] < _NEAR).any():
                # Part of the wall lies behind the camera, where the homography mirrors it:
                # only the projected polygon of the part in front may be drawn.
                poly = np.zeros_like(mask)
                cv2.fillConvexPoly(poly, _fixed(uv - [x0, y0], w), 255, cv2.LINE_8, 4)
                mask &= poly
            cv2.copyTo(tmp, mask, canvas[y0:y1, x0:x1])

    # ------------------------------------------------------------------ shadows
    def _goal_shadows(self) -> list[np.ndarray]:
        """Ground polygons of the goal posts' and crossbars' sun shadows (they never move)."""
        sun = self.look.light_dir
        e1 = _cross(sun, np.array([0.0, 0.0, 1.0]))
        e1 /= _length(e1)
        polys = []
        for p in goal_posts():
            base = np.array([p[0], p[1], 0.0])
            top = base + [0.0, 0.0, GOAL_HEIGHT]
            off = GOAL_POST_RADIUS * e1
            polys.append(np.array([base - off, base + off, self._to_ground(top + off), self._to_ground(top - off)]))
        for sx in (-1.0, 1.0):
            xg = goal_posts()[0 if sx < 0 else 2][0]
            yg = GOAL_INNER_WIDTH / 2 + 2 * GOAL_POST_RADIUS
            a, b = np.array([xg, -yg, GOAL_HEIGHT]), np.array([xg, yg, GOAL_HEIGHT])
            t = np.array([0.0, 0.0, 2 * GOAL_POST_RADIUS])
            polys.append(_ground_hull(self._to_ground(np.array([a, b, b - t, a - t]))))
        return polys

    def _to_ground(self, p: np.ndarray) -> np.ndarray:
        """Where points cast their sun shadow on the ground."""
        sun = self.look.light_dir
        return p - (p[..., 2:3] / sun[2]) * sun

    def _shadow_polygons(self, cam: Camera, world: World) -> tuple[list[np.ndarray], list[int], list[int]]:
        """Ground polygons (world, z = 0), darkness and caster of the shadows this camera may
        see. Contact shadows come first (concentric rings for a soft edge); the sun's cast
        shadows overwrite them. A robot's cast shadow is built only when it can be in view,
        and then shared with the other camera."""
        polys: list[np.ndarray] = []
        values: list[int] = []
        casters: list[int] = []
        blob = self.look.contact / max(0.2, 1.0 - float(self.shadow_transmission.mean()))
        spots = [(r.pos, 0.15, 0.12, r.heading) for r in world.robots[1:] if r.fall < 0.5]
        spots.append((world.ball.pos, 0.05, 0.05, 0.0))
        centres = np.array([[p[0], p[1], 0.0] for p, *_ in spots])
        for k in np.flatnonzero(_in_view_many(cam, centres, np.array([1.35 * sp[1] for sp in spots]))):
            pos, ax, ay, heading = spots[k]
            c, s = math.cos(heading), math.sin(heading)
            for scale, strength in ((1.35, 0.35), (1.0, 0.7), (0.7, 1.0)):
                ex, ey = scale * ax * _RING[:, 0], scale * ay * _RING[:, 1]
                polys.append(np.stack([pos[0] + ex * c - ey * s, pos[1] + ex * s + ey * c, np.zeros(12)], 1))
                values.append(int(min(255, 255 * blob * strength)))
                casters.append(int(k))
        if not self.look.cast_shadows:
            return polys, values, casters
        sun = self.look.light_dir
        reach = ROBOT_HEIGHT / sun[2] * np.array([-sun[0], -sun[1], 0.0])  # ground offset of a robot's top
        rim = self.sun_rim
        if self._shadow_cache[0] != world.time:
            self._shadow_cache = (world.time, {})
        cache = self._shadow_cache[1]
        for i, robot in enumerate(world.robots):
            if not _in_view(cam, np.array([robot.pos[0], robot.pos[1], 0.0]) + reach / 2, _length(reach) / 2 + 0.35):
                continue
            if i not in cache:
                mesh = world.mesh(i, 1 if i == 0 else 2)
                cache[i] = [_ground_hull(box) for box in self._to_ground(mesh.corners)]
                cache[i].append(self._to_ground(mesh.head.center + mesh.head.radius * rim))
            polys += cache[i]
            casters += [100 + i] * len(cache[i])
        for k, (poly, (centre, radius)) in enumerate(zip(self.goal_shadows, self.goal_shadow_spheres)):
            if _in_view(cam, centre, radius):
                polys.append(poly)
                casters.append(200 + k)
        polys.append(self._to_ground(world.ball.center + BALL_RADIUS * rim))
        casters.append(300)
        values += [255] * (len(polys) - len(values))
        return polys, values, casters

    def _shadows(self, canvas: np.ndarray, shadow: np.ndarray, cam: Camera, world: World) -> None:
        """Darken the ground under this time step's shadows, before anything stands on it."""
        h, w = canvas.shape[:2]
        polys, values, casters = self._shadow_polygons(cam, world)
        if not polys:
            return
        shadow.fill(0)
        pc_all = cam.to_cam(np.concatenate(polys))
        front = pc_all[:, 2] >= _NEAR
        uv_all = cam.project(np.where(front[:, None], pc_all, [0.0, 0.0, 1.0]))
        boxes: dict[int, list[float]] = {}  # image extent of each caster's shadow
        start = 0
        for poly, value, caster in zip(polys, values, casters):
            end = start + len(poly)
            uv = uv_all[start:end] if front[start:end].all() else _project_poly(cam, pc_all[start:end])
            start = end
            if len(uv) < 3:
                continue
            (ux0, uy0), (ux1, uy1) = uv.min(0), uv.max(0)
            b = boxes.setdefault(caster, [ux0, uy0, ux1, uy1])
            b[:] = min(b[0], ux0), min(b[1], uy0), max(b[2], ux1), max(b[3], uy1)
            # Without anti-aliasing: abutting polygons (a robot's boxes) must not leave seams.
            cv2.fillConvexPoly(shadow, _fixed(uv, w), value, cv2.LINE_8, 4)
        boxes_px = []
        for bx0, by0, bx1, by1 in boxes.values():
            x0, y0, x1, y1 = max(0, int(bx0) - 2), max(0, int(by0) - 2), min(w, int(bx1) + 3), min(h, int(by1) + 3)
            if x1 > x0 and y1 > y0:
                boxes_px.append((x0, y0, x1, y1))
        if not boxes_px:
            return
        ux0, uy0 = min(b[0] for b in boxes_px), min(b[1] for b in boxes_px)
        ux1, uy1 = max(b[2] for b in boxes_px), max(b[3] for b in boxes_px)
        soft = cv2.blur(shadow[uy0:uy1, ux0:ux1], (3, 3))  # soft edges instead
        # Darken caster by caster (far less area than their union), consuming the mask so
        # that overlapping boxes are not darkened twice.
        for x0, y0, x1, y1 in boxes_px:
            m = soft[y0 - uy0 : y1 - uy0, x0 - ux0 : x1 - ux0]
            factor = cv2.LUT(cv2.cvtColor(m, cv2.COLOR_GRAY2RGBA), self.shadow_lut)
            roi = canvas[y0:y1, x0:x1]
            cv2.multiply(roi, factor, dst=roi, scale=1.0 / 255.0)
            m[:] = 0

    # ------------------------------------------------------------------ objects
    def _objects(
        self, canvas, label, cam: Camera, prev_cam: Camera, world: World, prev_ball: np.ndarray, dt: float
    ) -> list[_Mark]:
        """Draw goals, robots and the ball far to near (painter's algorithm); each labelled
        object writes its id into the label buffer, which later gives its visible pixels."""
        items: list[tuple[float, str, object]] = []
        for i, robot in enumerate(world.robots[1:], start=1):
            if robot.fall < 0.5:
                centre, radius = np.array([robot.pos[0], robot.pos[1], 0.29]), 0.45
            else:  # lying: the middle of the body
                middle = (robot.pos + body_end(robot)) / 2
                centre, radius = np.array([middle[0], middle[1], 0.1]), 0.4
            if _in_view(cam, centre, radius):
                items.append((_length(centre - cam.pos), "robot", i))
        for p in goal_posts():
            centre = np.array([p[0], p[1], GOAL_HEIGHT / 2])
            if _in_view(cam, centre, GOAL_HEIGHT / 2 + GOAL_POST_RADIUS):
                items.append((_length(centre - cam.pos), "post", p))
        for sx in (-1.0, 1.0):
            xg = goal_posts()[0 if sx < 0 else 2][0]
            bar = np.array([xg, 0.0, GOAL_HEIGHT - GOAL_POST_RADIUS])
            if _in_view(cam, bar, GOAL_INNER_WIDTH / 2 + 0.2):
                items.append((_length(bar - cam.pos), "crossbar", bar))
            back = np.array([xg + sx * GOAL_DEPTH / 2, 0.0, GOAL_HEIGHT / 2])
            if _in_view(cam, back, 1.2):
                items.append((_length(np.array([xg + sx * GOAL_DEPTH, 0.0, 0.4]) - cam.pos), "net", sx))
        if _in_view(cam, world.ball.center, BALL_RADIUS):
            items.append((_length(world.ball.center - cam.pos), "ball", None))
        items.sort(key=lambda it: -it[0])
        marks: list[_Mark] = []
        for _, kind, obj in items:
            lid = len(marks) + 1
            mark = None
            if kind == "robot":
                mark = self._robot(canvas, label, lid, cam, world, obj)
            elif kind == "post":
                base = np.array([obj[0], obj[1], 0.0])
                mark = self._cylinder(canvas, label, lid, cam, base, base + [0.0, 0.0, GOAL_HEIGHT], GOAL_POST_RADIUS)
            elif kind == "crossbar":
                yg = GOAL_INNER_WIDTH / 2 + 2 * GOAL_POST_RADIUS
                self._cylinder(canvas, None, 0, cam, obj - [0.0, yg, 0.0], obj + [0.0, yg, 0.0], GOAL_POST_RADIUS)
            elif kind == "net":
                self._net(canvas, cam, obj)
            else:
                mark = self._ball(canvas, label, lid, cam, prev_cam, world, prev_ball, dt)
            if mark is not None:
                marks.append(mark)
        if cam.name == "lower":  # the robot's own legs and feet show at the bottom of the image
            self._robot(canvas, label, _OCCLUDER, cam, world, 0)
        return marks

    def _truth(self, label: np.ndarray, marks: list[_Mark]) -> list[SimObject]:
        """Objects with visible pixels left after all drawing: box of those pixels, visible
        share of the full silhouette, cut and occlusion flags."""
        objects = []
        for m in marks:
            y0, y1, x0, x1 = m.region
            sub = label[y0:y1, x0:x1] == m.label
            vis = int(np.count_nonzero(sub))
            if vis == 0:
                continue
            cols, rows = np.flatnonzero(sub.any(0)), np.flatnonzero(sub.any(1))
            obj = SimObject(
                m.cls,
                float(x0 + cols[0]),
                float(y0 + rows[0]),
                float(x0 + cols[-1] + 1),
                float(y0 + rows[-1] + 1),
                visible_fraction=min(1.0, vis / max(1, m.full)),
                cut_by_border=m.cut,
                occluded=(m.inside - vis) > max(1.0, 0.01 * m.inside),
            )
            if m.circle is not None:
                obj.cx, obj.cy, obj.r = m.circle
            objects.append(obj)
        return objects

    def _silhouette(
        self,
        label: np.ndarray,
        lid: int,
        fixed: list[np.ndarray],
        extent: tuple[np.ndarray, np.ndarray],
        circles: list[tuple[float, float, float]],
        cls: str,
    ) -> _Mark | None:
        """Write an object's silhouette (convex polygons in fixed point, discs) into the label
        buffer and count its area; when it reaches off the image it is rasterised into a
        scratch mask first (within twice the image size) to count the hidden part too."""
        h, w = label.shape
        lo, hi = extent
        bx0, by0 = int(np.floor(max(lo[0], -w))), int(np.floor(max(lo[1], -h)))
        bx1, by1 = int(np.ceil(min(hi[0], 2 * w))), int(np.ceil(min(hi[1], 2 * h)))
        if bx1 <= 0 or by1 <= 0 or bx0 >= w or by0 >= h:
            return None
        if bx0 >= 0 and by0 >= 0 and bx1 <= w and by1 <= h:
            target, ox, oy = label, 0, 0  # fast path: entirely inside the image
        else:
            target, ox, oy = np.zeros((by1 - by0 + 1, bx1 - bx0 + 1), np.uint8), bx0, by0
        shift = np.array([ox * _SUB, oy * _SUB], np.int32)
        for pts in fixed:
            cv2.fillConvexPoly(target, pts - shift, lid, cv2.LINE_8, 4)
        for cx, cy, r in circles:
            centre = _fixed(np.array([cx - ox, cy - oy]), w).tolist()
            cv2.circle(target, tuple(centre), int(round(r * _SUB)), lid, -1, cv2.LINE_8, 4)
        if target is label:
            y0, y1, x0, x1 = by0, min(h, by1 + 1), bx0, min(w, bx1 + 1)
            n = int(np.count_nonzero(label[y0:y1, x0:x1] == lid))
            return _Mark(cls, lid, n, n, (y0, y1, x0, x1), False) if n and lid != _OCCLUDER else None
        return self._commit(label, lid, target, bx0, by0, cls, cut=True)

    def _commit(
        self, label: np.ndarray, lid: int, local: np.ndarray, bx0: int, by0: int, cls: str, cut: bool, circle=None
    ) -> _Mark | None:
        """Copy the in-image part of a full-silhouette mask into the label buffer."""
        h, w = label.shape
        x0, y0 = max(0, bx0), max(0, by0)
        x1, y1 = min(w, bx0 + local.shape[1]), min(h, by0 + local.shape[0])
        if x1 <= x0 or y1 <= y0:
            return None
        part = local[y0 - by0 : y1 - by0, x0 - bx0 : x1 - bx0]
        inside = int(np.count_nonzero(part))
        if inside == 0:
            return None
        cv2.copyTo(np.full(part.shape, lid, np.uint8), part, label[y0:y1, x0:x1])
        if lid == _OCCLUDER:
            return None
        return _Mark(cls, lid, int(np.count_nonzero(local)), inside, (y0, y1, x0, x1), cut, circle)

    def _fill(self, canvas: np.ndarray, uv: np.ndarray, colour: tuple) -> None:
        if len(uv) >= 3:
            cv2.fillConvexPoly(canvas, _fixed(uv, canvas.shape[1]), colour, cv2.LINE_AA, 4)

    def _shade(self, albedo: np.ndarray, normals: np.ndarray) -> np.ndarray:
        return np.minimum(albedo * self.look.irradiance(normals) * 255.0, 255.0)  # irradiance >= 0

    def _robot_parts(self, world: World, index: int, detail: int) -> _RobotParts:
        """Camera-independent drawing data of a robot at this step, shared by both cameras."""
        if self._robot_cache[0] != world.time:
            self._robot_cache = (world.time, {})
        cache = self._robot_cache[1]
        if (index, detail) not in cache:
            mesh = world.mesh(index, detail)
            corners, materials, head = mesh.corners, mesh.materials, mesh.head
            if index == 0:  # the observer sees only its own legs and feet
                keep = np.flatnonzero(corners[:, :, 2].max(1) < 0.32)
                corners, materials, head = corners[keep], [materials[k] for k in keep], None
            jersey = self.albedo[f"jersey{world.robots[index].team}"]
            albedo = np.stack([jersey if m == "jersey" else self.albedo[m] for m in materials])
            normals = np.stack([sign * mesh.rot[:, axis] for axis in range(3) for sign in (1.0, -1.0)])  # _FACES order
            colours = [(*c, 255) for row in self._shade(albedo[:, None, :], normals[None]).tolist() for c in row]
            head_colours = ()
            if head is not None:  # shaded as seen from the observer, whose two cameras are close
                observer = np.array([world.robots[0].pos[0], world.robots[0].pos[1], NECK_HEIGHT])
                to_obs = (observer - head.center) / max(1e-6, _length(observer - head.center))
                lit = to_obs + self.look.light_dir
                shading = (("shell", to_obs), ("shell", lit / max(1e-6, _length(lit))), ("face", to_obs))
                head_colours = tuple((*self._shade(self.albedo[m], n).tolist(), 255) for m, n in shading)
            cache[(index, detail)] = _RobotParts(
                corners, corners[:, _FACES[:, 0]], corners.mean(1), normals, colours, head, head_colours
            )
        return cache[(index, detail)]

    def _robot(self, canvas, label, lid: int, cam: Camera, world: World, index: int) -> _Mark | None:
        """Boxes shaded per face (Lambert + hemisphere ambient) plus a spherical head; distant
        robots use coarser models. The observer itself (index 0) contributes only its legs."""
        robot = world.robots[index]
        if index == 0:
            if not _in_view(cam, np.array([robot.pos[0], robot.pos[1], 0.15]), 0.25):
                return None
            detail = 0
        else:
            detail = _detail(cam, _length(np.array([robot.pos[0], robot.pos[1], 0.29]) - cam.pos))
        parts = self._robot_parts(world, index, detail)
        pc = (parts.corners - cam.pos) @ cam.rot.T
        z = pc[..., 2]
        if not (z >= _NEAR).any():
            return None
        h, w = label.shape
        order = np.argsort(-((parts.centres - cam.pos) ** 2).sum(1))
        facing = ((cam.pos - parts.face_points) * parts.normals).sum(-1)[order] > 0  # any face vertex will do
        rows, faces = np.nonzero(facing)
        boxes = order[rows]  # visible faces, far to near
        if (z >= _NEAR).all():
            quads = cam.project(pc)[:, _FACES][boxes, faces]  # (M, 4, 2)
            fixed = list(_fixed(quads, w))
            points = quads.reshape(-1, 2)
        else:  # some box reaches behind the camera: clip face by face
            polys = [_project_poly(cam, pc[b, _FACES[f]]) for b, f in zip(boxes, faces)]
            keep = [k for k, p in enumerate(polys) if len(p) >= 3]
            boxes, faces, polys = boxes[keep], faces[keep], [polys[k] for k in keep]
            fixed = [_fixed(p, w) for p in polys]
            points = np.vstack(polys) if polys else np.zeros((0, 2))
        circle = self._head_circle(cam, parts.head) if parts.head is not None else None
        if circle is not None:
            u, v, r = circle
            points = np.vstack([points, [u - r, v - r], [u + r, v + r]])
        if not len(points):
            return None
        lo, hi = points.min(0), points.max(0)
        if hi[0] < 0 or hi[1] < 0 or lo[0] > w or lo[1] > h:
            return None
        colours = parts.colours
        for key, pts in zip((boxes * 6 + faces).tolist(), fixed):
            cv2.fillConvexPoly(canvas, pts, colours[key], cv2.LINE_AA, 4)
        if circle is not None:
            self._draw_head(canvas, cam, parts, circle)
        return self._silhouette(label, lid, fixed, (lo, hi), [circle] if circle else [], "robot")

    def _head_circle(self, cam: Camera, head: Sphere) -> tuple[float, float, float] | None:
        c = cam.to_cam(head.center)
        d = _length(c)
        if c[2] <= head.radius or d <= head.radius * 1.05:
            return None
        u, v = (float(x) for x in cam.project(c))
        return u, v, cam.f * head.radius / math.sqrt(d * d - head.radius**2)

    def _draw_head(self, canvas, cam: Camera, parts: _RobotParts, circle: tuple[float, float, float]) -> None:
        """Shaded sphere (a lit cap offset towards the light) with the dark face plate on the
        side the robot looks to."""
        u, v, r = circle
        w = canvas.shape[1]
        head = parts.head
        base, lit, face = parts.head_colours
        cv2.circle(canvas, tuple(_fixed(np.array([u, v]), w).tolist()), int(round(r * _SUB)), base, -1, cv2.LINE_AA, 4)
        lc = cam.rot @ self.look.light_dir
        norm = math.hypot(lc[0], lc[1])
        if norm > 1e-3:
            centre = np.array([u + 0.3 * r * lc[0] / norm, v + 0.3 * r * lc[1] / norm])
            cv2.circle(canvas, tuple(_fixed(centre, w).tolist()), int(round(0.62 * r * _SUB)), lit, -1, cv2.LINE_AA, 4)
        facing = float(head.forward @ (cam.pos - head.center)) / _length(cam.pos - head.center)
        if facing > 0.1:
            fc = cam.to_cam(head.center + head.forward * head.radius * 0.55 - np.array([0, 0, 0.1 * head.radius]))
            if fc[2] > _NEAR:
                axes = (int(round(0.62 * r * _SUB * (0.4 + 0.6 * facing))), int(round(0.38 * r * _SUB)))
                centre = tuple(_fixed(cam.project(fc), w).tolist())
                cv2.ellipse(canvas, centre, axes, 0.0, 0, 360, face, -1, cv2.LINE_AA, 4)

    def _cylinder(
        self, canvas, label, lid: int, cam: Camera, p0: np.ndarray, p1: np.ndarray, radius: float
    ) -> _Mark | None:
        """A white cylinder as shaded strips over its visible half; its outline is the
        silhouette. Without a label buffer it is drawn but not labelled (the crossbar)."""
        axis = p1 - p0
        view = cam.pos - (p0 + p1) / 2
        e1 = _cross(axis, view)
        if _length(e1) < 1e-9:
            return None
        e1 /= _length(e1)
        e2 = _cross(e1, axis)
        e2 /= _length(e2)
        if e2 @ view < 0:
            e2 = -e2
        strips = min(8, max(2, int(cam.f * radius / _length(view) / 2)))
        ang = np.linspace(-np.pi / 2, np.pi / 2, strips + 1)
        ring = np.cos(ang)[:, None] * e2 + np.sin(ang)[:, None] * e1
        pc = cam.to_cam(np.concatenate([p0 + radius * ring, p1 + radius * ring]))
        if (pc[:, 2] < _NEAR).all():
            return None
        n = strips + 1
        mid = (ang[:-1] + ang[1:]) / 2
        colours = self._shade(self.albedo["post"], np.cos(mid)[:, None] * e2 + np.sin(mid)[:, None] * e1).tolist()
        k = np.arange(strips)
        quads = np.stack([k, n + k, n + 1 + k, 1 + k], 1)  # strip k between rim points k and k + 1
        w = canvas.shape[1]
        if (pc[:, 2] >= _NEAR).all():
            uv = cam.project(pc)
            for pts, colour in zip(_fixed(uv[quads], w), colours):
                cv2.fillConvexPoly(canvas, pts, (*colour, 255), cv2.LINE_AA, 4)
            outline = uv[[0, n, 2 * n - 1, n - 1]]
        else:
            for q, colour in zip(quads, colours):
                self._fill(canvas, _project_poly(cam, pc[q]), (*colour, 255))
            outline = _project_poly(cam, pc[[0, n, 2 * n - 1, n - 1]])
        if label is None or len(outline) < 3:
            return None
        extent = (outline.min(0), outline.max(0))
        return self._silhouette(label, lid, [_fixed(outline, canvas.shape[1])], extent, [], "goalpost")

    def _net_segments(self, sx: float) -> np.ndarray:
        """Goal frame and net behind the goal line as 3D segments (S, 2, 3)."""
        xg = goal_posts()[0 if sx < 0 else 2][0]
        xb = xg + sx * GOAL_DEPTH
        yg = GOAL_INNER_WIDTH / 2 + GOAL_POST_RADIUS
        segs = [((xb, y, 0.0), (xb, y, GOAL_HEIGHT)) for y in np.arange(-yg, yg + 1e-6, 0.1)]
        for z in np.arange(0.0, GOAL_HEIGHT + 1e-6, 0.1):
            segs.append(((xb, -yg, z), (xb, yg, z)))
            segs += [((xg, y, z), (xb, y, z)) for y in (-yg, yg)]
        segs += [((x, y, 0.0), (x, y, GOAL_HEIGHT)) for x in np.linspace(xg, xb, 5) for y in (-yg, yg)]
        return np.array(segs)

    def _net(self, canvas, cam: Camera, sx: float) -> None:
        """The net as thin anti-aliased lines (drawn, not labelled)."""
        pc = (self.nets[sx] - cam.pos) @ cam.rot.T
        za, zb = pc[:, 0, 2], pc[:, 1, 2]
        keep = (za >= _NEAR) | (zb >= _NEAR)
        pc, za, zb = pc[keep], za[keep], zb[keep]
        t = np.clip((_NEAR - za) / np.where(np.abs(zb - za) > 1e-12, zb - za, 1.0), 0.0, 1.0)[:, None]
        cut = pc[:, 0] + t * (pc[:, 1] - pc[:, 0])
        a = np.where((za < _NEAR)[:, None], cut, pc[:, 0])
        b = np.where((zb < _NEAR)[:, None], cut, pc[:, 1])
        pts = _fixed(cam.project(np.stack([a, b], 1)), canvas.shape[1])
        colour = (*self._shade(self.albedo["net"], np.array([-sx, 0.0, 0.0])).tolist(), 255)
        cv2.polylines(canvas, list(pts), False, colour, 1, cv2.LINE_AA, 4)

    def _ball(
        self, canvas, label, lid: int, cam: Camera, prev_cam: Camera, world: World, prev_ball: np.ndarray, dt: float
    ) -> _Mark | None:
        """Shaded truncated-icosahedron ball, supersampled when small, blurred by its own image
        motion (the camera's share is added to the whole image later)."""
        ball = world.ball
        c = cam.to_cam(ball.center)
        d = _length(c)
        if c[2] <= BALL_RADIUS or d <= BALL_RADIUS * 1.05:
            return None
        h, w = canvas.shape[:2]
        cx, cy = (float(x) for x in cam.project(c))
        r = cam.f * BALL_RADIUS / math.sqrt(d * d - BALL_RADIUS**2)
        if cx + r <= 0 or cx - r >= w or cy + r <= 0 or cy - r >= h:
            return None
        # The truth: pixel centres strictly inside the full circle.
        fx0, fx1 = int(math.floor(cx - r)), int(math.ceil(cx + r))
        fy0, fy1 = int(math.floor(cy - r)), int(math.ceil(cy + r))
        disc = ((np.arange(fx0, fx1) + 0.5 - cx)[None, :] ** 2 + (np.arange(fy0, fy1) + 0.5 - cy)[:, None] ** 2) < r * r
        expo = self.look.exposure_s / dt
        axis_point = cam.pos + 3.0 * cam.rot[2]
        camera_motion = cam.project(cam.to_cam(axis_point)) - prev_cam.project(prev_cam.to_cam(axis_point))
        prev_c = prev_cam.to_cam(prev_ball)
        if prev_c[2] > _NEAR:
            motion = (np.array([cx, cy]) - prev_cam.project(prev_c) - camera_motion) * expo
        else:
            motion = np.zeros(2)
        motion = np.clip(motion, -3 * r - 4, 3 * r + 4)
        pad = int(math.ceil(np.abs(motion).max() / 2)) + 1
        sx0, sx1 = max(0, fx0 - pad), min(w, fx1 + pad)
        sy0, sy1 = max(0, fy0 - pad), min(h, fy1 + pad)
        # Small balls are supersampled; from 10 px on the silhouette gets analytic coverage.
        ss = 4 if r < 5 else 2 if r < 10 else 1
        xs = (sx0 + (np.arange((sx1 - sx0) * ss) + 0.5) / ss - cx) / r
        ys = (sy0 + (np.arange((sy1 - sy0) * ss) + 0.5) / ss - cy) / r
        rho2 = xs[None, :] ** 2 + ys[:, None] ** 2
        edge = 1.0 + (0.5 / r if ss == 1 else 0.0)
        iy, ix = np.nonzero(rho2 < edge * edge)
        sprite = np.zeros((len(ys), len(xs), 4), np.float32)  # premultiplied RGB + coverage
        if len(iy):
            dx, dy = xs[ix], ys[iy]
            rho = np.minimum(np.sqrt(dx * dx + dy * dy), 1.0)
            # Exact ray/sphere intersection in the plane of the centre ray (from distance d the
            # visible cap is smaller than a hemisphere), with tan(beta) = rho * tan(alpha).
            tb = rho * (BALL_RADIUS / math.sqrt(d * d - BALL_RADIUS**2))
            cb = 1.0 / np.sqrt(1.0 + tb * tb)
            sb = tb * cb
            t = d * cb - np.sqrt(np.maximum(BALL_RADIUS**2 - (d * sb) ** 2, 0.0))
            wdir = c / d
            ex = np.array([1.0, 0.0, 0.0]) - wdir[0] * wdir
            ex /= _length(ex)
            ey = _cross(wdir, ex)
            # Basis vectors in world coordinates, so normals come out in the world frame.
            ex, ey, wdir = ex @ cam.rot, ey @ cam.rot, wdir @ cam.rot
            radial = t * sb / BALL_RADIUS / np.maximum(rho, 1e-9)
            along = ((t * cb - d) / BALL_RADIUS)[:, None]
            n_world = ((radial * dx)[:, None] * ex + (radial * dy)[:, None] * ey + along * wdir).astype(np.float32)
            black = np.argmax(n_world @ (ball.orient @ _PATTERN).astype(np.float32), axis=1) < 12
            albedo = np.where(black, 0.05, 0.88).astype(np.float32)[:, None]
            if ss == 1:
                coverage = np.clip(r * (1.0 - np.sqrt(rho2[iy, ix])) + 0.5, 0.0, 1.0).astype(np.float32)[:, None]
            else:
                coverage = np.ones((len(iy), 1), np.float32)
            sprite[iy, ix, :3] = albedo * self.look.irradiance(n_world).astype(np.float32) * (255.0 * coverage)
            sprite[iy, ix, 3:] = coverage
        hs, ws = sy1 - sy0, sx1 - sx0
        if ss > 1:
            sprite = sprite.reshape(hs, ss, ws, ss, 4).mean((1, 3))
        sprite = _motion_blur(sprite, float(motion[0]), float(motion[1]), cv2.BORDER_CONSTANT)
        roi = canvas[sy0:sy1, sx0:sx1, :3]
        roi[:] = np.clip(roi * (1.0 - sprite[..., 3:]) + sprite[..., :3], 0, 255).astype(np.uint8)
        cut = cx - r < 0 or cy - r < 0 or cx + r > w or cy + r > h
        return self._commit(label, lid, disc.astype(np.uint8), fx0, fy0, "ball", cut, (cx, cy, r))


# ---------------------------------------------------------------------------- public API


def _streams(seed: int, environment: str) -> list[np.random.Generator]:
    """Independent generators for game, appearance, textures and per-frame noise; stable
    across runs and Python versions (crc32 of the name, not hash())."""
    ss = np.random.SeedSequence([int(seed) % (1 << 63), zlib.crc32(environment.encode("utf-8"))])
    return [np.random.default_rng(s) for s in ss.spawn(4)]


def simulate_sequence(
    seed: int,
    environment: str,
    n_frames: int,
    *,
    upper_size: tuple[int, int] = (640, 480),
    lower_size: tuple[int, int] = (320, 240),
    fps: float = 30.0,
) -> Iterator[tuple[SimFrame, SimFrame]]:
    """Yields (upper, lower) for each of n_frames time steps; deterministic for (seed,
    environment, sizes)."""
    if environment not in ENVIRONMENTS:
        raise ValueError(f"unknown environment {environment!r}; expected one of {ENVIRONMENTS}")
    if n_frames < 0:
        raise ValueError(f"n_frames must be >= 0, got {n_frames}")
    if fps <= 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    return _generate(seed, environment, n_frames, tuple(upper_size), tuple(lower_size), float(fps))


def _generate(
    seed: int, environment: str, n_frames: int, upper_size, lower_size, fps: float
) -> Iterator[tuple[SimFrame, SimFrame]]:
    game_rng, look_rng, tex_rng, frame_rng = _streams(seed, environment)
    look = _sample_look(environment, look_rng)
    margin = (float(look_rng.uniform(0.4, 1.4)), float(look_rng.uniform(0.4, 1.4)))
    world = World(game_rng, (CARPET_HALF[0] + margin[0], CARPET_HALF[1] + margin[1]))
    sizes = {"upper": upper_size, "lower": lower_size}
    intrinsics = {  # focal length scale and principal point offset of each camera
        name: (1.0 + float(look_rng.normal(0.0, 0.01)), tuple(look_rng.normal(0.0, 2.0, 2) * size[0] / 640))
        for name, size in sizes.items()
    }
    start_ms = 10_000 + int(look_rng.integers(0, 600_000))
    renderer = _Renderer(tex_rng, frame_rng, look, world, sizes)
    dt = 1.0 / fps

    def cameras() -> dict[str, Camera]:
        return {name: world.camera(name, *size, *intrinsics[name]) for name, size in sizes.items()}

    world.step(dt)  # one step of history for the motion blur of the first frame
    prev_cams, prev_ball = cameras(), world.ball.center
    for index in range(n_frames):
        world.step(dt)
        cams = cameras()
        stamp = start_ms + int(round(index * 1000.0 / fps))
        frames = []
        for name in ("upper", "lower"):
            rgb, objects = renderer.render(cams[name], prev_cams[name], world, prev_ball, dt)
            frames.append(SimFrame(name, index, stamp, rgb, objects))
        prev_cams, prev_ball = cams, world.ball.center
        yield frames[0], frames[1]
