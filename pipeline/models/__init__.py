"""The ball detector, its checkpoints, batch augmentation and the task interface training uses."""

from pipeline.models.augment import augment, flip_xyr
from pipeline.models.checkpoint import (
    Checkpoint,
    TransferReport,
    load_checkpoint,
    load_into_detector,
    save_checkpoint,
    split_state,
)
from pipeline.models.detector import (
    BallDetector,
    ClassificationHead,
    FeatureExtractor,
    ModelConfig,
    RegressionHead,
    SeparableConv,
    count_parameters,
)
from pipeline.models.task import DetectionTask, Task

__all__ = [
    "BallDetector", "Checkpoint", "ClassificationHead", "DetectionTask", "FeatureExtractor", "ModelConfig",
    "RegressionHead", "SeparableConv", "Task", "TransferReport", "augment", "count_parameters", "flip_xyr",
    "load_checkpoint", "load_into_detector", "save_checkpoint", "split_state",
]
