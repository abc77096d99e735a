"""Triplet pretext task: an embedding where ball patches cluster away from non-ball patches.

Batch-hard mining (Hermans et al. 2017, "In Defense of the Triplet Loss"): for each anchor,
the farthest positive and the nearest negative in the batch, loss max(d(a,p) - d(a,n) + margin, 0)
averaged over anchors, with d the Euclidean distance of L2-normalised embeddings. Following the
paper, anchors are ball patches (positives other ball patches, negatives non-ball patches):
non-balls (grass, lines, robots) need not form one cluster. ``ball_anchors_only=False`` uses
every patch as an anchor, as Hermans et al. do. Batches come from a P x K sampler so each holds
both classes.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.models.detector import FeatureExtractor
from pipeline.models.task import Labels, Task


class EmbeddingNet(nn.Module):
    """Raw RGB patches -> extractor -> flatten -> linear -> L2-normalised embedding [N, dim]."""

    def __init__(self, extractor: FeatureExtractor, dim: int = 64):
        super().__init__()
        self.extractor = extractor
        self.embed = nn.Linear(extractor.config.feature_dim, dim)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.embed(self.extractor(images).flatten(1)), dim=1)


def pairwise_distances(embeddings: torch.Tensor) -> torch.Tensor:
    """Euclidean distance matrix [N, N]; the clamp keeps sqrt's gradient finite at zero distance."""
    sq = (embeddings * embeddings).sum(1)
    d2 = sq[:, None] + sq[None, :] - 2 * embeddings @ embeddings.T
    return d2.clamp(min=1e-12).sqrt()


def batch_hard_mine(distances: torch.Tensor, labels: torch.Tensor,
                    anchor_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Indices (anchors, hardest positives, hardest negatives) of the batch-hard triplets.

    Only anchors allowed by ``anchor_mask`` that have at least one positive (same label, not
    themselves) and one negative in the batch are returned.
    """
    n = labels.shape[0]
    same = labels[:, None] == labels[None, :]
    positive = same & ~torch.eye(n, dtype=torch.bool, device=labels.device)
    negative = ~same
    valid = positive.any(1) & negative.any(1)
    if anchor_mask is not None:
        valid &= anchor_mask
    inf = torch.tensor(float("inf"), device=distances.device)
    hardest_positive = torch.where(positive, distances, -inf).argmax(1)
    hardest_negative = torch.where(negative, distances, inf).argmin(1)
    anchors = valid.nonzero()[:, 0]
    return anchors, hardest_positive[anchors], hardest_negative[anchors]


def batch_hard_triplet_loss(embeddings: torch.Tensor, labels: torch.Tensor, margin: float,
                            anchor_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean hinge loss over the mined triplets, fraction of them with a positive loss).

    A batch without any valid anchor gives a zero loss that still backpropagates (to nothing).
    """
    distances = pairwise_distances(embeddings)
    a, p, n = batch_hard_mine(distances, labels, anchor_mask)
    if a.numel() == 0:
        zero = embeddings.sum() * 0
        return zero, zero.detach()
    hinge = F.relu(distances[a, p] - distances[a, n] + margin)
    return hinge.mean(), (hinge > 0).float().mean()


def separation_auc(embeddings: torch.Tensor, labels: torch.Tensor) -> float:
    """How well the embedding tells balls from the rest: the AUC of the cosine similarity to the
    batch's mean ball embedding (1 = every ball closer than every non-ball; NaN without both).

    Batch-hard loss stays near the margin even when the embedding separates well (the hardest
    triplet of a batch is a mislabelled or half-hidden ball), so the loss alone undersells it."""
    balls = labels == 1
    if balls.all() or not balls.any():
        return float("nan")
    similarity = embeddings @ F.normalize(embeddings[balls].mean(0), dim=0)
    pos, neg = similarity[balls], similarity[~balls]
    greater = (pos[:, None] > neg[None, :]).float().mean() + 0.5 * (pos[:, None] == neg[None, :]).float().mean()
    return greater.item()


class PKSampler:
    """Index batches of K patches from each of P classes (Hermans et al.'s P x K batches).

    With ball / no-ball labels P defaults to 2, so every batch holds K balls and K non-balls.
    Each class is drawn from its own reshuffled queue: all its patches appear before any
    repeats, and a class smaller than the other is cycled (oversampled). An epoch is
    ``batches`` batches (default: as many as cover the dataset once). Seeded through a numpy
    Generator, so iteration is reproducible; each new iteration continues the same stream.
    """

    def __init__(self, labels: np.ndarray, k: int, p: int | None = None, batches: int | None = None,
                 rng: np.random.Generator | int = 0):
        labels = np.asarray(labels)
        self.classes = [np.flatnonzero(labels == c) for c in np.unique(labels)]
        self.p = len(self.classes) if p is None else p
        if self.p < 2 or self.p > len(self.classes):
            raise ValueError(f"P x K batches need 2 <= P <= {len(self.classes)} classes present, got P={self.p}")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.k = k
        self.batches = batches or max(1, len(labels) // (self.p * k))
        self.rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._queues = [np.zeros(0, np.int64) for _ in self.classes]

    def _take(self, c: int) -> np.ndarray:
        taken = []
        need = self.k
        while need:
            if not len(self._queues[c]):
                self._queues[c] = self.rng.permutation(self.classes[c])
            part, self._queues[c] = self._queues[c][:need], self._queues[c][need:]
            taken.append(part)
            need -= len(part)
        return np.concatenate(taken)

    def __len__(self) -> int:
        return self.batches

    def __iter__(self) -> Iterator[np.ndarray]:
        for _ in range(self.batches):
            chosen = self.rng.choice(len(self.classes), self.p, replace=False)
            yield self.rng.permutation(np.concatenate([self._take(c) for c in sorted(chosen)]))


class TripletTask(Task):
    name = "triplet"

    def __init__(self, embedding_dim: int = 64, margin: float = 0.2, ball_anchors_only: bool = True):
        if not isinstance(embedding_dim, int) or isinstance(embedding_dim, bool) or embedding_dim < 1:
            raise ValueError(f"embedding_dim: must be a positive whole number, got {embedding_dim!r}")
        if not isinstance(margin, (int, float)) or isinstance(margin, bool) or not 0 < margin < 10:
            raise ValueError(f"margin: must be a number in (0, 10), got {margin!r}")
        if not isinstance(ball_anchors_only, bool):
            raise ValueError(f"ball_anchors_only: must be true or false, got {ball_anchors_only!r}")
        self.embedding_dim = embedding_dim
        self.margin = margin
        self.ball_anchors_only = ball_anchors_only

    def build(self, extractor: FeatureExtractor) -> EmbeddingNet:
        return EmbeddingNet(extractor, self.embedding_dim)

    def targets(self, images: torch.Tensor, labels: Labels | None) -> dict[str, torch.Tensor]:
        return {"label": labels["label"].to(images.device).long()}

    def loss(self, outputs: torch.Tensor, targets: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        label = targets["label"]
        anchors = label == 1 if self.ball_anchors_only else None
        loss, active = batch_hard_triplet_loss(outputs, label, self.margin, anchors)
        return loss, {"loss": loss.item(), "active_triplets": active.item(),
                      "separation_auc": separation_auc(outputs.detach(), label)}

    def batches(self, labels: np.ndarray, batch_size: int, rng: np.random.Generator) -> Iterator[np.ndarray]:
        """P x K batches of ``batch_size`` // P patches per class, covering the dataset about once."""
        n_classes = len(np.unique(labels))
        return iter(PKSampler(labels, k=max(1, batch_size // n_classes), rng=rng))
