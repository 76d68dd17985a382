"""``SceneLayout``: the complete, JSON-serialisable description of one procedural building.

Everything :func:`scenes.mesh.build_mesh` needs is here (textures are regenerated from material and
artwork seeds), so ``scene.json`` rebuilds the exact mesh. World frame: Z up, metres, floor at z = 0
(see :mod:`covpr_sim.records` for the full conventions). Rooms are axis-aligned rectangles on wall centre
lines that tile the building; walls of thickness ``spec.wall_thickness_m`` are centred on room boundaries,
so a room's walkable interior is its rectangle shrunk by half a wall thickness.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from .errors import SpecError
from .spec import SceneSpec

LAYOUT_FORMAT = "covpr-scene-layout"
LAYOUT_VERSION = 1

Rect = tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax), metres


@dataclass(frozen=True)
class Room:
    """room_id: index in ``layout.rooms``. kind: "living", "office", "corridor", ... name/number: the text on
    its door sign. rect: wall-centre-line rectangle (xmin, ymin, xmax, ymax) m. *_material: material ids.
    alias_of: the room whose materials, furniture set and artwork this room copies, or None."""

    room_id: int
    kind: str
    name: str
    number: str
    rect: Rect
    floor_material: int
    wall_material: int
    ceiling_material: int
    alias_of: int | None = None

    def interior(self, wall_thickness_m: float) -> Rect:
        h = wall_thickness_m / 2
        x0, y0, x1, y1 = self.rect
        return (x0 + h, y0 + h, x1 - h, y1 - h)

    @property
    def polygon(self) -> tuple[tuple[float, float], ...]:
        """(4, 2) corners counter-clockwise, metres."""
        x0, y0, x1, y1 = self.rect
        return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))

    @property
    def area_m2(self) -> float:
        x0, y0, x1, y1 = self.rect
        return (x1 - x0) * (y1 - y0)


@dataclass(frozen=True)
class Door:
    """An opening (no leaf) between rooms ``rooms[0]`` and ``rooms[1]``. axis: "x" if the wall runs along x
    (the door is crossed in the y direction), else "y". center_xy: opening centre on the wall centre line."""

    door_id: int
    rooms: tuple[int, int]
    axis: str
    center_xy: tuple[float, float]
    width_m: float
    height_m: float

    def opening_rect(self, wall_thickness_m: float) -> Rect:
        """Footprint (xmin, ymin, xmax, ymax) of the hole through the wall."""
        cx, cy = self.center_xy
        hw, ht = self.width_m / 2, wall_thickness_m / 2
        return (cx - hw, cy - ht, cx + hw, cy + ht) if self.axis == "x" else (cx - ht, cy - hw, cx + ht, cy + hw)

    def clear_rect(self, wall_thickness_m: float, depth_m: float = 1.0, side_m: float = 0.15) -> Rect:
        """Footprint kept free of furniture: the opening, widened by ``side_m``, ``depth_m`` into both rooms."""
        cx, cy = self.center_xy
        hw, hd = self.width_m / 2 + side_m, wall_thickness_m / 2 + depth_m
        return (cx - hw, cy - hd, cx + hw, cy + hd) if self.axis == "x" else (cx - hd, cy - hw, cx + hd, cy + hw)


@dataclass(frozen=True)
class Wall:
    """A solid wall piece on a room boundary (door openings already cut out). start/end: centre-line ends,
    metres, axis-aligned. rooms: the rooms on either side, -1 = outside the building."""

    start_xy: tuple[float, float]
    end_xy: tuple[float, float]
    thickness_m: float
    rooms: tuple[int, int]


@dataclass(frozen=True)
class FurnitureItem:
    """One object. cls: a key of :data:`scenes.semantics.CLASS_IDS`. center_xy: footprint centre, m.
    size_m: (width along local x, depth along local y, height) m; local +y is the item's front.
    yaw_rad: rotation of the local frame about +Z (CCW from world axes). z_m: height of the item's bottom
    (0 on the floor; wall-mounted items hang higher). materials: material ids (primary, secondary, ...).
    art: artwork id shown on the item (paintings, signs, screens), -1 = none. variant: seed for details
    (book colours, leaf shapes) that do not change the footprint."""

    item_id: int
    room_id: int
    cls: str
    center_xy: tuple[float, float]
    size_m: tuple[float, float, float]
    yaw_rad: float
    z_m: float
    materials: tuple[int, ...]
    art: int = -1
    variant: int = 0

    def corners_xy(self) -> np.ndarray:
        """(4, 2) footprint corners in world metres, counter-clockwise."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hx, hy = self.size_m[0] / 2, self.size_m[1] / 2
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.asarray(self.center_xy)


