"""The README's picture, docs/img/front.png: a query group (``covpr-sim preview``, docs/img/query_group.png) beside
the committed indoor study's gain over single-robot recall@1 against inter-robot distance, with 95% bands::

    python scripts/front_figure.py [--results docs/results/indoor/results.json] [--out docs/img/front.png]

Drawn from the study's results.json, so the picture follows the study it names."""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SERIES = ("srf", "avg (query time)", "avg-range-margin", "reorder")
"""The sweep's series drawn: trained SRF, plain averaging, the rule beyond the paper and re-ordering."""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=str(REPO / "docs" / "results" / "indoor" / "results.json"))
    ap.add_argument("--preview", default=str(REPO / "docs" / "img" / "query_group.png"))
    ap.add_argument("--out", default=str(REPO / "docs" / "img" / "front.png"))
    a = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    from covpr.plots import colour

    res = json.loads(Path(a.results).read_text())
    sweep = res["distance_sweep"]
    x = np.asarray(sweep["values"], float)
    preview = Image.open(a.preview).convert("RGB")
    h = preview.height
    fig, ax = plt.subplots(figsize=(3.8, h / 100), dpi=100, layout="constrained")
    for name in SERIES:
        cells = sweep["gain"][name]["@1"]
        mean = np.array([c["mean"] for c in cells])
        lo, hi = (np.array([c["ci95"][i] for c in cells]) for i in (0, 1))
        c = colour(name, SERIES)
        ax.plot(x, mean, marker="o", ms=3, color=c, label=name)
        ax.fill_between(x, lo, hi, color=c, alpha=0.15)
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xticks(np.arange(1, x.max() + 1, 2))
    ax.set_xlabel("inter-robot distance (m)")
    ax.set_ylabel("gain@1")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    n = sum(sweep["n"])
    ax.set_title(f"indoor study, {n:,} groups: gain over single", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    plot = Image.open(buf).convert("RGB")
    plot = plot.resize((round(plot.width * h / plot.height), h))
    out = Image.new("RGB", (preview.width + 20 + plot.width, h), "white")
    out.paste(preview, (0, 0))
    out.paste(plot, (preview.width + 20, 0))
    out.save(a.out, optimize=True)
    print(f"wrote {a.out} ({out.width} x {out.height})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
