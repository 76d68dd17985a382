"""Hard-negative mining from a descriptor cache (NetVLAD protocol).

For one training query with cached descriptor q: the positive is the potential positive (within
``pos_radius_m``) nearest to q in descriptor space (weak supervision: the best-matching one); negatives are
drawn from a random pool of database frames outside ``neg_radius_m`` plus the query's previous hardest
negatives, and the ``num_negatives`` nearest to q are kept, so those violating the margin
(``d_neg < d_pos + margin``) come first. Non-negatives (and so positives) are never candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MinedQuery:
    """positive : database index. negatives : (M,) database indices, nearest first.
    d_pos : L2 cache distance to the positive. d_neg : (M,) distances. violating : (M,) bool."""

    positive: int
    negatives: np.ndarray
    d_pos: float
    d_neg: np.ndarray
    violating: np.ndarray

    @property
    def any_violating(self) -> bool:
        return bool(self.violating.any())


def mine_query(query_desc: np.ndarray, db_desc: np.ndarray, positives: np.ndarray, non_negatives: np.ndarray,
               previous_hardest: np.ndarray, num_negatives: int, pool_size: int, margin: float,
               rng: np.random.Generator) -> MinedQuery:
    """query_desc (D,), db_desc (Ndb, D) cached unit descriptors; index arrays into the database.

    previous_hardest : (M,) int, -1 entries ignored. Raises ValueError when the database holds no negative.
    """
    ndb = len(db_desc)
    d_p = np.linalg.norm(db_desc[positives] - query_desc, axis=1)
    j = int(np.argmin(d_p))
    pool = rng.choice(ndb, size=min(pool_size, ndb), replace=False)
    prev = previous_hardest[previous_hardest >= 0]
    cand = np.unique(np.concatenate([pool, prev]).astype(np.int64))
    cand = cand[~np.isin(cand, non_negatives)]
    if len(cand) == 0:  # the random pool missed every negative (tiny databases): use all of them
        cand = np.setdiff1d(np.arange(ndb), non_negatives)
        if len(cand) == 0:
            raise ValueError("no database frame lies outside the negative radius of a training query")
    d_n = np.linalg.norm(db_desc[cand] - query_desc, axis=1)
    order = np.argsort(d_n, kind="stable")[:num_negatives]
    if len(order) < num_negatives:  # fewer candidates than requested: repeat the nearest ones
        order = np.resize(order, num_negatives)
    neg, dn = cand[order], d_n[order]
    return MinedQuery(int(positives[j]), neg, float(d_p[j]), dn, dn < d_p[j] + margin)
