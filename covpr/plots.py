"""The benchmark's figures, written as PNG files with matplotlib's Agg backend (no display needed).

Every function takes plain arrays and a path, draws one figure and closes it. Series come as
``name -> (mean, lo, hi)`` where ``mean`` is (G, len_K) over G groups (distance bins, team sizes, ...) or
(len_K,) and ``lo`` / ``hi`` are its 95% interval bounds of the same shape (or None); recall and gain are
fractions in [0, 1].

- :func:`error_bars`          error rate (1 - recall@K) per method, bars with the spread over seeds.
- :func:`gain_heatmap`        gain of each fused method over single-agent, distance bin x K (the paper's
                              distance figure).
- :func:`recall_vs_distance`  recall@K against inter-robot distance, one line per method.
- :func:`gain_vs_quality`     gain against the single-agent recall of each checkpoint (points with intervals,
                              joined in epoch order: the points need not be ordered along x).
- :func:`recall_vs_team`      recall@K against the number of collaborators.
- :func:`conditions_bars`     recall with and without each query-time condition.
- :func:`recall_vs_bytes`     recall against bytes per shared message (descriptor compression).
- :func:`retrieval_grid`      rows of query agents' images followed by top retrievals, framed green if
                              correct and red if wrong (also used for the failure-case page).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

Series = Mapping[str, tuple[np.ndarray, np.ndarray | None, np.ndarray | None]]
"""name -> (mean, lo, hi): ``lo`` / ``hi`` the 95% interval bounds of the same shape (None: no interval)."""
GREEN = (0.10, 0.70, 0.20)
RED = (0.85, 0.10, 0.10)
GREY = (0.55, 0.55, 0.55)
METHOD_ORDER = ("single", "avg", "reorder", "srf", "srf-cluster", "srf-learned", "srf-tau", "srf-range",
                "srf-consistent", "srf-learned-gate", "srf-confidence", "avg-range", "avg-range-margin",
                "srf-far", "none-ft", "collaborator alone")
"""Methods in the order of their colours: a method has the same colour in every plot and panel, whatever
the other series drawn beside it (``reorder`` once took ``single``'s blue in a panel without ``single``)."""
PALETTE = ("#1f77b4", "#ff7f0e", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22",
           "#17becf", "#393b79", "#637939", "#843c39", "#7b4173", "#3182bd", "#e6550d")


def colour(name: str, others: Sequence[str] = ()) -> str:
    """The colour of series ``name``: fixed for the methods of :data:`METHOD_ORDER`; any other name takes
    the palette entries after them, by its place among the unknown names in ``others``."""
    if name in METHOD_ORDER:
        return PALETTE[METHOD_ORDER.index(name)]
    unknown = [o for o in dict.fromkeys(others) if o not in METHOD_ORDER]
    i = unknown.index(name) if name in unknown else 0
    return PALETTE[(len(METHOD_ORDER) + i) % len(PALETTE)]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> None:
    """Render the PNG in memory and write it with ``write_atomic`` (a random temporary name created
    exclusively, then a rename): a killed run never leaves a truncated PNG behind, a planted link is never
    written through, and a full disk's error names ``path``."""
    import io

    from covpr_sim.records import write_atomic

    path = os.fspath(path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    write_atomic(path, buf.getvalue())


def _label(v) -> str:
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def _yerr(mean: np.ndarray, lo: np.ndarray | None, hi: np.ndarray | None) -> np.ndarray | None:
    """Asymmetric error bars (2, ...) from interval bounds (NaN-safe)."""
    if lo is None or hi is None:
        return None
    m = np.asarray(mean, float)
    return np.nan_to_num(np.stack([m - np.asarray(lo, float), np.asarray(hi, float) - m]), nan=0.0).clip(0)


def error_bars(series: Series, ks: Sequence[int], path: str | os.PathLike, title: str = "") -> None:
    """series: method -> (recall (len_K,), lo, hi); draws the error rate 1 - recall with its 95% interval."""
    plt = _plt()
    names = list(series)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.2 * len(names) + 2), 3.6))
    width = 0.8 / max(1, len(ks))
    x = np.arange(len(names))
    for j, k in enumerate(ks):
        err = np.array([1.0 - np.asarray(series[m][0], float)[j] for m in names])
        lo = np.array([np.nan if series[m][2] is None else 1.0 - np.asarray(series[m][2], float)[j] for m in names])
        hi = np.array([np.nan if series[m][1] is None else 1.0 - np.asarray(series[m][1], float)[j] for m in names])
        bars = ax.bar(x + (j - (len(ks) - 1) / 2) * width, err, width, yerr=_yerr(err, lo, hi), capsize=3,
                      label=f"error@{k}")
        for b, e in zip(bars, err, strict=True):
            ax.text(b.get_x() + b.get_width() / 2, e + 0.01, f"{e:.2f}", ha="center", va="bottom", fontsize=7)
    # long method names side by side ran into each other ("srf-consistent", "srf-learned-gate"): upright
    # names need no more room than one line of text each
    ax.set_xticks(x, names, rotation=90 if len(names) > 4 else 0)
    ax.set_ylabel("error rate (1 - recall@K), 95% interval")
    ax.set_ylim(0, min(1.05, max(0.1, ax.get_ylim()[1] * 1.1)))
    ax.legend(fontsize=8)
    ax.set_title(title or "error rate per method (lower is better)")
    ax.grid(axis="y", alpha=0.3)
    _save(fig, path)


