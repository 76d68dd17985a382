"""Nearest-neighbour search: faiss IndexFlatIP against the blocked torch matrix product (the two exact
engines ``covpr.evaluation.retrieval`` chooses between), and the approximate IVF index it uses above
``APPROX_ABOVE`` database rows, with its recall loss against exact search, all in one run.

Data: unit-norm descriptors drawn around ``--clusters`` centres (default one per 20 rows; place descriptors
cluster by place, so uniform random vectors would make any approximate index look worse than it is, while
tight clusters would make it look perfect: members of a cluster have cosine similarity about 0.2); queries
are database rows plus noise of norm 0.7 (similarity to their source row about 0.8). Recall loss = 1 - |approximate top-k  intersect  exact top-k| / k, averaged over queries;
top-1 agreement is the fraction of queries whose first item is the exact one.

Default: 100k database x 1k queries at 16,384-d (6.5 GB float32). ``--quick``: 10k x 200 at 2,048-d.
Usage: .venv/bin/python benchmarks/retrieval.py [--db N] [--queries Q] [--dim D] [--quick] [--json PATH]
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
from common import add_result_args, machine_info, markdown_table, peak_rss_mib, write_results_json  # noqa: E402

from covpr.evaluation import retrieval as R  # noqa: E402


def make_data(n: int, nq: int, dim: int, clusters: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((clusters, dim), dtype=np.float32)
    db = np.empty((n, dim), np.float32)
    for i in range(0, n, 10_000):  # in blocks: no float64 temporaries of the full size
        m = min(10_000, n - i)
        blk = 0.5 * centres[rng.integers(clusters, size=m)] + rng.standard_normal((m, dim), dtype=np.float32)
        db[i:i + m] = blk / np.linalg.norm(blk, axis=1, keepdims=True)
    q = db[rng.choice(n, nq, replace=False)] + 0.7 * rng.standard_normal((nq, dim), dtype=np.float32) / np.sqrt(dim)
    return db, (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--db", type=int, default=None)
    ap.add_argument("--queries", type=int, default=None)
    ap.add_argument("--dim", type=int, default=None)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--clusters", type=int, default=None, help="default: database rows / 20")
    ap.add_argument("--nprobe", type=int, default=16)
    add_result_args(ap)
    a = ap.parse_args()
    n = a.db or (10_000 if a.quick else 100_000)
    nq = a.queries or (200 if a.quick else 1000)
    dim = a.dim or (2048 if a.quick else 16384)
    db, q = make_data(n, nq, dim, a.clusters or max(1, n // 20))

    fi, t_faiss = timed(lambda: R._faiss_search(db, q, a.k))
    ti, t_torch = timed(lambda: R._torch_search(db, q, a.k))
    index, t_build = timed(lambda: R.approximate_index(db, nprobe=a.nprobe))
    ai, t_ivf = timed(lambda: index.search(q, a.k)[1])
    engine, t_choose = timed(R.exact_engine)  # measured once per machine (then cached): outside the timing
    (_, ri), t_retrieve = timed(lambda: R.retrieve(db, q, a.k, approximate_above=0))  # exact, engine "auto"
    overlap = float(np.mean([len(set(x) & set(y)) / a.k for x, y in zip(ai, fi, strict=True)]))
    top1 = float((ai[:, 0] == fi[:, 0]).mean())
    gb = db.nbytes / 1e9
    print(machine_info(with_torch=True))
    print(f"faiss {faiss.__version__}; db {n} x {dim} float32 = {gb:.2f} GB ({a.clusters or max(1, n // 20)} clusters), {nq} queries, "
          f"top-{a.k}; shared machine: compare within this run")
    print(markdown_table(
        ["method", "index build s", "search s", "queries/s", f"recall of exact top-{a.k}", "top-1 = exact"],
        [["faiss IndexFlatIP (exact)", 0.0, t_faiss, nq / t_faiss, 1.0, 1.0],
         ["torch blocked matmul + topk (exact)", 0.0, t_torch, nq / t_torch,
          float(np.mean([len(set(x) & set(y)) / a.k for x, y in zip(ti, fi, strict=True)])),
          float((ti[:, 0] == fi[:, 0]).mean())],
         [f"retrieve(): auto -> {engine}, float64 re-score", 0.0, t_retrieve, nq / t_retrieve,
          float(np.mean([len(set(x) & set(y)) / a.k for x, y in zip(ri, fi, strict=True)])),
          float((ri[:, 0] == fi[:, 0]).mean())],
         [f"faiss IVF-Flat (approximate, {index.nlist} lists, nprobe {index.nprobe})", t_build, t_ivf,
          nq / t_ivf, overlap, top1]]))
    print(f"approximate index recall loss against exact search: {1 - overlap:.3f} (top-{a.k}), "
          f"top-1 disagreement {1 - top1:.3f}; peak RSS {peak_rss_mib():.0f} MiB")
    write_results_json(a.json, "retrieval",
                       {"faiss_flat_queries_s": nq / t_faiss, "torch_blocked_queries_s": nq / t_torch,
                        "retrieve_auto_queries_s": nq / t_retrieve, "ivf_queries_s": nq / t_ivf,
                        "ivf_build_s": t_build},
                       {"torch_vs_faiss": t_faiss / t_torch, "ivf_vs_exact_speed": min(t_faiss, t_torch) / t_ivf,
                        "ivf_recall_of_exact_topk": overlap, "ivf_top1_agreement": top1},
                       sizes={"db": n, "queries": nq, "dim": dim, "k": a.k}, exact_engine=engine,
                       engine_choice_s=t_choose)


if __name__ == "__main__":
    torch.set_grad_enabled(False)
    main()
