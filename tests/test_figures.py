"""Figures a user reads (issue 25, item 9): the top-down map's legend stays inside the image on narrow maps
(topdown.png, the preview, trace.png all draw it with ``render_topdown``), and multi-panel plots keep each
panel's labels clear of its neighbour (the ``gain@10`` label of gain_vs_distance.png ran into the middle
panel). The preview's database tiles are checked on a real scan dataset in tests/test_scans_walkthrough.py."""

from __future__ import annotations

import numpy as np
from scan_meshes import two_level_hall

from scenes import load_external, render_topdown


def test_topdown_legend_of_a_narrow_scan_lies_inside_the_image(tmp_path):
    import cv2

    from scenes.topdown import LEGEND_FONT

    two_level_hall(width=5.0, depth=4.0, top=0.6).export(tmp_path / "narrow.glb")  # a platform on 5 m
    ext = load_external(tmp_path / "narrow.glb")
    td = render_topdown(None, ext.free, lights=ext.lights)
    h, w = td.image.shape[:2]
    assert len(td.legend) == 1 and td.legend[0][0].startswith("floor +")
    text, u, v = td.legend[0]
    (tw, th), base = cv2.getTextSize(text, *LEGEND_FONT)
    assert 0 <= u and u + tw <= w and v - th >= 0 and v + base <= h, (td.legend, w, h)
    alone = np.full((th + base + 4, tw + 4, 3), 245, np.uint8)  # the same text drawn on its own
    cv2.putText(alone, text, (2, th + 2), LEGEND_FONT[0], LEGEND_FONT[1], (20, 20, 20), LEGEND_FONT[2], cv2.LINE_AA)
    crop = td.image[v - th - 2:v + base + 2, u - 2:u + tw + 2]
    assert ((crop < 60).all(axis=2).sum()) >= ((alone < 60).all(axis=2).sum()), "the legend is clipped"
    u0, v0 = td.world_to_px(np.array([[0.0, 0.0]]))[0]  # the map keeps its place: overlays land where they did
    assert 0 < u0 < w and 0 < v0 < h


def test_multi_panel_plots_keep_labels_clear_of_the_panel_to_their_left(monkeypatch):
    import covpr.plots as plots

    figs = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figs.append(fig))
    rng = np.random.default_rng(0)
    values = [1, 2, 3, 5, 8, 15]
    series = {m: (rng.uniform(-0.2, 0.3, (6, 3)), np.full((6, 3), -0.3), np.full((6, 3), 0.4)) for m in ("srf", "avg")}
    plots.recall_vs_distance(series, values, [1, 5, 10], "gain_vs_distance.png", ylabel="gain",
                             title="gain over single against distance (bands: 95% intervals)")
    fig = figs[0]
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    axes = fig.axes
    for left, right in zip(axes, axes[1:], strict=False):
        assert right.get_tightbbox(r).x0 >= left.get_window_extent(r).x1, right.get_ylabel()
    import matplotlib.pyplot as plt

    plt.close(fig)
