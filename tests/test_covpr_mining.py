"""Hard-negative mining picks margin violators, never a positive or a non-negative; the loss."""

import numpy as np
import torch

from covpr.training.loss import triplet_loss
from covpr.training.mining import mine_query


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def test_mining_picks_violating_negatives_and_never_a_positive():
    rng = np.random.default_rng(0)
    d = 8
    q = _unit(rng.normal(size=d))
    db = _unit(rng.normal(size=(40, d)))
    db[0] = _unit(q + 0.4 * rng.normal(size=d))  # positive, not the closest item
    db[1] = _unit(q + 0.02 * rng.normal(size=d))  # non-negative (within neg radius), closest of all
    db[2] = _unit(q + 0.03 * rng.normal(size=d))  # a positive very close to the query
    db[10:13] = _unit(q + 0.2 * rng.normal(size=(3, d)))  # hard negatives: violate the margin
    positives, non_negatives = np.array([0, 2]), np.array([0, 1, 2, 3])
    m = mine_query(q, db, positives, non_negatives, np.full(5, -1), num_negatives=5, pool_size=40,
                   margin=0.5, rng=rng)
    assert m.positive == 2  # the best-matching potential positive
    assert not set(m.negatives) & set(non_negatives.tolist())
    d_all = np.linalg.norm(db - q, axis=1)
    assert set(m.negatives[:3]) == {10, 11, 12}
    np.testing.assert_allclose(m.d_neg, d_all[m.negatives], rtol=1e-6)
    assert m.violating.tolist() == (d_all[m.negatives] < d_all[2] + 0.5).tolist()
    assert m.violating[:3].all() and m.any_violating
    # nearest first among all negatives
    neg_all = np.setdiff1d(np.arange(40), non_negatives)
    assert m.negatives.tolist() == neg_all[np.argsort(d_all[neg_all])][:5].tolist()


def test_previous_hardest_are_kept_in_the_pool():
    rng = np.random.default_rng(1)
    q = _unit(rng.normal(size=4))
    db = _unit(rng.normal(size=(1000, 4)))
    db[500] = _unit(q + 0.01)
    m = mine_query(q, db, np.array([0]), np.array([0]), np.array([500, -1]), 2, pool_size=5, margin=0.1, rng=rng)
    assert m.negatives[0] == 500


def test_triplet_loss_formula():
    q = torch.tensor([[1.0, 0.0]])
    p = torch.tensor([[0.0, 1.0]])  # d_pos = sqrt 2
    n = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]])  # d_neg = 0, 2
    got = triplet_loss(q, p, n, margin=0.1)
    expect = (max(0, 2**0.5 - 0 + 0.1) + max(0, 2**0.5 - 2 + 0.1)) / 2
    assert abs(float(got) - expect) < 1e-6
