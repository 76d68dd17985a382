"""Floor plans: room rectangles that tile the building, room kinds and names, doors, and wall pieces.

All coordinates are snapped to a 5 cm grid so shared boundaries compare exactly. Families:

- apartment: binary space partition of the footprint into 3..8 rooms, doors along a random spanning tree of
  the room adjacency graph plus a few extra doors (loops).
- office: one corridor along the long (x) side; offices of a shared module width (1x, 2x or 3x the module)
  on both sides, each with a door onto the corridor, a few connecting doors between neighbours.
- hall: BSP into a few large rooms with wide doors; columns and partitions are added as furniture.

Every room is reachable through doors by construction (spanning tree / corridor).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .layout import Rect, Wall
from .spec import SceneSpec

Q = 0.05  # snapping grid, metres


def snap(v: float) -> float:
    return round(round(v / Q) * Q, 4)


@dataclass(frozen=True)
class PlanDoor:
    rooms: tuple[int, int]
    axis: str
    center_xy: tuple[float, float]


@dataclass(frozen=True)
class Plan:
    """rects: room rectangles; kinds: room kinds; doors: openings. Internal to the generator."""

    rects: tuple[Rect, ...]
    kinds: tuple[str, ...]
    doors: tuple[PlanDoor, ...]


def _footprint(spec: SceneSpec, rng: np.random.Generator) -> tuple[float, float]:
    j = spec.footprint_jitter
    a, b = (snap(v * (1 + rng.uniform(-j, j))) for v in spec.footprint_m)
    return a, b


def _bsp(width: float, height: float, n: int, min_side: float, rng: np.random.Generator) -> list[Rect]:
    rects: list[Rect] = [(0.0, 0.0, width, height)]
    while len(rects) < n:
        sizes = np.array([[r[2] - r[0], r[3] - r[1]] for r in rects])
        can = sizes.max(axis=1) >= 2 * min_side
        if not can.any():
            break
        area = sizes.prod(axis=1) * can
        i = int(rng.choice(len(rects), p=area**2 / (area**2).sum()))
        x0, y0, x1, y1 = rects[i]
        w, h = x1 - x0, y1 - y0
        along_x = w >= h if abs(w - h) > 0.5 * min(w, h) or min(w, h) < 2 * min_side else bool(rng.random() < 0.5)
        lo, hi = (x0, x1) if along_x else (y0, y1)
        cut = snap(lo + rng.uniform(0.35, 0.65) * (hi - lo))
        cut = min(max(cut, snap(lo + min_side)), snap(hi - min_side))
        rects[i : i + 1] = [(x0, y0, cut, y1), (cut, y0, x1, y1)] if along_x else [(x0, y0, x1, cut), (x0, cut, x1, y1)]
    return rects


def shared_edge(a: Rect, b: Rect) -> tuple[str, float, float, float] | None:
    """(axis of the wall, fixed coordinate, interval lo, hi) where rooms a and b touch, or None."""
    eps = 1e-6
    for fa, fb in ((a[2], b[0]), (b[2], a[0])):
        if abs(fa - fb) < eps:
            lo, hi = max(a[1], b[1]), min(a[3], b[3])
            if hi > lo + eps:
                return ("y", fa, lo, hi)
    for fa, fb in ((a[3], b[1]), (b[3], a[1])):
        if abs(fa - fb) < eps:
            lo, hi = max(a[0], b[0]), min(a[2], b[2])
            if hi > lo + eps:
                return ("x", fa, lo, hi)
    return None


def _door_between(a: Rect, b: Rect, ia: int, ib: int, spec: SceneSpec, rng: np.random.Generator,
                  where: float | None = None) -> PlanDoor | None:
    e = shared_edge(a, b)
    if e is None:
        return None
    axis, fixed, lo, hi = e
    margin = 0.3 + spec.wall_thickness_m / 2 + spec.door_width_m / 2
    if hi - lo < 2 * margin:
        return None
    t = rng.uniform(0, 1) if where is None else where
    s = snap(lo + margin + t * (hi - lo - 2 * margin))
    center = (s, fixed) if axis == "x" else (fixed, s)
    return PlanDoor((min(ia, ib), max(ia, ib)), axis, center)


def _connect_tree(rects: list[Rect], spec: SceneSpec, rng: np.random.Generator, root: int) -> list[PlanDoor] | None:
    """Doors along a random spanning tree of the adjacency graph (None if the graph is disconnected)."""
    n = len(rects)
    cand: dict[tuple[int, int], PlanDoor] = {}
    for i in range(n):
        for j in range(i + 1, n):
            d = _door_between(rects[i], rects[j], i, j, spec, rng)
            if d is not None:
                cand[(i, j)] = d
    seen, doors = {root}, []
    while len(seen) < n:
        edges = sorted(k for k in cand if (k[0] in seen) != (k[1] in seen))
        if not edges:
            return None
        k = edges[int(rng.integers(len(edges)))]
        doors.append(cand.pop(k))
        seen.update(k)
    for k in sorted(cand):
        if rng.random() < spec.extra_door_prob:
            doors.append(cand[k])
    return doors


_APARTMENT_KINDS = ("living", "kitchen", "bedroom", "bedroom", "study", "bathroom", "bedroom", "dining")


def plan_apartment(spec: SceneSpec, rng: np.random.Generator) -> Plan:
    for _ in range(50):
        w, h = _footprint(spec, rng)
        n = int(rng.integers(spec.min_rooms, spec.max_rooms + 1))
        rects = _bsp(w, h, n, spec.min_room_m, rng)
        order = sorted(range(len(rects)), key=lambda i: (-(rects[i][2] - rects[i][0]) * (rects[i][3] - rects[i][1]), i))
        kinds = [""] * len(rects)
        for rank, i in enumerate(order):
            kinds[i] = _APARTMENT_KINDS[rank % len(_APARTMENT_KINDS)]
        if len(rects) >= 4:  # the smallest room is the bathroom
            kinds = ["bedroom" if k == "bathroom" else k for k in kinds]
            kinds[order[-1]] = "bathroom"
        doors = _connect_tree(rects, spec, rng, root=order[0])
        if doors is not None and len(rects) >= spec.min_rooms:
            return Plan(tuple(rects), tuple(kinds), tuple(doors))
    raise RuntimeError("apartment: could not build a connected plan; loosen min_room_m or the footprint")


def plan_hall(spec: SceneSpec, rng: np.random.Generator) -> Plan:
    kinds_pool = ("exhibition", "lobby", "hall", "atrium")
    for _ in range(50):
        w, h = _footprint(spec, rng)
        n = int(rng.integers(spec.min_rooms, spec.max_rooms + 1))
        rects = _bsp(w, h, n, spec.min_room_m, rng)
        kinds = [kinds_pool[i % len(kinds_pool)] for i in range(len(rects))]
        doors = _connect_tree(rects, spec, rng, root=0) if len(rects) > 1 else []
        if doors is not None:
            return Plan(tuple(rects), tuple(kinds), tuple(doors))
    raise RuntimeError("hall: could not build a connected plan; loosen min_room_m or the footprint")


_OFFICE_KINDS = ("office", "office", "office", "office", "meeting", "office", "kitchen", "office", "storage")


def plan_office(spec: SceneSpec, rng: np.random.Generator) -> Plan:
    length, depth = _footprint(spec, rng)
    cw = spec.corridor_width_m
    y0 = snap((depth - cw) / 2 + rng.uniform(-0.15, 0.15) * (depth - cw) / 2)
    y1 = snap(y0 + cw)
    rects: list[Rect] = [(0.0, y0, length, y1)]
    kinds = ["corridor"]
    modules = [m for m in (3.0, 3.6, 4.0, 4.5, 5.0, 6.0) if m >= spec.min_room_m] or [spec.min_room_m]
    best = None
    for _ in range(20):
        module = float(modules[int(rng.integers(len(modules)))])
        strips = []
        for (sy0, sy1) in ((0.0, y0), (y1, depth)):
            xs, x = [0.0], 0.0
            while length - x >= 2 * module:
                k = int(rng.choice([1, 2, 3], p=[0.7, 0.22, 0.08]))
                x = snap(min(x + k * module, length - module))
                xs.append(x)
            xs.append(length)
            strips.append((sy0, sy1, xs))
        count = sum(len(xs) - 1 for *_, xs in strips)
        best = strips
        if spec.min_rooms <= count <= spec.max_rooms:
            break
    assert best is not None
    doors: list[PlanDoor] = []
    for sy0, sy1, xs in best:
        side_rooms = []
        for xa, xb in zip(xs[:-1], xs[1:], strict=True):
            i = len(rects)
            rects.append((xa, sy0, xb, sy1))
            side_rooms.append(i)
            width = xb - xa
            kind = _OFFICE_KINDS[int(rng.integers(len(_OFFICE_KINDS)))]
            kinds.append("meeting" if width >= 2.5 * modules[0] and kind == "office" else kind)
            # offices put the door near one end, as real ones do; aliased rooms then line up too
            where = float(rng.choice([0.0, 1.0])) if width < 8 else float(rng.uniform(0.2, 0.8))
            d = _door_between(rects[i], rects[0], i, 0, spec, rng, where=where)
            assert d is not None
            doors.append(d)
        for a, b in zip(side_rooms[:-1], side_rooms[1:], strict=True):
            if rng.random() < spec.extra_door_prob:
                d = _door_between(rects[a], rects[b], a, b, spec, rng, where=float(rng.uniform(0.0, 1.0)))
                if d is not None:
                    doors.append(d)
    return Plan(tuple(rects), tuple(kinds), tuple(doors))


PLANNERS = {"apartment": plan_apartment, "office": plan_office, "hall": plan_hall}


def room_names(kinds: tuple[str, ...], family: str) -> tuple[tuple[str, str], ...]:
    """(name, number) per room: "Office" / "1.07" style numbers, corridors numbered "C"."""
    out, k = [], 0
    for kind in kinds:
        if kind == "corridor":
            out.append(("Corridor", "C1"))
            continue
        k += 1
        number = f"1.{k:02d}" if family == "office" else (f"H{k}" if family == "hall" else f"{k}")
        out.append((kind.capitalize(), number))
    return tuple(out)


def walls_of(rects: tuple[Rect, ...], doors: tuple[tuple[str, tuple[float, float], float], ...],
             thickness: float) -> tuple[Wall, ...]:
    """Solid wall pieces along all room edges, split where the neighbour changes, door openings removed.
    doors: (axis, centre, width) per door."""
    lines: dict[tuple[str, float], list[tuple[float, float, int]]] = {}
    for i, (x0, y0, x1, y1) in enumerate(rects):
        lines.setdefault(("x", y0), []).append((x0, x1, i))
        lines.setdefault(("x", y1), []).append((x0, x1, i))
        lines.setdefault(("y", x0), []).append((y0, y1, i))
        lines.setdefault(("y", x1), []).append((y0, y1, i))
    walls = []
    for (axis, fixed) in sorted(lines):
        segs = lines[(axis, fixed)]
        cuts = sorted({v for s in segs for v in s[:2]})
        openings = sorted((c[0] if axis == "x" else c[1], w) for a, c, w in doors
                          if a == axis and abs((c[1] if axis == "x" else c[0]) - fixed) < 1e-6)
        for s, w in openings:
            cuts += [s - w / 2, s + w / 2]
        cuts = sorted(set(round(c, 6) for c in cuts))
        pieces: list[tuple[float, float, tuple[int, int]]] = []
        for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
            mid = (lo + hi) / 2
            if any(abs(mid - s) < w / 2 for s, w in openings):
                continue
            owners = sorted(i for a, b, i in segs if a <= mid <= b)
            if not owners:
                continue
            pair = (owners[0], owners[1] if len(owners) > 1 else -1)
            pair = (min(pair), max(pair)) if -1 not in pair else (-1, pair[0])
            if pieces and abs(pieces[-1][1] - lo) < 1e-6 and pieces[-1][2] == pair:
                pieces[-1] = (pieces[-1][0], hi, pair)
            else:
                pieces.append((lo, hi, pair))
        for lo, hi, pair in pieces:
            if axis == "x":
                walls.append(Wall((lo, fixed), (hi, fixed), thickness, pair))
            else:
                walls.append(Wall((fixed, lo), (fixed, hi), thickness, pair))
    return tuple(walls)
