"""Hard negatives: what is mined from a frame, as training data, and the final model's rounds."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline import schema
from pipeline.hard_negatives import as_patch_data, frame_miner, mine
from pipeline.inference import crop_windows
from pipeline.limits import problems_of
from pipeline.patchset import PatchesConfig
from pipeline.proposals import DetectConfig
from pipeline.study import HardNegativesConfig


class GreenScorer:
    """Ball probability = the patch's mean green; the circle always centred, a quarter of the side."""

    patch_size = 8

    def __call__(self, patches):
        prob = patches[..., 1].reshape(len(patches), -1).mean(1) / 255
        return prob.astype(np.float32), np.tile(np.float32([0.5, 0.5, 0.25]), (len(patches), 1))


def _frame():
    rgb = np.full((150, 200, 3), 100, np.uint8)  # grey: probability 0.39
    rgb[:, :100] = (0, 200, 0)                   # green half: 0.78
    rgb[20:40, 20:40] = 255                      # the labelled ball: 1.0
    return rgb


WINDOWS = np.array([[18.0, 18.0, 24.0], [40.0, 100.0, 24.0], [60.0, 10.0, 24.0], [150.0, 60.0, 24.0]])
BALL_BOX = np.array([[20.0, 20.0, 40.0, 40.0]])


def test_mined_are_the_sure_wrong_detections_strongest_first():
    rgb = _frame()
    config = HardNegativesConfig(rounds=1, threshold=0.5, per_frame=4)
    patches, origins = mine(GreenScorer(), [("f0", rgb)], {"f0": BALL_BOX}, lambda _: WINDOWS, DetectConfig(),
                            0.5, config, max_overlap=0.05)
    # The ball's window is a right detection, the grey one below the threshold: the two green ones remain.
    assert origins == ["f0", "f0"] and patches.shape == (2, 8, 8, 3)
    np.testing.assert_array_equal(patches[0], crop_windows(rgb, WINDOWS[2:3], 8)[0])  # (60, 10) scored first
    np.testing.assert_array_equal(patches[1], crop_windows(rgb, WINDOWS[1:2], 8)[0])
    # per_frame keeps the strongest; without labels the ball itself would be "wrong"
    one, _ = mine(GreenScorer(), [("f0", rgb)], {"f0": BALL_BOX}, lambda _: WINDOWS, DetectConfig(), 0.5,
                  HardNegativesConfig(threshold=0.5, per_frame=1), 0.05)
    np.testing.assert_array_equal(one, patches[:1])
    unlabelled, _ = mine(GreenScorer(), [("f0", rgb)], {}, lambda _: WINDOWS, DetectConfig(), 0.5, config, 0.05)
    assert len(unlabelled) == 3


def test_mined_patches_are_no_ball_training_data_that_concatenates():
    patches = np.random.default_rng(0).integers(0, 255, (3, 8, 8, 3), dtype=np.uint8)
    data = as_patch_data(patches, ["a", "a", "b"], 2)
    assert data.labels.tolist() == [0, 0, 0] and torch.isnan(data.xyr).all()
    assert data.conditions.tolist() == ["unknown"] * 3
    assert data.splits.tolist() == ["train"] * 3 and data.patch_ids.tolist() == ["hard2-a-0", "hard2-a-1", "hard2-b-2"]
    both = data.concat(as_patch_data(patches[:1], ["c"], 3))
    assert len(both) == 4 and both.patch_ids[-1] == "hard3-c-0"
    images, targets = both.batch(np.array([3]))
    np.testing.assert_array_equal(images[0].permute(1, 2, 0).numpy(), patches[0])
    assert targets["label"].tolist() == [0]


def test_the_frame_miner_reads_labels_and_names_its_round():
    labels = pd.DataFrame([{"frame_id": "f0", "cls": "ball", "x1": 20.0, "y1": 20.0, "x2": 40.0, "y2": 40.0,
                            "cx": 30.0, "cy": 30.0, "r": 10.0, "score": 1.0, "backend": "labels",
                            "backend_version": "1", "origin": "refined"}], columns=schema.LABELS.names)
    calls = []

    def frames():
        calls.append(1)
        return iter([("f0", _frame())])

    miner = frame_miner(frames, labels, DetectConfig(), PatchesConfig(ball_share=0.5),
                        HardNegativesConfig(threshold=0.5), generator=lambda _: WINDOWS)

    class Detector(torch.nn.Module):  # the miner wraps whatever it is given in a TorchScorer
        config = type("C", (), {"patch_size": 8})()

        def forward(self, x):
            prob = x[:, 1].flatten(1).mean(1) / 255
            return torch.logit(prob.clamp(1e-4, 1 - 1e-4)), torch.tensor([[0.5, 0.5, 0.25]]).expand(len(x), 3)

    first, second = miner(Detector(), 1), miner(Detector(), 2)
    assert len(first) == len(second) == 2 and len(calls) == 2  # the frames are read again each round
    assert first.patch_ids[0].startswith("hard1-f0") and second.patch_ids[0].startswith("hard2-f0")


@pytest.mark.parametrize("bad, message", [({"rounds": -1}, "rounds: must be >= 0"),
                                          ({"threshold": 1.0}, "threshold: must be in (0, 1)"),
                                          ({"per_frame": 0}, "per_frame: must be >= 1")])
def test_settings_out_of_range_are_named(bad, message):
    assert any(p.startswith(message) for p in problems_of(HardNegativesConfig(**bad)))
