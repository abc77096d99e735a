"""Checkpoint round trip, transfer into the detector, and refusal of foreign files."""

from __future__ import annotations

import pytest
import torch

from pipeline.checkpoints import save_checkpoint
from pipeline.errors import InputError
from pipeline.models import (
    BallDetector,
    FeatureExtractor,
    ModelConfig,
    load_checkpoint,
    load_into_detector,
    split_state,
)
from pipeline.pretext import TASKS


def _save_detector(path, detector):
    extractor_state, heads_state = split_state(detector)
    save_checkpoint(path, kind="detector", extractor_state=extractor_state, heads_state=heads_state,
                    config=detector.config, metrics={"f1": 0.9}, extra={"epoch": 3, "seed": 1})


def test_round_trip(tmp_path):
    detector = BallDetector(ModelConfig(norm="batch"))
    path = tmp_path / "ckpt" / "detector.pt"
    _save_detector(path, detector)
    assert [p.name for p in path.parent.iterdir()] == ["detector.pt"]  # no temporary left behind
    ckpt = load_checkpoint(path)
    assert ckpt.kind == "detector" and ckpt.config == detector.config
    assert ckpt.metrics == {"f1": 0.9} and ckpt.extra == {"epoch": 3, "seed": 1}

    fresh = BallDetector(ckpt.config)
    report = load_into_detector(fresh, ckpt)
    assert not report.missing and not report.mismatched and not report.unexpected
    assert len(report.transferred) == len(detector.state_dict())
    images = torch.rand(4, 3, 32, 32) * 255
    detector.eval(), fresh.eval()
    for a, b in zip(detector(images), fresh(images)):
        torch.testing.assert_close(a, b)


def test_pretext_checkpoint_transfers_the_extractor_only(tmp_path):
    model = TASKS["colorization"]().build(FeatureExtractor())
    extractor_state, heads_state = split_state(model)
    path = tmp_path / "colorization.pt"
    save_checkpoint(path, kind="colorization", extractor_state=extractor_state, heads_state=heads_state,
                    config=model.extractor.config, metrics={"loss": 0.01}, extra={})
    detector = BallDetector()
    report = load_into_detector(detector, path)
    assert sorted(report.transferred) == sorted(f"extractor.{k}" for k in extractor_state)
    assert report.missing and all(k.startswith(("classifier.", "regressor.")) for k in report.missing)
    assert report.unexpected and all(k.startswith("decoder.") for k in report.unexpected)
    assert not report.mismatched
    for key, value in model.extractor.state_dict().items():
        torch.testing.assert_close(detector.extractor.state_dict()[key], value)
    assert "transferred" in report.summary()


def test_other_patch_size_reports_head_shape_mismatch(tmp_path):
    _save_detector(tmp_path / "d.pt", BallDetector())
    report = load_into_detector(BallDetector(ModelConfig(patch_size=48)), tmp_path / "d.pt")
    assert report.mismatched == ["classifier.net.0.weight", "regressor.net.0.weight"]
    assert "extractor.stages.0.0.depthwise.weight" in report.transferred


def test_foreign_files_give_input_error(tmp_path):
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(InputError, match="not a checkpoint") as err:
        load_checkpoint(text)
    assert err.value.path == text
    plain = tmp_path / "plain.pt"
    torch.save(BallDetector().state_dict(), plain)  # a bare state dict is not ours either
    with pytest.raises(InputError, match="format marker"):
        load_checkpoint(plain)
    with pytest.raises(InputError, match="no such"):
        load_into_detector(BallDetector(), tmp_path / "missing.pt")


def test_extra_must_be_plain_values(tmp_path):
    state, _ = split_state(BallDetector())
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "x.pt", kind="detector", extractor_state=state, config=ModelConfig(),
                        extra={"path": tmp_path})
    assert not list(tmp_path.iterdir())
