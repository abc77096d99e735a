"""The ball detector, the ball proposer, their checkpoints, batch augmentation and the task interface training uses."""

from pipeline.models.augment import augment, flip_xyr
from pipeline.models.checkpoint import (
    Checkpoint,
    TransferReport,
    load_checkpoint,
    load_into_detector,
    checkpoint_dict,
    load_proposer,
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
from pipeline.models.proposer import BallProposer, ProposalTask, ProposerConfig
from pipeline.models.task import DetectionTask, Task

__all__ = [
    "BallDetector", "BallProposer", "Checkpoint", "ClassificationHead", "DetectionTask", "FeatureExtractor", "ModelConfig",
    "ProposalTask", "ProposerConfig", "RegressionHead", "SeparableConv", "Task", "TransferReport", "augment", "count_parameters", "flip_xyr",
    "checkpoint_dict", "load_checkpoint", "load_into_detector", "load_proposer", "split_state",
]
