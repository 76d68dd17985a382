"""Lighting baked into vertex colours when a scene is loaded, so every frame is drawn unlit (cheap).

Model (linear units, Lambertian, no shadows). The irradiance at a surface point p with unit normal n is

    E(p) = ambient + K * (fill * max(n . FILL_DIRECTION, 0) + sum_l I_l c_l max(n . u_l, 0) / |x_l - p|^2)

with K = 0.96 / pi (the diffuse term of pyrender's metallic-roughness shader at roughness 0.9), u_l the unit
vector from p to light l at x_l, I_l its intensity and c_l its RGB colour. A fixed fill light from the
direction FILL_DIRECTION (world, Z up) gives walls of different orientation different shades; unlike a
camera headlight it does not change a wall's colour with the viewing angle.

Which lights reach p: a light with a ``zone`` (procedural rooms: the room's rectangle out to the walls'
outer faces) reaches p when p + 2 cm * n lies in that rectangle, so light does not pass through walls and
each face of a wall takes the light of the room it faces. Lights without a zone (the default lights of
scans) reach the points that have them among their 4 nearest zone-less lights.

A pixel is ``clamp(albedo * (E * s * tint) ** (1 / 2.2))`` with albedo the sRGB texel (times the material
factor and vertex colour, which are linear as in pyrender, so raised to 1/2.2 here). ``E ** (1/2.2)`` is the
vertex colour; ``(s * tint) ** (1/2.2)`` (``Renderer.render(light_scale, light_tint)``, appearance change) is
applied each frame as a colour factor. Double-sided surfaces (scans) use |n . u|.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

GAMMA = 2.2
K_DIFFUSE = 0.96 / math.pi
FILL_DIRECTION = tuple(np.array([0.35, 0.6, 0.72]) / np.linalg.norm([0.35, 0.6, 0.72]))
ZONE_OFFSET_M = 0.02
NEAREST_UNZONED = 4
IRRADIANCE_BLOCK = 1 << 20
"""Vertices x zone-less lights lit at once by :meth:`Lighting.irradiance`: its temporaries (the (block, U,
3) light vectors, the (block, U) distances and their order) then hold about 40 MiB, instead of 41 bytes
per vertex and light for the whole mesh at once (a 10 M-triangle floor under thousands of lights held
10 GB)."""


@dataclass(frozen=True)
class PointLight:
    """A light in the scene. position_m: (3,) world metres; color: (3,) in [0, 1]; intensity in pyrender
    units (radiance = intensity / d^2). zone: (xmin, ymin, xmax, ymax) world metres of the surfaces it
    reaches, or None (see the module docstring)."""

    position_m: tuple[float, float, float]
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    intensity: float = 8.0
    zone: tuple[float, float, float, float] | None = None


def point_lights(records: Sequence) -> list[PointLight]:
    """PointLights from scene light records (``scenes.Light`` or anything with position_m, color,
    intensity and optionally zone)."""
    out = []
    for lt in records:
        zone = getattr(lt, "zone", None)
        out.append(PointLight(tuple(float(v) for v in lt.position_m), tuple(float(v) for v in lt.color),
                              float(lt.intensity), None if zone is None else tuple(float(v) for v in zone)))
    return out


class Lighting:
    """The baked model of the module docstring for one scene's lights."""

    def __init__(self, lights: Sequence[PointLight], ambient: float = 0.45, fill: float = 1.6,
                 double_sided: bool = False) -> None:
        self.ambient, self.fill, self.double_sided = float(ambient), float(fill), double_sided
        self.lights = tuple(lights)
        self._xyz = np.array([lt.position_m for lt in self.lights], np.float64).reshape(-1, 3)
        self._rgb = np.array([np.asarray(lt.color, np.float64) * lt.intensity for lt in self.lights]).reshape(-1, 3)
        self._zoned = np.array([lt.zone is not None for lt in self.lights], bool)
        self._zones = np.array([lt.zone if lt.zone is not None else (0, 0, 0, 0) for lt in self.lights],
                               np.float64).reshape(-1, 4)

    def _cos(self, d: np.ndarray) -> np.ndarray:
        return np.abs(d) if self.double_sided else np.maximum(d, 0.0)

    def irradiance(self, points: np.ndarray, normals: np.ndarray, point_lights: bool = True) -> np.ndarray:
        """points, normals: (V, 3) world metres / unit vectors -> (V, 3) linear irradiance E (float64).
        point_lights=False: ambient and fill only.

        Vertices are lit ``IRRADIANCE_BLOCK // U`` at a time (U: the lights without a zone, whose 4 nearest
        are found by sorting the (block, U) distances), so the temporaries stay near ``IRRADIANCE_BLOCK``
        values whatever V and U are; each vertex's value does not depend on the block it is in."""
        points, normals = np.asarray(points), np.asarray(normals)
        out = np.empty((len(points), 3))
        step = max(1, IRRADIANCE_BLOCK // max(1, int((~self._zoned).sum())))
        for i in range(0, len(points), step):
            out[i:i + step] = self._irradiance(points[i:i + step], normals[i:i + step], point_lights)
        return out

    def _irradiance(self, points: np.ndarray, normals: np.ndarray, point_lights: bool) -> np.ndarray:
        p = np.asarray(points, np.float64)
        n = np.asarray(normals, np.float64)
        e = np.full((len(p), 3), self.ambient)
        e += (K_DIFFUSE * self.fill) * self._cos(n @ np.asarray(FILL_DIRECTION))[:, None]
        if not point_lights or not len(self.lights):
            return e
        probe = p[:, :2] + ZONE_OFFSET_M * n[:, :2]
        unzoned = np.nonzero(~self._zoned)[0]
        nearest = None
        if len(unzoned):
            d2 = ((p[:, None, :] - self._xyz[unzoned][None]) ** 2).sum(-1)  # (V, U)
            k = min(NEAREST_UNZONED, len(unzoned))
            nearest = np.zeros(d2.shape, bool)
            np.put_along_axis(nearest, np.argsort(d2, axis=1, kind="stable")[:, :k], True, axis=1)
        for j in range(len(self.lights)):  # a loop over lights keeps memory at O(V)
            if self._zoned[j]:
                x0, y0, x1, y1 = self._zones[j]
                reach = (probe[:, 0] >= x0) & (probe[:, 0] <= x1) & (probe[:, 1] >= y0) & (probe[:, 1] <= y1)
            else:
                reach = nearest[:, int(np.searchsorted(unzoned, j))]
            idx = np.nonzero(reach)[0]
            if not len(idx):
                continue
            v = self._xyz[j] - p[idx]
            d2 = np.maximum((v * v).sum(1), 1e-6)
            cos = self._cos((v * n[idx]).sum(1) / np.sqrt(d2))
            e[idx] += (K_DIFFUSE * cos / d2)[:, None] * self._rgb[j]
        return e

    def at(self, point: Sequence[float]) -> np.ndarray:
        """(3,) point-light irradiance at a point for a surface facing the lights at 60 degrees (cos 0.5):
        the per-frame brightness of moving bodies, whose own shading is baked without point lights."""
        p = np.asarray(point, np.float64)[None]
        e = np.zeros(3)
        if not len(self.lights):
            return e
        d2 = np.maximum(((self._xyz - p) ** 2).sum(1), 1e-6)
        z = self._zones
        reach = self._zoned & (z[:, 0] <= p[0, 0]) & (p[0, 0] <= z[:, 2]) & (z[:, 1] <= p[0, 1]) & (p[0, 1] <= z[:, 3])
        unzoned = np.nonzero(~self._zoned)[0]
        if len(unzoned):
            reach[unzoned[np.argsort(d2[unzoned], kind="stable")[:NEAREST_UNZONED]]] = True
        return (K_DIFFUSE * 0.5 * reach / d2) @ self._rgb

    def body_gain(self, point: Sequence[float]) -> np.ndarray:
        """(3,) colour factor of a moving body at ``point`` relative to its ambient + fill baking."""
        base = self.ambient + K_DIFFUSE * self.fill * 0.5
        return ((base + self.at(point).ravel()) / base) ** (1.0 / GAMMA)


def to_display(e: np.ndarray) -> np.ndarray:
    """Linear values -> the factor multiplied onto sRGB albedo: e ** (1 / 2.2) (float32)."""
    return np.power(np.maximum(e, 0.0), 1.0 / GAMMA).astype(np.float32)


def frame_gain(scale: float, tint: Sequence[float]) -> np.ndarray:
    """(3,) per-frame colour factor for ``light_scale`` and ``light_tint``."""
    return np.power(np.maximum(float(scale) * np.asarray(tint, np.float64), 0.0), 1.0 / GAMMA)
