"""The yolo_world adapter: its conversion and vocabulary logic always; end to end with a real
ultralytics YOLO-World model built from the model config with random weights (no download)
where ultralytics is installed (the optional extra ``.[yolo-world]``)."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from pipeline.errors import InputError, PipelineError
from pipeline.labelers.yolo_world import YoloWorldLabeller, choose_vocabulary, detections
from pipeline.params import build
from pipeline.prelabel import PrelabelConfig, make_labeller

HAVE_ULTRALYTICS = importlib.util.find_spec("ultralytics") is not None
needs_ultralytics = pytest.mark.skipif(not HAVE_ULTRALYTICS, reason="ultralytics (extra .[yolo-world]) not installed")

COCO_NAMES = {0: "person", 1: "bicycle", 32: "sports ball", 37: "surfboard"}
PROMPTS = {"ball": ["soccer ball"], "robot": ["robot"]}


def test_conversion_keeps_mapped_classes_and_clips_to_the_image():
    xyxy = np.array([[10, 20, 30, 40], [-5, -5, 12, 8], [600, 400, 700, 500], [1, 1, 5, 5], [50, 50, 50, 60]])
    conf = np.array([0.9, 0.8, 0.7, 0.6, 0.5])
    cls = np.array([32.0, 0.0, 32.0, 37.0, 32.0])
    dets = detections(xyxy, conf, cls, {32: "ball", 0: "robot"}, width=640, height=480)
    assert [(d.cls, d.x1, d.y1, d.x2, d.y2, d.score) for d in dets] == [
        ("ball", 10.0, 20.0, 30.0, 40.0, 0.9),
        ("robot", 0.0, 0.0, 12.0, 8.0, 0.8),
        ("ball", 600.0, 400.0, 640.0, 480.0, 0.7),  # clipped; the surfboard and the empty box are gone
    ]
    assert dets[0].circle() == (20.0, 30.0, 10.0)


def test_vocabulary_prefers_the_prompts_then_falls_back_to_coco():
    saved = {0: "Soccer Ball", 1: "robot", 2: "goal post"}
    assert choose_vocabulary(saved, PROMPTS) == ({0: "ball", 1: "robot"}, "prompts")
    assert choose_vocabulary(COCO_NAMES, PROMPTS) == ({32: "ball", 0: "robot"}, "COCO")
    with pytest.raises(PipelineError, match="knows none of the ball prompts"):
        choose_vocabulary({0: "cat", 1: "dog"}, PROMPTS)


def test_missing_weights_name_the_file_and_how_to_get_them(tmp_path):
    config = build(PrelabelConfig, {"backend": "yolo_world", "weights": str(tmp_path / "yolov8s-worldv2.pt")},
                   "prelabel")
    with pytest.raises(InputError, match="yolov8s-worldv2.pt.*download .*github.com/ultralytics/assets") as err:
        make_labeller(config)
    assert err.value.path == tmp_path / "yolov8s-worldv2.pt"


def test_prompts_must_be_a_table_of_our_classes(tmp_path):
    with pytest.raises(PipelineError, match="prelabel.prompts: expected"):
        build(PrelabelConfig, {"prompts": ["soccer ball", "robot"]}, "prelabel")
    with pytest.raises(PipelineError, match="prompts: needs at least one 'ball' prompt"):
        build(PrelabelConfig, {"prompts": {"robot": ["robot"]}}, "prelabel")


@pytest.mark.skipif(HAVE_ULTRALYTICS, reason="checks the message shown when ultralytics is absent")
def test_without_ultralytics_the_error_says_how_to_install(tmp_path):
    weights = tmp_path / "w.pt"
    weights.write_bytes(b"not used")
    with pytest.raises(PipelineError, match=r"yolo-world"):
        YoloWorldLabeller(weights, PROMPTS)


def _random_world_model(path, names: dict[int, str], boost: list[int] | None = None):
    """A YOLO-World model from the stock config with random weights, saved like a checkpoint:
    class biases zeroed so random features give scores near 0.5; the ``boost`` classes share one
    text embedding and every other class its opposite, so on any feature one of them wins."""
    import torch
    from ultralytics import YOLOWorld

    torch.manual_seed(0)
    model = YOLOWorld("yolov8s-worldv2.yaml")
    world = model.model
    with torch.no_grad():
        for head in world.model[-1].cv4:
            head.bias.fill_(0.0)
        world.txt_feats = torch.randn(1, len(names), 512)
        if boost:
            direction = torch.randn(512)
            world.txt_feats[0] = -direction
            world.txt_feats[0, boost] = direction
    world.model[-1].nc = len(names)
    world.names = {i: n for i, n in enumerate(names.values())}
    model.save(str(path))
    return path


@needs_ultralytics
def test_end_to_end_with_a_saved_vocabulary(tmp_path):
    weights = _random_world_model(tmp_path / "custom.pt", {0: "soccer ball", 1: "robot", 2: "goal post"})
    labeller = YoloWorldLabeller(weights, PROMPTS, device="cpu", image_size=320, min_score=0.3)
    assert labeller.vocabulary.startswith("prompts from the vocabulary saved")
    assert labeller.our_class == {0: "ball", 1: "robot"}
    rng = np.random.default_rng(0)
    frames = [({"frame_id": f"f{i}"}, rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)) for i in range(3)]
    out = labeller.label(frames)
    assert len(out) == 3 and sum(map(len, out)) > 0
    for dets in out:
        for d in dets:
            assert d.cls in ("ball", "robot") and 0 <= d.x1 < d.x2 <= 320 and 0 <= d.y1 < d.y2 <= 240
            assert d.score >= 0.3
    assert labeller.version.startswith("ultralytics ") and "custom.pt" in labeller.version


@needs_ultralytics
def test_stock_vocabulary_maps_sports_ball_and_person(tmp_path):
    names = {i: f"class{i}" for i in range(80)} | {0: "person", 32: "sports ball"}
    weights = _random_world_model(tmp_path / "stock.pt", names, boost=[0, 32])
    labeller = YoloWorldLabeller(weights, PROMPTS, device="cpu", image_size=320, min_score=0.3)
    assert labeller.our_class == {32: "ball", 0: "robot"}
    assert "COCO vocabulary" in labeller.vocabulary
    frame = np.random.default_rng(1).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    (dets,) = labeller.label([({"frame_id": "f"}, frame)])
    assert dets and {d.cls for d in dets} <= {"ball", "robot"}


@needs_ultralytics
def test_a_file_that_is_not_a_checkpoint_is_refused(tmp_path):
    weights = tmp_path / "broken.pt"
    weights.write_bytes(b"\x00" * 100)
    with pytest.raises(InputError, match="not a YOLO-World checkpoint"):
        YoloWorldLabeller(weights, PROMPTS, device="cpu")
