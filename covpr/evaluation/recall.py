"""Recall@K: a query is correct at K when one of its top K database items lies within ``threshold_m``
metres of the **ego** camera position (and in the same scene when scenes are given). Error = 1 - recall."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def hits_at_k(ranked_positions: np.ndarray, ego_positions: np.ndarray, db_positions: np.ndarray,
              ks: Sequence[int], threshold_m: float, ego_scenes: np.ndarray | None = None,
              db_scenes: np.ndarray | None = None) -> np.ndarray:
    """Per-query correctness (Q, len(ks)) bool.

    ranked_positions : (Q, >= max(ks)) int database indices in rank order (-1 = no item, never correct).
    ego_positions    : (Q, 3) metres.   db_positions : (Ndb, 3) metres.
    ego_scenes, db_scenes : optional (Q,) / (Ndb,) scene labels; items of another scene are never correct.
    """
    ranked = np.asarray(ranked_positions, np.int64)
    kmax = max(ks)
    if ranked.ndim != 2 or ranked.shape[1] < kmax:
        raise ValueError(f"ranked_positions: expected (Q, >= {kmax}), got {ranked.shape}")
    ranked = ranked[:, :kmax]
    safe = np.where(ranked >= 0, ranked, 0)
    dist = np.linalg.norm(np.asarray(db_positions)[safe] - np.asarray(ego_positions)[:, None, :], axis=2)
    ok = (ranked >= 0) & (dist <= threshold_m)  # (Q, kmax)
    if ego_scenes is not None and db_scenes is not None:
        ok &= np.asarray(db_scenes)[safe] == np.asarray(ego_scenes)[:, None]
    first = np.cumsum(ok, axis=1) > 0
    return np.stack([first[:, k - 1] for k in ks], axis=1)


def recall_at_k(ranked_positions: np.ndarray, ego_positions: np.ndarray, db_positions: np.ndarray,
                ks: Sequence[int], threshold_m: float, ego_scenes: np.ndarray | None = None,
                db_scenes: np.ndarray | None = None) -> dict[int, float]:
    """{K: fraction of queries correct at K} (see :func:`hits_at_k`); 0 queries give 0.0."""
    hits = hits_at_k(ranked_positions, ego_positions, db_positions, ks, threshold_m, ego_scenes, db_scenes)
    return {int(k): float(hits[:, j].mean()) if len(hits) else 0.0 for j, k in enumerate(ks)}
