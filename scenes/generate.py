"""``generate_layout(spec, rng) -> SceneLayout``: floor plan, materials, aliasing, furniture, signs, lights.

Pure: all randomness comes from ``rng`` (a numpy Generator); per-room draws use seeds taken from it in a
fixed order, so the same seed gives the same layout on any machine.

Knobs: ``distinctiveness`` is the probability that a room gets new materials instead of reusing ones
already in the building (and scales colour spread, artwork count and light colour spread). ``aliasing`` is
the fraction of furnishable (non-corridor) rooms, rounded, that copy another room's style: floor, wall and
furniture materials and the furniture/artwork draw (so the same objects and the same paintings, placed the
same way when the rooms have the same size and door position). Door signs still differ.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .floorplan import PLANNERS, room_names, walls_of
from .furniture import RoomStyle, furnish_room, signs_for_doors
from .layout import Artwork, Door, FurnitureItem, Light, Material, Room, SceneLayout
from .lights import room_lights
from .materials import FLOOR_CHOICES, TILE_M, WALL_CHOICES, random_color
from .spec import SceneSpec


class _Bank:
    """Materials and artworks created while generating (ids = index)."""

    def __init__(self, rng: np.random.Generator, spread: float) -> None:
        self.rng, self.spread = rng, spread
        self.materials: list[Material] = []
        self.artworks: list[Artwork] = []
        self._art_index: dict[tuple, int] = {}

    def new(self, kind: str, color=None, tile_m=None) -> int:
        mid = len(self.materials)
        c = random_color(kind, self.rng, self.spread) if color is None else tuple(float(v) for v in color)
        self.materials.append(Material(mid, kind, int(self.rng.integers(1 << 62)), c, float(tile_m or TILE_M[kind])))
        return mid

    def reuse_or_new(self, kind: str, p_new: float) -> int:
        existing = [m.material_id for m in self.materials if m.kind == kind and m.tile_m == TILE_M[kind]]
        draw = self.rng.random()
        if existing and draw >= p_new:
            return existing[int(self.rng.integers(len(existing)))]
        return self.new(kind)

    def art(self, kind: str, seed: int, aspect: float, text: str) -> int:
        key = (kind, seed, round(aspect, 3), text)
        if key not in self._art_index:
            self._art_index[key] = len(self.artworks)
            self.artworks.append(Artwork(len(self.artworks), kind, seed, round(float(aspect), 4), text))
        return self._art_index[key]


def generate_layout(spec: SceneSpec, rng: np.random.Generator) -> SceneLayout:
    """A new building for ``spec``; deterministic in the generator's state."""
    plan = PLANNERS[spec.family](spec, rng)
    names = room_names(plan.kinds, spec.family)
    dist = spec.distinctiveness
    bank = _Bank(rng, spread=0.3 + 0.7 * dist)
    shared = {
        "white": bank.new("solid", (0.88, 0.88, 0.86)), "black": bank.new("solid", (0.08, 0.08, 0.09)),
        "metal": bank.new("solid", (0.45, 0.46, 0.48)), "terracotta": bank.new("solid", (0.62, 0.33, 0.22)),
        "leaf": bank.new("solid", (0.20, 0.42, 0.16)), "shade": bank.new("solid", (0.92, 0.88, 0.78)),
        "stone": bank.new("marble"), "frame": bank.new("solid", (0.18, 0.14, 0.10)),
        "plaster": bank.new("plaster"), "door_frame": bank.new("solid", (0.80, 0.78, 0.74)),
        "fixture": bank.new("solid", (0.98, 0.98, 0.96)), "exterior": bank.new("concrete"),
    }
    ceiling = bank.new("ceiling_tiles" if spec.family == "office" else "plaster",
                       (0.86, 0.86, 0.84) if spec.family == "office" else (0.88, 0.87, 0.85))
    default_fabric, default_wood = bank.new("fabric"), bank.new("wood")

    # styles (materials + furniture seed) per room, then aliasing copies some of them
    n = len(plan.rects)
    styles: list[RoomStyle] = []
    for i in range(n):
        kind = plan.kinds[i]
        floors = FLOOR_CHOICES.get(kind, ("wood",))
        walls = WALL_CHOICES.get(kind, ("paint", "wallpaper", "paint"))
        floor = bank.reuse_or_new(floors[int(rng.integers(len(floors)))], dist)
        wall = bank.reuse_or_new(walls[int(rng.integers(len(walls)))], dist)
        wood = bank.new("wood") if rng.random() < dist else default_wood
        fabric = bank.new("fabric") if rng.random() < dist else default_fabric
        accent = bank.new("solid", random_color("paint", rng, 1.0)) if rng.random() < dist else shared["white"]
        styles.append(RoomStyle(floor, wall, ceiling, wood, fabric, shared["metal"], accent, int(rng.integers(1 << 62))))
    alias_of: list[int | None] = [None] * n
    eligible = [i for i in range(n) if plan.kinds[i] != "corridor"]
    n_alias = int(round(spec.aliasing * (len(eligible) - 1))) if len(eligible) > 1 else 0
    order = [eligible[int(k)] for k in rng.permutation(len(eligible))]
    copies, sources = order[:n_alias], sorted(order[n_alias:])
    for i in sorted(copies):
        def score(j: int, i: int = i) -> tuple:
            same_kind = plan.kinds[j] == plan.kinds[i]
            ri, rj = plan.rects[i], plan.rects[j]
            dims = abs((ri[2] - ri[0]) - (rj[2] - rj[0])) + abs((ri[3] - ri[1]) - (rj[3] - rj[1]))
            return (not same_kind, round(dims, 3), j)
        src = min(sources, key=score)
        alias_of[i] = src
        styles[i] = styles[src]

    kinds = list(plan.kinds)
    for i in range(n):
        if alias_of[i] is not None:
            kinds[i] = plan.kinds[alias_of[i]]  # an alias is the same kind of room
    names = room_names(tuple(kinds), spec.family)
    rooms = tuple(
        Room(i, kinds[i], names[i][0], names[i][1], tuple(float(v) for v in plan.rects[i]),
             styles[i].floor, styles[i].wall, styles[i].ceiling, alias_of[i])
        for i in range(n)
    )
    doors = tuple(
        Door(k, d.rooms, d.axis, d.center_xy, spec.door_width_m, spec.door_height_m) for k, d in enumerate(plan.doors)
    )
    walls = walls_of(plan.rects, tuple((d.axis, d.center_xy, d.width_m) for d in doors), spec.wall_thickness_m)

    furniture: list[FurnitureItem] = []
    for room in rooms:
        room_doors = [d for d in doors if room.room_id in d.rooms]
        furniture += furnish_room(room, room_doors, styles[room.room_id], shared, spec, bank.art)
    if spec.family in ("office", "hall"):
        furniture += signs_for_doors(rooms, doors, spec.wall_thickness_m, bank.art, shared, furniture, rng)
    furniture = [replace(it, item_id=k) for k, it in enumerate(furniture)]

    base_kelvin = float(rng.uniform(3000, 5200))
    lights: list[Light] = []
    for room in rooms:
        lights += room_lights(room, spec, rng, base_kelvin)
    return SceneLayout(spec, rooms, walls, doors, tuple(furniture), tuple(lights), tuple(bank.materials),
                       tuple(bank.artworks))


SHARED_MATERIAL_NAMES = ("white", "black", "metal", "terracotta", "leaf", "shade", "stone", "frame", "plaster",
                         "door_frame", "fixture", "exterior")


def shared_material(layout: SceneLayout, name: str) -> int:
    """Id of one of the building-wide materials (created first, in SHARED_MATERIAL_NAMES order)."""
    return SHARED_MATERIAL_NAMES.index(name)
