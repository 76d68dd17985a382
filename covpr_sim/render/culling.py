"""Portal culling in top view: each frame, draw only the rooms the camera can see through door openings.

A CPU rasteriser pays for every triangle in the view frustum, hidden or not, so a camera in one office
room used to pay for the whole floor behind its walls. Procedural buildings are closed rooms whose only
openings are doors (full-height walls elsewhere), so in top view every line of sight that leaves a room
passes through a door's opening rectangle. :func:`visible_cells` walks the door graph from the camera's
room, narrowing the camera's horizontal wedge to each opening's angular extent, and returns every room a
line of sight can reach; culling is conservative (it can draw too much, never too little), so pixels are
those of drawing everything (tested from random poses in every family).

Cells are rooms' outer rectangles (wall centre line + half the wall thickness); a triangle belongs to the
cells containing its centroid moved 2 cm along its normal (a wall face to the room it faces, a door reveal
to both rooms); triangles in no cell (the outside of the building) are always drawn.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..records import CameraIntrinsics, Pose

PROBE_M = 0.02
ANGLE_EPS = 1e-3  # radians added to every interval: rounding never culls a grazing line of sight
MAX_DEPTH = 24
MAX_VISITS = 4000


@dataclass(frozen=True)
class Cells:
    """rects: (C, 4) cell rectangles (xmin, ymin, xmax, ymax), metres. portals: (cell a, cell b, (4, 2)
    corners of the opening's footprint), each joining two cells both ways."""

    rects: np.ndarray
    portals: tuple[tuple[int, int, np.ndarray], ...]

    @cached_property
    def doors_of(self) -> dict[int, list[tuple[int, int]]]:
        """cell -> [(portal index, the cell on its other side)]."""
        out: dict[int, list[tuple[int, int]]] = {}
        for k, (a, b, _) in enumerate(self.portals):
            out.setdefault(a, []).append((k, b))
            out.setdefault(b, []).append((k, a))
        return out

    def containing(self, xy: np.ndarray, tol: float = 1e-6) -> np.ndarray:
        """(N, 2) points -> (N, C) bool: which cells contain each point."""
        r = self.rects
        x, y = xy[:, None, 0], xy[:, None, 1]
        return (x >= r[:, 0] - tol) & (x <= r[:, 2] + tol) & (y >= r[:, 1] - tol) & (y <= r[:, 3] + tol)


def cells_from_layout(layout) -> Cells:
    """The rooms and doors of a procedural :class:`scenes.SceneLayout`."""
    h = layout.spec.wall_thickness_m / 2
    rects = np.array([(r.rect[0] - h, r.rect[1] - h, r.rect[2] + h, r.rect[3] + h) for r in layout.rooms], np.float64)
    portals = []
    for d in layout.doors:
        x0, y0, x1, y1 = d.opening_rect(layout.spec.wall_thickness_m)
        portals.append((int(d.rooms[0]), int(d.rooms[1]), np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])))
    return Cells(rects.reshape(-1, 4), tuple(portals))


def horizontal_half_angle(pose: Pose, intr: CameraIntrinsics) -> float:
    """Largest horizontal bearing (radians from the yaw) of any ray in the view frustum; pi if unbounded."""
    th = math.tan(math.radians(intr.hfov_deg) / 2)
    tv = math.tan(math.radians(intr.vfov_deg) / 2)
    p = abs(pose.pitch_rad)
    denom = math.cos(p) - tv * math.sin(p)
    return math.pi if denom <= 1e-9 else min(math.pi, math.atan2(th, denom) + ANGLE_EPS)


def _wrap(a: np.ndarray | float):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def visible_cells(cells: Cells, pose: Pose, intr: CameraIntrinsics, znear_m: float) -> np.ndarray | None:
    """(C,) bool: the cells a line of sight from the camera can reach; None when the camera stands in no
    cell (draw everything) or the walk grows past its bounds.

    Lines of sight start at the near plane, which pokes through a wall when the camera stands closer to it
    than ``znear_m``: every cell within reach of the near plane's corners is a starting cell."""
    cam = np.array([pose.x_m, pose.y_m])
    th = math.tan(math.radians(intr.hfov_deg) / 2)
    tv = math.tan(math.radians(intr.vfov_deg) / 2)
    reach = znear_m * math.sqrt(1.0 + th * th + tv * tv) + 0.01
    start = np.flatnonzero(cells.containing(cam[None], tol=reach)[0])
    if not len(start):
        return None
    seen = np.zeros(len(cells.rects), bool)
    spans = {}
    for k, (_, _, corners) in enumerate(cells.portals):
        lo_xy, hi_xy = corners.min(0) - 0.01, corners.max(0) + 0.01
        if np.all(cam >= lo_xy) and np.all(cam <= hi_xy):
            spans[k] = None  # the camera stands in the opening: it sees through it at every bearing
            continue
        t = _wrap(np.arctan2(corners[:, 1] - cam[1], corners[:, 0] - cam[0]) - pose.yaw_rad)
        rel = _wrap(t - t[0])
        spans[k] = (float(t[0] + rel.min() - ANGLE_EPS), float(t[0] + rel.max() + ANGLE_EPS))
    h = horizontal_half_angle(pose, intr)
    stack = [(int(c), -h, h, -1, 0) for c in start]
    visits = 0
    while stack:
        cell, lo, hi, came, depth = stack.pop()
        seen[cell] = True
        visits += 1
        if visits > MAX_VISITS:
            return None
        if depth >= MAX_DEPTH:
            return None
        for k, nxt in cells.doors_of.get(cell, ()):
            if k == came:
                continue
            span = spans[k]
            if span is None:
                stack.append((nxt, lo, hi, k, depth + 1))
                continue
            for shift in (-2 * math.pi, 0.0, 2 * math.pi):
                a, b = max(lo, span[0] + shift), min(hi, span[1] + shift)
                if a <= b:
                    stack.append((nxt, a, b, k, depth + 1))
    return seen


def triangle_cells(cells: Cells, positions: np.ndarray) -> np.ndarray:
    """positions: (3T, 3) triangle soup (counter-clockwise seen from the front) -> (T, C) bool membership."""
    tri = positions.reshape(-1, 3, 3).astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    probe = tri.mean(axis=1)[:, :2] + PROBE_M * n[:, :2]
    return cells.containing(probe)
