"""Hard negatives: the windows of whole frames where the trained detector sees a ball that is not
there, on frames it learned from, as no-ball patches for one more round of training.

The sampled negatives of the patches stage (random field, robots' feet, ball-like blobs) guess
at what full-frame detection will show the model; mining asks the model itself. Each round runs
detection exactly as stage ``detect`` does (the configured candidates, the re-cut views, NMS) on
the training frames, keeps the detections of at least ``threshold`` whose window overlaps no
labelled ball beyond ``patches.max_overlap`` (the rule every negative follows), the
``per_frame`` strongest per frame, and cuts each window to the model's input as detection saw
it. The model is then trained again from its initialisation, with the same budget, on the
training patches plus every negative mined so far (bootstrapping, as Dalal and Triggs mined
pedestrians), not continued from the trained weights (docs/experiments.md).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np
import torch

from pipeline import schema, store
from pipeline.errors import InputError
from pipeline.inference import TorchScorer, crop_windows, detect_frame
from pipeline.patchset import PatchesConfig, ball_overlap, frame_balls
from pipeline.proposals import DetectConfig, make_generator
from pipeline.study import HardNegativesConfig, Miner
from pipeline.training import PatchData


def mine(scorer, frames: Iterable[tuple[str, np.ndarray]], balls: dict[str, np.ndarray], generator,
         detect: DetectConfig, ball_share: float, config: HardNegativesConfig, max_overlap: float
         ) -> tuple[np.ndarray, list[str]]:
    """uint8 patches (N, S, S, 3) of the wrong detections on (frame id, rgb) pairs and the frame
    id of each; ``balls``: per frame id its labelled balls' boxes (K, 4+: x1, y1, x2, y2, ...)."""
    patches, origins = [], []
    for frame_id, rgb in frames:
        found = detect_frame(scorer, rgb, generator(rgb), detect, ball_share)
        boxes = [(x1, y1, x2, y2, max((x2 - x1) * (y2 - y1), 1e-9))
                 for x1, y1, x2, y2 in np.asarray(balls.get(frame_id, np.zeros((0, 4))))[:, :4].tolist()]
        windows = np.stack([found["window_x"], found["window_y"], found["window_size"]], 1)
        wrong = [k for k in np.argsort(-found["score"], kind="stable")
                 if found["score"][k] >= config.threshold and ball_overlap(*windows[k], boxes) <= max_overlap]
        wrong = wrong[:config.per_frame]
        if wrong:
            patches.append(crop_windows(rgb, windows[wrong], scorer.patch_size))
            origins += [frame_id] * len(wrong)
    size = scorer.patch_size
    return (np.concatenate(patches) if patches else np.zeros((0, size, size, 3), np.uint8)), origins


def as_patch_data(patches: np.ndarray, origins: list[str], round_: int) -> PatchData:
    """Mined patches as training data: no ball, split train, ids naming the round and the frame."""
    n = len(patches)
    return PatchData(images=torch.from_numpy(np.ascontiguousarray(patches)).permute(0, 3, 1, 2),
                     labels=torch.zeros(n, dtype=torch.int64), xyr=torch.full((n, 3), float("nan")),
                     patch_ids=np.array([f"hard{round_}-{f}-{k}" for k, f in enumerate(origins)], dtype=str),
                     conditions=np.full(n, "unknown"), splits=np.full(n, "train"))


def frame_miner(frames: Callable[[], Iterable[tuple[str, np.ndarray]]], labels, detect: DetectConfig,
                patches: PatchesConfig, config: HardNegativesConfig, generator=None) -> Miner:
    """``(detector, round) -> PatchData`` of its hard negatives on ``frames()`` (called once per
    round), labelled by a LABELS table; candidates from ``generator``, else the configured one."""
    balls = {k: v[0] for k, v in frame_balls(labels).items()}
    generator = generator or make_generator(detect, patches.ball_share)

    def miner(detector, round_: int) -> PatchData:
        found, origins = mine(TorchScorer(detector), frames(), balls, generator, detect, patches.ball_share,
                              config, patches.max_overlap)
        return as_patch_data(found, origins, round_)

    return miner


def store_miner(frames_dir: Path, labels_path: Path, manifest: Path, splits: list[str], detect: DetectConfig,
                patches: PatchesConfig, config: HardNegativesConfig) -> Miner:
    """:func:`frame_miner` on the frames store's frames of ``splits`` (the split manifest's)."""
    labels = store.read_table(labels_path, schema.LABELS)
    split_of = store.frame_splits(manifest)
    frames = store.FramesStore(frames_dir)
    wanted = split_of.index[split_of.isin(splits)].tolist()
    missing = sorted(set(wanted) - set(frames.index["frame_id"]))
    if missing:
        raise InputError(manifest, f"{len(missing)} frames are not in {frames_dir} (first: {missing[0]}); "
                                   "re-run the split stage on this frames store")
    return frame_miner(lambda: ((m["frame_id"], rgb) for m, rgb in frames.frames(wanted)),
                       labels, detect, patches, config)
