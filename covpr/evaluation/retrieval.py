"""Nearest-neighbour search (inner product on unit vectors = cosine similarity) and the ranking of each
evaluation method.

Search (:func:`retrieve`): exact search by whichever engine is faster on this machine, faiss
``IndexFlatIP`` or a blocked torch matrix product + top-k (``auto``: measured once per machine and library
versions, cached in ``$COVPR_CACHE_DIR`` or ``~/.cache/covpr``; small searches, where either takes
milliseconds, use faiss without measuring; ``COVPR_SEARCH_ENGINE=faiss|torch`` overrides). Above
``APPROX_ABOVE`` database rows (``COVPR_APPROX_ABOVE``; 0 = never) an approximate faiss IVF index is used
instead; ``benchmarks/retrieval.py`` states its recall loss against exact search. Whatever engine finds
the candidates (``k + RESCORE_EXTRA`` of them), they are re-scored in float64 and ordered by (similarity
descending, database index ascending), so rankings do not depend on the engine or its summation order.

Methods: ``single`` (ego descriptor only), ``avg``, ``srf``, ``srf-cluster``, ``srf-learned`` (fused query
descriptor; srf-learned needs the model's gate, ``PlaceNet.gate_params()``; see
:mod:`covpr.models.fusion`), the gated SRFs ``srf-tau``, ``srf-range``, ``srf-consistent`` (they need their
``keep`` mask, :func:`covpr.evaluation.gates.keep_mask`), and ``reorder``: every agent retrieves its own top ``depth`` items; the union is
ranked by the sum of the agents' similarities (an agent adds its similarity to the items in its own list).
With ``depth = Ndb`` this is the same ranking as ``avg``; the short lists are what makes it a re-ranking.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import faiss
import numpy as np
import torch

from ..models.fusion import GATED, GateParams, fuse
from .descriptors import Descriptors

METHODS = ("single", "avg", "reorder", "srf", "srf-cluster", "srf-learned", *GATED)
ENGINES = ("faiss", "torch")
APPROX_ABOVE = 1_000_000
"""Database rows above which :func:`retrieve` uses the approximate IVF index (env ``COVPR_APPROX_ABOVE``)."""
RESCORE_EXTRA = 8
"""Candidates beyond k that are re-scored exactly, so near-ties at rank k resolve the same on any engine."""
SMALL_SEARCH_FLOPS = 2e9
"""Below this many multiply-adds (Q x Ndb x D) the engine is not worth measuring: faiss is used."""
QUERY_BLOCK, DB_BLOCK = 2048, 16384
"""Block sizes of the torch engine: the score block is at most 2048 x 16384 float32 (128 MB)."""


def _faiss_search(db: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    index = faiss.IndexFlatIP(db.shape[1])
    index.add(db)
    return index.search(queries, k)[1]


def _torch_search(db: np.ndarray, queries: np.ndarray, k: int) -> np.ndarray:
    """Blocked exact top-k: (Q, k) int64 indices, -1 where Ndb < k."""
    tdb, tq = torch.from_numpy(db), torch.from_numpy(queries)
    out = np.full((len(queries), k), -1, np.int64)
    for a in range(0, len(queries), QUERY_BLOCK):
        q = tq[a:a + QUERY_BLOCK]
        best_s = torch.full((len(q), 0), -math.inf)
        best_i = torch.zeros((len(q), 0), dtype=torch.int64)
        for b in range(0, len(db), DB_BLOCK):
            s = q @ tdb[b:b + DB_BLOCK].T  # (q, block)
            v, j = torch.topk(s, min(k, s.shape[1]), dim=1)
            allv, alli = torch.cat([best_s, v], 1), torch.cat([best_i, j + b], 1)
            best_s, pos = torch.topk(allv, min(k, allv.shape[1]), dim=1)
            best_i = torch.gather(alli, 1, pos)
        out[a:a + len(q), :best_i.shape[1]] = best_i.numpy()
    return out


def approximate_index(db: np.ndarray, nprobe: int = 16, seed: int = 0) -> faiss.Index:
    """An IVF-Flat inner-product index over ``db`` (Ndb, D): ~4 sqrt(Ndb) lists, trained on a seeded sample
    of at most 64 rows per list; ``nprobe`` lists are searched per query."""
    n, d = db.shape
    nlist = max(1, min(int(4 * math.sqrt(n)), n // 39))
    quantizer = faiss.IndexFlatIP(d)
    index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_INNER_PRODUCT)
    rng = np.random.default_rng(seed)
    sample = db[np.sort(rng.choice(n, size=min(n, 64 * nlist), replace=False))]
    index.cp.seed = seed
    index.train(sample)
    index.add(db)
    index.nprobe = min(nprobe, nlist)
    return index


def _cache_file() -> Path:
    root = os.environ.get("COVPR_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache", "covpr")
    return Path(root) / "search_engine.json"


def _machine_key() -> str:
    from ..machine import machine_info

    return f"{machine_info()} | faiss {faiss.__version__} | torch {torch.__version__} x{torch.get_num_threads()}"


def measure_engines(db_rows: int = 16384, dim: int = 1024, queries: int = 256, k: int = 10) -> dict[str, float]:
    """Seconds per exact search of a random (db_rows, dim) database for each engine (best of 2 runs)."""
    rng = np.random.default_rng(0)
    db = rng.standard_normal((db_rows, dim), dtype=np.float32)
    q = db[:queries].copy()
    out = {}
    for name, fn in (("faiss", _faiss_search), ("torch", _torch_search)):
        best = math.inf
        for _ in range(2):
            t = time.perf_counter()
            fn(db, q, k)
            best = min(best, time.perf_counter() - t)
        out[name] = best
    return out


def exact_engine() -> str:
    """The exact-search engine to use: ``COVPR_SEARCH_ENGINE`` if set, else the faster one on this machine
    (measured on first use, then read from the cache file)."""
    forced = os.environ.get("COVPR_SEARCH_ENGINE", "").strip()
    if forced:
        if forced not in ENGINES:
            raise ValueError(f"COVPR_SEARCH_ENGINE: expected one of {', '.join(ENGINES)}, got {forced!r}")
        return forced
    path, key = _cache_file(), _machine_key()
    try:
        cached = json.loads(path.read_text())
        if cached.get("machine") == key and cached.get("engine") in ENGINES:
            return cached["engine"]
    except (OSError, ValueError):
        pass
    seconds = measure_engines()
    engine = min(seconds, key=seconds.get)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"machine": key, "engine": engine, "seconds": seconds}))
        tmp.replace(path)
    except OSError:
        pass  # a read-only home: measure again next time
    return engine


def retrieve(db: np.ndarray, queries: np.ndarray, k: int, engine: str = "auto",
             approximate_above: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """db (Ndb, D), queries (Q, D) float32 unit rows -> similarities (Q, k) float32, indices (Q, k) int64
    in descending similarity (ties: lower index first); -1 (similarity -inf) where Ndb < k.

    engine : "auto" (see the module docstring), "faiss" or "torch" for exact search, "approximate" for
             the IVF index. approximate_above : database rows above which "auto" goes approximate.
    """
    db = np.ascontiguousarray(db, np.float32)
    queries = np.ascontiguousarray(queries, np.float32)
    nq, ndb = len(queries), len(db)
    if approximate_above is None:
        approximate_above = int(os.environ.get("COVPR_APPROX_ABOVE", APPROX_ABOVE))
    if engine == "auto":
        if approximate_above and ndb > approximate_above:
            engine = "approximate"
        elif nq * ndb * db.shape[1] < SMALL_SEARCH_FLOPS:
            engine = "faiss"
        else:
            engine = exact_engine()
    kc = min(k + RESCORE_EXTRA, ndb)
    if ndb == 0 or nq == 0:
        cand = np.full((nq, 0), -1, np.int64)
    elif engine == "faiss":
        cand = _faiss_search(db, queries, kc)
    elif engine == "torch":
        cand = _torch_search(db, queries, kc)
    elif engine == "approximate":
        cand = approximate_index(db).search(queries, kc)[1]
    else:
        raise ValueError(f"engine: expected auto, faiss, torch or approximate, got {engine!r}")
    # exact float64 re-scoring of the candidates, ordered by (-similarity, index)
    safe = np.where(cand >= 0, cand, 0)
    score = np.zeros(cand.shape)
    step = max(1, (64 << 20) // max(1, 8 * cand.shape[1] * db.shape[1]))  # float64 gathers of at most 64 MB
    for a in range(0, nq, step):
        score[a:a + step] = np.einsum("qd,qkd->qk", queries[a:a + step].astype(np.float64),
                                      db[safe[a:a + step]].astype(np.float64))
    score[cand < 0] = -np.inf
    order = np.lexsort((np.where(cand >= 0, cand, np.iinfo(np.int64).max), -score), axis=1)[:, :k]
    idx = np.take_along_axis(cand, order, 1)
    sims = np.take_along_axis(score, order, 1).astype(np.float32)
    if idx.shape[1] < k:  # fewer database rows than k
        pad = k - idx.shape[1]
        idx = np.concatenate([idx, np.full((nq, pad), -1, np.int64)], 1)
        sims = np.concatenate([sims, np.full((nq, pad), -np.inf, np.float32)], 1)
    return sims, idx


def fused_queries(desc: Descriptors, method: str, num_clusters: int | None = None,
                  gate: GateParams | None = None, keep: np.ndarray | None = None) -> np.ndarray:
    """(Q, D) query descriptors of a fusion method (or ``single``); ``keep`` (Q, N): a gated method's gate
    (bool; srf-confidence's weights, float)."""
    if method == "single":
        return desc.agents[:, 0]
    agents = torch.from_numpy(desc.agents)
    valid = torch.from_numpy(desc.valid)
    return fuse(agents[:, 0], agents[:, 1:], method, num_clusters, valid[:, 1:], gate,
                None if keep is None else torch.from_numpy(np.asarray(keep))).numpy()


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
                reorder_depth: int = 25, gate: GateParams | None = None, keep: np.ndarray | None = None
                ) -> np.ndarray:
    """(Q, k) ranked database indices for one evaluation method (``gate``: srf-learned's; ``keep``: a gated
    method's (Q, N) gate)."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    if method == "reorder":
        return reorder(desc, k, reorder_depth)
    return retrieve(desc.database, fused_queries(desc, method, num_clusters, gate, keep), k)[1]