def gain_heatmap(gains: Series, values: Sequence, ks: Sequence[int], path: str | os.PathLike,
                 title: str = "", xlabel: str = "inter-robot distance (m)") -> None:
    """gains: method -> (gain (G, len_K), lo, hi); one panel per method, rows K, columns groups. A cell
    whose 95% interval excludes 0 is outlined and starred."""
    plt = _plt()
    names = list(gains)
    # constrained layout reserves the suptitle's own row (tight_layout printed it over the first panel's title)
    fig, axes = plt.subplots(len(names), 1, squeeze=False, layout="constrained",
                             figsize=(max(5.0, 0.55 * len(values) + 2), len(names) * (0.45 * len(ks) + 1.1) + 0.4))
    lim = max([float(np.nanmax(np.abs(np.asarray(gains[m][0], float)))) for m in names
               if np.isfinite(np.asarray(gains[m][0], float)).any()] + [0.05])
    for ax, m in zip(axes[:, 0], names, strict=True):
        g = np.asarray(gains[m][0], float).T  # (len_K, G)
        lo, hi = gains[m][1], gains[m][2]
        im = ax.imshow(g, cmap="RdBu", vmin=-lim, vmax=lim, aspect="auto")
        for j in range(g.shape[0]):
            for i in range(g.shape[1]):
                if not np.isfinite(g[j, i]):
                    continue
                decided = lo is not None and (np.asarray(lo, float).T[j, i] > 0 or np.asarray(hi, float).T[j, i] < 0)
                ax.text(i, j, f"{100 * g[j, i]:+.0f}" + ("*" if decided else ""), ha="center", va="center",
                        fontsize=6.5, fontweight="bold" if decided else "normal",
                        color="white" if abs(g[j, i]) > 0.6 * lim else "black")
                if decided:
                    ax.add_patch(plt.Rectangle((i - 0.5, j - 0.5), 1, 1, fill=False, lw=1.2, ec="black"))
        ax.set_yticks(range(len(ks)), [f"R@{k}" for k in ks])
        ax.set_xticks(range(len(values)), [_label(v) for v in values])
        ax.set_title(f"{m} - single (recall points; * = 95% interval excludes 0)", fontsize=9)
        fig.colorbar(im, ax=ax, fraction=0.03, pad=0.02)
    axes[-1, 0].set_xlabel(xlabel)
    if title:
        fig.suptitle(title, fontsize=10)
    _save(fig, path)


