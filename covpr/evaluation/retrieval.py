"""Nearest-neighbour search with faiss (exact inner product on unit vectors = cosine similarity) and the
ranking of each evaluation method.

Methods: ``single`` (ego descriptor only), ``avg``, ``srf``, ``srf-cluster``, ``srf-learned`` (fused query
descriptor; srf-learned needs the model's gate, ``PlaceNet.gate_params()``; see
:mod:`covpr.models.fusion`), and ``reorder``: every agent retrieves its own top ``depth`` items; the union is
ranked by the sum of the agents' similarities (an agent adds its similarity to the items in its own list).
With ``depth = Ndb`` this is the same ranking as ``avg``; the short lists are what makes it a re-ranking.
"""

from __future__ import annotations

import faiss
import numpy as np
import torch

from ..models.fusion import GateParams, fuse
from .descriptors import Descriptors

METHODS = ("single", "avg", "reorder", "srf", "srf-cluster", "srf-learned")


def retrieve(db: np.ndarray, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """db (Ndb, D), queries (Q, D) float32 unit rows -> similarities (Q, k) float32, indices (Q, k) int64
    in descending similarity; -1 where Ndb < k."""
    db = np.ascontiguousarray(db, np.float32)
    queries = np.ascontiguousarray(queries, np.float32)
    index = faiss.IndexFlatIP(db.shape[1])
    index.add(db)
    sims, idx = index.search(queries, k)
    return sims, idx


def fused_queries(desc: Descriptors, method: str, num_clusters: int | None = None,
                  gate: GateParams | None = None) -> np.ndarray:
    """(Q, D) query descriptors for ``single``, ``avg``, ``srf``, ``srf-cluster`` or ``srf-learned``."""
    if method == "single":
        return desc.agents[:, 0]
    agents = torch.from_numpy(desc.agents)
    valid = torch.from_numpy(desc.valid)
    return fuse(agents[:, 0], agents[:, 1:], method, num_clusters, valid[:, 1:], gate).numpy()


def reorder(desc: Descriptors, k: int, depth: int) -> np.ndarray:
    """(Q, k) database indices ranked by summed similarity over the agents' own top-``depth`` lists."""
    depth = max(depth, k)
    q, a, d = desc.agents.shape
    sims, idx = retrieve(desc.database, desc.agents.reshape(q * a, d), depth)
    sims, idx = sims.reshape(q, a, depth), idx.reshape(q, a, depth)
    out = np.full((q, k), -1, np.int64)
    for i in range(q):
        v = desc.valid[i][:, None] & (idx[i] >= 0)
        cand, inv = np.unique(idx[i][v], return_inverse=True)
        score = np.zeros(len(cand))
        np.add.at(score, inv, sims[i][v])
        order = np.lexsort((cand, -score))[:k]  # ties broken by database index: deterministic
        out[i, : len(order)] = cand[order]
    return out


def rank_method(desc: Descriptors, method: str, k: int, num_clusters: int | None = None,
                reorder_depth: int = 25, gate: GateParams | None = None) -> np.ndarray:
    """(Q, k) ranked database indices for one evaluation method (``gate``: srf-learned's)."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if method == "reorder":
        return reorder(desc, k, reorder_depth)
    return retrieve(desc.database, fused_queries(desc, method, num_clusters, gate), k)[1]
