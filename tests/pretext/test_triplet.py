"""Batch-hard mining against a constructed batch and a brute-force reference; the P x K sampler."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from pipeline.pretext import PKSampler, batch_hard_mine, batch_hard_triplet_loss, pairwise_distances


def test_mining_picks_the_hardest_triplets_of_a_constructed_batch():
    # Points on a line: balls at 0, 1, 5; non-balls at 3, 10.
    emb = torch.tensor([[0.0], [1.0], [5.0], [3.0], [10.0]])
    labels = torch.tensor([1, 1, 1, 0, 0])
    a, p, n = batch_hard_mine(pairwise_distances(emb), labels, labels == 1)
    assert a.tolist() == [0, 1, 2]
    assert p.tolist() == [2, 2, 0]  # farthest other ball
    assert n.tolist() == [3, 3, 3]  # nearest non-ball
    loss, active = batch_hard_triplet_loss(emb, labels, margin=0.5, anchor_mask=labels == 1)
    # hinges: 5 - 3 + .5 = 2.5, 4 - 2 + .5 = 2.5, 5 - 2 + .5 = 3.5
    assert loss.item() == pytest.approx((2.5 + 2.5 + 3.5) / 3, rel=1e-5)
    assert active.item() == 1.0


def _brute_force(emb: np.ndarray, labels: np.ndarray, margin: float, ball_only: bool) -> tuple[float, float]:
    """Loop over every (anchor, positive, negative); per anchor the largest hinge = the batch-hard one."""
    per_anchor = []
    for a in range(len(emb)):
        if ball_only and labels[a] != 1:
            continue
        hinges = [max(np.linalg.norm(emb[a] - emb[p]) - np.linalg.norm(emb[a] - emb[n]) + margin, 0.0)
                  for p, n in itertools.product(range(len(emb)), repeat=2)
                  if p != a and labels[p] == labels[a] and labels[n] != labels[a]]
        if hinges:
            per_anchor.append(max(hinges))
    return float(np.mean(per_anchor)), float(np.mean(np.array(per_anchor) > 0))


@pytest.mark.parametrize("ball_only", [True, False])
def test_mining_agrees_with_brute_force(ball_only):
    rng = np.random.default_rng(0)
    for _ in range(5):
        emb = rng.normal(size=(12, 4))
        emb /= np.linalg.norm(emb, axis=1, keepdims=True)
        labels = rng.integers(0, 2, 12)
        labels[:2] = [0, 1]
        labels[2] = 1
        t_labels = torch.from_numpy(labels)
        loss, active = batch_hard_triplet_loss(torch.from_numpy(emb), t_labels, margin=0.3,
                                               anchor_mask=(t_labels == 1) if ball_only else None)
        ref_loss, ref_active = _brute_force(emb, labels, 0.3, ball_only)
        assert loss.item() == pytest.approx(ref_loss, rel=1e-6, abs=1e-9)
        assert active.item() == pytest.approx(ref_active)


def test_batch_without_valid_anchor_gives_zero_loss():
    emb = torch.randn(4, 8, requires_grad=True)
    loss, active = batch_hard_triplet_loss(emb, torch.ones(4, dtype=torch.long), margin=0.2)
    loss.backward()
    assert loss.item() == 0 and active.item() == 0


def test_pk_sampler_always_gives_both_classes():
    labels = np.array([1] * 7 + [0] * 93)  # few balls: they are cycled
    sampler = PKSampler(labels, k=8, rng=np.random.default_rng(0))
    batches = list(sampler)
    assert len(batches) == len(sampler) == 100 // 16
    for batch in batches:
        assert len(batch) == 16
        assert (labels[batch] == 1).sum() == 8 and (labels[batch] == 0).sum() == 8
    zeros = np.concatenate(batches)[labels[np.concatenate(batches)] == 0]
    assert len(set(zeros)) == len(zeros)  # the big class is not repeated within an epoch
    again = list(PKSampler(labels, k=8, rng=np.random.default_rng(0)))
    assert all(np.array_equal(a, b) for a, b in zip(batches, again))


def test_pk_sampler_needs_two_classes():
    with pytest.raises(ValueError, match="classes"):
        PKSampler(np.zeros(10), k=4)
