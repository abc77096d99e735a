"""Where the detector stands on real NAO frames: the pipeline's recipe against a plain reference.

    python benchmarks/real_frames.py [--data ../shared/data/spl-roboeireann] [--folds 5] [--seeds 0 1]
                                     [-S section.key=value ...] [--no-reference] [--no-detect]
                                     [--candidates-only] [--published DIR | --no-published]
                                     [--published-only] [--inits random edge ... spqr]
                                     [--fractions 0.1 0.25 1.0 [--curve PNG]]

Grouped k-fold over the labelled frames (grouped by sequence, the image name without its trailing
number: no sequence is in both the training and the test frames of a fold). Per fold and seed,
in the same run:

* **pipeline**: the README's recipe for real images (``params.yaml`` with ``REAL_RECIPE``, then
  any ``-S`` overrides, as ``dvc exp run -S``):
  frames and labels read as ``extract`` / ``import-labels`` read them, training patches cut by
  the patches stage's code, a val split of whole sequences dealt out by the split stage's
  ``assign`` (``split.fractions`` train : val), and the final stage's model (random init,
  trained on ``finetune.final_splits``, then its hard-negative rounds), the model ``export`` deploys;
* **reference**: a plain PyTorch script written independently of the pipeline (its own model of
  the same architecture with BatchNorm, its own patch sampler and loop: AdamW, one-cycle LR, 30
  epochs, 4 crops per labelled ball, 8 negatives per frame incl. robots' feet).

* **spqr published**: SPQR's deployed three-file model (``--published``, by default
  ``../shared/models/spqr-2024``) as it is, no training: grey patches as their robot feeds them
  (``pipeline.spqr.SpqrScorer``), once per fold.
  With ``--inits ... spqr`` the same model is also fine-tuned by the recipe (``pipeline spqr``:
  ``python -m pipeline import-spqr`` reads it into the detector, grey, SPQR's layout).
* **NAME spqr-files** (``--spqr-files``): each deployable model above as ``export`` writes it for
  SPQR's robots, its three ONNX files run in ONNX Runtime on grey float 0..255 patches
  (``pipeline.spqr.SpqrScorer``): what a team's robot computes, not our reading of it.
* **pipeline NAME** (``--variant NAME SECTION.KEY=VALUE ...``): the recipe with those overrides
  on top, e.g. ``--variant grey pretext.model.input=grey``; compared with the recipe per fold and
  seed.
* **RECIPE NAME** (``--detect-variant NAME detect.KEY=VALUE ...``): every model above (trained
  once) detecting again with those ``detect`` settings, e.g. ``--detect-variant w16
  detect.max_candidates=16``: what a cheaper detect path costs in accuracy, the weights unchanged.

* **label efficiency** (``--fractions``): per fold, that fraction of the training sequences is
  labelled (nested sets: a prefix of one seeded order) and the other training frames are the
  unlabelled pool, pseudo-labelled as stage ``prelabel`` labels them (the few-labels recipe,
  ``FEW_LABELS``: SPQR's published model, which needs no labels of the team's). As the recipe's
  stages do, the proposer, the pretext tasks, MAML and fine-tuning (``finetune.pseudo_labels``)
  learn from the labelled and the pseudo-labelled frames; the val split and the hard negatives
  from the labelled frames only. Each row is ``NAME @FRACTION``;
  the differences to random pair the same fold, seed and fraction; ``--curve`` is the PNG of F1
  and mAP against the labelled frames, one line per init (SPQR's published model flat).

All are scored on the test frames' patches cut with one fixed protocol (``protocol_patches``:
per ball two windows of side 1.2-2x its diameter, centre shifted up to 0.2 side; per frame
four random crops away from balls and one at each labelled robot's feet): accuracy, ball F1,
mean circle IoU, patch AP@0.5 and mAP@0.70:0.95 (``pipeline.metrics.summarize``); and full-frame
``detect`` on the test frames (the configured proposals, NMS, re-centring): AP@0.5 and
mAP@0.70:0.95 (``pipeline.frame_eval.frame_ap``), and the ball F1 of its detections at
``prelabel.score_threshold`` (circle IoU >= 0.5): the model as the pre-labeller of new frames
(``prelabel.backend: detector``). Prints each fold and the mean and spread (sd over
fold x seed runs).

Everything trains with the numeric paths pinned as every ``python -m pipeline`` command pins them
(``pipeline.numerics``), so the figures are the same on any x86-64 CPU with AVX2.

Per fold the proposer is trained as stage ``proposer`` trains it, on the fold's training frames
(its train / val frames those of the patches), and both candidate generators are scored on the
test frames: coverage (a window holds the ball's centre at a trained scale,
``pipeline.metrics.window_coverage``) per radius bin and cause of miss, pooled over the folds.
With ``detect.proposals: learned`` both recipes' full-frame detection uses the fold's proposer.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import shutil
import sys
import tempfile
import time
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import numerics  # noqa: E402

numerics.pin()  # before torch starts: trained as `python -m pipeline` trains, the same on any x86-64 CPU

import cv2  # noqa: E402
import pandas as pd  # noqa: E402
import torch  # noqa: E402
import yaml  # noqa: E402
from torch import nn  # noqa: E402

from pipeline import finetune as finetune_stage  # noqa: E402
from pipeline import metrics  # noqa: E402
from pipeline.detect import detect_frames  # noqa: E402
from pipeline.frame_eval import FrameTruth, frame_ap, frame_outcomes  # noqa: E402
from pipeline.frames import iter_frames  # noqa: E402
from pipeline.hard_negatives import frame_miner  # noqa: E402
from pipeline.import_spqr import import_spqr  # noqa: E402
from pipeline.inference import TorchScorer  # noqa: E402
from pipeline.labels import RefineConfig  # noqa: E402
from pipeline.models import BallDetector, load_checkpoint, load_into_detector, load_proposer  # noqa: E402
from pipeline.maml import load_config as maml_config  # noqa: E402
from pipeline.maml import maml_stage  # noqa: E402
from pipeline.params import build, load_section, set_setting  # noqa: E402
from pipeline.labelers.base import Labeller  # noqa: E402
from pipeline.prelabel import PrelabelConfig, label_frames, make_labeller  # noqa: E402
from pipeline.patchset import PatchesConfig, cut_frame, frame_balls, frame_robots  # noqa: E402
from pipeline.proposals import ClassicalProposals, DetectConfig, LearnedProposals  # noqa: E402
from pipeline.proposer import coverage, frame_circles, train_proposer  # noqa: E402
from pipeline.proposer import load_config as proposer_config  # noqa: E402
from pipeline.reporting.figures import plot_label_efficiency  # noqa: E402
from pipeline.schema import UNLABELLED  # noqa: E402
from pipeline.pretrain import load_config as pretrain_config  # noqa: E402
from pipeline.pretrain import pretrain  # noqa: E402
from pipeline.split import SplitConfig, assign, group_keys  # noqa: E402
from pipeline.spqr import SpqrModel, SpqrScorer  # noqa: E402
from pipeline.targets import robot_problems, write_spqr_folder  # noqa: E402
from pipeline.training import FrameData, PatchData  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATA = ROOT.parent / "shared" / "data" / "spl-roboeireann"
DEFAULT_PUBLISHED = ROOT.parent / "shared" / "models" / "spqr-2024"
PATCH = 32
# What the README's recipe for real images sets on top of params.yaml (the demo's budget is smaller).
REAL_RECIPE = ("finetune.train.steps=1500", "maml.holdout=[]")
# What the README's few-labels recipe sets on top (and prelabel.weights: the published model's folder).
FEW_LABELS = ("prelabel.backend=detector", "refine.keep_unreviewed=true")
PATCH_METRICS = ("accuracy", "precision", "recall", "f1", "iou", "ap50", "map_70_95")
FRAME_METRICS = ("frame_ap50", "frame_map_70_95", "prelabel_f1")


# ------------------------------------------------------------------------------------ data
def load_set(data: Path, refine: RefineConfig):
    """(frames {frame id: rgb}, index table, labels table, sequence of each frame id)."""
    truth = FrameTruth(data / "labels", refine)
    frames, metas = {}, []
    for meta, rgb in truth.follow(iter_frames([data / "images"])):
        frames[meta["frame_id"]] = rgb
        metas.append(meta)
    index = pd.DataFrame(metas)
    labelled = set(truth.labelled_frames(index["frame_id"]))
    index = index[index["frame_id"].isin(labelled)].reset_index(drop=True)
    groups = dict(zip(index["frame_id"], group_keys(index, "sequence")))
    return frames, index, truth.table(), groups


def grouped_folds(groups: dict[str, str], k: int, seed: int = 0) -> list[list[str]]:
    """Frame ids of each of ``k`` test folds: whole sequences, the largest first into the fold
    with the fewest frames (seeded order among equal sizes)."""
    by_group: dict[str, list[str]] = {}
    for frame_id, group in sorted(groups.items()):
        by_group.setdefault(group, []).append(frame_id)
    names = sorted(by_group)
    order = np.random.default_rng(seed).permutation(len(names))
    names = sorted((names[i] for i in order), key=lambda g: -len(by_group[g]))
    folds: list[list[str]] = [[] for _ in range(k)]
    for g in names:
        min(folds, key=len).extend(by_group[g])
    return [sorted(f) for f in folds]


# ------------------------------------------------------------------------------------ the protocol
def crop(rgb: np.ndarray, x0: float, y0: float, side: float, size: int = PATCH) -> np.ndarray:
    """The window resampled to size x size, the frame's edge replicated beyond the border."""
    h, w = rgb.shape[:2]
    ix0, iy0 = int(round(x0)), int(round(y0))
    s = max(2, int(round(side)))
    pad = [max(0, -iy0), max(0, iy0 + s - h), max(0, -ix0), max(0, ix0 + s - w)]
    piece = rgb[max(iy0, 0):min(iy0 + s, h), max(ix0, 0):min(ix0 + s, w)]
    if any(pad):
        piece = cv2.copyMakeBorder(piece, *pad, cv2.BORDER_REPLICATE)
    return cv2.resize(piece, (size, size), interpolation=cv2.INTER_AREA if s > size else cv2.INTER_LINEAR)