def _lines(ax, series: Series, values: Sequence, j: int, ylim: tuple[float, float] | None = (-0.02, 1.02)) -> None:
    x = np.arange(len(values)) if any(isinstance(v, str) or isinstance(v, bool) for v in values) \
        else np.asarray(values, float)
    for m, (mean, lo, hi) in series.items():
        y = np.asarray(mean, float)[:, j]
        c = colour(m, list(series))
        ax.plot(x, y, marker="o", ms=3.5, label=m, color=c)
        if lo is not None and hi is not None:
            ax.fill_between(x, np.asarray(lo, float)[:, j], np.asarray(hi, float)[:, j], alpha=0.15, color=c)
    if any(isinstance(v, str) or isinstance(v, bool) for v in values):
        ax.set_xticks(x, [_label(v) for v in values])
    elif len(values) and all(isinstance(v, int) for v in values):
        if len(values) <= 8:
            ax.set_xticks(x)  # bins and team sizes are whole numbers
        else:  # every one of 15 bins labelled ran together ("101112131415") on a 3.6-inch panel
            from matplotlib.ticker import MaxNLocator

            ax.xaxis.set_major_locator(MaxNLocator(nbins=8, integer=True))
    if ylim is not None:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)


def recall_vs_distance(series: Series, values: Sequence, ks: Sequence[int], path: str | os.PathLike,
                       title: str = "", xlabel: str = "inter-robot distance (m)", ylabel: str = "recall") -> None:
    """series: method -> (recall (G, len_K), lo, hi) over groups ``values`` (e.g. distance bins, metres);
    bands are the 95% intervals."""
    plt = _plt()
    # constrained layout keeps each panel's y label and ticks clear of the panel to its left
    fig, axes = plt.subplots(1, len(ks), figsize=(3.6 * len(ks), 3.2), squeeze=False, layout="constrained")
    for j, (ax, k) in enumerate(zip(axes[0], ks, strict=True)):
        _lines(ax, series, values, j, ylim=(-0.02, 1.02) if ylabel == "recall" else None)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(f"{ylabel}@{k}")
        if ylabel != "recall":
            ax.axhline(0, color="black", lw=0.8)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title or "recall against inter-robot distance (bands: 95% intervals)", fontsize=10)
    _save(fig, path)


def gain_vs_quality(series: Series, quality: Sequence[float], epochs: Sequence[int], path: str | os.PathLike,
                    k: int = 1, title: str = "", xlabel: str = "single-agent recall@1 of the checkpoint") -> None:
    """series: method -> (gain (E,), lo, hi) on E checkpoints whose single-agent recall is ``quality`` (E,)
    and whose epochs are ``epochs``. The checkpoints' recalls need not rise with the epoch, so each point
    carries its own interval (no band is filled between points that are not neighbours along x), a thin
    line joins a method's points in epoch order, and each point column is labelled with its epoch."""
    from matplotlib.ticker import FormatStrFormatter, MaxNLocator

    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 3.6), layout="constrained")
    x = np.asarray(quality, float)
    names = list(series)
    span = float(np.nanmax(x) - np.nanmin(x)) if np.isfinite(x).any() and len(x) > 1 else 0.0
    dodge = (span or 0.01) * 0.015  # methods side by side at one checkpoint, so their bars do not hide each other
    for i, m in enumerate(names):
        mean, lo, hi = series[m]
        y = np.asarray(mean, float).reshape(-1)
        xs = x + (i - (len(names) - 1) / 2) * dodge
        yerr = None if lo is None else _yerr(y, np.asarray(lo, float).reshape(-1), np.asarray(hi, float).reshape(-1))
        c = colour(m, names)
        ax.errorbar(xs, y, yerr=yerr, fmt="o", ms=3.5, capsize=2, color=c, label=m)
        ax.plot(xs, y, lw=0.7, alpha=0.5, color=c)
    for xe, e in zip(x, epochs, strict=True):
        ax.annotate(f"e{e}", (xe, 0), xycoords=("data", "axes fraction"), xytext=(0, 3),
                    textcoords="offset points", ha="center", va="bottom", fontsize=7, color=GREY)
    ax.axhline(0, color="black", lw=0.8)
    ax.xaxis.set_major_locator(MaxNLocator(nbins=4))
    ax.xaxis.set_major_formatter(FormatStrFormatter("%.3f"))
    if span == 0.0 and len(x):
        ax.set_xlim(float(np.nanmin(x)) - 0.01, float(np.nanmax(x)) + 0.01)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"gain@{k}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax.set_title(title or "gain of query-time fusion against descriptor quality (95% intervals)", fontsize=9)
    _save(fig, path)


