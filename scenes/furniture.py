"""Furniture placement: per-room recipes of primitive-built furniture, placed without overlaps, inside the
room, clear of doors, and so that the room stays walkable for the robot radius.

Placement modes: "wall" (back against a random wall, facing into the room), "corner", "center",
"around" (chairs around the last table), "desk_chair" (a chair in front of the last desk), "front_of"
(a low table in front of the last sofa), "grid" (columns on a regular grid). Wall-mounted artwork
(paintings, posters, whiteboards) goes on free wall stretches not hidden behind tall furniture.

After a room is furnished, the room's walkable area eroded by the robot radius must connect all its doors
and keep at least 60 % of the empty room's eroded area; otherwise the last-placed blocking items are removed
until it does. :func:`perturb_layout` moves items under the same rules.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from .free_space import _EIGHT, _fill_polys, _fill_rect, erode
from .geometry2d import inside_rect, obb_overlap, rect_corners, rects_overlap
from .layout import Door, FurnitureItem, Rect, Room, SceneLayout
from .semantics import BLOCKING, WALL_MOUNTED

# cls -> (width range, depth range, height range) in metres
SIZES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "table": ((1.0, 1.8), (0.75, 1.0), (0.72, 0.76)),
    "desk": ((1.2, 1.6), (0.65, 0.8), (0.72, 0.75)),
    "chair": ((0.46, 0.52), (0.46, 0.52), (0.85, 0.95)),
    "sofa": ((1.6, 2.2), (0.8, 0.95), (0.8, 0.9)),
    "bed": ((1.4, 1.8), (1.95, 2.1), (0.5, 0.55)),
    "shelf": ((0.8, 1.2), (0.3, 0.38), (1.6, 2.0)),
    "cabinet": ((0.6, 1.2), (0.42, 0.55), (0.8, 1.1)),
    "counter": ((1.6, 2.6), (0.6, 0.65), (0.9, 0.92)),
    "plant": ((0.4, 0.6), (0.4, 0.6), (0.7, 1.4)),
    "lamp": ((0.36, 0.44), (0.36, 0.44), (1.5, 1.7)),
    "rug": ((1.4, 2.4), (1.0, 1.8), (0.012, 0.012)),
    "column": ((0.4, 0.6), (0.4, 0.6), (3.0, 3.0)),
    "partition": ((1.6, 3.2), (0.08, 0.1), (1.8, 2.1)),
    "bench": ((1.2, 1.8), (0.4, 0.5), (0.45, 0.48)),
    "painting": ((0.5, 1.2), (0.04, 0.04), (0.4, 0.9)),
    "poster": ((0.5, 0.7), (0.02, 0.02), (0.7, 1.0)),
    "whiteboard": ((1.2, 2.0), (0.04, 0.04), (0.9, 1.2)),
    "sign": ((0.3, 0.3), (0.02, 0.02), (0.15, 0.15)),
}

# recipe entries: (cls, mode, probability, overrides of SIZES); each is tried with probability p * density
Entry = tuple[str, str, float, dict]
RECIPES: dict[str, tuple[Entry, ...]] = {
    "living": (("rug", "center", 0.8, {}), ("sofa", "wall", 1.0, {}), ("table", "front_of", 0.9, {"h": (0.4, 0.45), "w": (0.9, 1.2), "d": (0.5, 0.65)}),
               ("shelf", "wall", 0.9, {}), ("cabinet", "wall", 0.7, {}), ("plant", "corner", 0.8, {}),
               ("lamp", "corner", 0.7, {}), ("chair", "wall", 0.5, {}), ("painting", "wall", 1.0, {}),
               ("painting", "wall", 0.6, {})),
    "bedroom": (("bed", "wall", 1.0, {}), ("cabinet", "wall", 0.9, {"w": (1.0, 1.6), "d": (0.55, 0.6), "h": (1.9, 2.1)}),
                ("cabinet", "wall", 0.7, {"w": (0.42, 0.5), "d": (0.38, 0.42), "h": (0.5, 0.6)}),
                ("rug", "center", 0.5, {}), ("lamp", "corner", 0.5, {}), ("plant", "corner", 0.5, {}),
                ("desk", "wall", 0.4, {}), ("chair", "desk_chair", 1.0, {}), ("painting", "wall", 0.9, {})),
    "kitchen": (("counter", "wall", 1.0, {}), ("counter", "wall", 0.7, {}), ("cabinet", "wall", 0.6, {"h": (1.9, 2.1)}),
                ("table", "center", 0.8, {"w": (0.9, 1.4)}), ("chair", "around", 1.0, {}), ("plant", "corner", 0.6, {}),
                ("poster", "wall", 0.6, {})),
    "bathroom": (("cabinet", "wall", 1.0, {"w": (0.6, 0.9), "h": (0.8, 0.9)}), ("plant", "corner", 0.5, {}),
                 ("rug", "center", 0.6, {"w": (0.8, 1.0), "d": (0.5, 0.7)})),
    "study": (("desk", "wall", 1.0, {}), ("chair", "desk_chair", 1.0, {}), ("shelf", "wall", 1.0, {}), ("shelf", "wall", 0.6, {}),
              ("plant", "corner", 0.6, {}), ("lamp", "corner", 0.5, {}), ("painting", "wall", 0.8, {})),
    "dining": (("rug", "center", 0.6, {}), ("table", "center", 1.0, {}), ("chair", "around", 1.0, {}),
               ("cabinet", "wall", 0.8, {}), ("plant", "corner", 0.6, {}), ("painting", "wall", 1.0, {})),
    "office": (("desk", "wall", 1.0, {}), ("chair", "desk_chair", 1.0, {}), ("desk", "wall", 0.7, {}),
               ("chair", "desk_chair", 1.0, {}), ("shelf", "wall", 0.8, {}), ("cabinet", "wall", 0.7, {}),
               ("plant", "corner", 0.6, {}), ("whiteboard", "wall", 0.5, {}), ("painting", "wall", 0.7, {}),
               ("poster", "wall", 0.3, {})),
    "meeting": (("table", "center", 1.0, {"w": (1.8, 3.0), "d": (0.9, 1.2)}), ("chair", "around", 1.0, {}),
                ("cabinet", "wall", 0.5, {}), ("plant", "corner", 0.7, {}), ("whiteboard", "wall", 0.9, {}),
                ("painting", "wall", 0.6, {})),
    "storage": (("shelf", "wall", 1.0, {}), ("shelf", "wall", 1.0, {}), ("shelf", "wall", 0.8, {}),
                ("cabinet", "wall", 0.8, {}), ("cabinet", "wall", 0.5, {})),
    "corridor": (("plant", "wall", 0.8, {"w": (0.4, 0.5), "d": (0.4, 0.5)}), ("bench", "wall", 0.5, {"d": (0.4, 0.45)}),
                 ("plant", "wall", 0.6, {"w": (0.4, 0.5), "d": (0.4, 0.5)}), ("poster", "wall", 0.8, {}),
                 ("painting", "wall", 0.6, {})),
    "hall": (("partition", "center", 0.8, {}), ("bench", "center", 0.9, {}), ("table", "center", 0.8, {}),
             ("chair", "around", 1.0, {}), ("plant", "corner", 0.9, {}), ("plant", "corner", 0.7, {}),
             ("shelf", "wall", 0.6, {}), ("sofa", "wall", 0.6, {}), ("painting", "wall", 1.0, {}),
             ("painting", "wall", 0.8, {}), ("poster", "wall", 0.6, {})),
}
for _k in ("exhibition", "lobby", "atrium"):
    RECIPES[_k] = RECIPES["hall"]
# big rooms repeat their recipe once per this many square metres
RECIPE_AREA_M2 = {"hall": 60.0, "exhibition": 60.0, "lobby": 60.0, "atrium": 60.0, "corridor": 14.0}


@dataclass(frozen=True)
class RoomStyle:
    """What a room looks like apart from its geometry; aliased rooms share it. wood/fabric/metal/...:
    material ids; furnish_seed: seed of the furniture draw."""

    floor: int
    wall: int
    ceiling: int
    wood: int
    fabric: int
    metal: int
    accent: int
    furnish_seed: int


@dataclass
class RoomContext:
    """Mutable state while furnishing one room (internal)."""

    room: Room
    interior: Rect
    doors: list[Door]
    spec_t: float
    robot_radius: float
    items: list[FurnitureItem]


def _yaw_for_normal(n: tuple[float, float]) -> float:
    """Yaw that turns local +y (the item's front) onto the inward wall normal n."""
    return math.atan2(-n[0], n[1])


def _sides(interior: Rect) -> list[tuple[tuple[float, float], tuple[float, float], tuple[float, float]]]:
    """(start, end, inward normal) of the 4 interior wall faces."""
    x0, y0, x1, y1 = interior
    return [((x0, y0), (x1, y0), (0.0, 1.0)), ((x1, y1), (x0, y1), (0.0, -1.0)),
            ((x0, y1), (x0, y0), (1.0, 0.0)), ((x1, y0), (x1, y1), (-1.0, 0.0))]


def _item(ctx: RoomContext, cls: str, center, size, yaw, z, materials, art=-1, variant=0) -> FurnitureItem:
    return FurnitureItem(item_id=-1, room_id=ctx.room.room_id, cls=cls,
                         center_xy=(round(float(center[0]), 4), round(float(center[1]), 4)),
                         size_m=tuple(round(float(v), 4) for v in size), yaw_rad=round(float(yaw), 5),
                         z_m=round(float(z), 4), materials=tuple(materials), art=art, variant=variant)


def fits(ctx: RoomContext, it: FurnitureItem, others: list[FurnitureItem], door_clear: bool = True) -> bool:
    """Inside the room interior, clear of doors, no overlap with other items of the same layer."""
    corners = it.corners_xy()
    if not inside_rect(corners, ctx.interior, margin=0.005):
        return False
    if it.cls in WALL_MOUNTED:
        for d in ctx.doors:
            if obb_overlap(corners, rect_corners(d.clear_rect(ctx.spec_t, depth_m=0.2, side_m=0.1))):
                return False
        z0 = it.z_m
        ahead = _ahead_box(it, 0.45)
        for o in others:
            if o.cls in WALL_MOUNTED:
                if obb_overlap(corners, o.corners_xy(), gap=0.15):
                    return False
            elif o.cls != "rug" and o.z_m + o.size_m[2] > z0 - 0.05 and obb_overlap(ahead, o.corners_xy()):
                return False
        return True
    if door_clear:
        for d in ctx.doors:
            if obb_overlap(corners, rect_corners(d.clear_rect(ctx.spec_t))):
                return False
    for o in others:
        if o.cls in WALL_MOUNTED:
            continue
        if (it.cls == "rug") != (o.cls == "rug"):
            continue  # rugs lie under furniture
        if obb_overlap(corners, o.corners_xy(), gap=0.02):
            return False
    return True


def _ahead_box(it: FurnitureItem, depth: float) -> np.ndarray:
    c, s = math.cos(it.yaw_rad), math.sin(it.yaw_rad)
    front = np.array([-s, c])
    hw = it.size_m[0] / 2
    base = np.asarray(it.center_xy)
    along = np.array([c, s])
    p0 = base - along * hw
    p1 = base + along * hw
    return np.array([p0, p1, p1 + front * depth, p0 + front * depth])


def _draw_size(cls: str, over: dict, rng: np.random.Generator) -> tuple[float, float, float]:
    w, d, h = SIZES[cls]
    w, d, h = over.get("w", w), over.get("d", d), over.get("h", h)
    return (round(float(rng.uniform(*w)), 2), round(float(rng.uniform(*d)), 2), round(float(rng.uniform(*h)), 3))


def _materials_for(cls: str, style: RoomStyle, shared: dict[str, int], rng: np.random.Generator) -> tuple[int, ...]:
    if cls in ("table", "desk", "shelf", "cabinet", "bench"):
        return (style.wood, style.metal)
    if cls in ("chair", "sofa"):
        return (style.fabric, style.metal)
    if cls == "bed":
        return (style.wood, style.fabric, shared["white"])
    if cls == "counter":
        return (style.accent, shared["stone"])
    if cls == "plant":
        pots = (shared["terracotta"], shared["white"], shared["black"])
        return (pots[int(rng.integers(3))], shared["leaf"])
    if cls == "lamp":
        return (shared["black"], shared["shade"])
    if cls == "partition":
        return (style.fabric, shared["metal"])
    if cls == "column":
        return (shared["plaster"],)
    if cls in ("painting", "poster", "whiteboard", "sign"):
        return (shared["frame"],)
    if cls == "rug":
        return (style.fabric,)
    return (style.accent,)


ArtMaker = Callable[[str, int, float, str], int]  # (kind, seed, aspect, text) -> art id


def _try_place(ctx, cls, mode, size, rng, style, shared, art_maker, attempts=30) -> FurnitureItem | None:
    w, d, h = size
    last = {c: next((o for o in reversed(ctx.items) if o.cls == c), None) for c in ("table", "desk", "sofa")}
    wall_mounted = cls in WALL_MOUNTED
    mats = _materials_for(cls, style, shared, rng)
    variant = int(rng.integers(1 << 30))
    art = -1
    if cls in ("painting", "poster", "whiteboard"):
        art = art_maker(cls, int(rng.integers(1 << 62)), w / h, "")
    elif cls == "rug":
        art = art_maker("rug", int(rng.integers(1 << 62)), w / d, "")
    elif cls == "shelf":
        art = art_maker("books", int(rng.integers(1 << 62)), 4.0, "")
    elif cls == "desk":
        art = art_maker("screen", int(rng.integers(1 << 62)), 16 / 10, "")
    candidates = []
    sides = _sides(ctx.interior)
    for _ in range(attempts):
        if mode in ("wall", "corner"):
            a, b, n = sides[int(rng.integers(4))]
            a, b = np.asarray(a), np.asarray(b)
            length = float(np.linalg.norm(b - a))
            if length < w + 0.02:
                continue
            if mode == "corner":
                s = (w / 2 + 0.01) if rng.random() < 0.5 else (length - w / 2 - 0.01)
            else:
                s = float(rng.uniform(w / 2 + 0.01, length - w / 2 - 0.01))
            p = a + (b - a) / length * s + np.asarray(n) * (d / 2 + 0.01)
            z = float(rng.uniform(1.2, 1.45)) if wall_mounted else 0.0
            if cls == "whiteboard":
                z = 0.9
            candidates.append((p, _yaw_for_normal(n), z))
        elif mode == "center":
            x0, y0, x1, y1 = ctx.interior
            yaw = float(rng.choice([0.0, math.pi / 2])) + float(rng.uniform(-0.15, 0.15)) * (cls != "rug")
            r = 0.5 * math.hypot(w, d)
            if x1 - x0 < 2 * r or y1 - y0 < 2 * r:
                r = 0.5 * max(w, d)
                if x1 - x0 < 2 * r or y1 - y0 < 2 * r:
                    continue
            candidates.append((np.array([rng.uniform(x0 + r, x1 - r), rng.uniform(y0 + r, y1 - r)]), yaw, 0.0))
        elif mode in ("around", "desk_chair", "front_of"):
            ref = last["desk"] if mode == "desk_chair" else (last["sofa"] if mode == "front_of" else last["table"])
            if ref is None:
                return None
            break
    if mode in ("around", "desk_chair", "front_of"):
        c, s_ = math.cos(ref.yaw_rad), math.sin(ref.yaw_rad)
        along, front = np.array([c, s_]), np.array([-s_, c])
        base = np.asarray(ref.center_xy)
        if mode == "desk_chair":
            candidates.append((base + front * (ref.size_m[1] / 2 + 0.3), ref.yaw_rad + math.pi, 0.0))
        elif mode == "front_of":
            candidates.append((base + front * (ref.size_m[1] / 2 + 0.45 + d / 2), ref.yaw_rad, 0.0))
        else:  # chairs around a table: along both long sides, then the ends
            placed = []
            per_side = max(1, int(ref.size_m[0] // 0.65))
            for side in (-1, 1):
                for k in range(per_side):
                    off = (k + 0.5) / per_side - 0.5
                    p = base + along * off * ref.size_m[0] + front * side * (ref.size_m[1] / 2 + 0.28)
                    placed.append((p, ref.yaw_rad + (0.0 if side < 0 else math.pi)))
            for side in (-1, 1):
                p = base + along * side * (ref.size_m[0] / 2 + 0.28)
                placed.append((p, ref.yaw_rad + (-math.pi / 2 if side < 0 else math.pi / 2)))
            out = []
            for p, yaw in placed:
                it = _item(ctx, "chair", p, size, yaw, 0.0, mats, variant=variant)
                if fits(ctx, it, ctx.items + out):
                    out.append(it)
            return out or None  # type: ignore[return-value]
    for p, yaw, z in candidates:
        it = _item(ctx, cls, p, size, yaw, z, mats, art=art, variant=variant)
        if fits(ctx, it, ctx.items):
            return it
    return None


def room_walkable_ok(ctx: RoomContext, items: list[FurnitureItem], min_keep: float = 0.6) -> bool:
    """All doors of the room connect through its free space at the robot radius, which keeps at least
    ``min_keep`` of the empty room's free area."""
    res = 0.05
    t = ctx.spec_t
    x0, y0, x1, y1 = ctx.interior
    pad = t + 0.6
    origin = np.array([x0 - pad, y0 - pad])
    shape = (int(math.ceil((y1 - y0 + 2 * pad) / res)), int(math.ceil((x1 - x0 + 2 * pad) / res)))
    empty = np.zeros(shape, bool)
    _fill_rect(empty, ctx.interior, origin, res, True)
    probes = []
    for d in ctx.doors:
        cx, cy = d.center_xy
        hw, ext = d.width_m / 2, t / 2 + 0.6
        r = (cx - hw, cy - ext, cx + hw, cy + ext) if d.axis == "x" else (cx - ext, cy - hw, cx + ext, cy + hw)
        _fill_rect(empty, r, origin, res, True)
        probes.append(np.floor((np.array(d.center_xy) - origin) / res).astype(int)[::-1])
    full = empty.copy()
    _fill_polys(full, [it.corners_xy() for it in items if it.cls in BLOCKING], origin, res)
    e_empty = erode(empty, ctx.robot_radius, res)
    e_full = erode(full, ctx.robot_radius, res)
    labels, _ = ndimage.label(e_full, structure=_EIGHT)
    ids = {int(labels[r, c]) for r, c in probes}
    if 0 in ids or len(ids) > 1:
        return False
    if not probes:
        sizes = np.bincount(labels.ravel())[1:]
        return bool(len(sizes)) and sizes.max() >= min_keep * e_empty.sum()
    return (labels == ids.pop()).sum() >= min_keep * e_empty.sum()


def furnish_room(room: Room, doors: list[Door], style: RoomStyle, shared: dict[str, int], spec,
                 art_maker: ArtMaker) -> list[FurnitureItem]:
    """Items (item_id -1) for one room, drawn from ``style.furnish_seed``: equal styles, equal draws."""
    rng = np.random.default_rng(style.furnish_seed)
    t = spec.wall_thickness_m
    ctx = RoomContext(room, room.interior(t), doors, t, spec.robot_radius_m, [])
    if spec.column_spacing_m > 0:
        _columns(ctx, spec, shared)
    recipe = RECIPES.get(room.kind, RECIPES["office"])
    repeats = max(1, int(room.area_m2 // RECIPE_AREA_M2.get(room.kind, 1e9)))
    for rep in range(repeats):
        for cls, mode, p, over in recipe:
            if room.kind in ("exhibition", "lobby", "hall", "atrium") and cls == "partition" and rng.random() > spec.partition_prob:
                continue
            if cls in ("painting", "poster") and rep == 0:
                p = p * (0.25 + 0.75 * spec.distinctiveness)
            # core items (p >= 1) always come unless the density is very low; the rest scale with density
            scale = 1.0 if mode in ("around", "desk_chair") or (p >= 1.0 and spec.furniture_density >= 0.3) \
                else spec.furniture_density
            if rng.random() >= p * scale:
                continue
            size = _draw_size(cls, over, rng)
            got = _try_place(ctx, cls, mode, size, rng, style, shared, art_maker)
            if got is None:
                continue
            for it in (got if isinstance(got, list) else [got]):
                ctx.items.append(it)
    # keep the room walkable: drop the latest blocking items until it is
    while not room_walkable_ok(ctx, ctx.items):
        idx = [i for i, it in enumerate(ctx.items) if it.cls in BLOCKING and it.cls != "column"]
        if not idx:
            break
        ctx.items.pop(idx[-1])
    return ctx.items


def _columns(ctx: RoomContext, spec, shared) -> None:
    x0, y0, x1, y1 = ctx.interior
    sp = spec.column_spacing_m
    if min(x1 - x0, y1 - y0) < 1.2 * sp:
        return
    nx, ny = max(1, round((x1 - x0) / sp)), max(1, round((y1 - y0) / sp))
    xs = [x0 + (x1 - x0) * (i + 0.5) / nx for i in range(nx)]
    ys = [y0 + (y1 - y0) * (j + 0.5) / ny for j in range(ny)]
    side = 0.5
    for x in xs:
        for y in ys:
            it = _item(ctx, "column", (x, y), (side, side, spec.ceiling_height_m), 0.0, 0.0, (shared["plaster"],))
            if fits(ctx, it, ctx.items):
                ctx.items.append(it)


def signs_for_doors(layout_rooms: tuple[Room, ...], doors: tuple[Door, ...], t: float,
                    art_maker: ArtMaker, shared: dict[str, int], existing: list[FurnitureItem],
                    rng: np.random.Generator) -> list[FurnitureItem]:
    """A door sign beside each door on the corridor (office) or on both sides (hall), naming the room."""
    out: list[FurnitureItem] = []
    for d in doors:
        a, b = (layout_rooms[i] for i in d.rooms)
        pairs = []
        if a.kind == "corridor" or b.kind == "corridor":
            corridor, target = (a, b) if a.kind == "corridor" else (b, a)
            pairs.append((corridor, target))
        elif a.kind in ("exhibition", "lobby", "hall", "atrium"):
            pairs += [(a, b), (b, a)]
        for host, target in pairs:
            interior = host.interior(t)
            cx, cy = d.center_xy
            if d.axis == "x":
                wall_y = interior[1] if abs(cy - host.rect[1]) < 1e-6 else interior[3]
                n = (0.0, 1.0) if wall_y == interior[1] else (0.0, -1.0)
                along = np.array([1.0, 0.0])
                base = np.array([cx, wall_y + n[1] * 0.011])
            else:
                wall_x = interior[0] if abs(cx - host.rect[0]) < 1e-6 else interior[2]
                n = (1.0, 0.0) if wall_x == interior[0] else (-1.0, 0.0)
                along = np.array([0.0, 1.0])
                base = np.array([wall_x + n[0] * 0.011, cy])
            host_doors = [x for x in doors if host.room_id in x.rooms]
            ctx = RoomContext(host, interior, host_doors, t, 0.25, [])
            art = art_maker("sign", int(rng.integers(1 << 62)), 2.0, f"{target.number} {target.name}")
            for side in (1, -1):
                p = base + along * side * (d.width_m / 2 + 0.32)
                it = _item(ctx, "sign", p, SIZES["sign"][0][:1] + (0.02, 0.15), _yaw_for_normal(n), 1.45,
                           (shared["white"],), art=art)
                it = replace(it, size_m=(0.3, 0.02, 0.15))
                others = [o for o in existing + out if o.room_id == host.room_id]
                if inside_rect(it.corners_xy(), interior, 0.0) and not any(
                    obb_overlap(it.corners_xy(), o.corners_xy(), gap=0.05)
                    for o in others if o.cls in WALL_MOUNTED or o.size_m[2] + o.z_m > 1.4
                ) and not any(rects_overlap(_bbox(it), x.opening_rect(t + 0.1)) for x in host_doors):
                    out.append(it)
                    break
    return out


def _bbox(it: FurnitureItem) -> Rect:
    c = it.corners_xy()
    return (float(c[:, 0].min()), float(c[:, 1].min()), float(c[:, 0].max()), float(c[:, 1].max()))


# --- query-time perturbation ----------------------------------------------------------------------------

MOVABLE = frozenset({"table", "chair", "sofa", "plant", "lamp", "rug", "bench", "cabinet", "desk"})


def perturb_layout(layout: SceneLayout, rng: np.random.Generator, move_prob: float, max_shift_m: float,
                   max_rotate_rad: float) -> SceneLayout:
    """Move some movable items a little (appearance change at query time).

    Each item of a class in :data:`MOVABLE` is picked with ``move_prob``; it is shifted by a uniform random
    vector of length <= ``max_shift_m`` and rotated by a uniform angle in [-max_rotate_rad, max_rotate_rad]
    (5 tries). A move is kept only if the item stays inside its room, clear of doors, overlaps nothing
    and its room still passes the walkability check the generator used (doors connected at the spec's
    robot radius, >= 60 % of the empty room's free area). Walls, doors, rooms, lights, materials and item
    ids never change. Cells free before a move can become occupied (that is the point), but every room
    stays reachable.
    """
    if not 0 <= move_prob <= 1 or max_shift_m < 0 or max_rotate_rad < 0:
        raise ValueError("move_prob in [0, 1], max_shift_m >= 0 and max_rotate_rad >= 0 are required")
    t = layout.spec.wall_thickness_m
    items = list(layout.furniture)
    by_room: dict[int, list[int]] = {}
    for i, it in enumerate(items):
        by_room.setdefault(it.room_id, []).append(i)
    for room in layout.rooms:
        idx = by_room.get(room.room_id, [])
        doors = [d for d in layout.doors if room.room_id in d.rooms]
        ctx = RoomContext(room, room.interior(t), doors, t, layout.spec.robot_radius_m, [])
        for i in idx:
            it = items[i]
            if it.cls not in MOVABLE or rng.random() >= move_prob:
                continue
            for _ in range(5):
                ang = rng.uniform(0, 2 * math.pi)
                r = max_shift_m * math.sqrt(rng.random())
                dyaw = rng.uniform(-max_rotate_rad, max_rotate_rad)
                moved = replace(it, center_xy=(round(it.center_xy[0] + r * math.cos(ang), 4),
                                               round(it.center_xy[1] + r * math.sin(ang), 4)),
                                yaw_rad=round(it.yaw_rad + dyaw, 5))
                others = [items[j] for j in idx if j != i]
                if fits(ctx, moved, others) and room_walkable_ok(ctx, others + [moved]):
                    items[i] = moved
                    break
    return replace(layout, furniture=tuple(items))
