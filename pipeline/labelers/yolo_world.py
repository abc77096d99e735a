"""Backend ``yolo_world``: the paper's open-vocabulary pre-labeller, through ``ultralytics``.

An optional extra (``pip install -e ".[yolo-world]"``); it needs a torchvision that matches the
installed torch. Everything runs offline: weights come from a local path, ``YOLO_OFFLINE`` is set
before ultralytics is imported (no online checks, no telemetry), and nothing is downloaded.

Vocabulary, in this order, and the labeller says which one it used (``vocabulary``):

1. ``prompts`` through CLIP, when ``clip_weights`` names a local CLIP ViT-B/32 file and the
   ``clip`` package is importable: the text embeddings of the prompts replace the vocabulary.
2. A vocabulary saved into the checkpoint (``set_classes([...])`` then ``save("custom.pt")`` on a
   machine with CLIP, the documented offline recipe) that contains the prompts.
3. The stock checkpoint's COCO vocabulary: ``sports ball`` for the ball, ``person`` for robots.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from pipeline.errors import InputError, PipelineError
from pipeline.labelers.base import CLASSES, Detection, file_hash

COCO_FALLBACK = {"ball": ["sports ball"], "robot": ["person"]}

HOW_TO_GET_WEIGHTS = (
    "download yolov8s-worldv2.pt from https://github.com/ultralytics/assets/releases on a machine with internet "
    "and place it there, or set prelabel.weights to your copy. For your own prompts without CLIP at run time, "
    "on a machine with CLIP run YOLOWorld('yolov8s-worldv2.pt').set_classes(['soccer ball', 'robot']) and "
    "model.save('custom.pt'), then point prelabel.weights at custom.pt")


def import_ultralytics():
    """The ultralytics module, offline; a clear message when the optional extra is missing."""
    os.environ.setdefault("YOLO_OFFLINE", "1")
    os.environ.setdefault("YOLO_VERBOSE", "False")
    try:
        import ultralytics
    except ImportError as exc:
        raise PipelineError(
            f"backend yolo_world needs ultralytics and a torchvision that matches torch ({exc}). Install it with "
            "`pip install -e \".[yolo-world]\"` (on x86_64 with pip from this project's wheel cache: "
            "`pip install torch==2.14.1 torchvision==0.29.1` first), or use backend classical / labels") from None
    return ultralytics


def choose_vocabulary(names: Mapping[int, str], prompts: Mapping[str, Sequence[str]]) -> tuple[dict[int, str], str]:
    """Model class id -> our class, and whose words matched: ``"prompts"`` when the model's
    names hold a ball prompt (set through CLIP or saved in the checkpoint), else ``"COCO"``."""
    lower = {i: str(n).lower() for i, n in names.items()}
    for source, wanted in (("prompts", prompts), ("COCO", COCO_FALLBACK)):
        mapping = {i: cls for cls, words in wanted.items() for i, n in lower.items()
                   if n in {w.lower() for w in words}}
        if any(c == "ball" for c in mapping.values()):
            return mapping, source
    raise PipelineError(
        f"the YOLO-World checkpoint knows none of the ball prompts {list(prompts.get('ball', []))} nor COCO's "
        f"'sports ball' (its classes: {list(names.values())[:12]}...); give clip_weights to set the prompts, "
        "or save a checkpoint whose vocabulary holds them")


def detections(xyxy: np.ndarray, conf: np.ndarray, class_ids: np.ndarray, our_class: Mapping[int, str],
               width: int, height: int) -> list[Detection]:
    """One image's ultralytics boxes as our detections: only classes we map, clipped to the image."""
    out = []
    for (x1, y1, x2, y2), score, cid in zip(np.asarray(xyxy, float), np.asarray(conf, float),
                                            np.asarray(class_ids).astype(int)):
        cls = our_class.get(int(cid))
        x1, y1, x2, y2 = max(0.0, x1), max(0.0, y1), min(float(width), x2), min(float(height), y2)
        if cls is not None and x2 > x1 and y2 > y1:
            out.append(Detection(cls, float(x1), float(y1), float(x2), float(y2), float(score)))
    return out


