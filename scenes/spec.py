"""``SceneSpec``: every knob of the procedural scene generator, and the strict preset loader.

Presets ship as package data (``scenes/presets/<family>.toml``); :func:`load_preset` reads one and applies
overrides (values may be strings, as from ``--set key=value``). Unknown keys and out-of-range values raise
:class:`~scenes.errors.SpecError` naming the key and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, fields
from importlib import resources

from .errors import SpecError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

FAMILIES = ("apartment", "office", "hall")


@dataclass(frozen=True)
class SceneSpec:
    """Parameters of one procedural scene family. Lengths in metres.

    family            : "apartment" | "office" | "hall" (selects the floor-plan generator).
    footprint_m       : (long side, short side) of the building's outer wall centre lines, before jitter.
    footprint_jitter  : relative random change of each footprint side, in [0, 0.5].
    min_rooms, max_rooms : room count range (apartment/hall: BSP rooms; office: rooms off the corridor,
                        the corridor itself not counted; the footprint may cap the count).
    min_room_m        : smallest room side.
    corridor_width_m  : office corridor width (ignored by other families).
    ceiling_height_m  : floor-to-ceiling height.
    wall_thickness_m  : wall thickness, walls centred on room boundaries.
    door_width_m, door_height_m : clear opening of every door.
    extra_door_prob   : probability of a second door between adjacent rooms (loops in the graph).
    furniture_density : in [0, 1]; fraction of each room's furniture recipe that is attempted.
    column_spacing_m  : grid spacing of columns in rooms wider than 2x this (0 = no columns).
    partition_prob    : probability per large room of free-standing partition panels.
    distinctiveness   : in [0, 1]; 0 = rooms draw from a tiny shared material pool with no paintings,
                        1 = every room gets its own materials, colours and artwork.
    aliasing          : in [0, 1]; fraction of furnishable rooms that copy another room's materials,
                        furniture set and artwork (hard negatives). 0 = none.
    texture_size_px   : side of one tiling material texture; artwork cells are half of it.
    lights_per_room_max : ceiling lights per room cap (one per ~12 m^2, at least 1).
    light_intensity   : point-light intensity (pyrender units) of a typical ceiling light.
    robot_radius_m    : radius used to keep doors and walkways clear during generation.
    """

    family: str = "apartment"
    footprint_m: tuple[float, float] = (12.0, 8.0)
    footprint_jitter: float = 0.1
    min_rooms: int = 3
    max_rooms: int = 8
    min_room_m: float = 2.4
    corridor_width_m: float = 2.0
    ceiling_height_m: float = 2.6
    wall_thickness_m: float = 0.12
    door_width_m: float = 0.9
    door_height_m: float = 2.1
    extra_door_prob: float = 0.25
    furniture_density: float = 0.8
    column_spacing_m: float = 0.0
    partition_prob: float = 0.0
    distinctiveness: float = 0.7
    aliasing: float = 0.0
    texture_size_px: int = 256
    lights_per_room_max: int = 4
    light_intensity: float = 4.0
    robot_radius_m: float = 0.25

    def __post_init__(self) -> None:
        _validate(self)

    def to_dict(self) -> dict[str, object]:
        d = dataclasses.asdict(self)
        d["footprint_m"] = list(self.footprint_m)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> SceneSpec:
        return _build(dict(d))


# key -> (low, high) inclusive; ints and floats alike
_RANGES: dict[str, tuple[float, float]] = {
    "footprint_jitter": (0.0, 0.5),
    "min_rooms": (1, 200),
    "max_rooms": (1, 200),
    "min_room_m": (1.5, 20.0),
    "corridor_width_m": (1.0, 6.0),
    "ceiling_height_m": (2.2, 8.0),
    "wall_thickness_m": (0.05, 0.5),
    "door_width_m": (0.7, 4.0),
    "door_height_m": (1.8, 4.0),
    "extra_door_prob": (0.0, 1.0),
    "furniture_density": (0.0, 1.0),
    "column_spacing_m": (0.0, 30.0),
    "partition_prob": (0.0, 1.0),
    "distinctiveness": (0.0, 1.0),
    "aliasing": (0.0, 1.0),
    "texture_size_px": (16, 2048),
    "lights_per_room_max": (1, 16),
    "light_intensity": (0.0, 100.0),
    "robot_radius_m": (0.05, 1.0),
}


def valid_keys() -> tuple[str, ...]:
    return tuple(f.name for f in fields(SceneSpec))


def _validate(s: SceneSpec) -> None:
    if s.family not in FAMILIES:
        raise SpecError(f"family: expected one of {', '.join(FAMILIES)}, got {s.family!r}")
    fp = s.footprint_m
    if len(fp) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) and 3.0 <= v <= 200.0 for v in fp):
        raise SpecError(f"footprint_m: expected two lengths in [3, 200] m, got {fp!r}")
    for key, (lo, hi) in _RANGES.items():
        v = getattr(s, key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
            raise SpecError(f"{key}: expected a number in [{lo}, {hi}], got {v!r}")
    if s.min_rooms > s.max_rooms:
        raise SpecError(f"min_rooms: must not exceed max_rooms ({s.max_rooms}), got {s.min_rooms}")
    if s.door_width_m < 2 * s.robot_radius_m + 0.15:
        raise SpecError(
            f"door_width_m: must be at least 2 * robot_radius_m + 0.15 = {2 * s.robot_radius_m + 0.15:.2f} m "
            f"so robots pass, got {s.door_width_m}"
        )
    if s.door_height_m > s.ceiling_height_m - 0.1:
        raise SpecError(f"door_height_m: must be below ceiling_height_m - 0.1, got {s.door_height_m}")
    if s.min_room_m < s.door_width_m + 0.6:
        raise SpecError(f"min_room_m: must be at least door_width_m + 0.6 = {s.door_width_m + 0.6} m")


def _coerce(key: str, value: object, default: object) -> object:
    """Convert an override (maybe a string from the command line) to the field's type."""
    try:
        if isinstance(default, tuple):
            if isinstance(value, str):
                value = [p for p in value.replace("x", ",").split(",") if p.strip()]
            return tuple(float(v) for v in value)  # type: ignore[union-attr]
        if isinstance(default, bool):
            raise TypeError
        if isinstance(default, int):
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            if isinstance(value, bool):
                raise TypeError
            return int(value)  # type: ignore[arg-type]
        if isinstance(default, float):
            if isinstance(value, bool):
                raise TypeError
            return float(value)  # type: ignore[arg-type]
        return str(value)
    except (TypeError, ValueError):
        kind = "two numbers 'a,b'" if isinstance(default, tuple) else type(default).__name__
        raise SpecError(f"{key}: expected {kind}, got {value!r}") from None


def _build(d: dict[str, object]) -> SceneSpec:
    keys = valid_keys()
    unknown = sorted(set(d) - set(keys))
    if unknown:
        raise SpecError(f"unknown key(s) {', '.join(unknown)}; valid keys: {', '.join(keys)}")
    defaults = SceneSpec()
    kw = {k: _coerce(k, v, getattr(defaults, k)) for k, v in d.items()}
    return SceneSpec(**kw)  # type: ignore[arg-type]


def load_preset(family: str, overrides: Mapping[str, object] | None = None) -> SceneSpec:
    """The shipped preset of ``family`` with ``overrides`` applied (strict: unknown keys are errors)."""
    if family not in FAMILIES:
        raise SpecError(f"family: expected one of {', '.join(FAMILIES)}, got {family!r}")
    text = resources.files("scenes").joinpath("presets", f"{family}.toml").read_text(encoding="utf-8")
    d = tomllib.loads(text)
    d.update(dict(overrides or {}))
    if d.get("family", family) != family:
        raise SpecError(f"family: cannot be overridden ({family!r} preset), got {d['family']!r}")
    return _build(d)
