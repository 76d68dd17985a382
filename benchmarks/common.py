"""Shared by the benchmark scripts: the machine line (``covpr.machine``), peak memory, a Markdown table,
and the ``--json PATH`` / ``--quick`` flags with the one JSON layout every script writes::

    {"benchmark": str, "machine": str, "load_average": [1, 5, 15 min], "rates": {name: value},
     "ratios": {name: value}, ...}

Rates carry their unit in the name (``..._img_s``, ``..._fps``, ``..._s``); ratios are dimensionless and
measured side by side in one run (the project's machine is shared, so compare ratios, not absolute rates).

On a shared machine a rate drifts by tens of percent within minutes, so two loops timed one after the other
can differ by more than what tells them apart. :func:`interleaved` runs them in rounds, each round timing
every loop once in turn, and :func:`rate_ratio` compares two of them with a bootstrap interval over rounds:
a round's loops saw the same machine, so resampling rounds keeps the pairing.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from covpr.machine import machine_info  # noqa: F401  (re-exported for the scripts)


def peak_rss_mib(children: bool = False) -> float:
    """Peak resident memory of this process (or of its finished children) in MiB."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024.0


def markdown_table(headers: list[str], rows: list[list]) -> str:
    def fmt(v):
        return f"{v:.1f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def add_result_args(ap: argparse.ArgumentParser) -> None:
    """The flags every benchmark takes: ``--json PATH`` and ``--quick`` (a run under 3 minutes)."""
    ap.add_argument("--json", metavar="PATH", default=None, help="also write the results as JSON to PATH")
    ap.add_argument("--quick", action="store_true", help="smaller sizes, so a run takes under 3 minutes")


def write_results_json(path: str | None, benchmark: str, rates: dict[str, float], ratios: dict[str, float],
                       **extra) -> None:
    """Write one benchmark's results atomically to ``path`` (nothing when ``path`` is None)."""
    if not path:
        return
    doc = {"benchmark": benchmark, "machine": machine_info(with_torch="torch" in sys.modules),
           "load_average": list(os.getloadavg()), "rates": {k: float(v) for k, v in rates.items()},
           "ratios": {k: float(v) for k, v in ratios.items()}, **extra}
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(p)


def interleaved(jobs: dict[str, Callable[[], int]], rounds: int) -> dict[str, np.ndarray]:
    """Call every job once untimed (warm-up), then ``rounds`` rounds of every job in turn. Each job returns
    the number of items it processed (frames, images). Returns job -> (rounds, 2) array of (items, seconds)."""
    for job in jobs.values():
        job()
    out: dict[str, list[tuple[int, float]]] = {name: [] for name in jobs}
    for _ in range(rounds):
        for name, job in jobs.items():
            t0 = time.perf_counter()
            n = job()
            out[name].append((n, time.perf_counter() - t0))
    return {name: np.array(rows, dtype=np.float64) for name, rows in out.items()}


def rate_ratio(num: np.ndarray, den: np.ndarray, seed: int = 0, reps: int = 2000) -> tuple[float, float, float]:
    """(ratio, lo, hi): the rate of ``num`` over the rate of ``den`` (each items / seconds summed over the
    rounds of :func:`interleaved`), with a 95 % percentile bootstrap interval resampling rounds."""
    def ratio(i):
        return (num[i, 0].sum() / num[i, 1].sum()) / (den[i, 0].sum() / den[i, 1].sum())

    rng = np.random.default_rng(seed)
    boots = [ratio(rng.integers(0, len(num), len(num))) for _ in range(reps)]
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(ratio(np.arange(len(num)))), float(lo), float(hi)


def rate(t: np.ndarray) -> float:
    """Items per second over the rounds of one job of :func:`interleaved`."""
    return float(t[:, 0].sum() / t[:, 1].sum())


def with_interval(est: tuple[float, float, float]) -> str:
    """``0.91 [0.83, 0.99]``; ``-`` for a missing estimate."""
    return "-" if np.isnan(est[0]) else f"{est[0]:.2f} [{est[1]:.2f}, {est[2]:.2f}]"


def cpu_features() -> dict[str, object]:
    """What decides whether bf16 is fast on this CPU: torch's vector ISA (``cpu_capability``), whether oneDNN
    runs bfloat16 natively here (``onednn_bf16``; without it autocast's bf16 convolutions fall back to slow
    reference kernels), and the CPU flags behind it. ``machine_info`` names the model, not these."""
    import torch

    from covpr.models.precision import native_bf16

    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    return {"cpu_capability": torch.backends.cpu.get_cpu_capability(), "onednn_bf16": native_bf16(),
            "flags": sorted(f for f in flags if f.startswith(("avx512f", "avx512_bf16", "amx")) or f == "avx2")}


def mean_ratio_interval(values: np.ndarray, seed: int = 0, reps: int = 2000) -> tuple[float, float, float]:
    """(mean, lo, hi) of per-item ratios with a 95 % percentile bootstrap interval over items."""
    v = np.asarray(values, dtype=np.float64)
    rng = np.random.default_rng(seed)
    boots = v[rng.integers(0, len(v), (reps, len(v)))].mean(axis=1)
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return float(v.mean()), float(lo), float(hi)