class YoloWorldLabeller:
    name = "yolo_world"

    def __init__(self, weights: Path, prompts: Mapping[str, Sequence[str]], *, clip_weights: Path | None = None,
                 device: str = "auto", image_size: int = 640, min_score: float = 0.05, nms_iou: float = 0.7):
        weights = Path(weights)
        if not weights.is_file():
            raise InputError(weights, f"YOLO-World weights not found: {HOW_TO_GET_WEIGHTS}")
        unknown = set(prompts) - set(CLASSES)
        if unknown:
            raise PipelineError(f"prelabel.prompts: keys must be among {list(CLASSES)}, got {sorted(unknown)}")
        ultralytics = import_ultralytics()
        import torch

        self.device = ("cuda:0" if torch.cuda.is_available() else "cpu") if device == "auto" else device
        try:
            self.model = ultralytics.YOLOWorld(str(weights))
        except Exception as exc:  # noqa: BLE001 (ultralytics raises many types for a bad file)
            raise InputError(weights, f"not a YOLO-World checkpoint ultralytics can load ({exc})") from None
        if clip_weights is not None:
            self._set_prompts_with_clip(Path(clip_weights), prompts)
        self.our_class, matched = choose_vocabulary(self.model.names, prompts)
        self.vocabulary = ("prompts set through CLIP" if clip_weights is not None else
                           "prompts from the vocabulary saved in the checkpoint" if matched == "prompts" else
                           "the checkpoint's COCO vocabulary ('sports ball' = ball, 'person' = robot)")
        self.image_size, self.min_score, self.nms_iou = image_size, min_score, nms_iou
        self.version = f"ultralytics {ultralytics.__version__}, {weights.name} {file_hash(weights)}"

    def _set_prompts_with_clip(self, clip_weights: Path, prompts: Mapping[str, Sequence[str]]) -> None:
        """Text embeddings of the prompts from a local CLIP file (WorldModel.set_classes would
        fetch CLIP by name, which needs the internet)."""
        if not clip_weights.is_file():
            raise InputError(clip_weights, "CLIP ViT-B/32 weights not found (OpenAI's ViT-B-32.pt); "
                                           "place the file there or leave prelabel.clip_weights empty")
        try:
            from ultralytics.nn.text_model import CLIP
        except ImportError as exc:
            raise PipelineError(f"prelabel.clip_weights is set but CLIP cannot be imported ({exc}); install "
                                "ultralytics' CLIP package or leave clip_weights empty") from None
        texts = [w for cls in CLASSES for w in prompts.get(cls, [])]
        encoder = CLIP(str(clip_weights), self.device)
        features = encoder.encode_text(encoder.tokenize(texts)).detach().reshape(1, len(texts), -1)
        world = self.model.model
        world.txt_feats = features.to(next(world.parameters()).device)
        world.model[-1].nc = len(texts)
        world.names = dict(enumerate(texts))
        self.model.predictor = None

    def label(self, frames: Sequence[tuple[dict, np.ndarray]]) -> list[list[Detection]]:
        if not frames:
            return []
        images = [np.ascontiguousarray(rgb[..., ::-1]) for _, rgb in frames]  # ultralytics takes BGR arrays
        half = {"half": True} if self.device.startswith("cuda") else {}  # fp16 inference on GPU
        results = self.model.predict(images, imgsz=self.image_size, conf=self.min_score, iou=self.nms_iou,
                                     device=self.device, classes=sorted(self.our_class), batch=len(images),
                                     verbose=False, **half)
        out = []
        for (_, rgb), result in zip(frames, results):
            boxes = result.boxes
            out.append(detections(boxes.xyxy.cpu().numpy(), boxes.conf.cpu().numpy(), boxes.cls.cpu().numpy(),
                                  self.our_class, rgb.shape[1], rgb.shape[0]))
        return out
