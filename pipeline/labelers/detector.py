"""A trained ball detector as the pre-labeller of new logs (model in the loop, as CVAT's and
Label Studio's ML backends run one): label a few hundred frames, train, pre-label the next logs
with the detector, correct them, retrain.

Each frame goes through full-frame detection exactly as stage ``detect`` runs it (the
``detect`` section's candidates, the patch model in batches, NMS, re-centred views:
``pipeline.inference.detect_frame``); its balls become ``Detection`` boxes with their circles.
It labels balls only: robots come from another backend or from the people who correct.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.inference import detect_frame, load_scorer
from pipeline.labelers.base import Detection, file_hash
from pipeline.proposals import DetectConfig, make_generator


class DetectorLabeller:
    """``weights``: the exported ``.onnx`` model, a detector checkpoint, or a folder of a model in
    SPQR's three-file layout (their published one needs no labels of the team's); ``config``: the
    ``detect`` section (candidates, NMS, re-centring); ``ball_share``: ``patches.ball_share``."""

    name = "detector"

    def __init__(self, weights: str | Path, config: DetectConfig, ball_share: float):
        weights = Path(weights)
        if not weights.exists():
            raise InputError(weights, "no detector for prelabel.backend detector: give the exported model "
                                      "(models/ball_detector.onnx), a checkpoint or a folder of SPQR's three ONNX "
                                      "files as prelabel.weights / --weights")
        self.scorer = load_scorer(weights)
        self.generator = make_generator(config, ball_share)
        self.config = config
        self.ball_share = ball_share
        proposer = (f", proposer {Path(config.proposer).name} {file_hash(Path(config.proposer))}"
                    if config.proposals == "learned" else "")
        self.version = f"{weights.name} {file_hash(weights)}, {config.proposals} candidates{proposer}"

    def label(self, frames: Sequence[tuple[dict, np.ndarray]]) -> list[list[Detection]]:
        out = []
        for _, rgb in frames:
            height, width = rgb.shape[:2]
            found = detect_frame(self.scorer, rgb, self.generator(rgb), self.config, self.ball_share)
            out.append([Detection("ball", max(0.0, cx - r), max(0.0, cy - r), min(float(width), cx + r),
                                  min(float(height), cy + r), float(score), cx, cy, r)
                        for cx, cy, r, score in zip(found["cx"].tolist(), found["cy"].tolist(), found["r"].tolist(),
                                                    found["score"].tolist())])
        return out