def _covers_ball(x0: float, y0: float, side: float, balls: np.ndarray, limit: float = 0.05) -> bool:
    for cx, cy, r in balls:
        ix = min(x0 + side, cx + r) - max(x0, cx - r)
        iy = min(y0 + side, cy + r) - max(y0, cy - r)
        if ix > 0 and iy > 0 and ix * iy > limit * 4 * r * r:
            return True
    return False


def protocol_patches(frames: dict[str, np.ndarray], labels: pd.DataFrame, frame_ids: list[str], seed: int,
                     crops_per_ball: int = 2, random_negatives: int = 4, feet: bool = True):
    """(uint8 patches [N, S, S, 3], labels [N], true xyr [N, 3] NaN for no ball) of the frames."""
    images, label, xyr = [], [], []
    for frame_id in frame_ids:
        rgb = frames[frame_id]
        h, w = rgb.shape[:2]
        rng = np.random.default_rng([seed, zlib.crc32(frame_id.encode())])
        mine = labels[labels["frame_id"] == frame_id]
        b = mine[mine["cls"] == "ball"]
        balls = np.stack([b["cx"], b["cy"], b["r"]], 1).astype(np.float64).reshape(-1, 3)
        for cx, cy, r in balls[balls[:, 2] >= 2]:
            for _ in range(crops_per_ball):
                side = 2 * r * rng.uniform(1.2, 2.0)
                x0, y0 = cx - side / 2 + rng.uniform(-0.2, 0.2) * side, cy - side / 2 + rng.uniform(-0.2, 0.2) * side
                images.append(crop(rgb, x0, y0, side))
                label.append(1)
                xyr.append(((cx - x0) / side, (cy - y0) / side, r / side))
        windows = []
        if feet:
            for x1, y1, x2, y2 in mine.loc[mine["cls"] == "robot", ["x1", "y1", "x2", "y2"]].to_numpy(np.float64):
                bw = x2 - x1
                side = float(np.clip(bw * rng.uniform(0.3, 0.7), 12, 200))
                fx = (x1 + x2) / 2 + rng.uniform(-0.3, 0.3) * bw
                fy = y2 - rng.uniform(0.0, 0.6) * side
                windows.append((fx - side / 2, fy - side / 2, side))
        for _ in range(random_negatives):
            for _try in range(20):
                r = float(rng.choice(balls[:, 2])) if len(balls) else rng.uniform(4, 30)
                side = 2 * r * rng.uniform(1.2, 2.0)
                x0, y0 = rng.uniform(0, w - side / 2), rng.uniform(0, h - side / 2)
                if not _covers_ball(x0, y0, side, balls):
                    windows.append((x0, y0, side))
                    break
        for x0, y0, side in windows:
            if not _covers_ball(x0, y0, side, balls):
                images.append(crop(rgb, x0, y0, side))
                label.append(0)
                xyr.append((math.nan,) * 3)
    return (np.stack(images), np.array(label, np.int64), np.array(xyr, np.float64).reshape(-1, 3))


