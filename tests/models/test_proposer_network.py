"""The ball proposer: targets, loss, decoding and augmentation on fixtures with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.models.proposer import (
    STRIDE,
    BallProposer,
    ProposalTask,
    ProposerConfig,
    augment_frames,
    focal_loss,
    heatmap_targets,
    peaks,
)

NAN = float("nan")


def test_the_map_has_one_cell_per_stride_and_four_channels():
    proposer = BallProposer(ProposerConfig(input_size=(64, 48)))
    out = proposer(torch.zeros(2, 3, 48, 64, dtype=torch.uint8))
    assert out.shape == (2, 4, 48 // STRIDE, 64 // STRIDE)
    # The prior: no ball anywhere (sigmoid(-4.6) ~ 0.01) before any training.
    assert torch.sigmoid(out[:, 0]).max() < 0.05


def test_config_rejects_sizes_the_grid_cannot_take():
    with pytest.raises(ValueError, match="multiples of 16"):
        ProposerConfig(input_size=(100, 48))
    assert ProposerConfig.from_dict(ProposerConfig().to_dict()) == ProposerConfig()
    with pytest.raises(ValueError, match="unknown proposer config keys"):
        ProposerConfig.from_dict({"depth": 3})


def test_targets_mark_the_centre_cell_with_offset_and_log_radius():
    balls = torch.tensor([[[20.0, 13.0, 4.0], [NAN, NAN, NAN]]])
    t = heatmap_targets(balls, (4, 5))
    assert t["centre"].sum() == 1 and t["centre"][0, 1, 2]  # 20 // 8 = 2, 13 // 8 = 1
    assert t["heat"][0, 1, 2] == 1.0
    assert torch.allclose(t["reg"][0, :, 1, 2], torch.tensor([20 / 8 - 2, 13 / 8 - 1, math.log(4.0)]))
    # The Gaussian around it: sd max(r / 3, half a cell) = 4 px; the cell (0, 2) has its centre at (20, 4).
    assert t["heat"][0, 0, 2] == pytest.approx(math.exp(-(4.0 - 13.0) ** 2 / (2 * 4.0 ** 2)), rel=1e-5)
    assert t["heat"].max() <= 1.0


def test_cells_beside_a_near_balls_centre_regress_its_centre_and_size():
    t = heatmap_targets(torch.tensor([[[20.0, 13.0, 24.0]]]), (4, 5))
    # The cell right of the centre (centre at (28, 12)): Gaussian sd 8, exp(-65 / 128) = 0.60 >= 0.5.
    assert t["regress"][0, 1, 3] and not t["centre"][0, 1, 3]
    assert torch.allclose(t["reg"][0, :, 1, 3], torch.tensor([20 / 8 - 3, 13 / 8 - 1, math.log(24.0)]))
    assert not t["regress"][0, 3, 4]  # far from the centre: no regression target
    maps = torch.cat([torch.full((1, 1, 4, 5), -8.0), t["reg"]], 1)
    maps[0, 0, 1, 3] = 8.0  # the peak one cell off still decodes to the ball
    circles, _ = peaks(maps, 1)
    assert torch.allclose(circles[0, 0], torch.tensor([20.0, 13.0, 24.0]), atol=1e-4)


def test_a_shared_cell_regresses_the_nearer_ball_and_no_ball_is_no_target():
    balls = torch.tensor([[[9.0, 9.0, 2.0], [10.0, 10.0, 6.0]]])
    t = heatmap_targets(balls, (2, 2))
    assert t["centre"].sum() == 1
    assert t["reg"][0, 2, 1, 1] == pytest.approx(math.log(6.0))
    empty = heatmap_targets(torch.full((1, 2, 3), NAN), (2, 2))
    assert empty["heat"].sum() == 0 and not empty["centre"].any()


def test_a_ball_cut_by_the_frame_edge_is_held_by_the_edge_cell_nearest_its_centre():
    """Centre 3 px left of and 4 px below the frame (a ball at a robot's feet in the lower
    camera): its target is the bottom-left cell, whose offset reaches past the cell, so the
    peak there decodes to the true centre; without it the visible part would train as background."""
    rows, cols = 3, 4
    ball = torch.tensor([[[-3.0, rows * STRIDE + 4.0, 10.0]]])
    t = heatmap_targets(ball, (rows, cols))
    assert t["centre"].sum() == 1 and t["centre"][0, rows - 1, 0]
    assert torch.allclose(t["reg"][0, :, rows - 1, 0], torch.tensor([-3.0 / STRIDE, 4.0 / STRIDE + 1, math.log(10.0)]))
    maps = torch.cat([torch.where(t["centre"], 8.0, -8.0)[:, None], t["reg"]], 1)
    circles, _ = peaks(maps, 1)
    assert torch.allclose(circles[0, 0], ball[0, 0], atol=1e-4)


def test_focal_loss_is_low_for_the_right_map_and_high_for_the_wrong_one():
    heat = heatmap_targets(torch.tensor([[[20.0, 13.0, 4.0]]]), (4, 5))["heat"]
    right = torch.where(heat >= 1, torch.tensor(6.0), torch.tensor(-6.0))
    wrong = -right
    assert focal_loss(right, heat) < 0.01 < 1.0 < focal_loss(wrong, heat)
    # Exact value on one positive cell: -(1 - p)^2 log p.
    one = torch.ones(1, 1, 1)
    p = torch.sigmoid(torch.tensor(0.3))
    assert focal_loss(torch.full((1, 1, 1), 0.3), one) == pytest.approx(float(-(1 - p) ** 2 * torch.log(p)), rel=1e-5)


def test_peaks_decode_the_targets_back_to_the_balls():
    balls = torch.tensor([[[20.0, 13.0, 4.0], [50.0, 33.0, 9.0]]])
    t = heatmap_targets(balls, (6, 8))
    maps = torch.cat([torch.where(t["heat"] >= 1, 8.0, -8.0)[:, None], t["reg"]], 1)
    circles, prob = peaks(maps, 2)
    found = sorted(circles[0].tolist())
    assert np.allclose(found, [[20.0, 13.0, 4.0], [50.0, 33.0, 9.0]], atol=1e-4)
    assert (prob > 0.99).all()
    # More peaks asked for than cells: every cell, no error.
    assert peaks(maps, 1000)[0].shape == (1, 48, 3)


def test_augmented_balls_follow_their_pixels():
    """A bright disc drawn into a dark frame is still under its (moved, scaled) label after the
    zoom and flip: the brightest pixel of the view lies at the transformed centre."""
    h, w = 96, 128
    frames = torch.zeros(8, 3, h, w)
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    frames[:, :, ((xx - 40) ** 2 + (yy - 30) ** 2) <= 36] = 255.0
    balls = torch.tensor([[40.5, 30.5, 6.0]]).repeat(8, 1, 1)
    g = torch.Generator().manual_seed(3)
    out, moved = augment_frames(frames, balls, g, zoom=(0.6, 1.5), gain=(1.0, 1.0), shift=0.0)
    assert out.is_contiguous(memory_format=torch.channels_last)  # the layout the proposer trains in
    for i in range(8):
        cx, cy, r = moved[i, 0].tolist()
        if not math.isfinite(cx):
            assert not (out[i] > 200).any()  # the disc left the view along with its label
            continue
        if not (0 <= cx < w and 0 <= cy < h):
            continue  # cut by the view's edge: the next test
        mask = out[i, 0] > 127
        ys, xs = torch.nonzero(mask, as_tuple=True)
        assert abs(xs.float().mean().item() + 0.5 - cx) < 1.5 and abs(ys.float().mean().item() + 0.5 - cy) < 1.5
        assert abs(math.sqrt(mask.sum().item() / math.pi) - r) < 1.5


def test_a_ball_cut_by_the_views_edge_keeps_its_label_while_any_of_it_shows():
    """A disc whose centre lies 2 px left of the frame: through flips and zooms its label stays
    exactly while some of its pixels are in the view, and disappears with the last of them."""
    h, w = 96, 128
    frames = torch.zeros(32, 3, h, w)
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    frames[:, :, ((xx + 1.5) ** 2 + (yy + 0.5 - 40) ** 2) <= 64] = 255.0
    balls = torch.tensor([[-2.0, 40.0, 8.0]]).repeat(32, 1, 1)
    out, moved = augment_frames(frames, balls, torch.Generator().manual_seed(0), zoom=(0.5, 2.0),
                                gain=(1.0, 1.0), shift=0.0)
    kept = torch.isfinite(moved[:, 0, 0])
    assert 0 < kept.sum() < 32  # both cases occur
    for i in range(32):
        visible = (out[i, 0] > 127).sum().item()
        if kept[i]:
            assert visible > 0
        else:
            assert (out[i, 0] > 200).sum().item() == 0


def test_the_task_trains_the_proposer_to_find_a_disc():
    """A few dozen steps on frames with one bright disc each: the peak lands on the disc."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    h, w = 64, 96
    yy, xx = np.mgrid[:h, :w]
    frames, balls = [], []
    for _ in range(16):
        cx, cy, r = rng.uniform(12, w - 12), rng.uniform(12, h - 12), rng.uniform(4, 8)
        img = np.full((h, w, 3), 60, np.uint8)
        img[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = 250
        frames.append(img)
        balls.append([[cx, cy, r]])
    images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)
    labels = {"balls": torch.tensor(balls, dtype=torch.float32)}
    proposer = BallProposer(ProposerConfig(input_size=(w, h)))
    task = ProposalTask(zoom_min=1.0, zoom_max=1.0)
    opt = torch.optim.Adam(proposer.parameters(), 1e-2)
    for _ in range(60):
        loss, _ = task.loss(proposer(images), task.targets(images, labels))
        opt.zero_grad()
        loss.backward()
        opt.step()
    proposer.eval()
    with torch.no_grad():
        circles, _ = peaks(proposer(images), 1)
    error = (circles[:, 0, :2] - labels["balls"][:, 0, :2]).norm(dim=1)
    assert (error < STRIDE).float().mean() >= 0.9
