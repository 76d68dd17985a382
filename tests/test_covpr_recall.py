"""recall@K on hand-made poses and descriptors; faiss retrieval; re-ordering."""

import numpy as np
import pytest

from covpr.evaluation.descriptors import Descriptors
from covpr.evaluation.recall import hits_at_k, recall_at_k
from covpr.evaluation.retrieval import rank_method, reorder, retrieve


def test_recall_at_k_exact_on_hand_made_rankings():
    db = np.array([[0, 0, 1], [1, 0, 1], [5, 0, 1], [10, 0, 1]], float)
    ego = np.array([[0.2, 0, 1], [5, 1.0, 1], [20, 0, 1]], float)
    ranked = np.array([[0, 3, 2], [3, 0, 2], [0, 1, 2]])  # q0 hit@1, q1 hit@3 (db 2 at 1.0 m), q2 never
    assert recall_at_k(ranked, ego, db, (1, 2, 3), 1.5) == {1: 1 / 3, 2: 1 / 3, 3: 2 / 3}
    # a tighter threshold removes q1's hit (1.0 m away)
    assert recall_at_k(ranked, ego, db, (1, 3), 0.9) == {1: 1 / 3, 3: 1 / 3}
    # the threshold is inclusive, and a -1 (no item) is never correct
    assert hits_at_k(np.array([[1, -1]]), np.array([[0, 0, 1.0]]), db, (1, 2), 1.0).tolist() == [[True, True]]
    assert hits_at_k(np.array([[-1, 1]]), np.array([[1, 0, 1.0]]), db, (1, 2), 0.5).tolist() == [[False, True]]


def test_recall_uses_the_ego_position_and_scene():
    db = np.array([[0, 0, 0], [3, 0, 0]], float)
    ego = np.array([[0, 0, 0]], float)
    ranked = np.array([[1, 0]])
    assert recall_at_k(ranked, ego, db, (1, 2), 1.5) == {1: 0.0, 2: 1.0}
    # same coordinates in another scene do not count
    got = recall_at_k(ranked, ego, db, (1, 2), 1.5, ego_scenes=np.array([0]), db_scenes=np.array([0, 1]))
    assert got == {1: 0.0, 2: 1.0}
    got = recall_at_k(ranked, ego, db, (1, 2), 1.5, ego_scenes=np.array([1]), db_scenes=np.array([0, 1]))
    assert got == {1: 0.0, 2: 0.0}


def test_retrieve_matches_numpy_ranking():
    rng = np.random.default_rng(0)
    db = rng.normal(size=(50, 16)).astype(np.float32)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    q = rng.normal(size=(7, 16)).astype(np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    sims, idx = retrieve(db, q, 5)
    ref = np.argsort(-(q @ db.T), axis=1)[:, :5]
    assert np.array_equal(idx, ref)
    np.testing.assert_allclose(sims, np.take_along_axis(q @ db.T, ref, 1), rtol=1e-5)


def _desc(agents, valid, db):
    norm = lambda x: (x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)).astype(np.float32)  # noqa: E731
    return Descriptors(norm(np.asarray(db, float)), norm(np.asarray(agents, float)), np.asarray(valid))


def test_reorder_sums_similarities_over_agents_lists():
    db = [[1, 0, 0], [0, 1, 0], [0.7, 0.7, 0], [0, 0, 1]]
    # ego prefers db0 then db2; collaborator prefers db1 then db2: db2 is in both lists and wins
    d = _desc([[[1, 0.1, 0], [0.1, 1, 0]]], [[True, True]], db)
    assert reorder(d, k=2, depth=2)[0].tolist()[0] == 2
    # padded collaborator is ignored: ego ranking
    d2 = _desc([[[1, 0.1, 0], [0.1, 1, 0]]], [[True, False]], db)
    assert reorder(d2, k=2, depth=2)[0].tolist() == rank_method(d2, "single", 2)[0].tolist()


def test_rank_method_rejects_unknown():
    d = _desc([[[1, 0]]], [[True]], [[1, 0]])
    with pytest.raises(ValueError, match="method"):
        rank_method(d, "max", 1)