def score(scorer, frames, labels, test_ids, patches, config: DetectConfig, ball_share: float, detect: bool,
          generator=None, prelabel_threshold: float = 0.6) -> tuple[dict, pd.DataFrame | None]:
    """Patch metrics on the protocol's patches, and full-frame AP of ``detect`` on the test frames
    (candidates from ``generator``, else the configured generator); with it the ball F1 of its
    detections at ``prelabel_threshold`` (circle IoU >= 0.5): the model as a pre-labeller
    (``prelabel.backend: detector``). Returns the metrics and the detections (None without detect)."""
    images, label, true_xyr = patches
    prob, xyr = [], []
    for start in range(0, len(images), 512):
        p, x = scorer(images[start:start + 512])
        prob.append(p)
        xyr.append(x)
    out = metrics.summarize(np.concatenate(prob), np.concatenate(xyr), label, true_xyr)
    out = {k: out[k] for k in PATCH_METRICS}
    if not detect:
        return out, None
    result = detect_frames(scorer, (({"frame_id": f}, frames[f]) for f in test_ids), config,
                           generator=generator, ball_share=ball_share)
    mine = labels[labels["frame_id"].isin(test_ids)]
    ap = frame_ap(result.detections, mine, test_ids)
    out["frame_ap50"], out["frame_map_70_95"] = ap["ap50"], ap["map_70_95"]
    counts = frame_outcomes(result.detections, mine, test_ids, prelabel_threshold)[
        ["hits", "misses", "false_positives"]].sum()
    errors = counts["misses"] + counts["false_positives"]
    out["prelabel_f1"] = 2 * counts["hits"] / max(1, 2 * counts["hits"] + errors)
    return out, result.detections


# ------------------------------------------------------------------------------------ the pipeline's recipe
def fold_data(params_path: Path, train_ids, frames, index, labels, groups,
              unlabelled: frozenset[str] = frozenset()) -> tuple[pd.DataFrame, PatchData]:
    """The patches of a fold's training frames as the patches and split stages cut and deal
    them: (the cut table, PatchData with a train / val split by whole sequences). ``unlabelled``:
    frames whose rows in ``labels`` are pseudo-labels, the unlabelled pool (split ``unlabelled``)."""
    patches_config = build(PatchesConfig, load_section(params_path, "patches"), "patches")
    split_config = build(SplitConfig, load_section(params_path, "split"), "split")
    by_frame, robots = frame_balls(labels), frame_robots(labels)
    meta = index.set_index("frame_id")
    rows = []
    for frame_id in train_ids:
        m = {**meta.loc[frame_id].to_dict(), "frame_id": frame_id}
        balls, origins = by_frame.get(frame_id, (np.zeros((0, 7)), []))
        rng = np.random.default_rng(np.random.SeedSequence([patches_config.seed, *frame_id.encode()]))
        rows += cut_frame(m, frames[frame_id], balls, origins, patches_config, rng,
                          "pseudo" if frame_id in unlabelled else "refined", robots.get(frame_id))
    table = pd.DataFrame(rows)
    # Whole sequences to train / val as the split stage deals them (its test share goes to train here:
    # the fold's test frames are the test set).
    per = table.assign(group=table["frame_id"].map(groups), condition="unknown")
    pooled = per["frame_id"].isin(unlabelled).to_numpy()
    counts = per[~pooled].groupby("group")["label"].agg(positives="sum", count="size")
    group_table = pd.DataFrame({"group": counts.index, "condition": "unknown", "positives": counts["positives"],
                                "negatives": counts["count"] - counts["positives"]}).reset_index(drop=True)
    fractions = split_config.fractions
    val_share = fractions["val"] / (fractions["train"] + fractions["val"])
    split_of = assign(group_table, {"train": 1 - val_share, "val": val_share, "test": 0.0}, split_config.seed)
    splits = per["group"].map(lambda g: "val" if split_of.get(g) == "val" else "train").to_numpy()
    splits[pooled] = UNLABELLED
    return table, PatchData.from_table(table, splits)


def labelled_sequences(train_ids, groups: dict[str, str], fraction: float, seed: int) -> set[str]:
    """The training sequences that are labelled at ``fraction``: a prefix of one seeded order of
    the fold's sequences, so a smaller fraction's set lies inside a larger one's (at least two: a
    train and a val sequence)."""
    names = sorted({groups[f] for f in train_ids})
    order = np.random.default_rng(seed).permutation(len(names))
    n = min(len(names), max(2, math.ceil(fraction * len(names) - 1e-9)))
    return {names[i] for i in order[:n]}


