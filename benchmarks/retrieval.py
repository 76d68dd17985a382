"""Exact nearest-neighbour search: faiss IndexFlatIP against a torch matrix product + topk.

Default: 100k database x 1k queries at 16,384-d (6.5 GB float32 database). Shrink with --db if memory
requires. Usage: .venv/bin/python benchmarks/retrieval.py [--db 100000] [--queries 1000] [--dim 16384]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import faiss
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, markdown_table, peak_rss_mib  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--db", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--dim", type=int, default=16384)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=20_000, help="database rows per torch matmul block")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    db = np.empty((a.db, a.dim), np.float32)
    for i in range(0, a.db, 10_000):  # fill in blocks: no float64 temporaries of the full size
        blk = rng.standard_normal((min(10_000, a.db - i), a.dim), dtype=np.float32)
        db[i:i + len(blk)] = blk / np.linalg.norm(blk, axis=1, keepdims=True)
    q = db[rng.choice(a.db, a.queries, replace=False)] + 0.01 * rng.standard_normal((a.queries, a.dim), dtype=np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)

    t0 = time.perf_counter()
    index = faiss.IndexFlatIP(a.dim)
    index.add(db)
    t_add = time.perf_counter() - t0
    t0 = time.perf_counter()
    _, fi = index.search(q, a.k)
    t_faiss = time.perf_counter() - t0
    del index

    tdb, tq = torch.from_numpy(db), torch.from_numpy(q)
    t0 = time.perf_counter()
    best_s = torch.full((a.queries, a.k), -np.inf)
    best_i = torch.zeros((a.queries, a.k), dtype=torch.int64)
    for i in range(0, a.db, a.chunk):  # blocked: the full 1k x 100k score matrix is only 400 MB, but blocks cap it
        s = tq @ tdb[i:i + a.chunk].T
        v, j = torch.topk(s, min(a.k, s.shape[1]), dim=1)
        allv, alli = torch.cat([best_s, v], 1), torch.cat([best_i, j + i], 1)
        best_s, pos = torch.topk(allv, a.k, dim=1)
        best_i = torch.gather(alli, 1, pos)
    t_torch = time.perf_counter() - t0
    agree = float((best_i.numpy()[:, 0] == fi[:, 0]).mean())
    gb = db.nbytes / 1e9
    print(machine_info())
    print(f"faiss {faiss.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads); "
          f"db {a.db} x {a.dim} float32 = {gb:.1f} GB, {a.queries} queries, top-{a.k}; top-1 agreement {agree:.3f}")
    print(markdown_table(["method", "index build s", "search s", "queries/s", "db GB/s scanned"],
                         [["faiss IndexFlatIP", t_add, t_faiss, a.queries / t_faiss, gb / t_faiss],
                          ["torch matmul+topk", 0.0, t_torch, a.queries / t_torch, gb / t_torch]]))
    print(f"peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
