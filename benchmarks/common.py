"""Shared by the benchmark scripts: the machine line (``covpr.machine``), peak memory, a Markdown table,
and the ``--json PATH`` / ``--quick`` flags with the one JSON layout every script writes::

    {"benchmark": str, "machine": str, "load_average": [1, 5, 15 min], "rates": {name: value},
     "ratios": {name: value}, ...}

Rates carry their unit in the name (``..._img_s``, ``..._fps``, ``..._s``); ratios are dimensionless and
measured side by side in one run (the project's machine is shared, so compare ratios, not absolute rates).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
from pathlib import Path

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