@dataclass(frozen=True)
class Light:
    """A ceiling point light. position_m: (3,) world metres; color: RGB in [0, 1]; intensity: pyrender units
    (tuned for the renderer's baked lighting: ambient 0.45 + fill 1.6, :mod:`covpr_sim.render.lighting`).
    zone: the (xmin, ymin, xmax, ymax) rectangle, metres, whose surfaces it lights (its room out to the walls'
    outer faces, so light does not pass through walls); None = no zone (scans: the 4 nearest lights)."""

    position_m: tuple[float, float, float]
    color: tuple[float, float, float]
    intensity: float
    room_id: int
    zone: tuple[float, float, float, float] | None = None


@dataclass(frozen=True)
class Material:
    """A procedural surface. kind: see :data:`scenes.materials.TEXTURE_KINDS`. seed: texture seed.
    color: base RGB in [0, 1]. tile_m: world size of one texture repeat, metres."""

    material_id: int
    kind: str
    seed: int
    color: tuple[float, float, float]
    tile_m: float


@dataclass(frozen=True)
class Artwork:
    """A unique image (painting, poster, door sign, whiteboard, screen). aspect: width / height.
    text: what is written on it (sign: room number and name)."""

    art_id: int
    kind: str
    seed: int
    aspect: float
    text: str = ""


@dataclass(frozen=True)
class SceneLayout:
    """A building: spec it came from, rooms, walls (with door openings cut), doors, furniture, lights,
    materials and artworks. Record ids equal their index in the tuples."""

    spec: SceneSpec
    rooms: tuple[Room, ...]
    walls: tuple[Wall, ...]
    doors: tuple[Door, ...]
    furniture: tuple[FurnitureItem, ...]
    lights: tuple[Light, ...]
    materials: tuple[Material, ...]
    artworks: tuple[Artwork, ...]

    @property
    def family(self) -> str:
        return self.spec.family

    @property
    def bounds_xy_m(self) -> tuple[tuple[float, float], tuple[float, float]]:
        """((xmin, ymin), (xmax, ymax)) of the building including the outer walls, metres."""
        r = np.array([room.rect for room in self.rooms])
        h = self.spec.wall_thickness_m / 2
        return ((float(r[:, 0].min() - h), float(r[:, 1].min() - h)), (float(r[:, 2].max() + h), float(r[:, 3].max() + h)))

    def rooms_at(self, xy: np.ndarray) -> np.ndarray:
        """xy: (P, 2) metres -> (P,) int room ids whose interior holds the point, -1 = none (wall, outside)."""
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        out = np.full(len(p), -1, dtype=np.int64)
        t = self.spec.wall_thickness_m
        for room in self.rooms:
            x0, y0, x1, y1 = room.interior(t)
            inside = (p[:, 0] >= x0) & (p[:, 0] <= x1) & (p[:, 1] >= y0) & (p[:, 1] <= y1)
            out[inside & (out < 0)] = room.room_id
        return out

    def room_at(self, xy) -> int | None:
        """The id of the room whose interior holds the point (x, y), or None (in a wall, outside)."""
        rid = int(self.rooms_at(np.asarray(xy, dtype=np.float64).reshape(1, 2))[0])
        return None if rid < 0 else rid

    # -- serialisation ------------------------------------------------------------------------------
    def to_json(self) -> str:
        """Canonical JSON (sorted keys, fixed separators, trailing newline): equal layouts, equal bytes."""
        d = {
            "format": LAYOUT_FORMAT,
            "version": LAYOUT_VERSION,
            "spec": self.spec.to_dict(),
            **{f.name: [asdict(x) for x in getattr(self, f.name)] for f in fields(self) if f.name != "spec"},
        }
        return json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, text: str) -> SceneLayout:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise SpecError(f"scene.json: not valid JSON ({e})") from None
        if not isinstance(d, dict) or d.get("format") != LAYOUT_FORMAT:
            raise SpecError(f"scene.json: 'format' must be {LAYOUT_FORMAT!r}")
        if d.get("version") != LAYOUT_VERSION:
            raise SpecError(f"scene.json: unsupported version {d.get('version')!r}, expected {LAYOUT_VERSION}")
        record_types = {
            "rooms": Room, "walls": Wall, "doors": Door, "furniture": FurnitureItem,
            "lights": Light, "materials": Material, "artworks": Artwork,
        }
        try:
            kw: dict[str, Any] = {"spec": SceneSpec.from_dict(d["spec"])}
            for key, typ in record_types.items():
                kw[key] = tuple(typ(**{k: _tuples(v) for k, v in item.items()}) for item in d[key])
        except (KeyError, TypeError) as e:
            raise SpecError(f"scene.json: malformed layout ({type(e).__name__}: {e})") from None
        return cls(**kw)


def _tuples(v: Any) -> Any:
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v