def prelabeller(params_path: Path, ball_share: float) -> tuple[PrelabelConfig, Labeller]:
    """The ``prelabel`` section and its labeller, as stage prelabel builds them (its ``proposals``:
    the fold's proposer is trained after it, from its labels)."""
    config = build(PrelabelConfig, load_section(params_path, "prelabel"), "prelabel")
    detect = replace(build(DetectConfig, load_section(params_path, "detect"), "detect"), proposals=config.proposals)
    return config, make_labeller(config, detect, ball_share)


def fold_proposer(params_path: Path, table: pd.DataFrame, data: PatchData, frames, labels, out: Path,
                  cache: Path | None = None):
    """The proposer as stage ``proposer`` trains it, on the fold's training frames with the same
    train / val frames as the patches (``proposer.splits`` of train and val; test is the fold's).
    ``cache``: a folder where a proposer of the same settings, code and frames is reused (training
    is deterministic: the same bytes would come out)."""
    params, train_config = proposer_config(params_path)
    split_of = dict(zip(table["frame_id"], data.splits))
    ids = sorted(split_of)
    if cache is not None:
        code = b"".join((ROOT / "pipeline" / f).read_bytes() for f in ("proposer.py", "training.py",
                                                                      "models/proposer.py", "numerics.py"))
        key = hashlib.sha256(repr((params, train_config, [(f, split_of[f]) for f in ids])).encode() + code)
        cached = cache / f"proposer-{key.hexdigest()[:16]}.pt"
        if not cached.is_file():
            fold_proposer(params_path, table, data, frames, labels, out)
            cache.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(out, cached)
        return load_proposer(cached)[0]
    frame_data = FrameData.from_frames(((f, frames[f]) for f in ids), frame_circles(labels),
                                       tuple(params.input_size))
    train_proposer(frame_data, np.array([split_of[f] for f in ids]), params, train_config, out, progress=False)
    return load_proposer(out)[0]  # as the detect and final stages load it, cached or not


def coverage_table(rows: list[dict]) -> str:
    """Candidate coverage pooled over folds, per generator: overall, per radius bin, causes of miss."""
    lines = []
    for name in dict.fromkeys(r["generator"] for r in rows):
        mine = [r for r in rows if r["generator"] == name]
        balls = sum(r["balls"] for r in mine)
        covered = sum(r["covered"] for r in mine)
        bins = {}
        for r in mine:
            for k, v in r["by_radius"].items():
                b = bins.setdefault(k, [0, 0])
                b[0] += v["covered"]
                b[1] += v["balls"]
        if not lines:
            lines = ["| candidates | windows / frame | coverage | " + " | ".join(f"radius {k}" for k in bins)
                     + " | wrong scale | no window |", "|---|---|---|" + "---|" * (len(bins) + 2)]
        windows = np.mean([r["windows_per_frame"] for r in mine])
        cells = " | ".join(f"{c / n:.3f} ({n})" if n else "–" for c, n in bins.values())
        lines.append(f"| {name} | {windows:.1f} | {covered / balls:.3f} ({balls}) | {cells} | "
                     f"{sum(r['wrong_scale'] for r in mine)} | {sum(r['no_window'] for r in mine)} |")
    return "\n".join(lines)


def initialisation(params_path: Path, init: str, table: pd.DataFrame, data: PatchData, pretext_dir: Path,
                   published: Path) -> None:
    """``pretext_dir/<init>.pt`` as stage ``pretrain@<init>`` or ``maml`` makes it, on the fold's
    train / val patches (once per fold: the study pretrains once and fine-tunes per seed); ``spqr``:
    the ``published`` model as ``python -m pipeline import-spqr`` reads it. MAML from another
    initialisation (``maml.init: models/pretext/<name>.pt``) starts from the fold's ``<name>.pt``."""
    out = pretext_dir / f"{init}.pt"
    if init == finetune_stage.RANDOM or out.is_file():
        return
    if init == "spqr":
        import_spqr(published, out)
    elif init == "maml":
        config = maml_config(params_path)
        start = Path(config.init)
        if config.init != finetune_stage.RANDOM and start.parent == Path("models/pretext"):
            # The study's path of another initialisation (e.g. models/pretext/spqr.pt): the fold's own.
            initialisation(params_path, start.stem, table, data, pretext_dir, published)
            config = replace(config, init=str(pretext_dir / start.name))
        maml_stage(pretext_dir, out, pretext_dir / "maml.csv", None, config, progress=False, data=data, table=table)
    else:
        pretrain(pretext_dir, init, out, pretext_dir / f"{init}.csv", pretext_dir / f"{init}.png",
                 pretrain_config(params_path, init), progress=False, data=data)


def pipeline_recipe(params_path: Path, data: PatchData, init: str, seed: int, pretext_dir: Path, tmp: Path,
                    miner=None):
    """The deployed detector trained as ``dvc repro`` trains it from ``init``: the final stage's
    model, on the patches of every split in ``finetune.final_splits`` (here train and val: the
    fold's test frames are the test set), then its hard-negative rounds on the fold's training
    frames (``miner``)."""
    config, train_config, model_config = finetune_stage.load_config(params_path)
    finetune_stage.finetune(tmp, init, [seed], tmp / "models", tmp / "curves", config, train_config, model_config,
                            pretext_dir=pretext_dir, progress=False, data=data, final=True, miner=miner)
    ckpt = load_checkpoint(tmp / "models" / f"{finetune_stage.FINAL}.pt")
    detector = BallDetector(ckpt.config)
    load_into_detector(detector, ckpt)
    labelled = data.subset(data.splits != UNLABELLED)
    return detector, int(labelled.labels.sum()), len(labelled)


