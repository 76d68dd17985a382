"""Exact search engines agree with a numpy reference (ties to the lower index), the engine choice is
measured once and cached (and overridable), and the approximate index keeps most of exact recall."""

import json

import numpy as np
import pytest

from covpr.evaluation import retrieval as R


def _unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("engine", ["faiss", "torch"])
def test_exact_engines_match_numpy_with_ties_to_the_lower_index(engine, monkeypatch):
    monkeypatch.setattr(R, "DB_BLOCK", 7)  # several database blocks to merge
    monkeypatch.setattr(R, "QUERY_BLOCK", 3)
    rng = np.random.default_rng(0)
    db = _unit(rng.normal(size=(40, 8)))
    db[25] = db[3]  # an exact tie: index 3 must come first
    q = _unit(np.concatenate([db[[3]] + 0.01, rng.normal(size=(6, 8))]))
    sims, idx = R.retrieve(db, q, 5, engine=engine)
    s64 = q.astype(np.float64) @ db.astype(np.float64).T
    ref = np.lexsort((np.broadcast_to(np.arange(40), s64.shape), -s64), axis=1)[:, :5]
    assert np.array_equal(idx, ref)
    assert idx[0, :2].tolist() == [3, 25]
    np.testing.assert_allclose(sims, np.take_along_axis(s64, ref, 1), rtol=1e-6)


def test_fewer_database_rows_than_k_are_padded():
    db = _unit(np.eye(3, 4) + 0.1)
    sims, idx = R.retrieve(db, db[:2], 5, engine="torch")
    assert idx.shape == (2, 5) and (idx[:, 3:] == -1).all() and np.isneginf(sims[:, 3:]).all()
    assert idx[:, 0].tolist() == [0, 1]


def test_engine_choice_is_cached_and_overridable(tmp_path, monkeypatch):
    monkeypatch.setenv("COVPR_CACHE_DIR", str(tmp_path))
    monkeypatch.delenv("COVPR_SEARCH_ENGINE", raising=False)
    calls = []
    monkeypatch.setattr(R, "measure_engines", lambda: calls.append(1) or {"faiss": 2.0, "torch": 1.0})
    assert R.exact_engine() == "torch" and R.exact_engine() == "torch"
    assert len(calls) == 1  # measured once, then read back
    assert json.loads((tmp_path / "search_engine.json").read_text())["engine"] == "torch"
    monkeypatch.setenv("COVPR_SEARCH_ENGINE", "faiss")
    assert R.exact_engine() == "faiss"
    monkeypatch.setenv("COVPR_SEARCH_ENGINE", "gpu")
    with pytest.raises(ValueError, match="COVPR_SEARCH_ENGINE"):
        R.exact_engine()


def test_approximate_index_above_the_threshold_keeps_recall():
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(20, 16))
    db = _unit(centres[rng.integers(20, size=3000)] + 0.3 * rng.normal(size=(3000, 16)))
    q = _unit(db[rng.choice(3000, 100, replace=False)] + 0.05 * rng.normal(size=(100, 16)))
    _, exact = R.retrieve(db, q, 10, engine="faiss")
    _, approx = R.retrieve(db, q, 10, approximate_above=2000)  # auto: above the threshold -> IVF
    overlap = np.mean([len(set(a) & set(e)) / 10 for a, e in zip(approx, exact, strict=True)])
    assert overlap >= 0.9
    assert (approx[:, 0] == exact[:, 0]).mean() >= 0.95
