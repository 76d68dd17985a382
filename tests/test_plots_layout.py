"""Every plot the benchmark writes keeps its text apart (issue 33, item 3): titles, legends and tick labels
do not overlap one another, measured with matplotlib's renderer extents (``get_window_extent``) on the
figures as drawn. The figures are those :func:`covpr.study.report.make_plots` draws from a committed
study's ``results.json`` (every plot of a full study: sweep, heatmap, heading, team size, conditions,
gates, quality curve, bytes) plus the retrieval grids; and the defects once seen are checked by name:
``reorder`` drawn in ``single``'s colour, the heatmap's title over its first panel's, bands filled between
checkpoints that are not neighbours along x."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
STUDY = REPO / "docs" / "results" / "indoor_v1" / "results.json"  # a full study (heading, team, curve): every plot


def _figures(monkeypatch, draw) -> dict[str, object]:
    """name -> figure of every plot ``draw()`` writes (``plots._save`` captured; nothing is written)."""
    import covpr.plots as plots

    figs: dict[str, object] = {}
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.__setitem__(Path(path).stem, fig))
    draw()
    return figs


def _texts(fig):
    """(kind, label, bbox) of every visible, non-empty title, legend and tick label of ``fig``."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    out = []

    def add(kind, artist, label):
        if artist is not None and artist.get_visible() and (kind == "legend" or artist.get_text().strip()):
            out.append((kind, label, artist.get_window_extent(r)))

    add("title", fig._suptitle, "suptitle")
    for i, ax in enumerate(fig.axes):
        for t in (ax.title, ax._left_title, ax._right_title):
            add("title", t, f"axes {i} title")
        for which, axis, lim in (("x", ax.xaxis, ax.get_xlim()), ("y", ax.yaxis, ax.get_ylim())):
            lo, hi = sorted(lim)
            span = (hi - lo) * 1e-9
            for t in axis.get_ticklabels():
                v = t.get_position()[0 if which == "x" else 1]
                if lo - span <= v <= hi + span:  # ticks outside the view are not drawn
                    add(f"tick {i}{which}", t, f"axes {i} {which} tick {t.get_text()!r}")
        add("legend", ax.get_legend(), f"axes {i} legend")
    for lg in fig.legends:
        add("legend", lg, "figure legend")
    return out


def _overlaps(fig, gap: float = 1.0) -> list[str]:
    """Pairs of text boxes closer than ``gap`` pixels (overlapping or touching): titles, legends and tick
    labels, each with every other (tick labels of one axis with each other too)."""
    bad = []
    for (_, la, a), (_, lb, b) in itertools.combinations(_texts(fig), 2):
        w = min(a.x1, b.x1) - max(a.x0, b.x0)
        h = min(a.y1, b.y1) - max(a.y0, b.y0)
        if w > -gap and h > -gap:
            bad.append(f"{la} overlaps {lb}")
    return bad


@pytest.fixture(scope="module")
def study_doc():
    doc = json.loads(STUDY.read_text())
    doc["plots"] = {}
    return doc


def _study_figures(monkeypatch, doc, tmp_path):
    from covpr.study.report import make_plots

    return _figures(monkeypatch, lambda: make_plots(tmp_path, doc))


def test_every_benchmark_plot_keeps_titles_legends_and_ticks_apart(monkeypatch, tmp_path, study_doc):
    import matplotlib.pyplot as plt

    figs = _study_figures(monkeypatch, study_doc, tmp_path)
    want = {"error_rates", "gain_heatmap", "gain_vs_distance", "recall_vs_distance", "gain_vs_heading", "team_size",
            "conditions", "gate_fusion_rate", "quality_curve_gibson_like", "recall_vs_bytes"}
    assert want <= set(figs), sorted(want - set(figs))
    figs.update(_figures(monkeypatch, _grids))
    assert {"qualitative", "failures"} <= set(figs)
    problems = {name: _overlaps(fig) for name, fig in figs.items()}
    for fig in figs.values():
        plt.close(fig)
    assert not any(problems.values()), {k: v for k, v in problems.items() if v}


def _grids():
    """The two retrieval grids as the grids stage draws them (query agents, then each method's top 3)."""
    from covpr.plots import GridRow, retrieval_grid

    rng = np.random.default_rng(0)
    img = lambda: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)  # noqa: E731
    rows = [GridRow([img(), img()], [(m, [(img(), bool(j % 2)) for j in range(3)]) for m in ("single", "srf")],
                    caption=f"q{i} (2 m)", extra=("nearest", img())) for i in range(4)]
    retrieval_grid(rows, "qualitative.png", title="qualitative retrievals")
    retrieval_grid(rows[:2], "failures.png", title="failure cases")


def test_the_checker_sees_an_overlap():
    """The check is not vacuous: a title placed on a tick label is reported."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    ax.set_title("a title set down on the ticks", y=-0.08)
    assert any("title" in p for p in _overlaps(fig))
    plt.close(fig)


def test_a_method_keeps_its_colour_in_every_panel(monkeypatch):
    """team_size.png drew ``reorder`` in the blue its legend gave ``single``: the nested panel lacks
    ``single``, and colours went by position."""
    import matplotlib.pyplot as plt

    from covpr import plots

    ones = lambda g: (np.full((g, 1), 0.5), np.full((g, 1), 0.4), np.full((g, 1), 0.6))  # noqa: E731
    figs = _figures(monkeypatch, lambda: plots.recall_vs_team(
        {"single": ones(3), "reorder": ones(3), "srf": ones(3)}, [1, 2, 3], [1], "team_size.png",
        nested={"reorder": ones(4), "srf": ones(4)}, nested_values=[0, 1, 2, 3]))
    fig = figs["team_size"]
    colours = [{ln.get_label(): ln.get_color() for ln in ax.get_lines()} for ax in fig.axes[:2]]
    assert colours[0]["reorder"] == colours[1]["reorder"] != colours[0]["single"]
    assert colours[0]["srf"] == colours[1]["srf"]
    plt.close(fig)


def test_heatmap_title_is_above_its_first_panel(monkeypatch):
    import matplotlib.pyplot as plt

    from covpr import plots

    g = np.linspace(-0.2, 0.2, 15 * 3).reshape(15, 3)
    figs = _figures(monkeypatch, lambda: plots.gain_heatmap(
        {m: (g, g - 0.1, g + 0.1) for m in ("reorder", "srf", "srf-cluster")}, list(range(1, 16)), [1, 5, 10],
        "gain_heatmap.png", title="gain over single-agent recall (points), distance x K"))
    fig = figs["gain_heatmap"]
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    assert fig._suptitle.get_window_extent(r).y0 >= fig.axes[0].title.get_window_extent(r).y1
    plt.close(fig)


def test_quality_curve_fills_no_band_between_checkpoints(monkeypatch):
    """The checkpoints' recalls need not rise with the epoch (0.638, 0.650, 0.645 in the indoor study): no
    filled band joins them; each point has its own interval bar."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from covpr import plots

    x = [0.638, 0.650, 0.645]
    s = {m: (np.array([0.0, 0.02, 0.01]), np.array([-0.05, -0.03, -0.04]), np.array([0.05, 0.07, 0.06]))
         for m in ("avg", "srf")}
    figs = _figures(monkeypatch, lambda: plots.gain_vs_quality(s, x, [1, 2, 3], "quality_curve_x.png"))
    ax = figs["quality_curve_x"].axes[0]
    assert not [c for c in ax.collections if isinstance(c, PolyCollection)]  # fill_between draws these
    assert len(ax.containers) == 2  # one errorbar per method
    plt.close(figs["quality_curve_x"])