def recall_vs_team(series: Series, values: Sequence, ks: Sequence[int], path: str | os.PathLike,
                   nested: Series | None = None, nested_values: Sequence | None = None, title: str = "") -> None:
    """Recall@K against collaborators (team size - 1). ``nested``: the same queries with only the first n
    collaborators used."""
    plt = _plt()
    panels = 2 if nested else 1
    fig, axes = plt.subplots(1, panels, figsize=(4.4 * panels, 3.4), squeeze=False, layout="constrained")
    _lines(axes[0, 0], series, values, 0)
    axes[0, 0].set_xlabel("collaborators in the group (team size - 1)")
    axes[0, 0].set_ylabel(f"recall@{ks[0]}")
    axes[0, 0].set_title("groups of each team size", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    if nested:
        _lines(axes[0, 1], nested, nested_values or [], 0)
        axes[0, 1].set_xlabel("collaborators used (same queries)")
        axes[0, 1].set_ylabel(f"recall@{ks[0]}")
        axes[0, 1].set_title("largest teams, first n collaborators", fontsize=9)
        if list(nested) != list(series):
            axes[0, 1].legend(fontsize=7)
    fig.suptitle(title or "recall against team size (bands: 95% intervals)", fontsize=10)
    _save(fig, path)


def conditions_bars(conditions: Mapping[str, Series], ks: Sequence[int], path: str | os.PathLike,
                    title: str = "") -> None:
    """conditions: name -> method -> (recall (2, len_K) for [without, with], lo, hi); R@1 bars."""
    plt = _plt()
    names = list(conditions)
    fig, axes = plt.subplots(1, max(1, len(names)), figsize=(3.8 * max(1, len(names)), 3.2), squeeze=False,
                             layout="constrained")
    for ax, c in zip(axes[0], names, strict=False):
        series = conditions[c]
        methods = list(series)
        width = 0.8 / max(1, len(methods))
        for i, m in enumerate(methods):
            mean, lo, hi = series[m]
            y = np.asarray(mean, float)[:, 0]
            e = None if lo is None else _yerr(y, np.asarray(lo, float)[:, 0], np.asarray(hi, float)[:, 0])
            ax.bar(np.arange(len(y)) + (i - (len(methods) - 1) / 2) * width, y, width, yerr=e, capsize=2, label=m,
                   color=colour(m, methods))
        ax.set_xticks(range(2), [f"no {c}", c])
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(f"recall@{ks[0]}")
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(title or "recall with and without query-time changes (95% intervals)", fontsize=10)
    _save(fig, path)


def recall_vs_bytes(series: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                    path: str | os.PathLike, baseline: tuple[float, float, float] | None = None,
                    k: int = 1, title: str = "") -> None:
    """series: method -> (bytes per message (P,), recall (P,), lo, hi); log-x. ``baseline``: single-agent
    recall (value, lo, hi) drawn as a band."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.6, 3.6))
    for m, (b, y, lo, hi) in series.items():
        order = np.argsort(b)
        b, y, lo, hi = (np.asarray(a, float)[order] for a in (b, y, lo, hi))
        ax.errorbar(b, y, yerr=_yerr(y, lo, hi), marker="o", ms=3.5, capsize=2, label=m, color=colour(m, list(series)))
    if baseline is not None:
        ax.axhline(baseline[0], color="black", lw=0.9, label="single (no message)")
        ax.axhspan(baseline[1], baseline[2], color="black", alpha=0.08)
    ax.set_xscale("log")
    ax.set_xlabel("bytes per message (one collaborator descriptor)")
    ax.set_ylabel(f"recall@{k}")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax.set_title(title or "recall against what a collaborator sends (95% intervals)", fontsize=10)
    _save(fig, path)


@dataclass(frozen=True)
class GridRow:
    """One row of a retrieval grid.

    agents     : query images, ego first, each (H, W, 3) uint8 RGB.
    retrievals : (label, [(image (H, W, 3) uint8, correct)]) per method, best first.
    caption    : text left of the row (query id, condition, ...).
    extra      : optional (label, image) shown last, framed grey (e.g. the nearest true match).
    """

    agents: Sequence[np.ndarray]
    retrievals: Sequence[tuple[str, Sequence[tuple[np.ndarray, bool]]]]
    caption: str = ""
    extra: tuple[str, np.ndarray] | None = None


def _framed(img: np.ndarray, colour: tuple[float, float, float], px: int) -> np.ndarray:
    out = np.asarray(img, np.float32) / 255.0
    out = out.copy()
    c = np.asarray(colour, np.float32)
    out[:px], out[-px:], out[:, :px], out[:, -px:] = c, c, c, c
    return out


def retrieval_grid(rows: Sequence[GridRow], path: str | os.PathLike, title: str = "") -> None:
    """Query agents (framed grey; "ego" / "c1".. above), then each method's top retrievals framed green
    (within the threshold of the ego) or red (wrong). Drawn as one mosaic image (fast for many cells)."""
    import cv2

    plt = _plt()
    if not rows:
        fig, ax = plt.subplots(figsize=(4, 1))
        ax.axis("off")
        ax.text(0.5, 0.5, "no queries to show", ha="center", va="center")
        _save(fig, path)
        return
    cell = max(48, min(128, max(r.agents[0].shape[0] for r in rows)))
    gap = cell // 3
    n_agents = max(len(r.agents) for r in rows)
    n_ret = [max(len(r.retrievals[i][1]) for r in rows) for i in range(len(rows[0].retrievals))]
    has_extra = any(r.extra is not None for r in rows)
    # column x offsets: agents, gap, block per method (gap between), gap, extra
    xs, labels, x = [], [], 0
    for k in range(n_agents):
        xs.append(x)
        labels.append("ego" if k == 0 else f"c{k}")
        x += cell + 2
    blocks = []
    for bi, n in enumerate(n_ret):
        x += gap
        blocks.append(len(xs))
        for j in range(n):
            xs.append(x)
            labels.append(f"{rows[0].retrievals[bi][0]} #{j + 1}")
            x += cell + 2
    extra_col = None
    if has_extra:
        x += gap
        extra_col = len(xs)
        xs.append(x)
        labels.append("nearest true")
        x += cell + 2
    width, row_h = x, cell + 4
    mosaic = np.ones((row_h * len(rows), width, 3), np.float32)
    px = max(2, cell // 16)

    def put(img: np.ndarray, r: int, c: int, colour) -> None:
        im = cv2.resize(np.asarray(img), (cell, cell), interpolation=cv2.INTER_AREA)
        mosaic[r * row_h: r * row_h + cell, xs[c]: xs[c] + cell] = _framed(im, colour, px)

    for ri, row in enumerate(rows):
        for k, img in enumerate(row.agents):
            put(img, ri, k, GREY)
        for bi, (_, items) in enumerate(row.retrievals):
            for j, (img, ok) in enumerate(items):
                put(img, ri, blocks[bi] + j, GREEN if ok else RED)
        if row.extra is not None and extra_col is not None:
            put(row.extra[1], ri, extra_col, GREY)
    scale = 1.0 / 80  # inches per pixel
    fig = plt.figure(figsize=(width * scale + 1.6, mosaic.shape[0] * scale + 0.6))
    ax = fig.add_axes((1.5 / (width * scale + 1.6), 0.0, width * scale / (width * scale + 1.6),
                       mosaic.shape[0] * scale / (mosaic.shape[0] * scale + 0.6)))
    ax.imshow(mosaic, interpolation="nearest")
    ax.axis("off")
    for c, lab in enumerate(labels):
        ax.text(xs[c] + cell / 2, -4, lab, ha="center", va="bottom", fontsize=6.5)
    for ri, row in enumerate(rows):
        if row.caption:
            ax.text(-6, ri * row_h + cell / 2, row.caption, ha="right", va="center", fontsize=6)
    fig.suptitle(title or "retrievals (green = within the threshold of the ego, red = wrong)", fontsize=9)
    _save(fig, path)
