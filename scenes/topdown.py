"""Top-down map of a scene: rooms (tinted per room, aliased rooms hatched), walls, doors, furniture
footprints, free space, room labels and a scale bar. North (+y) is up. Works from the grid alone for
external scans (layout None), with their floor levels shaded and their default lights marked."""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .free_space import OccupancyGrid
from .layout import Light, SceneLayout
from .semantics import BLOCKING, WALL_MOUNTED

MARGIN_PX = 24


LEGEND_FONT = (cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
"""Font face, scale and thickness of the legend lines (the floor levels' shading)."""


@dataclass(frozen=True)
class TopDown:
    """image: (H, W, 3) uint8 RGB. origin_xy_m: world xy of the image's top-left corner... expressed as
    (xmin, ymax). px_per_m: scale. legend: (text, u, v) of each legend line, drawn in :data:`LEGEND_FONT`
    with its baseline's left end at pixel (u, v); the image is grown so that every line fits in it."""

    image: np.ndarray
    origin_xy_m: tuple[float, float]
    px_per_m: float
    legend: tuple[tuple[str, int, int], ...] = ()

    def world_to_px(self, xy: np.ndarray) -> np.ndarray:
        """xy: (P, 2) metres -> (P, 2) float (u, v) pixels: u right (+x), v down (-y)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        u = (p[:, 0] - self.origin_xy_m[0]) * self.px_per_m
        v = (self.origin_xy_m[1] - p[:, 1]) * self.px_per_m
        return np.stack([u, v], axis=1)


def _pts(td: TopDown, xy: np.ndarray) -> np.ndarray:
    return np.round(td.world_to_px(xy) * 16).astype(np.int32)  # 4 bits of sub-pixel shift


def render_topdown(layout: SceneLayout | None, grid: OccupancyGrid, px_per_m: float = 20.0,
                   lights: Sequence[Light] = ()) -> TopDown:
    """Draw the map; overlays can use ``TopDown.world_to_px``. Scans: free cells whose floor lies off the
    main level (``grid.floor_z_m``) are shaded blue (higher) or orange (lower), and ``lights`` are drawn."""
    h_cells, w_cells = grid.free.shape
    res = grid.resolution_m
    gx0, gy0 = grid.origin_xy_m
    x0, y0, x1, y1 = gx0, gy0, gx0 + w_cells * res, gy0 + h_cells * res
    if layout is not None:
        (lx0, ly0), (lx1, ly1) = layout.bounds_xy_m
        x0, y0, x1, y1 = min(x0, lx0), min(y0, ly0), max(x1, lx1), max(y1, ly1)
    m = MARGIN_PX / px_per_m
    x0, y0, x1, y1 = x0 - m, y0 - 2 * m, x1 + m, y1 + m
    W, H = int(np.ceil((x1 - x0) * px_per_m)), int(np.ceil((y1 - y0) * px_per_m))
    img = np.full((H, W, 3), 245, np.uint8)
    td = TopDown(img, (float(x0), float(y1)), float(px_per_m))
    sh = 4
    if layout is not None:
        t = layout.spec.wall_thickness_m
        for room in layout.rooms:
            hue = (room.room_id * 0.618) % 1.0 if room.alias_of is None else (room.alias_of * 0.618) % 1.0
            col = tuple(int(255 * v) for v in colorsys.hsv_to_rgb(hue, 0.18, 0.97))
            cv2.fillPoly(img, [_pts(td, np.array(room.polygon))], col, cv2.LINE_AA, shift=sh)
    # free space: look up the grid cell under every pixel centre, blend green over free ones
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    wx = td.origin_xy_m[0] + uu / px_per_m
    wy = td.origin_xy_m[1] - vv / px_per_m
    c = np.floor((wx - gx0) / res).astype(np.int64)
    r = np.floor((wy - gy0) / res).astype(np.int64)
    ok = (c >= 0) & (c < w_cells) & (r >= 0) & (r < h_cells)
    sel = np.zeros((H, W), bool)
    sel[ok] = grid.free[r[ok], c[ok]]
    if layout is None:
        img[ok & ~sel] = (90, 90, 95)
    img[sel] = (0.6 * img[sel] + 0.4 * np.array([120, 200, 120])).astype(np.uint8)
    levels = []
    if grid.floor_z_m is not None:  # scans: free cells off the main level shaded by their floor height
        fz = np.zeros((H, W), np.float32)
        fz[sel] = grid.floor_z_m[r[sel], c[sel]]
        off = sel & (np.abs(fz) > 0.03)
        if off.any():
            span = max(float(np.abs(fz[off]).max()), 0.1)
            k = np.clip(np.abs(fz[off]) / span, 0, 1)[:, None]
            hue = np.where(fz[off][:, None] > 0, np.array([[70, 110, 215]]), np.array([[215, 120, 60]]))
            img[off] = ((1 - 0.3 - 0.4 * k) * img[off] + (0.3 + 0.4 * k) * hue).astype(np.uint8)
            levels = [f"floor {float(fz[off].min()):+.2f}..{float(fz[off].max()):+.2f} m shaded"]
    for lt in lights:  # default scan lights: small yellow discs
        u, v = td.world_to_px(np.array([lt.position_m[:2]]))[0]
        cv2.circle(img, (int(u), int(v)), 3, (235, 190, 30), -1, cv2.LINE_AA)
        cv2.circle(img, (int(u), int(v)), 3, (90, 70, 10), 1, cv2.LINE_AA)
    if layout is not None:
        t = layout.spec.wall_thickness_m
        for it in layout.furniture:
            if it.cls in WALL_MOUNTED:
                continue
            poly = _pts(td, it.corners_xy())
            fill = (200, 190, 170) if it.cls in BLOCKING else (225, 215, 235)
            cv2.fillPoly(img, [poly], fill, cv2.LINE_AA, shift=sh)
            cv2.polylines(img, [poly], True, (110, 100, 90), 1, cv2.LINE_AA, shift=sh)
        for wall in layout.walls:
            (ax, ay), (bx, by) = wall.start_xy, wall.end_xy
            ht = t / 2
            rect = np.array([[min(ax, bx) - ht, min(ay, by) - ht], [max(ax, bx) + ht, min(ay, by) - ht],
                             [max(ax, bx) + ht, max(ay, by) + ht], [min(ax, bx) - ht, max(ay, by) + ht]])
            cv2.fillPoly(img, [_pts(td, rect)], (40, 40, 45), cv2.LINE_AA, shift=sh)
        for door in layout.doors:
            r = door.opening_rect(t)
            cv2.rectangle(img, tuple(_pts(td, np.array([[r[0], r[3]]]))[0] // 16),
                          tuple(_pts(td, np.array([[r[2], r[1]]]))[0] // 16), (40, 110, 200), -1)
        for room in layout.rooms:
            cx, cy = (room.rect[0] + room.rect[2]) / 2, (room.rect[1] + room.rect[3]) / 2
            label = f"{room.number} {room.name}" + (f" ={layout.rooms[room.alias_of].number}" if room.alias_of is not None else "")
            scale = 0.35 * px_per_m / 20
            (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
            u, v = td.world_to_px(np.array([[cx, cy]]))[0]
            cv2.putText(img, label, (int(u - tw / 2), int(v + th / 2)), cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20),
                        1, cv2.LINE_AA)
    # scale bar: 1 m ticks, 5 m long (or 1 m for tiny maps)
    bar_m = 5 if (x1 - x0) > 12 else 1
    u0, v0 = MARGIN_PX, H - MARGIN_PX // 2 - 4
    cv2.rectangle(img, (u0, v0 - 4), (u0 + int(bar_m * px_per_m), v0), (20, 20, 20), -1)
    for k in range(bar_m + 1):
        uk = u0 + int(k * px_per_m)
        cv2.line(img, (uk, v0 - 8), (uk, v0), (20, 20, 20), 1)
    cv2.putText(img, f"{bar_m} m", (u0 + int(bar_m * px_per_m) + 6, v0), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (20, 20, 20), 1,
                cv2.LINE_AA)
    legend = []
    for text in levels:  # beside the scale bar when it fits, else on a line of its own below it
        (tw, th), base = cv2.getTextSize(text, *LEGEND_FONT)
        u = max(W - MARGIN_PX - tw, u0 + int(bar_m * px_per_m) + 40)
        if u + tw > W - 4:  # a narrow map: grow the image down (and right if need be); the origin stays
            u, v0 = u0, v0 + th + base + 8
            extra_h, extra_w = max(0, v0 + base + 4 - img.shape[0]), max(0, u + tw + 4 - img.shape[1])
            img = np.pad(img, ((0, extra_h), (0, extra_w), (0, 0)), constant_values=245)
        cv2.putText(img, text, (u, v0), LEGEND_FONT[0], LEGEND_FONT[1], (20, 20, 20), LEGEND_FONT[2], cv2.LINE_AA)
        legend.append((text, int(u), int(v0)))
    return TopDown(img, td.origin_xy_m, td.px_per_m, tuple(legend))
