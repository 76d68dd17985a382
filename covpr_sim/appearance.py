"""Query-time appearance change: lighting, moved furniture, person-sized occluders, and the positive
control's degraded ego image (DatasetSpec.appearance).

Draws are made from the query group's own generator, so they depend only on the spec seed and the group.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .spec import AppearanceSpec


@dataclass(frozen=True)
class AppearanceDraw:
    """What one query group sees differently from the database.

    light_scale : overall light factor (1 = as in the database).
    light_tint  : (3,) RGB light colour factor (1, 1, 1 = white).
    moved       : the group sees the variant of the scene with furniture moved.
    occluder_m  : per agent, the distance in front of its camera of a person-sized occluder, or None.
    occluder_offset_m : per agent, the occluder's sideways offset (metres, + = left).
    """

    light_scale: float
    light_tint: tuple[float, float, float]
    moved: bool
    occluder_m: tuple[float | None, ...]
    occluder_offset_m: tuple[float, ...]

    @property
    def light_changed(self) -> bool:
        return self.light_scale != 1.0 or self.light_tint != (1.0, 1.0, 1.0)


def draw_appearance(spec: AppearanceSpec, rng: np.random.Generator, team_size: int, can_move: bool) -> AppearanceDraw:
    """Draw the changes for one group of ``team_size`` agents (``can_move``: a moved variant exists)."""
    scale, tint = 1.0, (1.0, 1.0, 1.0)
    if rng.random() < spec.light_prob:
        scale = round(float(rng.uniform(*spec.light_scale)), 4)
        tint = tuple(round(float(1.0 + rng.uniform(-spec.light_tint, spec.light_tint)), 4) for _ in range(3))
    moved = bool(rng.random() < spec.move_prob) and can_move
    occ, off = [], []
    for _ in range(team_size):
        hit = rng.random() < spec.occluder_prob
        d = float(rng.uniform(*spec.occluder_distance_m))
        o = float(rng.uniform(-0.3, 0.3))
        occ.append(round(d, 4) if hit else None)
        off.append(round(o, 4) if hit else 0.0)
    return AppearanceDraw(scale, tint, moved, tuple(occ), tuple(off))


def occluder_xy(x_m: float, y_m: float, yaw_rad: float, distance_m: float, offset_m: float) -> tuple[float, float]:
    """Floor position of an occluder ``distance_m`` in front of a camera and ``offset_m`` to its left."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return (x_m + distance_m * c - offset_m * s, y_m + distance_m * s + offset_m * c)


def degrade_ego(rgb: np.ndarray, spec: AppearanceSpec) -> np.ndarray:
    """The ego image ``rgb`` (H, W, 3) uint8 degraded as ``spec.ego_degrade`` says (a new array)."""
    if spec.ego_degrade == "dark":
        return np.clip(np.rint(rgb.astype(np.float32) * spec.ego_degrade_strength), 0, 255).astype(np.uint8)
    if spec.ego_degrade == "blur":
        import cv2

        sigma = spec.ego_degrade_strength * rgb.shape[1]
        return cv2.GaussianBlur(rgb, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT)
    return rgb