# ------------------------------------------------------------------------------------ the plain reference
class _Separable(nn.Module):
    def __init__(self, cin: int, cout: int, residual: bool = False):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False),
                                  nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout))
        self.residual = residual

    def forward(self, x):
        y = self.body(x)
        return torch.relu(y + x if self.residual else y)


class ReferenceNet(nn.Module):
    """The paper's detector as a plain script writes it: 12 separable layers, two MLP heads."""

    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(
            _Separable(3, 8), _Separable(8, 16), nn.MaxPool2d(2),
            _Separable(16, 32), *[_Separable(32, 32, True) for _ in range(3)], nn.MaxPool2d(2),
            *[_Separable(32, 32, True) for _ in range(6)], nn.MaxPool2d(2), nn.Flatten())
        self.cls = nn.Sequential(nn.Linear(512, 128), nn.ReLU(), nn.Linear(128, 32), nn.ReLU(), nn.Linear(32, 1))
        self.reg = nn.Sequential(nn.Linear(512, 512), nn.ReLU(), nn.Linear(512, 128), nn.ReLU(), nn.Linear(128, 3))

    def forward(self, x):
        f = self.features(x / 127.5 - 1)
        return self.cls(f)[:, 0], torch.sigmoid(self.reg(f))


class ReferenceScorer:
    patch_size = PATCH

    def __init__(self, net: ReferenceNet):
        self.net = net.eval()

    def __call__(self, patches: np.ndarray):
        with torch.inference_mode():
            logits, xyr = self.net(torch.from_numpy(np.ascontiguousarray(patches)).permute(0, 3, 1, 2).float())
        return torch.sigmoid(logits).numpy(), xyr.numpy()


def reference_recipe(train_ids, frames, labels, seed: int, epochs: int = 30, batch: int = 128):
    torch.manual_seed(seed)
    images, label, xyr = protocol_patches(frames, labels, train_ids, seed + 1000, crops_per_ball=4,
                                          random_negatives=8)
    x = torch.from_numpy(images).permute(0, 3, 1, 2).float()
    y = torch.from_numpy(label).float()
    t = torch.from_numpy(np.nan_to_num(xyr)).float()
    net = ReferenceNet()
    steps = epochs * math.ceil(len(x) / batch)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    net.train()
    for _ in range(epochs):
        for idx in torch.randperm(len(x), generator=gen).split(batch):
            xb, yb, tb = x[idx], y[idx], t[idx]
            flip = torch.rand(len(idx), generator=gen) < 0.5
            xb = torch.where(flip[:, None, None, None], xb.flip(3), xb)
            tb = torch.where(flip[:, None], torch.stack([1 - tb[:, 0], tb[:, 1], tb[:, 2]], 1), tb)
            gain = 1 + 0.4 * (torch.rand(len(idx), 1, 1, 1, generator=gen) - 0.5)
            xb = (xb * gain).clamp(0, 255)
            logits, pred = net(xb)
            ball = yb > 0.5
            loss = nn.functional.binary_cross_entropy_with_logits(logits, yb)
            if ball.any():
                loss = loss + nn.functional.l1_loss(pred[ball], tb[ball])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
    return net, int(label.sum()), len(label)


# ------------------------------------------------------------------------------------ the run
def _recipes(table: pd.DataFrame):
    """(label, rows) of each recipe and label fraction, in the order they ran; the fraction in the
    label only where several ran."""
    several = table["fraction"].nunique() > 1
    for (recipe, fraction), part in table.groupby(["recipe", "fraction"], sort=False, dropna=False):
        name = recipe if not several or np.isnan(fraction) else f"{recipe} @{fraction:g}"
        yield name, part


