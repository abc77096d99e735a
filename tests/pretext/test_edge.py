"""Sobel edge targets: value and place on a hand-made step, normalisation bound, grayscale."""

from __future__ import annotations

import itertools

import cv2
import numpy as np
import torch

from pipeline.pretext import SOBEL_MAX, edge_targets, grayscale, sobel_magnitude
from pipeline.pretext.edge import EDGE_FLOOR


def test_step_edge_has_the_expected_value_and_location():
    patch = torch.zeros(1, 3, 32, 32)
    patch[..., 16:] = 255  # dark left half, bright right half: the step lies between columns 15 and 16
    edges = edge_targets(patch)[0, 0].numpy()
    # gx = (1 - 0) * (1 + 2 + 1) = 4 on both columns next to the step, on every row (reflected
    # border): the patch's strongest edge, so the target is 1 there.
    expected = np.zeros((32, 32), np.float32)
    expected[:, 15:17] = 1.0
    np.testing.assert_allclose(edges, expected, atol=1e-6)
    np.testing.assert_allclose(sobel_magnitude(patch[:, 0].numpy() / 255)[0], expected * 4 / SOBEL_MAX, atol=1e-6)


def test_edges_are_scaled_per_patch_but_faint_patches_are_not_stretched():
    patch = torch.zeros(2, 3, 32, 32)
    patch[0, :, :, 16:] = 40  # a dim step (contrast 40/255: gx = 0.63 > EDGE_FLOOR)
    patch[1, :, :, 16:] = 8  # a faint one (gx = 0.125 < EDGE_FLOOR)
    edges = edge_targets(patch)[:, 0].numpy()
    assert np.isclose(edges[0].max(), 1.0)
    assert np.isclose(edges[1].max(), 4 * 8 / 255 / EDGE_FLOOR, atol=1e-5)


def test_stacked_computation_equals_per_patch_cv2_sobel():
    gray = np.random.default_rng(0).random((5, 32, 32), dtype=np.float32)
    ours = sobel_magnitude(gray)
    for g, o in zip(gray, ours):
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        np.testing.assert_allclose(o, np.sqrt(gx**2 + gy**2) / SOBEL_MAX, rtol=1e-5, atol=1e-6)


def test_sobel_max_is_the_largest_possible_magnitude():
    # The magnitude is convex in the 3x3 neighbourhood, so its maximum over [0, 1]^9 is at a 0/1 corner.
    kx = np.array([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]])
    best = max(np.hypot((kx * n).sum(), (kx.T * n).sum())
               for n in (np.array(bits).reshape(3, 3) for bits in itertools.product((0, 1), repeat=9)))
    assert np.isclose(best, SOBEL_MAX)
    assert sobel_magnitude(np.random.default_rng(1).random((3, 32, 32))).max() <= 1


def test_grayscale_of_known_colours_matches_opencv():
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [200, 100, 50]], np.uint8)
    images = torch.from_numpy(colours).view(4, 3, 1, 1).expand(4, 3, 2, 2)
    gray = grayscale(images)
    assert gray.shape == (4, 1, 2, 2)
    torch.testing.assert_close(gray[:, 0, 0, 0], torch.tensor([76.245, 149.685, 29.07, 124.2]))
    opencv = cv2.cvtColor(colours[None], cv2.COLOR_RGB2GRAY)[0]
    np.testing.assert_allclose(gray[:, 0, 0, 0].numpy(), opencv, atol=0.5)


def test_edge_targets_are_reproducible():
    # OpenCV's multi-threaded filter rounds differently from call to call on large stacks.
    images = torch.rand(256, 3, 32, 32, generator=torch.Generator().manual_seed(0)) * 255
    first = edge_targets(images)
    assert all(torch.equal(first, edge_targets(images)) for _ in range(10))
