"""Driving on the free-space grid: straight moves that stop at the first obstacle, and geodesic paths.

Everything here is 2-D, in world metres (x, y), on a ``scenes.OccupancyGrid`` whose free cells are where a
robot's *centre* may stand (the grid is already eroded by the robot radius). Moves and path segments are
checked at points every ``resolution_m / 8`` along the way (0.6 cm on the default 5 cm grid).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..placement.database import shortest_path

SAMPLES_PER_CELL = 8


@dataclass(frozen=True)
class Disc:
    """A round obstacle for a robot centre: centre (x_m, y_m), keep-out radius_m (sum of both radii)."""

    x_m: float
    y_m: float
    radius_m: float
    label: str


def segment_points(a: np.ndarray, b: np.ndarray, spacing_m: float) -> np.ndarray:
    """(S, 2) check points from a (excluded) to b (included), at most ``spacing_m`` apart; S >= 2.

    The inner points sit half a spacing off the regular ticks, so a diagonal between two cell centres is
    never sampled exactly on the cells' shared corner (whose cell is decided by rounding).
    """
    n = max(1, math.ceil(float(np.hypot(*(b - a))) / spacing_m))
    t = np.r_[(np.arange(n, dtype=np.float64) + 0.5) / n, 1.0][:, None]
    return a + t * (b - a)


def first_blocked(grid, pts: np.ndarray, discs: Sequence[Disc] = ()) -> tuple[int | None, str | None]:
    """(index of the first point that is not free, what blocks it) or (None, None).

    pts : (S, 2) metres. A point is blocked outside the grid's free space ("scene": a wall, furniture, or
    outside the scanned floor) or inside a disc (its label).
    """
    blocked = ~grid.is_free(pts)
    what = np.where(blocked, 0, -1)
    for k, d in enumerate(discs):
        inside = np.hypot(pts[:, 0] - d.x_m, pts[:, 1] - d.y_m) < d.radius_m
        what = np.where((what < 0) & inside, k + 1, what)
        blocked |= inside
    hit = np.flatnonzero(blocked)
    if len(hit) == 0:
        return None, None
    k = int(what[hit[0]])
    return int(hit[0]), "scene" if k == 0 else discs[k - 1].label


def move(grid, start: np.ndarray, heading_rad: float, distance_m: float,
         discs: Sequence[Disc] = ()) -> tuple[np.ndarray, float, str | None]:
    """Drive ``distance_m`` from ``start`` along ``heading_rad``, stopping before the first obstacle.

    Returns (end (2,), distance travelled, obstacle label or None). The end point is always one of the
    checked free points (or the start), so a robot never ends inside an obstacle.
    """
    start = np.asarray(start, dtype=np.float64)
    if distance_m <= 0:
        return start, 0.0, None
    heading = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    goal = start + distance_m * heading
    # everything off the grid is blocked: a drive longer than the way to the grid's farthest corner (plus a
    # cell) is checked only that far and stops where it would anyway (1e6 m would sample 1.6e8 points,
    # 1e308 m overflow)
    h, w = grid.shape
    lo = np.asarray(grid.origin_xy_m, dtype=np.float64)
    hi = lo + grid.resolution_m * np.array([w, h])
    reach = float(np.hypot(*np.maximum(np.abs(start - lo), np.abs(start - hi)))) + grid.resolution_m
    checked = start + reach * heading if distance_m > reach else goal
    pts = segment_points(start, checked, grid.resolution_m / SAMPLES_PER_CELL)
    k, what = first_blocked(grid, pts, discs)
    if k is None:
        return goal, float(distance_m), None
    end = start if k == 0 else pts[k - 1]
    return end, float(np.hypot(*(end - start))), what


def segment_clear(grid, a: np.ndarray, b: np.ndarray) -> bool:
    """The straight segment from a to b stays in free space (checked at the sampling spacing)."""
    return first_blocked(grid, segment_points(a, b, grid.resolution_m / SAMPLES_PER_CELL))[0] is None


def simplify(grid, pts: np.ndarray) -> np.ndarray:
    """Drop the waypoints of a free polyline (M, 2) that a straight free segment can skip (greedy
    string pulling); the result (K, 2), K <= M, keeps both ends and every segment in free space."""
    if len(pts) <= 2:
        return pts
    out, i = [pts[0]], 0
    while i < len(pts) - 1:
        j = i + 1
        while j + 1 < len(pts) and segment_clear(grid, pts[i], pts[j + 1]):
            j += 1
        out.append(pts[j])
        i = j
    return np.array(out)


def geodesic_path(grid, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """(K, 2) waypoints of a shortest free-space path from a to b (both free), a and b included; None when
    b cannot be reached. The grid path (8-connected cells, descending b's geodesic distance field) is
    shortened by :func:`simplify`, so consecutive waypoints are joined by free straight segments."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    cells = shortest_path(grid, a, b)[1:]  # cell centres after a, ending in b's cell
    centre_a, centre_b = grid.cell_to_world(grid.world_to_cell(np.array([a, b])))
    end = cells[-1] if cells else centre_a
    if not np.array_equal(grid.world_to_cell(end[None]), grid.world_to_cell(b[None])):
        return None
    # a -> its cell's centre -> grid moves -> b's cell centre -> b: every join stays inside free cells
    return simplify(grid, _dedupe(np.array([a, centre_a, *cells, centre_b, b])))


def _dedupe(pts: np.ndarray) -> np.ndarray:
    keep = np.r_[True, np.any(np.diff(pts, axis=0) != 0, axis=1)]
    return pts[keep]