def summary_table(rows: list[dict]) -> str:
    table = pd.DataFrame(rows)
    columns = [c for c in (*PATCH_METRICS, *FRAME_METRICS) if c in table]
    lines = ["| recipe | runs | labelled frames | " + " | ".join(columns) + " |", "|---|---|---|" + "---|" * len(columns)]
    for recipe, part in _recipes(table):
        cells = [f"{part[c].mean():.3f} ± {part[c].std(ddof=1) if len(part) > 1 else 0:.3f}" for c in columns]
        frames = "–" if part["labelled_frames"].eq(0).all() else f"{part['labelled_frames'].mean():.0f}"
        lines.append(f"| {recipe} | {len(part)} | {frames} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def efficiency_table(rows: list[dict]) -> pd.DataFrame:
    """Per init and fraction: mean labelled frames, F1 and mAP@.70-.95 with their 95% intervals
    over folds and seeds (``plot_label_efficiency``'s table); SPQR's published model as a flat line."""
    table = pd.DataFrame(rows)
    table = table[table["recipe"].str.startswith("pipeline") | (table["recipe"] == "spqr published")]
    fractions = sorted(table["fraction"].dropna().unique())
    out = []
    for recipe, part in table.groupby("recipe", sort=False):
        init = recipe.removeprefix("pipeline").strip() or finetune_stage.RANDOM
        for fraction in fractions:
            mine = part if recipe == "spqr published" else part[part["fraction"] == fraction]
            if mine.empty:
                continue
            row = {"init": init, "fraction": fraction, "n": len(mine),
                   "labelled_frames": table.loc[table["fraction"] == fraction, "labelled_frames"].mean()}
            for m in ("f1", "map_70_95"):
                iv = metrics.interval(mine[m].tolist())
                row[m], row[f"{m}_lo"], row[f"{m}_hi"] = iv["mean"], iv["lo"], iv["hi"]
            out.append(row)
    return pd.DataFrame(out)


def radius_table(pooled: dict[tuple[str, int, float], list], labels: pd.DataFrame) -> str:
    """Full-frame AP per radius bin of each recipe over all test folds together (mean over seeds):
    a fold holds too few far balls for an AP of its own."""
    per_recipe: dict[str, list[dict]] = {}
    several = len({fraction for _, _, fraction in pooled if not np.isnan(fraction)}) > 1
    for (recipe, _, fraction), folds in pooled.items():
        recipe = recipe if not several or np.isnan(fraction) else f"{recipe} @{fraction:g}"
        ids = [f for test_ids, _ in folds for f in test_ids]
        detections = pd.concat([d for _, d in folds], ignore_index=True)
        per_recipe.setdefault(recipe, []).append(frame_ap(detections, labels[labels["frame_id"].isin(ids)],
                                                          ids)["by_radius"])
    bins = list(next(iter(per_recipe.values()))[0])
    lines = ["| recipe | " + " | ".join(f"radius {b}" for b in bins) + " |", "|---|" + "---|" * len(bins)]
    for recipe, runs in per_recipe.items():
        cells = [f"{np.mean([r[b]['ap50'] for r in runs]):.3f} / {np.mean([r[b]['map_70_95'] for r in runs]):.3f} "
                 f"({runs[0][b]['balls']})" for b in bins]
        lines.append(f"| {recipe} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def versus_recipe(rows: list[dict]) -> str:
    """Each initialisation or variant minus the recipe (random init) on the same fold, seed and label
    fraction: mean ± 95% half-width over the pairs; † where the interval excludes 0 (a difference
    beyond the fold-and-seed spread)."""
    table = pd.DataFrame(rows)
    table = table[table["recipe"].str.startswith("pipeline")]
    keys = ["fold", "seed", "fraction"]
    base = table[table["recipe"] == "pipeline"].set_index(keys)
    columns = [c for c in ("f1", "iou", "map_70_95", *FRAME_METRICS) if c in table]
    lines = ["| init or variant − recipe | pairs | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
    for recipe, part in _recipes(table[table["recipe"] != "pipeline"]):
        diff = part.set_index(keys)[columns] - base.loc[part.set_index(keys).index, columns]
        cells = []
        for c in columns:
            iv = metrics.interval(diff[c].tolist())  # the study's own t-interval (pipeline.metrics)
            mark = " †" if iv["lo"] > 0 or iv["hi"] < 0 else ""  # NaN for a single pair: never marked
            cells.append(f"{iv['mean']:+.3f} ± {(iv['hi'] - iv['lo']) / 2:.3f}{mark}")
        lines.append(f"| {recipe.removeprefix('pipeline ')} | {len(diff)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="images/ and labels/ (YOLO) of real frames")
    parser.add_argument("--params", type=Path, default=ROOT / "params.yaml")
    parser.add_argument("-S", "--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a setting of params.yaml for the pipeline's recipe (repeatable)")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--only-folds", type=int, nargs="*", help="run these folds (0-based) of --folds only")
    parser.add_argument("--seeds", type=int, nargs="+",
                        help="training seeds of both recipes: the spread is over folds and seeds (default 0 1; "
                             "0 with --fractions)")
    parser.add_argument("--fractions", type=float, nargs="+", metavar="F",
                        help="label efficiency: per fold, this fraction of the training sequences is labelled (nested "
                             "sets) and the rest are unlabelled frames, pseudo-labelled by the prelabel section (the "
                             f"few-labels recipe: {' '.join(FEW_LABELS)} --published), which every training stage "
                             "learns from as well; the val split and the hard negatives use the labelled ones only")
    parser.add_argument("--curve", type=Path, default=Path("label_efficiency.png"),
                        help="with --fractions: the label-efficiency curve (F1 and mAP per init) as a PNG")
    parser.add_argument("--no-reference", action="store_true", help="train the pipeline's recipe only")
    parser.add_argument("--inits", nargs="+", default=[finetune_stage.RANDOM], metavar="INIT",
                        help="initialisations of the pipeline's recipe: random and any of the pretext tasks, maml "
                             "(each pretrained on the fold's training frames; compared with random per fold), spqr "
                             "(the --published model, fine-tuned)")
    parser.add_argument("--variant", nargs="+", action="append", default=[], metavar=("NAME", "SECTION.KEY=VALUE"),
                        help="also train the recipe (random init) with these overrides on top, as row 'pipeline NAME', "
                             "compared with the recipe per fold and seed (repeatable)")
    parser.add_argument("--detect-variant", nargs="+", action="append", default=[],
                        metavar=("NAME", "detect.KEY=VALUE"),
                        help="also detect with these detect settings, every trained model and the published one "
                             "(the same weights), as row 'RECIPE NAME', compared with the recipe per fold and seed "
                             "(repeatable): e.g. w16 detect.max_candidates=16")
    parser.add_argument("--spqr-files", action="store_true",
                        help="also score each deployable model (input grey, norm batch or none, linear x y r) as "
                             "export writes it for SPQR's robots: its three ONNX files in ONNX Runtime, fed as "
                             "BallPerceptorOnnx feeds them (row 'NAME spqr-files')")
    parser.add_argument("--no-detect", action="store_true", help="patch metrics only (no full-frame detect)")
    parser.add_argument("--candidates-only", action="store_true",
                        help="the proposer and the candidates' coverage only (no patch models)")
    parser.add_argument("--published", type=Path, default=DEFAULT_PUBLISHED,
                        help="a model in SPQR's three-file layout, scored as it is beside the recipes")
    parser.add_argument("--no-published", action="store_true", help="leave the published model out")
    parser.add_argument("--published-only", action="store_true",
                        help="score the published model only (no training but the fold's proposer for detect)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--proposer-cache", type=Path, metavar="DIR",
                        help="reuse each fold's proposer from this folder when its settings, code and frames match")
    args = parser.parse_args(argv)
    published = None
    if not args.no_published and (args.published / "feature_extractor_spqr.onnx").is_file():
        published = SpqrScorer(SpqrModel(args.published))
    elif args.published_only:
        print(f"{args.published}: no model in SPQR's three-file layout", file=sys.stderr)
        return 2
    if not (args.data / "images").is_dir() or not (args.data / "labels").is_dir():
        print(f"{args.data}: needs images/ and labels/ (the RoboEireann set lies in ../shared/data)", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    fractions = sorted(set(args.fractions or [1.0]))
    if not all(0 < f <= 1 for f in fractions):
        parser.error(f"--fractions: each in (0, 1], got {fractions}")
    seeds = args.seeds or ([0] if args.fractions else [0, 1])
    recipe = (*REAL_RECIPE, *(FEW_LABELS + (f"prelabel.weights={args.published}",) if fractions[0] < 1 else ()),
              *args.set)
    with tempfile.TemporaryDirectory() as tmp:
        params_path = Path(tmp) / "params.yaml"
        params = yaml.safe_load(args.params.read_text())
        for override in recipe:
            set_setting(params, override)
        params_path.write_text(yaml.safe_dump(params))
        variants = {}  # name -> its params file
        for name, *overrides in args.variant:
            varied = yaml.safe_load(params_path.read_text())
            for override in overrides:
                set_setting(varied, override)
            variants[name] = Path(tmp) / f"params-{name}.yaml"
            variants[name].write_text(yaml.safe_dump(varied))
        refine = build(RefineConfig, load_section(params_path, "refine"), "refine")
        detect_config = build(DetectConfig, load_section(params_path, "detect"), "detect")
        detect_variants = {}  # name -> its DetectConfig
        for name, *overrides in args.detect_variant:
            if not overrides or not all(o.startswith("detect.") for o in overrides):
                parser.error(f"--detect-variant {name}: give detect.KEY=VALUE settings, got {overrides}")
            varied = yaml.safe_load(params_path.read_text())
            for override in overrides:
                set_setting(varied, override)
            detect_variants[name] = build(DetectConfig, varied["detect"], "detect")
        patches_config = build(PatchesConfig, load_section(params_path, "patches"), "patches")
        ball_share = patches_config.ball_share
        shares = (ball_share * (1 - patches_config.share_jitter), ball_share * (1 + patches_config.share_jitter))
        coverage_rows: list[dict] = []
        prelabel_threshold = float(load_section(params_path, "prelabel").get("score_threshold", 0.6))
        hard_negatives = finetune_stage.load_config(params_path)[0].hard_negatives
        started = time.perf_counter()
        frames, index, labels, groups = load_set(args.data, refine)
        folds = grouped_folds(groups, args.folds)
        print(f"{len(frames)} frames, {int((labels['cls'] == 'ball').sum())} balls, {len(set(groups.values()))} "
              f"sequences; {args.folds} grouped folds of {[len(f) for f in folds]} test frames "
              f"(loaded in {time.perf_counter() - started:.0f} s)")
        print("pipeline recipe: params.yaml with " + ", ".join(recipe))
        labelling = prelabeller(params_path, ball_share) if fractions[0] < 1 else None  # once: it loads its weights
        prelabel_name = "" if labelling is None else f"{labelling[0].backend} {Path(labelling[0].weights).name}"
        for name, *overrides in args.variant:
            print(f"pipeline {name}: the recipe with " + ", ".join(overrides))
        for name, *overrides in args.detect_variant:
            print(f"RECIPE {name}: its models detecting with " + ", ".join(overrides))
        rows = []
        pooled: dict[tuple[str, int], list] = {}  # (recipe, seed) -> each fold's (test frames, detections)
        for k, test_ids in enumerate(folds):
            if args.only_folds is not None and k not in args.only_folds:
                continue
            train_ids = [f for f in index["frame_id"] if f not in set(test_ids)]
            patches = protocol_patches(frames, labels, test_ids, seed=12345)
            # Pseudo-labels of the fold's training frames, once: each fraction takes those of its unlabelled ones.
            pseudo = None
            if labelling is not None:
                t0 = time.perf_counter()
                pseudo = label_frames(labelling[1], (({"frame_id": f}, frames[f]) for f in train_ids), labelling[0])
                print(f"fold {k} pseudo-labels of {len(train_ids)} training frames ({prelabel_name}): "
                      f"{int((pseudo['cls'] == 'ball').sum())} balls in {time.perf_counter() - t0:.0f} s", flush=True)
            for fraction in fractions:
                labelled = labelled_sequences(train_ids, groups, fraction, seed=k)
                labelled_ids = [f for f in train_ids if groups[f] in labelled]
                pool = frozenset(train_ids) - set(labelled_ids)
                refined = labels[labels["frame_id"].isin(labelled_ids)]
                fold_labels = refined if not pool else pd.concat([refined, pseudo[pseudo["frame_id"].isin(pool)]],
                                                                 ignore_index=True)
                at = "" if fractions == [1.0] else f" @{fraction:g}"
                if at:
                    print(f"fold {k}{at}: {len(labelled)} labelled sequences, {len(labelled_ids)} labelled frames, "
                          f"{len(pool)} unlabelled", flush=True)
                table, data = fold_data(params_path, train_ids, frames, index, fold_labels, groups, pool)
                generator, variant_generators = None, {name: None for name in detect_variants}
                if not args.no_detect:
                    t0 = time.perf_counter()
                    proposer = fold_proposer(params_path, table, data, frames, fold_labels,
                                             Path(tmp) / f"fold{k}-{fraction:g}-proposer.pt", args.proposer_cache)
                    learned = LearnedProposals(proposer, detect_config.learned_scales, detect_config.max_candidates,
                                               ball_share)
                    classical = ClassicalProposals(detect_config.classical_scales, detect_config.max_candidates,
                                                   ball_share)
                    for name, g in (("learned", learned), ("classical", classical)):
                        if name == "classical" and fraction != fractions[-1]:
                            continue  # needs no labels: once a fold
                        c = coverage(g, ((f, frames[f]) for f in test_ids), frame_circles(labels), shares)
                        coverage_rows.append({"generator": name + at if name == "learned" else name, "fold": k, **c})
                        print(f"fold {k}{at} {name} candidates: coverage {c['coverage']:.3f} of {c['balls']} balls, "
                              f"{c['windows_per_frame']:.1f} windows a frame", flush=True)
                    print(f"fold {k}{at} proposer trained in {time.perf_counter() - t0:.0f} s", flush=True)
                    generator = learned if detect_config.proposals == "learned" else None
                    for name, config in detect_variants.items():
                        variant_generators[name] = (
                            LearnedProposals(proposer, config.learned_scales, config.max_candidates, ball_share)
                            if config.proposals == "learned" else None)
                # The final stage's hard-negative rounds mine the fold's labelled training frames, with its candidates.
                miner = frame_miner(lambda ids=labelled_ids: ((f, frames[f]) for f in ids), refined, detect_config,
                                    patches_config, hard_negatives,
                                    generator or ClassicalProposals(detect_config.classical_scales,
                                                                    detect_config.max_candidates, ball_share))

                def record(name: str, seed: int, scorer, label: str, k=k, test_ids=test_ids, patches=patches,
                           generator=generator, fraction=fraction, n_labelled=len(labelled_ids),
                           variant_generators=variant_generators) -> None:
                    """Score ``scorer`` on the fold's test patches and frames, with the configured detect
                    settings and each --detect-variant's; keep and print its rows."""
                    settings = [(name, detect_config, generator)]
                    settings += [(f"{name} {v}", c, variant_generators[v])
                                 for v, c in (() if args.no_detect else detect_variants.items())]
                    for recipe, config, candidates in settings:
                        result, detections = score(scorer, frames, labels, test_ids, patches, config, ball_share,
                                                   not args.no_detect, candidates, prelabel_threshold)
                        if detections is not None:
                            pooled.setdefault((recipe, seed, fraction), []).append((test_ids, detections))
                        rows.append({"recipe": recipe, "fold": k, "seed": seed, "fraction": fraction,
                                     "labelled_frames": n_labelled, **result})
                        if recipe == name:
                            cells = " ".join(f"{c} {v:.3f}" for c, v in result.items())
                            print(f"fold {k} {label}: {cells}  [{len(patches[1])} test patches, "
                                  f"{int(patches[1].sum())} balls]", flush=True)
                        else:
                            cells = " ".join(f"{c} {result[c]:.3f}" for c in FRAME_METRICS)
                            print(f"fold {k} {label} {recipe[len(name) + 1:]}: {cells}", flush=True)

                if published is not None and fraction == fractions[-1]:
                    record("spqr published", 0, published, "spqr published (as it is)", fraction=math.nan,
                           n_labelled=0)
                if args.published_only:
                    continue
                pretext_dir = Path(tmp) / f"fold{k}-{fraction:g}-pretext"
                pretext_dir.mkdir()
                for init in args.inits:
                    t0 = time.perf_counter()
                    initialisation(params_path, init, table, data, pretext_dir, args.published)
                    if init != finetune_stage.RANDOM:
                        print(f"fold {k}{at} {init} initialisation in {time.perf_counter() - t0:.0f} s", flush=True)
                for seed in [] if args.candidates_only else seeds:
                    run = Path(tmp) / f"fold{k}-{fraction:g}"
                    recipes = [("pipeline" if init == finetune_stage.RANDOM else f"pipeline {init}",
                                lambda s=seed, i=init, m=miner, d=data, p=pretext_dir, r=run: pipeline_recipe(
                                    params_path, d, i, s, p, Path(f"{r}-{i}-{s}"), m))
                               for init in args.inits]
                    recipes += [(f"pipeline {name}", lambda s=seed, n=name, v=varied, m=miner, d=data, p=pretext_dir,
                                 r=run: pipeline_recipe(v, d, finetune_stage.RANDOM, s, p, Path(f"{r}-{n}-{s}"), m))
                                for name, varied in variants.items()]
                    if not args.no_reference:
                        recipes.append(("reference", lambda s=seed, ids=labelled_ids: reference_recipe(
                            ids, frames, labels, s)))
                    for name, train in recipes:
                        t0 = time.perf_counter()
                        model, balls, n = train()
                        seconds = time.perf_counter() - t0
                        scorer = TorchScorer(model) if isinstance(model, BallDetector) else ReferenceScorer(model)
                        record(name, seed, scorer, f"seed {seed}{at} {name:9s} ({n} train patches, {balls} balls, "
                                                   f"{seconds:.0f} s)")
                        if args.spqr_files and isinstance(model, BallDetector) and not robot_problems(model.config):
                            folder = Path(tmp) / f"fold{k}-{fraction:g}-{name.replace(' ', '-')}-{seed}-spqr-files"
                            write_spqr_folder(model, folder, seed=seed)
                            record(f"{name} spqr-files", seed, SpqrScorer(SpqrModel(folder)),
                                   f"seed {seed}{at} {name} as SPQR's three ONNX files (ONNX Runtime, grey float "
                                   "0..255)")
        print()
        if coverage_rows:
            print("Candidates on the test folds (a ball covered: a window holds its centre at a trained scale, "
                  f"ball diameter / side {shares[0]:.2f}-{shares[1]:.2f}):\n")
            print(coverage_table(coverage_rows))
            print()
        if rows:
            print(summary_table(rows))
        if pooled:
            print("\nFull-frame AP@0.5 / mAP@.70-.95 per ball radius (px), the test folds pooled (every frame "
                  "scored by the model that did not see it; balls of other sizes left out as COCO does):\n")
            print(radius_table(pooled, labels))
        if (len(args.inits) > 1 and finetune_stage.RANDOM in args.inits) or variants:
            print()
            print(versus_recipe(rows))
        if args.fractions and rows:
            eff = efficiency_table(rows)
            plot_label_efficiency(eff, args.curve, x="labelled_frames",
                                  xlabel="labelled training frames (mean over folds)",
                                  title=f"{args.data.name}: label efficiency (mean and 95% interval over folds and "
                                        "seeds; SPQR's published model flat)")
            print(f"\nlabel-efficiency curve: {args.curve}")
        print(f"\n{time.perf_counter() - started:.0f} s in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
