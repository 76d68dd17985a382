"""Ceiling lights: one per ~12 m^2 of room (at least 1, at most ``spec.lights_per_room_max``; corridors one
per ~4 m), on a regular grid 0.3 m below the ceiling. Each room has its own colour temperature and
brightness (spread by ``distinctiveness``), so rooms differ in light as real ones do.

The renderer bakes them into vertex colours (:mod:`covpr_sim.render.lighting`): each light reaches the
surfaces of its own room (``Light.zone``), plus ambient (0.45) and a fixed fill light (1.6). Intensities are scaled with ceiling height squared; with
the presets' ``light_intensity`` a lit wall 2-3 m away renders at mid-grey to light values.
"""

from __future__ import annotations

import math

import numpy as np

from .layout import Light, Room
from .spec import SceneSpec


def kelvin_to_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate colour of a black body at ``kelvin`` (1000..12000), normalised so max = 1."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.7 * (t - 60) ** -0.1332
    g = 99.47 * math.log(t) - 161.1 if t <= 66 else 288.1 * (t - 60) ** -0.0755
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5 * math.log(t - 10) - 305.0)
    rgb = np.clip(np.array([r, g, b]), 0, 255)
    rgb = rgb / rgb.max()
    return tuple(float(round(v, 4)) for v in rgb)


def room_lights(room: Room, spec: SceneSpec, rng: np.random.Generator, base_kelvin: float) -> list[Light]:
    x0, y0, x1, y1 = room.interior(spec.wall_thickness_m)
    w, d = x1 - x0, y1 - y0
    if room.kind == "corridor":
        long_x = w >= d
        n = max(1, round(max(w, d) / 4.0))
        nx, ny = (n, 1) if long_x else (1, n)
    else:
        n = int(np.clip(round(w * d / 12.0), 1, spec.lights_per_room_max))
        nx = max(1, round(math.sqrt(n * w / max(d, 1e-6))))
        nx = min(nx, n)
        ny = max(1, math.ceil(n / nx))
    spread = spec.distinctiveness
    kelvin = float(np.clip(base_kelvin + rng.uniform(-1500, 1500) * spread, 2400, 7500))
    color = kelvin_to_rgb(kelvin)
    scale = spec.light_intensity * (spec.ceiling_height_m / 2.6) ** 2 * float(rng.uniform(1 - 0.25 * spread, 1 + 0.15 * spread))
    z = round(spec.ceiling_height_m - 0.3, 4)
    h = spec.wall_thickness_m / 2
    zone = tuple(round(v, 4) for v in (room.rect[0] - h, room.rect[1] - h, room.rect[2] + h, room.rect[3] + h))
    out = []
    for j in range(ny):
        for i in range(nx):
            x = x0 + w * (i + 0.5) / nx
            y = y0 + d * (j + 0.5) / ny
            out.append(Light((round(x, 4), round(y, 4), z), color, round(scale, 4), room.room_id, zone))
    return out
