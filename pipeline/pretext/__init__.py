"""Self-supervised pretext tasks on the shared feature extractor, all behind the ``Task`` interface
(pipeline.models.task): ``TASKS[name](**params)`` gives a task a generic loop can train."""

from pipeline.models.task import Task
from pipeline.pretext.colorization import ColorizationTask
from pipeline.pretext.common import Decoder, GrayEncoderDecoder, grayscale
from pipeline.pretext.edge import SOBEL_MAX, EdgeTask, edge_targets, sobel_magnitude
from pipeline.pretext.triplet import (
    EmbeddingNet,
    PKSampler,
    TripletTask,
    batch_hard_mine,
    batch_hard_triplet_loss,
    pairwise_distances,
)

TASKS: dict[str, type[Task]] = {
    "colorization": ColorizationTask,
    "edge": EdgeTask,
    "triplet": TripletTask,
}

__all__ = [
    "SOBEL_MAX", "TASKS", "ColorizationTask", "Decoder", "EdgeTask", "EmbeddingNet", "GrayEncoderDecoder",
    "PKSampler", "TripletTask", "batch_hard_mine", "batch_hard_triplet_loss", "edge_targets", "grayscale",
    "pairwise_distances", "sobel_magnitude",
]
