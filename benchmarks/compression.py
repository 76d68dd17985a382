"""Share codecs (covpr.evaluation.compression): fit time (one PCA), encode + decode time, bytes per message, the
round-trip cosine on synthetic low-rank unit descriptors, and what a 1 Mbit/s link carries at 10 Hz.

The data are synthetic (a rank-``--rank`` subspace plus noise, like NetVLAD descriptors' fast-decaying
spectrum), so the cosines say how the codecs behave, not what recall a trained model keeps: the benchmark
(``covpr bench``) measures that on real descriptors. Times are wall-clock on a shared machine: compare rows
of one run only. ``--quick``: 1000 x 2048 training descriptors (rank 128), 500 messages.
Usage: .venv/bin/python benchmarks/compression.py [--train 5000] [--dim 8192] [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from common import add_result_args, machine_info, markdown_table, write_results_json  # noqa: E402

from covpr.evaluation.compression import fit_codecs, parse_share, team_budget  # noqa: E402

SPECS = ("none", "fp16", "int8", "sign", "pca4096-fp16", "pca1024", "pca1024-fp16", "pca1024-int8", "pca256",
         "pca256-int8", "pca256-sign", "pca64-int8", "pca64-sign")


def descriptors(m: int, d: int, rank: int, rng: np.random.Generator, basis: np.ndarray) -> np.ndarray:
    x = (rng.standard_normal((m, rank), dtype=np.float32) * np.geomspace(3, 0.3, rank).astype(np.float32)) @ basis
    x += 0.02 * rng.standard_normal((m, d), dtype=np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", type=int, default=None, help="training database descriptors (the fit; 5000)")
    ap.add_argument("--messages", type=int, default=None, help="messages encoded and decoded (2000)")
    ap.add_argument("--dim", type=int, default=None, help="descriptor dimension (8192: layer3 NetVLAD K = 32)")
    ap.add_argument("--rank", type=int, default=None, help="(512)")
    ap.add_argument("--link-bps", type=float, default=1e6)
    ap.add_argument("--robots", type=int, default=4)
    add_result_args(ap)
    a = ap.parse_args()
    q = a.quick
    a.train, a.messages = a.train or (1000 if q else 5000), a.messages or (500 if q else 2000)
    a.dim, a.rank = a.dim or (2048 if q else 8192), a.rank or (128 if q else 512)
    rates, ratios = {}, {}
    rng = np.random.default_rng(0)
    basis = rng.standard_normal((a.rank, a.dim), dtype=np.float32)
    train = descriptors(a.train, a.dim, a.rank, rng, basis)
    test = descriptors(a.messages, a.dim, a.rank, rng, basis)
    specs = [t for t in SPECS if parse_share(t).pca_dim is None or parse_share(t).pca_dim < min(a.train, a.dim)]
    t0 = time.perf_counter()
    codecs = fit_codecs(specs, train)  # one PCA for every size, as the benchmark fits them
    fit_s = time.perf_counter() - t0
    rows = []
    for spec in specs:
        codec = codecs[spec]
        t1 = time.perf_counter()
        msg = codec.encode(test)
        dec = codec.decode(msg)
        t2 = time.perf_counter()
        cos = (dec * test).sum(1)
        b = team_budget(codec.bytes_per_message, a.robots, a.link_bps, 10.0)
        rates[f"encode_decode_us_per_msg_{spec}"] = 1e6 * (t2 - t1) / a.messages
        ratios[f"mean_cos_{spec}"] = float(cos.mean())
        rows.append([spec, codec.bytes_per_message, f"{1e6 * (t2 - t1) / a.messages:.1f}",
                     f"{cos.mean():.4f}", f"{cos.min():.4f}", f"{b.per_robot_hz:.1f}", "yes" if b.fits else "no"])
    print(f"# Share codecs: {a.train} x {a.dim} training descriptors (rank {a.rank} + noise), {a.messages} messages\n")
    print(machine_info(with_torch=True) + " (shared machine: times are noisy)\n")
    print(f"Fitting every codec (one PCA of the {a.train} x {a.dim} training descriptors): {fit_s:.1f} s\n")
    print(markdown_table(["spec", "bytes/msg", "enc+dec us/msg", "mean cos", "min cos",
                          f"Hz per robot ({a.robots} robots, {a.link_bps / 1e6:g} Mbit/s)", "10 Hz fits"], rows))
    rates["fit_s"] = fit_s
    write_results_json(a.json, "compression", rates, ratios,
                       sizes={"train": a.train, "messages": a.messages, "dim": a.dim, "rank": a.rank})


if __name__ == "__main__":
    main()
